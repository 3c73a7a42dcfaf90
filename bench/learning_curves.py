"""Learning curves of several training runs on one plot, and a table of where each ended.

    .venv/bin/python bench/learning_curves.py runs/mappo runs/maddpg runs/qmix \
        [--labels MAPPO,MADDPG,QMIX] [--window 16] [--plot docs/algorithms_curves.png]

Each run folder is a ``bordertwin train --out`` folder; its TensorBoard run (``tb/``) gives the
coverage of its training episodes (``train/coverage_pct``, the actions as sampled for
exploration), its episode reward per drone and its deterministic evaluation episodes
(``eval/coverage_pct``). The curves are the rolling mean over ``--window`` training episodes
against agent-steps (training over a folder of maps draws a different map for every episode, so
single episodes scatter by map). The table gives, per run, the agent-steps trained, the wall time
from the first to the last logged rate, the mean agent-steps/s and the rolling mean of the last
``--window`` training episodes.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np


def scalars(run_dir: Path) -> dict[str, list[tuple[int, float, float]]]:
    """Tag -> [(step, value, wall_time)] of the run's TensorBoard event files."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    tbs = sorted((run_dir / "tb").iterdir()) if (run_dir / "tb").is_dir() else []
    if not tbs:
        raise SystemExit(f"{run_dir}: no TensorBoard run under tb/ (not a bordertwin train --out folder?)")
    ea = EventAccumulator(str(tbs[0]), size_guidance={"scalars": 0})
    ea.Reload()
    return {t: [(e.step, e.value, e.wall_time) for e in ea.Scalars(t)] for t in ea.Tags()["scalars"]}


def rolling(values: list[float], window: int) -> np.ndarray:
    """Mean of each value with the (up to) window - 1 before it."""
    v = np.asarray(values, dtype=float)
    c = np.concatenate([[0.0], np.cumsum(v)])
    i = np.arange(1, len(v) + 1)
    lo = np.maximum(i - window, 0)
    return (c[i] - c[lo]) / (i - lo)


def summary(label: str, s: dict, window: int) -> str:
    cov = s.get("train/coverage_pct", [])
    rate = s.get("charts/agent_steps_per_s", [])
    steps = max((e[0] for e in rate), default=0)
    wall = (max(e[2] for e in rate) - min(e[2] for e in rate)) if rate else float("nan")
    mean = rolling([e[1] for e in cov], window) if cov else np.full(1, np.nan)
    last, best = float(mean[-1]), float(mean.max())
    ev = s.get("eval/coverage_pct", [])
    last_eval = f"{ev[-1][1]:.1f}" if ev else "n/a"
    return (f"| {label} | {steps:,} | {wall / 60:.1f} | {np.mean([e[1] for e in rate]) if rate else float('nan'):,.0f} "
            f"| {last:.1f} | {best:.1f} | {last_eval} |")


def plot(runs: list[tuple[str, dict]], window: int, png: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 1, figsize=(8, 7), sharex=True)
    for label, s in runs:
        for ax, tag in ((axes[0], "train/coverage_pct"), (axes[1], "train/episode_reward_per_drone")):
            ev = s.get(tag, [])
            if ev:
                line, = ax.plot([e[0] for e in ev], rolling([e[1] for e in ev], window), lw=1.2, label=label)
                if tag == "train/coverage_pct" and s.get("eval/coverage_pct"):
                    evals = s["eval/coverage_pct"]
                    ax.plot([e[0] for e in evals], [e[1] for e in evals], "o", ms=4, color=line.get_color())
    axes[0].set_ylabel(f"coverage % (training episodes,\nmean of {window}; dots: evaluation)")
    axes[1].set_ylabel(f"episode reward per drone\n(mean of {window})")
    axes[1].set_xlabel("agent-steps")
    for ax in axes:
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png, dpi=110)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", type=Path, nargs="+", help="bordertwin train --out folders")
    ap.add_argument("--labels", default="", help="comma-separated, one per run (default: the folder names)")
    ap.add_argument("--window", type=int, default=16, help="training episodes per rolling mean")
    ap.add_argument("--plot", type=Path, default=None, help="write the curves to this PNG")
    args = ap.parse_args()
    labels = args.labels.split(",") if args.labels else [r.name for r in args.runs]
    if len(labels) != len(args.runs):
        raise SystemExit(f"--labels gives {len(labels)} labels for {len(args.runs)} runs")
    if args.window < 1:
        raise SystemExit(f"--window is {args.window}, expected >= 1")
    runs = [(lab, scalars(r)) for lab, r in zip(labels, args.runs, strict=True)]
    print("| run | agent-steps | wall (min) | agent-steps/s | coverage, last window (%) | best window (%) "
          "| last evaluation (%) |")
    print("| --- | ---: | ---: | ---: | ---: | ---: | ---: |")
    for lab, s in runs:
        print(summary(lab, s, args.window))
    if args.plot:
        plot(runs, args.window, args.plot)
        print(f"wrote {args.plot}")


if __name__ == "__main__":
    main()
