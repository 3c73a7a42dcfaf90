"""Env step throughput with random actions: bordertwin vs PettingZoo MPE simple_spread.

    .venv/bin/python bench/env_step.py [--steps 300] [--sizes 10,50,200,500] [--worlds 16] [--rounds 1]

Prints env steps/s and agent-steps/s per swarm size on ``normal``: the PettingZoo env (one
world) and the batched twin (``twin.vector.BatchEnv``, ``--worlds`` K worlds stepped as one,
dense actions, agent-steps counted over all K worlds); then the same for MPE
``simple_spread`` (mpe2 package) at N = 10 and 50 measured in the same run, the ratios at 50
and the cost-per-agent-step growth from 50 to the largest size.
Actions are pre-drawn so the sampling cost is not timed. Single process. The env
flies the analytic sensor unless ``--sensor camera`` (bench/camera.py measures the
camera path against it). ``--rounds R`` measures every row R times, one round of all rows
after another, and reports each row's median: on a shared machine whose speed drifts, the
reference and the twin are then timed through the same spells.
"""

from __future__ import annotations

import argparse
import importlib
import sys
import time

import numpy as np

import twin


def time_env(env, steps: int, seed: int = 0) -> tuple[float, float]:
    env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    agents = list(env.possible_agents)
    spaces = {a: env.action_space(a) for a in agents}
    low = {a: spaces[a].low for a in agents}
    high = {a: spaces[a].high for a in agents}
    pre = [{a: rng.uniform(low[a], high[a]).astype(np.float32) for a in agents} for _ in range(steps)]
    agent_steps = 0
    t0 = time.perf_counter()
    for k in range(steps):
        if not env.agents:
            env.reset(seed=seed + k)
        live = env.agents
        env.step({a: pre[k][a] for a in live})
        agent_steps += len(live)
    dt = time.perf_counter() - t0
    return steps / dt, agent_steps / dt


def time_batch(scenario, k: int, steps: int, seed: int = 0) -> tuple[float, float]:
    """(batch steps/s, agent-steps/s over all K worlds) of a BatchEnv with pre-drawn actions."""
    from twin.vector import BatchEnv

    env = BatchEnv(scenario, list(range(seed, seed + k)))
    _, alive, _ = env.reset()
    pre = np.random.default_rng(seed).uniform(-1, 1, (steps, k, env.n, 5)).astype(np.float32)
    agent_steps = 0
    t0 = time.perf_counter()
    for s in range(steps):
        agent_steps += int(alive.sum())
        (_, alive, _), _ = env.step(pre[s])
    dt = time.perf_counter() - t0
    return steps / dt, agent_steps / dt


def mpe_simple_spread():
    """The reference: mpe2's simple_spread under the name its release uses (``simple_spread_v4`` since mpe2 1.2,
    ``simple_spread_v3`` before), or exit with a message: a benchmark without its reference prints no ratio."""
    try:
        import mpe2  # noqa: F401
    except ImportError:
        sys.exit("bench/env_step.py: the reference row needs mpe2 (make install; it is in the dev extras)")
    for version in ("simple_spread_v4", "simple_spread_v3"):
        try:
            return importlib.import_module(f"mpe2.{version}"), version
        except ImportError:
            continue
    sys.exit("bench/env_step.py: mpe2 has neither simple_spread_v4 nor simple_spread_v3")


def measure(args, sizes: list[int], spread, version: str) -> list[tuple[str, int, float, float]]:
    """One round of every row: (name, N, steps/s, agent-steps/s)."""
    rows = []
    for n in sizes:
        env = twin.make_env(args.scenario, n_drones=n, max_steps=10**6, **{"sensor.kind": args.sensor})
        rows.append((f"bordertwin {args.scenario}", n, *time_env(env, args.steps)))
        if args.worlds > 0:
            batch_steps = max(10, args.steps // args.worlds)
            rows.append((f"batched K={args.worlds}", n, *time_batch(env.scenario, args.worlds, batch_steps)))
    for n in (10, 50):
        env = spread.parallel_env(N=n, max_cycles=10**6, continuous_actions=True)
        rows.append((f"mpe2 {version}", n, *time_env(env, max(30, args.steps // (n // 10)))))
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--sizes", default="10,50,200,500")
    ap.add_argument("--scenario", default="normal")
    ap.add_argument("--worlds", type=int, default=16, help="K of the batched rows (0: leave them out)")
    ap.add_argument("--sensor", choices=("analytic", "camera"), default="analytic",
                    help="sensor.kind (default analytic: the physics, comms and bookkeeping cost; "
                         "bench/camera.py measures the camera)")
    ap.add_argument("--rounds", type=int, default=1, help="measure every row this many times, rounds interleaved; "
                                                          "each row's median is reported")
    args = ap.parse_args()
    if args.rounds < 1:
        ap.error(f"--rounds must be at least 1, not {args.rounds}")
    sizes = [int(s) for s in args.sizes.split(",")]
    spread, version = mpe_simple_spread()
    runs = [measure(args, sizes, spread, version) for _ in range(args.rounds)]
    rows = [(name, n, float(np.median([r[i][2] for r in runs])), float(np.median([r[i][3] for r in runs])))
            for i, (name, n, _, _) in enumerate(runs[0])]
    print(f"{'env':<22}{'N':>5}{'steps/s':>12}{'agent-steps/s':>16}{'us/agent-step':>15}")
    for name, n, sps, asps in rows:
        print(f"{name:<22}{n:>5}{sps:>12.1f}{asps:>16.0f}{1e6 / asps:>15.1f}")
    mpe = {n: a for name, n, _, a in rows if name.startswith("mpe2")}
    for prefix in ("bordertwin", "batched"):
        ours = {n: a for name, n, _, a in rows if name.startswith(prefix)}
        if 50 in ours and 50 in mpe:
            print(f"ratio at N=50: {prefix} / MPE agent-steps/s = {ours[50] / mpe[50]:.1f}x (target >= 25x)")
        if 50 in ours and max(sizes) > 50:
            big = max(sizes)
            print(f"{prefix}: cost per agent-step, N={big} vs N=50: {ours[50] / ours[big]:.2f}x (target <= 2x)")


if __name__ == "__main__":
    main()
