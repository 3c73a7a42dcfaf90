"""MARL trainers learn on a tiny scenario; curriculum, rollout workers and the shipped policy."""

from __future__ import annotations

import math
import os

import numpy as np
import pytest
import torch

import twin
from agents import checkpoint, make_policy
from agents.curriculum import Schedule
from agents.experiment import ExperimentConfig
from agents.marl_policy import MarlPolicy, build_actor, load_checkpoint
from agents.scaffold import evaluate, train
from agents.vec import VecEnv
from bordertwin.cli import main
from bordertwin.evaluation.grid import set_policy_params

# 3 drones over an 800 m x 600 m corridor, 60 s episodes, no intruders, no redundancy penalty,
# no clutter alerts, altitude nearly fixed (climb limited to 0.1 m/s), on the analytic sensor
# the trainers use: the only way to earn reward is to sweep new ground, so coverage and return
# move together (the energy term charges only power above hover, the form these bounds were measured with:
# with hover_relative, the default, speed costs and MADDPG reached 40.1 % at its budget, 2026-12-17). The
# random walk covers 25.0 % of it.
TINY = {"map.length_m": 800.0, "map.depth_m": 600.0, "map.entry_points": [], "map.no_fly": [], "map.obstacles": [],
        "coverage.revisit_window_s": 60.0, "coverage.redundant_window_s": 30.0, "reward.w_redundant": 0.0,
        "reward.w_energy": 0.2, "reward.energy_form": "above_hover", "intruders.rate_per_h": 0.0,
        "intruders.initial_count": 0, "sensor.kind": "analytic", "sensor.clutter_per_frame": 0.0,
        "drone.max_climb_mps": 0.1}


def tiny_scenario():
    return twin.apply_overrides(twin.load_scenario("normal"), n_drones=3, max_steps=60, **TINY)


def scores(policy, seeds=(0, 1)) -> tuple[float, float]:
    ms = [evaluate(policy, tiny_scenario(), s) for s in seeds]
    return float(np.mean([m["coverage_pct"] for m in ms])), float(np.mean([m["episode_reward"] for m in ms]))


def tiny_experiment(**kw) -> ExperimentConfig:
    base = dict(scenario="normal", n_drones=3, episode_steps=60, overrides=dict(TINY), n_envs=1, subprocess=False,
                eval_every=0, checkpoint_every=0, seed=0)
    return ExperimentConfig(**{**base, **kw})


def learn(algo: str, tmp_path, total_steps: int, **hp) -> tuple[tuple[float, float], tuple[float, float]]:
    """Train ``algo`` briefly; return (coverage, return) of the trained and of the untrained actor."""
    import importlib

    mod = importlib.import_module(f"agents.{algo}")
    cfg = getattr(mod, {"mappo": "MAPPOConfig", "maddpg": "MADDPGConfig", "qmix": "QMIXConfig"}[algo])(**hp)
    path = train(mod.Learner, tiny_experiment(total_steps=total_steps), cfg, tmp_path / algo, progress=False)
    env = twin.make_env(tiny_scenario())
    trained = load_checkpoint(path, env)
    torch.manual_seed(0)
    action = checkpoint.load(path)["spec"]["action"]
    untrained = MarlPolicy(algo, build_actor(algo, env.obs_dim, cfg.hidden, action), action=action)
    return scores(trained), scores(untrained)


@pytest.fixture(scope="module")
def random_walk() -> tuple[float, float]:
    return scores(make_policy("random"))


@pytest.mark.slow
def test_mappo_learns_to_cover_better_than_random(tmp_path, random_walk):
    # measured 2026-12-17 after 20,000 agent-steps, training seeds 0, 1, 2: 50.0, 61.3, 62.8 % (random 26.0 %,
    # untrained 5.0 %). A trajectory moves with the last bit of any observation (seed 0 gave 67.9 % before the
    # block means of the observation summary changed their float32 rounding), so the bound holds for all three.
    (cov, _), (cov0, _) = learn("mappo", tmp_path, total_steps=20_000, rollout_steps=30, minibatch_size=90, lr=1e-3)
    assert cov > random_walk[0] + 20.0 and cov > cov0 + 25.0, (cov, random_walk, cov0)


