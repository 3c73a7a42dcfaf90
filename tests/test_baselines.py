"""The classical baselines: they fly safely, cover the corridor, recharge, and obey their information limits."""

import dataclasses

import numpy as np
import pytest

import twin
from agents.baselines import FlightParams, detour, lawnmower, no_fly_boxes
from agents.central import CentralControl
from agents.episode import run_episode
from agents.idleness import IdlenessPatroller
from agents.registry import make_policy
from tests.conftest import place


class Events:
    def on_reset(self, header):
        self.kinds: dict[str, int] = {}

    def on_step(self, rec):
        for e in rec.events:
            self.kinds[e.kind] = self.kinds.get(e.kind, 0) + 1


SMALL_MAP = {  # a 1.5 km corridor, so that 4 drones can cover it within the revisit window
    "map.length_m": 1500.0,
    "map.entry_points": [{"x_m": 700.0}],
    "map.obstacles": [{"kind": "mast", "points": [[300.0, 600.0]], "height_m": 70.0}],
    "map.no_fly": [{"polygon": [[600.0, 450.0], [850.0, 450.0], [850.0, 700.0], [600.0, 700.0]]}],
}


def fly(name, seed=0, scenario="normal", **overrides):
    env = twin.make_env(scenario, **{"n_drones": 4, "max_steps": 150, **SMALL_MAP, **overrides})
    ev = Events()
    m = run_episode(env, make_policy(name, env), seed=seed, listeners=[ev])
    return m, ev.kinds


@pytest.fixture(scope="module")
def episodes():
    return {name: fly(name, max_steps=400) for name in ("random", "rule", "central", "idleness")}


@pytest.mark.parametrize("name", ["rule", "central", "idleness"])
def test_baseline_flies_safely_and_covers(episodes, name):
    m, kinds = episodes[name]
    assert m["drones_lost"] == 0
    assert kinds.get("no_fly_enter", 0) == 0
    assert m["coverage_pct"] > 55.0
    assert 75.0 <= m["agl_mean_m"] <= 95.0  # patrol altitude 80 m plus the per-drone stagger


def test_idleness_is_the_strongest_baseline(episodes):
    """On coverage, with its coverage-first setting (``entry_weight`` 0, as docs/results.md's coverage-first
    rows): measured 83.8 % against central's 68.3 (seeds 1-3: 78.7-83.7 against 68.3-69.2). Its default weighs
    the hot-spots and trades coverage for detection: 62.4 % here, below central on 3 of those 4 seeds."""
    from bordertwin.evaluation.grid import set_policy_params

    env = twin.make_env("normal", **{"n_drones": 4, "max_steps": 400, **SMALL_MAP})
    pol = make_policy("idleness", env)
    set_policy_params(pol, {"entry_weight": 0.0})
    first = run_episode(env, pol, seed=0)["coverage_pct"]
    cov = {k: m["coverage_pct"] for k, (m, _) in episodes.items()}
    assert first > max(cov["random"], cov["rule"], cov["central"], cov["idleness"]) + 5.0


@pytest.mark.parametrize("name", ["rule", "central", "idleness"])
def test_baseline_is_deterministic(name):
    a, _ = fly(name, seed=5, max_steps=60)
    b, _ = fly(name, seed=5, max_steps=60)
    assert a == b


def test_low_battery_drones_land_recharge_and_survive():
    for name in ("rule", "central", "idleness"):
        m, kinds = fly(name, n_drones=2, max_steps=220, **{"battery.initial_fraction": 0.14})
        assert kinds.get("dock", 0) == 2, name
        assert kinds.get("battery_empty", 0) == 0 and m["drones_lost"] == 0, name


def test_lawnmower_follows_the_border_and_skips_no_fly():
    env = twin.make_env("normal", n_drones=4, max_steps=10)
    m = env.map
    boxes = no_fly_boxes(m, 60.0)
    wp = lawnmower(m, 2200.0, 2700.0, 112.0, boxes)
    off = wp[:, 1] - m.border_y(wp[:, 0])
    assert off.min() > 0 and off.max() < m.depth_m
    assert not m.in_no_fly(wp).any()
    assert len(np.unique(np.round(off))) >= 8  # 1000 m deep / 112 m swath: about 9 lanes


