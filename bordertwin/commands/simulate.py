"""``bordertwin simulate``: fly one episode of a policy, record it, and print its metrics.

The episode is recorded by default to ``runs/simulate-NNN/<scenario>-<policy>-seed<S>.mcap``
(``--out DIR`` to choose the folder, ``--rrd`` for a Rerun file beside it, ``--rerun
spawn|connect`` to watch live, ``--no-record`` for none). Existing files are not
overwritten without ``--force``.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

from agents.episode import run_episode
from agents.registry import make_policy, policy_names
from bordertwin.cli import CliError, add_set_option, new_run_dir
from bordertwin.keyvalues import parse_key_values
from recorders import attach_recorders, close_recorders
from twin.env import make_env


def register(sub) -> None:
    p = sub.add_parser("simulate", help="run one episode, record it and print its metrics",
                       description="Run one episode of a policy on a scenario, record it to MCAP (and "
                                   "optionally Rerun), and print a metrics table.")
    p.add_argument("--scenario", default="normal", help="built-in name or .toml path (default: normal)")
    p.add_argument("--policy", default="random", help=f"one of {', '.join(policy_names())}, or a .pt checkpoint")
    p.add_argument("--drones", type=int, default=None, help="override the scenario's swarm size")
    add_set_option(p)
    p.add_argument("--steps", type=int, default=None, help="override the episode length in control steps")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", action="store_true", help="print the metrics as JSON")
    p.add_argument("--out", metavar="DIR", default=None,
                   help="run folder for the recording (default: a new runs/simulate-NNN)")
    p.add_argument("--rrd", action="store_true", help="also write a Rerun .rrd beside the .mcap")
    p.add_argument("--rerun", choices=("spawn", "connect"), default=None,
                   help="stream live to Rerun: spawn a viewer or connect to a running one")
    p.add_argument("--no-record", action="store_true", help="do not record the episode")
    p.add_argument("--no-images", action="store_true", help="leave camera frames out of the recording")
    p.add_argument("--force", action="store_true", help="overwrite existing recordings in --out")
    p.set_defaults(func=run)


def build_env(args):
    overrides = {}
    if args.drones is not None:
        overrides["n_drones"] = args.drones
    if args.steps is not None:
        overrides["max_steps"] = args.steps
    return make_env(args.scenario, **{**parse_key_values(args.set, "--set"), **overrides})


def print_table(title: str, metrics: dict[str, float]) -> None:
    print(title)
    width = max(len(k) for k in metrics)
    for k, v in metrics.items():
        print(f"  {k:<{width}}  {v:12.2f}")


def checkpoint_hash(policy: str) -> str:
    """sha256 (first 16 hex digits) of a checkpoint file, '' for built-in policies."""
    p = Path(policy)
    return hashlib.sha256(p.read_bytes()).hexdigest()[:16] if p.is_file() else ""


def run(args) -> int:
    env = build_env(args)
    policy = make_policy(args.policy, env)
    recorders, paths = [], []
    if not args.no_record:
        if args.out is not None and Path(args.out).exists() and not Path(args.out).is_dir():
            raise CliError(f"--out {args.out}: not a folder")
        out = Path(args.out) if args.out is not None else new_run_dir("simulate")
        name = f"{env.scenario.name}-{Path(args.policy).stem}-seed{args.seed}"
        recorders = attach_recorders(env, out, name, rrd=args.rrd, rerun=args.rerun, images=not args.no_images,
                                     policy_name=args.policy, checkpoint_hash=checkpoint_hash(args.policy),
                                     force=args.force)
        paths = [str(out / f"{name}.mcap")] + ([str(out / f"{name}.rrd")] if args.rrd else [])
    elif args.rrd or args.rerun:
        raise CliError("--no-record cannot be combined with --rrd or --rerun")
    try:
        metrics = run_episode(env, policy, seed=args.seed)
    finally:
        close_recorders(env, recorders)
    if args.json:
        print(json.dumps({"scenario": env.scenario.name, "policy": args.policy, "seed": args.seed,
                          "n_drones": env.world.n, "metrics": metrics, "recording": paths}, indent=2, allow_nan=True))
    else:
        print_table(f"{args.policy} on {env.scenario.name}, {env.world.n} drones, seed {args.seed}", metrics)
        for p in paths:
            print(f"recorded {p}")
    return 0
