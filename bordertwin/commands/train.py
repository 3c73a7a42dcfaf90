"""``bordertwin train``: train MAPPO, MADDPG or QMIX (or clone a baseline, ``bc``).

    bordertwin train --algo mappo --scenario curriculum --steps 4000000 --seed 0 --out runs/mappo
    bordertwin train --algo mappo --out runs/mappo --steps 6000000 --resume   # continue that run
    bordertwin train --algo qmix --help                                       # every field of QMIX
    tensorboard --logdir runs/mappo/tb

The options are generated (tyro) from the dataclasses: the run options below, the
shared experiment config (``agents.experiment.ExperimentConfig``: scenario, steps,
seed, env copies, evaluation and checkpoint cadence) and the algorithm's own config
(``MAPPOConfig``, ``MADDPGConfig``, ``QMIXConfig``, ``BCConfig``), so ``--help`` lists
every field with its type, default and doc, and a bad value exits 2 naming it.
Steps are agent-steps (one drone acting once). ``--set KEY=VALUE`` applies dotted
scenario overrides to every stage (e.g. ``--set reward.w_redundant=0.1``).
``--scenario DIR`` trains over the scenario files of a folder (domain randomization, e.g.
``bordertwin scenario generate --out DIR``; ``--drones N`` gives them one swarm size):
each env copy flies a drawn file, drawn anew every ``--domain-episodes`` episodes.

``--resume`` reloads ``OUT/checkpoints/last.pt`` (weights, optimizer, normalizer, RNG,
step counter, curriculum stage) and continues the run with the settings it was started
with; options given with it may only change ``agents.experiment.RESUMABLE_CHANGES``
(e.g. a larger ``--steps``): any other differing setting is refused, by name. Episodes
in flight at the checkpoint are restarted. ``--algo bc`` distils a baseline into the
MAPPO actor (``agents/bc.py``; ``--teacher idleness``), a warm start for ``--algo mappo
--init-actor PATH``.

``--backend ray --workers N`` steps the env copies in N Ray actors (``agents.ray_vec``; the
learner stays in this process; the data is the same as local): a local Ray instance, or the
cluster at ``--ray-address`` / ``RAY_ADDRESS``, which must answer at once or the run stops
before it writes anything.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import io
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal

import tyro

from agents import bc, checkpoint, maddpg, mappo, qmix
from agents.experiment import ConfigError, ExperimentConfig, split_config
from agents.ray_cluster import RayUnavailable
from agents.scaffold import train
from bordertwin.cli import CliError, seed_arg
from bordertwin.keyvalues import parse_key_values
from bordertwin.outputs import output_dir

ALGOS = {"mappo": mappo, "maddpg": maddpg, "qmix": qmix, "bc": bc}


@dataclass(frozen=True)
class RunOptions:
    algo: Literal["mappo", "maddpg", "qmix", "bc"] = "mappo"
    """the algorithm (its options are listed under its config; see --algo NAME --help)"""
    out: str = ""
    """run folder (default: runs/<algo>-<scenario>-s<seed>)"""
    resume: bool = False
    """continue the run in --out from its checkpoints/last.pt"""
    set: Annotated[tuple[str, ...], tyro.conf.UseAppendAction] = ()
    """dotted scenario override for every stage, KEY=VALUE"""
    record: bool = True
    """record the evaluation episodes (MCAP under OUT/eval)"""
    progress: bool = True
    """show a progress bar"""


def register(sub) -> None:
    p = sub.add_parser("train", add_help=False, prefix_chars="\0",
                       help="train a MARL policy (MAPPO, MADDPG, QMIX; bc: imitate a baseline)",
                       description="Train a MARL policy; see bordertwin train --help.")
    p.add_argument("argv", nargs="*")
    p.set_defaults(func=run)


def _pre_parse(argv: list[str]) -> argparse.Namespace:
    pre = argparse.ArgumentParser(add_help=False, exit_on_error=False)
    pre.add_argument("--algo", choices=list(ALGOS), default="mappo")
    pre.add_argument("--out", default="")
    pre.add_argument("--resume", action="store_true")
    pre.add_argument("--scenario", default=None)
    pre.add_argument("--seed", type=seed_arg, default=None)
    try:
        return pre.parse_known_args(argv)[0]
    except argparse.ArgumentError as e:
        raise CliError(str(e)) from None


def _tyro_message(text: str) -> str:
    """The first message of a tyro error box, on one line."""
    lines = [ln.strip().strip("│╭╮╰╯|").strip() for ln in text.splitlines()]
    body = [ln for ln in lines[1:] if ln]
    out = []
    for ln in body:
        if set(ln) <= set("─-"):
            if out:
                break
            continue
        out.append(ln)
    return " ".join(out) or "invalid arguments (see bordertwin train --help)"


def parse_args(argv: list[str]) -> tuple[RunOptions, ExperimentConfig, object]:
    """The run options and both configs; on --resume the saved run's settings are the defaults."""
    pre = _pre_parse(argv)
    mod = ALGOS[pre.algo]
    cfg_cls = mod.Learner.Config
    exp0, cfg0 = mod.EXPERIMENT, cfg_cls()
    if pre.resume:
        out = run_folder(pre.out, pre.algo, pre.scenario or exp0.scenario, exp0.seed if pre.seed is None else pre.seed)
        last = out / "checkpoints" / "last.pt"
        if not last.is_file():
            raise CliError(f"--resume: {last} does not exist")
        try:
            exp0, cfg0 = split_config(checkpoint.load(last)["config"], cfg_cls)
        except (ConfigError, TypeError) as e:
            raise CliError(f"--resume: {last}: its saved settings do not load ({e})") from None
    args_cls = dataclasses.make_dataclass("TrainArgs", [("run", RunOptions), ("experiment", ExperimentConfig),
                                                        ("algorithm", cfg_cls)], frozen=True)
    default = args_cls(RunOptions(algo=pre.algo), exp0, cfg0)
    if any(a in ("-h", "--help") for a in argv):
        tyro.cli(args_cls, args=argv, default=default, prog="bordertwin train", config=(tyro.conf.OmitArgPrefixes,))
    buf = io.StringIO()
    try:
        with contextlib.redirect_stderr(buf), contextlib.redirect_stdout(buf):
            got = tyro.cli(args_cls, args=argv, default=default, prog="bordertwin train",
                           config=(tyro.conf.OmitArgPrefixes,))
    except SystemExit as e:
        if e.code:
            raise CliError(_tyro_message(buf.getvalue())) from None
        raise
    except ConfigError as e:
        raise CliError(str(e)) from None
    exp = got.experiment
    if got.run.set:
        exp = dataclasses.replace(exp, overrides={**exp.overrides, **parse_key_values(got.run.set, "--set")})
    return got.run, exp, got.algorithm


