"""Every metric of twin.metrics on hand-built episodes whose answer is known."""

import dataclasses
import math

import numpy as np
import pytest

from twin.metrics import EpisodeMetrics
from twin.records import EpisodeHeader, Event, StepRecord


def header(n=2, tau=2.0, max_steps=10, bounds=(0.0, 0.0, 100.0, 40.0), cell=10.0):
    length, depth = bounds[2] - bounds[0], bounds[3] - bounds[1]
    return EpisodeHeader(
        scenario_name="hand", scenario_text="", scenario_path="", seed=0, n_drones=n, control_dt_s=1.0,
        physics_substeps=1, max_steps=max_steps, bounds_m=bounds,
        border_xy=np.array([[bounds[0], bounds[1]], [bounds[2], bounds[1]]]),
        corridor_cells=int(length * depth / cell**2), cell_m=cell, corridor_area_km2=length * depth / 1e6,
        base_xy=np.zeros((1, 2)), no_fly_polygons=(), jam_center=np.zeros((0, 2)), jam_radius_m=np.zeros(0),
        decoy_xy=np.zeros((0, 2)), emitter_xy=np.zeros((0, 2)), revisit_window_s=tau, hover_power_w=100.0,
        battery_capacity_wh=77.0)


def step(t, n=2, cov=0.0, energy=None, events=(), alerts=(), agl=None, status=None, docked=None, grid=None,
         idle=(0.0, 0.0), inside=()):
    alerts = np.asarray(alerts, dtype=np.int64)
    inside = np.asarray(inside, dtype=np.int64)
    return StepRecord(
        step=int(t), t_s=float(t), pos_m=np.zeros((n, 2)), vel_mps=np.zeros((n, 2)), alt_msl_m=np.zeros(n),
        agl_m=np.full(n, 50.0) if agl is None else np.asarray(agl, float),
        battery_wh=np.full(n, 50.0), energy_used_wh=np.zeros(n) if energy is None else np.asarray(energy, float),
        status=np.zeros(n, np.int8) if status is None else np.asarray(status, np.int8),
        scanning=np.ones(n, bool), broadcasting=np.ones(n, bool),
        docked=np.zeros(n, bool) if docked is None else np.asarray(docked, bool), jammed=np.zeros(n),
        actions=np.zeros((n, 5), np.float32), rewards=np.zeros(n), reward_terms={},
        intruder_id=inside, intruder_xy=np.zeros((len(inside), 2)), intruder_kind=np.zeros(len(inside), np.int8),
        intruder_detected=np.zeros(len(inside), bool), alert_xy=np.zeros((len(alerts), 2)),
        alert_drone=np.zeros(len(alerts), np.int64), alert_intruder=alerts, alert_first=np.zeros(len(alerts), bool),
        coverage_frac=cov, new_cells=0, idleness_mean_s=idle[0], idleness_max_s=idle[1], events=tuple(events),
        coverage_last_seen=grid)


def run(h, steps, **kw):
    m = EpisodeMetrics(**kw)
    m.on_reset(h)
    for s in steps:
        m.on_step(s)
    return m.summary()


def test_coverage_energy_idleness():
    h = header(tau=2.0)
    fracs = [0.1, 0.5, 0.7, 0.9]
    steps = [step(t + 1, cov=c, energy=[1.0, 3.0], idle=(10.0 * (t + 1), 100.0 + t)) for t, c in enumerate(fracs)]
    s = run(h, steps)
    assert s["coverage_pct"] == pytest.approx(70.0)  # mean of the steps with t >= tau: 0.5, 0.7, 0.9
    assert s["energy_wh_per_drone"] == pytest.approx(8.0)  # (4 + 12) / 2
    assert s["energy_wh_per_km2"] == pytest.approx(16.0 / (0.004 * 0.7))
    assert s["idleness_mean_s"] == pytest.approx(25.0)
    assert s["idleness_worst_s"] == pytest.approx(103.0)
    assert s["duration_s"] == 4.0


