"""Env copies for learners (``agents.vec.VecEnv``): inline against worker processes, and what a sleeping core costs.

    .venv/bin/python bench/vec_env.py [--envs 8,16] [--drones 20] [--steps 200] [--gap-ms 2] [--rounds 2]

Two tables, random actions, analytic sensor, ``normal``:

* **VecEnv.** Env-only agent-steps/s of E copies stepped inline (one batch in this process) and
  with ``subprocess=True`` (this process steps the first share, one worker process each other
  share), with ``--gap-ms`` of busy work in this process between steps, as a learner's forward
  pass would take. The ratio is workers over inline, measured in the same run.
* **A pause between steps.** One batch of ``--envs``' first value, stepped back to back, after
  ``--gap-ms`` of sleep, and after as long a busy wait: ms a step of each. A core that sleeps
  between steps steps slower after it wakes; VecEnv's workers and learner therefore poll their
  pipes (``agents.vec.SPIN_S``) instead of blocking at once.

``--rounds R`` measures every row R times, rounds interleaved, and reports each row's median.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

import twin
from agents.vec import VecEnv
from twin.vector import BatchEnv


def scenario(n_drones: int):
    return twin.make_env("normal", n_drones=n_drones, max_steps=1000, **{"sensor.kind": "analytic"}).scenario


def busy_wait(s: float) -> None:
    end = time.perf_counter() + s
    while time.perf_counter() < end:
        pass


def time_vec(sc, n_envs: int, subprocess: bool, steps: int, gap_s: float) -> float:
    """Env-only agent-steps/s of a VecEnv, ``gap_s`` of busy work in this process before each step."""
    vec = VecEnv(sc, n_envs, seed=0, subprocess=subprocess)
    try:
        _, alive, _ = vec.reset()
        pre = np.random.default_rng(0).uniform(-1, 1, (steps + 10, n_envs, vec.n_agents, 5)).astype(np.float32)
        for s in range(10):
            alive = vec.step(pre[s]).alive
        busy, agent_steps = 0.0, 0
        for s in range(10, steps + 10):
            busy_wait(gap_s)
            agent_steps += int(alive.sum())
            t = time.perf_counter()
            alive = vec.step(pre[s]).alive
            busy += time.perf_counter() - t
        return agent_steps / busy
    finally:
        vec.close()


def time_pause(sc, k: int, steps: int, pause: str, gap_s: float) -> float:
    """ms a step of one K-world batch, each step after a pause: none, a sleep or a busy wait of ``gap_s``."""
    env = BatchEnv(sc, list(range(k)))
    env.reset()
    pre = np.random.default_rng(0).uniform(-1, 1, (steps + 10, k, env.n, 5)).astype(np.float32)
    for s in range(10):
        env.step(pre[s])
    busy = 0.0
    for s in range(10, steps + 10):
        if pause == "sleep":
            time.sleep(gap_s)
        elif pause == "busy wait":
            busy_wait(gap_s)
        t = time.perf_counter()
        env.step(pre[s])
        busy += time.perf_counter() - t
    return busy / steps * 1e3


def measure(args, sc, envs: list[int]) -> list[tuple[str, float]]:
    gap_s = args.gap_ms / 1e3
    rows = []
    for e in envs:
        for sub in (False, True):
            rows.append((f"E={e} {'workers' if sub else 'inline'}", time_vec(sc, e, sub, args.steps, gap_s)))
    for pause in ("none", "sleep", "busy wait"):
        rows.append((f"K={envs[0]} after {pause}", time_pause(sc, envs[0], args.steps, pause, gap_s)))
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--envs", default="8,16", help="env copies, comma-separated")
    ap.add_argument("--drones", type=int, default=20)
    ap.add_argument("--steps", type=int, default=200, help="timed steps per row")
    ap.add_argument("--gap-ms", type=float, default=2.0, help="work or pause between two steps, ms")
    ap.add_argument("--rounds", type=int, default=1, help="measure every row this many times, rounds "
                                                          "interleaved; each row's median is reported")
    args = ap.parse_args()
    try:
        envs = [int(e) for e in args.envs.split(",")]
    except ValueError:
        ap.error(f"--envs must be comma-separated ints, not {args.envs!r}")
    for name in ("drones", "steps", "rounds"):
        if getattr(args, name) < 1:
            ap.error(f"--{name} must be at least 1, not {getattr(args, name)}")
    if min(envs) < 1 or args.gap_ms < 0:
        ap.error("--envs must be positive and --gap-ms not negative")
    sc = scenario(args.drones)
    runs = [measure(args, sc, envs) for _ in range(args.rounds)]
    med = {name: float(np.median([r[i][1] for r in runs])) for i, (name, _) in enumerate(runs[0])}
    print(f"VecEnv, {args.drones} drones, {args.gap_ms:g} ms of busy work between steps\n")
    print("| copies | inline agent-steps/s | workers agent-steps/s | workers / inline |\n| ---: | ---: | ---: | ---: |")
    for e in envs:
        a, b = med[f"E={e} inline"], med[f"E={e} workers"]
        print(f"| {e} | {a:,.0f} | {b:,.0f} | {b / a:.2f}x |")
    print(f"\nOne batch of K = {envs[0]}, a pause of {args.gap_ms:g} ms before each step\n")
    print("| before each step | ms a step | against none |\n| --- | ---: | ---: |")
    for pause in ("none", "sleep", "busy wait"):
        ms = med[f"K={envs[0]} after {pause}"]
        print(f"| {pause} | {ms:.2f} | {ms / med[f'K={envs[0]} after none']:.2f}x |")


if __name__ == "__main__":
    main()
