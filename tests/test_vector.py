"""The batched twin: world k of a batch is bit-identical to a single world with the same seed."""

import dataclasses

import numpy as np
import pytest

import twin
from twin.vector import BatchEnv
from twin.world import DRONE_FIELDS, WorldBatch

N = 10
LOSSY = {"swarm.n_drones": N, "failures.random_rate_per_h": 20.0, "episode.max_steps": 35}


def _scenario():
    return twin.make_env("agent_loss", **LOSSY).scenario


def _same(x, y) -> bool:
    return np.array_equal(np.asarray(x), np.asarray(y), equal_nan=True)


def _step_alongside(batch, singles, steps: int, reset_at: int) -> tuple[int, int]:
    """Step a batch and one single-world batch per world with the same random actions, asserting
    each world equals its single world field by field; returns (drones lost, events) seen."""
    k = batch.k
    rng, lost, events = np.random.default_rng(0), 0, 0
    for step in range(steps):
        if step == reset_at:  # one world starts anew while the others go on
            batch.reset(1, np.random.default_rng(99))
            singles[1].reset(0, np.random.default_rng(99))
        a = rng.uniform(-1, 1, (k, N, 5))
        outs = batch.step(a)
        for i in range(k):
            ref, got = singles[i].step(a[i : i + 1])[0], outs[i]
            assert got.events == ref.events
            for f in dataclasses.fields(ref):
                if f.name != "events":
                    assert _same(getattr(got, f.name), getattr(ref, f.name)), (step, i, f.name)
            wb, ws = batch.worlds[i], singles[i].worlds[0]
            for name, _, _ in DRONE_FIELDS:
                assert _same(getattr(wb, name), getattr(ws, name)), (step, i, name)
            assert _same(wb.nbr, ws.nbr) and _same(wb.coverage.knowledge, ws.coverage.knowledge)
            assert _same(wb.coverage.last_seen, ws.coverage.last_seen) and _same(wb.intruders.xy, ws.intruders.xy)
            assert wb.t_s == ws.t_s and wb.step_count == ws.step_count
            lost += int(got.lost.sum())
            events += len(got.events)
    return lost, events


def test_world_k_of_a_batch_is_bit_identical_to_a_single_world():
    sc, k = _scenario(), 3
    batch, singles = WorldBatch(sc, k), [WorldBatch(sc, 1) for _ in range(k)]
    for i in range(k):
        batch.reset(i, np.random.default_rng(10 + i))
        singles[i].reset(0, np.random.default_rng(10 + i))
    lost, events = _step_alongside(batch, singles, 60, reset_at=25)
    assert lost >= 3 and events >= 10  # the comparison covered losses and events, not only flight


def test_a_batch_of_different_maps_matches_each_scenario_alone():
    """adversarial's map (border, bases, zones) differs from agent_loss's: world k of a mixed
    batch is still its own scenario's single world, bit for bit."""
    scs = [_scenario(), twin.make_env("adversarial", **LOSSY).scenario, _scenario()]
    assert scs[1].map != scs[0].map
    batch, singles = WorldBatch(scs), [WorldBatch(sc, 1) for sc in scs]
    assert batch.worlds[0].map is batch.worlds[2].map and batch.worlds[1].map is not batch.worlds[0].map
    for i in range(3):
        batch.reset(i, np.random.default_rng(20 + i))
        singles[i].reset(0, np.random.default_rng(20 + i))
    lost, events = _step_alongside(batch, singles, 50, reset_at=20)
    assert lost >= 2 and events >= 10


@pytest.mark.parametrize("key,value", [("drone.mass_kg", 2.5), ("swarm.n_drones", N + 1),
                                       ("sensor.kind", "analytic"), ("observation.summary_rows", 3)])
def test_a_batch_refuses_scenarios_that_cannot_share_it_naming_the_key(key, value):
    other = twin.make_env("normal", **{**LOSSY, key: value}).scenario
    with pytest.raises(twin.ScenarioError, match=f"key '{key}' differs") as e:
        BatchEnv([_scenario(), other], [1, 2])
    assert "\n" not in str(e.value)


def test_drone_collisions_in_a_batch_are_those_of_single_worlds():
    """40 drones launched within 15 m at one height: the batch's one contact search over all
    worlds finds exactly each world's own crashes."""
    sc = twin.make_env("normal", n_drones=40, **{"swarm.launch_spread_m": 15.0, "drone.start_agl_m": 40.0,
                                                 "drone.min_agl_m": 39.0, "drone.max_agl_m": 41.0}).scenario
    batch, singles = WorldBatch(sc, 3), [WorldBatch(sc, 1) for _ in range(3)]
    for i in range(3):
        batch.reset(i, np.random.default_rng(i))
        singles[i].reset(0, np.random.default_rng(i))
    rng, crashes = np.random.default_rng(0), 0
    for _ in range(30):
        a = rng.uniform(-1, 1, (3, 40, 5))
        a[..., 2] = 0.0
        outs = batch.step(a)
        for i in range(3):
            ref = singles[i].step(a[i : i + 1])[0]
            assert outs[i].events == ref.events
            assert _same(batch.worlds[i].pos, singles[i].worlds[0].pos)
            crashes += sum(e.kind == "crash" for e in ref.events)
    assert crashes >= 10