def test_detour_goes_around_a_box():
    box = np.array([[0.0, 0.0, 10.0, 10.0]])
    p, q = np.array([-5.0, 5.0]), np.array([15.0, 5.0])
    c = detour(p, q, box)
    assert tuple(c) in {(-5.0, -5.0), (-5.0, 15.0)}
    assert (detour(p, np.array([-5.0, 20.0]), box) == [-5.0, 20.0]).all()


class JammedOrders:
    """The env, but no base-station order ever reaches a drone."""

    def __init__(self, env):
        self._env = env

    def __getattr__(self, name):
        return getattr(self._env, name)

    def oracle(self):
        o = self._env.oracle()
        return dataclasses.replace(o, command_ok=np.zeros_like(o.command_ok))


def test_central_changes_orders_only_over_working_links():
    env = twin.make_env("normal", n_drones=4, max_steps=40)
    obs, _ = env.reset(seed=0)
    pol = CentralControl()
    jammed = JammedOrders(env)
    pol.reset(jammed, seed=0)
    start = env.oracle().pos_m.copy()
    for _ in range(30):
        obs, *_ = env.step(pol.act(obs, jammed))
    assert all(r is None for r in pol.routes)  # planned, but never delivered
    assert np.linalg.norm(env.oracle().pos_m - start, axis=1).max() < 20.0  # hovering on station
    obs, _ = env.reset(seed=0)
    pol.reset(env, seed=0)
    for _ in range(30):
        obs, *_ = env.step(pol.act(obs, env))
    assert all(r is not None for r in pol.routes)
    assert np.linalg.norm(env.oracle().pos_m - start, axis=1).min() > 100.0


def test_central_replans_when_drones_are_lost():
    env = twin.make_env(
        "normal", n_drones=4, max_steps=60, **{"failures.scheduled": [{"time_s": 3.0, "fraction": 0.25}]}
    )
    obs, _ = env.reset(seed=1)
    pol = CentralControl()
    pol.reset(env, seed=1)
    obs, *_ = env.step(pol.act(obs, env))
    assert len(pol.patrol_set) == 4
    while len(env.agents) == 4:
        obs, *_ = env.step(pol.act(obs, env))
    obs, *_ = env.step(pol.act(obs, env))
    survivors = tuple(sorted(int(a.split("_")[1]) for a in env.agents))
    assert pol.patrol_set == survivors and len(survivors) == 3
    for i in survivors:
        route = pol.pending[i] or pol.routes[i]
        assert np.ptp(route.wp[:, 0]) > 5000.0 / 4  # each survivor's segment grew from a quarter to a third


def test_idleness_region_shrinks_with_neighbours_and_regrows_when_they_vanish():
    env = twin.make_env("normal", n_drones=4, max_steps=20)
    obs, _ = env.reset(seed=0)
    pol = IdlenessPatroller()
    pol.reset(env, seed=0)
    o = env.oracle()
    alone, _ = pol._region(0, o)
    pol.heard_t[0, 1] = o.t_s
    pol.heard_xy[0, 1] = o.pos_m[0] + np.array([500.0, 0.0])
    shared, _ = pol._region(0, o)
    assert len(shared) < len(alone) == len(pol.cells)
    pol.heard_t[0, 1] = o.t_s - pol.params.forget_s - 1.0
    again, _ = pol._region(0, o)
    assert len(again) == len(alone)


def test_idleness_uses_only_its_own_knowledge_row():
    env = twin.make_env("normal", n_drones=4, max_steps=20)
    obs, _ = env.reset(seed=0)
    pol = IdlenessPatroller()
    pol.reset(env, seed=0)
    for _ in range(5):
        obs, *_ = env.step(pol.act(obs, env))
    o = env.oracle()
    k0 = pol._choose(0, o)
    scrambled = o.knowledge_last_seen.copy()
    scrambled[1:] = o.t_s  # everyone else "saw everything": must not change drone 0's choice
    o2 = dataclasses.replace(o, knowledge_last_seen=scrambled, coverage_last_seen=np.zeros_like(o.coverage_last_seen))
    assert pol._choose(0, o2) == k0


def test_flight_params_default_to_min_power_speed():
    env = twin.make_env("normal", n_drones=2, max_steps=5)
    env.reset(seed=0)
    from agents.baselines import Pilot
    assert Pilot(env, FlightParams()).speed_mps == pytest.approx(env.cruise_speed_mps)
    assert Pilot(env, FlightParams(speed_mps=12.0)).speed_mps == 12.0


