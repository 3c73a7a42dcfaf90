"""Detectors: hand-built matching cases with decoys, confirmation, and the shipped CNN vs the classical one."""

from __future__ import annotations

import numpy as np
import pytest

import twin
from twin.camera import VEHICLE, Camera, Frames, SceneObjects
from twin.detector import AlertConfirmer, ClassicalDetector, CNNDetector, Detections, default_weights_path
from twin.detector_training import (
    FrameSampler,
    LabelledFrames,
    average_precision,
    evaluate,
    match_frames,
    sample_frames,
)
from twin.sensing import match_alerts, repeat_alerts
from twin.terrain import OPEN, build_map

SC = twin.load_scenario("normal")


@pytest.fixture(scope="module")
def camera():
    return Camera(SC.sensor, SC.map)


@pytest.fixture(scope="module")
def border_map():
    return build_map(SC.map)


def test_match_alerts_counts_decoys_and_clutter_as_false_alarms():
    intruder_xy = np.array([[100.0, 100.0], [500.0, 500.0]])
    ids = np.array([7, 9])
    alerts = np.array([
        [110.0, 95.0],  # 11.2 m from intruder 7: true positive
        [140.0, 100.0],  # 40 m from 7: still within 50 m
        [300.0, 300.0],  # on a decoy, far from both: false alarm
        [551.0, 500.0],  # 51 m from 9: false alarm
        [480.0, 470.0],  # 36 m from 9
    ])
    np.testing.assert_array_equal(match_alerts(alerts, intruder_xy, ids, 50.0), [7, 7, -1, -1, 9])
    assert (match_alerts(alerts, np.zeros((0, 2)), np.zeros(0, np.int64), 50.0) == -1).all()


def test_repeat_alerts_merge_within_radius_of_recent_or_earlier_alerts():
    recent = np.array([[0.0, 0.0]])
    alerts = np.array([
        [30.0, 40.0],  # 50 m from the recent alert: a repeat
        [200.0, 0.0],  # new
        [240.0, 0.0],  # 40 m from the previous new one: a repeat
        [300.0, 0.0],  # 60 m from that (the repeat at 240 does not extend it): new
    ])
    np.testing.assert_array_equal(repeat_alerts(alerts, recent, 50.0), [True, False, True, False])
    assert not repeat_alerts(alerts[:1], np.zeros((0, 2)), 50.0).any()


class FalseAlarms:
    """Env listener keeping (time, position) of every false alert."""

    def __init__(self):
        self.kept = []

    def on_reset(self, header):
        pass

    def on_step(self, rec):
        self.kept.extend((rec.t_s, xy) for xy in rec.alert_xy[rec.alert_intruder < 0])


def test_env_counts_a_spot_seen_in_consecutive_frames_as_one_false_alarm():
    """Clutter on every frame of a drone hovering high, one alert per detection (no tracker): with
    merging, every false alarm kept is more than match_radius_m from every alert of the previous
    alert_merge_s. With the tracker (the default) the same clutter confirms no track at all."""
    counts = {}
    for merge_s, tracking in ((0.0, False), (60.0, False), ("tracked", True)):
        env = twin.make_env("normal", n_drones=1, max_steps=40, **{
            "sensor.kind": "analytic", "sensor.clutter_per_frame": 1.0,
            "sensor.alert_merge_s": 0.0 if tracking else merge_s, "tracking.enabled": tracking,
            "drone.start_agl_m": 150.0, "intruders.rate_per_h": 0.0, "intruders.initial_count": 0,
            "decoys.count": 0, "decoys.emitters": 0})
        listener = FalseAlarms()
        env.add_listener(listener)
        env.reset(seed=3)
        while env.agents:
            env.step({a: np.array([0, 0, 0, 1, 0], np.float32) for a in env.agents})
        kept = listener.kept
        counts[merge_s] = len(kept)
        if merge_s == 60.0:
            for k, (t, xy) in enumerate(kept):
                for t2, xy2 in kept[:k]:
                    assert t - t2 >= merge_s or np.hypot(*(xy - xy2)) > env.scenario.sensor.match_radius_m
    assert counts[0.0] >= 30 and counts[60.0] <= 0.5 * counts[0.0], counts  # measured 41 and 8
    assert counts["tracked"] == 0, counts


