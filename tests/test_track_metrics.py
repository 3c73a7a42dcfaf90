"""Tracking metrics (twin.track_metrics through twin.metrics.EpisodeMetrics) on hand-built episodes."""

import math

import numpy as np
import pytest

from twin.metrics import EpisodeMetrics
from twin.records import TRACK_STATES, EpisodeHeader, Event, StepRecord

TENTATIVE, CONFIRMED = TRACK_STATES.index("tentative"), TRACK_STATES.index("confirmed")


def header(max_steps=3600) -> EpisodeHeader:
    return EpisodeHeader(
        scenario_name="hand", scenario_text="", scenario_path="", seed=0, n_drones=1, control_dt_s=1.0,
        physics_substeps=1, max_steps=max_steps, bounds_m=(0.0, 0.0, 1000.0, 400.0),
        border_xy=np.array([[0.0, 0.0], [1000.0, 0.0]]), corridor_cells=1000, cell_m=20.0,
        corridor_area_km2=0.4, base_xy=np.zeros((1, 2)), no_fly_polygons=(), jam_center=np.zeros((0, 2)),
        jam_radius_m=np.zeros(0), decoy_xy=np.zeros((0, 2)), emitter_xy=np.zeros((0, 2)), revisit_window_s=2.0,
        hover_power_w=100.0, battery_capacity_wh=77.0)


def record(step, intruders=None, tracks=(), events=(), alerts=()) -> StepRecord:
    """Step ``step`` (t = step s, one drone): ``intruders`` {id: (x, y)}; ``tracks`` of
    (id, (x, y), state, matched intruder); ``alerts``: the old per-detection alert arrays' intruders."""
    intruders = intruders or {}
    alerts = np.asarray(alerts, dtype=np.int64)
    z1 = np.zeros(1)
    return StepRecord(
        step=step, t_s=float(step), pos_m=np.zeros((1, 2)), vel_mps=np.zeros((1, 2)), alt_msl_m=z1, agl_m=z1 + 50,
        battery_wh=z1 + 50, energy_used_wh=z1, status=np.zeros(1, np.int8), scanning=np.ones(1, bool),
        broadcasting=np.ones(1, bool), docked=np.zeros(1, bool), jammed=z1, actions=np.zeros((1, 5), np.float32),
        rewards=z1, reward_terms={}, intruder_id=np.array(list(intruders), dtype=np.int64),
        intruder_xy=np.array(list(intruders.values()), dtype=float).reshape(-1, 2),
        intruder_kind=np.zeros(len(intruders), np.int8), intruder_detected=np.zeros(len(intruders), bool),
        alert_xy=np.zeros((len(alerts), 2)), alert_drone=np.zeros(len(alerts), np.int64), alert_intruder=alerts,
        alert_first=np.zeros(len(alerts), bool), coverage_frac=0.0, new_cells=0, idleness_mean_s=0.0,
        idleness_max_s=0.0, events=tuple(events),
        track_id=np.array([t[0] for t in tracks], dtype=np.int64),
        track_xy=np.array([t[1] for t in tracks], dtype=float).reshape(-1, 2),
        track_cov=np.tile(np.eye(2) * 25.0, (len(tracks), 1, 1)),
        track_state=np.array([t[2] for t in tracks], dtype=np.int8),
        track_intruder=np.array([t[3] for t in tracks], dtype=np.int64))


def walk(step) -> tuple[float, float]:
    """Intruder 0's position at a step: walking north at 1.5 m/s."""
    return 500.0, 10.0 + 1.5 * step


def summarize(records, h=None, **kw) -> dict[str, float]:
    m = EpisodeMetrics(**kw)
    m.on_reset(h or header())
    for r in records:
        m.on_step(r)
    return m.summary()


def test_perfect_tracker():
    recs = [record(k, {0: walk(k)}, [(7, walk(k), CONFIRMED, 0)]) for k in range(1, 21)]
    s = summarize(recs)
    assert s["tracking_mota"] == pytest.approx(1.0)
    assert s["tracking_idf1"] == pytest.approx(1.0)
    assert s["tracking_motp_m"] == pytest.approx(0.0)
    assert s["id_switches"] == 0 and s["track_fp_steps"] == 0 and s["track_miss_steps"] == 0


def test_offset_track_motp_in_metres():
    recs = [record(k, {0: walk(k)}, [(7, (walk(k)[0] + 3.0, walk(k)[1]), CONFIRMED, 0)]) for k in range(1, 11)]
    s = summarize(recs)
    assert s["tracking_motp_m"] == pytest.approx(3.0)  # a mean distance, not 9 m^2
    assert s["tracking_mota"] == pytest.approx(1.0)


def test_id_swap_halfway():
    # track 1 follows intruder 0 for steps 1-5, track 2 for steps 6-10. Hand check: one switch at step 6;
    # MOTA = 1 - 1 / 10; the best one-to-one identity map pairs 0 with 1: IDTP 5, IDFN 5, IDFP 5,
    # IDF1 = 2 * 5 / (2 * 5 + 5 + 5) = 0.5
    recs = [record(k, {0: walk(k)}, [(1 if k <= 5 else 2, walk(k), CONFIRMED, 0)]) for k in range(1, 11)]
    s = summarize(recs)
    assert s["id_switches"] == 1
    assert s["tracking_mota"] == pytest.approx(0.9)
    assert s["tracking_idf1"] == pytest.approx(0.5)