def _with_track(o, xy, state="tentative", known_by=(0, 1)):
    from twin.records import TRACK_STATES

    known = np.zeros((len(o.alive), 1), dtype=bool)
    known[list(known_by), 0] = True
    return dataclasses.replace(o, track_id=np.array([7]), track_xy=np.array([xy], dtype=float),
                               track_state=np.array([TRACK_STATES.index(state)], dtype=np.int8), track_known=known)


def test_active_confirmation_sends_the_nearest_drone_down_over_a_tentative_track():
    from agents.baselines import Pilot

    env = twin.make_env("normal", n_drones=3)
    env.reset(seed=0)
    o = env.oracle()
    o = dataclasses.replace(o, pos_m=np.array([[1000.0, 500.0], [1400.0, 500.0], [1200.0, 500.0]]),
                            agl_m=np.full(3, 80.0), neighbors=np.array([[1, 2, -1], [0, 2, -1], [0, 1, -1]]))
    pilot = Pilot(env, FlightParams(confirm_radius_m=300.0, confirm_agl_m=50.0, confirm_dwell_s=30.0))
    track = _with_track(o, (1050.0, 560.0), known_by=(0, 1))
    look = pilot.confirming(0, track)
    assert look is not None and look[0] > 0 and look[1] > 0 and look[2] < 0  # toward it, descending, camera on
    assert look[3] > 0
    assert pilot.confirming(1, track) is None  # a peer it hears (drone 0) is nearer
    assert pilot.confirming(2, track) is None  # does not know the track
    assert pilot.confirming(0, _with_track(o, (1050.0, 560.0), state="confirmed")) is None
    assert pilot.confirming(0, _with_track(o, (1500.0, 900.0))) is None  # beyond confirm_radius_m
    later = dataclasses.replace(track, t_s=track.t_s + 31.0)
    assert pilot.confirming(0, later) is None  # gave it up after confirm_dwell_s
    off = Pilot(env, FlightParams(confirm=False))
    assert off.confirming(0, track) is None


def test_active_confirmation_stays_above_a_mast_near_the_drone_or_the_track():
    from agents.baselines import OBSTACLE_CLEARANCE_M, OBSTACLE_NEAR_M, Pilot

    env = twin.make_env("normal", n_drones=3)
    env.reset(seed=0)
    o = env.oracle()
    (mast,), (top_m,) = o.map.mast_xy, o.map.mast_height_m  # normal's 70 m mast
    pilot = Pilot(env, FlightParams(confirm_agl_m=50.0))
    assert pilot.obstacles.floor_agl_m(mast + [300.0, 0.0]) == 0.0
    floor = pilot.obstacles.floor_agl_m(mast + [300.0, 0.0], mast + [OBSTACLE_NEAR_M, 0.0])
    assert floor == top_m + OBSTACLE_CLEARANCE_M
    o = dataclasses.replace(o, pos_m=np.array([mast + [250.0, 0.0], [4000.0, 900.0], [4200.0, 900.0]]),
                            agl_m=np.full(3, top_m + OBSTACLE_CLEARANCE_M), neighbors=np.full((3, 3), -1))
    near = pilot.confirming(0, _with_track(o, mast + [20.0, 10.0], known_by=(0,)))
    far = pilot.confirming(0, _with_track(o, mast + [250.0, 150.0], known_by=(0,)))
    assert near[2] == 0.0 and near[0] < 0  # toward the track by the mast, holding the height over its top
    assert far[2] < 0  # away from masts it descends to confirm_agl_m


