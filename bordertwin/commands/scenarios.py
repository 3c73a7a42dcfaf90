"""``bordertwin scenarios``, ``bordertwin scenario check FILE``, ``scenario keys`` and ``scenario generate``."""

from __future__ import annotations

import dataclasses
import typing
from pathlib import Path

import numpy as np

from bordertwin.cli import CliError, seed_arg
from bordertwin.outputs import inside, output_dir, output_file
from twin import generator
from twin.config import (
    IsCurriculumError,
    Scenario,
    ScenarioError,
    SwarmConfig,
    builtin_scenarios,
    load_curriculum,
    load_scenario,
)
from twin.env import ACTION_DIM, make_env

MAX_GENERATE = 100_000
MAX_DRONES = int(next(f for f in dataclasses.fields(SwarmConfig) if f.name == "n_drones").metadata["hi"])


def register(sub) -> None:
    p = sub.add_parser("scenarios", help="list the built-in scenarios",
                       description="List the built-in scenarios with one-line descriptions.")
    p.set_defaults(func=_list)
    s = sub.add_parser("scenario", help="work with scenario files", description="Work with scenario files.")
    ssub = s.add_subparsers(dest="scenario_command", metavar="ACTION", required=True)
    c = ssub.add_parser("check", help="validate a scenario file (exit 2 on error)",
                        description="Validate a scenario (or curriculum) TOML file: load it, build its world "
                                    "and env and take one step; exit 2 with a message naming the key on error.")
    c.add_argument("file", help="a .toml path or a built-in name")
    c.set_defaults(func=_check)
    k = ssub.add_parser("keys", help="list every scenario key with its default, range and meaning",
                        description="List every scenario key: dotted path, type, default, allowed range and meaning.")
    k.add_argument("table", nargs="?", default="", help="only keys under this table, e.g. 'wind' or 'drone'")
    k.set_defaults(func=_keys)
    _register_generate(ssub)


def _register_generate(ssub) -> None:
    g = ssub.add_parser("generate", help="write random valid scenario files (gen-SEED-I.toml)",
                        description="Write N random scenario files gen-SEED-0.toml .. gen-SEED-(N-1).toml to DIR, "
                                    "drawn from the distribution documented in twin/generator.py (border shape, "
                                    "size, hot-spots, bases, no-fly zones, obstacles, land cover, wind, weather, "
                                    "intruders, decoys, jamming, failures, swarm size). Scenario I of a seed is "
                                    "the same whatever N; every file passes 'bordertwin scenario check'. Existing "
                                    "files are not overwritten without --force.")
    g.add_argument("--seed", type=seed_arg, required=True, metavar="S", help="generator seed")
    g.add_argument("--n", type=int, default=1, metavar="N", help=f"how many scenarios, 1 .. {MAX_GENERATE} "
                                                                  "(default 1)")
    g.add_argument("--drones", type=int, default=None, metavar="K",
                   help=f"fixed swarm size, 1 .. {MAX_DRONES} (default: drawn, 10 .. 50)")
    g.add_argument("--out", metavar="DIR", required=True, help="folder for the files (created)")
    g.add_argument("--force", action="store_true", help="overwrite existing files")
    g.set_defaults(func=_generate)


def _list(args) -> int:
    items = builtin_scenarios()
    width = max(len(k) for k in items)
    for name, desc in items.items():
        print(f"{name:<{width}}  {desc}")
    return 0


def _check(args) -> int:
    """Load the file, then build its world and env and take one step: OK means ``simulate`` runs it."""
    try:
        sc = load_scenario(args.file)
    except IsCurriculumError:
        cur = load_curriculum(args.file)
        for st in cur.stages:
            try:
                try_scenario(st.scenario)
            except ScenarioError as e:
                raise ScenarioError(f"{args.file}: stage '{st.name}': {e}") from None
        print(f"{args.file}: OK (curriculum, {len(cur.stages)} stages: {', '.join(s.name for s in cur.stages)})")
        return 0
    try_scenario(sc)
    print(f"{args.file}: OK ({sc.name}: {sc.swarm.n_drones} drones, "
          f"{sc.map.length_m:.0f} x {sc.map.depth_m:.0f} m corridor, "
          f"{sc.episode.max_steps} steps of {sc.episode.control_dt_s:g} s)")
    return 0


def _generate(args) -> int:
    """Check the arguments and every output path, then write the files (nothing is written on any refusal)."""
    if not 1 <= args.n <= MAX_GENERATE:
        raise CliError(f"--n must be within [1, {MAX_GENERATE}], not {args.n}")
    if args.drones is not None and not 1 <= args.drones <= MAX_DRONES:
        raise CliError(f"--drones must be within [1, {MAX_DRONES}], not {args.drones}")
    if Path(args.out).is_dir():
        for i in range(args.n):
            output_file(inside(args.out, generator.scenario_file_name(args.seed, i)), force=args.force, label="--out")
    for i in range(args.n):  # a draw that fails validation (a low BORDERTWIN_MEMORY_LIMIT_GIB) creates no folder
        generator.generate_scenario(args.seed, i, args.drones)
    out = output_dir(args.out)
    for path in generator.write_scenarios(args.seed, args.n, out, n_drones=args.drones, force=args.force):
        sc = load_scenario(path)
        print(f"{path}: {sc.description.split(': ', 1)[-1]}")
    return 0


def try_scenario(sc: Scenario) -> None:
    """Build the world and env (the map, its exact geometry checks, the sensor and its detector weights),
    reset on seed 0 and take one step with every drone scanning and broadcasting."""
    env = make_env(sc)
    env.reset(seed=0)
    action = np.zeros(ACTION_DIM, dtype=np.float32)
    action[3:] = 1.0
    env.step({a: action for a in env.agents})


def _walk(cls, prefix=""):
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        if f.metadata.get("internal"):
            continue
        key = f"{prefix}{f.name}"
        tp = hints[f.name]
        if dataclasses.is_dataclass(tp):
            yield from _walk(tp, key + ".")
            continue
        args = typing.get_args(tp)
        if typing.get_origin(tp) is tuple and args and dataclasses.is_dataclass(args[0]):
            yield key, "tables", "[]", "", f"array of [[{key}]] tables with the keys below"
            yield from _walk(args[0], key + "[].")
            continue
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
        m = f.metadata
        rng = ""
        if m.get("choices"):
            rng = " | ".join(m["choices"])
        elif m.get("lo") is not None and m.get("hi") is not None:
            rng = f"[{m['lo']}, {m['hi']}]"
        elif m.get("lo") is not None:
            rng = f">= {m['lo']}"
        elif m.get("hi") is not None:
            rng = f"<= {m['hi']}"
        name = getattr(tp, "__name__", str(tp)).replace("typing.", "")
        yield key, name, repr(default), rng, m.get("doc", "")


def _keys(args) -> int:
    rows = [r for r in _walk(Scenario) if r[0].startswith(args.table)]
    if not rows:
        print(f"no keys under '{args.table}'")
        return 2
    w = max(len(r[0]) for r in rows)
    for key, tp, default, rng, doc in rows:
        print(f"{key:<{w}}  {tp:<8} {default:<12} {rng:<18} {doc}".rstrip())
    return 0
