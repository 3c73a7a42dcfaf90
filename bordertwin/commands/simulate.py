"""``bordertwin simulate``: fly one episode of a policy and print its metrics."""

from __future__ import annotations

import json

from agents.registry import make_policy, policy_names
from bordertwin.runner import run_episode
from twin.env import make_env


def register(sub) -> None:
    p = sub.add_parser("simulate", help="run one episode and print its metrics",
                       description="Run one episode of a policy on a scenario and print a metrics table.")
    p.add_argument("--scenario", default="normal", help="built-in name or .toml path (default: normal)")
    p.add_argument("--policy", default="random", help=f"one of {', '.join(policy_names())}, or a .pt checkpoint")
    p.add_argument("--drones", type=int, default=None, help="override the scenario's swarm size")
    p.add_argument("--steps", type=int, default=None, help="override the episode length in control steps")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", action="store_true", help="print the metrics as JSON")
    p.set_defaults(func=run)


def build_env(args):
    overrides = {}
    if args.drones is not None:
        overrides["n_drones"] = args.drones
    if args.steps is not None:
        overrides["max_steps"] = args.steps
    return make_env(args.scenario, **overrides)


def print_table(title: str, metrics: dict[str, float]) -> None:
    print(title)
    width = max(len(k) for k in metrics)
    for k, v in metrics.items():
        print(f"  {k:<{width}}  {v:12.2f}")


def run(args) -> int:
    env = build_env(args)
    policy = make_policy(args.policy, env)
    metrics = run_episode(env, policy, seed=args.seed)
    if args.json:
        print(json.dumps({"scenario": env.scenario.name, "policy": args.policy, "seed": args.seed,
                          "n_drones": env.world.n, "metrics": metrics}, indent=2, allow_nan=True))
    else:
        print_table(f"{args.policy} on {env.scenario.name}, {env.world.n} drones, seed {args.seed}", metrics)
    return 0
