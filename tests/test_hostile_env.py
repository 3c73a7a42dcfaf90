"""Hostile input at the env API: misuse raises EnvUsageError naming what was wrong, and changes nothing."""

import numpy as np
import pytest

import twin
from agents.vec import VecEnv
from twin.env import EnvUsageError
from twin.wrappers import DiscreteActions

TINY = {"map.length_m": 800.0, "map.depth_m": 600.0, "map.entry_points": [], "map.no_fly": [], "map.obstacles": [],
        "intruders.rate_per_h": 0.0, "intruders.initial_count": 0, "sensor.kind": "analytic"}
ONE_FAILS = {"failures.scheduled": [{"time_s": 1.0, "fraction": 0.34}]}  # one of three drones fails at t = 1 s
EXPECTED = r"expected shape \(5,\) finite numbers in \[-1, 1\]"


def tiny_env(seed: int | None = 0, **kw) -> twin.BorderEnv:
    """A 3-drone, 5-step env on a small empty map (reset with ``seed`` unless None)."""
    env = twin.make_env("normal", n_drones=3, max_steps=5, **TINY, **kw)
    if seed is not None:
        env.reset(seed=seed)
    return env


def hover(env) -> dict:
    return {a: np.zeros(5, np.float32) for a in env.agents}


def assert_same_step(a, b) -> None:
    for x, y in zip(a, b, strict=True):
        assert x.keys() == y.keys()
        for k in x:
            if isinstance(x[k], dict):
                assert x[k] == y[k]
            else:
                np.testing.assert_array_equal(x[k], y[k])


@pytest.mark.parametrize("call", ["step", "state", "oracle"])
def test_calls_before_reset_raise(call):
    env = tiny_env(seed=None)
    args = ({},) if call == "step" else ()
    with pytest.raises(EnvUsageError, match=rf"^{call}: call reset\(\) before {call}\(\)$"):
        getattr(env, call)(*args)


def test_step_after_the_episode_ended_raises_and_does_not_move_the_world():
    env = tiny_env()
    while env.agents:
        env.step(hover(env))
    t, steps = env.world.t_s, env.world.step_count
    with pytest.raises(EnvUsageError, match=r"episode has ended \(every agent is done\): call reset\(\)"):
        env.step({})
    assert (env.world.t_s, env.world.step_count) == (t, steps)
    env.reset(seed=1)
    env.step({})  # usable again after reset


BAD_ACTIONS = {
    "nan": (np.array([0, np.nan, 0, 0, 0]), "has NaN at index 1"),
    "inf": (np.array([0, 0, np.inf, 0, 0]), "has inf at index 2"),
    "-inf": (np.array([-np.inf, 0, 0, 0, 0], np.float32), "has -inf at index 0"),
    "scalar": (0.5, r"has shape \(\)"),
    "short": (np.zeros(2), r"has shape \(2,\)"),
    "long": (np.zeros(7), r"has shape \(7,\)"),
    "row": (np.zeros((1, 5)), r"has shape \(1, 5\)"),
    "str": ("abcde", r"is 'abcde' \(str\)"),
    "digit str": ("1", r"is '1' \(str\)"),
    "None": (None, r"is None \(NoneType\)"),
    "ragged": ([[1, 2], [3]], r"is not an array of numbers \(list"),
    "str list": (["a", "b", "c", "d", "e"], r"has dtype <U1 \(list\)"),
    "complex": (np.zeros(5, complex), "has dtype complex128"),
    "dict": ({"vx": 1.0}, r"has dtype object \(dict\)"),
}


@pytest.mark.parametrize("case", list(BAD_ACTIONS))
def test_malformed_action_names_the_agent_and_changes_nothing(case):
    value, fault = BAD_ACTIONS[case]
    env, ref = tiny_env(), tiny_env()
    actions = hover(env) | {"drone_1": value}
    with pytest.raises(EnvUsageError, match=rf"^step: action for 'drone_1' {fault}.*{EXPECTED}"):
        env.step(actions)
    assert env.world.step_count == 0
    assert_same_step(env.step(hover(env)), ref.step(hover(ref)))


