"""Run an :class:`~bordertwin.evaluation.grid.EvalSpec` in parallel, durably.

An episode that raises is written to ``OUT/errors.jsonl`` and the rest go on; it
is not in the results, the report lists it, and ``--resume`` retries it. Each
finished episode is appended to ``OUT/episodes.jsonl`` (flushed and synced)
the moment it comes back, so an interrupted eval (Ctrl-C, a killed worker, a lost
Ray node) keeps every finished episode and ``resume=True`` skips them (a last line torn by a
writer killed mid-line is cut off and its episode run again; a damaged line before it is an
error naming the file and the line). Records are strict JSON (NaN and infinities: null). At the end,
or on interruption, ``results.csv``, ``results.json``, ``report.md`` and the plots
are (re)written from everything finished so far, each through a temporary file and
an atomic rename.

Backends: ``process`` (default) is a local process pool of ``jobs`` workers (inline
when jobs = 1); ``ray`` sends each episode as a Ray task, to the cluster at ``--ray-address``
(or ``RAY_ADDRESS``; one that does not answer is an error at once) or a local Ray instance
with ``jobs`` CPUs otherwise (``agents.ray_cluster.start_ray``; Ray is the optional ``ray``
extra: ``pip install -e '.[ray]'``).
"""

from __future__ import annotations

import csv
import io
import json
import math
import multiprocessing
import os
import sys
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path

from tqdm import tqdm

from agents.ray_cluster import start_ray
from bordertwin.evaluation.grid import EpisodeKey, EvalSpec, groups_of, run_group_safe
from bordertwin.outputs import to_json

EPISODES_FILE = "episodes.jsonl"
ERRORS_FILE = "errors.jsonl"
KEY_FIELDS = ("policy", "scenario", "n_drones", "seed", "sweep", "steps")
SERIES_FIELDS = ("coverage_curve_pct",)


class WorkerLost(RuntimeError):
    """A worker process died; finished episodes are kept."""


def record_id(rec: dict) -> str:
    return EpisodeKey(**{k: rec[k] for k in KEY_FIELDS}).id


class ResultsDamaged(RuntimeError):
    """``episodes.jsonl`` has a damaged line before its last one: not something a resume may guess around."""


def load_errors(out_dir: str | Path) -> list[dict]:
    """Episodes of the last run that raised (key fields plus ``error``); a torn line is skipped."""
    path = Path(out_dir) / ERRORS_FILE
    if not path.exists():
        return []
    out = []
    for line in path.read_text().splitlines():
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return out


def _parse_record(line: bytes) -> dict | None:
    try:
        rec = json.loads(line)
        record_id(rec)
    except (ValueError, TypeError, KeyError):  # JSONDecodeError and UnicodeDecodeError are ValueErrors
        return None
    return rec


def load_done(out_dir: Path, repair: bool = False) -> dict[str, dict]:
    """Finished episode records in ``out_dir`` by id. A torn last line (the writer was killed mid-line: no
    newline, or not a record) is ignored, or with ``repair`` cut off the file (so that appending starts on a
    line of its own) with a note on stderr: its episode is run again. A damaged line before the last one
    raises :class:`ResultsDamaged` naming the file and the line."""
    path = Path(out_dir) / EPISODES_FILE
    done: dict[str, dict] = {}
    if not path.is_file():
        return done
    data = path.read_bytes()
    lines = data.split(b"\n")
    complete, tail = lines[:-1], lines[-1]  # tail: what follows the last newline (b"" when the file ends well)
    good_end = 0
    for i, line in enumerate(complete, 1):
        rec = _parse_record(line) if line.strip() else {}
        if rec is None:
            if i < len(complete) or tail.strip():
                raise ResultsDamaged(f"{path}: line {i} is not an episode record (the file is damaged); "
                                     f"move it away and rerun, or repair that line")
            break
        if rec:
            done[record_id(rec)] = rec
        good_end += len(line) + 1
    if good_end < len(data) and repair:
        with path.open("r+b") as f:
            f.truncate(good_end)
            os.fsync(f.fileno())
        print(f"{path}: dropped a torn last line ({len(data) - good_end} bytes, an episode cut off mid-write); "
              "that episode is run again", file=sys.stderr)
    return done


def _append(path: Path, rec: dict) -> None:
    with path.open("a") as f:
        f.write(to_json(rec, indent=None) + "\n")
        f.flush()
        os.fsync(f.fileno())


