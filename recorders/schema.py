"""The project's own MCAP messages and the codecs between them and ``twin.records``.

Two protobuf messages are defined here at import time (no ``protoc`` step), in the
package ``bordertwin``:

* ``bordertwin.StepState`` on topic ``/bordertwin/state``: one per step, every field
  of :class:`twin.records.StepRecord` (arrays flattened row-major, shapes implied by
  the drone/intruder/alert counts), its events, and the truth coverage grid as the
  cells seen in this step (``seen_cells``: little-endian int32 (start, length)
  pairs of runs of consecutive flat row-major indices of the cells whose last-seen
  time became this step's time; the grid of any step is rebuilt exactly by
  :class:`CoverageReplay`). It is what ``verify``
  re-simulates from and what ``replay`` rebuilds everything else from.
* ``bordertwin.Metrics`` on topic ``/bordertwin/metrics``: per-step scalars for plots.

Both are ordinary protobuf schemas in the file, so Foxglove and any MCAP reader
decode them. The :class:`twin.records.EpisodeHeader` travels as JSON in the MCAP
metadata record (see :func:`header_to_json`); floats survive both exactly.
"""

from __future__ import annotations

import dataclasses
import json

import cv2
import numpy as np
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

from twin.records import NEVER_S, EpisodeHeader, Event, StepRecord

STATE_TOPIC = "/bordertwin/state"
METRICS_TOPIC = "/bordertwin/metrics"

# StepRecord arrays: (field, protobuf type, numpy dtype, trailing shape)
ARRAY_FIELDS = (
    ("pos_m", "double", np.float64, (2,)),
    ("vel_mps", "double", np.float64, (2,)),
    ("alt_msl_m", "double", np.float64, ()),
    ("agl_m", "double", np.float64, ()),
    ("battery_wh", "double", np.float64, ()),
    ("energy_used_wh", "double", np.float64, ()),
    ("status", "int32", np.int8, ()),
    ("scanning", "bool", np.bool_, ()),
    ("broadcasting", "bool", np.bool_, ()),
    ("docked", "bool", np.bool_, ()),
    ("jammed", "double", np.float64, ()),
    ("actions", "float", np.float32, (5,)),
    ("rewards", "double", np.float64, ()),
    ("intruder_id", "int64", np.int64, ()),
    ("intruder_xy", "double", np.float64, (2,)),
    ("intruder_kind", "int32", np.int8, ()),
    ("intruder_detected", "bool", np.bool_, ()),
    ("alert_xy", "double", np.float64, (2,)),
    ("alert_drone", "int64", np.int64, ()),
    ("alert_intruder", "int64", np.int64, ()),
    ("alert_first", "bool", np.bool_, ()),
)
# added with the tracker (issue 14): numbered after every older field, so older files still decode
TRACK_FIELDS = (
    ("track_id", "int64", np.int64, ()),
    ("track_xy", "double", np.float64, (2,)),
    ("track_cov", "double", np.float64, (2, 2)),
    ("track_state", "int32", np.int8, ()),
    ("track_intruder", "int64", np.int64, ()),
)
STEP_ARRAYS = ARRAY_FIELDS + TRACK_FIELDS  # every StepRecord array the state message carries
# StepRecord scalars: (field, protobuf type, python type)
SCALAR_FIELDS = (
    ("step", "int64", int),
    ("t_s", "double", float),
    ("coverage_frac", "double", float),
    ("new_cells", "int64", int),
    ("idleness_mean_s", "double", float),
    ("idleness_max_s", "double", float),
)
METRIC_FIELDS = (
    "t_s", "coverage_pct", "idleness_mean_s", "idleness_max_s", "mean_battery_wh", "drones_alive",
    "intruders_in_corridor", "detections_total", "false_alarms_total", "reward_mean", "reward_total",
)

_T = descriptor_pb2.FieldDescriptorProto
_TYPES = {"double": _T.TYPE_DOUBLE, "float": _T.TYPE_FLOAT, "int32": _T.TYPE_INT32,
          "int64": _T.TYPE_INT64, "bool": _T.TYPE_BOOL, "string": _T.TYPE_STRING, "bytes": _T.TYPE_BYTES}