def _hand_frames(n_frames: int) -> LabelledFrames:
    poses = np.tile([[1000.0, 900.0, 80.0, 0.0]], (n_frames, 1))
    res = 128
    frames = Frames(np.zeros((n_frames, res, res), np.uint8), np.zeros((n_frames, res, res), np.float32), poses,
                    np.full(n_frames, 0.875), np.ones(n_frames, bool))
    return LabelledFrames(
        frames, np.full(n_frames, 1e4), np.zeros(n_frames), np.zeros(n_frames), np.full(n_frames, OPEN),
        intruder_frame=np.array([0, 0, 1]), intruder_xy=np.array([[1000.0, 900.0], [1030.0, 900.0], [990.0, 880.0]]),
        intruder_kind=np.zeros(3, np.int64), intruder_cover=np.full(3, OPEN),
        decoy_frame=np.array([0, 1]), decoy_xy=np.array([[980.0, 920.0], [1010.0, 870.0]]))


def test_frame_matching_hand_built_case_with_decoys():
    data = _hand_frames(2)
    det = Detections(
        frame=np.array([0, 0, 0, 0, 1, 1]),
        score=np.array([0.9, 0.8, 0.7, 0.6, 0.95, 0.55]),
        uv_px=np.zeros((6, 2)),
        xy_m=np.array([
            [1001.0, 901.0],  # hit on intruder 0 (1.4 m)
            [1000.5, 899.0],  # duplicate on intruder 0: neither hit nor false alarm
            [981.0, 921.0],  # decoy: false alarm, counted as decoy
            [1060.0, 950.0],  # nothing: false alarm
            [1009.0, 871.0],  # frame 1 decoy: false alarm; intruder 2 at 990, 880 missed
            [1030.0, 900.0],  # intruder 1 sits in frame 0, not frame 1: false alarm
        ]),
    )
    m = match_frames(data, det)
    np.testing.assert_array_equal(m.hit, [True, False, False])
    np.testing.assert_array_equal(m.true_positive, [True, False, False, False, False, False])
    np.testing.assert_array_equal(m.false_alarm, [False, False, True, True, True, True])
    np.testing.assert_array_equal(m.decoy_alarm, [False, False, True, False, True, False])
    o = evaluate(data, det)["overall"]
    assert o["recall"] == pytest.approx(1 / 3)
    assert o["precision"] == pytest.approx(1 / 5)
    assert o["false_alarms_per_100_frames"] == pytest.approx(200.0)
    # best first, duplicate dropped: FA 0.95, TP 0.9, FA, FA, FA -> the one TP at precision 1/2
    assert average_precision(data, det) == pytest.approx(0.5 / 3)
    assert evaluate(data, det.above(0.85))["overall"]["precision"] == pytest.approx(0.5)


def test_alert_confirmation_needs_k_detections_in_window():
    c = AlertConfirmer(k=2, window_s=10.0, radius_m=50.0)
    assert not c.confirm(0.0, np.array([[0.0, 0.0]]))[0]
    np.testing.assert_array_equal(c.confirm(5.0, np.array([[30.0, 0.0], [500.0, 0.0]])), [True, False])
    assert not c.confirm(16.0, np.array([[500.0, 40.0]]))[0]  # the one at t=5 is 40 m away but 11 s old
    assert c.confirm(17.0, np.array([[500.0, 0.0]]))[0]  # the one at t=16 is 1 s old and 40 m away
    single = AlertConfirmer(k=1, window_s=10.0, radius_m=50.0)
    assert single.confirm(0.0, np.array([[1.0, 2.0]])).all()


def test_classical_detector_finds_a_vehicle_at_its_ground_position(camera):
    pose = np.array([[2000.0, 700.0, 70.0, 1.0]])
    xy = np.array([[2012.0, 690.0]])
    fr = camera.render(pose, np.zeros(1), np.full(1, 1e4), np.zeros(1), np.zeros(1),
                       SceneObjects(xy, np.array([VEHICLE]), np.zeros(1), np.array([40.0])), np.random.default_rng(0))
    det = ClassicalDetector(camera).detect(fr, 0.5)
    assert len(det.frame) >= 1
    best = det.xy_m[np.argmax(det.score)]
    assert np.hypot(*(best - xy[0])) < 2.0


def test_shipped_weights_are_small_and_load_safely(camera):
    path = default_weights_path()
    assert path.is_file() and path.stat().st_size < 200_000
    det = CNNDetector(camera)
    assert sum(p.numel() for p in det.net.parameters()) < 20_000
    assert det.logit_offset < 0  # undoes the positive weighting of training


