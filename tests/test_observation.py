"""The observation codec: what the env encodes, policies decode back to the drone's state."""

import numpy as np
import pytest

import twin
from agents.baselines import FlightParams, lane_spacing_m
from agents.central import CentralControl
from tests.conftest import random_actions


def test_encode_then_decode_returns_the_drone_state():
    env = twin.make_env("normal", n_drones=4)
    c = env.obs_codec
    assert (c.dim, c.slices) == (env.obs_dim, env.obs_slices)
    x0, y0, x1, y1 = env.map.bounds
    pos = np.array([[x0 + 1234.5, y0 + 678.0], [x1 - 10.0, y1 - 250.0]])
    cap = env.scenario.battery.capacity_wh
    own = c.encode_own(pos, np.zeros((2, 2)), np.array([80.0, 100.0]), np.array([0.25, 1.0]) * cap,
                       np.zeros((2, 2)), np.zeros(2), np.zeros(2), np.zeros(2, bool), np.array([False, True]))
    dxy = np.array([[[30.0, -40.0], [-5.0, 2.0]], [[0.0, 0.0], [0.0, 0.0]]])
    nbr = c.encode_neighbors(dxy, np.array([[12.0, -3.0], [0.0, 0.0]]), np.full((2, 2), 0.5 * cap),
                             np.array([[True, True], [False, False]]))
    thr = c.encode_threats(np.zeros((2, 0, 2)), np.zeros((2, 0)), np.zeros((2, 0), bool))
    patch = np.zeros((2, c.slices["patch"].stop - c.slices["patch"].start))
    summary = np.zeros((2, c.slices["summary"].stop - c.slices["summary"].start))
    obs = c.assemble(own, patch, summary, nbr, thr, c.encode_meta(np.array([0, 3]), 4, 4, 0))
    assert obs.shape == (2, c.dim) and obs.dtype == np.float32
    np.testing.assert_allclose(c.own_xy_m(obs), pos, atol=0.05)  # float32 over the map
    np.testing.assert_allclose(c.battery_frac(obs), [0.25, 1.0], atol=1e-6)
    np.testing.assert_array_equal(c.docked(obs), [False, True])
    np.testing.assert_allclose(c.agent_index_feature(obs), [-1.0, 1.0])
    d_xy, d_alt, batt, present = c.neighbors(obs)
    assert d_xy.shape == (2, c.n_neighbors, 2)
    np.testing.assert_allclose(d_xy[0, :2], dxy[0], atol=1e-3)
    np.testing.assert_allclose(d_alt[0, :2], [12.0, -3.0], atol=1e-4)
    np.testing.assert_allclose(batt[0, :2], 0.5, atol=1e-6)
    np.testing.assert_array_equal(present[:, :2], [[True, True], [False, False]])
    assert not present[:, 2:].any()


def test_env_observations_decode_to_the_world_state():
    env = twin.make_env("normal", n_drones=6, max_steps=40)
    obs, _ = env.reset(seed=0)
    rng = np.random.default_rng(0)
    for _ in range(10):
        obs, *_ = env.step(random_actions(env, rng))
    c, w = env.obs_codec, env.world
    idx = [env.agent_index[a] for a in obs]
    x = np.stack(list(obs.values()))
    np.testing.assert_allclose(c.own_xy_m(x), w.pos[idx], atol=0.05)
    np.testing.assert_allclose(c.battery_frac(x), w.battery_wh[idx] / env.scenario.battery.capacity_wh, atol=1e-6)
    d_xy, d_alt, _, present = c.neighbors(x)
    heard = 0
    for row, i in enumerate(idx):
        for k, j in enumerate(w.nbr[i][: c.n_neighbors]):
            assert present[row, k] == (j >= 0)
            if j >= 0:
                heard += 1
                np.testing.assert_allclose(d_xy[row, k], w.pos[j] - w.pos[i], atol=0.01)
                np.testing.assert_allclose(d_alt[row, k], w.alt_msl[j] - w.alt_msl[i], atol=0.01)
    assert heard > 0


def test_lane_spacing_follows_the_sensor_fov():
    fp = FlightParams()
    assert lane_spacing_m(fp.patrol_agl_m, 70.0) == pytest.approx(2 * 80.0 * np.tan(np.deg2rad(35.0)), rel=1e-12)
    assert lane_spacing_m(fp.patrol_agl_m, 90.0) == pytest.approx(160.0)
    env = twin.make_env("normal", n_drones=4, **{"sensor.fov_deg": 90.0})
    env.reset(seed=0)
    pol = CentralControl()
    pol.reset(env)
    assert pol.spacing_m == pytest.approx(2 * env.world.coverage.half_width_m(np.array([80.0]))[0])
    assert pol.spacing_m == pytest.approx(160.0)