def test_detection_ttd_false_alarms():
    h = header()
    ev = [Event(0.0, "spawn", intruder=i) for i in range(4)]
    steps = [step(1, events=ev), step(11, events=[Event(11.0, "detection", intruder=0)], alerts=[0, -1]),
             step(21, events=[Event(21.0, "detection", intruder=1), Event(21.0, "detection", intruder=0)],
                  alerts=[1, -1, -1]),
             step(3600, events=[Event(3600.0, "detection", intruder=2)], alerts=[2])]
    s = run(h, steps)
    assert s["detection_accuracy_pct"] == pytest.approx(75.0)  # 3 of 4; the repeat on intruder 0 ignored
    assert s["ttd_median_s"] == pytest.approx(21.0)  # 11, 21, 3600
    assert s["ttd_p90_s"] == pytest.approx(np.percentile([11, 21, 3600], 90))
    assert s["false_alarms_per_h"] == pytest.approx(3.0)  # 3 false alerts in one hour
    assert s["alert_precision_pct"] == pytest.approx(50.0)  # 3 true of 6
    assert s["intrusions"] == 4.0


def test_detection_censored_by_the_episode_end():
    """tau = 300 s, the episode ends at T = 1000 s. Intruder 0 entered 10 s before the end and is still
    inside unseen: a miss for the strict metric, reported apart by the censoring-aware one. Intruder 1
    entered 2 tau before the end and is inside unseen: a miss in both. Intruder 2 entered early and was
    detected; intruder 3 entered late and was detected (late, but not censored); intruder 4 entered late,
    left unseen before the end: its crossing is over, a miss in both."""
    h = header(tau=300.0, max_steps=1000)
    steps = [step(100, events=[Event(100.0, "spawn", intruder=2)], inside=[2]),
             step(150, events=[Event(150.0, "detection", intruder=2)], inside=[2]),
             step(400, events=[Event(400.0, "spawn", intruder=1)], inside=[1, 2]),
             step(900, events=[Event(900.0, "spawn", intruder=3), Event(900.0, "exit", intruder=2)], inside=[1, 3]),
             step(950, events=[Event(950.0, "spawn", intruder=4), Event(950.0, "detection", intruder=3)],
                  inside=[1, 3, 4]),
             step(980, events=[Event(980.0, "exit", intruder=4)], inside=[1, 3]),
             step(990, events=[Event(990.0, "spawn", intruder=0)], inside=[0, 1, 3]),
             step(1000, inside=[0, 1, 3])]
    s = run(h, steps)
    assert s["intrusions"] == 5.0
    assert s["detection_accuracy_pct"] == pytest.approx(40.0)  # strict: 2 and 3 of all 5
    assert s["late_intrusions"] == 2.0  # entered < tau before T and inside at T: 0 and 3
    assert s["censored_intrusions"] == 1.0  # of those, unseen: intruder 0 only
    assert s["detection_censored_pct"] == pytest.approx(50.0)  # 2 of the 4 not censored
    assert s["detection_ceiling_pct"] == pytest.approx(80.0)  # strict with all but intruder 0 detected
    assert s["detection_accuracy_pct"] == pytest.approx(s["detection_censored_pct"] * s["detection_ceiling_pct"] / 100)


def test_detection_two_tau_before_the_end_is_a_miss_in_both():
    h = header(tau=300.0, max_steps=1000)
    s = run(h, [step(400, events=[Event(400.0, "spawn", intruder=0)], inside=[0]), step(1000, inside=[0])])
    assert s["detection_accuracy_pct"] == 0.0 and s["detection_censored_pct"] == 0.0
    assert s["censored_intrusions"] == 0.0 and s["late_intrusions"] == 0.0 and s["detection_ceiling_pct"] == 100.0
    s = run(h, [step(995, events=[Event(995.0, "spawn", intruder=0)], inside=[0]), step(1000, inside=[0])])
    assert s["detection_accuracy_pct"] == 0.0 and s["detection_ceiling_pct"] == 0.0
    assert s["censored_intrusions"] == 1.0 and math.isnan(s["detection_censored_pct"])  # nothing left to score
    s = run(h, [step(995, events=[Event(995.0, "spawn", intruder=0)], inside=[0]),
                step(1000, events=[Event(1000.0, "detection", intruder=0)], inside=[0])])
    assert s["detection_accuracy_pct"] == 100.0 and s["late_intrusions"] == 1.0  # late but seen: not censored
    assert s["censored_intrusions"] == 0.0 and s["detection_ceiling_pct"] == 100.0


