"""``bordertwin fidelity [--scenario S] [--json]``: the twin's aircraft, air and radio measured against their specs."""

from __future__ import annotations

import dataclasses

from bordertwin.outputs import to_json

DESCRIPTION = (
    "Fly the scenario's drone in the twin and print the fidelity table: hover endurance, minimum-power "
    "speed and power, top speed, wind resistance, speed-loop time constant, climb cost, dock recharge "
    "time, link range (flat and over the scenario's terrain, by altitude), the loss past a ridge and the "
    "camera footprint, each beside the published figure it should match (docs/fidelity.md). Exit status: "
    "0 every row within tolerance, 1 some row outside it, 2 bad arguments or scenario. Takes about a minute.")


def register(sub) -> None:
    p = sub.add_parser("fidelity", help="measure the twin against the drone's and radio's specs",
                       description=DESCRIPTION)
    p.add_argument("--scenario", default="normal", help="built-in name or TOML file (default: normal)")
    p.add_argument("--json", action="store_true", help="print the rows as JSON")
    p.set_defaults(func=run)


def run(args) -> int:
    from bordertwin.fidelity import format_table, measure

    rows = measure(args.scenario)
    if args.json:
        print(to_json([{**dataclasses.asdict(r), "error": r.error, "ok": r.ok} for r in rows]))
    else:
        print(format_table(rows))
    return 0 if all(r.ok for r in rows) else 1
