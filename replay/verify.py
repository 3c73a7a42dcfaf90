"""Re-simulate a recorded episode and compare every recorded message exactly.

    result = replay.verify_recording("runs/x/episode_0000.mcap")
    result.ok, result.steps, result.divergence   # Divergence(step, entity, field, recorded, replayed)
    result.problems, result.matches              # integrity problems; re-simulation agrees

``ok`` needs all three: no integrity problem (``replay.integrity``: an incomplete,
cut, damaged or naively edited file is never OK), at least one step, and no divergence.

The scenario is rebuilt from the ``scenario_resolved`` metadata (the fully resolved
scenario, overrides included; files without it fall back to the scenario text plus
the swarm size, episode length and time step from the header), the env is reset with the recorded seed, and each
recorded step's actions are fed back for the drones still alive. After every step
the re-simulated :class:`twin.records.StepRecord` must equal the recorded one
bit for bit (NaN equals NaN): every array and scalar field, the reward terms, the
events, and the truth coverage grid (rebuilt from the recorded seen cells). The first
difference is reported with the step, the entity (``drone_<i>``, ``intruder_<id>``,
``alert_<k>``, ``event_<k>``, ``cell (r, c)`` or ``episode``) and the field. Every other
recorded message (``/scene`` with the static map, ``/bordertwin/metrics``, ``/events``,
camera images) must equal what :class:`recorders.mcap_recorder.EpisodeEncoder` makes of the
re-simulated step; a difference names the topic and the field path of the decoded message,
a missing or extra message the topic. If the episode-end record says the episode ended,
the re-simulated episode must end there too.
"""

from __future__ import annotations

import dataclasses
import json
import tempfile
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from google.protobuf.json_format import MessageToDict

from recorders.mcap_recorder import EPOCH_NS, EpisodeEncoder, sim_ns, topic_class
from recorders.schema import SCALAR_FIELDS, STATE_TOPIC, STEP_ARRAYS, header_to_json
from replay.reader import RawMessage, Recording, RecordingError, decoder_for_scan, first_line, read_recording
from twin.config import BEFORE_KEY, Scenario, ScenarioError, apply_overrides, load_scenario, scenario_to_dict
from twin.env import BorderEnv, EnvUsageError
from twin.records import EpisodeHeader, StepRecord

# header fields added after files were first written: a file from before reads them as NaN, which is not a divergence
LATER_HEADER_FIELDS = frozenset(f.name for f in dataclasses.fields(EpisodeHeader)
                                if isinstance(f.default, float) and np.isnan(f.default))

DRONE_FIELDS = {n for n, *_ in STEP_ARRAYS if not n.startswith(("intruder_", "alert_", "track_"))}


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
    problems: tuple[str, ...] = ()  # integrity problems (replay.integrity) and "no steps"
    notes: tuple[str, ...] = ()  # facts that are not problems (an episode stopped before its end)

    @property
    def matches(self) -> bool:
        """Re-simulation reproduces every recovered message (true also of an incomplete recording)."""
        return self.divergence is None

    @property
    def ok(self) -> bool:
        """The recording is whole and re-simulation reproduces all of it."""
        return self.divergence is None and not self.problems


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
            raise RecordingError(f"{label}: recorded scenario text no longer loads: {first_line(e)}") from None
    return dataclasses.replace(sc, source_text=text, source_path=meta.get("scenario_path", ""))