def test_coverage_bound_by_hand():
    """normal's drone and camera on a 5000 m x 1000 m corridor of 20 m cells (12 500 cells, 5 km^2):
    footprint side 2 x 150 m x tan(35 deg) = 210.06 m, plus one cell: S = 230.06 m; one drone sweeps at
    most S^2 + sqrt(2) S x 21 m/s x 300 s = 52 929 + 2 049 751 m^2 = 2.1027 km^2 in tau."""
    import twin
    from twin.metrics import coverage_bound_pct

    sc = twin.load_scenario("normal")
    side = 2 * 150.0 * math.tan(math.radians(35.0)) + 20.0
    one = 100.0 * (side**2 + math.sqrt(2.0) * side * 21.0 * 300.0) / 5e6
    assert one == pytest.approx(42.054, abs=1e-3)

    def bound(n):
        return coverage_bound_pct(sc, header(n=n, tau=300.0, bounds=(0.0, 0.0, 5000.0, 1000.0), cell=20.0))
    assert bound(1) == pytest.approx(one)
    assert bound(2) == pytest.approx(2 * one)
    assert bound(3) == 100.0 and bound(20) == 100.0  # capped
    assert coverage_bound_pct(sc, header(n=1, tau=30.0, bounds=(0.0, 0.0, 5000.0, 1000.0), cell=20.0)) < one


def test_coverage_bound_holds_for_the_fastest_widest_diagonal_sweep():
    """One drone at the ceiling flying a straight diagonal at top speed for tau = 40 s (the widest track of
    a square footprint) on normal's corridor covers less than the bound, and most of it."""
    import dataclasses

    import twin
    from twin.metrics import coverage_bound_pct
    from twin.sensing import Coverage
    from twin.terrain import build_map

    sc = twin.load_scenario("normal", n_drones=1)
    cov = Coverage(sc, build_map(sc.map))
    cov.reset(1)
    tau, v = 40.0, sc.drone.max_speed_mps
    start, heading = np.array([1500.0, 200.0]), np.array([1.0, 1.0]) / math.sqrt(2.0)
    for t in range(int(tau) + 1):
        cov.scan(float(t), (start + heading * v * t)[None], np.array([sc.drone.max_agl_m]), np.array([True]))
    covered_pct = 100.0 * np.count_nonzero(cov.corridor & (cov.last_seen >= 0.0)) / cov.n_cells
    h = dataclasses.replace(header(n=1, bounds=(0.0, 0.0, 5000.0, 1000.0), cell=20.0), revisit_window_s=tau)
    assert h.corridor_cells == cov.n_cells
    bound = coverage_bound_pct(sc, h)
    assert 0.8 * bound < covered_pct <= bound


def test_no_intrusions_and_no_losses_are_nan_not_zero():
    s = run(header(), [step(t) for t in range(1, 6)])
    for k in ("detection_accuracy_pct", "detection_censored_pct", "detection_ceiling_pct", "ttd_median_s",
              "alert_precision_pct", "resilience_coverage_pct",
              "coverage_before_loss_pct", "loss_time_s"):
        assert math.isnan(s[k]), k
    assert s["drones_lost"] == 0.0


def test_resilience_windows():
    h = header(n=4, tau=2.0, max_steps=10)
    cov = {1: 0.2, 2: 0.2, 3: 0.8, 4: 0.6, 5: 0.1, 6: 0.1, 7: 0.4, 8: 0.5, 9: 0.9, 10: 0.9}
    idle = {3: 10.0, 4: 30.0, 7: 40.0, 8: 60.0}
    events = {2: [Event(2.0, "crash", drone=3)],
              5: [Event(5.0, "failure", drone=0), Event(5.0, "failure", drone=1)],
              1: [Event(0.0, "spawn", intruder=0), Event(0.0, "spawn", intruder=1)],
              4: [Event(4.0, "spawn", intruder=2), Event(4.0, "detection", intruder=2)],
              7: [Event(7.0, "spawn", intruder=3), Event(7.0, "spawn", intruder=4),
                  Event(8.0, "detection", intruder=3)]}
    steps = [step(t, n=4, cov=cov[t], idle=(idle.get(t, 0.0), 0.0), events=events.get(t, ())) for t in range(1, 11)]
    s = run(h, steps)
    assert s["loss_time_s"] == 5.0  # the step losing two drones, not the earlier single crash
    assert s["coverage_before_loss_pct"] == pytest.approx(70.0)  # t in [3, 5): 0.8, 0.6
    assert s["coverage_after_loss_pct"] == pytest.approx(45.0)  # t in [7, 9): 0.4, 0.5
    assert s["resilience_coverage_pct"] == pytest.approx(100.0 * 45.0 / 70.0)
    assert s["idleness_before_loss_s"] == pytest.approx(20.0)
    assert s["idleness_after_loss_s"] == pytest.approx(50.0)
    assert s["resilience_idleness_pct"] == pytest.approx(40.0)
    assert s["detection_before_loss_pct"] == pytest.approx(100.0)  # intruder 2 entered at t = 4
    assert s["detection_after_loss_pct"] == pytest.approx(50.0)  # intruders 3 and 4 entered at t = 7
    assert s["resilience_detection_pct"] == pytest.approx(50.0)
    assert s["drones_lost"] == 3.0


