"""Coverage bookkeeping, the analytic detection sensor and the camera sensor.

Coverage truth is a grid of last-seen times over the corridor. A scanning drone's
nadir footprint is the square of half-width agl * tan(fov / 2) around it
(:func:`twin.footprint.half_width_m`); every corridor cell whose centre is inside
is seen now. Per drone and step:

* new cells: not covered before (last seen longer ago than the revisit window tau);
* redundant cells: seen again although still fresher than ``redundant_window_s``,
  except cells seen in the previous step (a sweep's own overlap is not redundancy);
  a cell another drone already saw in this same step is redundant;
* refresh: the sum over the footprint's cells of min(age / tau, 1), the share of the
  revisit window each cell had used up (0 for a cell another drone saw this step).
  Paid per visit, it is earned at the same rate (1 / tau per cell) by any revisit
  period up to tau and less by a longer one, so it is highest when every cell is
  kept covered: the time-averaged coverage the metrics report. "New cells" pays only
  for cells that have already lapsed, so it rewards letting them lapse.
  :func:`detectability` weighs a look by how likely it is to find a person there.

Each drone also keeps its own coverage *knowledge* on a coarser grid
(``comms.knowledge_cell_m``): what it saw itself plus what peers told it.

Detection (``sensor.kind = "analytic"``) draws a Bernoulli per (frame, object in
footprint) with the probability in :class:`twin.config.SensorConfig`; decoys,
emitters and clutter make false alerts. An alert within ``match_radius_m`` of an
intruder in the corridor is a true positive; the first one on an intruder is its
detection. A detection within ``match_radius_m`` of an alert raised in the last
``sensor.alert_merge_s`` updates that alert rather than raising a new one (the world
does this for either sensor), so a decoy or warm spot seen in ten consecutive
frames is one false alarm, not ten. All draws come from the episode generator.

Detection with ``sensor.kind = "camera"`` (:class:`CameraSensor`) renders a frame
per scanning drone (:mod:`twin.camera`) and runs the detector on the batch
(:mod:`twin.detector`); its detections, confirmed, are the alerts. The analytic
model's parameters are calibrated from that detector's measured curves
(``docs/detector.md``). :func:`make_sensor` picks one by ``sensor.kind``.
"""

from __future__ import annotations

import numpy as np

from twin.config import Scenario, SensorConfig, WeatherConfig
from twin.footprint import half_width_m
from twin.records import NEVER_S
from twin.terrain import FOREST, SETTLEMENT, BorderMap, Grid
from twin.tracking import analytic_position_std_m

PAIRWISE_BLOCK = 128  # numpy's pairwise summation splits a run longer than this in two
EMITTER_SPREAD_M = 30.0  # std of a false emitter's alert positions about the emitter, each axis


