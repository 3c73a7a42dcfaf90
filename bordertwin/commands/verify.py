"""``bordertwin verify FILE.mcap``: re-simulate an episode and compare every recorded state."""

from __future__ import annotations

from bordertwin.cli import CliError


def register(sub) -> None:
    p = sub.add_parser("verify", help="re-simulate a recorded episode and compare it exactly",
                       description="Re-simulate an episode from its MCAP metadata and recorded actions and "
                                   "compare every recorded state. Prints OK (exit 0) or the first "
                                   "divergence (exit 1).")
    p.add_argument("file", help="episode .mcap")
    p.set_defaults(func=run)


def run(args) -> int:
    from replay import RecordingError, read_recording, verify

    try:
        rec = read_recording(args.file)
        result = verify(rec)
    except RecordingError as e:
        raise CliError(str(e)) from None
    if rec.truncated:
        print(rec.note)
    if result.ok:
        print(f"{args.file}: OK ({result.steps} steps re-simulated, every recorded state identical)")
        return 0
    print(f"{args.file}: DIVERGED at {result.divergence}")
    return 1
