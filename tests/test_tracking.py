"""The multi-target tracker (twin/tracking.py): confirmation, decoy rejection, loss, sharing and fusion."""

import dataclasses
from types import SimpleNamespace

import numpy as np
import pytest
from filterpy.kalman import predict as kf_predict
from filterpy.kalman import update as kf_update
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import stats

import twin
from twin.camera import gsd_m
from twin.comms import Comms
from twin.config import CommsConfig, ScenarioError, SensorConfig, TrackingConfig
from twin.footprint import half_width_m
from twin.tracking import (
    CONFIRMED,
    H_POS,
    LOST,
    REJECTED,
    TENTATIVE,
    TRACK_STATES,
    TrackBank,
    analytic_covariance,
    analytic_position_std_m,
    cv_model,
    detection_covariance,
    isotropic_covariance,
)

CFG = TrackingConfig(reject_static=True)  # the motion test on: most cases here are about it (the default is off)
SENSOR = SensorConfig()
AGL_M = 80.0
HALF_M = float(half_width_m(AGL_M, SENSOR.fov_deg))  # 56 m
CAM = detection_covariance(SENSOR, CFG, [AGL_M])[0]  # 1.68 m a side
ANA = analytic_covariance(SENSOR, [AGL_M])[0]  # 1.68 m a side
NOISY = isotropic_covariance(6.4)[0]  # a noisier sensor, 6.4 m a side (the analytic one before recalibration)


def step(bank, t, dets=(), looks=()):
    """One step: ``dets`` are (drone, xy, cov, visual), ``looks`` (drone, footprint centre) at HALF_M."""
    xy = np.array([d[1] for d in dets], dtype=float).reshape(-1, 2)
    cov = np.array([d[2] for d in dets], dtype=float).reshape(-1, 2, 2)
    drone = np.array([d[0] for d in dets], dtype=np.int64)
    visual = np.array([d[3] for d in dets], dtype=bool)
    ld = np.array([lk[0] for lk in looks], dtype=np.int64)
    lxy = np.array([lk[1] for lk in looks], dtype=float).reshape(-1, 2)
    return bank.step(float(t), xy, cov, drone, visual, ld, lxy, np.full(len(ld), HALF_M))


def track(truth, cov, seed, steps, drone=0, visual=True, p=1.0, bank=None, fuse=True):
    """A drone hovering over ``truth(t)`` (its footprint centred on it) at 1 Hz, detecting it with probability
    ``p`` and Gaussian error ``cov``. Returns (bank, events per step, estimates (steps, 4), covariances)."""
    bank = TrackBank(CFG, drone + 1) if bank is None else bank
    rng = np.random.default_rng(seed)
    chol = np.linalg.cholesky(cov)
    events, est, covs = [], [], []
    for t in range(steps):
        x = truth(t)
        dets = [(drone, x + chol @ rng.standard_normal(2), cov, visual)] if rng.random() < p else []
        events.append(step(bank, t, dets, [(drone, x)]))
        if fuse:
            bank.fuse_duplicates()
        est.append(bank.x[0].copy() if len(bank) else np.full(4, np.nan))
        covs.append(bank.P[0].copy() if len(bank) else np.full((4, 4), np.nan))
    return bank, events, np.array(est), np.array(covs)


def first(events, kind):
    """(step, id) of the first event of a kind, or None."""
    for t, ev in enumerate(events):
        if len(getattr(ev, kind)):
            return t, int(getattr(ev, kind)[0])
    return None


def created(events) -> list[int]:
    return [int(i) for ev in events for i in ev.created]


def walker(speed_mps, x0=(100.0, 200.0), heading=(1.0, 0.0)):
    return lambda t: np.asarray(x0) + speed_mps * t * np.asarray(heading)


