"""Property: any action dict either steps as documented or raises EnvUsageError, and a refusal changes nothing."""

import numpy as np
from hypothesis import event, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import array_shapes, arrays

from tests.test_hostile_env import ONE_FAILS, assert_same_step, hover, tiny_env
from twin.env import EnvUsageError
from twin.wrappers import DiscreteActions

AGENTS = ["drone_0", "drone_1", "drone_2"]
FUZZ = settings(max_examples=60, derandomize=True, deadline=None, database=None)
ENV, REF = tiny_env(seed=None, **ONE_FAILS), tiny_env(seed=None, **ONE_FAILS)
D_ENV, D_REF = DiscreteActions(tiny_env(seed=None, **ONE_FAILS)), tiny_env(seed=None, **ONE_FAILS)

keys = st.one_of(st.sampled_from(AGENTS), st.sampled_from(AGENTS), st.sampled_from(["drone_99", "", "Drone_0"]),
                 st.integers(-2, 4), st.none())
anything = st.floats(width=32)
valid = st.one_of(arrays(np.float32, 5, elements=st.floats(-1, 1, width=32)),
                  arrays(np.float64, 5, elements=st.floats(-3, 3)),
                  st.lists(st.integers(-2, 2), min_size=5, max_size=5))
values = st.one_of(
    valid,
    arrays(np.float64, st.integers(0, 7), elements=anything),
    arrays(st.sampled_from([np.int64, np.bool_, np.uint8, np.complex64]), array_shapes(max_dims=3, max_side=5)),
    st.lists(anything, min_size=4, max_size=6),
    st.lists(st.lists(anything, max_size=3), max_size=3),
    anything, st.integers(), st.booleans(), st.text(max_size=5), st.none(),
    st.dictionaries(st.text(max_size=2), anything, max_size=2),
)

discrete_junk = st.one_of(st.integers(-3, 30), st.booleans(), anything, st.text(max_size=3), st.none(),
                          arrays(np.int64, array_shapes(max_dims=2, max_side=3), elements=st.integers(0, 26)))


def fresh(env, ref, lose_one: bool, first=hover, ref_first=hover) -> None:
    """Both envs reset on one seed; with ``lose_one`` one step in (``first`` / ``ref_first`` actions), one
    drone lost."""
    env.reset(seed=0)
    ref.reset(seed=0)
    if lose_one:
        env.step(first(env))
        ref.step(ref_first(ref))


def noop(env) -> dict:
    return dict.fromkeys(env.agents, 0)


def noop_rows(env) -> dict:
    return {a: D_ENV.table[0] for a in env.agents}


def step_as_documented_or_refused(env, ref, actions, safe, ref_safe, documented) -> None:
    """``env.step(actions)`` equals ``ref`` stepped with ``documented(actions, live agents)``; or it raises
    EnvUsageError and a following ``safe`` step equals ``ref``'s ``ref_safe`` one (the refusal changed nothing)."""
    try:
        got = env.step(actions)
    except EnvUsageError:
        event("refused")
        assert_same_step(env.step(safe(env)), ref.step(ref_safe(ref)))
        return
    event("stepped")
    assert_same_step(got, ref.step(documented(actions, set(ref.agents))))


@FUZZ
@given(valid=st.dictionaries(st.sampled_from(AGENTS), valid), junk=st.dictionaries(keys, values, max_size=2),
       lose_one=st.booleans())
def test_any_action_dict_steps_as_documented_or_is_refused_without_effect(valid, junk, lose_one):
    fresh(ENV, REF, lose_one)
    step_as_documented_or_refused(  # the world clips finite values
        ENV, REF, valid | junk, hover, hover,
        lambda acts, live: {a: np.asarray(v, dtype=np.float64) for a, v in acts.items() if a in live})


@FUZZ
@given(valid=st.dictionaries(st.sampled_from(AGENTS), st.one_of(st.integers(0, 26), st.just(np.int64(26)))),
       junk=st.dictionaries(keys, discrete_junk, max_size=2),
       lose_one=st.booleans())
def test_any_discrete_action_dict_steps_as_documented_or_is_refused_without_effect(valid, junk, lose_one):
    fresh(D_ENV, D_REF, lose_one, noop, noop_rows)
    step_as_documented_or_refused(
        D_ENV, D_REF, valid | junk, noop, noop_rows,
        lambda acts, live: {a: D_ENV.table[int(k)] for a, k in acts.items() if a in live})
