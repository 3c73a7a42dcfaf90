"""Tracks in the recordings: the MCAP ``/tracks`` scene (entities per live track, covariance
ellipses, deletions), the Rerun track entities (live and replayed) and the audit's track lives,
from a scripted track sequence laid over the step records of a real small episode."""

import dataclasses
import json
import subprocess
from types import SimpleNamespace

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

import twin
from agents.episode import run_episode
from agents.registry import make_policy
from bordertwin.cli import main
from recorders import EPOCH_NS, McapRecorder, RerunRecorder
from recorders.mcap_recorder import ELLIPSE_POINTS, TRACKS_TOPIC, track_ellipses
from replay import audit, format_audit, read_recording, replay_to_rerun
from replay.audit import track_lives
from tests.test_recording import RERUN, Collect, rrd_verify
from twin.records import Event

STEPS = 12
TENTATIVE, CONFIRMED = 0, 1


def _rotated(deg: float, var_major: float, var_minor: float) -> np.ndarray:
    a = np.deg2rad(deg)
    rot = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    return rot @ np.diag([var_major, var_minor]) @ rot.T


# the script: track -> (first step, last step listed, confirmed at step or None, intruder matched, covariance)
# track 1 confirmed true on intruder 0 and lost at step 9; track 2 rejected as a decoy at step 6;
# track 3 confirmed false at step 7, live at the end
SCRIPT = {1: (2, 8, 4, 0, np.diag([16.0, 4.0])), 2: (3, 5, None, -1, _rotated(30.0, 25.0, 9.0)),
          3: (5, STEPS, 7, -1, np.diag([9.0, 9.0]))}
ENDS = {1: (9, "track_lost"), 2: (6, "track_rejected")}


def _position(tid: int, step: int) -> tuple[float, float]:
    return 1000.0 * tid + 10.0 * step, 500.0 + 5.0 * step


def _scripted(rec):
    """``rec`` with the scripted tracks and their events at its step (the flown episode's own track events
    are left out: the script is all the tracks there are)."""
    rows, events = [], [e for e in rec.events if not e.kind.startswith("track_") and e.track < 0]
    for tid, (first, last, conf, match, cov) in SCRIPT.items():
        k = rec.step
        if first <= k <= last:
            state = CONFIRMED if conf is not None and k >= conf else TENTATIVE
            rows.append((tid, _position(tid, k), cov, state, match))
        if k == first:
            x, y = _position(tid, k)
            events.append(Event(t_s=rec.t_s, kind="track_new", x_m=x, y_m=y, track=tid))
        if k == conf:
            events.append(Event(t_s=rec.t_s, kind="track_confirmed", intruder=match, track=tid))
        if ENDS.get(tid, (None,))[0] == k:
            events.append(Event(t_s=rec.t_s, kind=ENDS[tid][1], track=tid))
    return dataclasses.replace(
        rec, events=tuple(events), track_id=np.array([r[0] for r in rows], dtype=np.int64),
        track_xy=np.array([r[1] for r in rows], dtype=np.float64).reshape(-1, 2),
        track_cov=np.array([r[2] for r in rows], dtype=np.float64).reshape(-1, 2, 2),
        track_state=np.array([r[3] for r in rows], dtype=np.int8),
        track_intruder=np.array([r[4] for r in rows], dtype=np.int64))


def _live(step: int) -> list[int]:
    return [tid for tid, (first, last, *_) in SCRIPT.items() if first <= step <= last]


@pytest.fixture(scope="module")
def episode(tmp_path_factory):
    """The scripted episode written to MCAP and (live) to Rerun: (folder, header, records)."""
    d = tmp_path_factory.mktemp("tracks")
    env = twin.make_env("normal", n_drones=4, max_steps=STEPS)
    assert env.scenario.episode.control_dt_s == 1.0  # the script's times are its steps
    col = Collect()
    env.add_listener(col)
    run_episode(env, make_policy("random", env), seed=0)
    records = [_scripted(r) for r in col.records]
    mcap, rrd = McapRecorder(d / "ep.mcap", images=False), RerunRecorder(d / "ep.rrd", flush_every=4)
    for rec in (mcap, rrd):
        rec.on_reset(col.header)
        for r in records:
            rec.on_step(r)
        rec.close()
    return d, col.header, records