def test_obstacle_floor_covers_masts_and_ridges_along_the_way():
    """A segment that passes a mast or crosses a ridge gets its top plus the clearance; one that stays
    OBSTACLE_NEAR_M beyond them, nothing. normal's ridge runs (3900, 650)-(4300, 800), 45 m, radius 10 m."""
    from agents.baselines import OBSTACLE_CLEARANCE_M, OBSTACLE_NEAR_M, Pilot

    env = twin.make_env("normal", n_drones=3)
    env.reset(seed=0)
    pilot = Pilot(env, FlightParams())
    (mast,), (top_m,) = env.oracle().map.mast_xy, env.oracle().map.mast_height_m
    side = mast + [0.0, 6.0 + OBSTACLE_NEAR_M + 1.0]
    assert pilot.obstacles.floor_agl_m(side - [500.0, 0.0], side + [500.0, 0.0]) == 0.0  # passes 107 m off it
    assert pilot.obstacles.floor_agl_m(side - [500.0, 50.0], side + [500.0, -50.0]) == top_m + OBSTACLE_CLEARANCE_M
    crossing = pilot.obstacles.floor_agl_m(np.array([4100.0, 500.0]), np.array([4100.0, 1000.0]))
    assert crossing == 45.0 + OBSTACLE_CLEARANCE_M  # crosses the ridge, both ends far from it
    assert pilot.obstacles.floor_agl_m(np.array([4100.0, 300.0]), np.array([4100.0, 500.0])) == 0.0


def test_a_patrol_below_a_mast_climbs_over_it_instead_of_crashing():
    """storm's weather height (60 m) is below normal's 70 m mast: a drone sent across the mast climbs before it
    and is not lost; without the obstacle floor the same flight hits the mast."""
    import agents.baselines as baselines

    def fly_across(floor: bool) -> tuple[float, bool]:
        env = twin.make_env("storm", n_drones=1, **{"wind.mean_speed_mps": 0.0, "wind.gust_std_mps": 0.0})
        env.reset(seed=0)
        pilot = baselines.Pilot(env, FlightParams(speed_mps=12.0))
        if not floor:
            pilot.obstacles = dataclasses.replace(pilot.obstacles, top_m=np.zeros(0))
        mast = env.oracle().map.mast_xy[0]
        place(env, 0, mast - [400.0, 0.0], 60.0)
        highest = 0.0
        for _ in range(80):
            o = env.oracle()
            if not o.alive[0]:
                return highest, False
            highest = max(highest, float(o.agl_m[0]) if abs(o.pos_m[0, 0] - mast[0]) < 10 else 0.0)
            env.step({env.agents[0]: pilot.goto(0, o, mast + [400.0, 0.0])})
        return highest, bool(env.oracle().alive[0])

    assert baselines.patrol_height_m(FlightParams(), twin.load_scenario("storm")) == 60.0
    over_m, alive = fly_across(floor=True)
    assert alive and over_m >= 70.0 + 0.5 * baselines.OBSTACLE_CLEARANCE_M
    assert fly_across(floor=False)[1] is False


def test_idleness_border_weight_pulls_targets_towards_the_border():
    """All cells equally stale, no hot-spot weight: without border weight the drone takes a cell near itself, with
    it a cell at the border (whose idleness counts 1 + border_weight times there, falling off as exp(-depth /
    band))."""
    from agents.idleness import IdlenessParams

    env = twin.make_env("normal", n_drones=4, max_steps=20)
    env.reset(seed=0)
    o = env.oracle()
    stale = dataclasses.replace(o, knowledge_last_seen=np.full_like(o.knowledge_last_seen, o.t_s - 200.0))
    depth = {}
    for w in (0.0, 3.0):
        pol = IdlenessPatroller(IdlenessParams(border_weight=w, entry_weight=0.0))
        pol.reset(env, seed=0)
        xy = pol.centers[pol._choose(0, stale)]
        depth[w] = float(xy[1] - pol.pilot.map.border_y(xy[0]))
        d = np.maximum(pol.centers[:, 1] - pol.pilot.map.border_y(pol.centers[:, 0]), 0.0)
        np.testing.assert_allclose(pol.weight, 1.0 + w * np.exp(-d / 250.0))
    base_depth = float(o.pos_m[0, 1] - env.map.border_y(o.pos_m[0, 0]))
    assert depth[3.0] < 120.0 < base_depth - 200.0 and abs(depth[0.0] - base_depth) < 120.0, (depth, base_depth)


