"""PettingZoo API conformance and determinism."""

import numpy as np
import pytest
from pettingzoo.test import parallel_api_test

import twin
from tests.conftest import random_actions

SCENARIOS = [n for n in twin.builtin_scenarios() if n != "curriculum"]
STAGES = twin.load_curriculum("curriculum").stages


@pytest.mark.parametrize("name", SCENARIOS, ids=SCENARIOS)
def test_parallel_api_builtin(name):
    parallel_api_test(twin.make_env(name, max_steps=120), num_cycles=150)


@pytest.mark.parametrize("stage", STAGES, ids=[s.name for s in STAGES])
def test_parallel_api_curriculum_stage(stage):
    parallel_api_test(twin.make_env(stage.scenario, max_steps=60), num_cycles=80)


def _rollout(env, seed, steps):
    rng = np.random.default_rng(seed + 99)
    out = [env.reset(seed=seed)]
    for _ in range(steps):
        if not env.agents:
            break
        out.append(env.step(random_actions(env, rng)))
    return out


def _same(a, b, path="") -> None:
    if isinstance(a, dict):
        assert a.keys() == b.keys(), path
        for k in a:
            _same(a[k], b[k], f"{path}/{k}")
    elif isinstance(a, tuple | list):
        assert len(a) == len(b), path
        for k, (x, y) in enumerate(zip(a, b, strict=True)):
            _same(x, y, f"{path}[{k}]")
    elif isinstance(a, np.ndarray):
        np.testing.assert_array_equal(a, b, err_msg=path)
    else:
        assert a == b, path


@pytest.mark.parametrize("name", ["adversarial", "agent_loss"])
def test_same_seed_same_actions_identical(name):
    kw = {"n_drones": 8, "max_steps": 220, "failures.scheduled": [{"time_s": 100.0, "fraction": 0.25}]}
    e1, e2 = twin.make_env(name, **kw), twin.make_env(name, **kw)
    r1, r2 = _rollout(e1, 5, 210), _rollout(e2, 5, 210)
    assert len(r1) == len(r2) >= 200
    for step, (x, y) in enumerate(zip(r1, r2, strict=True)):
        _same(x, y, f"step {step}")
    assert e1.rng.bit_generator.state == e2.rng.bit_generator.state
    assert len(e1.agents) < 8, "the scheduled failure should have removed drones"


def test_different_seeds_differ():
    e = twin.make_env("normal", n_drones=4, max_steps=50)
    a = _rollout(e, 1, 30)[-1][0]
    b = _rollout(e, 2, 30)[-1][0]
    assert any(not np.array_equal(a[k], b[k]) for k in a)


def test_reset_without_seed_is_reproducible_from_seed_used():
    e = twin.make_env("normal", n_drones=3, max_steps=40)
    e.reset()
    first = e.seed_used
    obs_a = _rollout(e, first, 20)[-1][0]
    obs_b = _rollout(twin.make_env("normal", n_drones=3, max_steps=40), first, 20)[-1][0]
    _same(obs_a, obs_b)


def test_spaces_cached_and_observations_in_bounds(small_env):
    obs, _ = small_env.reset(seed=0)
    a = small_env.agents[0]
    assert small_env.observation_space(a) is small_env.observation_space(small_env.agents[1])
    rng = np.random.default_rng(0)
    for _ in range(30):
        obs, *_ = small_env.step(random_actions(small_env, rng))
        for o in obs.values():
            assert small_env.observation_space(a).contains(o)
        assert small_env.state_space.contains(small_env.state())


def test_reward_terms_reported_and_team_share_mixes():
    env = twin.make_env("normal", n_drones=4, max_steps=30, **{"reward.team_share": 0.0})
    env.reset(seed=3)
    rng = np.random.default_rng(3)
    for _ in range(20):
        _, rew, _, _, infos = env.step(random_actions(env, rng))
        for a, r in rew.items():
            terms = infos[a]["reward_terms"]
            assert set(terms) == set(twin.REWARD_TERMS)
            assert r == pytest.approx(sum(terms.values()))
    env = twin.make_env("normal", n_drones=4, max_steps=30, **{"reward.team_share": 1.0})
    env.reset(seed=3)
    _, rew, *_ = env.step(random_actions(env, rng))
    assert len(set(np.round(list(rew.values()), 9))) == 1


def test_coverage_credit_detect_weighs_refresh_by_detectability():
    from twin.sensing import detectability

    class Agl:
        def __init__(self):
            self.agl = []

        def on_reset(self, header):
            pass

        def on_step(self, rec):
            self.agl.append(rec.agl_m.copy())

    terms, agls = {}, None
    for credit in ("refresh", "detect"):
        env = twin.make_env("normal", n_drones=4, max_steps=30, **{"sensor.kind": "analytic",
                                                                    "reward.coverage_credit": credit})
        lis = Agl()
        env.add_listener(lis)
        env.reset(seed=3)
        rng = np.random.default_rng(3)
        got = []
        for _ in range(20):
            _, _, _, _, infos = env.step(random_actions(env, rng))
            got.append([infos[a]["reward_terms"]["coverage"] for a in env.possible_agents])
        terms[credit], agls = np.array(got), np.array(lis.agl)
    assert terms["refresh"].sum() > 0
    np.testing.assert_allclose(terms["detect"], terms["refresh"] * detectability(env.scenario, agls), rtol=1e-9)
    h = np.linspace(30.0, 150.0, 1201)
    clear, storm = (h[np.argmax(h * detectability(twin.load_scenario(s), h))] for s in ("normal", "storm"))
    assert 88.0 < clear < 92.0 and storm < clear - 5.0  # the documented optimum of agl x a(agl)


def test_parallel_api_discrete_wrapper():
    from tests.test_hostile_env import TINY
    from twin.wrappers import DiscreteActions

    parallel_api_test(DiscreteActions(twin.make_env("normal", n_drones=3, max_steps=30, **TINY)), num_cycles=40)