def _track_messages(path):
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        return [(m.log_time, proto) for _, ch, m, proto in reader.iter_decoded_messages(topics=[TRACKS_TOPIC])]


def test_ellipse_axes_follow_the_covariance():
    cov = np.stack([np.diag([16.0, 4.0]), _rotated(30.0, 25.0, 9.0), np.diag([4.0, 16.0]), np.full((2, 2), np.nan)])
    semi, angle, loop = track_ellipses(cov)
    np.testing.assert_allclose(semi, [[8.0, 4.0], [10.0, 6.0], [8.0, 4.0], [0.0, 0.0]], atol=1e-12)
    np.testing.assert_allclose(np.rad2deg(angle[:3]), [0.0, 30.0, -90.0], atol=1e-9)
    assert loop.shape == (4, ELLIPSE_POINTS, 2)
    np.testing.assert_allclose(loop[1, 0], 10.0 * np.array([np.cos(np.pi / 6), np.sin(np.pi / 6)]), atol=1e-12)
    r = np.linalg.norm(loop[0], axis=1)
    assert r.max() == pytest.approx(8.0) and r.min() == pytest.approx(4.0)


def test_the_tracks_topic_draws_each_live_track_and_deletes_ended_ones(episode):
    d, _, records = episode
    msgs = _track_messages(d / "ep.mcap")
    by_step = {round((t - EPOCH_NS) / 1e9): up for t, up in msgs}  # step k ends at k s
    assert sorted(by_step) == list(range(2, STEPS + 1))  # no message before any track
    for step, up in by_step.items():
        assert sorted(e.id for e in up.entities) == [f"track_{k}" for k in _live(step)], step
        gone = sorted(k for k in _live(step - 1) if k not in _live(step))
        assert [x.id for x in up.deletions] == [f"track_{k}" for k in gone], step
        assert all(x.type == 0 for x in up.deletions)  # MATCHING_ID
    e = next(e for e in by_step[4].entities if e.id == "track_1")
    x, y = _position(1, 4)
    assert [e.spheres[0].pose.position.x, e.spheres[0].pose.position.y] == [x, y]
    assert dict((kv.key, kv.value) for kv in e.metadata) == {"state": "confirmed", "intruder": "0"}
    assert e.texts[0].text == "track_1 confirmed"
    loop = e.lines[0]
    assert loop.type == 1 and len(loop.points) == ELLIPSE_POINTS  # LINE_LOOP
    r = np.hypot([p.x - x for p in loop.points], [p.y - y for p in loop.points])
    assert r.max() == pytest.approx(8.0) and r.min() == pytest.approx(4.0)  # cov diag(16, 4): 2 sigma 8 m, 4 m
    e2 = next(e for e in by_step[3].entities if e.id == "track_2")
    assert dict((kv.key, kv.value) for kv in e2.metadata) == {"state": "tentative", "intruder": "none"}
    assert e2.spheres[0].color.b == 1.0 and e.spheres[0].color.b == 0.0  # tentative cyan, confirmed lime
    r2 = np.hypot([p.x - _position(2, 3)[0] for p in e2.lines[0].points],
                  [p.y - _position(2, 3)[1] for p in e2.lines[0].points])
    assert r2.max() == pytest.approx(10.0) and r2.min() == pytest.approx(6.0)


