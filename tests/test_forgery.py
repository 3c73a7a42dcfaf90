"""Hostile recordings: damage and forgery that verify and audit must name, inputs that must never be
overwritten, and malformed files that must give one line (exit 2), never a traceback."""

import dataclasses
import json
from collections import Counter
from pathlib import Path

import pytest
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer
from mcap_protobuf.schema import build_file_descriptor_set

import twin
from agents.episode import run_episode
from agents.registry import make_policy
from bordertwin.cli import main
from recorders import McapRecorder, RecorderError, attach_recorders
from recorders.integrity import END_METADATA_NAME, Digest, end_record
from recorders.mcap_recorder import topic_class
from recorders.schema import METRICS_TOPIC, STATE_TOPIC, Metrics
from replay import read_recording, scan, verify
from twin.config import scenario_to_dict

STEPS = 24


def small_recording(path: Path, steps: int = STEPS, drones: int = 3, chunk_size: int = 4096) -> Path:
    """A short analytic-sensor episode, recorded in many small chunks."""
    env = twin.make_env("normal", n_drones=drones, max_steps=steps, **{"sensor.kind": "analytic"})
    meta = {"policy": "random", "checkpoint_hash": "", "scenario_resolved": json.dumps(scenario_to_dict(env.scenario))}
    rec = McapRecorder(path, metadata=meta, chunk_size=chunk_size)
    env.add_listener(rec)
    run_episode(env, make_policy("random", env), seed=3)
    rec.close()
    return path


@pytest.fixture(scope="module")
def original(tmp_path_factory):
    return small_recording(tmp_path_factory.mktemp("forgery") / "ep.mcap")


def rewrite(src: Path, dst: Path, *, meta=None, messages=None, end="keep", encoding="protobuf",
            schema_name=None) -> Path:
    """Write ``src`` again with other metadata / messages. ``end``: "keep" the original end record
    (a naive edit), "recompute" it with the digest (a forger), or None (drop it)."""
    sc = scan(src)
    meta = dict(sc.metadata["bordertwin"] if meta is None else meta)
    messages = sc.messages if messages is None else messages
    digest, counts = Digest(meta), Counter()
    with open(dst, "wb") as f:
        w = Writer(f, chunk_size=4096, compression=CompressionType.ZSTD)
        w.start(profile="", library="bordertwin")
        w.add_metadata("bordertwin", meta)
        channels = {}
        for m in messages:
            if m.topic not in channels:
                cls = topic_class(m.topic)
                sid = w.register_schema(schema_name or cls.DESCRIPTOR.full_name, "protobuf",
                                        build_file_descriptor_set(cls).SerializeToString())
                channels[m.topic] = w.register_channel(m.topic, encoding, sid)
            w.add_message(channels[m.topic], log_time=m.log_time_ns, data=m.data, publish_time=m.log_time_ns,
                          sequence=m.sequence)
            digest.add(m.topic, m.sequence, m.log_time_ns, m.data)
            counts[m.topic] += 1
        if end == "keep":
            w.add_metadata(END_METADATA_NAME, sc.metadata[END_METADATA_NAME])
        elif end == "recompute":
            ended = json.loads(sc.metadata[END_METADATA_NAME]["ended"])
            w.add_metadata(END_METADATA_NAME, end_record(counts[STATE_TOPIC], ended, counts, digest))
        w.finish()
    return dst


def run(capsys, *argv):
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def chunk_ranges(path: Path, with_indexes: bool = True) -> list[tuple[int, int]]:
    """(start, end) byte range of each chunk (and its message indexes), in file order."""
    with open(path, "rb") as f:
        idx = make_reader(f).get_summary().chunk_indexes
    return sorted((c.chunk_start_offset, c.chunk_start_offset + c.chunk_length
                   + (c.message_index_length if with_indexes else 0)) for c in idx)


def test_the_original_verifies_and_audits_clean(original, capsys):
    code, out, _ = run(capsys, "verify", str(original))
    assert code == 0 and f"OK ({STEPS} steps" in out
    code, out, _ = run(capsys, "audit", str(original), "--json")
    report = json.loads(out)
    assert code == 0 and report["problems"] == [] and not report["incomplete"]
    assert len(chunk_ranges(original)) >= 6


