"""Audit a recorded episode: a timeline of its events and a summary, from the file alone.

    report = replay.audit(replay.read_recording("runs/x/episode_0000.mcap"))
    print(replay.format_audit(report))          # or json.dumps(report)

The summary rebuilds what it needs from the recorded step states:

* ``intrusions``: per intruder, when it entered, whether and when it was first
  truly detected (``time_to_detect_s``), and how it ended (``detected``, ``missed``
  when it left undetected, ``inside`` when still in the corridor at the end); and what the
  swarm saw of it (:meth:`twin.metrics.EpisodeMetrics.intrusion_views`): ``view_steps`` in a
  scanning drone's footprint, ``lowest_agl_m``, ``tracked``, ``why_missed`` (``unseen``,
  ``unreported``, ``unconfirmed``; None when detected) and ``late`` (entered less than tau
  before the end, still inside);
* ``tracks``: per track (``twin.tracking``), its life: first look (``track_new``: time,
  place), confirmation (the alert: time and the matched intruder, or ``false``), rejection
  as a decoy, loss, the last step it was listed and how it ended (``rejected``, ``lost``,
  ``live`` at the end, ``gone`` unlisted without an event); from the ``track_*`` events,
  the step states filling in what they lack; ``track_counts``: tracks, confirmed, true,
  false, rejected, lost, live at the end;
* ``false_alarms``: count and times; ``failures``: drone losses (failure, crash,
  battery empty) with times and places;
* ``jammed_s``: per drone, simulation time spent under jamming (steps with a
  non-zero jamming level x step length), and the swarm total;
* ``coverage``: (t_s, coverage_pct) sampled at up to ``COVERAGE_SAMPLES`` points;
* ``metrics``: :class:`twin.metrics.EpisodeMetrics` fed the recorded steps, so its
  definitions (coverage %, detection accuracy, TTD, false alarms/h ...) are the
  same as live;
* ``problems``: the integrity problems of the file (``replay.integrity``: cut off,
  incomplete, chunks missing / duplicated / reordered, counts or digest not matching
  the episode-end record, metadata contradicting the header); ``incomplete``: no
  episode-end record. The summary covers what was recovered.
"""

from __future__ import annotations

import math
from collections import Counter

import numpy as np

from replay.reader import Recording
from twin.metrics import EpisodeMetrics
from twin.records import ACTIVE, FAILSAFE_KINDS, LOSS_KINDS, TRACK_STATES, StepRecord

COVERAGE_SAMPLES = 20
CONFIRMED = TRACK_STATES.index("confirmed")


def _num(v: float):
    return None if isinstance(v, float) and not math.isfinite(v) else v


def _new_life(tid: int, t_s: float, x_m: float, y_m: float) -> dict:
    return {"track": tid, "new_t_s": t_s, "new_x_m": _num(x_m), "new_y_m": _num(y_m), "confirmed_t_s": None,
            "intruder": None, "outcome": "unconfirmed", "rejected_t_s": None, "lost_t_s": None, "last_t_s": None,
            "steps": 0, "end": "gone"}


def _lives_from_steps(steps: list[StepRecord]) -> tuple[dict[int, dict], dict[int, Counter]]:
    """Each track's life as its step states show it, and its truth matches (intruder -> steps)."""
    lives: dict[int, dict] = {}
    matches: dict[int, Counter] = {}
    for r in steps:
        for tid, (x, y), state, j in zip(np.asarray(r.track_id).tolist(), np.asarray(r.track_xy).tolist(),
                                         np.asarray(r.track_state).tolist(), np.asarray(r.track_intruder).tolist(),
                                         strict=True):
            life = lives.get(tid)
            if life is None:
                life = lives[tid] = _new_life(tid, r.t_s, x, y)
            life["last_t_s"] = r.t_s
            life["steps"] += 1
            if state == CONFIRMED and life["confirmed_t_s"] is None:
                life["confirmed_t_s"], life["intruder"] = r.t_s, j if j >= 0 else None
                life["outcome"] = "true" if j >= 0 else "false"
            if j >= 0:
                matches.setdefault(tid, Counter())[j] += 1
    return lives, matches