def _message(fdp, name: str, fields) -> None:
    msg = fdp.message_type.add(name=name)
    for number, (fname, ftype, repeated) in enumerate(fields, start=1):
        f = msg.field.add(name=fname, number=number)
        f.label = _T.LABEL_REPEATED if repeated else _T.LABEL_OPTIONAL
        if ftype in _TYPES:
            f.type = _TYPES[ftype]
        else:
            f.type = _T.TYPE_MESSAGE
            f.type_name = f".bordertwin.{ftype}"


def _build_classes():
    fdp = descriptor_pb2.FileDescriptorProto(name="bordertwin/step_state.proto", package="bordertwin",
                                             syntax="proto3")
    _message(fdp, "EventRecord", [("t_s", "double", False), ("kind", "string", False), ("drone", "int32", False),
                                  ("intruder", "int32", False), ("x_m", "double", False),
                                  ("y_m", "double", False), ("text", "string", False),
                                  ("track_ref", "int32", False)])  # track id + 1; 0: none (files before it)
    _message(fdp, "RewardTerm", [("name", "string", False), ("values", "double", True)])
    _message(fdp, "StepState", [
        *[(n, t, False) for n, t, _ in SCALAR_FIELDS],
        *[(n, t, True) for n, t, _, _ in ARRAY_FIELDS],
        ("reward_terms", "RewardTerm", True),
        ("events", "EventRecord", True),
        ("coverage_rows", "int32", False),
        ("coverage_cols", "int32", False),
        ("seen_cells", "bytes", False),
        *[(n, t, True) for n, t, _, _ in TRACK_FIELDS],
    ])
    _message(fdp, "Metrics", [(n, "double", False) for n in METRIC_FIELDS])
    pool = descriptor_pool.DescriptorPool()
    fd = pool.Add(fdp)
    return {name: message_factory.GetMessageClass(fd.message_types_by_name[name])
            for name in ("StepState", "Metrics")}


_CLASSES = _build_classes()
StepState = _CLASSES["StepState"]
Metrics = _CLASSES["Metrics"]


def encode_step(rec: StepRecord) -> bytes:
    """A StepRecord as a serialized ``bordertwin.StepState`` (lossless)."""
    msg = StepState()
    for name, _, _ in SCALAR_FIELDS:
        setattr(msg, name, getattr(rec, name))
    for name, _, _, _ in STEP_ARRAYS:
        getattr(msg, name).extend(np.asarray(getattr(rec, name)).ravel().tolist())
    for name, values in rec.reward_terms.items():
        msg.reward_terms.add(name=name, values=np.asarray(values).tolist())
    for ev in rec.events:
        msg.events.add(t_s=ev.t_s, kind=ev.kind, drone=ev.drone, intruder=ev.intruder, x_m=ev.x_m,
                       y_m=ev.y_m, text=ev.text, track_ref=ev.track + 1)
    grid = rec.coverage_last_seen
    if grid is not None:
        msg.coverage_rows, msg.coverage_cols = grid.shape
        msg.seen_cells = runs_of(np.flatnonzero(grid == np.float32(rec.t_s))).astype("<i4").tobytes()
    return msg.SerializeToString()


def decode_step(msg) -> StepRecord:
    """Rebuild the StepRecord from a decoded ``bordertwin.StepState`` (without the coverage
    grid: that needs the steps before, see :class:`CoverageReplay`)."""
    kw = {name: kind(getattr(msg, name)) for name, _, kind in SCALAR_FIELDS}
    for name, _, dtype, trail in STEP_ARRAYS:
        kw[name] = np.array(getattr(msg, name), dtype=dtype).reshape(-1, *trail)
    kw["reward_terms"] = {t.name: np.array(t.values, dtype=np.float64) for t in msg.reward_terms}
    kw["events"] = tuple(Event(t_s=e.t_s, kind=e.kind, drone=e.drone, intruder=e.intruder, x_m=e.x_m,
                               y_m=e.y_m, text=e.text, track=e.track_ref - 1) for e in msg.events)
    return StepRecord(**kw)