def test_replay_never_overwrites_its_input(original, tmp_path, capsys):
    src = tmp_path / "in.mcap"
    src.write_bytes(original.read_bytes())
    (tmp_path / "link.mcap").symlink_to(src)
    for target in (src, tmp_path / "link.mcap", tmp_path / "sub" / ".." / "in.mcap"):
        (tmp_path / "sub").mkdir(exist_ok=True)
        code, out, err = run(capsys, "replay", str(src), "--rrd", str(target), "--force")
        assert code == 2 and len(err.strip().splitlines()) == 1 and "is the input" in err, target
    assert src.read_bytes() == original.read_bytes()
    code, out, _ = run(capsys, "replay", str(src), "--rrd", str(tmp_path / "new" / "dir" / "out.rrd"))
    assert code == 0 and (tmp_path / "new" / "dir" / "out.rrd").is_file()  # a new folder is still made


@pytest.mark.parametrize("name", ["../escape", "a/b", "/abs/ep", "", " ", "..", ".", "a\\b"])
def test_recorders_refuse_an_episode_name_that_is_not_a_file_name(name, tmp_path):
    env = twin.make_env("normal", n_drones=2, max_steps=3)
    with pytest.raises(RecorderError, match="not a plain file name") as e:
        attach_recorders(env, tmp_path / "out", name)
    assert repr(name) in str(e.value)
    assert not (tmp_path / "out").exists() and list(tmp_path.iterdir()) == []