def test_batch_env_copies_match_single_envs_across_auto_resets():
    sc, seeds = _scenario(), [3, 4]
    batch = BatchEnv(sc, seeds)
    singles = [BatchEnv(sc, [s]) for s in seeds]
    first = batch.reset()
    for i, env in enumerate(singles):
        for x, y in zip(first, env.reset(), strict=True):
            assert _same(x[i], y[0])
    rng, episodes = np.random.default_rng(1), 0
    for _ in range(80):
        a = rng.uniform(-1, 1, (2, N, 5)).astype(np.float32)
        cur, done = batch.step(a)
        for i, env in enumerate(singles):
            c1, d1 = env.step(a[i : i + 1])
            for x, y in zip((*cur, *done[:-1]), (*c1, *d1[:-1]), strict=True):
                assert _same(x[i], y[0])
            assert done[-1][i] == d1[-1][0]
            episodes += "episode" in done[-1][i]
    assert episodes >= 4  # 35-step episodes: each copy reset itself at least twice


def test_a_batch_env_world_is_the_pettingzoo_env_with_that_seed():
    sc = _scenario()
    batch = BatchEnv(sc, [7, 8])
    batch.reset()
    env = twin.BorderEnv(sc)
    obs, _ = env.reset(seed=batch.envs[1].seed_used)
    for a, o in obs.items():
        assert _same(batch.envs[1]._observations()[a], o)
    rng = np.random.default_rng(2)
    for _ in range(10):
        a = rng.uniform(-1, 1, (2, N, 5))
        (_, _, state), (acted, rew, term, trunc, next_obs, *_rest) = batch.step(a)
        o1, r1, te1, tr1, _ = env.step({ag: a[1, env.agent_index[ag]] for ag in env.agents})
        rows = [env.agent_index[ag] for ag in r1]
        assert _same(state[1], env.state()) and _same(np.nonzero(acted[1])[0], rows)
        assert _same(rew[1][rows], np.float32(list(r1.values())))
        assert _same(next_obs[1][rows], np.stack(list(o1.values())))
        assert _same(term[1][rows], list(te1.values())) and _same(trunc[1][rows], list(tr1.values()))


@pytest.mark.parametrize("k", [0, -1, 1.5, True, "2"])
def test_a_batch_needs_at_least_one_world(k):
    with pytest.raises(ValueError, match=r"^WorldBatch: n_worlds must be an int >= 1, got "):
        WorldBatch(_scenario(), k)


def test_a_world_of_a_larger_batch_cannot_step_alone():
    batch = WorldBatch(_scenario(), 2)
    batch.reset(0, np.random.default_rng(0))
    with pytest.raises(ValueError, match="one of a batch of 2; step the batch"):
        batch.worlds[0].step(np.zeros((N, 5)))


def test_camera_worlds_of_a_batch_share_one_detector_call_and_stay_bit_identical():
    sc = twin.make_env("normal", n_drones=8, **{"sensor.kind": "camera"}).scenario
    batch, singles = WorldBatch(sc, 2), [WorldBatch(sc, 1) for _ in range(2)]
    assert batch.worlds[1].sensor.detector is batch.worlds[0].sensor.detector  # one net, one ground texture
    for i in range(2):
        batch.reset(i, np.random.default_rng(i))
        singles[i].reset(0, np.random.default_rng(i))
    rng, calls = np.random.default_rng(0), []
    det = batch.worlds[0].sensor.detector
    inner = det.detect
    det.detect = lambda frames, thr: calls.append(len(frames.images)) or inner(frames, thr)
    for _ in range(8):
        a = rng.uniform(-1, 1, (2, 8, 5))
        a[..., 3] = 1.0  # every drone scanning
        outs = batch.step(a)
        for i in range(2):
            ref = singles[i].step(a[i : i + 1])[0]
            assert outs[i].events == ref.events
            for f in dataclasses.fields(ref):
                if f.name != "events":
                    assert _same(getattr(outs[i], f.name), getattr(ref, f.name)), f.name
            assert _same(batch.worlds[i].sensor.frames.images, singles[i].worlds[0].sensor.frames.images)
    assert calls == [16] * 8  # both worlds' 8 frames in one detector call per step
    frames = [singles[i].worlds[0].sensor.frames for i in range(2)]
    joined = type(frames[0])(**{f.name: np.concatenate([getattr(x, f.name) for x in frames])
                                for f in dataclasses.fields(frames[0])})
    p_joined = inner.__self__.probabilities(joined)[0]
    p_apart = np.concatenate([inner.__self__.probabilities(f)[0] for f in frames])
    assert _same(p_joined, p_apart)  # the net's output for a frame does not depend on the batch around it


def test_inline_and_worker_process_copies_give_the_same_data_on_a_full_map():
    """Worker processes run one BLAS thread; no observation or state sum may depend on that."""
    from agents.vec import VecEnv

    sc = twin.make_env("normal", n_drones=6).scenario
    inline, procs = VecEnv(sc, 2, seed=3), VecEnv(sc, 2, seed=3, subprocess=True)
    try:
        for x, y in zip(inline.reset(), procs.reset(), strict=True):
            assert _same(x, y)
        rng = np.random.default_rng(0)
        for _ in range(6):
            a = rng.uniform(-1, 1, (2, 6, 5)).astype(np.float32)
            for x, y in zip(inline.step(a)[:9], procs.step(a)[:9], strict=True):
                assert _same(x, y)
    finally:
        procs.close()