def atomic_write(path: Path, data: str | bytes) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(data.encode() if isinstance(data, str) else data)
    os.replace(tmp, path)


def _pool_run(todo, jobs, record_dir, on_done):
    """Run ``todo`` on a pool of ``jobs`` worker processes. Interrupted (Ctrl-C, the eval
    command's SIGTERM, an error), the workers are killed, not left to fly on orphaned."""
    ctx = multiprocessing.get_context("spawn")
    pool = ProcessPoolExecutor(max_workers=jobs, mp_context=ctx)
    finished_all = False
    try:
        pending = {pool.submit(run_group_safe, g, record_dir): g for g in todo}
        while pending:
            finished, _ = wait(pending, return_when=FIRST_COMPLETED)
            for fut in finished:
                pending.pop(fut)
                for rec in fut.result():
                    on_done(rec)
        finished_all = True
    except BrokenProcessPool as e:
        raise WorkerLost(str(e) or "a worker process died") from None
    finally:
        if not finished_all:
            for proc in list((pool._processes or {}).values()):  # no public kill before Python 3.14
                proc.terminate()
        pool.shutdown(wait=finished_all, cancel_futures=True)


def _ray_run(todo, jobs, record_dir, on_done, address):
    started = start_ray(address, jobs)  # RayUnavailable (a RuntimeError) when Ray is missing or does not answer
    import ray

    pending: dict = {}
    try:
        task = ray.remote(num_cpus=1, max_retries=0)(run_group_safe)
        pending = {task.remote(g, record_dir): g for g in todo}
        while pending:
            finished, _ = ray.wait(list(pending), num_returns=1)
            for ref in finished:
                pending.pop(ref)
                try:
                    recs = ray.get(ref)
                except ray.exceptions.WorkerCrashedError as e:
                    raise WorkerLost(str(e)) from None
                for rec in recs:
                    on_done(rec)
    finally:
        for ref in pending:
            ray.cancel(ref, force=True)
        if started:
            ray.shutdown()


def run_grid(spec: EvalSpec, out_dir: str | Path, *, jobs: int = 1, backend: str = "process",
             ray_address: str | None = None, resume: bool = False, progress: bool = True,
             worlds: int = 1) -> list[dict]:
    """Run every episode of ``spec`` not already in ``out_dir``; return all records in grid order.
    Up to ``worlds`` episodes of one env key fly together on one batch of worlds (same results)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    done = load_done(out, repair=True) if resume else {}
    if not resume:
        (out / EPISODES_FILE).unlink(missing_ok=True)
    keys = spec.episodes()
    todo_keys = [k for k in keys if k.id not in done]
    # never fewer groups than workers while there are episodes for them
    todo = groups_of(todo_keys, max(1, min(worlds, math.ceil(len(todo_keys) / max(jobs, 1)))))
    bar = tqdm(total=len(keys), initial=len(keys) - sum(map(len, todo)), desc="eval", unit="ep",
               disable=not progress, file=sys.stderr)
    path, err_path = out / EPISODES_FILE, out / ERRORS_FILE
    err_path.unlink(missing_ok=True)

    def on_done(rec: dict) -> None:
        if "error" in rec:
            _append(err_path, rec)
        else:
            _append(path, rec)
            done[record_id(rec)] = rec
        bar.update(1)

    try:
        if todo and backend == "ray":
            _ray_run(todo, jobs, spec.record_dir, on_done, ray_address)
        elif todo and jobs <= 1:
            for g in todo:
                for rec in run_group_safe(g, spec.record_dir):
                    on_done(rec)
        elif todo:
            _pool_run(todo, jobs, spec.record_dir, on_done)
    finally:
        bar.close()
    return [done[k.id] for k in keys if k.id in done]


def records_csv(records: list[dict]) -> str:
    cols: list[str] = []
    for rec in records:
        for k in rec:
            if k not in cols and k not in SERIES_FIELDS:
                cols.append(k)
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=cols, extrasaction="ignore", lineterminator="\n")
    w.writeheader()
    for rec in records:
        w.writerow({k: ("" if rec.get(k) is None else rec.get(k)) for k in cols})
    return buf.getvalue()


def write_results(out_dir: str | Path, records: list[dict]) -> None:
    out = Path(out_dir)
    atomic_write(out / "results.csv", records_csv(records))
    atomic_write(out / "results.json", to_json(records, indent=1))