@pytest.mark.slow
def test_maddpg_learns_to_cover_better_than_random(tmp_path, random_walk):
    # measured on the fidelity twin (issue 12: feed-forward speed loop, failsafes, link budget): 48.8 % after
    # 30,000 agent-steps and 46.0 % after 40,000 (random 26.0 %, untrained 5.0 %); on the previous twin 73.9 %
    # at 30,000. MADDPG is the least stable of the three here (issue 16 retrains all three); with the default
    # exploration noise (0.3) it stays near the random walk at this budget
    (cov, _), (cov0, _) = learn("maddpg", tmp_path, total_steps=30_000, learning_starts=100, batch_size=128,
                                gradient_steps=1, train_every=2, noise_std=0.5)
    assert cov > random_walk[0] + 20.0 and cov > cov0 + 25.0, (cov, random_walk, cov0)


@pytest.mark.slow
def test_qmix_learns_to_cover_better_than_random(tmp_path, random_walk):
    # measured 2026-12-17 after 20,000 agent-steps, training seeds 0, 1, 2: 39.0, 42.1, 54.0 % (random 26.0 %,
    # untrained 10.5 %); before the observation summary's float32 rounding changed: 57.8, 47.6, 48.8 %. QMIX is
    # seed-sensitive here, so the bound is one all three pass. Before n-step targets, Polyak targets, the compact
    # mixer state and the Huber loss: 23.4 % at 15,000.
    (cov, _), (cov0, _) = learn("qmix", tmp_path, total_steps=20_000, learning_starts=100, batch_size=128,
                                train_every=1, lr=1e-3, eps_fraction=0.3, climb_actions=False)
    assert cov > random_walk[0] + 10.0 and cov > cov0 + 25.0, (cov, random_walk, cov0)


def test_separation_shield_pushes_close_peers_apart_and_ignores_far_or_stacked_ones():
    env = twin.make_env("normal", n_drones=4)
    env.reset(seed=0)
    pol = MarlPolicy("mappo", build_actor("mappo", env.obs_dim, 32))
    pol.reset(env, seed=0)
    radio, nb = env.scenario.comms.radio_range_m, env.obs_slices["neighbors"]
    obs = np.zeros((4, env.obs_dim), np.float32)
    for row, (dx_m, dalt_m) in enumerate([(5.0, 0.0), (-5.0, 0.0), (40.0, 0.0), (5.0, 30.0)]):
        obs[row, nb.start:nb.start + 5] = [dx_m / radio, 0.0, dalt_m / 100.0, 0.0, 1.0]
    act = np.zeros((4, 5), np.float32)
    out = pol.separate(obs, act)
    assert out[0, 0] < -0.5 and out[1, 0] > 0.5  # peer 5 m east: go west, and vice versa
    np.testing.assert_array_equal(out[2:], act[2:])  # 40 m away, or 30 m above: no change
    pol.separation_m = 0.0
    np.testing.assert_array_equal(pol.separate(obs, act), act)


def test_active_confirmation_overrides_the_actor_like_the_baselines_pilot():
    import dataclasses

    from agents.baselines import FlightParams, Pilot
    from twin.records import TRACK_STATES

    env = twin.make_env("normal", n_drones=3)
    env.reset(seed=0)
    o = env.oracle()
    known = np.array([[True], [True], [False]])
    view = dataclasses.replace(o, pos_m=np.array([[1000.0, 500.0], [1400.0, 500.0], [1200.0, 500.0]]),
                               agl_m=np.full(3, 80.0), neighbors=np.array([[1, 2, -1], [0, 2, -1], [0, 1, -1]]),
                               track_id=np.array([7]), track_xy=np.array([[1050.0, 560.0]]),
                               track_state=np.array([TRACK_STATES.index("tentative")], np.int8), track_known=known)
    env.oracle = lambda: view  # drone 0 knows a tentative track 78 m away; drone 1 knows it but 0 is nearer
    pol = MarlPolicy("mappo", build_actor("mappo", env.obs_dim, 32))
    pol.reset(env, seed=0)
    raw = np.zeros((3, 5), np.float32)
    out = pol.confirming(list(env.possible_agents), raw)
    np.testing.assert_array_equal(out[0], Pilot(env, FlightParams()).confirming(0, view))
    assert out[0, 0] > 0 and out[0, 1] > 0 and out[0, 2] < 0  # toward the track, descending
    np.testing.assert_array_equal(out[1:], raw[1:])
    np.testing.assert_array_equal(pol.confirming(list(env.possible_agents)[1:], raw[1:]), raw[1:])  # names map rows
    view = dataclasses.replace(view, docked=np.array([True, False, False]))
    np.testing.assert_array_equal(pol.confirming(list(env.possible_agents), raw), raw)  # docked: the actor's
    view = dataclasses.replace(view, docked=np.zeros(3, bool))
    set_policy_params(pol, {"flight.confirm_radius_m": "50"})  # what --sweep policy.flight.confirm_radius_m=50 does
    pol.reset(env, seed=0)
    assert pol.flight.confirm_radius_m == 50.0
    np.testing.assert_array_equal(pol.confirming(list(env.possible_agents), raw), raw)  # the track is 78 m away
    set_policy_params(pol, {"flight.confirm_radius_m": 300.0, "flight.confirm_agl_m": 75.0})
    pol.reset(env, seed=0)
    out = pol.confirming(list(env.possible_agents), raw)
    np.testing.assert_array_equal(out[0], Pilot(env, FlightParams(confirm_agl_m=75.0)).confirming(0, view))
    assert -0.5 < out[0, 2] < -0.3  # 5 m to descend at 75 m, against the full descent to 50 m
    pol.confirm = False
    pol.reset(env, seed=0)
    np.testing.assert_array_equal(pol.confirming(list(env.possible_agents), raw), raw)