def _plain_entity(tid, x, y, cov, state, match, t_ns):
    """The track entity built field by field with the generated classes, as the packed encoder must give."""
    from foxglove_schemas_protobuf.SceneEntity_pb2 import SceneEntity

    from recorders.mcap_recorder import TRACK_RGBA, TRACK_SIZE_M, track_state_name

    name = track_state_name(state)
    rgba = dict(zip("rgba", TRACK_RGBA.get(name, (1.0, 1.0, 1.0, 1.0)), strict=True))
    e = SceneEntity(id=f"track_{tid}", frame_id="world")
    e.timestamp.FromNanoseconds(t_ns)
    e.metadata.add(key="state", value=name)
    e.metadata.add(key="intruder", value=str(match) if match >= 0 else "none")
    s = e.spheres.add(color=rgba)
    s.pose.position.x, s.pose.position.y, s.pose.position.z = x, y, TRACK_SIZE_M / 2
    s.pose.orientation.w = 1.0
    s.size.x = s.size.y = s.size.z = TRACK_SIZE_M
    line = e.lines.add(type=1, thickness=2.0, scale_invariant=True, color=rgba)
    for px, py in (track_ellipses(cov[None])[2][0] + [x, y]).tolist():
        line.points.add(x=px, y=py, z=1.0)
    t = e.texts.add(billboard=True, font_size=14.0, scale_invariant=True, color=rgba, text=f"track_{tid} {name}")
    t.pose.position.x, t.pose.position.y, t.pose.position.z = x, y, 2 * TRACK_SIZE_M
    t.pose.orientation.w = 1.0
    return e


def test_packed_track_entities_decode_like_ordinary_protobuf():
    from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
    from google.protobuf.json_format import MessageToDict

    from recorders.mcap_recorder import track_entities

    covs = np.stack([np.diag([16.0, 4.0]), _rotated(-70.0, 400.0, 1.0), np.full((2, 2), np.nan), np.zeros((2, 2))])
    rec = SimpleNamespace(track_id=np.array([7, 12345678901, 0, 3]),  # the track fields of a StepRecord
                          track_xy=np.array([[0.0, -3.5], [4999.75, 1e-7], [1.0, 2.0], [-5.0, 5.0]]),
                          track_cov=covs, track_state=np.array([0, 1, 3, 9], dtype=np.int8),
                          track_intruder=np.array([-1, 42, 7, -1]))
    got = SceneUpdate.FromString(track_entities(rec, 1_234_567_890_123))
    assert len(got.entities) == 4
    for e, k in zip(got.entities, range(4), strict=True):
        want = _plain_entity(int(rec.track_id[k]), *rec.track_xy[k].tolist(), covs[k], int(rec.track_state[k]),
                             int(rec.track_intruder[k]), 1_234_567_890_123)
        assert MessageToDict(e) == MessageToDict(want), k
    assert got.entities[3].texts[0].text == "track_3 9" and got.entities[3].spheres[0].color.r == 1.0


def test_odd_track_rows_do_not_stop_the_recorders(episode, tmp_path):
    _, header, records = episode
    odd = dataclasses.replace(records[3], track_id=np.array([5, 5, 6]), track_xy=np.zeros((3, 2)),
                              track_cov=np.stack([np.full((2, 2), np.nan), np.eye(2), -np.eye(2)]),
                              track_state=np.array([3, 2, 7], dtype=np.int8), track_intruder=np.array([-1, 1, 2]))
    mcap, rrd = McapRecorder(tmp_path / "odd.mcap", images=False), RerunRecorder(tmp_path / "odd.rrd")
    for rec in (mcap, rrd):
        rec.on_reset(header)
        for r in (*records[:3], odd, *records[4:]):
            rec.on_step(r)
        rec.close()
    assert read_recording(tmp_path / "odd.mcap").problems == []
    rrd_verify(tmp_path / "odd.rrd")
    assert "Points3D:positions" in _rrd_entities(tmp_path / "odd.rrd")["/world/tracks/track_5"]


def test_a_recording_without_tracks_writes_no_tracks_topic(tmp_path):
    env = twin.make_env("normal", n_drones=4, max_steps=5)
    rec = McapRecorder(tmp_path / "plain.mcap", images=False)
    env.add_listener(rec)
    run_episode(env, make_policy("random", env), seed=0)
    rec.close()
    assert _track_messages(tmp_path / "plain.mcap") == []


def test_the_track_recording_reads_back_whole(episode):
    d, _, records = episode
    rec = read_recording(d / "ep.mcap")
    assert rec.problems == [] and rec.topics[TRACKS_TOPIC] == STEPS - 1
    for back, live in zip(rec.steps, records, strict=True):
        np.testing.assert_array_equal(back.track_id, live.track_id)
        np.testing.assert_array_equal(back.track_cov, live.track_cov)


