"""Physics, energy, altitude, collisions, losses and recharge, with numbers."""

import math

import numpy as np
import pytest

import twin
from tests.conftest import place
from twin.config import DroneConfig
from twin.energy import AIR_DENSITY_KGPM3, GRAVITY_MPS2, RotorPowerModel
from twin.records import DRONE_STATUS

CALM = {"wind.mean_speed_mps": 0.0, "wind.gust_std_mps": 0.0, "intruders.rate_per_h": 0.0,
        "intruders.initial_count": 0, "map.obstacles": [], "map.no_fly": []}


def hold(env, **per_agent):
    return {a: per_agent.get(a, np.zeros(5, dtype=np.float32)) for a in env.agents}


def test_zeng_model_hover_matches_hand_computation():
    d = DroneConfig()
    m = RotorPowerModel.from_config(d)
    area = 4 * math.pi * 0.12**2
    w = 0.915 * GRAVITY_MPS2
    p0 = 0.012 / 8 * AIR_DENSITY_KGPM3 * 0.1 * area * (690 * 0.12) ** 3
    pi = 1.1 * w**1.5 / math.sqrt(2 * AIR_DENSITY_KGPM3 * area)
    assert m.shaft_power_w(0.0) == pytest.approx(p0 + pi, rel=1e-9)
    assert m.hover_power_w == pytest.approx((p0 + pi) / 0.58 + 4.0, rel=1e-9)
    # the U-shaped power curve: forward flight at ~10 m/s is cheaper than hover
    assert m.battery_power_w(10.0) < m.hover_power_w < m.battery_power_w(21.0)


def test_induced_power_stays_finite_at_extreme_airspeed():
    m = RotorPowerModel.from_config(DroneConfig())
    v = np.geomspace(1.0, 1e6, 2000)  # rounding made the induced term's radicand negative from ~5e4 m/s
    p = m.shaft_power_w(v)
    assert np.isfinite(p).all() and (p > 0).all() and (np.diff(p[v > 30]) > 0).all()


def test_endurance_and_speed_within_20pct_of_mavic3e_spec():
    d = DroneConfig()
    m = RotorPowerModel.from_config(d)
    hover_min = m.endurance_s(77.0) / 60
    assert hover_min == pytest.approx(42.0, rel=0.2)  # spec: 42 min max hover
    top = math.sqrt(d.mass_kg * GRAVITY_MPS2 * math.tan(math.radians(d.max_tilt_deg)) / m.parasite_coeff)
    assert top == pytest.approx(21.0, rel=0.2)  # spec: 21 m/s max speed


def test_battery_drain_in_env_equals_power_model():
    env = twin.make_env("normal", n_drones=1, max_steps=100, **CALM)
    env.reset(seed=0)
    place(env, 0, (1500.0, 600.0), 80.0)
    b0 = env.world.battery_wh[0]
    for _ in range(60):
        env.step(hold(env))
    used = b0 - env.world.battery_wh[0]
    assert used == pytest.approx(env.world.power.hover_power_w * 60 / 3600, rel=1e-3)


def test_climb_limits_hold():
    env = twin.make_env("normal", n_drones=1, max_steps=200, **CALM)
    env.reset(seed=0)
    place(env, 0, (1200.0, 500.0), 80.0)
    d = env.scenario.drone
    agl = [env.world.agl[0]]
    for _ in range(30):
        env.step(hold(env, drone_0=np.array([0.3, 0, 1, 0, 0], dtype=np.float32)))
        agl.append(env.world.agl[0])
    climb = np.diff(np.array(agl) + 0)  # per 1 s step
    assert max(agl) <= d.max_agl_m + 1e-6
    assert max(agl) == pytest.approx(d.max_agl_m, abs=0.5)
    assert climb.max() <= d.max_climb_mps * env.scenario.episode.control_dt_s + 2.0  # terrain slope margin
    for _ in range(40):
        env.step(hold(env, drone_0=np.array([0.3, 0, -1, 0, 0], dtype=np.float32)))
        assert env.world.agl[0] >= d.min_agl_m - 1.0
    assert env.world.agl[0] == pytest.approx(d.min_agl_m, abs=1.0)


def _head_on(same_altitude: bool):
    env = twin.make_env("normal", n_drones=2, max_steps=100, **{**CALM, "map.terrain_relief_m": 0.0})
    env.reset(seed=0)
    place(env, 0, (1500.0, 600.0), 60.0)
    place(env, 1, (1540.0, 600.0), 60.0 if same_altitude else 70.0)
    east, west = np.array([0.5, 0, 0, 0, 0], np.float32), np.array([-0.5, 0, 0, 0, 0], np.float32)
    for _ in range(10):
        _, _, term, _, _ = env.step(hold(env, drone_0=east, drone_1=west))
        if any(term.values()):
            break
    return env


def test_altitude_separated_drones_do_not_collide():
    env = _head_on(same_altitude=False)
    assert env.agents == ["drone_0", "drone_1"]
    assert env.world.pos[0, 0] > env.world.pos[1, 0]  # they passed through each other's track


def test_drones_at_same_altitude_crash():
    env = _head_on(same_altitude=True)
    assert env.agents == []
    assert list(env.world.status) == [3, 3]  # crashed


def test_obstacle_below_its_height_is_a_crash_above_is_not():
    for agl, survives in ((40.0, False), (90.0, True)):
        env = twin.make_env("normal", n_drones=1, max_steps=100, **{**CALM, "map.obstacles": [
            {"kind": "mast", "points": [[1600.0, 600.0]], "radius_m": 5.0, "height_m": 70.0}],
            "drone.min_agl_m": 30.0})
        env.reset(seed=0)
        place(env, 0, (1560.0, 600.0), agl)
        for _ in range(8):
            if env.agents:
                env.step(hold(env, drone_0=np.array([0.4, 0, 0, 0, 0], np.float32)))
        assert (env.agents == ["drone_0"]) == survives