def test_geofence_stops_commands_into_no_fly_boxes_and_leads_out():
    env = twin.make_env("normal", n_drones=4)
    env.reset(seed=0)
    pol = MarlPolicy("mappo", build_actor("mappo", env.obs_dim, 32))
    pol.reset(env, seed=0)
    poly = env.oracle().map.no_fly_polygons[0]
    (x_lo, y_lo), (_, y_hi) = poly.min(0), poly.max(0)
    x0, y0, x1, y1 = env.oracle().map.bounds
    own = env.obs_slices["own"].start
    yc = (y_lo + y_hi) / 2
    at = [(x_lo - 40.0, yc), (x_lo - 40.0, yc), (x_lo - 200.0, yc), (x_lo + 5.0, yc)]  # 40 m west, again, 200 m, inside
    obs = np.zeros((4, env.obs_dim), np.float32)
    for row, (x, y) in enumerate(at):
        obs[row, own:own + 2] = [(x - x0) / (x1 - x0) * 2 - 1, (y - y0) / (y1 - y0) * 2 - 1]
    act = np.array([[0.8, 0.3, 0, 1, 1], [-0.8, 0.3, 0, 1, 1], [0.8, 0.0, 0, 1, 1], [0.5, 0.5, 0, 1, 1]], np.float32)
    out = pol.geofence(obs, act)
    np.testing.assert_allclose(out[0], [0.0, 0.3, 0, 1, 1], atol=1e-6)  # eastward part removed, slides north
    np.testing.assert_array_equal(out[1:3], act[1:3])  # flying away, or too far to reach it in 3 s
    np.testing.assert_allclose(out[3, :2], [-1.0, 0.0])  # inside, 35 m from the west edge: out that way
    pol.geofence_m = 0.0
    np.testing.assert_array_equal(pol.geofence(obs, act), act)


def test_obstacle_floor_climbs_drones_heading_for_a_mast_below_its_top():
    """normal's 70 m mast at (800, 600): a drone at 60 m flying at it climbs at full rate, one flying away from it
    (more than 100 m off) or one already 10 m above its top keeps the actor's command; a docked one is left alone,
    and obstacle_floor = False leaves every command as it was."""
    env = twin.make_env("normal", n_drones=4)
    env.reset(seed=0)
    pol = MarlPolicy("mappo", build_actor("mappo", env.obs_dim, 32))
    pol.reset(env, seed=0)
    (mast,), (top_m,) = env.oracle().map.mast_xy, env.oracle().map.mast_height_m
    x0, y0, x1, y1 = env.oracle().map.bounds
    d = env.scenario.drone
    own = env.obs_slices["own"].start
    at = [(mast[0] - 250.0, 60.0), (mast[0] - 250.0, 60.0), (mast[0] - 250.0, top_m + 10.0), (mast[0] - 20.0, 0.0)]
    obs = np.zeros((4, env.obs_dim), np.float32)
    for row, (x, agl) in enumerate(at):
        obs[row, own:own + 2] = [(x - x0) / (x1 - x0) * 2 - 1, (mast[1] - y0) / (y1 - y0) * 2 - 1]
        obs[row, own + 4] = np.clip((agl - d.min_agl_m) / (d.max_agl_m - d.min_agl_m) * 2 - 1, -1, 1)
    obs[3, env.obs_codec.slices["own"].start + 11] = 1.0  # docked
    act = np.array([[0.6, 0, -0.5, 1, 1], [-0.6, 0, -0.5, 1, 1], [0.6, 0, 0.0, 1, 1], [0.6, 0, 0.0, 1, 1]], np.float32)
    np.testing.assert_allclose(env.obs_codec.own_agl_m(obs[:3]), [60.0, 60.0, top_m + 10.0], atol=0.05)
    out = pol.shield(obs, act)
    assert out[0, 2] == 1.0  # 12.6 m/s toward it: the mast is 250 m ahead, within 15 s
    np.testing.assert_array_equal(out[1:], act[1:])
    pol.obstacle_floor = False
    np.testing.assert_array_equal(pol.climb_over(obs, act), act)