def track_lives(steps: list[StepRecord]) -> tuple[list[dict], dict]:
    """Every track's life, by id, and the counts (see the module doc). The events decide where they
    exist (``track_new`` place and time, ``track_confirmed`` time and intruder, -1: false); the step
    states give the rest (a track confirmed in its state without the event, the last step listed); a
    never-confirmed track's ``intruder`` is the intruder its states matched most often (or None)."""
    lives, matches = _lives_from_steps(steps)
    for ev in (ev for r in steps for ev in r.events if ev.kind.startswith("track_") and ev.track >= 0):
        life = lives.get(ev.track)
        if life is None:
            life = lives[ev.track] = _new_life(ev.track, ev.t_s, float("nan"), float("nan"))
        if ev.kind == "track_new":
            life["new_t_s"], life["new_x_m"], life["new_y_m"] = ev.t_s, _num(ev.x_m), _num(ev.y_m)
        elif ev.kind == "track_confirmed":
            life["confirmed_t_s"], life["intruder"] = ev.t_s, ev.intruder if ev.intruder >= 0 else None
            life["outcome"] = "true" if ev.intruder >= 0 else "false"
        elif ev.kind in ("track_rejected", "track_lost"):
            life[f"{ev.kind[6:]}_t_s"] = ev.t_s
    live_at_end = set(np.asarray(steps[-1].track_id).tolist()) if steps else set()
    for tid, life in lives.items():
        if life["outcome"] == "unconfirmed" and tid in matches:
            life["intruder"] = matches[tid].most_common(1)[0][0]
        life["end"] = ("live" if tid in live_at_end else "rejected" if life["rejected_t_s"] is not None
                       else "lost" if life["lost_t_s"] is not None else "gone")
    out = [lives[k] for k in sorted(lives)]
    counts = {"tracks": len(out), "confirmed": sum(t["outcome"] != "unconfirmed" for t in out),
              "true": sum(t["outcome"] == "true" for t in out), "false": sum(t["outcome"] == "false" for t in out),
              "rejected": sum(t["end"] == "rejected" for t in out), "lost": sum(t["end"] == "lost" for t in out),
              "live_at_end": sum(t["end"] == "live" for t in out)}
    return out, counts


def audit(rec: Recording) -> dict:
    h, steps = rec.header, rec.steps
    summary, views = {}, {}
    if steps:
        metrics = EpisodeMetrics()
        metrics.on_reset(h)
        for r in rec.iter_steps():
            metrics.on_step(r)
        summary = {k: _num(v) for k, v in metrics.summary().items()}
        views = metrics.intrusion_views()
    events = [ev for r in steps for ev in r.events]
    spawn, detect, exit_ = {}, {}, {}
    for ev in events:
        if ev.kind == "spawn":
            spawn.setdefault(ev.intruder, ev.t_s)
        elif ev.kind == "detection":
            detect.setdefault(ev.intruder, ev.t_s)
        elif ev.kind == "exit":
            exit_.setdefault(ev.intruder, ev.t_s)
    intrusions = []
    for j in sorted(spawn):
        d = detect.get(j)
        outcome = "detected" if d is not None else "missed" if j in exit_ else "inside"
        intrusions.append({"intruder": j, "entered_t_s": spawn[j], "detected_t_s": d,
                           "time_to_detect_s": None if d is None else d - spawn[j],
                           "left_t_s": exit_.get(j), "outcome": outcome, **views.get(j, {})})
    jam = np.zeros(h.n_drones)
    for r in steps:
        jam += (r.jammed > 0) * (r.status == ACTIVE) * h.control_dt_s
    every = max(1, math.ceil(len(steps) / COVERAGE_SAMPLES))
    coverage = [(r.t_s, 100.0 * r.coverage_frac) for r in steps[every - 1::every]]
    tracks, track_counts = track_lives(steps)
    return {
        "file": str(rec.path),
        "scenario": h.scenario_name,
        "seed": h.seed,
        "policy": rec.metadata.get("policy", ""),
        "checkpoint_hash": rec.metadata.get("checkpoint_hash", ""),
        "n_drones": h.n_drones,
        "steps": len(steps),
        "duration_s": steps[-1].t_s if steps else 0.0,
        "truncated": rec.truncated,
        "incomplete": rec.incomplete,
        "note": rec.note,
        "problems": list(rec.problems),
        "timeline": [{"t_s": ev.t_s, "kind": ev.kind, "drone": ev.drone, "intruder": ev.intruder,
                      "x_m": _num(ev.x_m), "y_m": _num(ev.y_m), "text": ev.text, "track": ev.track}
                     for ev in events],
        "intrusions": intrusions,
        "detected": sum(i["outcome"] == "detected" for i in intrusions),
        "missed": sum(i["outcome"] == "missed" for i in intrusions),
        "inside_at_end": sum(i["outcome"] == "inside" for i in intrusions),
        "tracks": tracks,
        "track_counts": track_counts,
        "false_alarms": {"count": sum(ev.kind == "false_alarm" for ev in events),
                         "t_s": [ev.t_s for ev in events if ev.kind == "false_alarm"]},
        "failures": [{"t_s": ev.t_s, "drone": ev.drone, "kind": ev.kind, "x_m": _num(ev.x_m), "y_m": _num(ev.y_m)}
                     for ev in events if ev.kind in LOSS_KINDS],
        "failsafes": [{"t_s": ev.t_s, "drone": ev.drone, "kind": ev.kind, "text": ev.text}
                      for ev in events if ev.kind in FAILSAFE_KINDS],
        "jammed_s": {"total": float(jam.sum()), **{f"drone_{i}": float(v) for i, v in enumerate(jam) if v > 0}},
        "coverage": coverage,
        "metrics": summary,
    }