def test_detection_covariances():
    # camera: quantisation at the GSD (the camera's own formula), pointing error x agl, GNSS
    gsd = float(gsd_m(AGL_M, SENSOR.fov_deg, SENSOR.resolution_px))
    expect = (gsd * 0.27) ** 2 + (AGL_M * np.tan(np.deg2rad(0.5))) ** 2 + 1.5**2
    assert CAM == pytest.approx(expect * np.eye(2))
    assert np.sqrt(CAM[0, 0]) == pytest.approx(1.671, abs=1e-3)
    pixel_only = dataclasses.replace(CFG, attitude_std_deg=0.0, gnss_std_m=0.0)
    c = detection_covariance(SENSOR, pixel_only, [40.0, 150.0])
    assert np.sqrt(c[:, 0, 0]) == pytest.approx(gsd_m(np.array([40.0, 150.0]), 70.0, 128) * 0.27)
    # analytic: position_noise_m per 100 m, floored at 10 m
    assert analytic_position_std_m(SENSOR, [80.0, 5.0, 150.0]) == pytest.approx([1.68, 0.21, 3.15])
    assert ANA == pytest.approx(1.68**2 * np.eye(2))
    assert isotropic_covariance(30.0)[0] == pytest.approx(900.0 * np.eye(2))


def test_analytic_covariance_is_what_the_analytic_sensor_draws():
    from twin.sensing import AnalyticSensor
    from twin.terrain import build_map

    sc = twin.load_scenario("normal", **{"sensor.kind": "analytic", "sensor.clutter_per_frame": 0.0})
    sensor = AnalyticSensor(sc, build_map(sc.map))
    n, target = 4000, np.array([[2500.0, 500.0]])
    agl = np.full(n, 100.0)
    drone, xy, visual = sensor.detect(np.repeat(target, n, 0), agl, np.full(n, 70.0), np.ones(n, bool), target,
                              np.zeros((0, 2)), np.zeros((0, 2)), np.random.default_rng(3))
    assert len(drone) > 1000 and visual.all()
    std = (xy - target).std(0)
    assert std == pytest.approx(analytic_position_std_m(sc.sensor, [100.0]).repeat(2), rel=0.06)


def test_update_is_filterpys_kalman_filter():
    bank = TrackBank(CFG, 1)
    z0, z1 = np.array([10.0, -4.0]), np.array([12.5, -3.0])
    r1 = np.array([[3.0, 0.7], [0.7, 2.0]])
    step(bank, 0.0, [(0, z0, NOISY, True)])
    step(bank, 2.5, [(0, z1, r1, True)])
    x, p = np.r_[z0, 0.0, 0.0], np.zeros((4, 4))
    p[:2, :2], p[2:, 2:] = NOISY, CFG.init_speed_std_mps**2 * np.eye(2)
    x, p = kf_predict(x, p, *cv_model(2.5, CFG.accel_psd_m2ps3))
    x, p = kf_update(x, p, z1, r1, H_POS)
    assert bank.x[0] == pytest.approx(x, rel=1e-12)
    assert bank.P[0] == pytest.approx(p, rel=1e-12)
    assert cv_model(2.0, 1.0)[1][0, 0] == pytest.approx(8.0 / 3.0)  # continuous white noise: q dt^3 / 3


def test_walker_one_track_confirmed_accurate_and_consistent():
    confirm_t, rmse, nees = [], [], []
    for seed in range(10):
        bank, events, est, covs = track(walker(1.4), CAM, seed, 60)
        assert created(events) == [0], "one target, one track"
        assert bank.state[0] == CONFIRMED
        confirm_t.append(first(events, "confirmed")[0])
        truth = np.array([[100.0 + 1.4 * t, 200.0, 1.4, 0.0] for t in range(60)])
        err = est[10:] - truth[10:]
        rmse.append(np.sqrt((err[:, :2] ** 2).sum(1).mean()))
        nees += [e @ np.linalg.solve(p, e) for e, p in zip(err, covs[10:], strict=True)]
    # measured: confirmed at t = 5-9 (mean 7.7; t = 2 without the motion test), 2-D RMSE 1.42 m against 2.38 m
    # for one detection
    assert 3 <= min(confirm_t) and max(confirm_t) <= 9
    assert np.mean(rmse) < np.sqrt(CAM[0, 0])
    # the constant-velocity truth has no acceleration: q makes the filter conservative, NEES below 4 dof
    assert 1.0 < np.mean(nees) < 4.0


