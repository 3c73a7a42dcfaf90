"""``RerunRecorder``: an episode as a Rerun recording, saved to ``.rrd`` and/or streamed live.

    rec = RerunRecorder("runs/x/episode_0000.rrd")           # file
    rec = RerunRecorder(None, live="spawn")                  # live viewer ("connect": running one)
    env.add_listener(rec); ...; rec.close()

Entity tree (z up, metres, map frame of ``twin``):

* ``world/map/...`` static: ``border``, ``no_fly``, ``jamming`` (circles), ``bases``,
  ``decoys``, ``emitters``;
* ``world/drones/drone_<i>``: pose at altitude (``Transform3D`` translation each step)
  with a marker point coloured by state (blue cruising, green scanning, grey docked,
  red lost); ``world/drones/drone_<i>/camera``: a downward pinhole (its frustum) and
  the camera image when the step record carries ``camera_frames``;
* ``world/intruders`` (red, orange once detected), ``world/alerts`` (yellow true,
  magenta false);
* ``world/tracks/track_<id>``: each live track (``StepRecord.track_*``): a marker at its
  estimated position coloured by state (cyan tentative, lime confirmed) and labelled
  ``track_<id> <state>``, with children ``ellipse`` (the 2-sigma covariance ellipse) and
  ``history`` (its path so far, the last ``TRACK_HISTORY`` positions); a recursive
  ``Clear`` in the step a track is no longer listed removes all three;
* ``coverage/staleness``: the truth coverage staleness (time since seen / revisit
  window, 0 fresh .. 1 stale, north up) every ``heatmap_every`` steps;
* ``plots/coverage_pct``, ``plots/mean_battery_wh``, ``plots/detections``,
  ``plots/reward``, ``plots/drones_alive``;
* ``events``: a text log of every ``twin.records.Event``.

Timelines: ``step`` (sequence) and ``sim_time`` (duration, simulation seconds).
Steps are buffered and sent with ``send_columns`` every ``flush_every`` steps (one
call per entity and flush, never one per drone and step). The default blueprint
puts the 3D map beside the plots and event log, with a tab for the coverage
heatmap and the first cameras.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
import rerun as rr
import rerun.blueprint as rrb
from rerun.components import LineStrip3DBatch
from rerun.encodings import Vec3DBatch

from recorders.mcap_recorder import TRACK_RGBA, track_ellipses, track_label, track_state_name
from recorders.schema import encode_jpeg, event_text
from twin.records import ACTIVE, EpisodeHeader, StepRecord

STATE_COLORS = {"cruise": (50, 100, 255), "scan": (30, 200, 60), "dock": (128, 128, 128), "lost": (230, 30, 30)}
EVENT_LEVELS = {"failure": "ERROR", "crash": "ERROR", "battery_empty": "ERROR", "false_alarm": "WARN",
                "comms_loss": "WARN", "jam_enter": "WARN", "no_fly_enter": "WARN"}
CAMERA_GRID = 4  # cameras shown in the blueprint's camera tab
PLOTS = ("coverage_pct", "mean_battery_wh", "detections", "reward", "drones_alive")
HEATMAP_EVERY = 10  # steps between coverage heatmaps
TRACK_COLORS = {name: tuple(round(255 * c) for c in rgba[:3]) for name, rgba in TRACK_RGBA.items()}
TRACK_HISTORY = 300  # positions of a track's path drawn (the latest): bounds the data per step
_STRIPS_TYPE = LineStrip3DBatch([np.zeros((2, 3))]).as_arrow_array().type  # a track's paths go in as one array


def _history_strips(before: np.ndarray | None, xyz: np.ndarray) -> tuple[pa.Array, np.ndarray]:
    """A track's path at each of its new positions ``xyz`` (m, 3): the strips (the latest
    ``TRACK_HISTORY`` points up to and including each), as one Arrow list array, and the points to
    keep for the next flush."""
    path = xyz if before is None else np.concatenate([before, xyz])
    stop = np.arange(len(path) - len(xyz), len(path)) + 1
    start = np.maximum(stop - TRACK_HISTORY, 0)
    lengths = stop - start
    offsets = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int32)
    flat = np.arange(offsets[-1]) - np.repeat(offsets[:-1], lengths) + np.repeat(start, lengths)
    points = Vec3DBatch(path[flat].astype(np.float32)).as_arrow_array()
    return pa.ListArray.from_arrays(pa.array(offsets), points, type=_STRIPS_TYPE), path[-TRACK_HISTORY:]


def blueprint(n_drones: int) -> rrb.Blueprint:
    cams = [rrb.Spatial2DView(origin=f"world/drones/drone_{i}/camera", name=f"drone_{i}")
            for i in range(min(n_drones, CAMERA_GRID))]
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Tabs(rrb.Spatial3DView(origin="world", name="map"),
                     rrb.Spatial2DView(origin="coverage", name="coverage staleness"),
                     rrb.Grid(*cams, name="cameras")),
            rrb.Vertical(rrb.Grid(*[rrb.TimeSeriesView(origin=f"plots/{p}", name=p) for p in PLOTS], grid_columns=2),
                         rrb.TextLogView(origin="events", name="events"), row_shares=[3, 2]),
            column_shares=[3, 2],
        ),
        collapse_panels=True,
    )


class RerunRecorder:
    """Env listener logging one episode to Rerun."""

    def __init__(self, rrd_path: str | Path | None = None, *, live: str | None = None, images: bool = True,
                 name: str = "bordertwin", heatmap_every: int = HEATMAP_EVERY, flush_every: int | None = None,
                 camera_fov_deg: float = 70.0, camera_px: int = 128):
        if rrd_path is None and live is None:
            raise ValueError("RerunRecorder needs an rrd_path, live='spawn'|'connect', or both")
        self.rrd_path = Path(rrd_path) if rrd_path is not None else None  # .rrd file to write
        self.live = live  # None, "spawn" (start a viewer) or "connect" (to a running one)
        self.images = images  # log camera frames when records carry them
        self.wants_camera_frames = images  # ask the env for them (camera sensor only)
        self.name = name  # recording name shown in the viewer
        self.heatmap_every = heatmap_every  # steps between coverage heatmaps (0: none)
        self.flush_every = flush_every or (10 if live else 200)  # steps buffered per send_columns
        self.camera_fov_deg = camera_fov_deg  # drawn frustum of the nadir camera
        self.camera_px = camera_px  # frame side in pixels (the pinhole's resolution)
        self.stream: rr.RecordingStream | None = None
        self._step = 0

    @property
    def wants_coverage_grid(self) -> bool:
        return self.heatmap_every > 0 and (self._step + 1) % self.heatmap_every == 0

    def on_reset(self, header: EpisodeHeader) -> None:
        self.close()
        self.header = h = header
        self._step = 0
        s = self.stream = rr.RecordingStream("bordertwin", recording_id=f"{h.scenario_name}-seed{h.seed}",
                                             send_properties=True)
        bp = blueprint(h.n_drones)
        sinks = []
        if self.rrd_path is not None:
            self.rrd_path.parent.mkdir(parents=True, exist_ok=True)
            sinks.append(rr.FileSink(str(self.rrd_path)))
        if self.live == "spawn":
            s.spawn(connect=False)
        if self.live in ("spawn", "connect"):
            sinks.append(rr.GrpcSink())
        s.set_sinks(*sinks, default_blueprint=bp)
        s.send_recording_name(self.name)
        self._log_static(h)
        self._buf: list[StepRecord] = []
        self._lost_logged = np.zeros(h.n_drones, dtype=bool)
        self._detections = 0
        self._tracks: set[int] = set()  # ids of the tracks live at the last step flushed
        self._history: dict[int, np.ndarray] = {}  # id -> its positions so far (3D, the latest TRACK_HISTORY)

    def _log_static(self, h: EpisodeHeader) -> None:
        s = self.stream
        s.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)

        def lift(xy, z=0.0):
            xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
            return np.column_stack([xy, np.full(len(xy), z)])

        s.log("world/map/border", rr.LineStrips3D([lift(h.border_xy)], colors=[(255, 255, 255)], radii=[3.0]),
              static=True)
        if h.no_fly_polygons:
            s.log("world/map/no_fly", rr.LineStrips3D([lift(np.vstack([p, p[:1]])) for p in h.no_fly_polygons],
                                                      colors=[(255, 50, 50)], radii=[2.0]), static=True)
        ang = np.linspace(0, 2 * np.pi, 65)
        circle = np.stack([np.cos(ang), np.sin(ang)], 1)
        if len(h.jam_radius_m):
            rings = [lift(c + r * circle) for c, r in zip(h.jam_center, h.jam_radius_m, strict=True)]
            s.log("world/map/jamming", rr.LineStrips3D(rings, colors=[(180, 80, 255)], radii=[2.0]), static=True)
        s.log("world/map/bases", rr.Points3D(lift(h.base_xy), colors=[(230, 230, 50)], radii=[30.0]), static=True)
        for ent, xy, col in (("decoys", h.decoy_xy, (150, 150, 150)), ("emitters", h.emitter_xy, (180, 80, 255))):
            if len(xy):
                s.log(f"world/map/{ent}", rr.Points3D(lift(xy, 2.0), colors=[col], radii=[6.0]), static=True)
        fov = np.deg2rad(self.camera_fov_deg)
        down = rr.Transform3D(rotation=rr.RotationAxisAngle(axis=[1, 0, 0], degrees=180))
        pin = rr.Pinhole(fov_y=fov, aspect_ratio=1.0, width=self.camera_px, height=self.camera_px,
                         image_plane_distance=40.0)
        for i in range(h.n_drones):
            s.log(f"world/drones/drone_{i}/camera", down, pin, static=True)

    def on_step(self, rec: StepRecord) -> None:
        if self.stream is None:
            return
        self._step = rec.step
        self._buf.append(rec)
        frames = getattr(rec, "camera_frames", None)
        heat = self.heatmap_every > 0 and rec.step % self.heatmap_every == 0 and rec.coverage_last_seen is not None
        if (self.images and frames) or heat or rec.events:
            self._set_time(rec)
            if self.images and frames:
                for i, img in frames.items():  # JPEG, as in the MCAP: raw frames made the .rrd 4.6x larger
                    self.stream.log(f"world/drones/drone_{i}/camera",
                                    rr.EncodedImage(contents=encode_jpeg(img), media_type="image/jpeg"))
            if heat:
                self._log_heatmap(rec)
            for ev in rec.events:
                self.stream.log("events", rr.TextLog(event_text(ev), level=EVENT_LEVELS.get(ev.kind, "INFO")))
        if len(self._buf) >= self.flush_every:
            self._flush()

    def _set_time(self, rec: StepRecord) -> None:
        self.stream.set_time("step", sequence=rec.step)
        self.stream.set_time("sim_time", duration=rec.t_s)

    def _log_heatmap(self, rec: StepRecord) -> None:
        stale = np.clip((rec.t_s - rec.coverage_last_seen) / self.header.revisit_window_s, 0.0, 1.0)
        rgb = np.empty(stale.shape + (3,), dtype=np.uint8)  # fresh green -> stale dark red
        rgb[..., 0] = (60 + 160 * stale).astype(np.uint8)
        rgb[..., 1] = (200 * (1 - stale)).astype(np.uint8)
        rgb[..., 2] = 40
        self.stream.log("coverage/staleness", rr.Image(rgb[::-1]))

    def _flush(self) -> None:
        buf, self._buf = self._buf, []
        if not buf:
            return
        s = self.stream
        steps = np.array([r.step for r in buf])
        times = np.array([r.t_s for r in buf])

        def idx(mask=None):
            m = slice(None) if mask is None else mask
            return [rr.TimeColumn("step", sequence=steps[m]), rr.TimeColumn("sim_time", duration=times[m])]

        n = self.header.n_drones
        pos = np.stack([np.column_stack([r.pos_m, r.alt_msl_m]) for r in buf])  # (T, N, 3)
        status = np.stack([r.status for r in buf])
        scan = np.stack([r.scanning for r in buf])
        dock = np.stack([r.docked for r in buf])
        for i in range(n):
            if self._lost_logged[i]:
                continue
            alive = status[:, i] == 0
            keep = alive.copy()
            first_lost = np.nonzero(~alive)[0]
            if len(first_lost):
                keep[first_lost[0]] = True
                self._lost_logged[i] = True
            if not keep.any():
                continue
            col = np.where(dock[:, i, None], STATE_COLORS["dock"],
                           np.where(scan[:, i, None], STATE_COLORS["scan"], STATE_COLORS["cruise"]))
            col = np.where(alive[:, None], col, STATE_COLORS["lost"])[keep].astype(np.uint8)
            k = int(keep.sum())
            s.send_columns(f"world/drones/drone_{i}", indexes=idx(keep), columns=[
                *rr.Transform3D.columns(translation=pos[keep, i]),
                *rr.Points3D.columns(positions=np.zeros((k, 3)), colors=col, radii=np.full(k, 12.0)),
            ])
        self._points("world/intruders", buf, idx(),
                     lambda r: r.intruder_xy,
                     lambda r: np.where(r.intruder_detected[:, None], (255, 160, 0), (230, 25, 25)),
                     lambda r: [f"intruder_{j}" for j in r.intruder_id.tolist()], 10.0)
        self._points("world/alerts", buf, idx(),
                     lambda r: r.alert_xy,
                     lambda r: np.where(r.alert_intruder[:, None] >= 0, (255, 255, 0), (255, 0, 255)),
                     None, 25.0)
        self._flush_tracks(buf, idx)
        alive_mask = status == ACTIVE
        batt = np.stack([r.battery_wh for r in buf])
        n_alive = alive_mask.sum(1)
        mean_batt = np.where(n_alive > 0, (batt * alive_mask).sum(1) / np.maximum(n_alive, 1), 0.0)
        det = self._detections + np.cumsum([int(r.alert_first.sum()) for r in buf])
        self._detections = int(det[-1])
        series = {"coverage_pct": 100.0 * np.array([r.coverage_frac for r in buf]), "mean_battery_wh": mean_batt,
                  "detections": det.astype(float), "reward": np.array([float(r.rewards.sum()) for r in buf]),
                  "drones_alive": n_alive.astype(float)}
        for name in PLOTS:
            s.send_columns(f"plots/{name}", indexes=idx(), columns=rr.Scalars.columns(scalars=series[name]))

    def _flush_tracks(self, buf: list[StepRecord], idx) -> None:
        """Per track seen in ``buf``: marker, ellipse and path so far, one ``send_columns`` each (all its
        steps in the buffer at once), and a recursive Clear at the step it is no longer listed."""
        s, n = self.stream, len(buf)
        row, ends = [], {}  # per listed (step, track): its row in buf; id -> row where it is no longer listed
        for k, r in enumerate(buf):
            ids = np.asarray(r.track_id).tolist()
            for tid in self._tracks.difference(ids):
                ends[tid] = k
            self._tracks = set(ids)
            row += [k] * len(ids)
        if row:
            row = np.array(row)
            tids = np.concatenate([np.asarray(r.track_id, dtype=np.int64) for r in buf])
            states = np.concatenate([np.asarray(r.track_state, dtype=np.int64) for r in buf])
            xy = np.concatenate([np.asarray(r.track_xy, dtype=np.float64).reshape(-1, 2) for r in buf])
            loops = track_ellipses(np.concatenate([np.asarray(r.track_cov).reshape(-1, 2, 2) for r in buf]))[2]
            loops = np.concatenate([loops, loops[:, :1]], axis=1) + xy[:, None, :]  # closed
            loops = np.concatenate([loops, np.ones(loops.shape[:2] + (1,))], axis=2)
            xyz = np.column_stack([xy, np.full(len(xy), 5.0)])
            colors = np.array([TRACK_COLORS.get(track_state_name(st), (255, 255, 255)) for st in states.tolist()],
                              dtype=np.uint8)
            order = np.argsort(tids, kind="stable")
            for group in np.split(order, np.flatnonzero(np.diff(tids[order])) + 1):
                group = group[np.unique(row[group], return_index=True)[1]]  # an id listed twice in a step: once
                tid, m = int(tids[group[0]]), len(group)
                mask = np.zeros(n, dtype=bool)
                mask[row[group]] = True
                path, col = f"world/tracks/track_{tid}", colors[group]
                s.send_columns(path, indexes=idx(mask), columns=rr.Points3D.columns(
                    positions=xyz[group], colors=col, radii=np.full(m, 10.0),
                    labels=[track_label(tid, st) for st in states[group].tolist()]))
                s.send_columns(f"{path}/ellipse", indexes=idx(mask), columns=rr.LineStrips3D.columns(
                    strips=loops[group], colors=col, radii=np.full(m, -1.0)))
                strips, self._history[tid] = _history_strips(self._history.get(tid), xyz[group])
                s.send_columns(f"{path}/history", indexes=idx(mask), columns=rr.LineStrips3D.columns(
                    strips=strips, colors=col, radii=np.full(m, -0.75)))
        for tid, k in ends.items():
            mask = np.zeros(n, dtype=bool)
            mask[k] = True
            s.send_columns(f"world/tracks/track_{tid}", indexes=idx(mask),
                           columns=rr.Clear.columns(is_recursive=[True]))
            self._history.pop(tid, None)

    def _points(self, entity, buf, indexes, xy_of, color_of, label_of, radius) -> None:
        xys = [np.asarray(xy_of(r)).reshape(-1, 2) for r in buf]
        lens = np.array([len(x) for x in xys])
        xy = np.concatenate(xys) if lens.sum() else np.zeros((0, 2))
        pts = np.column_stack([xy, np.full(len(xy), 5.0)])
        cols = np.concatenate([np.asarray(color_of(r)).reshape(-1, 3) for r in buf]).astype(np.uint8)
        kw = {"positions": pts, "colors": cols, "radii": np.full(len(pts), radius)}
        if label_of is not None:
            kw["labels"] = [s for r in buf for s in label_of(r)]
        self.stream.send_columns(entity, indexes=indexes, columns=rr.Points3D.columns(**kw).partition(lens))

    def close(self) -> None:
        """Send what is buffered and finish the file / stream; safe to call twice."""
        if self.stream is None:
            return
        self._flush()
        self.stream.flush()
        self.stream.disconnect()
        self.stream = None

    on_close = close

