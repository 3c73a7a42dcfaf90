"""Training throughput of MAPPO, MADDPG and QMIX, and time-to-baseline of a training run.

    .venv/bin/python bench/train.py [--envs 2,8] [--inline]        # throughput, 20 and 50 drones
    .venv/bin/python bench/train.py --run runs/mappo-ship --skip-throughput --plot docs/training_curves.png

Throughput: each algorithm trains on ``normal`` for ``--steps`` agent-steps with
``--envs`` env copies (default each trainer's own) in worker processes, one per core,
each stepping its copies as one batch of the batched twin (``--inline``: also with all
copies as one batch in this process), the trainers' defaults otherwise; the table
gives agent-steps/s over the whole call (worker start-up included; with ``--steps``
large enough it is a small share) at each swarm size.

Time-to-baseline (``--run``): the best baseline's coverage on a full ``normal``
episode, flown with the run's own scenario settings (its ``--set`` overrides: the
same sensor), against the run on that scenario, read two ways:

* its training episodes (TensorBoard ``train/coverage_pct`` of the stage named
  ``normal`` or ``wind``, both plain ``normal``; sampled actions): the wall-clock
  time since the run started at which the mean of the last 4 first exceeded the
  baseline on seeds ``--seeds``;
* its evaluation episodes (``eval/coverage_pct``, written every ``--eval-every``
  agent-steps: the deterministic policy on the run's evaluation seed): the time of
  the first that exceeded the baseline flown on that same seed. Their time is
  part of the run's wall clock.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib
import tempfile
import time
from pathlib import Path
from typing import NamedTuple

import numpy as np

ALGOS = ("mappo", "maddpg", "qmix")


def throughput(algo: str, n: int, steps: int, seed: int = 0, envs: int | None = None,
               subprocess: bool = True) -> float:
    from agents.scaffold import train

    mod = importlib.import_module(f"agents.{algo}")
    exp = dataclasses.replace(mod.EXPERIMENT, scenario="normal", n_drones=n, total_steps=steps, seed=seed,
                              eval_every=0, checkpoint_every=0, n_envs=envs or mod.EXPERIMENT.n_envs,
                              subprocess=subprocess)
    cfg = mod.Learner.Config()
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        train(mod.Learner, exp, cfg, Path(tmp), progress=False)
        wall = time.perf_counter() - t0
    return steps / wall


# time-to-baseline is about coverage: idleness flies its coverage-first settings (docs/results.md), not its
# detection-first defaults, so the bar is the highest coverage a baseline reaches
COVERAGE_FIRST = {"idleness": {"entry_weight": 0.0, "flight.weather_agl": False}}


class RunLog(NamedTuple):
    """What ``--run`` reads of a run folder, read once: its TensorBoard scalars, their first and
    last wall-clock stamps, the TensorBoard run's name and the run's last checkpoint."""

    ea: object
    start: float
    end: float
    name: str
    ckpt: dict


def read_run(run_dir: Path) -> RunLog:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    from agents import checkpoint

    tb = next((run_dir / "tb").iterdir())
    ea = EventAccumulator(str(tb), size_guidance={"scalars": 0})
    ea.Reload()
    stamps = [e.wall_time for e in ea.Scalars("charts/agent_steps_per_s")]
    return RunLog(ea, min(stamps), max(stamps), tb.name, checkpoint.load(run_dir / "checkpoints" / "last.pt"))


def run_settings(log: RunLog) -> tuple[dict, int]:
    """The scenario overrides a run trained with (its ``--set``, sensor, swarm size and episode
    length) and its evaluation seed."""
    from agents.experiment import split_config

    algo = importlib.import_module(f"agents.{log.ckpt['algo']}")
    exp, _ = split_config(log.ckpt["config"], algo.Learner.Config)
    return exp.scenario_overrides(), exp.eval_seed


def baseline_coverage(names: list[str], seeds: list[int], overrides: dict | None = None) -> dict[str, float]:
    import twin
    from agents import PolicyError, make_policy
    from agents.episode import run_episode
    from bordertwin.evaluation.grid import set_policy_params

    out = {}
    for name in names:
        vals = []
        for s in seeds:
            env = twin.make_env("normal", **(overrides or {}))
            try:
                pol = make_policy(name, env)
            except PolicyError:
                break
            set_policy_params(pol, COVERAGE_FIRST.get(name, {}))
            vals.append(run_episode(env, pol, seed=s)["coverage_pct"])
        if vals:
            out[name] = float(np.mean(vals))
    return out


def time_to_target(log: RunLog, target: float) -> tuple[float | None, float, float]:
    """(seconds to exceed target or None, best 4-episode mean, run wall seconds) from TensorBoard."""
    ea, start, end = log.ea, log.start, log.end
    has_stage = "curriculum/stage" in ea.Tags()["scalars"]
    stage = {e.step: e.value for e in ea.Scalars("curriculum/stage")} if has_stage else {}
    cov = ea.Scalars("train/coverage_pct")
    names = log.ckpt["extra"]["schedule"]["stage_names"]
    keep = [i for i, s in enumerate(names) if s in ("normal", "wind")]
    steps = sorted(stage)

    def stage_at(step):
        if not steps:
            return keep[0] if keep else 0
        i = np.searchsorted(steps, step, side="right") - 1
        return int(stage[steps[max(i, 0)]])

    eps = [e for e in cov if stage_at(e.step) in keep]
    best, hit = -np.inf, None
    for i in range(3, len(eps)):
        m = float(np.mean([e.value for e in eps[i - 3 : i + 1]]))
        best = max(best, m)
        if hit is None and m > target:
            hit = eps[i].wall_time - start
    return hit, best, end - start


def eval_curve(log: RunLog) -> list[tuple[float, int, float]]:
    """The run's evaluation episodes as (seconds since the run started, agent-step, coverage %);
    empty for a run without them."""
    if "eval/coverage_pct" not in log.ea.Tags()["scalars"]:
        return []
    return [(e.wall_time - log.start, e.step, e.value) for e in log.ea.Scalars("eval/coverage_pct")]


def plot_run(log: RunLog, png: Path, baselines: dict[str, float] | None = None) -> None:
    """Training curves of a run (coverage, reward per drone, stage) against agent-steps, to a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ea = log.ea
    tags = ea.Tags()["scalars"]
    fig, axes = plt.subplots(3, 1, figsize=(8, 9), sharex=True)
    for ax, tag, label in ((axes[0], "train/coverage_pct", "coverage % (training episodes)"),
                           (axes[1], "train/episode_reward_per_drone", "episode reward per drone"),
                           (axes[2], "curriculum/stage", "curriculum stage")):
        if tag in tags:
            ev = ea.Scalars(tag)
            ax.plot([e.step for e in ev], [e.value for e in ev], ".-" if "stage" not in tag else "-", ms=3, lw=0.8)
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    if "eval/coverage_pct" in tags:
        ev = ea.Scalars("eval/coverage_pct")
        axes[0].plot([e.step for e in ev], [e.value for e in ev], "o", label="eval (deterministic)")
    for name, v in (baselines or {}).items():
        axes[0].axhline(v, ls="--", lw=0.8, color="gray")
        axes[0].text(0, v, f" {name} on normal", va="bottom", fontsize=8, color="gray")
    axes[0].legend(loc="lower right", fontsize=8)
    axes[2].set_xlabel("agent-steps")
    fig.suptitle(log.name)
    fig.tight_layout()
    png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png, dpi=110)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--algos", default="mappo,maddpg,qmix")
    ap.add_argument("--drones", default="20,50")
    ap.add_argument("--steps", type=int, default=40_000, help="agent-steps per throughput measurement")
    ap.add_argument("--envs", default="", help="env copies, comma-separated (default: each trainer's own); "
                    "the batched twin steps each worker's copies as one batch")
    ap.add_argument("--run", type=Path, default=None, help="a training run folder for time-to-baseline")
    ap.add_argument("--baselines", default="rule,central,idleness")
    ap.add_argument("--seeds", default="0")
    ap.add_argument("--inline", action="store_true", help="also measure with the env copies inline (one batch in "
                    "this process) beside worker processes (one batch per core)")
    ap.add_argument("--skip-throughput", action="store_true")
    ap.add_argument("--plot", type=Path, default=None, help="with --run: write its training curves to this PNG")
    args = ap.parse_args()
    if not args.skip_throughput:
        print("| algo | N | env copies | where | agent-steps/s |")
        print("| --- | ---: | ---: | --- | ---: |")
        envs = [int(x) for x in args.envs.split(",")] if args.envs else [None]
        modes = (True, False) if args.inline else (True,)
        for algo in args.algos.split(","):
            for n in (int(x) for x in args.drones.split(",")):
                for e in envs:
                    for sub in modes:
                        rate = throughput(algo, n, args.steps, envs=e, subprocess=sub)
                        where = "workers" if sub else "inline"
                        print(f"| {algo} | {n} | {e or 'default'} | {where} | {rate:,.0f} |", flush=True)
    if args.run is not None:
        report_run(args.run, args.baselines.split(","), [int(s) for s in args.seeds.split(",")], args.plot)


