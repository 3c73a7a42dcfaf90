"""``bordertwin verify FILE.mcap``: check a recording's integrity, re-simulate it and compare every
recorded message."""

from __future__ import annotations

from bordertwin.cli import CliError

DESCRIPTION = (
    "Check the integrity of an episode recording (episode-end record, per-channel sequence numbers, "
    "message counts, sha256 digest, metadata against the episode header), then re-simulate the episode "
    "from its metadata and recorded actions and compare every recorded message (state, metrics, events, "
    "scene, camera frames) exactly. Exit status: 0 OK (the recording is whole and re-simulates "
    "identically), 1 a problem found in a readable recording (a divergence, damage, or an incomplete "
    "recording whose writer was killed: never OK), 2 unreadable, not a recording, or bad arguments. "
    "The digest catches damage and naive edits; only the re-simulation catches a forger who recomputes "
    "the digest; neither is a signature (see docs/recording.md).")


def register(sub) -> None:
    p = sub.add_parser("verify", help="check a recorded episode's integrity and re-simulate it exactly",
                       description=DESCRIPTION)
    p.add_argument("file", help="episode .mcap")
    p.set_defaults(func=run)


def run(args) -> int:
    from replay import RecordingError, read_recording, verify

    try:
        rec = read_recording(args.file)
        result = verify(rec)
    except RecordingError as e:
        raise CliError(str(e)) from None
    for problem in result.problems:
        print(problem if problem.startswith(str(rec.path)) else f"{args.file}: {problem}")
    for note in result.notes:
        print(f"{args.file}: note: {note}")
    if result.divergence is not None:
        print(f"{args.file}: DIVERGED at {result.divergence}")
        return 1
    if result.problems:
        n = len(result.problems)
        print(f"{args.file}: NOT VERIFIED ({n} problem{'s' if n > 1 else ''}; the {result.steps} recovered steps "
              f"re-simulate identically)")
        return 1
    print(f"{args.file}: OK ({result.steps} steps re-simulated, every recorded message identical)")
    return 0
