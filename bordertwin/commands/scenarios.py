"""``bordertwin scenarios`` and ``bordertwin scenario check FILE``."""

from __future__ import annotations

from twin.config import builtin_scenarios, load_curriculum, load_scenario


def register(sub) -> None:
    p = sub.add_parser("scenarios", help="list the built-in scenarios", description="List the built-in scenarios with one-line descriptions.")
    p.set_defaults(func=_list)
    s = sub.add_parser("scenario", help="work with scenario files", description="Work with scenario files.")
    ssub = s.add_subparsers(dest="scenario_command", metavar="ACTION", required=True)
    c = ssub.add_parser("check", help="validate a scenario file (exit 2 on error)",
                        description="Validate a scenario (or curriculum) TOML file; exit 2 with a message naming the key on error.")
    c.add_argument("file", help="a .toml path or a built-in name")
    c.set_defaults(func=_check)


def _list(args) -> int:
    items = builtin_scenarios()
    width = max(len(k) for k in items)
    for name, desc in items.items():
        print(f"{name:<{width}}  {desc}")
    return 0


def _check(args) -> int:
    try:
        sc = load_scenario(args.file)
        print(f"{args.file}: OK ({sc.name}: {sc.swarm.n_drones} drones, {sc.map.length_m:.0f} x {sc.map.depth_m:.0f} m corridor, "
              f"{sc.episode.max_steps} steps of {sc.episode.control_dt_s:g} s)")
    except Exception as e:
        if "is a curriculum" not in str(e):
            raise
        cur = load_curriculum(args.file)
        print(f"{args.file}: OK (curriculum, {len(cur.stages)} stages: {', '.join(s.name for s in cur.stages)})")
    return 0
