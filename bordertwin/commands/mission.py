"""``bordertwin mission``: the main job. The shipped ``marl`` policy flies the default scenario,
recorded, and its metrics are printed beside the baselines' on the same seed.

    bordertwin mission                      # normal, 20 drones, 600 steps, seed 0
    bordertwin mission --steps 1200 --seed 3 --baselines rule,idleness

The learned policy's episode is recorded to ``OUT/<scenario>-marl-seed<S>.mcap`` and
``.rrd`` (``OUT`` defaults to a new ``runs/mission-NNN``); the baselines fly the same
scenario and seed unrecorded. ``--policy`` flies another policy (a name or a ``.pt``) instead.
"""

from __future__ import annotations

import math
import time
from pathlib import Path

from agents.episode import run_episode
from agents.registry import make_policy
from bordertwin.cli import add_set_option, new_run_dir
from bordertwin.commands.simulate import add_seed_option, recording_paths
from bordertwin.keyvalues import parse_key_values
from bordertwin.outputs import output_dir
from recorders import attach_recorders, close_recorders
from twin.env import make_env

COLUMNS = (
    ("coverage_pct", "coverage %", "{:.1f}"),
    ("detection_accuracy_pct", "detect %", "{:.1f}"),
    ("false_alarms_per_h", "false/h", "{:.1f}"),
    ("ttd_median_s", "TTD med s", "{:.0f}"),
    ("idleness_mean_s", "idle mean s", "{:.0f}"),
    ("energy_wh_per_drone", "Wh/drone", "{:.1f}"),
    ("drones_lost", "lost", "{:.0f}"),
)


def register(sub) -> None:
    p = sub.add_parser("mission", help="the main job: the shipped MARL policy on the default scenario, vs baselines",
                       description="Fly the shipped MARL policy on a scenario for one recorded episode and print "
                                   "its metrics next to the baselines on the same seed.")
    p.add_argument("--scenario", default="normal", help="built-in name or .toml path (default: normal)")
    p.add_argument("--policy", default="marl", help="the policy to fly and record (default: the shipped marl)")
    p.add_argument("--steps", type=int, default=600, help="episode length in control steps (default 600)")
    p.add_argument("--drones", type=int, default=None, help="override the scenario's swarm size")
    add_set_option(p)
    add_seed_option(p)
    p.add_argument("--baselines", default="random,rule,central,idleness",
                   help="comma-separated policies to compare against (default: random,rule,central,idleness)")
    p.add_argument("--out", metavar="DIR", default=None,
                   help="folder for the recording (default: a new runs/mission-NNN)")
    p.add_argument("--no-record", action="store_true", help="do not record the episode")
    p.add_argument("--force", action="store_true", help="overwrite existing recordings in --out")
    p.set_defaults(func=run)


def _env(args):
    overrides = {"max_steps": args.steps}
    if args.drones is not None:
        overrides["n_drones"] = args.drones
    return make_env(args.scenario, **{**parse_key_values(args.set, "--set"), **overrides})


def _fmt(v: float, spec: str) -> str:
    return "n/a" if v is None or (isinstance(v, float) and math.isnan(v)) else spec.format(v)


def run(args) -> int:
    env = _env(args)
    policy = make_policy(args.policy, env)
    names = [b.strip() for b in args.baselines.split(",") if b.strip() and b.strip() != args.policy]
    baselines = {name: (benv, make_policy(name, benv)) for name, benv in ((b, _env(args)) for b in names)}
    n = len(env.possible_agents)
    print(f"mission: '{args.policy}' on {env.scenario.name}, {n} drones, {args.steps} steps "
          f"({args.steps * env.scenario.episode.control_dt_s / 60:.0f} min simulated), seed {args.seed}")
    paths, recorders = [], []
    if not args.no_record:
        out = output_dir(args.out) if args.out else new_run_dir("mission")
        name = f"{env.scenario.name}-{Path(args.policy).stem}-seed{args.seed}"
        paths = recording_paths(out, name, (".mcap", ".rrd"))
        recorders = attach_recorders(env, out, name, rrd=True, policy_name=args.policy, force=args.force)
    t0 = time.perf_counter()
    try:
        rows = {args.policy: run_episode(env, policy, seed=args.seed)}
    finally:
        if recorders:
            close_recorders(env, recorders)
    print(f"  flown in {time.perf_counter() - t0:.1f} s wall")
    for name, (benv, pol) in baselines.items():
        rows[name] = run_episode(benv, pol, seed=args.seed)
    width = max(len(k) for k in rows)
    print()
    print(f"  {'policy':<{width}}  " + "  ".join(f"{h:>11}" for _, h, _ in COLUMNS))
    for name, m in rows.items():
        print(f"  {name:<{width}}  " + "  ".join(f"{_fmt(m.get(k), f):>11}" for k, _, f in COLUMNS))
    best = max((k for k in rows if k != args.policy), key=lambda k: rows[k]["coverage_pct"], default=None)
    if best is not None:
        d = rows[args.policy]["coverage_pct"] - rows[best]["coverage_pct"]
        print(f"\n  coverage: {args.policy} {rows[args.policy]['coverage_pct']:.1f} % vs best baseline "
              f"{best} {rows[best]['coverage_pct']:.1f} % ({d:+.1f} points, one episode, seed {args.seed})")
    if paths:
        print("\nrecorded:")
        for p in paths:
            print(f"  {p}")
        print(f"open:  rerun {paths[1]}")
        print(f"       Foxglove: File > Open local file > {paths[0]}")
    else:
        print("\nnot recorded (--no-record)")
    return 0