def test_weather_ceiling_brings_drones_down_in_storm_and_never_acts_in_clear_air():
    """storm's fog and rain bring the baselines' patrol to 60 m, so the ceiling is 68 m: a drone at 75 m
    descends at 7 / (2 max_climb) of full rate or faster, one at 90 m at full rate, one at 60 m, a docked one and
    every drone in normal keep the actor's command; weather_ceiling = False leaves every command as it was."""
    ceilings = {}
    for name in ("storm", "normal"):
        env = twin.make_env(name, n_drones=5)
        env.reset(seed=0)
        pol = MarlPolicy("mappo", build_actor("mappo", env.obs_dim, 32))
        pol.reset(env, seed=0)
        ceilings[name] = pol._ceiling_m
        d = env.scenario.drone
        own = env.obs_slices["own"].start
        obs = np.zeros((5, env.obs_dim), np.float32)
        for row, agl in enumerate((75.0, 75.0, 90.0, 60.0, 90.0)):
            obs[row, own + 4] = (agl - d.min_agl_m) / (d.max_agl_m - d.min_agl_m) * 2 - 1
        obs[4, own + 11] = 1.0  # docked
        act = np.array([[0.5, 0, 0.3, 1, 1], [0.5, 0, -1.0, 1, 1], [0.5, 0, 0.3, 1, 1], [0.5, 0, 0.3, 1, 1],
                        [0, 0, 0.3, 1, 1]], np.float32)
        out = pol.descend_under(obs, act)
        if name == "storm":
            want = -(env.obs_codec.own_agl_m(obs[:1])[0] - 68.0) / (2.0 * d.max_climb_mps)
            assert -0.7 < want < -0.4
            np.testing.assert_allclose(out[0], [0.5, 0, want, 1, 1], rtol=1e-6)
            np.testing.assert_array_equal(out[2], [0.5, 0, -1.0, 1, 1])
            np.testing.assert_array_equal(out[[1, 3, 4]], act[[1, 3, 4]])  # descending faster, below it, docked
            assert pol.shield(obs, act)[2, 2] == -1.0  # the flight-time shields include it
            pol.weather_ceiling = False
            pol.reset(env, seed=0)
            np.testing.assert_array_equal(pol.descend_under(obs, act), act)
        else:
            np.testing.assert_array_equal(out, act)
    assert ceilings == {"storm": 68.0, "normal": math.inf}


def test_qmix_rejects_a_curriculum_that_changes_swarm_size(tmp_path):
    from agents import qmix

    with pytest.raises(twin.ScenarioError, match="one swarm size"):
        train(qmix.Learner, ExperimentConfig(scenario="curriculum", total_steps=10), qmix.QMIXConfig(), tmp_path,
              progress=False)


def test_subprocess_rollouts_match_inline():
    sc = tiny_scenario()
    acts = np.random.default_rng(0).uniform(-1, 1, (15, 1, 3, 5)).astype(np.float32)
    results = []
    for sub in (False, True):
        vec = VecEnv(sc, 1, seed=5, subprocess=sub)
        try:
            frames = [vec.reset()]
            frames += [vec.step(a)[:8] for a in acts]
        finally:
            vec.close()
        results.append(frames)
    for fa, fb in zip(*results, strict=True):
        for xa, xb in zip(fa, fb, strict=True):
            np.testing.assert_array_equal(xa, xb)


def test_a_failing_env_worker_raises_its_traceback_instead_of_hanging():
    from agents.vec import WorkerError

    if (os.cpu_count() or 1) < 2:
        pytest.skip("one core: VecEnv steps every copy in this process")
    vec = VecEnv(tiny_scenario(), 2, seed=0, subprocess=True)  # copy 0 here, copy 1 in worker 0
    procs = list(vec.procs)
    try:
        vec.reset()
        with pytest.raises(WorkerError, match="worker 0 raised"):
            vec.conns[0].send(("step", np.zeros((1, 3, 2), np.float32)))  # past VecEnv's batch check: the env raises
            vec._gather()
    finally:
        vec.close()
    assert procs and not any(p.is_alive() for p in procs)


