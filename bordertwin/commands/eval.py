"""``bordertwin eval``: run policies x scenarios x swarm sizes x seeds (x sweep settings).

    bordertwin eval --policies random,rule,central,idleness \\
        --scenarios normal,intrusion_heavy,agent_loss,adversarial,storm \\
        --seeds 10 --drones 20 --jobs 2 --out runs/eval

writes ``OUT/results.csv`` and ``OUT/results.json`` (one record per episode; metric
names in ``docs/metrics.md``), ``OUT/report.md`` (Table 2 layout, mean +- 95 % CI,
paired tests) and ``OUT/plots/*.png``. ``--seeds`` is a count (seeds 0..N-1) or a
comma list (``7,19,23``; one explicit seed: ``7,``). ``--sweep KEY=V1,V2`` (repeatable,
settings combined as a cartesian product) varies a scenario key (``reward.w_coverage``,
``wind.mean_speed_mps``, any dotted key ``bordertwin scenario keys`` lists) or a
policy parameter (``policy.flight.patrol_agl_m``). Every input is checked before
anything runs or is written. Finished episodes survive Ctrl-C or a dead worker;
``--resume`` continues in the same ``--out``.
"""

from __future__ import annotations

import itertools
import os
import signal
from pathlib import Path

from agents.experiment import SEED_MAX
from agents.registry import make_policy, policy_names
from bordertwin.cli import CliError
from bordertwin.evaluation import (
    EvalSpec,
    WorkerLost,
    load_done,
    load_errors,
    run_grid,
    write_outputs,
)
from bordertwin.evaluation.grid import set_policy_params, split_overrides
from bordertwin.evaluation.harness import ResultsDamaged
from bordertwin.keyvalues import parse_value, split_key_value
from bordertwin.outputs import output_dir
from twin.config import apply_overrides, load_scenario, scenario_files
from twin.env import make_env

BASELINES = "random,rule,central,idleness"
MAX_SEED_COUNT = 100_000
SCENARIOS = "normal,intrusion_heavy,agent_loss,adversarial,storm"


def register(sub) -> None:
    p = sub.add_parser("eval", help="evaluate policies over a grid of scenarios, swarm sizes and seeds",
                       description=__doc__.split("\n\n")[0].strip("`"))
    p.add_argument("--policies", default=BASELINES,
                   help=f"comma list of {', '.join(policy_names())} or .pt checkpoints (default: {BASELINES})")
    p.add_argument("--scenarios", default=SCENARIOS,
                   help=f"comma list of built-ins, .toml paths or folders of them (default: {SCENARIOS})")
    p.add_argument("--seeds", default="10",
                   help="a count N (seeds 0..N-1) or a comma list such as 7,19,23 (default: 10)")
    p.add_argument("--drones", default="20", help="comma list of swarm sizes (default: 20)")
    p.add_argument("--steps", type=int, default=0, help="override the episode length in control steps")
    p.add_argument("--sweep", action="append", default=[], metavar="KEY=V1,V2",
                   help="sensitivity sweep over a scenario key or policy.<param>; repeatable")
    p.add_argument("--jobs", type=int, default=os.cpu_count() or 1, help="parallel workers (default: all CPUs)")
    p.add_argument("--worlds", type=int, default=4,
                   help="up to this many episodes of one scenario and setting fly together on one batch of worlds "
                        "in a worker: the same results, 10-25 %% less CPU (docs/benchmarks.md); default: 4")
    p.add_argument("--backend", choices=("process", "ray"), default="process",
                   help="process pool (default) or Ray tasks")
    p.add_argument("--ray-address", default=None, help="Ray cluster address (default: a local Ray instance)")
    p.add_argument("--out", default="runs/eval", help="output folder (default: runs/eval)")
    p.add_argument("--resume", action="store_true", help="keep finished episodes in --out and run the rest")
    p.add_argument("--record", action="store_true", help="also record every episode to OUT/recordings/*.mcap")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def _list(text: str, what: str) -> list[str]:
    items = [t.strip() for t in text.split(",") if t.strip()]
    if not items:
        raise CliError(f"--{what}: empty list")
    return items


def scenario_list(text: str) -> list[str]:
    """``--scenarios``: names and files, each folder among them replaced by its scenario files."""
    out = []
    for item in _list(text, "scenarios"):
        out += [str(f) for f in scenario_files(item)] if Path(item).is_dir() else [item]
    return out


def parse_seeds(text: str) -> list[int]:
    try:
        if "," not in text:
            n = int(text)
            if not 1 <= n <= MAX_SEED_COUNT:
                raise CliError(f"--seeds: a count must be in [1, {MAX_SEED_COUNT}], not {n}")
            return list(range(n))
        seeds = [int(s) for s in _list(text, "seeds")]
    except ValueError:
        raise CliError(f"--seeds: expected a count or a comma list of integers, not '{text}'") from None
    bad = [s for s in seeds if not 0 <= s <= SEED_MAX]
    if bad:
        raise CliError(f"--seeds: seeds must be in [0, {SEED_MAX}], not {bad[0]}")
    return seeds