def test_audit_lists_each_track_life(episode, capsys):
    d, _, records = episode
    a = audit(read_recording(d / "ep.mcap"))
    lives = {t["track"]: t for t in a["tracks"]}
    assert sorted(lives) == [1, 2, 3]
    one, two, three = lives[1], lives[2], lives[3]
    assert (one["new_t_s"], one["new_x_m"], one["new_y_m"]) == (2.0, *_position(1, 2))
    assert (one["confirmed_t_s"], one["intruder"], one["outcome"]) == (4.0, 0, "true")
    assert (one["lost_t_s"], one["rejected_t_s"], one["end"], one["last_t_s"], one["steps"]) == (9.0, None, "lost",
                                                                                                 8.0, 7)
    assert (two["confirmed_t_s"], two["intruder"], two["outcome"]) == (None, None, "unconfirmed")
    assert (two["rejected_t_s"], two["end"]) == (6.0, "rejected")
    assert (three["confirmed_t_s"], three["intruder"], three["outcome"], three["end"]) == (7.0, None, "false", "live")
    assert a["track_counts"] == {"tracks": 3, "confirmed": 2, "true": 1, "false": 1, "rejected": 1, "lost": 1,
                                 "live_at_end": 1}
    assert [e["track"] for e in a["timeline"] if e["kind"] == "track_new"] == [1, 2, 3]
    text = format_audit(a)
    assert "track_1     new    2.0 s at (1020, 510) m, confirmed 4.0 s intruder_0, lost 9.0 s" in text
    assert "track_2     new    3.0 s at (2030, 515) m, never confirmed, rejected 6.0 s (decoy)" in text
    assert "track_3     new    5.0 s at (3050, 525) m, confirmed 7.0 s false, live at end" in text
    assert "tracks 3, confirmed 2 (true 1, false 1), rejected 1, lost 1, live at end 1" in text
    assert "track_confirmed" in text and "track_3" in text.split("intrusions")[0]
    assert main(["audit", str(d / "ep.mcap"), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["track_counts"]["tracks"] == 3


def test_track_lives_fill_in_from_the_states_without_events(episode):
    _, _, records = episode
    bare = [dataclasses.replace(r, events=()) for r in records]
    lives, counts = track_lives(bare)
    one = next(t for t in lives if t["track"] == 1)
    assert (one["new_t_s"], one["confirmed_t_s"], one["intruder"], one["end"]) == (2.0, 4.0, 0, "gone")
    assert counts == {"tracks": 3, "confirmed": 2, "true": 1, "false": 1, "rejected": 0, "lost": 0, "live_at_end": 1}
    assert track_lives([]) == ([], {"tracks": 0, "confirmed": 0, "true": 0, "false": 0, "rejected": 0, "lost": 0,
                                    "live_at_end": 0})


def _rrd_entities(path) -> dict[str, set[str]]:
    """entity path -> data columns, from ``rerun rrd print``."""
    res = subprocess.run([str(RERUN), "rrd", "print", str(path)], capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr
    out: dict[str, set[str]] = {}
    for line in res.stdout.splitlines():
        if line.startswith("Chunk(") and " - data columns: [" in line:
            entity = line.split(" - ")[1]
            out.setdefault(entity, set()).update(line.split("data columns: [")[1].rstrip("]").split())
    return out


@pytest.mark.parametrize("source", ["live", "replay"])
def test_rerun_has_the_track_entities(episode, source):
    d, _, _ = episode
    path = d / "ep.rrd"
    if source == "replay":
        path = d / "replayed.rrd"
        replay_to_rerun(read_recording(d / "ep.mcap"), path)
    rrd_verify(path)
    ents = _rrd_entities(path)
    for tid in SCRIPT:
        base = f"/world/tracks/track_{tid}"
        assert {"Points3D:positions", "Points3D:colors", "Points3D:labels"} <= ents[base], (base, ents.get(base))
        assert "LineStrips3D:strips" in ents[f"{base}/ellipse"]
        assert "LineStrips3D:strips" in ents[f"{base}/history"]
    assert "Clear:is_recursive" in ents["/world/tracks/track_1"] and "Clear:is_recursive" in ents[
        "/world/tracks/track_2"]
    assert "Clear:is_recursive" not in ents["/world/tracks/track_3"]