def test_filter_is_consistent_on_its_own_model():
    """Truth drawn from the constant-velocity model with the filter's q: NEES averages 4 (chi-square, 4 dof)."""
    rng = np.random.default_rng(11)
    f, q = cv_model(1.0, CFG.accel_psd_m2ps3)
    chol_q, runs, nees = np.linalg.cholesky(q), 40, []
    for seed in range(runs):
        x = np.array([0.0, 0.0, 1.0, 0.5])
        truth = []
        for _ in range(40):
            truth.append(x)
            x = f @ x + chol_q @ rng.standard_normal(4)
        filter_only = dataclasses.replace(CFG, reject_static=False, gate_chi2=100.0, new_track_density_per_km2=1e-6)
        bank = TrackBank(filter_only, 1)  # no gating, no static model
        bank, _, est, covs = track(lambda t, tr=truth: tr[t][:2], CAM, 100 + seed, 40, bank=bank, fuse=False)
        assert len(bank) == 1
        e = est[-1] - truth[-1]
        nees.append(e @ np.linalg.solve(covs[-1], e))
    lo, hi = stats.chi2.ppf([0.005, 0.995], 4 * runs) / runs
    assert lo < np.mean(nees) < hi


def test_walker_with_the_analytic_sensors_noise_confirms_later():
    confirm_t = [first(track(walker(1.4), NOISY, seed, 60)[1], "confirmed")[0] for seed in range(10)]
    # LR ~ v^2 T^3 / (12 sigma^2) >= 18.4 needs T^3 ~ 113 sigma^2 (T ~ 17 s), and one hit more to survive
    # leaving any one out
    assert 10 <= min(confirm_t) and np.mean(confirm_t) < 20 and max(confirm_t) <= 26


def test_vehicle_confirms_within_a_few_looks():
    confirm_t = [first(track(walker(10.0), NOISY, seed, 20)[1], "confirmed")[0] for seed in range(10)]
    assert max(confirm_t) <= 6  # confirm_m = 4 hits: t = 3 is the earliest


def test_static_decoy_is_rejected_never_confirmed_and_stays_one_track():
    for cov, lo, hi in ((CAM, 20, 20), (NOISY, 20, 35)):
        for seed in range(5):
            bank, events, _, _ = track(walker(0.0), cov, seed, 200)
            assert first(events, "confirmed") is None
            t_rej, rid = first(events, "rejected")
            assert (rid, lo <= t_rej <= hi) == (0, True)
            # re-detections update the rejected track; the rare one outside its gate starts a tentative track
            # that the next detections do not join (the rejected track's gate is tighter) and misses drop
            assert bank.ids[bank.state == REJECTED].tolist() == [0] and (bank.state != CONFIRMED).all()
            assert (bank.n_hits[1:] <= 2).all() and bank.n_hits[0] >= 195
            assert np.hypot(*(bank.x[0, :2] - (100.0, 200.0))) < 3.0 * np.sqrt(cov[0, 0] / 100)


def test_static_decoy_seen_now_and_then_is_rejected_later():
    bank, events, _, _ = track(walker(0.0), NOISY, 5, 200, p=0.3)
    assert first(events, "confirmed") is None
    assert 20 <= first(events, "rejected")[0] <= 80


def test_decoys_rarely_pass_the_motion_test():
    """60 decoys, each under its own drone for 60 s: the sequential motion test's false alarms."""
    n, rng = 60, np.random.default_rng(7)
    bank = TrackBank(CFG, n)
    xy = np.stack([np.arange(n) * 1000.0, np.zeros(n)], 1)
    looks = [(i, xy[i]) for i in range(n)]
    confirmed = set()
    for t in range(60):
        z = xy + rng.normal(0.0, 6.4, (n, 2))
        ev = step(bank, t, [(i, z[i], NOISY, True) for i in range(n)], looks)
        confirmed |= set(ev.confirmed.tolist()) | set(bank.fuse_duplicates().confirmed.tolist())
    assert len(confirmed) <= 1  # measured at n = 200: 0 (and 0 with seed 8); the gate is P = 1e-4 per test
    assert (bank.state == REJECTED).sum() >= 57


def test_motion_statistic_is_chi_square_for_static_objects():
    n, rng = 400, np.random.default_rng(8)
    bank = TrackBank(dataclasses.replace(CFG, reject_static=False, gate_chi2=100.0, new_track_density_per_km2=1e-6), n)
    xy = np.stack([np.arange(n) * 1000.0, np.zeros(n)], 1)
    for t in range(12):
        z = xy + rng.normal(0.0, 6.4, (n, 2))
        step(bank, t * 2.0, [(i, z[i], NOISY, True) for i in range(n)])
    assert len(bank) == n
    lr = bank.motion(np.arange(n))[0]
    assert stats.kstest(lr, stats.chi2(2).cdf).pvalue > 0.01
    assert np.mean(lr) == pytest.approx(2.0, abs=0.3)


