"""The autopilot: a speed loop that reaches its command, the wind envelope, and the failsafes
that override the policy (return, land, hold, geofence), each an event."""

import numpy as np
import pytest

import twin
from tests.conftest import place
from twin.config import ScenarioError, load_scenario
from twin.metrics import EpisodeMetrics
from twin.records import ACTIVE, LANDED_OUT

CALM = {"wind.mean_speed_mps": 0.0, "wind.gust_std_mps": 0.0, "intruders.rate_per_h": 0.0,
        "intruders.initial_count": 0, "map.obstacles": [], "map.no_fly": [], "map.jamming": [],
        "sensor.kind": "analytic", "failures.scheduled": []}


class Log:
    def __init__(self):
        self.records = []

    def on_reset(self, header):
        self.records = []

    def on_step(self, rec):
        self.records.append(rec)


def fly(env, action, steps):
    """Step with one action for every live drone; return the events and the step records of these steps."""
    k = len(env.log.records)
    for _ in range(steps):
        if not env.agents:
            break
        env.step({a: np.asarray(action, dtype=np.float32) for a in env.agents})
    recs = env.log.records[k:]
    return [e for r in recs for e in r.events], recs


def kinds(events, drone=0):
    return [e.kind for e in events if e.drone == drone]


def make(n=1, **over):
    env = twin.make_env("normal", n_drones=n, max_steps=3000, **{**CALM, **over})
    env.log = Log()
    env.add_listener(env.log)
    env.reset(seed=0)
    return env


def test_speed_loop_holds_position_in_steady_wind_and_loses_ground_beyond_top_airspeed():
    over = {"wind.direction_deg": 270.0, "wind.spatial_variation": 0.0, "wind.shear_exponent": 0.0}
    env = make(**{**over, "wind.mean_speed_mps": 12.0})
    place(env, 0, (2500.0, 600.0), 80.0)
    fly(env, [0, 0, 0, -1, -1], 20)
    assert np.abs(env.world.vel[0]).max() < 1e-3  # the P-only loop drifted several m/s here
    env = make(**{**over, "wind.mean_speed_mps": 25.0})
    place(env, 0, (2500.0, 600.0), 80.0)
    fly(env, [0, 0, 0, -1, -1], 20)
    top = env.world.autopilot.top_airspeed_mps
    assert env.world.vel[0, 0] == pytest.approx(25.0 - top, rel=0.02)  # blown east at wind - top airspeed


def test_wind_warning_when_the_mean_wind_at_the_drone_exceeds_the_envelope():
    over = {"wind.direction_deg": 270.0, "wind.spatial_variation": 0.0}
    env = make(**{**over, "wind.mean_speed_mps": 10.0})  # 13.5 m/s at 80 m by the 1/7 law: above 12.8
    place(env, 0, (2500.0, 600.0), 80.0)
    events, _ = fly(env, [0, 0, 0, -1, -1], 3)
    assert kinds(events).count("wind_warning") == 1
    assert env.world.autopilot.wind_limit_mps == pytest.approx(12.8, abs=0.1)
    env = make(**{**over, "wind.mean_speed_mps": 8.0})  # 10.8 m/s at 80 m
    place(env, 0, (2500.0, 600.0), 80.0)
    events, _ = fly(env, [0, 0, 0, -1, -1], 3)
    assert "wind_warning" not in kinds(events)


def test_low_battery_returns_home_and_docks_with_the_reserve_left():
    env = make()
    w = env.world
    base = w.map.base_xy[0]
    place(env, 0, (base[0] + 2000.0, base[1]), 80.0)
    w.battery_wh[0] = 14.0
    events, _ = fly(env, [1, 0, 0, -1, -1], 400)  # the policy keeps flying away
    k = kinds(events)
    assert "failsafe_return" in k and "dock" in k and w.status[0] == ACTIVE
    at_dock = [r for r in env.log.records if any(e.kind == "dock" for e in r.events)][0]
    assert at_dock.battery_wh[0] >= env.scenario.failsafe.critical_fraction * env.scenario.battery.capacity_wh


def test_critical_battery_lands_in_place_as_landed_out_not_crashed():
    env = make()
    place(env, 0, (2500.0, 600.0), 60.0)
    env.world.battery_wh[0] = 0.05 * 77.0
    metrics = EpisodeMetrics()
    metrics.on_reset(env.episode_header())
    events, recs = fly(env, [1, 0, 1, -1, -1], 30)
    for r in recs:
        metrics.on_step(r)
    assert kinds(events)[:2] == ["failsafe_land", "landed_out"]
    assert env.world.status[0] == LANDED_OUT
    m = metrics.summary()
    assert m["drones_landed_out"] == 1 and m["drones_lost"] == 1 and m["failsafes"] == 1