class Coverage:
    def __init__(self, scenario: Scenario, border_map: BorderMap):
        self.map = border_map
        self.tau_s = scenario.coverage.revisit_window_s
        self.redundant_s = scenario.coverage.redundant_window_s
        self.dt_s = scenario.episode.control_dt_s
        self.fov_deg = scenario.sensor.fov_deg
        g = border_map.grid
        self.corridor = border_map.corridor
        self.n_cells = int(self.corridor.sum())
        kc = scenario.comms.knowledge_cell_m
        y1 = g.y0_m + g.n_rows * g.cell_m
        self.kgrid = Grid(g.x0_m, g.y0_m, kc, int(np.ceil((y1 - g.y0_m) / kc)), int(np.ceil(g.n_cols * g.cell_m / kc)))
        self.windows = Windows((g, self.kgrid))
        kx, ky = self.kgrid.centers()
        self.k_corridor = border_map.in_corridor(np.stack([kx, ky], -1)).ravel()
        self.last_seen = np.full((g.n_rows, g.n_cols), NEVER_S)
        self.knowledge = np.zeros((0, self.kgrid.n_rows * self.kgrid.n_cols))

    def reset(self, n_drones: int) -> None:
        self.last_seen.fill(NEVER_S)
        self.knowledge = np.full((n_drones, self.kgrid.n_rows * self.kgrid.n_cols), NEVER_S)

    def half_width_m(self, agl_m: np.ndarray) -> np.ndarray:
        return half_width_m(agl_m, self.fov_deg)

    def scan(self, t_s: float, xy: np.ndarray, agl_m: np.ndarray, scanning: np.ndarray):
        """Mark footprints; return per-drone new and redundant cell counts and refresh.

        As if the scanning drones marked their footprints one after another in index order (a
        cell an earlier drone saw this step reads as seen now), computed for all of them at once:
        each corridor cell of a footprint is a (drone, cell) pair in drone-major, row-major
        order, and only a cell's first pair sees its time before this step."""
        n = len(xy)
        new = np.zeros(n, dtype=np.int64)
        red = np.zeros(n, dtype=np.int64)
        refresh = np.zeros(n)
        idx = np.nonzero(scanning)[0]
        if not len(idx):
            return new, red, refresh
        win, kwin = self.windows(xy[idx], self.half_width_m(agl_m[idx]))
        self._mark_knowledge(t_s, xy[idx], idx, kwin)
        g = self.map.grid
        drone, cell = _footprint_cells(win, g.n_cols)
        inside = self.corridor.ravel()[cell]
        drone, cell = drone[inside], cell[inside]
        if len(cell):
            seen = self.last_seen.ravel()
            ls = np.where(_first_visits(drone, cell, seen.size), seen[cell], t_s)
            fresh, prev_step = t_s - self.redundant_s, t_s - self.dt_s
            new[idx] = np.bincount(drone, ls < t_s - self.tau_s, minlength=len(idx)).astype(np.int64)
            red[idx] = np.bincount(drone, (ls >= fresh) & ((ls < prev_step - 1e-9) | (ls >= t_s)),
                                   minlength=len(idx)).astype(np.int64)
            # each drone's own sum, as numpy sums its footprint alone (reduceat rounds differently)
            refresh[idx] = segment_sums(np.minimum((t_s - ls) / self.tau_s, 1.0), drone, len(idx))
            seen[cell] = t_s
        return new, red, refresh

    def _mark_knowledge(self, t_s: float, xy: np.ndarray, idx: np.ndarray, win: np.ndarray) -> None:
        """Scanning drones ``idx`` at ``xy`` know the cells of their footprints' windows ``win`` on the
        knowledge grid are seen now; one whose window is empty (holds no cell centre) marks the cell under it."""
        r, c = self.kgrid.index(xy)
        empty = (win[:, 1] <= win[:, 0]) | (win[:, 3] <= win[:, 2])
        win = np.where(empty[:, None], np.stack([c, c + 1, r, r + 1], 1), win)
        drone, cell = _footprint_cells(win, self.kgrid.n_cols)
        self.knowledge[idx[drone], cell] = t_s

    def summary(self, t_s: float) -> tuple[float, float, float]:
        """(fraction of corridor cells seen within the revisit window, mean and max time since last
        seen over corridor cells (never seen: since t = 0)), from one read of the corridor's cells."""
        last = self.last_seen[self.corridor]
        covered = float(np.count_nonzero(last >= t_s - self.tau_s)) / max(self.n_cells, 1)
        idle = np.subtract(t_s, np.maximum(last, 0.0, out=last), out=last)
        return covered, float(idle.mean()), float(idle.max())


