"""``bordertwin replay FILE.mcap --rrd OUT.rrd [--spawn]``: rebuild the Rerun recording from an MCAP."""

from __future__ import annotations

from pathlib import Path

from bordertwin.cli import CliError


def register(sub) -> None:
    p = sub.add_parser("replay", help="rebuild a Rerun recording from an episode MCAP",
                       description="Rebuild the Rerun recording of an episode from its MCAP alone (no "
                                   "re-simulation): write an .rrd and/or stream to a spawned viewer.")
    p.add_argument("file", help="episode .mcap")
    p.add_argument("--rrd", metavar="OUT.rrd", help="write the Rerun recording to this file")
    p.add_argument("--spawn", action="store_true", help="stream to a newly started Rerun viewer")
    p.add_argument("--no-images", action="store_true", help="leave camera frames out")
    p.add_argument("--force", action="store_true", help="overwrite OUT.rrd if it exists")
    p.set_defaults(func=run)


def run(args) -> int:
    from replay import RecordingError, read_recording, replay_to_rerun

    if not args.rrd and not args.spawn:
        raise CliError("give --rrd OUT.rrd and/or --spawn")
    if args.rrd and Path(args.rrd).exists() and not args.force:
        raise CliError(f"{args.rrd} exists (use --force to overwrite)")
    try:
        rec = read_recording(args.file)
    except RecordingError as e:
        raise CliError(str(e)) from None
    if rec.truncated:
        print(rec.note)
    stats = replay_to_rerun(rec, args.rrd, spawn=args.spawn, images=not args.no_images)
    where = args.rrd or "the viewer"
    print(f"replayed {stats['steps']} steps ({stats['sim_s']:.0f} s simulated) to {where} in "
          f"{stats['wall_s']:.2f} s ({stats['speedup']:.0f}x real time)")
    return 0