def test_emitter_alerts_alone_never_confirm():
    emitter = isotropic_covariance(30.0)[0]
    for truth in (walker(0.0), walker(5.0)):
        bank, events, _, _ = track(truth, emitter, 1, 60, visual=False)
        assert first(events, "confirmed") is None
        assert not bank.visual.any()
    # one visual hit on the moving emitter track is enough
    bank, events, _, _ = track(walker(5.0), emitter, 1, 30, visual=False)
    step(bank, 30, [(0, walker(5.0)(30), CAM, True)], [(0, walker(5.0)(30))])
    assert bank.state[0] == CONFIRMED


def test_reject_static_off_confirms_on_hits_alone():
    bank = TrackBank(dataclasses.replace(CFG, reject_static=False), 1)
    bank, events, _, _ = track(walker(0.0), CAM, 0, 10, bank=bank)
    assert first(events, "confirmed") == (CFG.confirm_m - 1, 0)  # one hit a second from t = 0


def test_evasive_frozen_then_walking_in_view_confirms_once_it_moves():
    def truth(t):  # frozen under the drone for 40 s, then walks off at 1.4 m/s
        return np.array([300.0 + 1.4 * max(t - 40, 0), 100.0])

    bank, events, _, _ = track(truth, CAM, 2, 70)
    assert first(events, "rejected") == (20, 0)
    t_conf, cid = first(events, "confirmed")
    assert cid != 0 and 40 < t_conf <= 56  # a new track that follows it; the rejected one never confirms
    assert {int(i) for ev in events for i in ev.confirmed} == {cid}
    assert 0 in {int(i) for ev in events for i in ev.dropped}  # it left: misses drop the rejected track
    assert np.hypot(*(bank.x[bank.ids == cid][0, :2] - truth(69))) < 3.0


def test_evasive_seen_frozen_on_two_visits_confirms_on_the_second():
    bank = TrackBank(CFG, 1)
    rng = np.random.default_rng(4)
    first_visit, second_visit = np.array([300.0, 100.0]), np.array([300.0 + 1.4 * 60, 100.0])
    events = []
    for t in range(70):
        if t < 10 or t >= 60:  # the drone is over it for 10 s, away for 50 s, back for 10 s
            x = first_visit if t < 10 else second_visit
            events.append(step(bank, t, [(0, x + rng.normal(0, 1.67, 2), CAM, True)], [(0, x)]))
        else:
            events.append(step(bank, t))
        bank.fuse_duplicates()
    assert created(events) == [0] and first(events, "rejected") is None
    # the displaced first hit of the second visit shows motion; after the gap the track earns its confirm_m
    # hits anew, on the visit's confirm_m-th look (4 of 5 by default: t = 63)
    assert first(events, "confirmed") == (60 + CFG.confirm_m - 1, 0)


def test_one_stray_detection_after_a_gap_confirms_nothing():
    """A static object seen for 10 s, then 40 s later one detection 60 m off that joins its grown gate: no
    motion that a single hit explains counts (robust_motion), no confirm_m hits back it up (confirm_gap_s)."""
    bank, _, _, _ = track(walker(0.0), CAM, 1, 10)
    assert bank.n_hits[0] == 10 and bank.state[0] == TENTATIVE
    ev = step(bank, 50, [(0, (160.0, 200.0), CAM, True)], [(0, (160.0, 200.0))])
    assert ev.det_track.tolist() == [0] and not bank.moving[0]
    assert bank.motion([0])[0][0] > 1000.0 and bank.robust_motion(0) < 5.0
    for t in range(51, 60):
        assert len(step(bank, t, looks=[(0, (160.0, 200.0))]).confirmed) == 0
    assert len(bank) == 1 and bank.state[0] == TENTATIVE


def test_one_hit_tracks_coast_briefly_persistent_ones_long():
    bank = TrackBank(CFG, 1)
    step(bank, 0, [(0, (0.0, 0.0), CAM, True)])
    assert len(step(bank, CFG.tentative_coast_s).dropped) == 0
    assert step(bank, CFG.tentative_coast_s + 0.5).dropped.tolist() == [0]
    bank, _, _, _ = track(walker(0.0), CAM, 1, 5)  # five hits: an object, not clutter
    assert len(step(bank, 4 + CFG.lost_after_s).dropped) == 0
    assert step(bank, 4.5 + CFG.lost_after_s).dropped.tolist() == [0]


