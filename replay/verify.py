"""Re-simulate a recorded episode and compare every recorded state exactly.

    result = replay.verify_recording("runs/x/episode_0000.mcap")
    result.ok, result.steps, result.divergence   # Divergence(step, entity, field, recorded, replayed)

The scenario is rebuilt from the ``scenario_resolved`` metadata (the fully resolved
scenario, overrides included; files without it fall back to the scenario text plus
the swarm size, episode length and time step from the header), the env is reset with the recorded seed, and each
recorded step's actions are fed back for the drones still alive. After every step
the re-simulated :class:`twin.records.StepRecord` must equal the recorded one
bit for bit (NaN equals NaN): every array and scalar field, the reward terms, the
events, and the truth coverage grid (rebuilt from the recorded seen cells). The first
difference is reported with the step, the entity (``drone_<i>``, ``intruder_<id>``,
``alert_<k>``, ``event_<k>``, ``cell (r, c)`` or ``episode``) and the field.
"""

from __future__ import annotations

import dataclasses
import json
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from recorders.schema import ARRAY_FIELDS, SCALAR_FIELDS, header_to_json
from replay.reader import Recording, RecordingError, read_recording
from twin.config import Scenario, ScenarioError, apply_overrides, load_scenario, scenario_to_dict
from twin.env import BorderEnv
from twin.records import StepRecord

DRONE_FIELDS = {n for n, *_ in ARRAY_FIELDS if not n.startswith(("intruder_", "alert_"))}


@dataclass(frozen=True)
class Divergence:
    step: int
    entity: str
    field: str
    recorded: object
    replayed: object

    def __str__(self) -> str:
        return (f"step {self.step}, {self.entity}, {self.field}: recorded {self.recorded!r} "
                f"vs replayed {self.replayed!r}")


@dataclass(frozen=True)
class VerifyResult:
    steps: int  # recorded steps compared
    divergence: Divergence | None
    truncated: bool

    @property
    def ok(self) -> bool:
        return self.divergence is None


def _from_text(meta: dict[str, str], header, label: str) -> Scenario:
    """Fallback for files without ``scenario_resolved``: the scenario text plus the
    overrides the header shows (swarm size, episode length, time step)."""
    text = meta.get("scenario_text", "")
    if not text:
        raise RecordingError(f"{label}: no scenario in the metadata; cannot re-simulate")
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "scenario.toml"
        p.write_text(text)
        try:
            sc = load_scenario(p, n_drones=header.n_drones, max_steps=header.max_steps,
                               control_dt_s=header.control_dt_s, physics_substeps=header.physics_substeps)
        except ScenarioError as e:
            raise RecordingError(f"{label}: recorded scenario text no longer loads: {e}") from None
    return dataclasses.replace(sc, source_text=text, source_path=meta.get("scenario_path", ""))


def scenario_from_metadata(meta: dict[str, str], label: str, header=None) -> Scenario:
    """The exact scenario an episode ran, from its ``scenario_resolved`` metadata (or,
    without it, from the scenario text and the header's overrides)."""
    if "scenario_resolved" not in meta:
        return _from_text(meta, header, label)
    resolved = json.loads(meta["scenario_resolved"])
    try:
        sc = apply_overrides(Scenario(), **resolved)
    except ScenarioError as e:
        raise RecordingError(f"{label}: recorded scenario no longer loads: {e}") from None
    bad = _changed_key(resolved, json.loads(json.dumps(scenario_to_dict(sc))))
    if bad:
        raise RecordingError(f"{label}: recorded scenario key '{bad}' does not load back the same")
    return dataclasses.replace(sc, source_text=meta.get("scenario_text", ""),
                               source_path=meta.get("scenario_path", ""))


def _changed_key(recorded, rebuilt, prefix: str = "") -> str | None:
    """First recorded key whose value the rebuilt scenario does not reproduce (keys added to
    twin.config since the recording are fine: they take their defaults)."""
    if isinstance(recorded, dict) and isinstance(rebuilt, dict):
        for k, v in recorded.items():
            bad = _changed_key(v, rebuilt.get(k), f"{prefix}.{k}" if prefix else k)
            if bad:
                return bad
        return None
    return None if recorded == rebuilt else prefix


class _Collector:
    def __init__(self, want_grid: bool):
        self.wants_coverage_grid = want_grid
        self.header = None
        self.last: StepRecord | None = None

    def on_reset(self, header) -> None:
        self.header = header

    def on_step(self, rec: StepRecord) -> None:
        self.last = rec


