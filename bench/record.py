"""Recording cost: env steps/s at 50 drones with no recorder, MCAP (no images), MCAP with
images, and a Rerun file; then replay of the MCAP to ``.rrd`` against real time.

    .venv/bin/python bench/record.py [--drones 50] [--steps 300] [--repeats 3]

Every configuration flies the same seeded episode of the ``random`` policy on
``normal``; the whole episode is timed (reset, steps with the policy, closing the
files), best of ``--repeats``, configurations interleaved. The cost is read from the
process CPU time (``time.process_time``), which load from other processes on a shared
machine disturbs far less than wall time; both are printed.
"MCAP with images" feeds synthetic ``--image-px`` square grey frames (a crop of a
fixed, smoothed noise texture that moves with the drone) for every scanning drone,
because the episode flies the analytic sensor, which renders none (the camera's own
cost is bench/camera.py's; with it the env is 8-9x slower and the recorders' share
smaller); it measures the recorder's JPEG + write cost, not the camera's rendering.
The overheads are relative to the metrics-only run (what ``simulate`` always
attaches: ``EpisodeMetrics``, which also makes the env build step records and the
coverage grid).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from agents.registry import make_policy
from recorders import McapRecorder, RerunRecorder
from replay import read_recording, replay_to_rerun
from twin.env import make_env
from twin.metrics import EpisodeMetrics


class SyntheticFrames:
    """Wraps a recorder; adds a grey frame per scanning drone to each record."""

    def __init__(self, inner, px: int):
        self.inner, self.px = inner, px
        self.wants_coverage_grid = getattr(inner, "wants_coverage_grid", False)
        noise = np.random.default_rng(0).random((1024, 1024)).astype(np.float32)
        self.texture = cv2.GaussianBlur(noise, (0, 0), 4.0)
        self.texture = cv2.normalize(self.texture, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)

    def on_reset(self, header):
        self.inner.on_reset(header)

    def on_step(self, rec):
        frames = {}
        for i in np.nonzero(rec.scanning)[0]:
            x, y = (int(v) % (1024 - self.px) for v in rec.pos_m[i])
            frames[int(i)] = self.texture[y:y + self.px, x:x + self.px]
        self.inner.on_step(_Proxy(rec, frames))

    def close(self):
        self.inner.close()


class Keep:
    """Keeps the header and every step record (with the coverage grid, as EpisodeMetrics gets it)."""

    wants_coverage_grid = True

    def on_reset(self, header):
        self.header, self.steps = header, []

    def on_step(self, rec):
        self.steps.append(rec)


class _Proxy:
    def __init__(self, rec, frames):
        self._rec, self.camera_frames = rec, frames

    def __getattr__(self, name):
        return getattr(self._rec, name)


def run(args, listeners) -> tuple[float, float]:
    """(CPU, wall) seconds of one episode with ``listeners`` attached: reset, every step
    (policy included, the same in every configuration) and closing the recorders."""
    env = make_env("normal", n_drones=args.drones, max_steps=args.steps, **{"sensor.kind": "analytic"})
    for lis in listeners:
        env.add_listener(lis)
    policy = make_policy("random", env)
    cpu, wall = time.process_time(), time.perf_counter()
    obs, _ = env.reset(seed=0)
    policy.reset(env, seed=0)
    while env.agents:
        obs, *_ = env.step(policy.act(obs, env))
    for lis in listeners:
        if hasattr(lis, "close"):
            lis.close()
    return time.process_time() - cpu, time.perf_counter() - wall


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--drones", type=int, default=50)
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--image-px", type=int, default=128)
    args = ap.parse_args()
    out = Path(tempfile.mkdtemp(prefix="bench_record_"))
    configs = {
        "no recorder": lambda k: [],
        "metrics only": lambda k: [EpisodeMetrics()],
        "MCAP, no images": lambda k: [EpisodeMetrics(), McapRecorder(out / f"noimg{k}.mcap", images=False)],
        "MCAP + images": lambda k: [EpisodeMetrics(),
                                    SyntheticFrames(McapRecorder(out / f"img{k}.mcap"), args.image_px)],
        "Rerun .rrd": lambda k: [EpisodeMetrics(), RerunRecorder(out / f"rr{k}.rrd")],
    }
    cpu = {name: float("inf") for name in configs}
    wall = dict(cpu)
    for k in range(args.repeats):  # interleaved, so load from other processes hits every configuration
        for name, make in configs.items():
            c, w = run(args, make(k))
            cpu[name], wall[name] = min(cpu[name], c), min(wall[name], w)
    base_c, base_w = cpu["metrics only"], wall["metrics only"]
    print(f"normal, {args.drones} drones, {args.steps} steps, best of {args.repeats} (whole episode, policy included)")
    print(
        f"  {'configuration':<18} {'steps/s':>8} {'CPU ms/step':>12} "
        f"{'CPU vs metrics':>15} {'wall vs metrics':>16}  file"
    )
    files = {"MCAP, no images": out / "noimg0.mcap", "MCAP + images": out / "img0.mcap", "Rerun .rrd": out / "rr0.rrd"}
    for name in configs:
        size = f"{files[name].stat().st_size / 2**20:.2f} MiB" if name in files else ""
        print(f"  {name:<18} {args.steps / wall[name]:8.1f} {1e3 * cpu[name] / args.steps:12.3f} "
              f"{100 * (cpu[name] / base_c - 1):+14.1f}% {100 * (wall[name] / base_w - 1):+15.1f}%  {size}")
    records = Keep()
    run(args, [EpisodeMetrics(), records])
    alone = []
    for k in range(args.repeats):
        mcap = McapRecorder(out / f"alone{k}.mcap", images=False)
        mcap.on_reset(records.header)
        t = time.process_time()
        for r in records.steps:
            mcap.on_step(r)
        mcap.close()
        alone.append((time.process_time() - t) / len(records.steps))
    print(f"  MCAP recorder alone (on_step + close over the recorded steps): {1e3 * min(alone):.3f} CPU ms/step "
          f"= {100 * min(alone) / (base_c / args.steps):.1f}% of the metrics-only step")
    rec = read_recording(out / "noimg0.mcap")
    speeds = [replay_to_rerun(rec, out / f"replay{k}.rrd")["speedup"] for k in range(args.repeats)]
    t_read = time.perf_counter()
    read_recording(out / "noimg0.mcap")
    t_read = time.perf_counter() - t_read
    sim_s = rec.steps[-1].t_s
    print(f"  replay MCAP -> .rrd: {max(speeds):.0f}x real time ({sim_s:.0f} s simulated; "
          f"reading the MCAP {t_read:.2f} s more, {sim_s / (t_read + sim_s / max(speeds)):.0f}x including it)")
    print(f"  files in {out}")


if __name__ == "__main__":
    main()
