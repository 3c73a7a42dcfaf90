"""The ``bordertwin`` command line. Subcommands live in ``bordertwin/commands/``,
one module each with ``register(subparsers)``; they are discovered at start."""

from __future__ import annotations

import argparse
import importlib
import json
import pkgutil
import sys

import bordertwin
import bordertwin.commands


class CliError(Exception):
    """A user error: printed as one line, exit status 2."""


def key_values(items: list[str], what: str = "--set") -> dict:
    """``["a.b=1", "c=[1, 2]"]`` -> ``{"a.b": 1, "c": [1, 2]}``: values are JSON, else strings."""
    out = {}
    for item in items:
        if "=" not in item:
            raise CliError(f"{what} expects KEY=VALUE, got {item!r}")
        k, v = item.split("=", 1)
        try:
            out[k.strip()] = json.loads(v.strip())
        except json.JSONDecodeError:
            out[k.strip()] = v.strip()
    return out


def add_set_option(p: argparse.ArgumentParser) -> None:
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="dotted scenario override, repeatable (e.g. sensor.kind=analytic)")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="bordertwin",
        description="Drone swarms that learn to guard a border, inside a recorded digital twin.",
    )
    parser.add_argument("--version", action="version", version=f"bordertwin {bordertwin.__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for info in sorted(pkgutil.iter_modules(bordertwin.commands.__path__), key=lambda m: m.name):
        module = importlib.import_module(f"bordertwin.commands.{info.name}")
        module.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    from agents.registry import PolicyError
    from twin.config import ScenarioError

    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 0
    try:
        return int(args.func(args) or 0)
    except (CliError, ScenarioError, PolicyError) as e:
        print(f"bordertwin {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"bordertwin {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