# Held-out frames from a seed the training never used (it draws from seed 0); numbers in
# docs/detector.md. Measured here: average precision cnn 0.666 vs classical 0.447; at the
# default threshold recall 0.454 vs 0.304 and precision 0.872 vs 0.707.
def test_cnn_beats_classical_on_held_out_frames(camera, border_map):
    data = sample_frames(camera, border_map, 400, np.random.default_rng(424242))
    thr = SC.sensor.threshold
    res, ap = {}, {}
    for d in (ClassicalDetector(camera), CNNDetector(camera)):
        every = d.detect(data.frames, 0.02)
        res[d.name] = evaluate(data, every.above(thr))["overall"]
        ap[d.name] = average_precision(data, every)
    assert ap["cnn"] > ap["classical"] + 0.08
    assert ap["cnn"] >= 0.64
    assert res["cnn"]["recall"] > res["classical"]["recall"]
    assert res["cnn"]["precision"] > res["classical"]["precision"]


def test_cnn_recall_and_precision_at_default_altitude(camera, border_map):
    agl = SC.drone.start_agl_m  # 80 m, where the swarm starts
    clear = FrameSampler(agl_m=(agl - 5.0, agl + 5.0), visibility_m=(10_000.0,), rain_mm_per_h=(0.0,),
                         jam_fraction=0.0)
    data = sample_frames(camera, border_map, 300, np.random.default_rng(777), clear)
    r = evaluate(data, CNNDetector(camera).detect(data.frames, SC.sensor.threshold))["overall"]
    assert r["recall"] >= RECALL_AT_80M - 0.06
    assert r["precision"] >= PRECISION_AT_80M - 0.05


# measured on this set (300 clear frames at 75-85 m, seed 777, 419 intruders in view)
RECALL_AT_80M = 0.723
PRECISION_AT_80M = 0.907


