"""``bordertwin audit FILE.mcap [--json]``: event timeline and summary of a recorded episode."""

from __future__ import annotations

import json

from bordertwin.cli import CliError


def register(sub) -> None:
    p = sub.add_parser("audit", help="timeline and summary of a recorded episode",
                       description="Print the event timeline of a recorded episode and a summary: "
                                   "intrusions detected/missed with time to detect, false alarms, "
                                   "drone losses, time jammed, coverage over time, metrics.")
    p.add_argument("file", help="episode .mcap")
    p.add_argument("--json", action="store_true", help="print the audit as JSON")
    p.set_defaults(func=run)


def run(args) -> int:
    from replay import RecordingError, audit, format_audit, read_recording

    try:
        report = audit(read_recording(args.file))
    except RecordingError as e:
        raise CliError(str(e)) from None
    print(json.dumps(report, indent=2) if args.json else format_audit(report))
    return 0
