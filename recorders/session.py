"""Attach episode recorders to an env and finish them: what ``simulate``, ``mission``, ``eval``
and training call.

    from recorders import attach_recorders, close_recorders
    recs = attach_recorders(env, out, "episode_0000", rrd=True, policy_name="random")
    run_episode(env, policy, seed=0)                  # the recorders are already listening
    close_recorders(env, recs)
    recs[0].paths                                     # [out/episode_0000.mcap]

``attach_recorders`` adds the listeners to the env itself (``env.add_listener``) and
returns them; pass them to ``close_recorders`` when the episode ends (it finishes
the files and detaches them). ``rerun`` streams live: ``"spawn"`` starts a viewer, ``"connect"``
connects to a running one (``rerun`` on the default port). Existing files are never
overwritten unless ``force=True``, and ``episode_name`` must be a plain file name (no folder, ``..``
or absolute path): :class:`RecorderError` otherwise, before anything is written.
"""

from __future__ import annotations

import json
from pathlib import Path

from recorders.mcap_recorder import McapRecorder
from recorders.rerun_recorder import RerunRecorder
from twin.config import scenario_to_dict

LIVE_MODES = ("spawn", "connect")


class RecorderError(ValueError):
    """Recorders that cannot start (a file exists without ``force``, an unknown live mode, an episode
    name that is not a plain file name); one line."""


def _check_episode_name(name) -> None:
    """``name`` must be a plain file name: the recorders write ``out_dir/name.mcap`` and nothing else."""
    text = str(name)
    if (not text.strip() or text in (".", "..") or "/" in text or "\\" in text or "\0" in text
            or Path(text).is_absolute() or Path(text).name != text):
        raise RecorderError(f"episode name {text!r} is not a plain file name (no folders, '..' or "
                            f"absolute paths): it names the file written in the output folder")


def attach_recorders(env, out_dir: str | Path, episode_name: str, *, rrd: bool = False,
                     rerun: str | None = None, images: bool = True, policy_name: str = "",
                     checkpoint_hash: str = "", force: bool = False, mcap: bool = True) -> list:
    """Record the env's next episode to ``out_dir/episode_name.mcap`` (and ``.rrd`` with
    ``rrd=True``; live Rerun with ``rerun="spawn"|"connect"``). Returns the listeners."""
    _check_episode_name(episode_name)
    out = Path(out_dir)
    mcap_path, rrd_path = out / f"{episode_name}.mcap", out / f"{episode_name}.rrd"
    for p, wanted in ((mcap_path, mcap), (rrd_path, rrd)):
        if wanted and p.exists() and not force:
            raise RecorderError(f"{p} exists (use --force to overwrite)")
    if rerun not in (None, *LIVE_MODES):
        raise RecorderError(f"--rerun must be 'spawn' or 'connect', not {rerun!r}")
    out.mkdir(parents=True, exist_ok=True)
    sc = env.scenario
    listeners = []
    if mcap:
        meta = {"policy": policy_name, "checkpoint_hash": checkpoint_hash,
                "scenario_resolved": json.dumps(scenario_to_dict(sc))}
        listeners.append(McapRecorder(mcap_path, metadata=meta, images=images))
    if rrd or rerun:
        listeners.append(RerunRecorder(rrd_path if rrd else None, live=rerun, images=images,
                                       name=f"{sc.name} {episode_name}", camera_fov_deg=sc.sensor.fov_deg,
                                       camera_px=sc.sensor.resolution_px))
    for lis in listeners:
        env.add_listener(lis)
    return listeners


def close_recorders(env, listeners) -> None:
    """Finish every recorder's files and detach them from ``env`` (safe to call twice)."""
    for lis in listeners:
        lis.close()
        try:
            env.remove_listener(lis)
        except ValueError:
            pass