def test_two_drones_not_sharing_keep_two_tracks_until_merged_and_fused():
    bank = TrackBank(CFG, 2)
    rng = np.random.default_rng(5)
    truth = walker(1.4)
    for t in range(15):
        dets = [(i, truth(t) + rng.normal(0, 1.67, 2), CAM, True) for i in (0, 1)]
        step(bank, t, dets, [(0, truth(t)), (1, truth(t))])
        assert len(bank.fuse_duplicates().merged) == 0
    assert bank.ids.tolist() == [0, 1] and bank.known.tolist() == [[True, False], [False, True]]
    assert (bank.state == CONFIRMED).all()
    hits = bank.n_hits.sum()
    radio = SimpleNamespace(cfg=CommsConfig())  # Comms.merge uses only cfg.relay_hops
    bank.known = Comms.merge(radio, bank.known, np.array([[1], [0]]), op=np.logical_or)
    fused = bank.fuse_duplicates()
    assert fused.merged.tolist() == [[1, 0]] and len(fused.confirmed) == 0
    assert bank.ids.tolist() == [0] and bank.known.all() and bank.n_hits[0] == hits
    assert np.hypot(*(bank.x[0, :2] - truth(14))) < 2.0
    for t in range(15, 25):  # both drones now update the one track
        ev = step(bank, t, [(i, truth(t) + rng.normal(0, 1.67, 2), CAM, True) for i in (0, 1)])
        assert ev.det_track.tolist() == [0, 0] and len(bank) == 1


def test_fusion_pools_the_least_squares_evidence():
    """Drone 0 sees a slow walker at t = 0-4 and drone 1 at t = 3-7: fused, the motion fit is that of all hits."""
    bank = TrackBank(CFG, 2)
    rng = np.random.default_rng(6)
    hits = []
    for t in range(8):
        dets = [(i, np.array([50.0 + 0.8 * t, 60.0]) + rng.normal(0, 2.0, 2), NOISY, True)
                for i in (0, 1) if (i == 0 and t < 5) or (i == 1 and t >= 3)]
        hits += [(t, d[1]) for d in dets]
        step(bank, t, dets)
    assert len(bank) == 2
    bank.known = np.ones((2, 2), dtype=bool)
    assert bank.fuse_duplicates().merged.tolist() == [[1, 0]]
    ts = np.array([h[0] for h in hits], dtype=float)
    zs = np.array([h[1] for h in hits])
    design = np.column_stack([np.ones_like(ts), ts])
    rss_static = ((zs - zs.mean(0)) ** 2).sum() / NOISY[0, 0]
    rss_cv = np.linalg.lstsq(design, zs, rcond=None)[1].sum() / NOISY[0, 0]
    lr, v, _, pos, _ = bank.motion([0])
    assert lr[0] == pytest.approx(rss_static - rss_cv, rel=1e-9)
    assert v[0] == pytest.approx(np.linalg.lstsq(design, zs, rcond=None)[0][1], rel=1e-9)
    assert pos[0] == pytest.approx(zs.mean(0), rel=1e-12)


def test_misses_inside_the_footprint_lose_then_drop_the_track():
    bank, events, _, _ = track(walker(1.4), CAM, 3, 20)
    assert bank.state[0] == CONFIRMED
    truth = walker(1.4)
    for t in range(20, 20 + CFG.lost_misses):  # the drone looks right at it and sees nothing
        ev = step(bank, t, looks=[(0, truth(t))])
        assert (len(ev.lost) == 1) == (t == 19 + CFG.lost_misses)
    assert bank.state[0] == LOST
    ev = step(bank, 31, [(0, truth(31), CAM, True)], [(0, truth(31))])  # found again: the same alert
    assert ev.reacquired.tolist() == [0] and bank.state[0] == CONFIRMED
    for t in range(32, 32 + CFG.lost_misses):
        step(bank, t, looks=[(0, truth(t))])
    lost_t = 31 + CFG.lost_misses
    assert bank.state[0] == LOST
    assert len(step(bank, lost_t + CFG.retain_s).dropped) == 0
    assert step(bank, lost_t + CFG.retain_s + 1).dropped.tolist() == [0] and len(bank) == 0


def test_a_track_no_one_looks_at_is_lost_after_lost_after_s():
    bank, _, _, _ = track(walker(1.4), CAM, 3, 20)
    assert len(step(bank, 19 + CFG.lost_after_s).lost) == 0
    assert step(bank, 19.5 + CFG.lost_after_s).lost.tolist() == [0]