def test_idleness_entry_weight_follows_the_hot_spots():
    """entry_weight adds a bump at each of the map's crossing hot-spots, mixed by their weights and scaled to
    entry_weight at the busiest; with every cell equally stale the drone's target moves to a border cell near a
    hot-spot."""
    from agents.idleness import IdlenessParams

    env = twin.make_env("normal", n_drones=4, max_steps=20)
    env.reset(seed=0)
    o = env.oracle()
    m = env.map
    stale = dataclasses.replace(o, knowledge_last_seen=np.full_like(o.knowledge_last_seen, o.t_s - 200.0))
    pol = IdlenessPatroller(IdlenessParams(entry_weight=4.0, entry_spread_m=100.0))
    pol.reset(env, seed=0)
    x, y = pol.centers[:, 0], pol.centers[:, 1]
    depth = np.maximum(y - m.border_y(x), 0.0)
    hot = np.exp(-0.5 * ((x[:, None] - m.entry_x_m[None]) / 100.0) ** 2) @ m.entry_weight
    np.testing.assert_allclose(pol.weight, 1.0 + 4.0 * hot / hot.max() * np.exp(-depth / 250.0))
    busiest = m.entry_x_m[np.argmax(m.entry_weight)]
    at_border = depth < o.knowledge_grid.cell_m
    near_busiest = at_border & (np.abs(x - busiest) <= o.knowledge_grid.cell_m)
    assert near_busiest.any() and pol.weight[near_busiest].min() > 3.5  # 1 + 4 exp(-depth / band) h(x)
    far = at_border & (np.abs(x[:, None] - m.entry_x_m[None]).min(1) > 500.0)
    assert far.any() and pol.weight[far].max() < 1.01  # away from every hot-spot it is plain idleness
    xy = pol.centers[pol._choose(0, stale)]
    gap = np.abs(xy[0] - m.entry_x_m).min()
    assert xy[1] - m.border_y(xy[0]) < 120.0 and gap < 200.0, (xy, gap)


def test_patrol_height_comes_down_in_fog():
    """weather_agl: patrol_agl_m scaled by the best confirming height in this weather over that in clear air,
    in 10-m steps: as set in normal's clear air (80 m, or 100 m when set so), 80 m as 60 m in storm's fog and
    rain, lower in thicker fog, never higher in clearer air; off, the configured height."""
    from agents.baselines import FlightParams, Pilot, best_confirm_agl_m, patrol_height_m

    normal, storm = (twin.make_env(s, n_drones=4, max_steps=20) for s in ("normal", "storm"))
    fp = FlightParams()
    assert best_confirm_agl_m(normal.scenario) == 78.5 and best_confirm_agl_m(storm.scenario) == 58.5
    assert patrol_height_m(fp, normal.scenario) == 80.0 and patrol_height_m(fp, storm.scenario) == 60.0
    assert patrol_height_m(dataclasses.replace(fp, weather_agl=False), storm.scenario) == 80.0
    assert patrol_height_m(dataclasses.replace(fp, patrol_agl_m=100.0), normal.scenario) == 100.0
    assert patrol_height_m(dataclasses.replace(fp, patrol_agl_m=100.0), storm.scenario) == 70.0
    heights = []
    for vis in (20_000.0, 10_000.0, 2_000.0, 800.0, 300.0):
        weather = dataclasses.replace(normal.scenario.weather, visibility_m=vis)
        heights.append(patrol_height_m(fp, dataclasses.replace(normal.scenario, weather=weather)))
    assert heights == sorted(heights, reverse=True) and heights[:2] == [80.0, 80.0] and heights[-1] < 60.0, heights
    storm.reset(seed=0)
    pilot = Pilot(storm, fp)
    assert pilot.patrol_agl_m == 60.0 and pilot.agl_m.min() == 60.0


def _leash_view(ground_mps, docked=(False, False, False, False), alive=(True, True, True, True),
                home_wh=(40.0, 40.0, 40.0, 40.0)):
    from types import SimpleNamespace
    env = twin.make_env("normal", n_drones=4, **{"sensor.kind": "analytic"})
    base = env.map.base_xy[0]
    pos = base + np.array([[1000.0, 0.0], [0.0, 600.0], [4.0, 0.0], [-800.0, 0.0]])
    return SimpleNamespace(map=SimpleNamespace(base_xy=env.map.base_xy.copy(), no_fly_polygons=env.map.no_fly_polygons),
                           pos_m=pos, alive=np.array(alive), docked=np.array(docked),
                           home_base=np.zeros(4, dtype=np.int64), home_ground_speed_mps=np.array(ground_mps),
                           home_energy_wh=np.array(home_wh), battery_wh=np.full(4, 70.0), battery_floor_wh=10.0), base


