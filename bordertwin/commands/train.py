"""``bordertwin train``: train MAPPO, MADDPG or QMIX on a scenario or the curriculum.

    bordertwin train --algo mappo --scenario curriculum --steps 4000000 --seed 0 --out runs/mappo
    bordertwin train --algo mappo --out runs/mappo --steps 6000000 --resume   # continue that run
    tensorboard --logdir runs/mappo/tb

Steps are agent-steps (one drone acting once). The run folder gets TensorBoard
logs (``tb/<algo>_<scenario>_s<seed>``), ``checkpoints/last.pt`` every
``--checkpoint-every`` steps, recorded evaluation episodes under ``eval/`` every
``--eval-every`` steps, and the final ``policy.pt`` (usable as
``--policy runs/NAME/policy.pt``). ``--resume`` reloads ``checkpoints/last.pt``
(weights, optimizer, normalizer, RNG, step counter, curriculum stage) and
continues the same run up to ``--steps``; episodes in flight at the checkpoint
are restarted. ``--set KEY=VALUE`` applies dotted scenario overrides to every
stage (e.g. ``--set reward.w_redundant=0.1``). ``--algo bc`` distils a baseline
into the MAPPO actor by behaviour cloning with DAgger (``agents/bc.py``;
``--hp teacher=idleness``), a warm start for ``--algo mappo --hp init_actor=...``.
"""

from __future__ import annotations

import dataclasses
import importlib
from pathlib import Path

from bordertwin.cli import CliError, key_values

ALGOS = {
    "mappo": ("agents.mappo", "MAPPOConfig"),
    "maddpg": ("agents.maddpg", "MADDPGConfig"),
    "qmix": ("agents.qmix", "QMIXConfig"),
    "bc": ("agents.bc", "BCConfig"),
}


def register(sub) -> None:
    p = sub.add_parser("train", help="train a MARL policy (MAPPO, MADDPG, QMIX; bc: imitate a baseline)",
                       description="Train a MARL policy with TensorBoard logs, checkpoints, recorded evaluations and a final policy.pt.")
    p.add_argument("--algo", choices=list(ALGOS), default="mappo")
    p.add_argument("--scenario", default="curriculum", help="built-in name, .toml path, or 'curriculum' (default)")
    p.add_argument("--steps", type=int, default=None, help="agent-steps to train for (default: the algorithm's)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=None, help="run folder (default: runs/<algo>-<scenario>-s<seed>)")
    p.add_argument("--resume", action="store_true", help="continue from OUT/checkpoints/last.pt")
    p.add_argument("--drones", type=int, default=None, help="override every stage's swarm size")
    p.add_argument("--episode-steps", type=int, default=None, help="override every stage's episode length")
    p.add_argument("--envs", type=int, default=None, help="env copies in subprocesses (default 2)")
    p.add_argument("--inline", action="store_true", help="run env copies in this process (no subprocesses)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="dotted scenario override for every stage (repeatable)")
    p.add_argument("--hp", action="append", default=[], metavar="NAME=VALUE",
                   help="hyperparameter of the algorithm's config dataclass (repeatable), e.g. lr=5e-4")
    p.add_argument("--stage-budget", type=int, default=None, help="curriculum: agent-steps before a stage is promoted anyway")
    p.add_argument("--eval-every", type=int, default=None, help="agent-steps between recorded evaluation episodes (0: none)")
    p.add_argument("--checkpoint-every", type=int, default=None, help="agent-steps between checkpoints")
    p.add_argument("--no-record", action="store_true", help="do not record the evaluation episodes")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def build_config(args):
    module, cls_name = ALGOS[args.algo]
    try:
        mod = importlib.import_module(module)
    except ImportError as e:
        raise CliError(f"algorithm {args.algo} is not available in this build: {e}") from None
    cls = getattr(mod, cls_name)
    names = {f.name for f in dataclasses.fields(cls)}
    values = {"scenario": args.scenario, "seed": args.seed, "n_drones": args.drones,
              "episode_steps": args.episode_steps, "overrides": key_values(args.set, "--set")}
    for key, val in (("total_steps", args.steps), ("n_envs", args.envs), ("stage_budget", args.stage_budget),
                     ("eval_every", args.eval_every), ("checkpoint_every", args.checkpoint_every)):
        if val is not None:
            values[key] = val
    if args.inline:
        values["subprocess"] = False
    for k, v in key_values(args.hp, "--hp").items():
        if k not in names:
            raise CliError(f"--hp {k}: not a {cls_name} field (one of: {', '.join(sorted(names))})")
        values[k] = v
    values = {k: v for k, v in values.items() if k in names}
    return mod, cls(**values)


def resume_config(mod, cfg, last: Path, steps: int | None):
    """The config the run was started with (from its checkpoint), with a new --steps if given."""
    from agents import checkpoint

    data = checkpoint.load(last)
    names = {f.name for f in dataclasses.fields(type(cfg))}
    saved = {k: v for k, v in data["config"].items() if k in names}
    if steps is not None:
        saved["total_steps"] = steps
    return type(cfg)(**saved)


def eval_recorder(policy_name: str):
    """Recorders for training evaluation episodes, when ``bordertwin.recording`` is available."""
    try:
        from bordertwin.recording import attach_recorders, close_recorders
    except ImportError:
        return None

    def attach(env, folder, name):
        recs = attach_recorders(env, folder, name, policy_name=policy_name, images=False, force=True)
        return lambda: close_recorders(env, recs)

    return attach


def run(args) -> int:
    mod, cfg = build_config(args)
    out = Path(args.out or f"runs/{args.algo}-{Path(args.scenario).stem}-s{args.seed}")
    last = out / "checkpoints" / "last.pt"
    if args.resume and not last.is_file():
        raise CliError(f"--resume: {last} does not exist")
    if not args.resume and last.is_file():
        raise CliError(f"{out} already holds a run (use --resume to continue it, or another --out)")
    if args.resume:
        cfg = resume_config(mod, cfg, last, args.steps)
    rec = None if args.no_record else eval_recorder(args.algo)
    path = mod.train(cfg, out, resume=args.resume, progress=not args.no_progress, eval_recorder=rec)
    print(f"policy: {path}")
    print(f"logs:   tensorboard --logdir {out / 'tb'}")
    print(f"use:    bordertwin simulate --policy {path}   |   bordertwin eval --policies rule,{path}")
    return 0
