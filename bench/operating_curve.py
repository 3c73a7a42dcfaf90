"""The alerting operating curve: detection against false alarms per hour, over detector threshold and
confirmation settings, from the episodes of a ``bordertwin eval`` sweep.

    bordertwin eval --policies idleness --scenarios normal,adversarial --seeds 2 --steps 600 \\
        --sweep sensor.threshold=0.3,0.5,0.7 --out runs/op-threshold
    bordertwin eval ... --sweep tracking.confirm_m=2,4 --out runs/op-confirm
    .venv/bin/python bench/operating_curve.py runs/op-threshold runs/op-confirm --plot docs/operating_curve.png

Reads ``episodes.jsonl`` of each eval folder (it writes nothing there), averages each (scenario, setting)
over its seeds and prints one markdown table per scenario: detection (the paper's strict metric and the
censoring-aware one, docs/metrics.md), false alarms per hour, alert precision, time to confirm and
coverage. With ``--plot`` it draws detection against false alarms per hour, one panel per scenario, one
line per swept key (a setting 'a=1;b=2' is on the line 'a=1; b', labelled by b's value).
"""

from __future__ import annotations

import argparse
import json
import math
from collections import defaultdict
from pathlib import Path

COLUMNS = (("detection_accuracy_pct", "detection %"), ("detection_censored_pct", "censoring-aware %"),
           ("false_alarms_per_h", "false alarms /h"), ("alert_precision_pct", "alert precision %"),
           ("time_to_confirm_s", "time to confirm s"), ("coverage_pct", "coverage %"))


def load(folders: list[Path]) -> dict[tuple[str, str], list[dict]]:
    """Episode records of eval folders by (scenario name, sweep setting)."""
    groups: dict[tuple[str, str], list[dict]] = defaultdict(list)
    for folder in folders:
        path = folder / "episodes.jsonl"
        if not path.is_file():
            raise SystemExit(f"{path}: no episodes (run the bordertwin eval sweep first)")
        for line in path.read_text().splitlines():
            if line.strip():
                rec = json.loads(line)
                groups[(rec.get("scenario_name", rec["scenario"]), rec["sweep"])].append(rec)
    return groups


def mean(recs: list[dict], key: str) -> float:
    vals = [r[key] for r in recs if isinstance(r.get(key), int | float) and math.isfinite(r[key])]
    return sum(vals) / len(vals) if vals else math.nan


def table(groups: dict[tuple[str, str], list[dict]]) -> str:
    lines = []
    for scenario in sorted({s for s, _ in groups}):
        lines += [f"\n{scenario}\n", "| setting | seeds | " + " | ".join(c for _, c in COLUMNS) + " |",
                  "| --- | ---: |" + " ---: |" * len(COLUMNS)]
        for (s, setting), recs in sorted(groups.items()):
            if s == scenario:
                cells = " | ".join(f"{mean(recs, k):.1f}" for k, _ in COLUMNS)
                lines.append(f"| {setting or 'defaults'} | {len(recs)} | {cells} |")
    return "\n".join(lines)


def _split(setting: str) -> tuple[str, str]:
    """(line, label) of a setting: 'a=1;b=2' is on line 'a=1; b' with label '2'."""
    *others, last = (setting or "defaults=").split(";")
    key, _, value = last.partition("=")
    return "; ".join([*others, key]), value or "defaults"


def plot(groups: dict[tuple[str, str], list[dict]], path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    scenarios = sorted({s for s, _ in groups})
    fig, axes = plt.subplots(1, len(scenarios), figsize=(5 * len(scenarios), 4), squeeze=False)
    for ax, scenario in zip(axes[0], scenarios, strict=True):
        lines: dict[str, list[tuple[float, float, str]]] = defaultdict(list)
        for (s, setting), recs in sorted(groups.items()):
            if s == scenario:
                line, label = _split(setting)
                lines[line].append((mean(recs, "false_alarms_per_h"), mean(recs, "detection_accuracy_pct"), label))
        for line, pts in sorted(lines.items()):
            pts.sort()
            ax.plot([p[0] for p in pts], [p[1] for p in pts], "o-", label=line)
            for fa, det, label in pts:
                ax.annotate(label, (fa, det), fontsize=7, xytext=(3, 3), textcoords="offset points")
        ax.set_xlabel("false alarms per hour")
        ax.set_ylabel("detection (strict) %")
        ax.set_title(scenario)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("folders", type=Path, nargs="+", help="bordertwin eval --out folders, each with a --sweep")
    ap.add_argument("--plot", default="", help="write the curve as a PNG here")
    args = ap.parse_args()
    groups = load(args.folders)
    if args.plot and any(Path(args.plot).resolve().is_relative_to(f.resolve()) for f in args.folders):
        raise SystemExit(f"--plot {args.plot}: inside an eval folder, which is an input")
    print(table(groups))
    if args.plot:
        plot(groups, args.plot)
        print(f"\nwrote {args.plot}")


if __name__ == "__main__":
    main()