def test_tentative_clutter_is_dropped_by_misses():
    bank = TrackBank(CFG, 1)
    ev = step(bank, 0, [(0, (10.0, 10.0), NOISY, True)], [(0, (0.0, 0.0))])
    assert ev.created.tolist() == [0]
    dropped = [step(bank, t, looks=[(0, (0.0, 0.0))]).dropped.tolist() for t in range(1, 1 + CFG.lost_misses)]
    assert dropped[-1] == [0] and not any(dropped[:-1]) and len(bank) == 0


@pytest.mark.parametrize("heading_b", [(0.0, 1.0), (-1.0, 0.0)], ids=["perpendicular", "head-on"])
def test_crossing_targets_mostly_keep_their_ids(heading_b):
    """Two walkers cross (at t = 30) under one drone: their two tracks are never fused (one frame shows them
    apart; a stray track started at the crossing may be), and keep their ids in most runs. Measured over 20
    runs: perpendicular 18 kept and 2 swapped (for a few looks the two lie within each other's noise);
    head-on 20 kept (18 when 20 % of the detections miss)."""
    a = walker(1.4, (100.0, 200.0), (1.0, 0.0))
    b = walker(1.4, (142.0 + 42.0 * (heading_b[0] < 0), 200.0 - 42.0 * heading_b[1]), heading_b)
    kept = 0
    for seed in range(10):
        bank = TrackBank(CFG, 1)
        rng = np.random.default_rng(seed)
        for t in range(60):
            dets = [(0, f(t) + rng.normal(0, 1.67, 2), CAM, True) for f in (a, b)]
            step(bank, t, dets, [(0, (a(t) + b(t)) / 2)])
            assert [1, 0] not in bank.fuse_duplicates().merged.tolist()
        assert bank.ids.tolist() == [0, 1] and (bank.state == CONFIRMED).all()
        end = [np.hypot(*(bank.x[:, :2] - f(59)).T) for f in (a, b)]
        assert max(end[0].min(), end[1].min()) < 4.0  # each target has a track on it
        kept += end[0][0] < 4.0 and end[1][1] < 4.0
    assert kept >= 8


def test_an_alerted_track_that_lost_its_object_takes_no_detections():
    """A confirmed track unseen until its prediction is wider than max_alerted_std_m (50 m) takes no detection
    (it starts a new track, which must confirm and alert on its own: in the twin it was often a later intruder
    at the same hot-spot) and fuses with none; while it is narrow it takes them, with 1e7 it always does (the
    density rule alone), and tentative tracks are not held to it."""
    took = {}
    for limit in (CFG.max_alerted_std_m, 1e7):
        cfg = dataclasses.replace(CFG, max_alerted_std_m=limit)
        bank, _, _, _ = track(walker(1.4), CAM, 3, 12, bank=TrackBank(cfg, 1))
        assert bank.state[0] == CONFIRMED
        assert step(bank, 14, [(0, walker(1.4)(14), CAM, True)]).det_track.tolist() == [0]
        bank._predict(100.0)  # 86 s unseen, less than lost_after_s: still confirmed
        std_m = float(np.sqrt(np.linalg.eigvalsh(bank.P[0, :2, :2])[-1]))
        ev = step(bank, 100.0, [(0, bank.x[0, :2] + (30.0, 0.0), CAM, True)])
        took[limit] = (std_m, ev.det_track.tolist(), ev.created.tolist(), bank.fuse_duplicates().merged.tolist())
        assert bank.state[0] == CONFIRMED
    assert took[50.0][0] > 50.0 and took[50.0][1:] == ([1], [1], [])
    assert took[1e7][1:] == ([0], [], [])
    tight = TrackBank(dataclasses.replace(CFG, max_alerted_std_m=1.0), 1)
    step(tight, 0, [(0, (0.0, 0.0), CAM, True)])
    assert step(tight, 5, [(0, (10.0, 0.0), CAM, True)]).det_track.tolist() == [0]  # tentative, 25 m wide


def test_diffuse_tracks_lose_detections_to_new_tracks():
    bank, _, _, _ = track(walker(1.4), CAM, 3, 10)
    far = walker(1.4)(400) + (0.0, 150.0)  # 400 s on: the prediction is ~1.4 km wide
    ev = step(bank, 400, [(0, far, CAM, True)])
    assert ev.created.tolist() == [1]


