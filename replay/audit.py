"""Audit a recorded episode: a timeline of its events and a summary, from the file alone.

    report = replay.audit(replay.read_recording("runs/x/episode_0000.mcap"))
    print(replay.format_audit(report))          # or json.dumps(report)

The summary rebuilds what it needs from the recorded step states:

* ``intrusions``: per intruder, when it entered, whether and when it was first
  truly detected (``time_to_detect_s``), and how it ended (``detected``, ``missed``
  when it left undetected, ``inside`` when still in the corridor at the end);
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

import numpy as np

from replay.reader import Recording
from twin.metrics import EpisodeMetrics
from twin.records import ACTIVE, FAILSAFE_KINDS, LOSS_KINDS

COVERAGE_SAMPLES = 20


def _num(v: float):
    return None if isinstance(v, float) and not math.isfinite(v) else v


def audit(rec: Recording) -> dict:
    h, steps = rec.header, rec.steps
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
                           "left_t_s": exit_.get(j), "outcome": outcome})
    jam = np.zeros(h.n_drones)
    for r in steps:
        jam += (r.jammed > 0) * (r.status == ACTIVE) * h.control_dt_s
    every = max(1, math.ceil(len(steps) / COVERAGE_SAMPLES))
    coverage = [(r.t_s, 100.0 * r.coverage_frac) for r in steps[every - 1::every]]
    summary = {}
    if steps:
        metrics = EpisodeMetrics()
        metrics.on_reset(h)
        for r in rec.iter_steps():
            metrics.on_step(r)
        summary = {k: _num(v) for k, v in metrics.summary().items()}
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
                      "x_m": _num(ev.x_m), "y_m": _num(ev.y_m), "text": ev.text} for ev in events],
        "intrusions": intrusions,
        "detected": sum(i["outcome"] == "detected" for i in intrusions),
        "missed": sum(i["outcome"] == "missed" for i in intrusions),
        "inside_at_end": sum(i["outcome"] == "inside" for i in intrusions),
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
             f"intruder_{e['intruder']}" if e["intruder"] >= 0 else ""]
    if e["x_m"] is not None:
        parts.append(f"at ({e['x_m']:.0f}, {e['y_m']:.0f}) m")
    if e["text"]:
        parts.append(e["text"])
    return " ".join(p for p in parts if p)


def format_audit(a: dict) -> str:
    """The audit as plain text: header, timeline, summary."""
    out = [f"{a['file']}: {a['scenario']}, seed {a['seed']}, policy {a['policy'] or '?'}, {a['n_drones']} drones, "
           f"{a['steps']} steps ({a['duration_s']:.0f} s)"]
    out += [p if p.startswith(a["file"]) else f"{a['file']}: {p}" for p in a["problems"]]
    out.append("")
    out.append("timeline")
    for e in a["timeline"]:
        out.append(f"  {e['t_s']:8.1f} s  {e['kind']:<13} {_who(e)}")
    out.append("")
    out.append("intrusions")
    for i in a["intrusions"]:
        ttd = f"detected after {i['time_to_detect_s']:.0f} s" if i["time_to_detect_s"] is not None else i["outcome"]
        out.append(f"  intruder_{i['intruder']:<4} entered {i['entered_t_s']:7.1f} s  {ttd}")
    out.append(f"  detected {a['detected']}, missed {a['missed']}, inside at end {a['inside_at_end']}")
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