def test_verify_is_not_ok_when_every_chunk_is_damaged(original, tmp_path, capsys):
    data = bytearray(original.read_bytes())
    for start, end in chunk_ranges(original, with_indexes=False):
        data[(start + end) // 2] ^= 0x5A
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    code, out, _ = run(capsys, "verify", str(bad))
    assert code == 1 and "recovered 0 messages" in out and "no steps recorded" in out and ": OK (" not in out
    code, out, _ = run(capsys, "audit", str(bad))
    assert code == 1 and "truncated" in out


def test_verify_is_not_ok_for_a_header_without_messages(original, tmp_path, capsys):
    bare = rewrite(original, tmp_path / "bare.mcap", messages=[], end=None)
    code, out, _ = run(capsys, "verify", str(bare))
    assert code == 1 and "incomplete: no episode-end record" in out and "0 steps recovered" in out
    forged = rewrite(original, tmp_path / "forged.mcap", messages=[], end="recompute")
    code, out, _ = run(capsys, "verify", str(forged))
    assert code == 1 and "no steps recorded" in out


def _without_last_steps(original, k):
    sc = scan(original)
    last_t = sorted({m.log_time_ns for m in sc.messages})[-k]
    return [m for m in sc.messages if m.log_time_ns < last_t]


def test_dropped_last_steps_are_found_despite_a_valid_footer(original, tmp_path, capsys):
    cut = rewrite(original, tmp_path / "cut.mcap", messages=_without_last_steps(original, 5))
    assert scan(cut).complete
    code, out, _ = run(capsys, "verify", str(cut))
    assert code == 1 and f"episode-end record says {STEPS} steps, {STEPS - 5} recovered" in out
    code, out, _ = run(capsys, "audit", str(cut))
    assert code == 1 and f"says {STEPS} steps" in out
    forged = rewrite(original, tmp_path / "forged.mcap", messages=_without_last_steps(original, 5), end="recompute")
    code, out, _ = run(capsys, "verify", str(forged))
    assert code == 1 and f"DIVERGED at step {STEPS - 5}, episode, episode end: recorded 'ended'" in out


@pytest.mark.parametrize(("key", "value", "named"), [
    ("seed", "7", "metadata seed '7' but header seed '3'"),
    ("policy", "rule", "digest mismatch"),
    ("checkpoint_hash", "0123456789abcdef", "digest mismatch"),
])
def test_edited_metadata_is_found(original, tmp_path, capsys, key, value, named):
    meta = {**scan(original).metadata["bordertwin"], key: value}
    edited = rewrite(original, tmp_path / "edited.mcap", meta=meta)
    for cmd in ("verify", "audit"):
        code, out, _ = run(capsys, cmd, str(edited))
        assert code == 1 and named in out and "digest mismatch" in out, (cmd, out)


def _edit(original, topic, k, change):
    """The messages with the k-th message of ``topic`` replaced by change(decoded message)."""
    out, seen = [], 0
    for m in scan(original).messages:
        if m.topic == topic:
            if seen == k:
                msg = topic_class(topic).FromString(m.data)
                change(msg)
                m = dataclasses.replace(m, data=msg.SerializeToString())
            seen += 1
        out.append(m)
    return out


def _coverage_99(msg: Metrics):
    msg.coverage_pct = 99.0


def _shift_first_sphere(msg: SceneUpdate):
    ent = next(e for e in msg.entities if e.spheres)
    ent.spheres[0].pose.position.x += 50.0


@pytest.mark.parametrize(("topic", "k", "change", "field"), [  # /scene message 0 is the static map
    (METRICS_TOPIC, 3, _coverage_99, "step 4, /bordertwin/metrics, coverage_pct: recorded 99.0"),
    ("/scene", 4, _shift_first_sphere, "step 4, /scene, entities[0].spheres[0].pose.position.x"),
])
def test_forged_messages_are_found_by_verify_even_with_a_recomputed_digest(original, tmp_path, capsys,
                                                                           topic, k, change, field):
    msgs = _edit(original, topic, k, change)
    naive = rewrite(original, tmp_path / "naive.mcap", messages=msgs)
    code, out, _ = run(capsys, "verify", str(naive))
    assert code == 1 and "digest mismatch" in out and f"DIVERGED at {field}" in out
    code, out, _ = run(capsys, "audit", str(naive))
    assert code == 1 and "digest mismatch" in out
    forged = rewrite(original, tmp_path / "forged.mcap", messages=msgs, end="recompute")
    code, out, _ = run(capsys, "verify", str(forged))
    assert code == 1 and f"DIVERGED at {field}" in out and "digest" not in out
    code, out, _ = run(capsys, "audit", str(forged))
    assert code == 0  # documented limit: without re-simulation a recomputed digest passes


def _nan_action(msg):
    msg.actions[0] = float("nan")


def test_forged_nan_actions_are_a_divergence_not_a_traceback(original, tmp_path, capsys):
    forged = rewrite(original, tmp_path / "nan.mcap", messages=_edit(original, STATE_TOPIC, 2, _nan_action),
                     end="recompute")
    code, out, err = run(capsys, "verify", str(forged))
    assert code == 1 and "recorded actions" in out and "NaN" in out and not err


def test_a_deleted_events_topic_is_found(original, tmp_path, capsys):
    msgs = [m for m in scan(original).messages if m.topic != "/events"]
    assert len(msgs) < len(scan(original).messages)
    naive = rewrite(original, tmp_path / "naive.mcap", messages=msgs)
    code, out, _ = run(capsys, "audit", str(naive))
    assert code == 1 and "messages on /events, 0 recovered" in out
    forged = rewrite(original, tmp_path / "forged.mcap", messages=msgs, end="recompute")
    code, out, _ = run(capsys, "verify", str(forged))
    assert code == 1 and "/events, messages: recorded 0 vs replayed" in out


def _chunk_edit(original, tmp_path, how):
    data = original.read_bytes()
    ranges = chunk_ranges(original)
    (a0, a1), (b0, b1) = ranges[-4], ranges[-3]  # late chunks: the channels are defined in the first ones
    if how == "removed":
        data = data[:a0] + data[a1:]
    elif how == "duplicated":
        data = data[:a1] + data[a0:a1] + data[a1:]
    else:
        data = data[:a0] + data[b0:b1] + data[a1:b0] + data[a0:a1] + data[b1:]
    path = tmp_path / f"{how}.mcap"
    path.write_bytes(data)
    return path


@pytest.mark.parametrize(("how", "chunk", "named", "why"), [
    ("removed", -4, "sequence jumps", "messages missing"),
    ("duplicated", -3, "sequence goes back", "reordered or duplicated"),
    ("reordered", -4, "sequence jumps", "comes later: reordered chunks"),
])
def test_removed_duplicated_and_reordered_chunks_are_found(original, tmp_path, capsys, how, chunk, named, why):
    path = _chunk_edit(original, tmp_path, how)
    named = f"chunk {len(chunk_ranges(original)) + chunk + 1}: {named}"
    assert scan(path).complete
    code, out, _ = run(capsys, "audit", str(path), "--json")
    report = json.loads(out)
    assert code == 1 and any(named in p and why in p for p in report["problems"]), report["problems"]
    code, out, _ = run(capsys, "verify", str(path))
    assert code == 1 and named in out and ": OK (" not in out


def test_a_recording_without_end_record_never_verifies(original, tmp_path, capsys):
    path = rewrite(original, tmp_path / "noend.mcap", end=None)
    code, out, _ = run(capsys, "verify", str(path))
    assert code == 1 and "incomplete: no episode-end record" in out and f"{STEPS} steps recovered" in out
    assert "NOT VERIFIED" in out
    code, out, _ = run(capsys, "replay", str(path), "--rrd", str(tmp_path / "x.rrd"))
    assert code == 0 and "incomplete" in out and (tmp_path / "x.rrd").is_file()


def _one_line_error(capsys, argv, *named):
    code = main(argv)
    _, err = capsys.readouterr()
    lines = err.strip().splitlines()
    assert code == 2 and len(lines) == 1 and all(n in lines[0] for n in named), (argv, err)


def test_malformed_metadata_gives_one_line(original, tmp_path, capsys):
    meta = scan(original).metadata["bordertwin"]
    cases = {"resolved": ({**meta, "scenario_resolved": "{not json"}, "scenario_resolved is not valid JSON"),
             "resolved_list": ({**meta, "scenario_resolved": "[1, 2]"}, "scenario_resolved is not a scenario"),
             "header": ({**meta, "header": "{oops"}, "unreadable episode header"),
             "header_list": ({**meta, "header": "[1]"}, "unreadable episode header")}
    for name, (m, named) in cases.items():
        path = rewrite(original, tmp_path / f"{name}.mcap", meta=m, end="recompute")
        _one_line_error(capsys, ["verify", str(path)], str(path), named)
    header = json.loads(meta["header"])
    path = rewrite(original, tmp_path / "drones.mcap", meta={**meta, "header": json.dumps({**header, "n_drones": 0})})
    for cmd in ("verify", "audit"):
        _one_line_error(capsys, [cmd, str(path)], "n_drones")


def test_unexpected_encoding_or_schema_gives_one_line(original, tmp_path, capsys):
    json_enc = rewrite(original, tmp_path / "json.mcap", encoding="json")
    other = rewrite(original, tmp_path / "schema.mcap", schema_name="foo.Bar")
    for path, named in ((json_enc, "message encoding 'json'"), (other, "schema 'foo.Bar'")):
        for cmd in ("verify", "audit", "replay"):
            extra = ["--rrd", str(tmp_path / "x.rrd")] if cmd == "replay" else []
            _one_line_error(capsys, [cmd, str(path), *extra], str(path), named, "expected protobuf")
    assert not (tmp_path / "x.rrd").exists()
    msgs = [dataclasses.replace(m, data=b"\xff\xff\xff") if m.topic == STATE_TOPIC else m
            for m in scan(original).messages]
    garbage = rewrite(original, tmp_path / "garbage.mcap", messages=msgs, end="recompute")
    _one_line_error(capsys, ["verify", str(garbage)], str(garbage), "does not decode as bordertwin.StepState")


def test_files_that_are_not_recordings_give_one_line(tmp_path, capsys):
    import numpy as np

    (tmp_path / "empty.mcap").write_bytes(b"")
    (tmp_path / "random.mcap").write_bytes(np.random.default_rng(0).integers(0, 256, 5000, dtype=np.uint8).tobytes())
    (tmp_path / "ep.rrd").write_bytes(b"RRF2" + bytes(200))
    (tmp_path / "folder.mcap").mkdir()
    cases = {"empty.mcap": "not an MCAP file", "random.mcap": "not an MCAP file", "ep.rrd": "not an MCAP file",
             "folder.mcap": "is a folder"}
    for name, named in cases.items():
        for cmd in ("verify", "audit", "replay"):
            extra = ["--rrd", str(tmp_path / "x.rrd")] if cmd == "replay" else []
            _one_line_error(capsys, [cmd, str(tmp_path / name), *extra], str(tmp_path / name), named)
    assert not (tmp_path / "x.rrd").exists()


def test_read_recording_reports_no_problems_on_a_whole_file(original):
    rec = read_recording(original)
    assert rec.problems == [] and not rec.incomplete and rec.end.steps == STEPS and rec.end.ended
    assert verify(rec).ok
    by_topic = {}
    for m in rec.scan.messages:
        by_topic.setdefault(m.topic, []).append(m.sequence)
    assert by_topic["/bordertwin/state"] == list(range(1, STEPS + 1))
    assert all(seqs == list(range(1, len(seqs) + 1)) for seqs in by_topic.values())
    assert rec.end.messages == {t: len(s) for t, s in by_topic.items()}