def test_determinism_and_reset():
    def run():
        bank, events, est, _ = track(walker(1.4), NOISY, 12, 40)
        return est, [ev.det_track.tolist() for ev in events]

    a, b = run(), run()
    assert np.array_equal(a[0], b[0]) and a[1] == b[1]
    bank, _, _, _ = track(walker(1.4), NOISY, 12, 10)
    bank.reset(3)
    assert len(bank) == 0 and bank.known.shape == (3, 0)
    assert step(bank, 0, [(2, (0.0, 0.0), NOISY, True)]).created.tolist() == [0]


def test_bad_inputs_are_refused():
    bank = TrackBank(CFG, 2)
    step(bank, 5.0)
    with pytest.raises(ValueError, match="time"):
        step(bank, 4.0)
    with pytest.raises(ValueError, match="drone index"):
        step(bank, 6.0, [(2, (0.0, 0.0), NOISY, True)])
    with pytest.raises(ValueError, match="positive definite"):
        step(bank, 6.0, [(0, (0.0, 0.0), np.zeros((2, 2)), True)])
    with pytest.raises(ValueError, match="known"):
        bank.known = np.zeros((3, 0), dtype=bool)


def test_snapshot_holds_the_live_tracks():
    bank, _, _, _ = track(walker(0.0), CAM, 0, 30)  # rejected at 20 s
    step(bank, 30, [(0, (900.0, 900.0), CAM, True)])
    snap = bank.snapshot()
    assert snap.ids.tolist() == [1] and snap.state.tolist() == [TENTATIVE]
    assert snap.ids.dtype == np.int64 and snap.state.dtype == np.int8
    assert snap.xy.shape == (1, 2) and snap.cov.shape == (1, 2, 2) and snap.known.shape == (1, 1)
    assert snap.first_t_s.tolist() == [30.0] and np.isnan(snap.confirm_t_s).all()
    assert TRACK_STATES[snap.state[0]] == "tentative"


@pytest.mark.parametrize(("table", "key"), [
    ("gate_chi2 = 0.5", "tracking.gate_chi2"),
    ("confirm_n = 100", "tracking.confirm_n"),
    ("reject_static = 1", "tracking.reject_static"),
    ("lost_misses = 2.5", "tracking.lost_misses"),
    ("gnss_std_m = -1.0", "tracking.gnss_std_m"),
    ("confirm_m = 6\nconfirm_n = 5", "tracking.confirm_m"),
    ("confirm_after = 3", "tracking.confirm_after"),
])
def test_bad_tracking_keys_name_the_key(tmp_path, table, key):
    f = tmp_path / "bad.toml"
    f.write_text(f'extends = "normal"\n[tracking]\n{table}\n')
    with pytest.raises(ScenarioError, match=rf"bad.toml.*'?{key}'?"):
        twin.load_scenario(f)


def test_tracking_table_loads_and_overrides(tmp_path):
    assert twin.load_scenario("normal").tracking == TrackingConfig()
    f = tmp_path / "ok.toml"
    f.write_text('extends = "normal"\n[tracking]\nconfirm_m = 2\nconfirm_n = 2\nreject_static = false\n')
    sc = twin.load_scenario(f)
    assert (sc.tracking.confirm_m, sc.tracking.confirm_n, sc.tracking.reject_static) == (2, 2, False)
    assert twin.apply_overrides(sc, **{"tracking.gate_chi2": 9.21}).tracking.gate_chi2 == 9.21
    with pytest.raises(ScenarioError, match="tracking.confirm_m"):
        twin.apply_overrides(sc, **{"tracking.confirm_m": 3})


LEGAL = {(TENTATIVE, CONFIRMED), (TENTATIVE, REJECTED), (CONFIRMED, LOST), (LOST, CONFIRMED)}

streams = st.lists(st.tuples(
    st.lists(st.tuples(st.integers(0, 2), st.floats(0, 150), st.floats(0, 150), st.floats(0.5, 20.0), st.booleans()),
             max_size=5),
    st.lists(st.tuples(st.integers(0, 2), st.floats(0, 150), st.floats(0, 150)), max_size=3),
    st.floats(0.1, 30.0),
    st.booleans(),
), min_size=1, max_size=25)


