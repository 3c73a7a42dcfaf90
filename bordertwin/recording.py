"""Attach episode recorders to an env: what ``simulate``, ``mission``, ``eval`` and training call.

    from bordertwin.recording import attach_recorders, close_recorders, new_run_dir
    out = new_run_dir("simulate")                     # runs/simulate-<scenario?>-NNN
    recs = attach_recorders(env, out, "episode_0000", rrd=True, policy_name="random")
    run_episode(env, policy, seed=0)                  # the recorders are already listening
    close_recorders(env, recs)
    recs[0].paths                                     # [out/episode_0000.mcap]

``attach_recorders`` adds the listeners to the env itself (``env.add_listener``) and
returns them; pass them to ``close_recorders`` when the episode ends (it finishes
the files and detaches them). ``rerun`` streams live: ``"spawn"`` starts a viewer, ``"connect"``
connects to a running one (``rerun`` on the default port). Existing files are never
overwritten unless ``force=True`` (a :class:`bordertwin.cli.CliError` otherwise).
"""

from __future__ import annotations

import json
from pathlib import Path

from recorders import McapRecorder, RerunRecorder
from twin.config import scenario_to_dict

RUNS_DIR = Path("runs")
HEATMAP_EVERY = 10  # steps between Rerun coverage heatmaps


def new_run_dir(prefix: str, root: str | Path = RUNS_DIR) -> Path:
    """A fresh folder ``root/prefix-NNN`` (the first free number), created."""
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    k = 0
    while (root / f"{prefix}-{k:03d}").exists():
        k += 1
    out = root / f"{prefix}-{k:03d}"
    out.mkdir()
    return out


def attach_recorders(env, out_dir: str | Path, episode_name: str, *, rrd: bool = False,
                     rerun: str | None = None, images: bool = True, policy_name: str = "",
                     checkpoint_hash: str = "", force: bool = False, mcap: bool = True) -> list:
    """Record the env's next episode to ``out_dir/episode_name.mcap`` (and ``.rrd`` with
    ``rrd=True``; live Rerun with ``rerun="spawn"|"connect"``). Returns the listeners."""
    from bordertwin.cli import CliError

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    mcap_path, rrd_path = out / f"{episode_name}.mcap", out / f"{episode_name}.rrd"
    for p, wanted in ((mcap_path, mcap), (rrd_path, rrd)):
        if wanted and p.exists() and not force:
            raise CliError(f"{p} exists (use --force to overwrite)")
    if rerun not in (None, "spawn", "connect"):
        raise CliError(f"--rerun must be 'spawn' or 'connect', not {rerun!r}")
    listeners = []
    if mcap:
        meta = {"policy": policy_name, "checkpoint_hash": checkpoint_hash,
                "scenario_resolved": json.dumps(scenario_to_dict(env.scenario))}
        listeners.append(McapRecorder(mcap_path, metadata=meta, images=images))
    if rrd or rerun:
        listeners.append(RerunRecorder(rrd_path if rrd else None, live=rerun, images=images,
                                       name=f"{env.scenario.name} {episode_name}", heatmap_every=HEATMAP_EVERY,
                                       camera_fov_deg=env.scenario.sensor.fov_deg,
                                       camera_px=env.scenario.sensor.resolution_px))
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