def test_a_docked_drone_below_the_low_level_stays_on_the_pad():
    env = make()
    w = env.world
    place(env, 0, tuple(w.map.base_xy[0]), 0.0)
    w.battery_wh[0] = 0.10 * 77.0
    fly(env, [0, 0, 1, -1, -1], 5)
    assert w.docked[0] and w.agl[0] < 0.5
    w.battery_wh[0] = 0.5 * 77.0
    fly(env, [0, 0, 1, -1, -1], 5)
    assert not w.docked[0] and w.agl[0] > 20.0


@pytest.mark.parametrize("action, moves", [("hold", False), ("continue", True)])
def test_data_link_loss_after_the_timeout(action, moves):
    env = make(**{"comms.command_range_m": 1.0, "failsafe.link_loss_action": action})
    place(env, 0, (2500.0, 600.0), 80.0)
    events, _ = fly(env, [0.5, 0, 0, -1, -1], 9)
    assert "link_lost" not in kinds(events)
    events, _ = fly(env, [0.5, 0, 0, -1, -1], 5)
    assert "link_lost" in kinds(events)
    assert ("failsafe_hold" in kinds(events)) == (not moves)
    fly(env, [0.5, 0, 0, -1, -1], 15)
    speed = np.linalg.norm(env.world.vel[0])
    assert (speed > 5.0) if moves else (speed < 0.5)


def test_geofence_hold_stops_outward_commands_and_lets_inward_ones_through():
    env = make()
    w = env.world
    x0 = w.map.bounds[0]
    place(env, 0, (x0 + 30.0, 600.0), 80.0)
    events, _ = fly(env, [-1, 0, 0, -1, -1], 10)
    assert kinds(events).count("geofence") == 1
    assert w.pos[0, 0] >= x0 + w.FENCE_MARGIN_M - 1e-9 and abs(w.vel[0, 0]) < 1.0
    fly(env, [1, 0, 0, -1, -1], 5)
    assert w.vel[0, 0] > 10.0


def test_geofence_return_flies_home():
    env = make(**{"failsafe.geofence_action": "return"})
    w = env.world
    place(env, 0, (w.map.bounds[0] + 30.0, 600.0), 80.0)
    events, _ = fly(env, [-1, 0, 0, -1, -1], 300)
    k = kinds(events)
    assert k.index("geofence") < k.index("failsafe_return") < k.index("dock")


def test_battery_swap_station_and_usable_fraction():
    env = make(**{"battery.swap_time_s": 60.0})
    w = env.world
    place(env, 0, tuple(w.map.base_xy[0]), 0.0)
    w.battery_wh[0] = 0.5 * 77.0
    fly(env, [0, 0, -1, -1, -1], 59)
    assert w.battery_wh[0] < 0.5 * 77.0
    fly(env, [0, 0, -1, -1, -1], 2)
    assert w.battery_wh[0] == pytest.approx(77.0, abs=0.05)
    env = make(**{"battery.usable_fraction": 0.5, "failsafe.low_battery_action": "warn",
                  "failsafe.critical_action": "warn"})
    place(env, 0, (2500.0, 600.0), 80.0)
    env.world.battery_wh[0] = 0.5 * 77.0 + 0.05
    events, _ = fly(env, [0, 0, 0, -1, -1], 5)
    assert "battery_empty" in kinds(events)


@pytest.mark.parametrize("key, value, expect", [
    ("failsafe.critical_fraction", 0.2, "critical_fraction"),
    ("failsafe.link_loss_timeout_s", 0.0, "link_loss_timeout_s"),
    ("failsafe.critical_fraction", 1.5, "critical_fraction"),
    ("failsafe.geofence_action", "crash", "geofence_action"),
])
def test_failsafe_settings_that_cannot_work_are_scenario_errors_naming_the_key(key, value, expect):
    with pytest.raises(ScenarioError, match=f"failsafe.{expect}"):
        load_scenario("normal", **{key: value})


def test_zero_command_holds_position_in_gusty_wind():
    env = make(**{"wind.mean_speed_mps": 6.0, "wind.gust_std_mps": 2.0, "wind.direction_deg": 270.0})
    place(env, 0, (2500.0, 600.0), 80.0)
    start = env.world.pos[0].copy()
    worst = 0.0
    for _ in range(120):
        fly(env, [0, 0, 0, -1, -1], 1)
        worst = max(worst, float(np.linalg.norm(env.world.pos[0] - start)))
    assert worst < 5.0  # a velocity-zero loop alone wanders with every gust


