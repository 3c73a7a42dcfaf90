"""Replay, verify and audit from MCAP files: exact re-simulation, divergence reports,
audit against the live metrics, truncated / killed / corrupt / foreign files."""

import dataclasses
import json
import math
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from mcap.reader import make_reader

import twin
from agents.episode import run_episode
from agents.registry import make_policy
from bordertwin.cli import main
from recorders import McapRecorder
from replay import audit, read_recording, scan, verify
from replay.audit import WHY_MISSED
from tests.test_recording import WithFrames, record, rrd_verify


class Tamper:
    """Records through McapRecorder, but with drone 2's battery off by 1e-9 Wh at step 37."""

    def __init__(self, path):
        self.inner = McapRecorder(path)
        self.wants_coverage_grid = True

    def on_reset(self, header):
        self.inner.on_reset(header)

    def on_step(self, rec):
        if rec.step == 37:
            batt = rec.battery_wh.copy()
            batt[2] += 1e-9
            rec = dataclasses.replace(rec, battery_wh=batt)
        self.inner.on_step(rec)


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """An adversarial episode (jamming, decoys) recorded with MCAP + Rerun, and its live records."""
    d = tmp_path_factory.mktemp("rec")
    path, col, metrics = record(d, scenario="adversarial", seed=1, steps=80, rrd=True)
    return path, col, metrics


def test_verify_ok_on_a_recording(recorded, capsys):
    path, col, _ = recorded
    result = verify(read_recording(path))
    assert result.ok and result.steps == 80 and not result.truncated
    assert main(["verify", str(path)]) == 0
    assert "OK (80 steps" in capsys.readouterr().out


def test_verify_reports_the_first_divergence(tmp_path, capsys):
    env = twin.make_env("normal", n_drones=4, max_steps=50)
    rec = Tamper(tmp_path / "bad.mcap")
    env.add_listener(rec)
    run_episode(env, make_policy("random", env), seed=0)
    rec.inner.close()
    assert main(["verify", str(tmp_path / "bad.mcap")]) == 1
    out = capsys.readouterr().out
    assert "DIVERGED at step 37, drone_2, battery_wh: recorded" in out
    result = verify(read_recording(tmp_path / "bad.mcap"))
    d = result.divergence
    assert (d.step, d.entity, d.field) == (37, "drone_2", "battery_wh")
    assert d.recorded - d.replayed == pytest.approx(1e-9, abs=1e-12)