def _who(e: dict) -> str:
    parts = [f"drone_{e['drone']}" if e["drone"] >= 0 else "",
             f"intruder_{e['intruder']}" if e["intruder"] >= 0 else "",
             f"track_{e['track']}" if e.get("track", -1) >= 0 else ""]
    if e["x_m"] is not None:
        parts.append(f"at ({e['x_m']:.0f}, {e['y_m']:.0f}) m")
    if e["text"]:
        parts.append(e["text"])
    return " ".join(p for p in parts if p)


WHY_MISSED = {"unseen": "never in a camera footprint", "unreported": "in view, never reported by the sensor",
              "unconfirmed": "tracked, never confirmed"}


def _why(i: dict) -> str:
    """What the swarm saw of an undetected intrusion (empty for a detected one, or without step records)."""
    why = i.get("why_missed")
    if why is None:
        return ""
    seen = f", {i['view_steps']} steps in view, lowest {i['lowest_agl_m']:.0f} m AGL" if i["view_steps"] else ""
    late = ", entered less than tau before the end" if i["late"] else ""
    return f": {WHY_MISSED[why]}{seen}{late}"


def _t(v) -> str:
    return f"{v:.1f} s"


def _format_tracks(a: dict) -> list[str]:
    """The track lives, one line each, and their counts."""
    out = ["tracks"]
    for t in a.get("tracks", []):
        where = f" at ({t['new_x_m']:.0f}, {t['new_y_m']:.0f}) m" if t["new_x_m"] is not None else ""
        who = f"intruder_{t['intruder']}" if t["intruder"] is not None else "false"
        if t["confirmed_t_s"] is not None:
            conf = f"confirmed {_t(t['confirmed_t_s'])} {who}"
        else:
            conf = "never confirmed" + (f" (on intruder_{t['intruder']})" if t["intruder"] is not None else "")
        if t["end"] == "rejected":
            end = f"rejected {_t(t['rejected_t_s'])} (decoy)"
        elif t["end"] == "lost":
            end = f"lost {_t(t['lost_t_s'])}"
        elif t["end"] == "live":
            end = "live at end"
        else:
            end = f"last listed {_t(t['last_t_s'])}" if t["last_t_s"] is not None else "never listed"
        out.append(f"  track_{t['track']:<5} new {_t(t['new_t_s']):>8}{where}, {conf}, {end}")
    c = a.get("track_counts")
    if c is not None:
        out.append(f"  tracks {c['tracks']}, confirmed {c['confirmed']} (true {c['true']}, false {c['false']}), "
                   f"rejected {c['rejected']}, lost {c['lost']}, live at end {c['live_at_end']}")
    return out


def format_audit(a: dict) -> str:
    """The audit as plain text: header, timeline, summary."""
    out = [f"{a['file']}: {a['scenario']}, seed {a['seed']}, policy {a['policy'] or '?'}, {a['n_drones']} drones, "
           f"{a['steps']} steps ({a['duration_s']:.0f} s)"]
    out += [p if p.startswith(a["file"]) else f"{a['file']}: {p}" for p in a["problems"]]
    out.append("")
    out.append("timeline")
    for e in a["timeline"]:
        out.append(f"  {e['t_s']:8.1f} s  {e['kind']:<15} {_who(e)}")
    out.append("")
    out.append("intrusions")
    for i in a["intrusions"]:
        ttd = f"detected after {i['time_to_detect_s']:.0f} s" if i["time_to_detect_s"] is not None else i["outcome"]
        out.append(f"  intruder_{i['intruder']:<4} entered {i['entered_t_s']:7.1f} s  {ttd}{_why(i)}")
    out.append(f"  detected {a['detected']}, missed {a['missed']}, inside at end {a['inside_at_end']}")
    out += _format_tracks(a)
    fa = a["false_alarms"]
    times = ", ".join(f"{t:.0f}" for t in fa["t_s"][:20]) + (" ..." if fa["count"] > 20 else "")
    out.append(f"false alarms: {fa['count']}" + (f" (t = {times} s)" if fa["count"] else ""))
    out.append(f"drones lost: {len(a['failures'])}")
    for f in a["failures"]:
        out.append(f"  {f['t_s']:8.1f} s  drone_{f['drone']} {f['kind']}")
    out.append(f"autopilot failsafes and warnings: {len(a['failsafes'])}")
    for f in a["failsafes"]:
        out.append(f"  {f['t_s']:8.1f} s  drone_{f['drone']} {f['kind']}" + (f" ({f['text']})" if f["text"] else ""))
    jam = a["jammed_s"]
    per = ", ".join(f"{k} {v:.0f} s" for k, v in jam.items() if k != "total")
    out.append(f"time jammed: {jam['total']:.0f} drone-s" + (f" ({per})" if per else ""))
    out.append("coverage over time: " + ", ".join(f"{t:.0f} s {c:.1f}%" for t, c in a["coverage"]))
    out.append("")
    out.append("metrics")
    width = max((len(k) for k in a["metrics"]), default=0)
    for k, v in a["metrics"].items():
        out.append(f"  {k:<{width}}  {'n/a' if v is None else f'{v:12.2f}'}")
    return "\n".join(out)