def test_failsafes_reach_the_mcap_events_topic_and_the_audit(tmp_path):
    from mcap.reader import make_reader

    from recorders import McapRecorder
    from replay import audit, read_recording

    env = make(n=3, **{"battery.initial_fraction": 0.06})
    path = tmp_path / "failsafe.mcap"
    rec = McapRecorder(path)
    env.add_listener(rec)
    env.reset(seed=0)
    events, _ = fly(env, [0, 0, 0, 1, 1], 40)
    rec.close()
    live = [e.kind for e in events if e.kind in ("failsafe_land", "landed_out", "dock")]
    assert live.count("failsafe_land") == 3  # every drone starts below the critical 7 %
    with open(path, "rb") as f:
        logged = [msg.data for _, ch, msg in make_reader(f).iter_messages() if ch.topic == "/events"]
    assert sum(b"failsafe_land" in d for d in logged) == 3
    report = audit(read_recording(path))
    assert [f["kind"] for f in report["failsafes"]].count("failsafe_land") == 3


def test_a_drone_that_lands_at_critical_on_a_pad_docks_charges_and_flies_again():
    env = make()
    w = env.world
    place(env, 0, tuple(w.map.base_xy[0]), 20.0)
    w.battery_wh[0] = 0.05 * 77.0
    events, _ = fly(env, [0, 0, 1, -1, -1], 10)
    assert kinds(events)[:2] == ["failsafe_land", "dock"] and w.status[0] == ACTIVE
    w.battery_wh[0] = 0.5 * 77.0  # charged
    fly(env, [0, 0, 1, -1, -1], 5)
    assert not w.docked[0] and w.agl[0] > 20.0


@pytest.mark.parametrize("radius_m", [0.0, 50.0])
def test_a_drone_flying_home_passes_under_a_hovering_one_in_its_way(radius_m):
    """Drone 0 flies home on low battery along the line where drone 1 hovers at the same altitude: with
    the traffic rule off they collide; on, drone 0 (the lower index at equal altitude) descends to pass
    the separation below drone 1 and docks, and drone 1, flying itself, never moves off its altitude."""
    env = make(n=2, **{"failsafe.traffic_radius_m": radius_m})
    w = env.world
    base = w.map.base_xy[0]
    at = np.array([[base[0] + 800.0, base[1]], [base[0] + 400.0, base[1]]])
    elev = w.map.elevation_at(at)
    place(env, 0, at[0], 80.0)
    place(env, 1, at[1], 80.0 + elev[0] - elev[1])  # the same altitude above sea level
    w.battery_wh[0] = 9.0  # home in half a minute
    events, recs = fly(env, [0, 0, 0, -1, -1], 200)
    crashes = {e.drone for e in events if e.kind == "crash"}
    if radius_m == 0.0:
        assert crashes == {0, 1}
        return
    assert not crashes and "dock" in kinds(events, 0)
    passing = [r for r in recs if abs(r.pos_m[0, 0] - r.pos_m[1, 0]) < 30.0]  # 14 m a step
    assert passing and all(r.alt_msl_m[1] - r.alt_msl_m[0] >= env.scenario.failsafe.traffic_separation_m - 1e-6
                           for r in passing)
    assert max(abs(r.alt_msl_m[1] - recs[0].alt_msl_m[1]) for r in recs) < 1e-6


def test_the_oracle_carries_each_drones_own_return_estimate():
    """``env.oracle()``'s home_* fields are the return leg the low-battery failsafe flies from where the drone
    is: in still air one of its leg airspeeds to the nearest base, faster with a tailwind home, slower into a
    headwind, and no base at all (inf energy, 0 m/s) into a headwind beyond the top airspeed."""
    over = {"wind.spatial_variation": 0.0, "wind.shear_exponent": 0.0, "wind.gust_std_mps": 0.0}
    seen = {}
    for name, wind in (("still", (0.0, 270.0)), ("tail", (6.0, 90.0)), ("head", (6.0, 270.0)),
                       ("beyond", (25.0, 270.0))):
        env = make(**over, **{"wind.mean_speed_mps": wind[0], "wind.direction_deg": wind[1]})
        w, ap = env.world, env.world.autopilot
        base = w.map.base_xy[-1]
        place(env, 0, (base[0] + 1000.0, base[1]), 80.0)  # east of the easternmost base: home is west
        o = env.oracle()
        seen[name] = (int(o.home_base[0]), float(o.home_energy_wh[0]), float(o.home_ground_speed_mps[0]))
        e, g = ap.return_legs(w.pos, w.agl, w.wind.mean_at(w.pos, w.agl))
        if name != "beyond":
            assert seen[name][1] == e[0].min() and seen[name][2] == g[0, np.argmin(e[0])]
    last = len(env.world.map.base_xy) - 1
    assert seen["still"][0] == last and seen["still"][2] in env.world.autopilot.leg_airspeed_mps  # its airspeed
    assert seen["tail"][2] > seen["still"][2] > seen["head"][2] > 0.0
    assert seen["tail"][1] < seen["still"][1] < seen["head"][1] < np.inf
    assert seen["beyond"][1:] == (np.inf, 0.0)