def _entity(name: str, k: int, rec: StepRecord) -> str:
    if name in DRONE_FIELDS or name in ("rewards",):
        return f"drone_{k}"
    if name.startswith("intruder_"):
        return f"intruder_{int(rec.intruder_id[k])}" if k < len(rec.intruder_id) else f"intruder #{k}"
    if name.startswith("alert_"):
        return f"alert_{k}"
    return "episode"


def _value(a: np.ndarray, k: int):
    row = a[k] if a.ndim else a
    return row.tolist() if isinstance(row, np.ndarray) else row.item()


def compare_steps(rec: StepRecord, got: StepRecord) -> Divergence | None:
    """First field where ``got`` differs from ``rec`` (exact, NaN == NaN), or None."""
    for name, *_ in SCALAR_FIELDS:
        a, b = getattr(rec, name), getattr(got, name)
        if not (a == b or (a != a and b != b)):
            return Divergence(rec.step, "episode", name, a, b)
    for name, *_ in ARRAY_FIELDS:
        a, b = np.asarray(getattr(rec, name)), np.asarray(getattr(got, name))
        if a.shape[0] != b.shape[0]:
            return Divergence(rec.step, "episode", f"{name} (count)", a.shape[0], b.shape[0])
        if a.shape != b.shape:
            return Divergence(rec.step, "episode", f"{name} (shape)", a.shape, b.shape)
        b = b.astype(a.dtype)
        same = (a == b) | (np.isnan(a) & np.isnan(b)) if a.dtype.kind == "f" else a == b
        if not same.all():
            bad = np.argwhere(~same)[0]
            k = int(bad[0]) if len(bad) else 0
            return Divergence(rec.step, _entity(name, k, rec), name, _value(a, k), _value(b, k))
    for term in sorted(set(rec.reward_terms) | set(got.reward_terms)):
        a, b = rec.reward_terms.get(term), got.reward_terms.get(term)
        if a is None or b is None or a.shape != b.shape:
            return Divergence(rec.step, "episode", f"reward_terms[{term}]", a, b)
        diff = np.nonzero(a != b)[0]
        if len(diff):
            k = int(diff[0])
            return Divergence(rec.step, f"drone_{k}", f"reward_terms[{term}]", float(a[k]), float(b[k]))
    if len(rec.events) != len(got.events):
        return Divergence(rec.step, "episode", "events (count)", [e.kind for e in rec.events],
                          [e.kind for e in got.events])
    for k, (ea, eb) in enumerate(zip(rec.events, got.events, strict=True)):
        for f in dataclasses.fields(ea):
            va, vb = getattr(ea, f.name), getattr(eb, f.name)
            if not (va == vb or (va != va and vb != vb)):
                return Divergence(rec.step, f"event_{k}", f"events.{f.name}", va, vb)
    if rec.coverage_last_seen is not None:
        a, b = rec.coverage_last_seen, got.coverage_last_seen
        if b is None or a.shape != b.shape:
            got_shape = None if b is None else b.shape
            return Divergence(rec.step, "episode", "coverage_last_seen (shape)", a.shape, got_shape)
        diff = np.argwhere(a != b)
        if len(diff):
            r, c = (int(v) for v in diff[0])
            return Divergence(rec.step, f"cell ({r}, {c})", "coverage_last_seen", float(a[r, c]), float(b[r, c]))
    return None


def _short(v):
    text = json.dumps(v)
    return v if len(text) <= 80 else text[:77] + "..."


def verify(recording: Recording) -> VerifyResult:
    """Re-simulate ``recording`` and compare; see the module docstring."""
    label = str(recording.path)
    sc = scenario_from_metadata(recording.metadata, label, recording.header)
    env = BorderEnv(sc)
    col = _Collector(recording.has_coverage)
    env.add_listener(col)
    env.reset(seed=recording.header.seed)
    a, b = json.loads(header_to_json(recording.header)), json.loads(header_to_json(col.header))
    for name in a:
        if a[name] != b.get(name) and name not in ("scenario_text", "scenario_path"):
            return VerifyResult(0, Divergence(0, "episode", f"header.{name}", _short(a[name]), _short(b.get(name))),
                                recording.truncated)
    for n_done, rec in enumerate(recording.iter_steps()):
        if not env.agents:
            ended = Divergence(rec.step, "episode", "episode ended", "more steps", "no agents left")
            return VerifyResult(n_done, ended, recording.truncated)
        actions = {a: rec.actions[env.agent_index[a]] for a in env.agents}
        env.step(actions)
        div = compare_steps(rec, col.last)
        if div is not None:
            return VerifyResult(n_done, div, recording.truncated)
    return VerifyResult(len(recording.steps), None, recording.truncated)


def verify_recording(path) -> VerifyResult:
    return verify(read_recording(path))
