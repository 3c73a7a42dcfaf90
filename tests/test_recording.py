"""Recorders: MCAP contents (read back with the independent mcap reader), Rerun files
(checked with ``rerun rrd verify``), no influence on the simulation, the simulate CLI."""

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

import twin
from agents.episode import run_episode
from agents.registry import make_policy
from bordertwin.cli import main
from recorders import EPOCH_NS, McapRecorder, RecorderError, attach_recorders, close_recorders
from recorders.schema import decode_step, header_from_json, header_to_json
from replay import verify
from replay.reader import read_recording

RERUN = Path(sys.executable).parent / "rerun"


class Collect:
    def __init__(self):
        self.records = []

    def on_reset(self, header):
        self.header = header

    def on_step(self, rec):
        self.records.append(rec)


class WithFrames:
    """Adds grey test frames for scanning drones, as a camera-equipped twin would."""

    def __init__(self, inner):
        self.inner = inner
        self.wants_coverage_grid = getattr(inner, "wants_coverage_grid", False)

    def on_reset(self, header):
        self.inner.on_reset(header)

    def on_step(self, rec):
        frames = {int(i): np.full((32, 48), 40 + 10 * int(i), dtype=np.uint8) for i in np.nonzero(rec.scanning)[0]}
        self.inner.on_step(_Proxy(rec, frames))

    def close(self):
        self.inner.close()


class _Proxy:
    def __init__(self, rec, frames):
        self._rec, self.camera_frames = rec, frames

    def __getattr__(self, name):
        return getattr(self._rec, name)


def record(tmp_path, scenario="adversarial", seed=1, steps=60, rrd=False, images=True, listeners=()):
    env = twin.make_env(scenario, n_drones=4, max_steps=steps)
    recs = attach_recorders(env, tmp_path, "ep", rrd=rrd, images=images, policy_name="random")
    col = Collect()
    env.add_listener(col)
    for lis in listeners:
        env.add_listener(lis)
    metrics = run_episode(env, make_policy("random", env), seed=seed)
    close_recorders(env, recs)
    return tmp_path / "ep.mcap", col, metrics