def runs_of(idx: np.ndarray) -> np.ndarray:
    """Sorted flat indices as (start, length) pairs of consecutive runs, flattened."""
    if len(idx) == 0:
        return np.zeros(0, dtype=np.int64)
    brk = np.nonzero(np.diff(idx) != 1)[0]
    starts = idx[np.r_[0, brk + 1]]
    ends = idx[np.r_[brk, len(idx) - 1]]
    return np.column_stack([starts, ends - starts + 1]).ravel()


def cells_of(runs: np.ndarray) -> np.ndarray:
    """Inverse of :func:`runs_of`."""
    starts, lengths = runs[0::2], runs[1::2]
    if len(starts) == 0:
        return np.zeros(0, dtype=np.int64)
    offsets = np.arange(lengths.sum()) - np.repeat(np.cumsum(lengths) - lengths, lengths)
    return np.repeat(starts, lengths) + offsets


def decode_seen_cells(msg) -> tuple[tuple[int, int], np.ndarray] | None:
    """(grid shape, flat indices of the cells seen in this step), or None if not recorded."""
    if not msg.coverage_rows:
        return None
    runs = np.frombuffer(msg.seen_cells, dtype="<i4").astype(np.int64)
    return (msg.coverage_rows, msg.coverage_cols), cells_of(runs)


class CoverageReplay:
    """Rebuilds the truth coverage grid step by step from the recorded seen cells.

    The twin's grid holds, per cell, the time it was last seen (``NEVER_S`` before);
    a step sets the cells it saw to that step's time. So the grid after step k is
    exactly the start grid with each step's seen cells set to its time, in order."""

    def __init__(self, shape: tuple[int, int]):
        self.grid = np.full(shape, np.float32(NEVER_S), dtype=np.float32)

    def apply(self, t_s: float, seen: np.ndarray) -> np.ndarray:
        self.grid.ravel()[seen] = np.float32(t_s)
        return self.grid


def _plain(v):
    if isinstance(v, np.ndarray):
        return {"dtype": str(v.dtype), "shape": list(v.shape), "data": v.ravel().tolist()}
    if isinstance(v, tuple | list):
        return [_plain(x) for x in v]
    return v


def _unplain(v):
    if isinstance(v, dict) and "dtype" in v:
        return np.array(v["data"], dtype=v["dtype"]).reshape(v["shape"])
    if isinstance(v, list):
        return tuple(_unplain(x) for x in v)
    return v


def header_to_json(header: EpisodeHeader) -> str:
    """The EpisodeHeader as JSON (arrays as ``{dtype, shape, data}``), exact for floats."""
    return json.dumps({f.name: _plain(getattr(header, f.name)) for f in dataclasses.fields(header)})


# EpisodeHeader fields a reader relies on: (kind, low, high); "xy" is an (n, 2) array of finite floats
HEADER_CHECKS = {
    "scenario_name": ("str",), "scenario_text": ("str",), "scenario_path": ("str",),
    "seed": ("int", 0, 2**63 - 1), "n_drones": ("int", 1, 5000), "physics_substeps": ("int", 1, 100),
    "max_steps": ("int", 1, 10_000_000), "corridor_cells": ("int", 0, 10**9),
    "control_dt_s": ("float", 1e-6, 60.0), "cell_m": ("float", 1e-6, 1e6), "corridor_area_km2": ("float", 1e-9, 1e9),
    "revisit_window_s": ("float", 1e-6, 1e9), "hover_power_w": ("float", 0.0, 1e9),
    "battery_capacity_wh": ("float", 1e-6, 1e9),
    "border_xy": ("xy",), "base_xy": ("xy",), "jam_center": ("xy",), "decoy_xy": ("xy",), "emitter_xy": ("xy",),
}


