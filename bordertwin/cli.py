"""The ``bordertwin`` command line. Subcommands live in ``bordertwin/commands/``,
one module each with ``register(subparsers)``; they are discovered at start."""

from __future__ import annotations

import argparse
import importlib
import os
import pkgutil
import sys
from pathlib import Path

import bordertwin
import bordertwin.commands
from bordertwin.keyvalues import KeyValueError
from bordertwin.outputs import OutputError


class CliError(Exception):
    """A user error: printed as one line, exit status 2."""


RUNS_DIR = Path("runs")


def new_run_dir(prefix: str, root: str | Path = RUNS_DIR) -> Path:
    """A fresh folder ``root/prefix-NNN`` (the first free number), created: a command's default ``--out``."""
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    k = 0
    while (root / f"{prefix}-{k:03d}").exists():
        k += 1
    out = root / f"{prefix}-{k:03d}"
    out.mkdir()
    return out


def seed_arg(text: str) -> int:
    """An argparse ``type`` for ``--seed``: an integer in [0, SEED_MAX] (argparse names the option on error)."""
    from agents.experiment import SEED_MAX

    try:
        seed = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer in [0, {SEED_MAX}], not {text!r:.40}") from None
    if not 0 <= seed <= SEED_MAX:
        raise argparse.ArgumentTypeError(f"expected an integer in [0, {SEED_MAX}], not {text:.40}")
    return seed


def add_set_option(p: argparse.ArgumentParser) -> None:
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="dotted scenario override, repeatable (e.g. sensor.kind=analytic)")


class Parser(argparse.ArgumentParser):
    """argparse whose errors are one line, ``PROG: error: MESSAGE`` (no usage block), exit status 2;
    the subcommands' parsers are of this class too."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(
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
    from recorders import RecorderError
    from twin.config import ScenarioError
    from twin.env import EnvUsageError

    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 0
    try:
        return int(args.func(args) or 0)
    except (CliError, KeyValueError, OutputError, RecorderError, ScenarioError, PolicyError, EnvUsageError) as e:
        print(f"bordertwin {args.command}: error: {e}", file=sys.stderr)
        return 2
    except BrokenPipeError:
        _silence_stdout()
        return 1
    except OSError as e:
        where = f"{e.filename}: " if e.filename else ""
        print(f"bordertwin {args.command}: error: {where}{e.strerror or e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"bordertwin {args.command}: interrupted", file=sys.stderr)
        return 130


def _silence_stdout() -> None:
    """The reader of our stdout went away (``| head``): stop quietly, as Python's docs advise
    (point stdout at /dev/null so the flush at exit does not raise again)."""
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, sys.stdout.fileno())


if __name__ == "__main__":  # python -m bordertwin.cli: run the imported module's main, whose error classes
    from bordertwin.cli import main as _main  # are the ones the commands raise (not this __main__ copy's)

    sys.exit(_main())