def rrd_verify(path):
    res = subprocess.run([str(RERUN), "rrd", "verify", str(path)], capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stdout + res.stderr


def test_recording_does_not_change_the_simulation(tmp_path):
    _, with_rec, _ = record(tmp_path, rrd=True)
    env = twin.make_env("adversarial", n_drones=4, max_steps=60)
    bare = Collect()
    env.add_listener(bare)
    run_episode(env, make_policy("random", env), seed=1)
    assert len(bare.records) == len(with_rec.records) == 60
    for a, b in zip(bare.records, with_rec.records, strict=True):
        for name in ("pos_m", "vel_mps", "alt_msl_m", "battery_wh", "status", "actions", "rewards", "intruder_xy"):
            np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
        assert list(map(repr, a.events)) == list(map(repr, b.events))


def test_mcap_reads_back_with_the_independent_reader(tmp_path):
    path, col, _ = record(tmp_path)
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        assert summary.statistics.message_count > 0
        assert {c.compression for c in summary.chunk_indexes} == {"zstd"}
        names = {s.name for s in summary.schemas.values()}
        assert {"foxglove.SceneUpdate", "foxglove.Log", "bordertwin.StepState", "bordertwin.Metrics"} <= names
        meta = {m.name: m.metadata for m in reader.iter_metadata()}["bordertwin"]
        decoded = list(reader.iter_decoded_messages())
    assert meta["seed"] == "1" and meta["policy"] == "random" and meta["scenario_name"] == "adversarial"
    assert meta["scenario_text"] == col.header.scenario_text
    resolved = json.loads(meta["scenario_resolved"])
    assert resolved["swarm"]["n_drones"] == 4 and resolved["episode"]["max_steps"] == 60
    assert header_to_json(header_from_json(meta["header"])) == header_to_json(col.header)
    by_topic = {}
    for _schema, channel, message, proto in decoded:
        by_topic.setdefault(channel.topic, []).append((message.log_time, proto))
    assert len(decoded) == summary.statistics.message_count
    states = by_topic["/bordertwin/state"]
    assert [t for t, _ in states] == [EPOCH_NS + k * 1_000_000_000 for k in range(1, 61)]
    for (_, proto), live in zip(states, col.records, strict=True):
        back = decode_step(proto)
        np.testing.assert_array_equal(back.pos_m, live.pos_m)
        np.testing.assert_array_equal(back.actions, live.actions)
        assert list(map(repr, back.events)) == list(map(repr, live.events))
        assert back.reward_terms.keys() == live.reward_terms.keys()
    # the scene: a static map first, then drones at altitude each step
    t0, first = by_topic["/scene"][0]
    assert t0 == EPOCH_NS and first.entities[0].id == "map" and len(first.entities[0].lines) >= 1
    _, scene10 = by_topic["/scene"][10]
    drones = next(e for e in scene10.entities if e.id == "drones")
    live = col.records[9]
    alive = np.nonzero(live.status == 0)[0]
    assert [s.pose.position.z for s in drones.spheres] == pytest.approx(live.alt_msl_m[alive].tolist())
    n_events = sum(len(r.events) for r in col.records)
    assert n_events > 0 and len(by_topic["/events"]) == n_events
    assert {p.name for _, p in by_topic["/events"]} <= set(twin.records.EVENT_KINDS)
    assert len(by_topic["/bordertwin/metrics"]) == 60


def test_camera_frames_are_written_as_jpeg_and_can_be_dropped(tmp_path):
    env = twin.make_env("normal", n_drones=4, max_steps=30)
    with_img = WithFrames(McapRecorder(tmp_path / "img.mcap"))
    without = WithFrames(McapRecorder(tmp_path / "noimg.mcap", images=False))
    env.add_listener(with_img)
    env.add_listener(without)
    col = Collect()
    env.add_listener(col)
    run_episode(env, make_policy("random", env), seed=0)
    with_img.close()
    without.close()
    rec = read_recording(tmp_path / "img.mcap")
    image_topics = {t: n for t, n in rec.topics.items() if t.endswith("/image")}
    n_scanning = sum(int(r.scanning.sum()) for r in col.records)
    assert n_scanning > 0 and sum(image_topics.values()) == n_scanning
    m = next(m for m in rec.scan.messages if m.topic == "/drones/drone_1/image")
    from replay.reader import decoder_for_scan

    img = decoder_for_scan(rec.scan)(m)
    assert img.format == "jpeg" and img.frame_id == "drone_1_camera"
    pixels = cv2.imdecode(np.frombuffer(img.data, np.uint8), cv2.IMREAD_UNCHANGED)
    assert pixels.shape == (32, 48) and abs(int(pixels.mean()) - 50) <= 2
    assert not any(t.endswith("/image") for t in read_recording(tmp_path / "noimg.mcap").topics)


def test_rrd_file_passes_rerun_verify(tmp_path):
    record(tmp_path, rrd=True)
    assert (tmp_path / "ep.rrd").stat().st_size > 10_000
    rrd_verify(tmp_path / "ep.rrd")


def test_existing_files_are_not_overwritten_without_force(tmp_path):
    env = twin.make_env("normal", n_drones=4, max_steps=10)
    (tmp_path / "ep.mcap").write_bytes(b"keep")
    with pytest.raises(RecorderError, match="exists"):
        attach_recorders(env, tmp_path, "ep")
    assert (tmp_path / "ep.mcap").read_bytes() == b"keep"
    with pytest.raises(RecorderError, match="--rerun"):
        attach_recorders(env, tmp_path / "new", "ep", rerun="nowhere")
    assert not (tmp_path / "new").exists()
    recs = attach_recorders(env, tmp_path, "ep", force=True)
    run_episode(env, make_policy("random", env), seed=0)
    close_recorders(env, recs)
    assert read_recording(tmp_path / "ep.mcap").steps[-1].step == 10


def test_a_second_episode_goes_to_a_new_file(tmp_path):
    env = twin.make_env("normal", n_drones=4, max_steps=10)
    rec = McapRecorder(tmp_path / "ep.mcap")
    env.add_listener(rec)
    run_episode(env, make_policy("random", env), seed=0)
    run_episode(env, make_policy("random", env), seed=5)
    rec.close()
    assert rec.paths == [tmp_path / "ep.mcap", tmp_path / "ep-1.mcap"]
    assert [read_recording(p).header.seed for p in rec.paths] == [0, 5]


def test_simulate_records_by_default_and_respects_no_record(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    args = ["simulate", "--drones", "4", "--steps", "20", "--seed", "2"]
    assert main(args) == 0
    out = capsys.readouterr().out
    path = tmp_path / "runs" / "simulate-000" / "normal-random-seed2.mcap"
    assert f"recorded {Path('runs') / 'simulate-000' / 'normal-random-seed2.mcap'}" in out and path.is_file()
    assert read_recording(path).header.seed == 2
    assert main([*args, "--no-record"]) == 0
    assert not (tmp_path / "runs" / "simulate-001").exists()
    assert main([*args, "--out", "mine", "--rrd", "--no-images"]) == 0
    rrd_verify(tmp_path / "mine" / "normal-random-seed2.rrd")
    capsys.readouterr()
    assert main([*args, "--out", "mine"]) == 2
    err = capsys.readouterr().err.strip()
    assert "exists" in err and "--force" in err and len(err.splitlines()) == 1
    assert main([*args, "--out", "mine", "--force", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["recording"] == [str(Path("mine") / "normal-random-seed2.mcap")]


def test_packed_spheres_decode_like_ordinary_protobuf():
    from foxglove_schemas_protobuf.SceneEntity_pb2 import SceneEntity

    from recorders.mcap_recorder import _SPHERES, DRONE_SIZE_M

    xyz = np.array([[0.0, -3.5, 120.25], [4999.75, 1e-7, 0.0]])
    rgb = np.array([[0.2, 0.4, 1.0], [0.0, 0.8, 0.2]])
    packed = _SPHERES.encode(x=xyz[:, 0], y=xyz[:, 1], z=xyz[:, 2], r=rgb[:, 0], g=rgb[:, 1], b=rgb[:, 2])
    e = SceneEntity.FromString(packed)
    assert len(e.spheres) == 2
    for s, p, c in zip(e.spheres, xyz, rgb, strict=True):
        assert [s.pose.position.x, s.pose.position.y, s.pose.position.z] == p.tolist()
        assert [s.color.r, s.color.g, s.color.b, s.color.a] == [*c.tolist(), 1.0]
        assert s.size.x == s.size.y == s.size.z == DRONE_SIZE_M and s.pose.orientation.w == 1.0


def test_seen_cell_runs_round_trip():
    from recorders.schema import cells_of, runs_of

    rng = np.random.default_rng(0)
    for n in (0, 1, 2, 50, 400):
        idx = np.unique(rng.integers(0, 600, n))
        runs = runs_of(idx)
        assert np.array_equal(cells_of(runs), idx)
        assert len(runs) <= 2 * len(idx)
    assert runs_of(np.array([3, 4, 5, 9, 10, 20])).tolist() == [3, 3, 9, 2, 20, 1]


def test_the_twin_camera_frames_are_recorded_and_replayed(tmp_path):
    env = twin.make_env("normal", n_drones=4, max_steps=12, **{"sensor.kind": "camera"})
    recs = attach_recorders(env, tmp_path, "cam", policy_name="random")
    col = Collect()
    env.add_listener(col)
    run_episode(env, make_policy("random", env), seed=0)
    close_recorders(env, recs)
    n_frames = sum(len(r.camera_frames or {}) for r in col.records)
    rec = read_recording(tmp_path / "cam.mcap")
    assert n_frames > 0 and sum(n for t, n in rec.topics.items() if t.endswith("/image")) == n_frames
    assert verify(rec).ok
    assert main(["replay", str(tmp_path / "cam.mcap"), "--rrd", str(tmp_path / "cam.rrd")]) == 0
    rrd_verify(tmp_path / "cam.rrd")
    env = twin.make_env("normal", n_drones=4, max_steps=5, **{"sensor.kind": "camera"})
    recs = attach_recorders(env, tmp_path, "noimg", images=False)
    run_episode(env, make_policy("random", env), seed=0)
    close_recorders(env, recs)
    assert not any(t.endswith("/image") for t in read_recording(tmp_path / "noimg.mcap").topics)