def report_run(run: Path, names: list[str], seeds: list[int], plot: Path | None) -> None:
    """Print a run's time to the best baseline's coverage, from its training and its evaluation episodes."""
    log = read_run(run)
    overrides, eval_seed = run_settings(log)
    sets = " ".join(f"{k}={v}" for k, v in overrides.items()) or "none"
    base = baseline_coverage(names, seeds, overrides)
    for k, v in base.items():
        print(f"baseline {k}: coverage {v:.1f} % on normal (seeds {seeds}; the run's settings: {sets})")
    if plot:
        plot_run(log, plot, base)
    best = max(base, key=base.get)
    hit, got, wall = time_to_target(log, base[best])
    if not np.isfinite(got):
        print(f"{run}: fewer than 4 training episodes on a 'normal' or 'wind' stage (a curriculum "
              f"run spends its time in its last stage); no time-to-baseline from its curves")
    elif hit is None:
        print(f"{run}: best 4-episode mean training coverage on normal {got:.1f} %; "
              f"never exceeded {best}'s {base[best]:.1f} % in {wall / 60:.1f} min of training")
    else:
        print(f"{run}: training episodes exceeded {best}'s {base[best]:.1f} % after {hit / 60:.1f} min "
              f"(best 4-episode mean {got:.1f} %)")
    evals = eval_curve(log)
    if not evals:
        return
    bar = baseline_coverage([best], [eval_seed], overrides)[best]
    print(f"deterministic evaluation episodes (seed {eval_seed}; {best} on that seed: {bar:.1f} %):")
    print("| min | agent-steps | coverage % | above |")
    print("| ---: | ---: | ---: | --- |")
    for t, step, cov in evals:
        print(f"| {t / 60:.1f} | {step:,} | {cov:.1f} | {'yes' if cov > bar else 'no'} |")
    first = next((e for e in evals if e[2] > bar), None)
    print(f"{run}: " + (f"an evaluation episode first exceeded {best}'s {bar:.1f} % after {first[0] / 60:.1f} min"
                        if first else f"no evaluation episode exceeded {best}'s {bar:.1f} %"))

if __name__ == "__main__":
    main()