def parse_sweeps(items: list[str]) -> list[list[tuple[str, object]]]:
    axes = []
    for item in items:
        key, vals = split_key_value(item, "--sweep")
        axes.append([(key, parse_value(v)) for v in _list(vals, "sweep")])
    return [list(c) for c in itertools.product(*axes)] if axes else [[]]


def validate(spec: EvalSpec) -> None:
    """Raise a one-line user error for anything that cannot run; writes nothing."""
    for sc in spec.scenarios:
        load_scenario(sc)
    if any(n < 1 for n in spec.drones):
        raise CliError("--drones: swarm sizes must be >= 1")
    env = make_env(spec.scenarios[0], n_drones=spec.drones[0])
    for name in spec.policies:
        make_policy(name, env)
    for setting in spec.sweeps:
        scen, pol = split_overrides(setting)
        for sc in spec.scenarios:
            try:
                apply_overrides(load_scenario(sc), **scen)
            except Exception as e:
                raise CliError(f"--sweep: {e}") from None
        for name in spec.policies:
            try:
                set_policy_params(make_policy(name, env), pol)
            except (ValueError, TypeError) as e:
                raise CliError(f"--sweep: {e}") from None


def canonical_command(args, spec: EvalSpec) -> str:
    parts = ["bordertwin eval", f"--policies {','.join(spec.policies)}", f"--scenarios {','.join(spec.scenarios)}",
             f"--seeds {args.seeds}", f"--drones {','.join(map(str, spec.drones))}"]
    if spec.steps:
        parts.append(f"--steps {spec.steps}")
    parts += [f"--sweep {s}" for s in args.sweep]
    parts += [f"--jobs {args.jobs}", f"--worlds {args.worlds}", f"--backend {args.backend}", f"--out {args.out}"]
    return " ".join(parts)


def _terminate(signum, frame):
    """SIGTERM ends the eval like Ctrl-C: finished episodes are kept and written."""
    raise KeyboardInterrupt


def run(args) -> int:
    try:
        drones = [int(n) for n in _list(args.drones, "drones")]
    except ValueError:
        raise CliError(f"--drones: expected a comma list of integers, not '{args.drones}'") from None
    scenarios = scenario_list(args.scenarios)
    out = Path(args.out)
    record_dir = ""
    if args.record:
        record_dir = str(out / "recordings")
    spec = EvalSpec(policies=_list(args.policies, "policies"), scenarios=scenarios, seeds=parse_seeds(args.seeds),
                    drones=drones, sweeps=parse_sweeps(args.sweep), steps=args.steps, record_dir=record_dir)
    if args.jobs < 1:
        raise CliError("--jobs must be >= 1")
    if args.worlds < 1:
        raise CliError("--worlds must be >= 1")
    validate(spec)
    try:
        if not args.resume and load_done(out):
            raise CliError(f"{out} already holds finished episodes: --resume to continue it, or another --out")
    except ResultsDamaged as e:
        raise CliError(str(e)) from None
    output_dir(out)
    command = canonical_command(args, spec)
    planned = len(spec.episodes())
    records: list[dict] = []
    previous = signal.signal(signal.SIGTERM, _terminate)
    try:
        records = run_grid(spec, out, jobs=args.jobs, backend=args.backend, ray_address=args.ray_address,
                           resume=args.resume, progress=not args.no_progress, worlds=args.worlds)
    except (KeyboardInterrupt, WorkerLost) as e:
        keys = {k.id: k for k in spec.episodes()}
        done = load_done(out)
        records = [done[i] for i in keys if i in done]
        write_outputs(out, records, command, planned, load_errors(out))
        if isinstance(e, KeyboardInterrupt):
            raise
        raise CliError(f"a worker died ({e}); {len(records)} of {planned} finished episodes kept in {out}; "
                       "rerun with --resume") from None
    except RuntimeError as e:
        raise CliError(str(e)) from None
    finally:
        signal.signal(signal.SIGTERM, previous)
    failed = load_errors(out)
    write_outputs(out, records, command, planned, failed)
    print(f"{len(records)} episodes -> {out}/results.csv, results.json, report.md, plots/")
    if failed:
        first = failed[0]
        raise CliError(f"{len(failed)} of {planned} episodes failed (first: {first['policy']} {first['scenario']} "
                       f"n={first['n_drones']} seed {first['seed']}: {first['error']}); the rest are written, "
                       f"failures are in {out}/errors.jsonl; --resume retries them")
    return 0