@pytest.mark.parametrize("key", ["drone_99", "drone_-1", 3, None, "Drone_0"])
def test_unknown_agent_is_refused(key):
    env = tiny_env()
    with pytest.raises(EnvUsageError, match=rf"^step: unknown agent {key!r} \(agents: drone_0\.\.drone_2\)$"):
        env.step(hover(env) | {key: np.zeros(5)})
    assert env.world.step_count == 0


@pytest.mark.parametrize("actions", [[np.zeros(5)] * 3, np.zeros((3, 5)), "drone_0", None])
def test_actions_that_are_not_a_dict_are_refused(actions):
    with pytest.raises(EnvUsageError, match=r"^step: actions must be a dict \{agent: action\}, got "):
        tiny_env().step(actions)


def test_documented_lenient_cases_act_as_documented():
    """Missing live agents hover, finite values outside [-1, 1] are clipped, ints, bools and lists are numbers."""
    env, ref = tiny_env(), tiny_env()
    assert_same_step(env.step({}), ref.step(hover(ref)))
    big = {"drone_0": np.array([5.0, -3.0, 2.0, 9.0, -9.0]), "drone_1": [0, 0, 0, 1, 0],
           "drone_2": np.array([False, True, False, True, True])}
    clipped = {"drone_0": np.array([1.0, -1.0, 1.0, 1.0, -1.0], np.float32),
               "drone_1": np.array([0, 0, 0, 1, 0], np.float32), "drone_2": np.array([0, 1, 0, 1, 1], np.float32)}
    assert_same_step(env.step(big), ref.step(clipped))


def one_failed() -> twin.BorderEnv:
    """A tiny env one step in, one of its three drones lost to a scheduled failure."""
    env = tiny_env(**ONE_FAILS)
    env.step(hover(env))
    assert len(env.agents) == 2
    return env


@pytest.mark.parametrize("junk", [None, "x", np.full(5, np.nan), np.zeros(2)], ids=["None", "str", "nan", "short"])
def test_actions_for_done_agents_are_ignored_whatever_they_hold(junk):
    env, ref = one_failed(), one_failed()
    (dead,) = set(env.possible_agents) - set(env.agents)
    assert_same_step(env.step(hover(env) | {dead: junk}), ref.step(hover(ref)))


@pytest.mark.parametrize("seed", ["abc", 1.5, np.float64(2.0), True, [1, 2], -1, -(2**70)])
def test_bad_seeds_are_refused_before_anything_changes(seed):
    env = tiny_env(seed=None)
    with pytest.raises(EnvUsageError, match=r"^reset: seed must be "):
        env.reset(seed=seed)
    assert env.seed_used is None and env.rng is None
    with pytest.raises(EnvUsageError, match="call reset"):
        env.step({})


@pytest.mark.parametrize("seed", [2**80, np.int64(7), np.uint32(3), 0])
def test_any_non_negative_int_seed_is_accepted_and_reproducible(seed):
    a, b = tiny_env(seed=seed), tiny_env(seed=seed)
    assert a.seed_used == int(seed) and a.episode_header().seed == int(seed)
    assert_same_step(a.step(hover(a)), b.step(hover(b)))


@pytest.mark.parametrize("options", [5, "fast", [("k", 1)]])
def test_options_must_be_a_dict(options):
    env = tiny_env(seed=None)
    with pytest.raises(EnvUsageError, match=r"^reset: options must be None or a dict, got "):
        env.reset(seed=0, options=options)
    assert env.rng is None


def test_option_keys_are_ignored_as_documented():
    a, b = tiny_env(seed=None), tiny_env(seed=None)
    assert_same_step(a.reset(seed=4, options={"anything": 1}), b.reset(seed=4))


@pytest.mark.parametrize("value", [3.7, 2.0, -1, 27, "2", None, np.array([1, 2]), [[1]]])
def test_discrete_actions_must_be_an_int_in_range(value):
    env = DiscreteActions(tiny_env())
    with pytest.raises(EnvUsageError, match=r"^step: action for 'drone_2' is .*expected an int in \[0, 27\)"):
        env.step({"drone_0": 1, "drone_1": 2, "drone_2": value})
    assert env.unwrapped.world.step_count == 0