def _check_header_field(name: str, v, check: tuple) -> None:
    kind = check[0]
    if kind == "str":
        ok = isinstance(v, str)
    elif kind == "xy":
        a = np.asarray(v) if isinstance(v, np.ndarray) else None
        ok = a is not None and a.dtype.kind in "fi" and a.ndim == 2 and a.shape[1] == 2 and bool(np.isfinite(a).all())
    else:
        number = isinstance(v, int | float) and not isinstance(v, bool) and (kind == "float" or isinstance(v, int))
        ok = number and check[1] <= v <= check[2]
    if not ok:
        raise ValueError(f"field {name} is {str(v)[:40]!r}, not a valid {kind}")


def header_from_json(text: str) -> EpisodeHeader:
    """The EpisodeHeader of :func:`header_to_json`; ValueError naming the field that is missing or
    malformed (wrong type, out of range, arrays of the wrong shape)."""
    data = json.loads(text)
    if not isinstance(data, dict):
        raise ValueError("not a JSON object")
    names = {f.name for f in dataclasses.fields(EpisodeHeader)}
    kw = {k: _unplain(v) for k, v in data.items() if k in names}
    for name, check in HEADER_CHECKS.items():
        _check_header_field(name, kw.get(name), check)
    if "match_radius_m" in kw:  # recorded since the tracker (issue 14); older files go without
        _check_header_field("match_radius_m", kw["match_radius_m"], ("float", 1e-6, 1e9))
    if "fov_deg" in kw:  # recorded since the miss anatomy (2026-12-17); older files go without
        _check_header_field("fov_deg", kw["fov_deg"], ("float", 1.0, 170.0))
    bounds = np.asarray(kw.get("bounds_m"), dtype=object)
    if bounds.shape != (4,) or not all(isinstance(b, int | float) and np.isfinite(b) for b in bounds):
        raise ValueError("field bounds_m is not 4 finite numbers")
    if not (bounds[2] > bounds[0] and bounds[3] > bounds[1]) or np.asarray(kw["border_xy"]).ndim != 2:
        raise ValueError("field bounds_m or border_xy does not describe a corridor")
    polys = kw.get("no_fly_polygons")
    if not isinstance(polys, tuple) or not all(isinstance(q, np.ndarray) and q.ndim == 2 and q.shape[1:] == (2,)
                                               and q.dtype.kind in "fi" for q in polys):
        raise ValueError("field no_fly_polygons is not a list of (n, 2) arrays")
    radius = np.asarray(kw.get("jam_radius_m"))
    if radius.dtype.kind not in "fi" or radius.ndim != 1 or len(radius) != len(kw["jam_center"]):
        raise ValueError("field jam_radius_m does not match jam_center")
    return EpisodeHeader(**kw)


def event_text(ev: Event) -> str:
    """One line describing an event, as the MCAP log and the Rerun text log show it."""
    parts = [f"t={ev.t_s:.0f}s", ev.kind]
    if ev.drone >= 0:
        parts.append(f"drone_{ev.drone}")
    if ev.intruder >= 0:
        parts.append(f"intruder_{ev.intruder}")
    if ev.track >= 0:
        parts.append(f"track_{ev.track}")
    if np.isfinite(ev.x_m):
        parts.append(f"at ({ev.x_m:.0f}, {ev.y_m:.0f}) m")
    if ev.text:
        parts.append(ev.text)
    return " ".join(parts)


JPEG_QUALITY = 85


def encode_jpeg(frame) -> bytes:
    """JPEG bytes of a camera frame: H x W grey or H x W x 3 RGB uint8 (bytes pass through)."""
    if isinstance(frame, bytes | bytearray):
        return bytes(frame)
    a = np.ascontiguousarray(frame)
    ok, jpg = cv2.imencode(".jpg", a if a.ndim == 2 else cv2.cvtColor(a, cv2.COLOR_RGB2BGR),
                           [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
    if not ok:
        raise ValueError(f"camera frame of shape {a.shape} could not be JPEG-encoded")
    return jpg.tobytes()