class Windows:
    """The cells of square footprints on grids that share one origin, for all the grids at once."""

    SIDES = np.array([-1.0, 1.0])  # a footprint's low and high edge, each axis

    def __init__(self, grids: tuple[Grid, ...]):
        self.grids = grids
        self.origin_m = np.array([[grids[0].x0_m], [grids[0].y0_m]])
        self.cell_m = np.array([g.cell_m for g in grids])[:, None, None, None]
        self.lo = np.array([0.0, -np.inf])  # windows start on the grid and end before its far edge
        self.hi = np.array([[[np.inf, g.n_cols], [np.inf, g.n_rows]] for g in grids])[:, None]

    def __call__(self, xy: np.ndarray, half_m: np.ndarray) -> np.ndarray:
        """(len(grids), K, 4) int [c0, c1, r0, r1): the cells of each grid whose centres lie in each
        square footprint of half-side ``half_m`` (K,) about ``xy`` (K, 2)."""
        f = (xy[:, :, None] + half_m[:, None, None] * self.SIDES - self.origin_m) / self.cell_m - 0.5
        edge = np.where(self.SIDES < 0, np.ceil(f), np.floor(f) + 1)
        return np.minimum(np.maximum(edge, self.lo), self.hi).astype(np.int64).reshape(len(self.grids), -1, 4)


def _first_visits(drone: np.ndarray, cell: np.ndarray, n_cells: int) -> np.ndarray:
    """Which (drone, cell) pairs, drone-major with each drone's cells distinct, are their cell's first visit:
    the one by the lowest drone that visits it."""
    owner = np.empty(n_cells, dtype=drone.dtype)
    owner[cell] = np.iinfo(owner.dtype).max
    np.minimum.at(owner, cell, drone)
    return owner[cell] == drone


def _footprint_cells(win: np.ndarray, n_cols: int) -> tuple[np.ndarray, np.ndarray]:
    """(row of ``win`` (K,), flat cell index) of every cell of each window [c0, c1, r0, r1), window by
    window, row-major within one; empty windows give none."""
    c0, c1, r0, r1 = win.T
    w, h = np.maximum(c1 - c0, 0), np.maximum(r1 - r0, 0)
    sizes = w * h
    drone = np.repeat(np.arange(len(win)), sizes)
    off = np.arange(len(drone)) - np.repeat(np.cumsum(sizes) - sizes, sizes)
    row, col = np.divmod(off, np.maximum(w, 1)[drone])
    return drone, (r0 * n_cols + c0)[drone] + row * n_cols + col


