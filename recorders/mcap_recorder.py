"""``McapRecorder``: one episode to one MCAP file, readable by Foxglove and by ``replay``.

    rec = McapRecorder("runs/x/episode_0000.mcap", metadata={"policy": "random"})
    env.add_listener(rec)
    ... fly the episode ...
    rec.close()          # or env.close(); writes the summary and footer

File layout (zstd chunks, Foxglove protobuf schemas; log times are simulation time,
``EPOCH_NS`` + t_s, never wall clock):

* metadata record ``bordertwin``: ``scenario_name``, ``scenario_text`` (the file as
  written), ``scenario_resolved`` (JSON of ``twin.config.scenario_to_dict``, overrides
  included), ``seed``, ``policy``, ``checkpoint_hash``, ``bordertwin_version``,
  ``header`` (the EpisodeHeader as JSON), ``epoch_ns``. Written first, so a
  truncated file still has it.
* ``/scene`` ``foxglove.SceneUpdate``: entity ``map`` once (border, bases, no-fly and
  jamming zones, decoys, emitters), then each step ``drones`` (spheres at altitude
  MSL; blue cruising, green scanning, grey docked),
  ``intruders`` (red cubes, orange once detected) and ``alerts`` (yellow true,
  magenta false).
* ``/tracks`` ``foxglove.SceneUpdate``: one entity ``track_<id>`` per live track of the step
  (``StepRecord.track_*``): a sphere at its estimated position coloured by state (cyan
  tentative, lime confirmed), its 2-sigma covariance ellipse as a line loop and a text
  label; metadata ``state`` and ``intruder`` (the truth match, for analysts: not known
  live). A track that is no longer listed is deleted (``SceneEntityDeletion`` by id) in
  the step it ends. Written only in steps with a live or an ending track.
* ``/drones/drone_<i>/image`` ``foxglove.CompressedImage`` (JPEG): with ``images=True``
  the recorder sets ``wants_camera_frames`` and writes the step record's
  ``camera_frames`` (drone index -> H x W grey or H x W x 3 RGB uint8, or JPEG
  bytes) when the twin's camera sensor produced any.
* ``/events`` ``foxglove.Log``: one per ``twin.records.Event``.
* ``/bordertwin/metrics`` and ``/bordertwin/state``: see ``recorders.schema``; the
  state carries the cells seen each step, from which readers rebuild the truth
  coverage grid of every step.

Every message's ``sequence`` counts 1, 2, ... per channel; ``close`` writes the episode-end
metadata record ``bordertwin.end`` (step and message counts, sha256 digest; see
``recorders.integrity``). A recorder killed mid-episode leaves a file without summary and
without that record (*incomplete*); readers keep every complete chunk (``replay.reader``).
The file is flushed after every finished chunk.
If the same recorder sees a second ``on_reset`` it closes the first file and writes
the next episode to ``<stem>-1.mcap``, ``<stem>-2.mcap``, ...
"""

from __future__ import annotations

import functools
import importlib.metadata
import re
from pathlib import Path

import numpy as np
from foxglove_schemas_protobuf.Color_pb2 import Color
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.KeyValuePair_pb2 import KeyValuePair
from foxglove_schemas_protobuf.LinePrimitive_pb2 import LinePrimitive
from foxglove_schemas_protobuf.Log_pb2 import Log
from foxglove_schemas_protobuf.Point3_pb2 import Point3
from foxglove_schemas_protobuf.Pose_pb2 import Pose
from foxglove_schemas_protobuf.Quaternion_pb2 import Quaternion
from foxglove_schemas_protobuf.SceneEntity_pb2 import SceneEntity
from foxglove_schemas_protobuf.SceneEntityDeletion_pb2 import SceneEntityDeletion
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from foxglove_schemas_protobuf.SpherePrimitive_pb2 import SpherePrimitive
from foxglove_schemas_protobuf.TextPrimitive_pb2 import TextPrimitive
from foxglove_schemas_protobuf.Vector3_pb2 import Vector3
from mcap.writer import CompressionType, Writer
from mcap_protobuf.schema import register_schema

from recorders.integrity import END_METADATA_NAME, Digest, end_record
from recorders.schema import (
    METRICS_TOPIC,
    STATE_TOPIC,
    Metrics,
    StepState,
    encode_jpeg,
    encode_step,
    event_text,
    header_to_json,
)
from recorders.wire import PackedItems, field_record
from twin.records import ACTIVE, TRACK_STATES, EpisodeHeader, StepRecord

