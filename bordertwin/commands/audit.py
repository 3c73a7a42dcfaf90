"""``bordertwin audit FILE.mcap [--json]``: event timeline and summary of a recorded episode."""

from __future__ import annotations

from bordertwin.cli import CliError
from bordertwin.outputs import to_json

DESCRIPTION = (
    "Print the event timeline of a recorded episode and a summary: intrusions detected/missed with time "
    "to detect, false alarms, drone losses, time jammed, coverage over time, metrics; and the integrity "
    "problems of the file (cut off, incomplete, chunks removed, duplicated or reordered, counts or digest "
    "that do not match the episode-end record, metadata that contradicts the header). The audit covers "
    "what was recovered. Exit status: 0 the recording is whole, 1 problems were found (the audit is "
    "still printed), 2 unreadable, not a recording, or bad arguments. Audit does not re-simulate: a "
    "forger who recomputes the digest is caught only by `bordertwin verify`.")


def register(sub) -> None:
    p = sub.add_parser("audit", help="timeline and summary of a recorded episode", description=DESCRIPTION)
    p.add_argument("file", help="episode .mcap")
    p.add_argument("--json", action="store_true", help="print the audit as JSON")
    p.set_defaults(func=run)


def run(args) -> int:
    from replay import RecordingError, audit, format_audit, read_recording

    try:
        report = audit(read_recording(args.file))
    except RecordingError as e:
        raise CliError(str(e)) from None
    print(to_json(report) if args.json else format_audit(report))
    return 1 if report["problems"] else 0