def test_resilience_nan_when_loss_comes_before_steady_state():
    h = header(n=2, tau=3.0, max_steps=20)
    steps = [step(t, cov=0.5, events=[Event(5.0, "crash", drone=0)] if t == 5 else ()) for t in range(1, 21)]
    s = run(h, steps)
    assert s["loss_time_s"] == 5.0  # before window [2, 5) would start inside the first tau = 3 s
    assert math.isnan(s["resilience_coverage_pct"])


def test_resilience_nan_when_after_window_does_not_fit():
    h = header(n=2, tau=3.0, max_steps=8)
    steps = [step(t, cov=0.5, events=[Event(6.0, "failure", drone=0)] if t == 6 else ()) for t in range(1, 9)]
    s = run(h, steps)
    assert s["loss_time_s"] == 6.0
    assert math.isnan(s["resilience_coverage_pct"])


def test_weakest_entry_segment():
    # 100 m x 40 m corridor, 10 m cells (4 rows x 10 cols), border along y = 0. Two 50 m segments
    # (columns 2 and 7); virtual crossers walk north at 10 m/s (4 s across), launched at t = 1, 2, 3, 4
    # (from tau = 1 until max_steps - 4 = 4).
    h = header(tau=1.0, max_steps=8)
    steps = []
    for t in range(1, 9):
        grid = np.full((4, 10), -1e9, dtype=np.float32)
        grid[:, 2] = t  # segment 0's column is scanned every step
        if t == 3:
            grid[1, 7] = t  # segment 1 only once, at t = 3, rows y in [10, 20): the crosser launched at t = 2
        steps.append(step(t, grid=grid))
    s = run(h, steps, segment_m=50.0, crossing_speed_mps=10.0, crossing_every_s=1.0)
    assert s["crossing_detect_weakest_pct"] == pytest.approx(25.0)
    assert s["crossing_detect_mean_pct"] == pytest.approx(62.5)


def test_weakest_segment_nan_without_grid():
    s = run(header(tau=1.0, max_steps=8), [step(t) for t in range(1, 9)], segment_m=50.0, crossing_speed_mps=10.0)
    assert math.isnan(s["crossing_detect_weakest_pct"])


def test_agl_mean_counts_airborne_only():
    steps = [step(1, agl=[50.0, 0.0], docked=[False, True]), step(2, agl=[70.0, 90.0], status=[0, 3])]
    s = run(header(), steps)
    assert s["agl_mean_m"] == pytest.approx(60.0)


def test_live_episode_matches_records(small_env):
    """The listener on a real env: covered fraction and energy agree with the world's own counters."""
    m = EpisodeMetrics()
    small_env.add_listener(m)
    small_env.reset(seed=3)
    rng = np.random.default_rng(0)
    while small_env.agents:
        small_env.step({a: rng.uniform(-1, 1, 5).astype(np.float32) for a in small_env.agents})
    s = m.summary()
    assert s["energy_wh_per_drone"] == pytest.approx(small_env.world.total_energy_wh.sum() / 4)
    assert s["duration_s"] == 100.0
    assert 0.0 < s["coverage_pct"] < 100.0
    # every figure a plain Python float, as the results files and the CLI's JSON write them (numpy 2's
    # count_nonzero gives np.int64, and a ratio of two of them an np.float64)
    assert {k: type(v) for k, v in s.items() if type(v) is not float} == {}