EPOCH_NS = 1_767_225_600 * 10**9  # 2026-01-01T00:00:00Z, time zero of every episode
METADATA_NAME = "bordertwin"
SCENE_TOPIC = "/scene"
TRACKS_TOPIC = "/tracks"
EVENTS_TOPIC = "/events"
FRAME = "world"
LEVELS = {"failure": Log.ERROR, "crash": Log.ERROR, "battery_empty": Log.ERROR, "false_alarm": Log.WARNING,
          "comms_loss": Log.WARNING, "jam_enter": Log.WARNING, "no_fly_enter": Log.WARNING,
          "landed_out": Log.ERROR, "wind_warning": Log.WARNING, "failsafe_return": Log.WARNING,
          "failsafe_land": Log.WARNING, "failsafe_hold": Log.WARNING, "link_lost": Log.WARNING,
          "geofence": Log.WARNING, "battery_low": Log.WARNING, "detection": Log.INFO, "spawn": Log.INFO}
DRONE_SIZE_M = 25.0  # drawn size, far larger than a real drone so it shows on a 5 km map
INTRUDER_SIZE_M = 20.0
TRACK_SIZE_M = 15.0  # drawn marker of a track
TRACK_SIGMA = 2.0  # the ellipse drawn: this many standard deviations
ELLIPSE_POINTS = 24  # points of the drawn ellipse (a multiple of 4: the axes' ends are among them)
TRACK_RGBA = {"tentative": (0.0, 0.85, 1.0, 0.8), "confirmed": (0.7, 1.0, 0.0, 1.0),
              "lost": (0.5, 0.5, 0.5, 0.6), "rejected": (0.35, 0.35, 0.35, 0.6)}  # by TRACK_STATES name


def _version() -> str:
    try:
        return importlib.metadata.version("bordertwin")
    except importlib.metadata.PackageNotFoundError:
        return "unknown"


def sim_ns(t_s: float) -> int:
    """Simulation time in ns since the fixed epoch."""
    return EPOCH_NS + int(round(t_s * 1e9))


def _rgba(c, r, g, b, a=1.0):
    c.r, c.g, c.b, c.a = r, g, b, a


STATE_RGB = {"cruise": (0.2, 0.4, 1.0), "scan": (0.1, 0.8, 0.2), "dock": (0.5, 0.5, 0.5)}
_SPHERES = PackedItems(SceneEntity, "spheres", SpherePrimitive(
    pose=Pose(position=Vector3(x=1.0e9 + 1, y=1.0e9 + 2, z=1.0e9 + 3), orientation=Quaternion(w=1.0)),
    size=Vector3(x=DRONE_SIZE_M, y=DRONE_SIZE_M, z=DRONE_SIZE_M), color=Color(r=1e9 + 4, g=1e9 + 5, b=1e9 + 6, a=1.0)),
    {"x": 1.0e9 + 1, "y": 1.0e9 + 2, "z": 1.0e9 + 3, "r": 1e9 + 4, "g": 1e9 + 5, "b": 1e9 + 6})


_S = 1.0e9  # sentinels of the packed track templates (recorders.wire)
_RGBA_SENTINELS = {"r": _S + 3, "g": _S + 4, "b": _S + 5, "a": _S + 6}
_SENTINEL_COLOR = Color(**_RGBA_SENTINELS)


def _at(x: float, y: float, z: float) -> Pose:
    return Pose(position=Vector3(x=x, y=y, z=z), orientation=Quaternion(w=1.0))


_TRACK_SPHERE = PackedItems(SceneEntity, "spheres", SpherePrimitive(
    pose=_at(_S + 1, _S + 2, TRACK_SIZE_M / 2), size=Vector3(x=TRACK_SIZE_M, y=TRACK_SIZE_M, z=TRACK_SIZE_M),
    color=_SENTINEL_COLOR), {"x": _S + 1, "y": _S + 2, **_RGBA_SENTINELS})
_TRACK_LOOP = PackedItems(SceneEntity, "lines", LinePrimitive(
    type=LinePrimitive.LINE_LOOP, thickness=2.0, scale_invariant=True, color=_SENTINEL_COLOR,
    points=[Point3(x=_S + 10 + 2 * k, y=_S + 11 + 2 * k, z=1.0) for k in range(ELLIPSE_POINTS)]),
    {**{f"{c}{k}": _S + 10 + 2 * k + (c == "y") for k in range(ELLIPSE_POINTS) for c in "xy"}, **_RGBA_SENTINELS})
