"""``bordertwin simulate``: fly one episode of a policy, record it, and print its metrics.

The episode is recorded by default to ``runs/simulate-NNN/<scenario>-<policy>-seed<S>.mcap``
(``--out DIR`` to choose the folder, ``--rrd`` for a Rerun file beside it, ``--rerun
spawn|connect`` to watch live, ``--no-record`` for none). Existing files are not
overwritten without ``--force``.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

from agents.episode import run_episode
from agents.experiment import SEED_MAX
from agents.registry import make_policy, policy_names
from bordertwin.cli import CliError, add_set_option, new_run_dir, seed_arg
from bordertwin.keyvalues import parse_key_values
from bordertwin.outputs import inside, output_dir, to_json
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
    add_seed_option(p)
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


def add_seed_option(p) -> None:
    p.add_argument("--seed", type=seed_arg, default=0, metavar="N", help=f"episode seed, 0 .. {SEED_MAX} (default 0)")


def recording_paths(out: Path, name: str, suffixes: tuple[str, ...]) -> list[Path]:
    """``out/name.suffix`` for each suffix, refused (OutputError) where the name would leave ``out``."""
    return [inside(out, f"{name}{s}") for s in suffixes]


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
    seed = args.seed
    env = build_env(args)
    policy = make_policy(args.policy, env)
    if args.no_record and (args.rrd or args.rerun):
        raise CliError("--no-record cannot be combined with --rrd or --rerun")
    recorders, paths = [], []
    if not args.no_record:
        out = output_dir(args.out) if args.out is not None else new_run_dir("simulate")
        name = f"{env.scenario.name}-{Path(args.policy).stem}-seed{seed}"
        paths = recording_paths(out, name, (".mcap", ".rrd") if args.rrd else (".mcap",))
        recorders = attach_recorders(env, out, name, rrd=args.rrd, rerun=args.rerun, images=not args.no_images,
                                     policy_name=args.policy, checkpoint_hash=checkpoint_hash(args.policy),
                                     force=args.force)
    try:
        metrics = run_episode(env, policy, seed=seed)
    finally:
        close_recorders(env, recorders)
    if args.json:
        print(to_json({"scenario": env.scenario.name, "policy": args.policy, "seed": seed,
                       "n_drones": env.world.n, "metrics": metrics, "recording": [str(p) for p in paths]}))
    else:
        print_table(f"{args.policy} on {env.scenario.name}, {env.world.n} drones, seed {seed}", metrics)
        for p in paths:
            print(f"recorded {p}")
    return 0