def test_a_share_raising_in_this_process_leaves_the_workers_in_step():
    """This process steps the first share itself; when that raises, the workers' answers are still
    read, so the next call gets its own answers, not the last one's."""
    if (os.cpu_count() or 1) < 2:
        pytest.skip("one core: VecEnv steps every copy in this process")
    sc, zero, one = tiny_scenario(), np.zeros((2, 3, 5), np.float32), np.zeros((1, 3, 5), np.float32)
    vec = VecEnv(sc, 2, seed=4, subprocess=True)
    refs = [VecEnv(sc, 1, seed=4, copy_offset=k) for k in (0, 1)]  # copy 0 and copy 1 alone
    try:
        vec.reset()
        vec.step(zero)
        for ref in refs:
            ref.reset()
            ref.step(one)
        real = vec.batch.step
        vec.batch.step = lambda a: (_ for _ in ()).throw(RuntimeError("share 0 broke"))
        with pytest.raises(RuntimeError, match="share 0 broke"):
            vec.step(zero)  # worker 0 moved copy 1 on; copy 0 did not
        vec.batch.step = real
        refs[1].step(one)
        got, want = vec.step(zero), [ref.step(one) for ref in refs]
        for k in (0, 1):
            for x, y in zip(got[:8], want[k][:8], strict=True):
                np.testing.assert_array_equal(x[k], y[0])
    finally:
        vec.close()


def test_vec_keeps_time_limits_apart_from_deaths_with_the_real_final_observation():
    sc = twin.apply_overrides(tiny_scenario(), max_steps=5)
    vec = VecEnv(sc, 2, seed=0)
    obs, alive, state = vec.reset()
    assert obs.shape == (2, 3, 126) and alive.all() and state.shape[0] == 2
    for _ in range(4):
        st = vec.step(np.zeros((2, 3, 5), np.float32))
        assert not st.terminated.any() and not st.truncated.any() and not any(st.infos)
        np.testing.assert_array_equal(st.next_obs, st.obs)
    st = vec.step(np.zeros((2, 3, 5), np.float32))
    assert st.truncated.all() and not st.terminated.any() and st.next_alive.all()
    assert all("episode" in i and i["episode"]["duration_s"] == 5.0 for i in st.infos)
    assert set(st.infos[0]["reward_terms"]) == set(twin.REWARD_TERMS)
    t_feature = twin.make_env(sc).obs_slices["meta"].stop - 1  # episode time, -1 at the start .. 1 at the limit
    assert np.all(st.next_obs[..., t_feature] == 1.0), "next_obs is the final observation of the episode"
    assert np.all(st.obs[..., t_feature] == -1.0), "obs is the first observation of the next episode"


def test_vec_marks_a_lost_drone_terminated():
    sc = twin.apply_overrides(tiny_scenario(), max_steps=30, **{"battery.capacity_wh": 0.1})
    vec = VecEnv(sc, 1, seed=0)
    vec.reset()
    up = np.tile(np.array([0.0, 0.0, 1.0, 1.0, 1.0], np.float32), (1, 3, 1))  # climb off the dock, scan
    st = vec.step(up)
    while not st.terminated.any() and not st.truncated.any():
        st = vec.step(up)
    assert st.terminated.any(), "drones with 0.1 Wh are lost before the time limit"
    assert not st.truncated[st.terminated].any() and not st.next_alive[st.terminated].any()


def test_gae_bootstraps_through_a_time_limit_but_not_through_a_death():
    from agents.mappo import gae

    one = torch.ones(1, 1, 1)
    zero = torch.zeros(1, 1, 1)
    boot = torch.full((1, 1, 1), 10.0)
    args = dict(rew=one, values=zero, last_val=torch.full((1, 1), 99.0), boot=boot, gamma=0.9, lam=0.95)
    truncated = gae(term=zero, trunc=one, **args)
    terminated = gae(term=one, trunc=zero, **args)
    going_on = gae(term=zero, trunc=zero, **args)
    assert truncated.item() == pytest.approx(1.0 + 0.9 * 10.0)  # r + gamma * V(final obs), not V(next episode)
    assert terminated.item() == pytest.approx(1.0)
    assert going_on.item() == pytest.approx(1.0 + 0.9 * 99.0)


