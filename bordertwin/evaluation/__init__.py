"""The evaluation harness behind ``bordertwin eval``.

    from bordertwin.evaluation import EvalSpec, run_grid, write_outputs
    spec = EvalSpec(policies=["rule", "idleness"], scenarios=["normal"], seeds=[0, 1], drones=[20])
    records = run_grid(spec, "runs/eval", jobs=2)
    write_outputs("runs/eval", records, command="...", total_planned=len(spec.episodes()))

``grid`` defines the grid and flies one episode, ``harness`` runs the grid in
parallel (process pool or Ray) and keeps finished episodes across interruptions,
``report`` writes ``report.md`` and the plots.
"""

from pathlib import Path

from bordertwin.evaluation.grid import EpisodeKey, EvalSpec, groups_of, run_one
from bordertwin.evaluation.harness import (
    WorkerLost,
    load_done,
    load_errors,
    run_grid,
    write_results,
)
from bordertwin.evaluation.report import write_plots, write_report


def write_outputs(out_dir, records: list[dict], command: str, total_planned: int,
                  failed: list[dict] | None = None) -> None:
    """results.csv, results.json, report.md and plots/ for the finished ``records``."""
    write_results(out_dir, records)
    if records:
        write_plots(out_dir, records)
    write_report(Path(out_dir) / "report.md", records, command, total_planned, failed or [])


__all__ = ["EpisodeKey", "EvalSpec", "WorkerLost", "groups_of", "load_done", "load_errors", "run_grid", "run_one",
           "write_outputs", "write_plots", "write_report", "write_results"]