def test_detector_cli_trains_evaluates_and_rejects_bad_input(tmp_path, capsys):
    from bordertwin.cli import main

    out = tmp_path / "w.pt"
    assert main(["detector", "train", "--steps", "3", "--batch", "4", "--heldout", "16", "--maps", "0",
                 "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert out.is_file() and "held-out (16 frames" in text and "14225 parameters" in text  # the shipped width, 16
    assert main(["detector", "eval", "--frames", "24", "--weights", str(out), "--json"]) == 0
    import json

    res = json.loads(capsys.readouterr().out)["results"]
    assert set(res) == {"classical", "cnn"} and res["cnn"]["overall"]["frames"] == 24
    assert set(res["cnn"]["by_altitude"]) == {"30-50 m", "50-70 m", "70-90 m", "90-110 m", "110-130 m", "130-150 m"}
    assert main(["detector", "eval", "--weights", str(tmp_path / "missing.pt")]) == 2
    assert "no such weights file" in capsys.readouterr().err
    assert main(["detector", "eval", "--scenario", "storm", "--own-weather", "--frames", "12", "--weights", str(out),
                 "--json"]) == 0
    res = json.loads(capsys.readouterr().out)["results"]["cnn"]
    assert res["by_visibility"]["fog < 1 km"]["frames"] == 12  # storm's 800 m, every frame
    kinds = res["by_kind"]
    assert set(kinds) == {"person", "vehicle"}
    assert kinds["person"]["intruders"] + kinds["vehicle"]["intruders"] == res["overall"]["intruders"]


def test_the_shipped_cnn_finds_vehicles_in_storm_fog(camera, border_map):
    """In storm's weather (800 m fog, 8 mm/h rain) at the weather patrol height, 55-65 m, the shipped CNN finds
    most people and two vehicles in five in view, although a vehicle's contrast is 25-50 grey levels against a person's
    200-400: 76.3 % of 118 people and 40.4 % of 114 vehicles on this set. The CNN shipped until stop 29, trained on
    fewer vehicles and less fog, found 70.3 % and 14.0 % (docs/detector.md)."""
    sc = twin.load_scenario("storm")
    spec = FrameSampler(agl_m=(55.0, 65.0), visibility_m=(sc.weather.visibility_m,),
                        rain_mm_per_h=(sc.weather.rain_mm_per_h,), jam_fraction=0.0, vehicle_fraction=0.5,
                        decoys_per_frame=0.0, forest_bias=0.0, intruders_per_frame=2.0)
    data = sample_frames(camera, border_map, 120, np.random.default_rng(11), spec)
    kinds = evaluate(data, CNNDetector(camera).detect(data.frames, sc.sensor.threshold))["by_kind"]
    assert kinds["person"]["intruders"] > 80 and kinds["vehicle"]["intruders"] > 80
    assert kinds["person"]["recall"] > 0.68 and kinds["vehicle"]["recall"] > 0.3


def test_analytic_defaults_are_the_calibration_of_the_shipped_cnn(camera, border_map):
    """``bordertwin detector calibrate --frames-per-bin 150 --seed 31337`` gave the
    SensorConfig defaults; retraining the CNN without recalibrating fails here."""
    from twin.config import SensorConfig
    from twin.detector_training import CALIBRATED_KEYS, calibrate_analytic

    fit = calibrate_analytic(camera, border_map, CNNDetector(camera), np.random.default_rng(31337), 150, 0.5)
    d = SensorConfig()
    for key in CALIBRATED_KEYS:
        assert fit[key] == pytest.approx(getattr(d, key), rel=0.02), key
    assert fit["measured_recall_by_altitude"]["35"] > 0.9 > 0.4 > fit["measured_recall_by_altitude"]["145"]


def test_calibrate_cli_rejects_too_few_frames(capsys):
    from bordertwin.cli import main

    assert main(["detector", "calibrate", "--frames-per-bin", "5"]) == 2
    assert "--frames-per-bin" in capsys.readouterr().err


def test_precision_recall_curve_and_average_precision_on_a_hand_built_case():
    """Two intruders, three detections: best a hit, then a false alarm, then the second hit."""
    from twin.detector_training import precision_recall_curve

    frames = Frames(np.zeros((1, 4, 4), np.uint8), np.zeros((1, 4, 4), np.float32), np.zeros((1, 4)),
                    np.ones(1), np.ones(1, bool))
    data = LabelledFrames(frames, np.ones(1), np.zeros(1), np.zeros(1), np.zeros(1, np.int64),
                          np.zeros(2, np.int64), np.array([[0.0, 0.0], [50.0, 0.0]]), np.zeros(2, np.int64),
                          np.zeros(2, np.int64), np.zeros(0, np.int64), np.zeros((0, 2)))
    det = Detections(np.zeros(3, np.int64), np.array([0.9, 0.8, 0.7]), np.zeros((3, 2)),
                     np.array([[1.0, 0.0], [20.0, 0.0], [49.0, 0.0]]))
    recall, precision, score = precision_recall_curve(data, det)
    np.testing.assert_allclose(recall, [0.5, 0.5, 1.0])
    np.testing.assert_allclose(precision, [1.0, 0.5, 2 / 3])
    np.testing.assert_allclose(score, [0.9, 0.8, 0.7])
    assert average_precision(data, det) == pytest.approx((1.0 + 2 / 3) / 2)


def test_frames_from_several_maps_concatenate_with_their_labels(camera, border_map):
    from twin.detector_training import concat_frames

    a = sample_frames(camera, border_map, 5, np.random.default_rng(3))
    b = sample_frames(camera, border_map, 4, np.random.default_rng(4))
    both = concat_frames([a, b])
    assert len(both.frames.images) == 9 and len(both.intruder_xy) == len(a.intruder_xy) + len(b.intruder_xy)
    np.testing.assert_array_equal(both.intruder_frame, np.concatenate([a.intruder_frame, b.intruder_frame + 5]))
    np.testing.assert_array_equal(both.decoy_frame, np.concatenate([a.decoy_frame, b.decoy_frame + 5]))
    np.testing.assert_array_equal(both.frames.images[5:], b.frames.images)


def test_hard_negative_buffer_keeps_frames_scored_high_away_from_intruders():
    import torch

    from twin.detector_training import HardNegatives

    buf = HardNegatives(capacity=3)
    x = torch.arange(4.0).reshape(4, 1, 1, 1)
    y = torch.zeros(4, 2, 2)
    y[1, 0, 0] = 1.0  # frame 1's high cell is an intruder: not a hard negative
    prob = torch.full((4, 2, 2), 0.1)
    prob[0, 1, 1] = prob[1, 0, 0] = prob[3, 0, 1] = 0.6
    buf.add(x, y, prob, 0.3)
    assert [float(v) for v in buf.x] == [0.0, 3.0]
    for _ in range(2):
        buf.add(x, y, prob, 0.3)
    assert len(buf.x) == 3 and [float(v) for v in buf.x] == [3.0, 0.0, 3.0]
    hx, hy = buf.draw(5, np.random.default_rng(0))
    assert hx.shape == (5, 1, 1, 1) and hy.shape == (5, 2, 2)


def test_detector_train_and_eval_on_generated_maps(tmp_path, capsys):
    from bordertwin.cli import main

    out = tmp_path / "w.pt"
    assert main(["detector", "train", "--steps", "2", "--batch", "4", "--heldout", "0", "--maps", "1",
                 "--hard-fraction", "0.5", "--flip", "--out", str(out)]) == 0
    assert "on 2 maps" in capsys.readouterr().out
    plot = tmp_path / "pr.png"
    assert main(["detector", "eval", "--frames", "6", "--maps", "2", "--weights", str(out),
                 "--pr-plot", str(plot)]) == 0
    text = capsys.readouterr().out
    assert "2 generated maps (seed 2000)" in text and plot.stat().st_size > 1000
    before = plot.read_bytes()
    assert main(["detector", "eval", "--frames", "6", "--weights", str(out), "--pr-plot", str(plot)]) == 2
    assert "--pr-plot" in capsys.readouterr().err and plot.read_bytes() == before  # not overwritten
    assert main(["detector", "eval", "--frames", "6", "--weights", str(out), "--pr-plot", str(plot), "--force"]) == 0
    capsys.readouterr()
    for bad, msg in ((["--maps", "-1"], "--maps"), (["--hard-fraction", "1"], "--hard-fraction"),
                     (["--maps", "1", "--map-seed", "2000"], "held-out maps' seed"), (["--width", "0"], "--width"),
                     (["--vehicle-fraction", "1.5"], "--vehicle-fraction"),
                     (["--visibility-m", "800,0"], "--visibility-m"), (["--rain-mm-per-h", "-1"], "--rain-mm-per-h"),
                     (["--decoys-per-frame", "-1"], "--decoys-per-frame")):
        assert main(["detector", "train", "--steps", "1", "--out", str(tmp_path / "x.pt"), *bad]) == 2
        assert msg in capsys.readouterr().err
        assert not (tmp_path / "x.pt").exists()
    with pytest.raises(SystemExit) as stop:
        main(["detector", "train", "--out", str(tmp_path / "x.pt"), "--visibility-m", "fog"])
    assert stop.value.code == 2 and "--visibility-m: expected comma-separated numbers" in capsys.readouterr().err


def test_training_frames_follow_the_sampler_options_and_the_weights_record_them(camera, border_map, tmp_path, capsys):
    """``--vehicle-fraction``, ``--decoys-per-frame``, ``--visibility-m`` and ``--rain-mm-per-h`` reach every
    training batch (a sampler with no intruders gives no positive cell) and are written into the weights beside
    the rest of the recipe."""
    import torch

    from bordertwin.cli import main
    from twin.detector_training import HardNegatives, TrainConfig, _batch

    empty = TrainConfig(batch=6, sampler=FrameSampler(intruders_per_frame=0.0))
    _, y = _batch([(camera, border_map)], empty, np.random.default_rng(0), HardNegatives(4))
    assert y.shape[0] == 6 and float(y.sum()) == 0.0
    _, y = _batch([(camera, border_map)], TrainConfig(batch=6), np.random.default_rng(0), HardNegatives(4))
    assert float(y.sum()) > 0.0
    out = tmp_path / "w.pt"
    assert main(["detector", "train", "--steps", "1", "--batch", "2", "--heldout", "0", "--maps", "0",
                 "--vehicle-fraction", "0.3", "--decoys-per-frame", "0.5", "--visibility-m", "10000,800",
                 "--rain-mm-per-h", "0,8", "--out", str(out)]) == 0
    capsys.readouterr()
    rec = torch.load(out, weights_only=True)["sampler"]
    assert rec["vehicle_fraction"] == 0.3 and rec["decoys_per_frame"] == 0.5
    assert tuple(rec["visibility_m"]) == (10_000.0, 800.0) and tuple(rec["rain_mm_per_h"]) == (0.0, 8.0)
    assert tuple(rec["agl_m"]) == FrameSampler().agl_m  # what the options leave alone keeps its default


def test_the_shipped_weights_are_what_detector_train_does_by_default():
    """``bordertwin detector train`` with no options is the shipped weights' recipe (TrainConfig's defaults), so
    the command in docs/detector.md retrains them; the weights file records the recipe it was trained with."""
    from dataclasses import asdict

    import torch

    from twin.detector_training import TRAIN_SAMPLER, TrainConfig

    blob = torch.load(default_weights_path(), weights_only=True)
    d = TrainConfig()
    for key in ("width", "seed", "steps", "maps", "map_seed", "hard_fraction", "flip"):
        assert blob[key] == getattr(d, key), key
    assert blob["sampler"] == asdict(TRAIN_SAMPLER)
    assert TRAIN_SAMPLER.vehicle_fraction > FrameSampler().vehicle_fraction  # trained on more vehicles than it meets
    assert TRAIN_SAMPLER.decoys_per_frame > FrameSampler().decoys_per_frame  # and more decoys