def test_maddpg_target_bootstraps_through_a_time_limit_but_not_through_a_death():
    from agents import maddpg

    exp = tiny_experiment(total_steps=10)
    lr = maddpg.Learner(exp, maddpg.MADDPGConfig(), Schedule.from_arg("normal", **exp.scenario_overrides()))
    k, obs_dim = lr.cfg.k_neighbors, lr.obs_dim
    nxt = torch.rand(1, obs_dim)
    nnb_kin, nnb_obs, nok = torch.zeros(1, k, 4), torch.zeros(1, k, obs_dim), torch.zeros(1, k)
    with torch.no_grad():
        q_next = lr.critic_t(nxt, lr.actor_t(nxt), nnb_kin, torch.zeros(1, k, 5), nok)
    rew = torch.ones(1)
    at_limit = lr.td_target(rew, torch.zeros(1), nxt, nnb_kin, nnb_obs, nok)
    lost = lr.td_target(rew, torch.ones(1), nxt, nnb_kin, nnb_obs, nok)
    assert at_limit.item() == pytest.approx(1.0 + lr.cfg.gamma * q_next.item(), rel=1e-5)
    assert lost.item() == pytest.approx(1.0)


def test_qmix_target_bootstraps_through_a_time_limit_but_not_through_a_death():
    from agents import qmix

    exp = tiny_experiment(total_steps=10)
    lr = qmix.Learner(exp, qmix.QMIXConfig(), Schedule.from_arg("normal", **exp.scenario_overrides()))
    n, disc = lr.n, lr.cfg.gamma**2  # a 2-step return: bootstrap with gamma^2
    t = {"rew": torch.ones(1), "disc": torch.full((1,), disc), "next_obs": torch.rand(1, n, lr.obs_dim),
         "next_state": torch.rand(1, lr.state_dim), "next_alive": torch.ones(1, n), "terminated": torch.zeros(1)}
    with torch.no_grad():
        greedy = lr.qnet(t["next_obs"][0]).argmax(-1)
        q_next = lr.qnet_t(t["next_obs"][0]).gather(-1, greedy[:, None]).squeeze(-1)
        q_tot = lr.mixer_t(q_next[None], lr.mixer_state(t["next_state"])).item()
    assert lr.td_target(t).item() == pytest.approx(1.0 + disc * q_tot, rel=1e-5)  # truncated: bootstrapped
    assert lr.td_target({**t, "terminated": torch.ones(1)}).item() == pytest.approx(1.0)  # every drone lost


def test_qmix_n_step_returns_stop_at_the_episode_end():
    from agents.qmix import Replay

    buf = Replay(cap=8, n_envs=1, n=1, obs_dim=1, state_dim=1)
    for k, ended in enumerate([0, 0, 1, 0, 0]):
        buf.add(rew=np.array([1.0 + k]), ended=np.array([float(ended)]), next_state=np.array([[10.0 + k]]),
                terminated=np.array([0.0]))
    t = buf.sample(np.random.default_rng(0), 64, n_step=3, gamma=0.5)
    # rows are picked by start step: identify them through the return they sum
    rows = zip(t["rew"], t["disc"], t["next_state"][:, 0], strict=True)
    by_ret = {round(float(r), 4): (float(d), float(s)) for r, d, s in rows}
    assert by_ret[round(1 + 0.5 * 2 + 0.25 * 3, 4)] == (0.125, 12.0)  # from step 0: 3 rewards, then step 2's next
    assert by_ret[round(2 + 0.5 * 3, 4)] == (0.25, 12.0)  # from step 1: stops at the end of the episode (step 2)
    assert by_ret[round(3.0, 4)] == (0.5, 12.0)  # from step 2: the last step of its episode
    assert len(by_ret) == 3, "steps 3 and 4 have no 2 stored successors yet"


def test_curriculum_promotes_on_metric_and_budget():
    sched = Schedule.from_arg("curriculum", stage_budget=1000, max_stages=3)
    assert [s.name for s in sched.stages] == ["coverage", "intrusions", "wind"]
    st = sched.stage
    assert st.promote_metric == "coverage_pct" and st.scenario.swarm.n_drones == 8
    for _ in range(st.min_episodes - 1):
        sched.record({"coverage_pct": st.threshold + 1})
    assert sched.maybe_promote(10) is None
    sched.record({"coverage_pct": st.threshold + 1})
    assert sched.maybe_promote(20) == "metric" and sched.index == 1
    sched.add_steps(999)
    assert sched.maybe_promote(30) is None
    sched.add_steps(1)
    assert sched.maybe_promote(40) == "budget" and sched.stage.name == "wind"
    sched.add_steps(10**6)
    assert sched.maybe_promote(50) is None, "the last stage is kept"
    copy = Schedule.from_arg("curriculum", stage_budget=1000, max_stages=3)
    copy.load_state_dict(sched.state_dict())
    assert copy.index == 2 and [h["reason"] for h in copy.history] == ["metric", "budget"]
    single = Schedule.from_arg("normal", n_drones=4)
    assert not single.is_curriculum and single.stage.scenario.swarm.n_drones == 4
    single.record({"coverage_pct": 100.0})
    assert single.maybe_promote(1) is None and math.isinf(single.stage.threshold)