def segment_sums(values: np.ndarray, seg: np.ndarray, n_seg: int) -> np.ndarray:
    """``np.add.reduce(values[seg == s])`` for each s < ``n_seg``, bit for bit, for ``values`` grouped
    by segment (``seg`` ascending).

    numpy sums a run of up to ``PAIRWISE_BLOCK`` values (pairwise summation's base case) as 8
    interleaved partial sums over its whole blocks of 8, added pairwise, then its remaining 0-7 values
    one by one (a run under 8 is all remainder). Each segment goes in a row of one matrix: its whole
    blocks first, its remainder in the last 7 columns, -0.0 between (x + -0.0 == x for any x), so that
    numpy's row sums add the same values in the same order. Longer segments are summed one by one."""
    counts = np.bincount(seg, minlength=n_seg)
    width = int(counts.max()) // 8 * 8 + 7
    start = np.cumsum(counts) - counts
    if width > PAIRWISE_BLOCK:
        return np.array([np.add.reduce(values[a:a + n]) for a, n in zip(start.tolist(), counts.tolist(), strict=True)])
    rank = np.arange(len(seg)) - start[seg]
    whole = (counts // 8 * 8)[seg]
    rows = np.full((n_seg, width), -0.0)
    rows[seg, np.where(rank < whole, rank, rank + (width - 7) - whole)] = values
    sums = np.add.reduce(rows, axis=1)
    sums[counts == 0] = 0.0
    return sums


def altitude_curve(agl_m: np.ndarray, best_agl_m: float, agl_scale_m: float) -> np.ndarray:
    """a(agl) of the analytic model: 1 up to best_agl_m, then exp(-((agl - best) / scale)^2)."""
    over = np.maximum(agl_m - best_agl_m, 0.0) / agl_scale_m
    return np.exp(-(over**2))


def altitude_factor(cfg: SensorConfig, agl_m: np.ndarray) -> np.ndarray:
    """:func:`altitude_curve` with the sensor's ``best_agl_m`` and ``agl_scale_m``."""
    return altitude_curve(agl_m, cfg.best_agl_m, cfg.agl_scale_m)


def weather_factor(cfg: SensorConfig, weather: WeatherConfig, agl_m: np.ndarray) -> np.ndarray:
    """Contrast left by fog over the slant range, and the rain penalty, per drone."""
    fog = np.exp(-cfg.fog_extinction * np.maximum(agl_m, 0.0) / weather.visibility_m)
    return fog / (1.0 + weather.rain_mm_per_h / 10.0)


def detectability(scenario: Scenario, agl_m: np.ndarray) -> np.ndarray:
    """Per-frame detection probability of a person on open ground at ``agl_m``, relative to
    the best (p_max): a(agl) x the weather factor of the analytic model, the calibration
    of the shipped CNN whichever sensor flies. Swath width grows with agl, so a drone's
    rate of detection-weighted ground, agl x a(agl), peaks where agl (agl - best_agl) =
    agl_scale^2 / 2: 90.9 m with the calibrated defaults in perfectly clear air (90.0 m at
    normal's 10 km visibility), lower in fog (80.4 m in storm's)."""
    return altitude_factor(scenario.sensor, agl_m) * weather_factor(scenario.sensor, scenario.weather, agl_m)


class AnalyticSensor:
    def __init__(self, scenario: Scenario, border_map: BorderMap):
        self.cfg = scenario.sensor
        self.weather = scenario.weather
        self.decoys = scenario.decoys
        self.map = border_map
        self.dt_s = scenario.episode.control_dt_s
        cover = np.ones(5)
        cover[FOREST] = self.cfg.forest_factor
        cover[SETTLEMENT] = self.cfg.settlement_factor
        self._cover_factor = cover

    def p_detect(self, agl_m: np.ndarray, obj_xy: np.ndarray) -> np.ndarray:
        """Per-frame detection probability for each (drone, object) pair."""
        cover = self._cover_factor[self.map.land_cover_at(obj_xy)]  # (M,)
        a = altitude_factor(self.cfg, agl_m)[:, None]
        return self.cfg.p_max * a * cover[None, :] * weather_factor(self.cfg, self.weather, agl_m)[:, None]

    def _in_view(self, xy, half, obj_xy):
        d = np.abs(obj_xy[None, :, :] - xy[:, None, :])
        return (d[..., 0] <= half[:, None]) & (d[..., 1] <= half[:, None])

    def look(self, *args, **kwargs) -> None:
        """Sensing in two phases, as :class:`CameraSensor` (whose detector runs between them,
        for all worlds of a batch at once): here the alerts are drawn now and :meth:`alerts`
        returns them. Returns None: no frames."""
        self._pending = self.detect(*args, **kwargs)

    def alerts(self, detections=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The alerts drawn by the last :meth:`look`: (drone, xy, visual)."""
        return self._pending

    def detect(self, xy, agl_m, half_m, scanning, intruder_xy, decoy_xy, emitter_xy, rng, **camera_context):
        """Alerts raised by scanning drones this frame: (drone index, ground position, visual).
        ``camera_context`` (velocities, jamming, intruder ids and kinds, time) is for
        :class:`CameraSensor` and unused here."""
        c = self.cfg
        idx = np.nonzero(scanning)[0]
        drones, points = [], []
        if len(idx) == 0:
            return _no_alerts()
        sxy, sagl, shalf = xy[idx], agl_m[idx], half_m[idx]
        for objs, conf in ((intruder_xy, None), (decoy_xy, c.decoy_confusion)):
            if len(objs) == 0:
                continue
            view = self._in_view(sxy, shalf, objs)
            if not view.any():
                continue
            p = self.p_detect(sagl, objs)
            if conf is not None:
                p = p * conf * (1.5 - altitude_factor(c, sagl))[:, None]
            hit = view & (rng.random(view.shape) < p)
            di, oi = np.nonzero(hit)
            drones.append(idx[di])
            points.append(objs[oi] + rng.normal(0.0, 1.0, (len(di), 2)) * analytic_position_std_m(c, sagl[di])[:, None])
        lam_clutter = c.clutter_per_frame * (1.0 - altitude_factor(c, sagl)) * weather_factor(c, self.weather, sagl)
        n_clutter = rng.poisson(lam_clutter)
        if n_clutter.any():
            di = np.repeat(np.arange(len(idx)), n_clutter)
            off = rng.uniform(-1.0, 1.0, (len(di), 2)) * shalf[di, None]
            drones.append(idx[di])
            points.append(sxy[di] + off)
        return _with_emitters(drones, points, idx, sxy, emitter_xy, self.decoys, self.dt_s, rng)


def match_alerts(alert_xy: np.ndarray, intruder_xy: np.ndarray, intruder_ids: np.ndarray,
                 radius_m: float) -> np.ndarray:
    """Intruder id matched by each alert (nearest within radius), or -1 for a false alarm."""
    out = np.full(len(alert_xy), -1, dtype=np.int64)
    if len(alert_xy) == 0 or len(intruder_xy) == 0:
        return out
    d2 = ((alert_xy[:, None, :] - intruder_xy[None]) ** 2).sum(-1)
    j = d2.argmin(1)
    ok = d2[np.arange(len(alert_xy)), j] <= radius_m**2
    out[ok] = intruder_ids[j[ok]]
    return out


def repeat_alerts(alert_xy: np.ndarray, recent_xy: np.ndarray, radius_m: float) -> np.ndarray:
    """Which alerts repeat one within ``radius_m`` of a recent alert or of an earlier,
    non-repeat alert in this batch (in order): those update it instead of raising a new one."""
    out = np.zeros(len(alert_xy), dtype=bool)
    r2 = radius_m**2
    for k in range(len(alert_xy)):
        prior = np.concatenate([recent_xy, alert_xy[:k][~out[:k]]])
        out[k] = bool((((prior - alert_xy[k]) ** 2).sum(1) <= r2).any())
    return out


class CameraSensor:
    """``sensor.kind = "camera"``: render a frame per scanning drone, detect, confirm, raise alerts.

    Frames come from :class:`twin.camera.Camera` (heading along the velocity, motion
    blur from speed, fog and rain from ``[weather]``, corruption from the jamming
    level at the drone); detections from :mod:`twin.detector` (``sensor.detector``,
    ``sensor.threshold``); alerts need ``confirm_k`` detections within
    ``match_radius_m`` in ``confirm_window_s``. False radio emitters add alerts as in
    the analytic model. ``frames`` and ``frame_drones`` hold the last step's batch.
    """

    def __init__(self, scenario: Scenario, border_map: BorderMap, like: CameraSensor | None = None):
        """``like``: a camera sensor of the same scenario whose camera (ground textures) and
        detector this one shares (the worlds of a batch)."""
        from twin.camera import Camera
        from twin.detector import AlertConfirmer, make_detector

        self.cfg = c = scenario.sensor
        self.weather = scenario.weather
        self.decoys = scenario.decoys
        self.dt_s = scenario.episode.control_dt_s
        self.camera = like.camera if like else Camera(c, scenario.map)
        self.detector = like.detector if like else make_detector(c.detector, self.camera, c.weights)
        self.confirmer = AlertConfirmer(c.confirm_k, c.confirm_window_s, c.match_radius_m)
        self.frames = None
        self.frame_drones = np.zeros(0, dtype=np.int64)
        self._last_t = -np.inf

    def detect(self, xy, agl_m, half_m, scanning, intruder_xy, decoy_xy, emitter_xy, rng, **context):
        """Alerts raised by scanning drones this frame: (drone index, ground position, visual)."""
        frames = self.look(xy, agl_m, half_m, scanning, intruder_xy, decoy_xy, emitter_xy, rng, **context)
        return self.alerts(None if frames is None else self.detector.detect(frames, self.cfg.threshold))

    def look(self, xy, agl_m, half_m, scanning, intruder_xy, decoy_xy, emitter_xy, rng, *,
             vel_mps, jam, intruder_ids, intruder_kind, t_s):
        """Render a frame per scanning drone; return them (None when no drone scans). The
        detector's detections on them go to :meth:`alerts`."""
        from twin.camera import SceneObjects, heading_rad

        if t_s <= self._last_t:  # a new episode
            self.confirmer.reset()
        self._last_t = t_s
        idx = np.nonzero(scanning)[0]
        self.frame_drones = idx
        self._look = (t_s, xy[idx], emitter_xy, rng)
        if len(idx) == 0:
            self.frames = None
            return None
        poses = np.column_stack([xy[idx], agl_m[idx], heading_rad(vel_mps[idx])])
        speed = np.hypot(vel_mps[idx, 0], vel_mps[idx, 1])
        objs = SceneObjects.from_world(intruder_ids, intruder_xy, intruder_kind, decoy_xy)
        n = len(idx)
        self.frames = self.camera.render(poses, speed, np.full(n, self.weather.visibility_m),
                                         np.full(n, self.weather.rain_mm_per_h), jam[idx], objs, rng)
        return self.frames

    def alerts(self, det) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Alerts from the detections ``det`` on the last :meth:`look`'s frames (None: no frames):
        (drone index, ground position, visual), confirmed, plus the false emitters' alerts."""
        t_s, sxy, emitter_xy, rng = self._look
        idx = self.frame_drones
        if det is None:
            return _no_alerts()
        ok = self.confirmer.confirm(t_s, det.xy_m)
        return _with_emitters([idx[det.frame[ok]]], [det.xy_m[ok]], idx, sxy, emitter_xy, self.decoys, self.dt_s, rng)


def _no_alerts() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    return np.zeros(0, dtype=np.int64), np.zeros((0, 2)), np.zeros(0, dtype=bool)


def _with_emitters(drones: list, points: list, idx, sxy, emitter_xy, decoys, dt_s: float, rng):
    """The sensor's alerts (lists of drone-index and position arrays) plus the false emitters' alerts
    to the scanning drones ``idx`` at ``sxy`` within their range: (drone (A,), xy (A, 2), visual
    (A,) bool: False for an emitter's alert, which no frame showed)."""
    n_visual = sum(len(d) for d in drones)
    if len(emitter_xy):
        d2 = ((sxy[:, None, :] - emitter_xy[None]) ** 2).sum(-1)
        near = d2 <= decoys.emitter_range_m**2
        k = rng.poisson(decoys.emitter_rate_per_h * dt_s / 3600.0, near.shape) * near
        di, ei = np.nonzero(k)
        drones.append(idx[di])
        points.append(emitter_xy[ei] + rng.normal(0.0, EMITTER_SPREAD_M, (len(di), 2)))
    if not drones:
        return _no_alerts()
    drone = np.concatenate(drones).astype(np.int64)
    return drone, np.concatenate(points).reshape(-1, 2), np.arange(len(drone)) < n_visual


def make_sensor(scenario: Scenario, border_map: BorderMap, like=None):
    """The sensor ``scenario.sensor.kind`` names (a camera shares ``like``'s camera and detector)."""
    if scenario.sensor.kind == "camera":
        return CameraSensor(scenario, border_map, like)
    return AnalyticSensor(scenario, border_map)
