"""CPU cost of evaluation episodes, to size ``bordertwin eval`` grids.

    .venv/bin/python bench/eval.py                       # sizes 10,30,50; 400 steps; normal
    .venv/bin/python bench/eval.py --sizes 20 --steps 1200
    .venv/bin/python bench/eval.py --sizes 20 --worlds 4      # also K episodes on one batch of worlds

Runs one episode per (policy, swarm size) in this process through the same code as
``bordertwin eval`` (``bordertwin.evaluation.grid.run_one``) and prints CPU seconds
(``time.process_time``, which other jobs on the machine inflate far less than wall
time) and wall seconds per episode, then extrapolates the CPU seconds of a grid of
full-length episodes (cost per step is close to constant over an episode) and its wall
time on ``--cores`` otherwise idle cores. With ``--worlds K`` it flies K seeds one after another
and then the same K seeds on one batch of worlds (``bordertwin eval --worlds K``,
``bordertwin.evaluation.grid.run_group``) and prints both costs per episode and their ratio.
"""

from __future__ import annotations

import argparse
import time

from bordertwin.evaluation.grid import EpisodeKey, run_group, run_one


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--policies", default="random,rule,central,idleness")
    ap.add_argument("--scenario", default="normal")
    ap.add_argument("--sizes", default="10,30,50")
    ap.add_argument("--steps", type=int, default=400, help="steps per measured episode")
    ap.add_argument("--full-steps", type=int, default=1200, help="episode length to extrapolate to")
    ap.add_argument("--scenarios", type=int, default=5, help="scenarios in the extrapolated grid")
    ap.add_argument("--seeds", type=int, default=10, help="seeds in the extrapolated grid")
    ap.add_argument("--cores", type=int, default=2)
    ap.add_argument("--worlds", type=int, default=1, help="K > 1: also time K seeds on one batch of worlds")
    ap.add_argument("--sweep", default="", help="one sweep setting for every episode, e.g. sensor.kind=analytic "
                                                "(default: the scenario as is, camera sensor)")
    args = ap.parse_args()
    policies = args.policies.split(",")
    sizes = [int(s) for s in args.sizes.split(",")]
    k = max(args.worlds, 1)
    batched = f" CPU s / episode, {k} batched | batched / single |" if k > 1 else ""
    print(f"| policy | N | CPU s / {args.steps} steps | wall s | CPU s / {args.full_steps}-step episode |{batched}")
    print("| --- | ---: | ---: | ---: | ---: |" + (" ---: | ---: |" if k > 1 else ""))
    per_size: dict[int, float] = {}
    for n in sizes:
        for p in policies:
            keys = [EpisodeKey(p, args.scenario, n, seed, args.sweep, args.steps) for seed in range(k)]
            run_one(EpisodeKey(p, args.scenario, n, 1, args.sweep, 5))  # build and cache the env outside the timing
            c0, w0 = time.process_time(), time.perf_counter()
            for key in keys:
                run_one(key)
            cpu, wall = (time.process_time() - c0) / k, (time.perf_counter() - w0) / k
            full = cpu * args.full_steps / args.steps
            per_size[n] = per_size.get(n, 0.0) + full
            row = f"| {p} | {n} | {cpu:.2f} | {wall:.2f} | {full:.1f} |"
            if k > 1:
                run_group([EpisodeKey(p, args.scenario, n, s, args.sweep, 5) for s in range(k)])  # builds the batch
                c0 = time.process_time()
                run_group(keys)
                cpu_b = (time.process_time() - c0) / k
                row += f" {cpu_b:.2f} | {cpu_b / cpu:.2f} |"
            print(row, flush=True)
    grid = args.scenarios * args.seeds
    print()
    print(f"Extrapolated to {len(policies)} policies x {args.scenarios} scenarios x {args.seeds} seeds "
          f"of {args.full_steps} steps, on {args.cores} idle cores:")
    for n, cpu in per_size.items():
        print(f"- N = {n}: {cpu * grid:.0f} CPU s, {cpu * grid / args.cores / 60:.1f} min")


if __name__ == "__main__":
    main()