def test_shipped_policy_flies_any_swarm_size():
    for n in (4, 7):
        env = twin.make_env("normal", n_drones=n, max_steps=20)
        pol = make_policy("marl", env)
        assert pol.name == "marl" and pol.uses_global_state is False
        obs, _ = env.reset(seed=1)
        pol.reset(env, seed=1)
        acts = pol.act(obs, env)
        assert set(acts) == set(env.agents)
        assert all(a.shape == (5,) and np.all(np.abs(a) <= 1) for a in acts.values())


@pytest.mark.slow
def test_shipped_policy_patrols_like_the_strong_baseline():
    # measured (analytic sensor, normal, 500 s, seed 7): 89.5 % coverage at 79.0 m, none lost, against 87.6 %
    # for idleness with its hot-spot weight (90.1 % without it); camera, 10 seeds of normal: docs/results.md
    from agents.episode import run_episode

    got = {}
    for name in ("marl", "idleness"):
        env = twin.make_env("normal", max_steps=500, **{"sensor.kind": "analytic"})
        got[name] = run_episode(env, make_policy(name, env), seed=7)
    m, ref = got["marl"], got["idleness"]
    summary = {k: (round(m[k], 1), round(ref[k], 1)) for k in ("coverage_pct", "agl_mean_m", "drones_lost",
                                                                  "no_fly_entries", "false_alarms_per_h")}
    assert m["coverage_pct"] > ref["coverage_pct"] - 3.0, summary
    assert 60.0 < m["agl_mean_m"] < 85.0 and m["drones_lost"] == 0 and m["no_fly_entries"] == 0, summary


def test_train_cli_writes_policy_and_refuses_to_overwrite(tmp_path, capsys):
    out = tmp_path / "cli"
    args = ["train", "--algo", "mappo", "--scenario", "normal", "--drones", "3", "--episode-steps", "20",
            "--steps", "120", "--no-subprocess", "--envs", "1", "--no-progress", "--out", str(out),
            "--rollout-steps", "20", "--minibatch-size", "60", "--eval-every", "60", "--no-record"]
    for kv in ("map.length_m=800.0", "map.entry_points=[]", "map.no_fly=[]", "map.obstacles=[]"):
        args += ["--set", kv]
    assert main(args) == 0
    assert (out / "policy.pt").is_file() and (out / "checkpoints" / "last.pt").is_file()
    assert [p.name for p in (out / "tb").iterdir()] == ["mappo_normal_s0"]
    saved = checkpoint.load(out / "checkpoints" / "last.pt")["config"]
    assert saved["rollout_steps"] == 20 and saved["overrides"]["map.length_m"] == 800.0
    capsys.readouterr()
    assert main(args) == 2
    assert "already holds a run" in capsys.readouterr().err


