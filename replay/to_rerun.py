"""Rebuild the Rerun recording of an episode from its MCAP alone (no re-simulation).

    stats = replay.replay_to_rerun(replay.read_recording("ep.mcap"), rrd_path="ep.rrd")

The recorded step states and header feed the same :class:`recorders.RerunRecorder`
the live run uses, so the entity tree and blueprint are identical (the tracks under
``world/tracks`` included: they are drawn from the recorded step states); camera frames
come from the ``/drones/drone_<i>/image`` topics (logged as encoded JPEG, not
re-decoded), coverage heatmaps from the grid rebuilt from the recorded seen cells.
"""

from __future__ import annotations

import json
import time
from collections import defaultdict
from pathlib import Path

from recorders.mcap_recorder import IMAGE_TOPIC_RE, sim_ns
from recorders.rerun_recorder import HEATMAP_EVERY, RerunRecorder
from replay.reader import Recording, decoder_for_scan


class _WithFrames:
    """A StepRecord plus the camera frames read back from the image topics."""

    def __init__(self, rec, frames):
        self._rec, self.camera_frames = rec, frames

    def __getattr__(self, name):
        return getattr(self._rec, name)


def _frames_by_time(rec: Recording) -> dict[int, dict[int, bytes]]:
    out: dict[int, dict[int, bytes]] = defaultdict(dict)
    decode = decoder_for_scan(rec.scan)
    for m in rec.scan.messages:
        match = IMAGE_TOPIC_RE.fullmatch(m.topic)
        if match and int(match[1]) < rec.header.n_drones:
            out[m.log_time_ns][int(match[1])] = decode(m).data
    return out


def _camera(meta: dict[str, str]) -> tuple[float, int]:
    """Camera field of view and resolution from the resolved scenario; the defaults where it has none
    (or is damaged: replay draws what was recovered)."""
    try:
        sensor = json.loads(meta.get("scenario_resolved", "{}")).get("sensor", {})
        fov, px = float(sensor.get("fov_deg", 70.0)), int(sensor.get("resolution_px", 128))
    except (ValueError, TypeError, AttributeError):
        return 70.0, 128
    return (fov, px) if 0 < fov < 180 and 0 < px <= 8192 else (70.0, 128)


def replay_to_rerun(rec: Recording, rrd_path: str | Path | None = None, *, spawn: bool = False,
                    images: bool = True) -> dict[str, float]:
    """Write ``rrd_path`` and/or stream to a spawned viewer; returns steps, sim and wall seconds."""
    t0 = time.perf_counter()
    fov, px = _camera(rec.metadata)
    rr_rec = RerunRecorder(rrd_path, live="spawn" if spawn else None, images=images,
                           name=f"{rec.header.scenario_name} {rec.path.stem} (replay)",
                           heatmap_every=HEATMAP_EVERY if rec.has_coverage else 0, camera_fov_deg=fov,
                           camera_px=px)
    rr_rec.on_reset(rec.header)
    frames = _frames_by_time(rec) if images else {}
    for r in rec.iter_steps(grids=rec.has_coverage):
        f = frames.get(sim_ns(r.t_s))
        rr_rec.on_step(_WithFrames(r, f) if f else r)
    rr_rec.close()
    wall = time.perf_counter() - t0
    sim = rec.steps[-1].t_s if rec.steps else 0.0
    return {"steps": len(rec.steps), "sim_s": sim, "wall_s": wall, "speedup": sim / max(wall, 1e-9)}