@settings(max_examples=40, deadline=None)
@given(streams)
def test_random_streams_keep_the_invariants(stream):
    banks = [TrackBank(dataclasses.replace(CFG, static_window_s=3.0, lost_misses=3), 3) for _ in range(2)]
    seen, gone, state, t = set(), set(), {}, 0.0
    for dets, looks, dt, share in stream:
        t += dt
        d = [(i, (x, y), std**2 * np.eye(2), vis) for i, x, y, std, vis in dets]
        lk = [(i, (x, y)) for i, x, y in looks]
        evs = [step(bank, t, d, lk) for bank in banks]
        bank = banks[0]
        assert set(evs[0].det_track.tolist()) <= set(bank.ids.tolist())
        new = evs[0].created.tolist()
        assert all(i > max(seen, default=-1) for i in new) and new == sorted(new)
        seen |= set(new)
        if share:
            for b in banks:
                b.known = b.known | b.known.any(0)
        merged = [b.fuse_duplicates().merged.tolist() for b in banks]
        assert merged[0] == merged[1]
        gone |= set(evs[0].dropped.tolist()) | {m[0] for m in merged[0]}
        ids = bank.ids.tolist()
        assert len(set(ids)) == len(ids) and ids == sorted(ids) and not set(ids) & gone and set(ids) <= seen
        assert np.allclose(bank.P, bank.P.transpose(0, 2, 1))
        assert (np.linalg.eigvalsh(bank.P)[:, 0] > 0).all()
        assert bank.known.shape == (3, len(ids)) and bank.known.any(0).all()
        for k, s in zip(ids, bank.state.tolist(), strict=True):
            assert state.get(k, TENTATIVE) == s or (state.get(k, TENTATIVE), s) in LEGAL
            state[k] = s
        assert np.array_equal(bank.x, banks[1].x) and np.array_equal(bank.state, banks[1].state)


def _fly(scenario: str, seed: int, **overrides):
    from agents.episode import run_episode
    from agents.registry import make_policy

    env = twin.make_env(scenario, n_drones=12, max_steps=300, **{"sensor.kind": "analytic", **overrides})
    recs = []

    class Keep:
        def on_reset(self, header):
            pass

        def on_step(self, rec):
            recs.append(rec)

    m = run_episode(env, make_policy("idleness", env), seed=seed, listeners=[Keep()])
    return m, recs


def test_in_the_world_an_alert_is_a_confirmed_track():
    """adversarial (25 decoys, 3 emitters): with the tracker each alert is one track_confirmed event
    with its track id, tracks are in the step records, and false alarms fall far below the one
    alert per detection of tracking.enabled = false (measured, seed 0: 120/h against 972/h, and
    detection 50 against 33 %, with the active confirmation of the idleness patroller)."""
    on, recs = _fly("adversarial", 0)
    off, _ = _fly("adversarial", 0, **{"tracking.enabled": False})
    events = [e for r in recs for e in r.events]
    confirmed = [e for e in events if e.kind == "track_confirmed"]
    assert on["alerts"] == len(confirmed) == sum(len(r.alert_xy) for r in recs) > 0
    assert len({e.track for e in confirmed}) == len(confirmed) and all(e.track >= 0 for e in confirmed)
    assert {e.track for e in events if e.kind == "track_new"} >= {e.track for e in confirmed}
    assert sum(e.kind == "false_alarm" for e in events) == sum(e.intruder < 0 for e in confirmed)
    assert any(len(r.track_id) for r in recs) and all(r.track_cov.shape == (len(r.track_id), 2, 2) for r in recs)
    assert off["tracks_started"] == 0 and on["tracks_started"] > 0
    assert on["false_alarms_per_h"] * 5 < off["false_alarms_per_h"], (on, off)


def test_a_close_look_is_needed_to_confirm_when_asked():
    """tracking.confirm_max_agl_m: idleness's re-look descends to 50 m, so with 40 m no track ever confirms
    (tracks still start from the 80-m looks), and with 60 m they do."""
    none, _ = _fly("adversarial", 0, **{"tracking.confirm_max_agl_m": 40.0})
    close, recs = _fly("adversarial", 0, **{"tracking.confirm_max_agl_m": 60.0})
    assert none["alerts"] == 0 and none["tracks_started"] > 0
    assert close["alerts"] > 0
    assert sum(e.kind == "track_confirmed" for r in recs for e in r.events) == close["alerts"]