def scenario_from_metadata(meta: dict[str, str], label: str, header=None) -> Scenario:
    """The exact scenario an episode ran, from its ``scenario_resolved`` metadata (or,
    without it, from the scenario text and the header's overrides)."""
    if "scenario_resolved" not in meta:
        return _from_text(meta, header, label)
    try:
        resolved = json.loads(meta["scenario_resolved"])
    except ValueError as e:
        raise RecordingError(f"{label}: metadata scenario_resolved is not valid JSON ({first_line(e)})") from None
    if not isinstance(resolved, dict):
        raise RecordingError(f"{label}: metadata scenario_resolved is not a scenario (a JSON object of sections)")
    for dotted, value in BEFORE_KEY.items():
        table, key = dotted.split(".")
        if isinstance(resolved.get(table), dict):
            resolved[table].setdefault(key, value)
    try:
        sc = apply_overrides(Scenario(), **resolved)
    except (ScenarioError, TypeError) as e:
        raise RecordingError(f"{label}: recorded scenario no longer loads: {first_line(e)}") from None
    bad = _changed_key(resolved, json.loads(json.dumps(scenario_to_dict(sc))))
    if bad:
        raise RecordingError(f"{label}: recorded scenario key '{bad}' does not load back the same")
    return dataclasses.replace(sc, source_text=meta.get("scenario_text", ""),
                               source_path=meta.get("scenario_path", ""))


def _changed_key(recorded, rebuilt, prefix: str = "") -> str | None:
    """First recorded key whose value the rebuilt scenario does not reproduce (keys added to
    twin.config since the recording are fine: they take their defaults, or the value of
    ``twin.config.BEFORE_KEY`` where the default changed the behaviour)."""
    if isinstance(recorded, dict) and isinstance(rebuilt, dict):
        for k, v in recorded.items():
            bad = _changed_key(v, rebuilt.get(k), f"{prefix}.{k}" if prefix else k)
            if bad:
                return bad
        return None
    return None if recorded == rebuilt else prefix


class _Collector:
    def __init__(self, want_grid: bool, want_frames: bool = False):
        self.wants_coverage_grid = want_grid
        self.wants_camera_frames = want_frames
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
    if name.startswith("track_"):
        return f"track_{int(rec.track_id[k])}" if k < len(rec.track_id) else f"track #{k}"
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
    for name, *_ in STEP_ARRAYS:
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


def _groups(recording: Recording) -> dict[int, list[RawMessage]]:
    out: dict[int, list[RawMessage]] = defaultdict(list)
    for m in recording.scan.messages:
        out[m.log_time_ns].append(m)
    return out


def _first_diff(a, b, where: str = ""):
    """(path, recorded, replayed) of the first difference of two decoded messages as dicts, or None."""
    if isinstance(a, dict) and isinstance(b, dict):
        for k in [*a, *(k for k in b if k not in a)]:
            d = _first_diff(a.get(k), b.get(k), f"{where}.{k}" if where else k)
            if d:
                return d
        return None
    if isinstance(a, list) and isinstance(b, list):
        if len(a) != len(b):
            return f"{where} (count)", len(a), len(b)
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            d = _first_diff(x, y, f"{where}[{i}]")
            if d:
                return d
        return None
    return None if a == b else (where or "message", _short(a), _short(b))


def _message_diff(decode, m: RawMessage, expected: tuple):
    """Where a recorded message differs from the re-simulated one, or None if they decode the same."""
    try:
        got = decode(m)
    except RecordingError:
        return "(bytes)", "does not decode", "a valid message"
    opts = {"preserving_proto_field_name": True, "always_print_fields_with_no_presence": True}
    return _first_diff(MessageToDict(got, **opts), MessageToDict(expected[1].FromString(expected[2]), **opts))


def compare_messages(step: int, recorded: list[RawMessage], expected: list[tuple], decode,
                     partial: bool = False) -> Divergence | None:
    """First difference between a step's recorded messages and the re-simulated ones, topic by topic
    (the step state is compared field by field by :func:`compare_steps`). ``partial``: the file was cut
    inside this step, so a topic may hold fewer messages than re-simulation made."""
    rec_by, exp_by = defaultdict(list), defaultdict(list)
    for m in recorded:
        rec_by[m.topic].append(m)
    for e in expected:
        exp_by[e[0]].append(e)
    for topic in sorted(set(rec_by) | set(exp_by)):
        rs, es = rec_by[topic], exp_by[topic]
        if topic != STATE_TOPIC and len(rs) != len(es) and not (partial and len(rs) < len(es)):
            return Divergence(step, topic, "messages", len(rs), len(es))
        for k, (m, e) in enumerate(zip(rs, es, strict=False)):
            if topic == STATE_TOPIC or m.data == e[2]:
                continue
            d = _message_diff(decode, m, e)
            if d:
                return Divergence(step, topic if len(es) == 1 else f"{topic} #{k}", *d)
    return None