@pytest.mark.parametrize("argv, names", [
    (["--minibatch-size", "2e3"], "--minibatch-size"),
    (["--nonsense", "1"], "--nonsense"),
    (["--algo", "qmix", "--gamma", "1.5"], "QMIXConfig.gamma"),
    (["--envs", "0"], "n_envs"),
    (["--algo", "sac"], "--algo"),
])
def test_train_cli_bad_values_exit_2_naming_the_field(tmp_path, capsys, argv, names):
    assert main(["train", *argv, "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and names in err[0], err
    assert not (tmp_path / "x").exists()


def test_train_help_lists_every_field_with_type_and_default(capsys):
    import dataclasses

    from agents.experiment import ExperimentConfig
    from agents.qmix import QMIXConfig

    with pytest.raises(SystemExit) as e:
        main(["train", "--algo", "qmix", "--help"])
    text = capsys.readouterr().out
    assert e.value.code == 0
    for f in dataclasses.fields(QMIXConfig) + dataclasses.fields(ExperimentConfig):
        if f.name != "overrides":
            assert "--" + f.name.replace("_", "-") in text, f.name
    flat = " ".join(text.split())
    assert "--batch-size INT" in flat and "--lr FLOAT" in flat and f"(default: {QMIXConfig().batch_size})" in flat


@pytest.mark.slow
def test_bc_student_flies_close_to_its_teacher(tmp_path, random_walk):
    # measured: student 43.2 %, rule patrol 45.1 %, random walk 25.0 % (18,000 samples, no DAgger);
    # from the idleness patroller 44.7 vs 45.4 % (36,000); one DAgger round made that 33.5 %
    from agents import bc

    cfg = bc.BCConfig(teacher="rule", dagger_rounds=0, epochs=30, minibatch_size=256)
    path = train(bc.Learner, tiny_experiment(total_steps=18_000), cfg, tmp_path / "bc", progress=False)
    student, _ = scores(load_checkpoint(path, twin.make_env(tiny_scenario())))
    teacher, _ = scores(make_policy("rule"))
    assert student > teacher - 6.0 and student > random_walk[0] + 12.0, (student, teacher, random_walk)


def test_mappo_critic_warmup_holds_a_warm_started_actor(tmp_path):
    from agents import bc, mappo

    exp = tiny_experiment(total_steps=360)
    warm = train(bc.Learner, exp, bc.BCConfig(epochs=1), tmp_path / "bc", progress=False)
    common = dict(rollout_steps=30, minibatch_size=90, init_actor=str(warm))
    held = train(mappo.Learner, exp, mappo.MAPPOConfig(critic_warmup_steps=10_000, **common), tmp_path / "held",
                 progress=False)
    moved = train(mappo.Learner, exp, mappo.MAPPOConfig(**common), tmp_path / "moved", progress=False)
    w0, w1, w2 = (checkpoint.load(p)["models"]["actor"] for p in (warm, held, moved))
    assert all(torch.equal(w0[k], w1[k]) for k in w0)
    assert not all(torch.equal(w0[k], w2[k]) for k in w0)


def test_bc_episodes_flown_as_one_batch_give_the_data_of_each_alone():
    from agents import bc
    from agents.marl_policy import GaussianActor

    sc = twin.make_env("normal", n_drones=3, max_steps=25, **{"sensor.kind": "analytic"}).scenario
    actor = GaussianActor(twin.make_env(sc).obs_dim, 5, 32)
    state = {k: v.clone() for k, v in actor.state_dict().items()}
    for student, p_teacher in ((None, 1.0), (state, 0.5)):  # round 0, then a DAgger round mixing student and teacher
        together = bc._episodes((sc, [4, 5, 6], "rule", student, 32, p_teacher))
        alone = [bc._episodes((sc, [seed], "rule", student, 32, p_teacher))[0] for seed in (4, 5, 6)]
        for (x, y, m), (xa, ya, ma) in zip(together, alone, strict=True):
            assert np.array_equal(x, xa) and np.array_equal(y, ya) and m == ma
        assert not np.array_equal(together[0][0], together[1][0])
    assert bc._groups([(sc, 1), (sc, 2), ("other", 3), (sc, 4)], 2) == [[(sc, 1), (sc, 2)], [("other", 3)], [(sc, 4)]]


def test_bc_with_an_unknown_teacher_exits_2_and_writes_nothing(tmp_path, capsys):
    out = tmp_path / "bc"
    assert main(["train", "--algo", "bc", "--teacher", "nope", "--drones", "3", "--episode-steps", "20",
                 "--steps", "100", "--no-subprocess", "--no-progress", "--out", str(out)]) == 2
    assert "unknown policy 'nope'" in capsys.readouterr().err and not out.exists()


def test_upwind_leash_overrides_the_actor_for_drones_short_of_headway_home():
    """marl's reach_mps shield (8 m/s by default): a drone east of the bases in a 20 m/s westerly flies west to
    its base whatever the actor says, keeping its climb, camera and radio; a drone the leash leaves free keeps
    the actor's command, and reach_mps 0 leaves every command as it was."""
    over = {"wind.mean_speed_mps": 20.0, "wind.direction_deg": 270.0, "wind.spatial_variation": 0.0,
            "wind.shear_exponent": 0.0, "sensor.kind": "analytic"}
    env = twin.make_env("normal", n_drones=2, **over)
    env.reset(seed=0)
    base = env.map.base_xy[-1]
    env.world.place(0, (base[0] + 600.0, base[1]), 80.0)
    env.world.place(1, (base[0] - 600.0, base[1]), 80.0)  # upwind of it: home is downwind
    pol = MarlPolicy("mappo", build_actor("mappo", env.obs_dim, 32))
    pol.reset(env, seed=0)
    assert pol.reach_mps == 8.0
    act = np.array([[1.0, 0.5, 0.3, 1, -1], [1.0, 0.5, 0.3, 1, 1]], np.float32)
    out = pol.leash(["drone_0", "drone_1"], act)
    np.testing.assert_allclose(out[0], [-1.0, 0.0, 0.3, 1, -1], atol=1e-6)
    np.testing.assert_array_equal(out[1], act[1])
    pol.reach_mps = 0.0
    np.testing.assert_array_equal(pol.leash(["drone_0", "drone_1"], act), act)