def test_two_tracks_swapping_intruders():
    a, b = (100.0, 100.0), (800.0, 100.0)  # far apart: beyond the match radius of each other
    recs = [record(k, {0: a, 1: b}, [(1, a if k <= 5 else b, CONFIRMED, 0), (2, b if k <= 5 else a, CONFIRMED, 1)])
            for k in range(1, 11)]
    s = summarize(recs)
    assert s["id_switches"] == 2
    assert s["tracking_mota"] == pytest.approx(1 - 2 / 20)
    assert s["tracking_idf1"] == pytest.approx(0.5)


def test_false_confirmed_track_and_alert_precision():
    decoy = (200.0, 300.0)
    events = {1: [Event(1.0, "track_new", track=1), Event(1.0, "track_new", track=2)],
              3: [Event(3.0, "track_confirmed", intruder=0, track=1), Event(3.0, "track_confirmed", track=2)]}
    state = [TENTATIVE, TENTATIVE] + [CONFIRMED] * 3598
    recs = [record(k, {0: walk(k)}, [(1, walk(k), state[k - 1], 0), (2, decoy, state[k - 1], -1)],
                   events.get(k, ()), alerts=[-1, -1, -1]) for k in range(1, 3601)]
    s = summarize(recs)
    assert s["alerts"] == 2
    assert s["alert_precision_pct"] == pytest.approx(50.0)
    assert s["false_alarms_per_h"] == pytest.approx(1.0)  # the false confirmed track, not the alert arrays
    # tentative tracks claim nothing: steps 1-2 are two misses, steps 3-3600 one FP each
    assert s["track_fp_steps"] == 3598
    assert s["track_miss_steps"] == 2
    assert s["tracking_mota"] == pytest.approx(1 - 3600 / 3600)


def test_track_beyond_match_radius_is_a_miss_and_a_false_positive():
    recs = [record(k, {0: walk(k)}, [(7, (walk(k)[0] + 20.0, walk(k)[1]), CONFIRMED, -1)]) for k in range(1, 5)]
    assert summarize(recs)["track_fp_steps"] == 0  # default radius 50 m: paired
    s = summarize(recs, match_radius_m=10.0)
    assert s["track_fp_steps"] == 4 and s["track_miss_steps"] == 4
    assert math.isnan(s["tracking_motp_m"])
    h = header()
    object.__setattr__(h, "match_radius_m", 10.0)  # a header that carries the scenario's radius
    assert summarize(recs, h)["track_fp_steps"] == 4


def test_time_to_confirm_from_events():
    events = {3: [Event(3.0, "track_new", track=1)], 7: [Event(7.0, "track_confirmed", intruder=0, track=1)],
              10: [Event(10.0, "track_new", track=2), Event(10.0, "track_new", track=3)],
              12: [Event(12.0, "track_confirmed", intruder=1, track=2)],
              20: [Event(20.0, "track_confirmed", track=3), Event(20.0, "track_rejected", track=4),
                   Event(20.0, "track_lost", track=1)]}
    s = summarize([record(k, events=events.get(k, ())) for k in range(1, 21)])
    assert s["time_to_confirm_s"] == pytest.approx((4.0 + 2.0) / 2)  # the false track 3 is not in the mean
    assert (s["tracks_started"], s["tracks_rejected"], s["tracks_lost"], s["alerts"]) == (3, 1, 1, 3)


def test_stride_accumulates_every_kth_step():
    recs = [record(k, {0: walk(k)}, [(7, walk(k), CONFIRMED, 0), (8, (10.0, 300.0), CONFIRMED, -1)])
            for k in range(1, 11)]
    s = summarize(recs, tracking_stride=2)
    assert s["track_fp_steps"] == 5 and s["tracking_idf1"] == pytest.approx(2 * 5 / (5 + 10))
    off = summarize(recs, tracking_stride=0)
    assert math.isnan(off["tracking_mota"]) and math.isnan(off["id_switches"])


def test_no_intruders_no_tracks_is_nan_not_zero():
    s = summarize([record(k) for k in range(1, 11)])
    for k in ("tracking_mota", "tracking_motp_m", "tracking_idf1", "alert_precision_pct", "time_to_confirm_s"):
        assert math.isnan(s[k]), k
    assert s["id_switches"] == 0 and s["alerts"] == 0 and s["tracks_started"] == 0


def test_only_false_tracks_without_intruders():
    s = summarize([record(k, tracks=[(3, (10.0, 10.0), CONFIRMED, -1)]) for k in range(1, 6)])
    assert math.isnan(s["tracking_mota"])  # no ground truth: MOTA is undefined (motmetrics says -inf)
    assert s["tracking_idf1"] == 0.0 and s["track_fp_steps"] == 5


def test_old_records_without_track_fields():
    recs = [record(k, {0: walk(k)}, alerts=[0, -1] if k == 5 else ()) for k in range(1, 11)]
    for r in recs:
        assert len(r.track_id) == 0
    s = summarize(recs)
    assert s["alerts"] == 2 and s["alert_precision_pct"] == pytest.approx(50.0)  # the alert arrays, as before
    assert s["tracking_mota"] == 0.0 and s["track_miss_steps"] == 10  # no confirmed track: every step a miss
    assert math.isnan(s["tracking_motp_m"]) and math.isnan(s["time_to_confirm_s"])