def test_scheduled_failure_removes_20_percent():
    env = twin.make_env(
        "agent_loss",
        n_drones=10,
        max_steps=100,
        **{"failures.scheduled": [{"time_s": 30.0, "fraction": 0.2}], "failures.random_rate_per_h": 0.0},
    )
    env.reset(seed=1)
    for step in range(1, 40):
        _, _, term, _, infos = env.step(hold(env))
        if step < 30:
            assert not any(term.values())
        elif step == 30:
            gone = [a for a, t in term.items() if t]
            assert len(gone) == 2
            assert all(DRONE_STATUS[infos[a]["status"]] == "failed" for a in gone)
            assert not set(gone) & set(env.agents)
    assert len(env.agents) == 8


def test_failures_are_counted_apart_from_the_policys_losses():
    from agents import make_policy
    from agents.episode import run_episode

    kw = {"sensor.kind": "analytic", "failures.scheduled": [{"time_s": 30.0, "fraction": 0.2}],
          "failures.random_rate_per_h": 0.0}
    env = twin.make_env("agent_loss", n_drones=10, max_steps=60, **kw, **{"battery.initial_fraction": 0.002})
    m = run_episode(env, make_policy("random", env), seed=1)
    assert m["drones_failed"] == 0.0 and m["drones_lost"] == 10.0  # every battery ran flat before the failure
    env = twin.make_env("agent_loss", n_drones=10, max_steps=60, **kw)
    m = run_episode(env, make_policy("idleness", env), seed=1)
    assert m["drones_failed"] == 2.0 and m["drones_lost"] == 2.0


def test_battery_death_removes_agent():
    env = twin.make_env("normal", n_drones=3, max_steps=100, **{**CALM, "battery.initial_fraction": 0.002})
    env.reset(seed=0)
    for i in range(3):
        place(env, i, (1000.0 + 100 * i, 600.0), 80.0)
    # 0.154 Wh at ~113 W lasts ~4.9 s
    steps = 0
    while env.agents and steps < 20:
        _, rew, term, _, infos = env.step(hold(env))
        steps += 1
    assert env.agents == []
    assert 4 <= steps <= 6
    assert all(s == 2 for s in env.world.status)  # battery_empty
    assert all(infos[a]["reward_terms"]["crash"] < 0 for a in term)


def test_recharge_at_base():
    env = twin.make_env("normal", n_drones=1, max_steps=300, **{**CALM, "battery.initial_fraction": 0.5})
    env.reset(seed=0)
    base = env.map.base_xy[0]
    place(env, 0, base, 20.0)
    for _ in range(10):
        env.step(hold(env, drone_0=np.array([0, 0, -1, 0, 0], np.float32)))
    assert env.world.docked[0]
    b0 = env.world.battery_wh[0]
    for _ in range(60):
        env.step(hold(env, drone_0=np.array([0, 0, -1, 0, 0], np.float32)))
    gained = env.world.battery_wh[0] - b0
    sc = env.scenario
    assert gained == pytest.approx((sc.battery.charge_w - sc.drone.avionics_power_w) * 60 / 3600, rel=1e-6)
    env.step(hold(env, drone_0=np.array([0, 0, 1, 0, 0], np.float32)))
    assert not env.world.docked[0]


def test_footprint_marks_expected_cells_and_counts_new():
    env = twin.make_env("normal", n_drones=1, max_steps=50, **{**CALM, "map.border_shape": "straight"})
    env.reset(seed=0)
    place(env, 0, (2010.0, 510.0), 100.0)
    _, _, _, _, infos = env.step(hold(env, drone_0=np.array([0, 0, 0, 1, 0], np.float32)))
    half = 100.0 * math.tan(math.radians(35.0))  # 70.02 m
    g = env.map.grid
    cx, cy = g.centers()
    inside = (np.abs(cx - 2010.0) <= half) & (np.abs(cy - 510.0) <= half) & env.map.corridor
    seen = env.world.coverage.last_seen == env.world.t_s
    np.testing.assert_array_equal(seen, inside)
    assert inside.sum() == 49  # 7 x 7 cells of 20 m inside a 140 m square
    rc = env.scenario.reward
    assert infos["drone_0"]["reward_terms"]["coverage"] == pytest.approx(49 * rc.w_coverage * rc.coverage_scale)


def test_comms_range_and_jamming():
    def heard(jam):
        extra = {"map.jamming": [{"center": [1500.0, 600.0], "radius_m": 400.0, "strength": 1.0}]} if jam else {}
        env = twin.make_env("normal", n_drones=3, max_steps=50, **{**CALM, **extra, "comms.base_drop_prob": 0.0,
                                                                  "comms.shadowing_std_db": 0.0})
        env.reset(seed=0)
        place(env, 0, (1500.0, 600.0), 80.0)
        place(env, 1, (1900.0, 600.0), 80.0)  # 400 m: in range
        place(env, 2, (3000.0, 600.0), 80.0)  # 1500 m: out of range
        env.step(hold(env, **{a: np.array([0, 0, 0, 0, 1], np.float32) for a in env.agents}))
        return env.world.nbr
    nbr = heard(False)
    assert set(nbr[0][nbr[0] >= 0]) == {1} and set(nbr[1][nbr[1] >= 0]) == {0}
    assert (nbr[2] < 0).all()
    nbr = heard(True)
    assert (nbr[0] < 0).all()  # drone 0 sits over the jammer: its noise floor drowns drone 1's signal