def test_no_fly_entries_count_enter_events():
    h = header()
    s = run(h, [step(1, events=[Event(1.0, "no_fly_enter", drone=0)]), step(2),
                step(3, events=[Event(3.0, "no_fly_enter", drone=0), Event(3.0, "no_fly_enter", drone=1)])])
    assert s["no_fly_entries"] == 3.0


def test_refresh_credit_pays_the_used_share_of_the_revisit_window():
    import twin
    from twin.sensing import Coverage
    from twin.terrain import build_map

    sc = twin.load_scenario("normal")
    cov = Coverage(sc, build_map(sc.map))
    cov.reset(2)
    tau = cov.tau_s
    g = cov.map.grid
    r, c = np.argwhere(cov.corridor)[len(np.argwhere(cov.corridor)) // 2]
    xy = np.array([[g.x0_m + (c + 0.5) * g.cell_m, g.y0_m + (r + 0.5) * g.cell_m]] * 2)
    agl = np.array([1.0, 1.0])  # a footprint of one cell
    one, both = np.array([True, False]), np.array([True, True])
    new, red, ref = cov.scan(0.0, xy, agl, one)
    assert (new[0], ref[0]) == (1, 1.0)  # never seen: the whole window
    new, red, ref = cov.scan(0.6 * tau, xy, agl, one)  # past the redundant window (0.5 tau)
    assert (new[0], red[0]) == (0, 0) and ref[0] == pytest.approx(0.6)  # neither new nor redundant: 0.6 paid
    new, red, ref = cov.scan(4 * tau, xy, agl, both)
    assert ref[0] == pytest.approx(1.0) and ref[1] == 0.0 and red[1] == 1  # capped at 1; the second looker gets 0


def test_why_missed_splits_the_undetected_intrusions_by_what_the_swarm_saw():
    """Intruder 0 detected; 1 in drone 0's footprint, never near a track (unreported); 2 near only drone 1,
    which is not scanning (unseen); 3 in view and matched by a tentative track (unconfirmed). At 50 m AGL the
    70-degree footprint's half-width is 35 m."""
    xy = np.array([[10.0, 10.0], [20.0, -20.0], [300.0, 0.0], [30.0, 30.0]])
    spawn = [Event(0.0, "spawn", intruder=i) for i in range(4)]

    def at(t, agl0, events=()):
        r = step(t, agl=[agl0, 50.0], inside=range(4), events=events)
        return dataclasses.replace(r, pos_m=np.array([[0.0, 0.0], [300.0, 0.0]]), scanning=np.array([True, False]),
                                   intruder_xy=xy, track_id=np.array([7]), track_xy=xy[3:], track_cov=np.eye(2)[None],
                                   track_state=np.zeros(1, np.int8), track_intruder=np.array([3]))

    m = EpisodeMetrics()
    m.on_reset(header(tau=10.0, max_steps=3))
    for r in (at(1, 50.0, spawn), at(2, 45.0, [Event(2.0, "detection", intruder=0)]), at(3, 50.0)):
        m.on_step(r)
    s = m.summary()
    assert s["detection_accuracy_pct"] == 25.0
    assert (s["missed_unseen_pct"], s["missed_unreported_pct"], s["missed_unconfirmed_pct"]) == (25.0, 25.0, 25.0)
    v = m.intrusion_views()
    assert [v[i]["why_missed"] for i in range(4)] == [None, "unreported", "unseen", "unconfirmed"]
    assert (v[0]["view_steps"], v[0]["lowest_agl_m"]) == (3, 45.0)
    assert (v[2]["view_steps"], v[2]["lowest_agl_m"], v[2]["tracked"]) == (0, None, False)
    assert all(v[i]["late"] for i in range(4)), "entered within tau of the end, still inside"
    narrow = EpisodeMetrics()  # a 20-degree camera (8.8 m half-width at 50 m): intruder 1 is out of every view
    narrow.on_reset(dataclasses.replace(header(tau=10.0, max_steps=3), fov_deg=20.0))
    for r in (at(1, 50.0, spawn), at(2, 45.0), at(3, 50.0)):
        narrow.on_step(r)
    assert narrow.intrusion_views()[1]["why_missed"] == "unseen"