def test_discrete_actions_accept_numpy_ints_and_refuse_unknown_agents():
    env, ref = DiscreteActions(tiny_env()), tiny_env()
    out = env.step({"drone_0": np.int64(4), "drone_1": np.array(4, np.uint8), "drone_2": 4})
    assert_same_step(out, ref.step({a: env.table[4] for a in ref.agents}))
    out = env.step({"drone_0": True, "drone_1": False, "drone_2": np.True_})  # bools as 1 and 0, as in gymnasium
    assert_same_step(out, ref.step({"drone_0": env.table[1], "drone_1": env.table[0], "drone_2": env.table[1]}))
    with pytest.raises(EnvUsageError, match="unknown agent 'drone_7'"):
        env.step({"drone_7": 0})


def test_discrete_actions_for_done_agents_are_ignored():
    env = DiscreteActions(one_failed())
    (dead,) = set(env.possible_agents) - set(env.agents)
    env.step(dict.fromkeys(env.agents, 0) | {dead: "junk"})
    assert env.unwrapped.world.step_count == 2


@pytest.mark.parametrize(("kw", "match"), [
    ({"n_envs": 0}, "n_envs must be a positive int, got 0"),
    ({"n_envs": 1.5}, r"n_envs must be a positive int, got 1.5 \(float\)"),
    ({"n_envs": True}, "n_envs must be a positive int, got True"),
    ({"seed": -3}, "seed must be a non-negative int, got -3"),
    ({"seed": None}, "seed must be a non-negative int, got None"),
    ({"seed": "0"}, r"seed must be a non-negative int, got '0' \(str\)"),
], ids=["n0", "nfloat", "nbool", "seedneg", "seedNone", "seedstr"])
def test_vec_env_arguments_are_checked(kw, match):
    sc = tiny_env(seed=None).scenario
    with pytest.raises(EnvUsageError, match=rf"^VecEnv: {match}"):
        VecEnv(sc, **({"n_envs": 1, "seed": 0} | kw))


@pytest.mark.parametrize(("actions", "match"), [
    (np.zeros((1, 3, 5)), r"shape \(1, 3, 5\) and dtype float64, expected \(2, 3, 5\)"),
    (np.zeros((2, 4, 5)), r"shape \(2, 4, 5\)"),
    (np.zeros((2, 3, 2)), r"shape \(2, 3, 2\)"),
    (np.zeros((2, 3, 5), complex), "dtype complex128"),
    ("go", r"shape \(\) and dtype <U2"),
    (np.where(np.arange(30).reshape(2, 3, 5) == 22, np.nan, 0.0), "action for 'drone_1' in env copy 1 is"),
], ids=["copies", "drones", "dims", "complex", "str", "nan"])
def test_vec_env_checks_the_whole_batch_before_any_copy_moves(actions, match):
    sc = tiny_env(seed=None).scenario
    vec, ref = VecEnv(sc, 2, seed=0), VecEnv(sc, 2, seed=0)
    with pytest.raises(EnvUsageError, match=r"^VecEnv\.step: call reset\(\) before step\(\)$"):
        vec.step(np.zeros((2, 3, 5)))
    vec.reset()
    ref.reset()
    with pytest.raises(EnvUsageError, match=rf"^VecEnv\.step: .*{match}"):
        vec.step(actions)
    assert all(env.world.step_count == 0 for env in vec.batch.envs)
    for x, y in zip(vec.step(np.zeros((2, 3, 5)))[:8], ref.step(np.zeros((2, 3, 5)))[:8], strict=True):
        np.testing.assert_array_equal(x, y)


def test_vec_env_discrete_indices_are_checked():
    sc = tiny_env(seed=None).scenario
    vec = VecEnv(sc, 1, seed=0, discrete=True)
    vec.reset()
    with pytest.raises(EnvUsageError, match=r"action for 'drone_2' in env copy 0 is 27, expected ints in \[0, 27\)"):
        vec.step(np.array([[0, 1, 27]]))
    with pytest.raises(EnvUsageError, match=r"dtype float64, expected \(1, 3\) ints"):
        vec.step(np.zeros((1, 3)))
    vec.step(np.array([[0, 1, 26]]))
    assert vec.batch.envs[0].world.step_count == 1