_LOOP_BYTES = np.concatenate([_TRACK_LOOP.dtype.fields[f"{c}{k}"][1] + np.arange(8)
                              for k in range(ELLIPSE_POINTS) for c in "xy"])  # where the points' doubles are
_TEXT = TextPrimitive(pose=_at(_S + 1, _S + 2, 2 * TRACK_SIZE_M), billboard=True, font_size=14.0, scale_invariant=True,
                      color=_SENTINEL_COLOR)
_TRACK_TEXT = PackedItems(SceneEntity, "texts", _TEXT, {"x": _S + 1, "y": _S + 2, **_RGBA_SENTINELS})
_TEXT_PREFIX = len(SceneEntity(texts=[_TEXT]).SerializeToString()) - len(_TEXT.SerializeToString())
_STATE_META = {name: field_record(6, KeyValuePair(key="state", value=name).SerializeToString())
               for name in TRACK_STATES}
_INTRUDER_META = {-1: field_record(6, KeyValuePair(key="intruder", value="none").SerializeToString())}


@functools.cache
def _unit_circle(n: int) -> np.ndarray:
    phase = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
    return np.stack([np.cos(phase), np.sin(phase)])  # (2, n)


def track_ellipses(cov: np.ndarray, sigma: float = TRACK_SIGMA,
                   n: int = ELLIPSE_POINTS) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The ``sigma`` ellipses of (T, 2, 2) position covariances: semi-axes (T, 2) m, major first; the
    major axis' angle from +x (T,) rad in [-pi/2, pi/2); and the outline (T, n, 2) relative to the
    centre, starting at the major axis' end, counter-clockwise. A non-finite covariance draws as a point.
    Closed form of the symmetric 2 x 2 eigenproblem (no per-matrix LAPACK call)."""
    c = np.asarray(cov, dtype=np.float64).reshape(-1, 4)
    if not np.isfinite(c).all():
        c = np.where(np.isfinite(c).all(axis=1, keepdims=True), c, 0.0)
    a, b, d = c[:, 0], 0.5 * (c[:, 1] + c[:, 2]), c[:, 3]
    mid, half = 0.5 * (a + d), np.hypot(0.5 * (a - d), b)
    semi = sigma * np.sqrt(np.maximum(np.column_stack([mid + half, mid - half]), 0.0))
    angle = (0.5 * np.arctan2(2 * b, a - d) + np.pi / 2) % np.pi - np.pi / 2  # an axis: modulo 180 deg
    ca, sa = np.cos(angle), np.sin(angle)
    axes = np.column_stack([semi[:, 0] * ca, -semi[:, 1] * sa, semi[:, 0] * sa, semi[:, 1] * ca]).reshape(-1, 2, 2)
    return semi, angle, (axes @ _unit_circle(n)).transpose(0, 2, 1)


def track_state_name(state: int) -> str:
    """The name of a ``StepRecord.track_state`` value (the number itself if out of range)."""
    return TRACK_STATES[state] if 0 <= state < len(TRACK_STATES) else str(state)


def track_label(tid: int, state: int) -> str:
    return f"track_{tid} {track_state_name(state)}"


def _short_field(number: int, data: bytes) -> bytes:
    """:func:`recorders.wire.field_record` without its general varints, for a field number below 16."""
    return bytes((number << 3 | 2, len(data))) + data if len(data) < 128 else field_record(number, data)


def track_entities(rec: StepRecord, t_ns: int) -> bytes:
    """The live tracks of a step as ``SceneUpdate.entities`` records: entity ``track_<id>`` with metadata
    ``state`` and ``intruder``, a sphere, the ellipse as a line loop and a text label. The primitives are
    packed with numpy for all tracks at once (recorders.wire); per track only the strings are Python."""
    ids, states = np.asarray(rec.track_id).tolist(), np.asarray(rec.track_state).tolist()
    xy = np.asarray(rec.track_xy, dtype=np.float64).reshape(-1, 2)
    loops = track_ellipses(rec.track_cov)[2] + xy[:, None, :]
    rgba = np.array([TRACK_RGBA.get(track_state_name(st), (1.0, 1.0, 1.0, 1.0)) for st in states]).reshape(-1, 4)
    color = {c: rgba[:, k] for k, c in enumerate("rgba")}
    spheres = _TRACK_SPHERE.encode(x=xy[:, 0], y=xy[:, 1], **color)
    lines = np.frombuffer(bytearray(_TRACK_LOOP.encode(**color)), dtype=np.uint8).reshape(len(ids), -1)
    lines[:, _LOOP_BYTES] = np.ascontiguousarray(loops, dtype="<f8").reshape(len(ids), -1).view(np.uint8)
    lines = lines.tobytes()
    texts = _TRACK_TEXT.encode(x=xy[:, 0], y=xy[:, 1], **color)
    ns, nl, nt = (len(b) // max(len(ids), 1) for b in (spheres, lines, texts))
    common = SceneEntity(frame_id=FRAME)
    common.timestamp.FromNanoseconds(t_ns)
    head = common.SerializeToString()
    out = []
    for k, (tid, st, match) in enumerate(zip(ids, states, np.asarray(rec.track_intruder).tolist(), strict=True)):
        name = track_state_name(st)
        meta = _STATE_META.get(name) or _short_field(6, KeyValuePair(key="state", value=name).SerializeToString())
        intruder = _INTRUDER_META.get(match) or _short_field(6, KeyValuePair(key="intruder",
                                                                             value=str(match)).SerializeToString())
        text = texts[k * nt + _TEXT_PREFIX:(k + 1) * nt] + _short_field(6, f"track_{tid} {name}".encode())
        entity = (head + _short_field(3, f"track_{tid}".encode()) + meta + intruder
                  + spheres[k * ns:(k + 1) * ns] + lines[k * nl:(k + 1) * nl] + _short_field(13, text))
        out.append(field_record(2, entity))
    return b"".join(out)


def image_topic(drone: int) -> str:
    return f"/drones/drone_{drone}/image"


TOPIC_CLASSES = {SCENE_TOPIC: SceneUpdate, TRACKS_TOPIC: SceneUpdate, EVENTS_TOPIC: Log, METRICS_TOPIC: Metrics,
                 STATE_TOPIC: StepState}
IMAGE_TOPIC_RE = re.compile(r"/drones/drone_(\d+)/image")


def topic_class(topic: str):
    """The protobuf class of a topic the recorder writes, or None for a topic it never writes."""
    if IMAGE_TOPIC_RE.fullmatch(topic):
        return CompressedImage
    return TOPIC_CLASSES.get(topic)


class EpisodeEncoder:
    """The messages of an episode, (topic, protobuf class, serialized bytes, log time ns), in write
    order: what :class:`McapRecorder` writes and what ``replay.verify`` re-creates to compare."""

    def __init__(self, images: bool = True):
        self.images = images

    def start(self, header: EpisodeHeader) -> list[tuple]:
        self._detections = self._false_alarms = 0
        self._tracks: list[int] = []  # ids of the live tracks drawn in the last step
        return [(SCENE_TOPIC, SceneUpdate, self._static_scene(header).SerializeToString(), EPOCH_NS)]

    def step(self, rec: StepRecord) -> list[tuple]:
        t_ns = sim_ns(rec.t_s)
        out = [(STATE_TOPIC, StepState, encode_step(rec), t_ns),
               (SCENE_TOPIC, SceneUpdate, self._scene(rec, t_ns), t_ns),
               (METRICS_TOPIC, Metrics, self._metrics(rec).SerializeToString(), t_ns)]
        tracks = self._track_scene(rec, t_ns)
        if tracks is not None:
            out.append((TRACKS_TOPIC, SceneUpdate, tracks, t_ns))
        for ev in rec.events:
            log = Log(level=LEVELS.get(ev.kind, Log.INFO), message=event_text(ev), name=ev.kind, file="twin")
            log.timestamp.FromNanoseconds(sim_ns(ev.t_s))
            out.append((EVENTS_TOPIC, Log, log.SerializeToString(), t_ns))
        frames = getattr(rec, "camera_frames", None)
        if self.images and frames:
            for i, frame in frames.items():
                img = CompressedImage(frame_id=f"drone_{i}_camera", format="jpeg", data=encode_jpeg(frame))
                img.timestamp.FromNanoseconds(t_ns)
                out.append((image_topic(i), CompressedImage, img.SerializeToString(), t_ns))
        return out

    def _metrics(self, rec: StepRecord) -> Metrics:
        alive = rec.status == ACTIVE
        self._detections += int(rec.alert_first.sum())
        self._false_alarms += int((rec.alert_intruder < 0).sum())
        return Metrics(t_s=rec.t_s, coverage_pct=100.0 * rec.coverage_frac, idleness_mean_s=rec.idleness_mean_s,
                       idleness_max_s=rec.idleness_max_s,
                       mean_battery_wh=float(rec.battery_wh[alive].mean()) if alive.any() else 0.0,
                       drones_alive=float(alive.sum()), intruders_in_corridor=float(len(rec.intruder_id)),
                       detections_total=float(self._detections), false_alarms_total=float(self._false_alarms),
                       reward_mean=float(rec.rewards[alive].mean()) if alive.any() else 0.0,
                       reward_total=float(rec.rewards.sum()))

    def _scene(self, rec: StepRecord, t_ns: int) -> bytes:
        """The step's SceneUpdate, serialized; the drone entity is packed with numpy (recorders.wire)."""
        alive = rec.status == ACTIVE
        pos, alt = rec.pos_m[alive], rec.alt_msl_m[alive]
        color = np.where(rec.docked[alive, None], STATE_RGB["dock"],
                         np.where(rec.scanning[alive, None], STATE_RGB["scan"], STATE_RGB["cruise"]))
        drones = SceneEntity(id="drones", frame_id=FRAME)
        drones.timestamp.FromNanoseconds(t_ns)
        entity = drones.SerializeToString() + _SPHERES.encode(x=pos[:, 0], y=pos[:, 1], z=alt, r=color[:, 0],
                                                              g=color[:, 1], b=color[:, 2])
        up = SceneUpdate()
        e = up.entities.add(id="intruders", frame_id=FRAME)
        e.timestamp.FromNanoseconds(t_ns)
        for (x, y), det in zip(rec.intruder_xy.tolist(), rec.intruder_detected.tolist(), strict=True):
            c = e.cubes.add()
            c.pose.position.x, c.pose.position.y, c.pose.position.z = x, y, INTRUDER_SIZE_M / 2
            c.pose.orientation.w = 1.0
            c.size.x = c.size.y = c.size.z = INTRUDER_SIZE_M
            _rgba(c.color, *((1.0, 0.6, 0.0) if det else (0.9, 0.1, 0.1)))
        e = up.entities.add(id="alerts", frame_id=FRAME)
        e.timestamp.FromNanoseconds(t_ns)
        for (x, y), j in zip(rec.alert_xy.tolist(), rec.alert_intruder.tolist(), strict=True):
            s = e.spheres.add()
            s.pose.position.x, s.pose.position.y, s.pose.position.z = x, y, 5.0
            s.pose.orientation.w = 1.0
            s.size.x = s.size.y = s.size.z = 40.0
            _rgba(s.color, *((1.0, 1.0, 0.0, 0.6) if j >= 0 else (1.0, 0.0, 1.0, 0.6)))
        return field_record(2, entity) + up.SerializeToString()

    def _track_scene(self, rec: StepRecord, t_ns: int) -> bytes | None:
        """The step's tracks SceneUpdate, serialized (None when no track is live or ends): deletions of the
        tracks gone since the last step, then one entity per live track."""
        ids = np.asarray(rec.track_id).tolist()
        live = set(ids)
        gone = [k for k in self._tracks if k not in live]
        self._tracks = ids
        if not ids and not gone:
            return None
        up = SceneUpdate()
        for k in gone:
            d = up.deletions.add(type=SceneEntityDeletion.MATCHING_ID, id=f"track_{k}")
            d.timestamp.FromNanoseconds(t_ns)
        return up.SerializeToString() + (track_entities(rec, t_ns) if ids else b"")

    def _static_scene(self, h: EpisodeHeader) -> SceneUpdate:
        up = SceneUpdate()
        e = up.entities.add(id="map", frame_id=FRAME)
        e.timestamp.FromNanoseconds(EPOCH_NS)

        def line(points, kind, rgba, thickness=2.0):
            ln = e.lines.add(type=kind, thickness=thickness, scale_invariant=True)
            _rgba(ln.color, *rgba)
            for x, y in np.asarray(points).tolist():
                p = ln.points.add()
                p.x, p.y = x, y

        line(h.border_xy, 0, (1.0, 1.0, 1.0, 1.0), 3.0)
        for poly in h.no_fly_polygons:
            line(poly, 1, (1.0, 0.2, 0.2, 1.0))
        ang = np.linspace(0, 2 * np.pi, 48, endpoint=False)
        for c, r in zip(h.jam_center, h.jam_radius_m, strict=True):
            line(c + r * np.stack([np.cos(ang), np.sin(ang)], 1), 1, (0.7, 0.3, 1.0, 1.0))
        for x, y in h.base_xy.tolist():
            cy = e.cylinders.add()
            cy.pose.position.x, cy.pose.position.y, cy.pose.position.z = x, y, 2.0
            cy.pose.orientation.w = 1.0
            cy.size.x = cy.size.y = 60.0
            cy.size.z = 4.0
            _rgba(cy.color, 0.9, 0.9, 0.2)
        for pts, rgba in ((h.decoy_xy, (0.6, 0.6, 0.6, 1.0)), (h.emitter_xy, (0.7, 0.3, 1.0, 1.0))):
            for x, y in np.asarray(pts).reshape(-1, 2).tolist():
                c = e.cubes.add()
                c.pose.position.x, c.pose.position.y, c.pose.position.z = x, y, 5.0
                c.pose.orientation.w = 1.0
                c.size.x = c.size.y = c.size.z = 10.0
                _rgba(c.color, *rgba)
        return up