def test_audit_matches_the_live_metrics(recorded, capsys):
    path, col, live_metrics = recorded
    a = audit(read_recording(path))
    for k, v in a["metrics"].items():
        if v is None:
            assert math.isnan(live_metrics[k]), k
        else:
            assert v == pytest.approx(live_metrics[k], rel=1e-12, abs=1e-12), k
    events = [e for r in col.records for e in r.events]
    assert [(e["t_s"], e["kind"]) for e in a["timeline"]] == [(e.t_s, e.kind) for e in events]
    spawned = {e.intruder for e in events if e.kind == "spawn"}
    assert len(a["intrusions"]) == len(spawned) == a["detected"] + a["missed"] + a["inside_at_end"]
    for i in a["intrusions"]:
        if i["outcome"] == "detected":
            assert i["time_to_detect_s"] == pytest.approx(i["detected_t_s"] - i["entered_t_s"])
    assert a["false_alarms"]["count"] == sum(int((r.alert_intruder < 0).sum()) for r in col.records)
    assert len(a["failures"]) == sum(e.kind in ("failure", "crash", "battery_empty") for e in events)
    jam = sum(float(((r.jammed > 0) & (r.status == 0)).sum()) for r in col.records)
    assert a["jammed_s"]["total"] == pytest.approx(jam * 1.0)
    assert a["coverage"][-1] == (80.0, pytest.approx(100 * col.records[-1].coverage_frac))
    assert main(["audit", str(path), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["steps"] == 80
    assert main(["audit", str(path)]) == 0
    text = capsys.readouterr().out
    assert "timeline" in text and "intrusions" in text and "time jammed" in text
    assert any(i["why_missed"] for i in a["intrusions"]), "the 80-s episode ends with intruders unseen"
    for i in a["intrusions"]:
        assert (i["why_missed"] is None) == (i["outcome"] == "detected"), i
        if i["why_missed"]:
            assert f"{i['entered_t_s']:7.1f} s  {i['outcome']}: {WHY_MISSED[i['why_missed']]}" in text, i


def test_replay_rebuilds_a_valid_rrd(recorded, tmp_path, capsys):
    path, _, _ = recorded
    out = tmp_path / "replayed.rrd"
    assert main(["replay", str(path), "--rrd", str(out)]) == 0
    assert "replayed 80 steps" in capsys.readouterr().out
    rrd_verify(out)
    assert main(["replay", str(path), "--rrd", str(out)]) == 2
    assert "exists" in capsys.readouterr().err
    assert main(["replay", str(path), "--rrd", str(out), "--force"]) == 0
    capsys.readouterr()
    assert main(["replay", str(path)]) == 2
    assert "--rrd OUT.rrd and/or --spawn" in capsys.readouterr().err


def test_replay_carries_camera_frames(tmp_path):
    env = twin.make_env("normal", n_drones=4, max_steps=20)
    rec = WithFrames(McapRecorder(tmp_path / "img.mcap"))
    env.add_listener(rec)
    run_episode(env, make_policy("random", env), seed=0)
    rec.close()
    assert main(["replay", str(tmp_path / "img.mcap"), "--rrd", str(tmp_path / "img.rrd")]) == 0
    rrd_verify(tmp_path / "img.rrd")


def _chunk_ends(path):
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    return sorted((c.chunk_start_offset + c.chunk_length, c.message_end_time) for c in summary.chunk_indexes)


def test_truncated_files_recover_every_complete_chunk(tmp_path, capsys):
    env = twin.make_env("adversarial", n_drones=4, max_steps=120)
    rec = McapRecorder(tmp_path / "full.mcap", chunk_size=16 * 1024)
    env.add_listener(rec)
    run_episode(env, make_policy("random", env), seed=3)
    rec.close()
    full = scan(tmp_path / "full.mcap")
    assert full.complete and full.n_chunks >= 5
    ends = _chunk_ends(tmp_path / "full.mcap")
    data = (tmp_path / "full.mcap").read_bytes()
    for frac in (0.15, 0.4, 0.63, 0.9):
        cut = int(len(data) * frac)
        p = tmp_path / f"cut{frac}.mcap"
        p.write_bytes(data[:cut])
        got = scan(p)
        complete = [t for end, t in ends if end <= cut]
        assert got.truncated and got.n_chunks == len(complete), frac
        n = len(got.messages)
        assert [m.data for m in got.messages] == [m.data for m in full.messages[:n]]
        last_t = complete[-1]
        before_last = sum(m.log_time_ns < last_t for m in full.messages)
        assert before_last <= n <= sum(m.log_time_ns <= last_t for m in full.messages)
        assert f"recovered {n} messages in {len(complete)} complete chunks" in got.note
        r = read_recording(p)
        res = verify(r)
        assert res.matches and not res.ok and res.steps == len(r.steps) > 0 and r.incomplete
        assert main(["verify", str(p)]) == 1
        out = capsys.readouterr().out
        assert "incomplete: no episode-end record" in out and f"{len(r.steps)} steps recovered" in out
        assert ": OK (" not in out
        assert main(["audit", str(p)]) == 1
        out = capsys.readouterr().out
        assert "truncated" in out and f"recovered {n} messages" in out and "timeline" in out
        assert main(["replay", str(p), "--rrd", str(tmp_path / f"cut{frac}.rrd")]) == 0
        assert "truncated" in capsys.readouterr().out
        rrd_verify(tmp_path / f"cut{frac}.rrd")


def test_a_killed_recorder_loses_at_most_the_last_chunk(tmp_path):
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "bordertwin.cli", "simulate", "--drones", "4", "--steps", "20000",
           "--out", str(out), "--seed", "4"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    path = out / "normal-random-seed4.mcap"
    try:
        for _ in range(1200):
            if path.exists() and path.stat().st_size > 400_000:
                break
            time.sleep(0.05)
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
    assert path.stat().st_size > 400_000
    got = scan(path)
    assert got.truncated and got.n_chunks >= 2
    r = read_recording(path)
    steps = [s.step for s in r.steps]
    assert steps == list(range(1, len(steps) + 1))
    res = verify(r)
    assert res.matches and not res.ok and r.incomplete


def test_corrupt_and_foreign_files_give_one_line_errors(recorded, tmp_path, capsys):
    path, _, _ = recorded
    text = tmp_path / "notes.mcap"
    text.write_text("hello\n")
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    for bad, msg in ((text, "not an MCAP file"), (empty, "not an MCAP file"),
                     (tmp_path / "missing.mcap", "no such file")):
        for cmd in ("verify", "audit", "replay"):
            extra = ["--rrd", str(tmp_path / "x.rrd")] if cmd == "replay" else []
            assert main([cmd, str(bad), *extra]) == 2
            err = capsys.readouterr().err.strip()
            assert len(err.splitlines()) == 1 and str(bad) in err and msg in err, (cmd, err)
    assert not (tmp_path / "x.rrd").exists()
    env = twin.make_env("normal", n_drones=4, max_steps=60)
    rec = McapRecorder(tmp_path / "multi.mcap", chunk_size=16 * 1024)
    env.add_listener(rec)
    run_episode(env, make_policy("random", env), seed=2)
    rec.close()
    data = bytearray((tmp_path / "multi.mcap").read_bytes())
    with open(tmp_path / "multi.mcap", "rb") as f:
        second = sorted(make_reader(f).get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)[1]
    data[second.chunk_start_offset + second.chunk_length // 2] ^= 0xFF  # inside the second chunk
    broken = tmp_path / "broken.mcap"
    broken.write_bytes(bytes(data))
    got = scan(broken)
    assert got.truncated and got.n_chunks == 1
    assert main(["verify", str(broken)]) == 1
    out = capsys.readouterr().out
    assert "truncated" in out and ": OK (" not in out


def test_the_coverage_grid_of_every_step_is_rebuilt_exactly(recorded):
    path, col, _ = recorded
    r = read_recording(path)
    assert r.has_coverage
    rebuilt = list(r.iter_steps())
    assert len(rebuilt) == len(col.records) == 80
    for got, live in zip(rebuilt, col.records, strict=True):
        assert live.coverage_last_seen is not None
        np.testing.assert_array_equal(got.coverage_last_seen, live.coverage_last_seen)
    assert (rebuilt[-1].coverage_last_seen > 0).any()


def test_a_recording_from_before_a_key_existed_replays_with_its_old_behaviour():
    from replay.verify import scenario_from_metadata
    from twin.config import scenario_to_dict

    resolved = scenario_to_dict(twin.load_scenario("normal"))
    assert resolved["reward"].pop("energy_form") == "hover_relative"
    old = scenario_from_metadata({"scenario_resolved": json.dumps(resolved)}, "old.mcap")
    assert old.reward.energy_form == "above_hover"
    resolved["reward"]["energy_form"] = "physical"
    new = scenario_from_metadata({"scenario_resolved": json.dumps(resolved)}, "new.mcap")
    assert new.reward.energy_form == "physical"


def test_a_recording_from_before_the_header_had_a_field_still_verifies_and_audits(recorded):
    """Files written before ``match_radius_m`` and ``fov_deg`` were in the header read them as NaN: verify
    does not call that a divergence, and audit falls back to the sensor defaults (which these files flew)."""
    path, _, live = recorded
    rec = read_recording(path)
    old = dataclasses.replace(rec, header=dataclasses.replace(rec.header, match_radius_m=math.nan, fov_deg=math.nan))
    assert verify(old).ok
    a = audit(old)
    assert a["metrics"]["missed_unseen_pct"] == pytest.approx(live["missed_unseen_pct"])
    bad = dataclasses.replace(rec, header=dataclasses.replace(rec.header, fov_deg=40.0))
    assert verify(bad).divergence.field == "header.fov_deg"