def run_folder(out: str, algo: str, scenario: str, seed: int) -> Path:
    return Path(out or f"runs/{algo}-{Path(scenario).stem}-s{seed}")


def eval_recorder(policy_name: str):
    """``attach(env, folder, name)``: records a training evaluation episode, returns the function that finishes it."""
    from recorders import attach_recorders, close_recorders

    def attach(env, folder, name):
        recs = attach_recorders(env, folder, name, policy_name=policy_name, images=False, force=True)
        return lambda: close_recorders(env, recs)

    return attach


def run(args) -> int:
    opts, exp, cfg = parse_args(list(args.argv))
    out = run_folder(opts.out, opts.algo, exp.scenario, exp.seed)
    last = out / "checkpoints" / "last.pt"
    if not opts.resume and last.is_file():
        raise CliError(f"{out} already holds a run (use --resume to continue it, or another --out)")
    if opts.algo == "bc" and exp.backend == "ray":
        raise CliError("--algo bc runs its episodes in a local process pool: --backend ray is for mappo, maddpg "
                       "and qmix")
    rec = eval_recorder(opts.algo) if opts.record else None
    mod = ALGOS[opts.algo]
    try:
        path = train(mod.Learner, exp, cfg, out, resume=opts.resume, progress=opts.progress, eval_recorder=rec,
                     prepare_out=output_dir)
    except RayUnavailable as e:
        raise CliError(str(e)) from None
    print(f"policy: {path}")
    print(f"logs:   tensorboard --logdir {out / 'tb'}")
    print(f"use:    bordertwin simulate --policy {path}   |   bordertwin eval --policies rule,{path}")
    return 0