def test_upwind_leash_heads_drones_home_while_their_way_home_makes_too_little_headway():
    """Held: airborne drones whose way home makes less than reach_mps and needs more than a quarter of their 60 Wh
    above the floor, flown toward that base at full speed, slowing to half the distance a second over the last
    metres; free: the others, a slow but short way home, the docked, the lost, and everyone at reach_mps 0."""
    from agents.baselines import upwind_leash_mps
    o, base = _leash_view([3.0, 3.0, 3.0, 9.0])
    v = upwind_leash_mps(o, np.arange(4), 8.0, 21.0)
    np.testing.assert_allclose(v[0], [-21.0, 0.0])
    np.testing.assert_allclose(v[1], [0.0, -21.0])
    np.testing.assert_allclose(v[2], [-2.0, 0.0])  # 4 m from the base
    assert np.isnan(v[3]).all()
    np.testing.assert_allclose(upwind_leash_mps(o, np.array([1]), 8.0, 21.0), v[1:2])
    assert np.isnan(upwind_leash_mps(o, np.arange(4), 0.0, 21.0)).all()
    o, _ = _leash_view([3.0] * 4, home_wh=(16.0, 14.0, np.inf, 31.0))  # the default share: a quarter of 60 Wh
    held = ~np.isnan(upwind_leash_mps(o, np.arange(4), 8.0, 21.0)[:, 0])
    np.testing.assert_array_equal(held, [True, False, True, True])
    held = ~np.isnan(upwind_leash_mps(o, np.arange(4), 8.0, 21.0, share=0.5)[:, 0])
    np.testing.assert_array_equal(held, [False, False, True, True])
    o, _ = _leash_view([3.0] * 4, docked=(True, False, False, False), alive=(True, False, True, True))
    v = upwind_leash_mps(o, np.arange(4), 8.0, 21.0)
    assert np.isnan(v[:2]).all() and not np.isnan(v[2:]).any()


def test_upwind_leash_flies_around_no_fly_zones_in_the_way():
    """With no-fly boxes, a held drone whose straight way home crosses one heads for a corner of it (still at
    full speed); without them it flies straight."""
    from agents.baselines import upwind_leash_mps
    o, _ = _leash_view([3.0] * 4)
    box = no_fly_boxes(o.map, 0.0)[0]  # normal's zone
    o.pos_m[0] = (box[0] - 200.0, 0.5 * (box[1] + box[3]))  # west of it, its base due east beyond it
    o.map.base_xy[0] = (box[2] + 800.0, o.pos_m[0][1])
    straight = upwind_leash_mps(o, np.array([0]), 8.0, 21.0)[0]
    around = upwind_leash_mps(o, np.array([0]), 8.0, 21.0, (no_fly_boxes(o.map, 30.0), no_fly_boxes(o.map, 0.0)))[0]
    np.testing.assert_allclose(straight, [21.0, 0.0])
    assert np.hypot(*around) == pytest.approx(21.0) and abs(around[1]) > 5.0  # toward a corner, north or south


def test_a_baseline_with_the_leash_turns_upwind_and_without_it_patrols_on():
    """FlightParams.reach_mps (off by default): in a 20 m/s wind beyond what the way home can beat, a patrolling
    drone east of the bases flies west to them, above the masts, camera on; with 0 its pilot leaves it be."""
    over = {"wind.mean_speed_mps": 20.0, "wind.direction_deg": 270.0, "wind.spatial_variation": 0.0,
            "wind.shear_exponent": 0.0, "sensor.kind": "analytic"}
    env = twin.make_env("normal", n_drones=2, **over)
    env.reset(seed=0)
    base = env.map.base_xy[-1]
    place(env, 0, (base[0] + 600.0, base[1]), 80.0)
    for reach, held in ((8.0, True), (0.0, False)):
        pol = IdlenessPatroller()
        pol.params.flight = dataclasses.replace(pol.params.flight, reach_mps=reach)
        pol.reset(env, seed=0)
        o = env.oracle()
        assert o.home_ground_speed_mps[0] < 8.0
        a = pol.pilot.maybe_home(0, o)
        if held:
            assert a[0] == pytest.approx(-1.0) and abs(a[1]) < 1e-6 and a[3] == 1.0
        else:
            assert a is None