def _prepare(recording: Recording):
    """The env reset as recorded, its collector and encoder, or a Divergence if the header differs."""
    label = str(recording.path)
    sc = scenario_from_metadata(recording.metadata, label, recording.header)
    env = BorderEnv(sc)
    images = any(topic_class(t) is CompressedImage for t in recording.topics)
    col = _Collector(recording.has_coverage, images)
    env.add_listener(col)
    env.reset(seed=recording.header.seed)
    a, b = json.loads(header_to_json(recording.header)), json.loads(header_to_json(col.header))
    for name in a:
        if name in LATER_HEADER_FIELDS and a[name] != a[name]:  # NaN: not recorded
            continue
        if a[name] != b.get(name) and name not in ("scenario_text", "scenario_path"):
            return env, col, None, Divergence(0, "episode", f"header.{name}", _short(a[name]), _short(b.get(name)))
    return env, col, EpisodeEncoder(images), None


def _resimulate(recording: Recording) -> tuple[int, Divergence | None, object]:
    """Re-simulate and compare every recorded message: (steps compared, first divergence, env)."""
    env, col, encoder, div = _prepare(recording)
    if div is not None:
        return 0, div, env
    groups, decode = _groups(recording), decoder_for_scan(recording.scan)
    div = compare_messages(0, groups.pop(EPOCH_NS, []), encoder.start(col.header), decode)
    if div is not None:
        return 0, div, env
    last = len(recording.steps) - 1
    for n_done, rec in enumerate(recording.iter_steps()):
        if not env.agents:
            return n_done, Divergence(rec.step, "episode", "episode ended", "more steps", "no agents left"), env
        try:
            env.step({a: rec.actions[env.agent_index[a]] for a in env.agents})
        except EnvUsageError as e:  # a forged file's actions (NaN, inf): the recorder stores clipped ones
            return n_done, Divergence(rec.step, "episode", "recorded actions", str(e), "actions the env accepts"), env
        div = compare_steps(rec, col.last) or compare_messages(
            rec.step, groups.pop(sim_ns(rec.t_s), []), encoder.step(col.last), decode,
            partial=recording.truncated and n_done == last)
        if div is not None:
            return n_done, div, env
    if groups:  # messages at a time no recorded step has
        t_ns, ms = min(groups.items())
        step = recording.steps[-1].step if recording.steps else 0
        return len(recording.steps), Divergence(step, ms[0].topic, "unexpected messages",
                                                f"{len(ms)} at t = {(t_ns - EPOCH_NS) / 1e9:g} s",
                                                "none (no step at that time)"), env
    return len(recording.steps), None, env


def verify(recording: Recording) -> VerifyResult:
    """Check the recording's integrity, re-simulate it and compare; see the module docstring."""
    problems = list(recording.problems)
    if not recording.steps:
        problems.append("no steps recorded: nothing to re-simulate")
    n, div, env = _resimulate(recording)
    notes = []
    end = recording.end
    if div is None and end is not None and recording.steps:
        last = recording.steps[-1].step
        if end.ended and env.agents:
            div = Divergence(last, "episode", "episode end", "ended", "still running")
        elif not end.ended:
            notes.append(f"the episode was stopped at step {last} before its end (max_steps "
                         f"{recording.header.max_steps})")
    return VerifyResult(n, div, recording.truncated, tuple(problems), tuple(notes))


def verify_recording(path) -> VerifyResult:
    return verify(read_recording(path))
