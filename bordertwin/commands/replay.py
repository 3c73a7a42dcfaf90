"""``bordertwin replay FILE.mcap --rrd OUT.rrd [--spawn]``: rebuild the Rerun recording from an MCAP."""

from __future__ import annotations

from pathlib import Path

from bordertwin.cli import CliError
from bordertwin.outputs import output_dir, output_file

DESCRIPTION = (
    "Rebuild the Rerun recording of an episode from its MCAP alone (no re-simulation): write an .rrd "
    "and/or stream to a spawned viewer. A damaged or incomplete recording is replayed as far as it was "
    "recovered, and its problems are printed first. The input is never overwritten (not even through "
    "--force, a link or another spelling of its path). Exit status: 0 replayed, 2 unreadable, not a "
    "recording, or bad arguments.")


def register(sub) -> None:
    p = sub.add_parser("replay", help="rebuild a Rerun recording from an episode MCAP", description=DESCRIPTION)
    p.add_argument("file", help="episode .mcap")
    p.add_argument("--rrd", metavar="OUT.rrd", help="write the Rerun recording to this file")
    p.add_argument("--spawn", action="store_true", help="stream to a newly started Rerun viewer")
    p.add_argument("--no-images", action="store_true", help="leave camera frames out")
    p.add_argument("--force", action="store_true", help="overwrite OUT.rrd if it exists")
    p.set_defaults(func=run)


def _check_rrd(args, create: bool) -> None:
    """Refuse an --rrd that is the input, a folder, or exists without --force; its folder is created
    (``create``) when missing, as the Rerun recorder did (a missing folder holds no input)."""
    if not args.rrd:
        return
    path = Path(args.rrd)
    if not path.parent.is_dir():
        if not create:
            return
        output_dir(path.parent, label="--rrd")
    output_file(path, force=args.force, inputs=[args.file], label="--rrd")


def run(args) -> int:
    from replay import RecordingError, read_recording, replay_to_rerun

    if not args.rrd and not args.spawn:
        raise CliError("give --rrd OUT.rrd and/or --spawn")
    _check_rrd(args, create=False)
    try:
        rec = read_recording(args.file)
    except RecordingError as e:
        raise CliError(str(e)) from None
    _check_rrd(args, create=True)
    for problem in rec.problems:
        print(problem if problem.startswith(str(rec.path)) else f"{args.file}: {problem}")
    stats = replay_to_rerun(rec, args.rrd, spawn=args.spawn, images=not args.no_images)
    where = args.rrd or "the viewer"
    print(f"replayed {stats['steps']} steps ({stats['sim_s']:.0f} s simulated) to {where} in "
          f"{stats['wall_s']:.2f} s ({stats['speedup']:.0f}x real time)")
    return 0