class McapRecorder:
    """Env listener writing one MCAP file per episode."""

    def __init__(self, path: str | Path, *, metadata: dict[str, str] | None = None, images: bool = True,
                 chunk_size: int = 256 * 1024):
        self.path = Path(path)  # file of the first episode
        self.metadata = dict(metadata or {})  # extra metadata: policy, checkpoint_hash, scenario_resolved...
        self.images = images  # write camera frames when records carry them
        self.wants_camera_frames = images  # ask the env for them (camera sensor only)
        self.chunk_size = chunk_size  # bytes of messages per zstd chunk (what a hard kill can lose)
        self.wants_coverage_grid = True  # record the cells seen each step (needs the env's grid)
        self.paths: list[Path] = []  # every file written, in order
        self._writer: Writer | None = None

    def on_reset(self, header: EpisodeHeader) -> None:
        self.close()
        k = len(self.paths)
        path = self.path if k == 0 else self.path.with_name(f"{self.path.stem}-{k}{self.path.suffix}")
        path.parent.mkdir(parents=True, exist_ok=True)
        self.paths.append(path)
        self._file = open(path, "wb")  # noqa: SIM115 - closed in close()
        self._writer = w = Writer(self._file, chunk_size=self.chunk_size, compression=CompressionType.ZSTD)
        w.start(profile="", library="bordertwin")
        meta = {"scenario_name": header.scenario_name, "scenario_text": header.scenario_text,
                "scenario_path": header.scenario_path, "seed": str(header.seed),
                "bordertwin_version": _version(), "epoch_ns": str(EPOCH_NS),
                "header": header_to_json(header), "policy": "", "checkpoint_hash": ""}
        meta.update({k: str(v) for k, v in self.metadata.items()})
        w.add_metadata(METADATA_NAME, meta)
        self._file.flush()
        self._channels: dict[str, int] = {}
        self._schemas: dict[str, int] = {}
        self._counts: dict[str, int] = {}
        self._digest = Digest(meta)
        self._header = header
        self._steps, self._ended = 0, False
        self._encoder = EpisodeEncoder(self.images)
        self._pos = self._file.tell()
        self._write_all(self._encoder.start(header))

    def _channel(self, topic: str, cls) -> int:
        ch = self._channels.get(topic)
        if ch is None:
            name = cls.DESCRIPTOR.full_name
            if name not in self._schemas:
                self._schemas[name] = register_schema(self._writer, cls)
            ch = self._channels[topic] = self._writer.register_channel(topic, "protobuf", self._schemas[name])
        return ch

    def _write_all(self, messages) -> None:
        for topic, cls, data, t_ns in messages:
            seq = self._counts[topic] = self._counts.get(topic, 0) + 1
            self._writer.add_message(self._channel(topic, cls), log_time=t_ns, data=data, publish_time=t_ns,
                                     sequence=seq)
            self._digest.add(topic, seq, t_ns, data)

    def on_step(self, rec: StepRecord) -> None:
        if self._writer is None:
            return
        self._write_all(self._encoder.step(rec))
        self._steps += 1
        self._ended = rec.step >= self._header.max_steps or not (rec.status == ACTIVE).any()
        pos = self._file.tell()
        if pos != self._pos:  # a chunk was written: make it durable
            self._file.flush()
            self._pos = pos

    def close(self) -> None:
        """Finish the current file (summary, footer); safe to call twice."""
        if self._writer is not None:
            self._writer.add_metadata(END_METADATA_NAME, end_record(self._steps, self._ended, self._counts,
                                                                   self._digest))
            self._writer.finish()
            self._file.close()
            self._writer = None

    on_close = close

