"""Classical baselines: random walk, rule-based lawnmower patrol, and the flight helpers
that the stronger baselines (``agents.central``, ``agents.idleness``) share.

* :class:`RandomWalk` reads only its own observation vector (decoded with ``env.obs_codec``,
  :class:`twin.observation.ObservationCodec`).
* :class:`RulePatrol` gives drone i the i-th of N equal corridor segments (along the
  border) once, at reset, from the map geometry in ``env.oracle()`` as a mission
  planner would, and then flies a back-and-forth boustrophedon over it for the whole
  episode. Nothing is re-assigned when other drones fail. Each drone reads only its
  own row of the oracle (position, AGL, battery, docked: its own state, unscaled).

:class:`Pilot` is the on-board autopilot logic all three planners share: fly to a
point at a set ground speed and AGL, route around no-fly zones (their bounding boxes
plus a margin), climb over the masts and ridges near the way ahead when flying lower than
they stand (:meth:`Obstacles.floor_agl_m`: the weather height in fog, or a generated
map's masts of up to 120 m), and return to the nearest base to land and recharge when the battery
no longer covers the way home. The energy needed to get home is estimated from the
drone's own measured drain rate, so headwinds (``storm``) bring returns forward.
:func:`lawnmower` builds boustrophedon waypoints over a corridor segment with lanes
that follow the curved border, spaced one camera swath apart.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np
from scipy.stats import binom

from twin.config import WeatherConfig
from twin.footprint import half_width_m
from twin.observation import ObservationCodec
from twin.records import TRACK_STATES
from twin.sensing import detectability

PATROL, RETURN, CHARGE = 0, 1, 2
OBSTACLE_CLEARANCE_M = 10.0  # a drone near a mast or ridge stays this far above its top
OBSTACLE_NEAR_M = 100.0  # ... near: within this distance (beyond its radius) of the way the drone flies
OBSTACLE_LEAD_S = 15.0  # the way ahead: this many seconds at patrol speed (a 60 m climb at 6 m/s takes 10)


def _return_to_base(codec: ObservationCodec, o: np.ndarray, reserve: float) -> np.ndarray | None:
    """Action that flies home and lands when the battery is below ``reserve`` (fraction)."""
    batt = codec.battery_frac(o)
    if codec.docked(o):
        return np.array([0, 0, -1, -1, 1], dtype=np.float32) if batt < 0.95 else None
    if batt >= reserve:
        return None
    d = codec.base_offset(o)
    dist = np.linalg.norm(d)
    v = d / dist if dist > 1e-3 else np.zeros(2)
    v *= min(1.0, dist * 40)  # slow down over the pad (dx is in corridor lengths)
    climb = -1.0 if dist < 0.008 else 0.0
    return np.array([v[0], v[1], climb, -1, 1], dtype=np.float32)


class RandomWalk:
    """Uncoordinated random headings, held for a random time; returns to recharge."""

    name = "random"
    uses_global_state = False

    def __init__(self, hold_s: float = 30.0, reserve: float = 0.3):
        self.hold_s, self.reserve = hold_s, reserve

    def reset(self, env, seed: int | None = None) -> None:
        self.rng = np.random.default_rng(seed)
        self.cmd: dict[str, np.ndarray] = {}
        self.until: dict[str, float] = {}
        self.dt = env.scenario.episode.control_dt_s
        self.codec = getattr(env, "unwrapped", env).obs_codec
        self.t = 0.0

    def act(self, obs, env):
        self.t += self.dt
        out = {}
        for a, o in obs.items():
            home = _return_to_base(self.codec, o, self.reserve)
            if home is not None:
                out[a] = home
                continue
            if self.t >= self.until.get(a, 0.0):
                ang = self.rng.uniform(0, 2 * np.pi)
                sp = self.rng.uniform(0.3, 0.8)
                climb = self.rng.uniform(-0.5, 0.5)
                self.cmd[a] = np.array([sp * np.cos(ang), sp * np.sin(ang), climb, 1, 1], dtype=np.float32)
                self.until[a] = self.t + self.rng.exponential(self.hold_s)
            out[a] = self.cmd[a]
        return out


@dataclass
class FlightParams:
    """How the classical baselines fly; shared by rule, central and idleness."""

    patrol_agl_m: float = 80.0  # camera swath 112 m at the default 70 degree FOV; above the 70 m mast
    weather_agl: bool = True  # patrol_agl_m is for clear air: lower in fog and rain (patrol_height_m)
    agl_stagger_m: float = 2.0  # drone i flies (i mod 5) * this higher: no two share an altitude
    speed_mps: float = 0.0  # patrol ground speed; 0 means the rotor model's minimum-power speed
    reserve_frac: float = 0.10  # battery fraction kept on landing
    return_margin: float = 1.5  # energy home is estimated, then multiplied by this
    charge_until_frac: float = 0.95  # take off again at this battery fraction
    no_fly_margin_m: float = 60.0  # clearance kept around no-fly zones
    waypoint_radius_m: float = 15.0  # a waypoint closer than this counts as reached
    confirm: bool = True  # active confirmation: re-look at tentative tracks (Pilot.confirming)
    confirm_radius_m: float = 300.0  # a tentative track this close (that the drone knows) may be re-looked at
    confirm_agl_m: float = 50.0  # re-look height, near the detector's best AGL (56.9 m); higher near masts
    confirm_dwell_s: float = 30.0  # give a track up after this long over it (a decoy, or gone)
    reach_mps: float = 0.0  # upwind leash (upwind_leash_mps): head home while the way home makes less; 0 off
    reach_share: float = 0.25  # ... and would use more than this share of the charge above the autopilot's floor


AGL_STEP_M = 10.0  # weather_agl moves the patrol height in steps of this


def best_confirm_agl_m(scenario, weather=None) -> float:
    """The height (0.5 m grid) where the ground a drone can confirm per second peaks: swath width x P(at least
    ``tracking.confirm_m`` hits in ``confirm_n`` looks) at the per-frame detection of ``weather`` (default the
    scenario's; :func:`twin.sensing.detectability`). 78.5 m in the default clear air, 58.5 m in ``storm``'s fog
    and rain (swath x per-frame detection alone peaks at 80 m there: the confirmation brings it down)."""
    if weather is not None:
        scenario = dataclasses.replace(scenario, weather=weather)
    agl = np.arange(5.0, 400.0, 0.5)
    p = np.clip(scenario.sensor.p_max * detectability(scenario, agl), 0.0, 1.0)
    t = scenario.tracking
    return float(agl[np.argmax(agl * binom.sf(t.confirm_m - 1, t.confirm_n, p))])


def patrol_height_m(params: FlightParams, scenario) -> float:
    """The patrol AGL: ``patrol_agl_m`` is the height for clear air (the default weather); with ``weather_agl``
    it is scaled by :func:`best_confirm_agl_m` in the scenario's weather over that in clear air (never up),
    the drop rounded to 10-m steps. So weather near the default leaves it as set, and ``storm`` (58.5 against
    78.5 m) flies 80 m as 60 m."""
    if not params.weather_agl:
        return float(params.patrol_agl_m)
    ratio = best_confirm_agl_m(scenario) / best_confirm_agl_m(scenario, WeatherConfig())
    drop_m = params.patrol_agl_m * max(0.0, 1.0 - ratio)
    return float(params.patrol_agl_m - AGL_STEP_M * np.round(drop_m / AGL_STEP_M))


def lane_spacing_m(agl_m: float, fov_deg: float) -> float:
    """One camera swath at ``agl_m`` with the scenario's square field of view ``sensor.fov_deg``."""
    return float(2.0 * half_width_m(agl_m, fov_deg))


def no_fly_boxes(border_map, margin_m: float) -> np.ndarray:
    """(Z, 4) axis-aligned boxes (x0, y0, x1, y1) around each no-fly polygon, grown by the margin."""
    boxes = [(p[:, 0].min() - margin_m, p[:, 1].min() - margin_m, p[:, 0].max() + margin_m, p[:, 1].max() + margin_m)
             for p in border_map.no_fly_polygons]
    return np.array(boxes, dtype=float).reshape(-1, 4)


def in_boxes(xy: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """Whether each point lies inside any box."""
    xy = np.atleast_2d(xy)
    if len(boxes) == 0:
        return np.zeros(len(xy), dtype=bool)
    x, y = xy[:, 0:1], xy[:, 1:2]
    return ((x > boxes[:, 0]) & (x < boxes[:, 2]) & (y > boxes[:, 1]) & (y < boxes[:, 3])).any(1)


def _segment_hits_box(p: np.ndarray, q: np.ndarray, box: np.ndarray) -> bool:
    """Liang-Barsky: does the segment p-q pass through the open box?"""
    d = q - p
    t0, t1 = 0.0, 1.0
    for pk, qk in ((-d[0], p[0] - box[0]), (d[0], box[2] - p[0]), (-d[1], p[1] - box[1]), (d[1], box[3] - p[1])):
        if abs(pk) < 1e-12:
            if qk <= 0:
                return False
            continue
        r = qk / pk
        if pk < 0:
            t0 = max(t0, r)
        else:
            t1 = min(t1, r)
        if t0 >= t1:
            return False
    return t1 - t0 > 1e-9


def detour(p: np.ndarray, q: np.ndarray, boxes: np.ndarray, *inner: np.ndarray) -> np.ndarray:
    """Next point to fly to on the way from p to q: q itself, or the best corner of a box in the way.

    A drone already inside a box's margin avoids the same zone with the next smaller
    margin of ``inner`` instead; inside all of them it flies straight on (out of the zone)."""
    for k in range(len(boxes)):
        box = next((b[k] for b in (boxes, *inner) if not in_boxes(p, b[k][None])[0]), None)
        if box is None:
            continue
        if not _segment_hits_box(p, q, box):
            continue
        grow = 5.0
        corners = np.array([[box[0] - grow, box[1] - grow], [box[2] + grow, box[1] - grow],
                            [box[2] + grow, box[3] + grow], [box[0] - grow, box[3] + grow]])
        best, best_len = None, np.inf
        for c in corners:
            if _segment_hits_box(p, c, box):
                continue
            length = np.linalg.norm(c - p) + np.linalg.norm(q - c)
            if _segment_hits_box(c, q, box):  # still blocked from there: a second corner is needed
                length += 2 * ((box[2] - box[0]) + (box[3] - box[1]))
            if length < best_len:
                best, best_len = c, length
        if best is not None:
            return best
    return q


@dataclass(frozen=True)
class Obstacles:
    """The map's masts and ridges as segments (a mast is one of length 0): ends ``a_m``, ``b_m`` (S, 2), the
    distance within which each is near, its radius plus ``OBSTACLE_NEAR_M`` (S,), and its height above ground (S,).
    Static map data, read once from ``env.oracle().map``."""

    a_m: np.ndarray
    b_m: np.ndarray
    reach_m: np.ndarray
    top_m: np.ndarray

    @staticmethod
    def of(border_map) -> Obstacles:
        m = border_map
        a, b = [m.mast_xy.reshape(-1, 2)], [m.mast_xy.reshape(-1, 2)]
        radius, top = [m.mast_radius_m], [m.mast_height_m]
        for pts, r, h in m.ridges:
            pts = np.asarray(pts, dtype=float)
            a.append(pts[:-1])
            b.append(pts[1:])
            radius.append(np.full(len(pts) - 1, float(r)))
            top.append(np.full(len(pts) - 1, float(h)))
        return Obstacles(np.concatenate(a), np.concatenate(b), np.concatenate(radius) + OBSTACLE_NEAR_M,
                         np.concatenate(top))

    def floor_agl_m(self, p: np.ndarray, q: np.ndarray | None = None) -> float:
        """The lowest AGL that clears, by ``OBSTACLE_CLEARANCE_M``, every mast and ridge near the segment p-q (the
        point p if q is None); 0 where none is near. The default 80-m patrol clears the built-in maps' (a 70 m
        mast, a 45 m ridge); a lower one (the weather height in fog) or a generated map's taller masts (40-120 m)
        do not."""
        if not len(self.top_m):
            return 0.0
        p = np.asarray(p, dtype=float)
        q = p if q is None else np.asarray(q, dtype=float)
        near = _segment_distances_m(p, q, self.a_m, self.b_m) < self.reach_m
        return float((self.top_m[near] + OBSTACLE_CLEARANCE_M).max(initial=0.0))

    def clear_agl_m(self, agl_m: float, p: np.ndarray, q: np.ndarray | None = None) -> float:
        """``agl_m``, or the floor near p-q (:meth:`floor_agl_m`) where that is higher. The floor is not computed
        when ``agl_m`` clears the tallest obstacle (the 80-m patrol over the built-in maps: no cost there)."""
        if not len(self.top_m) or agl_m >= self.top_m.max() + OBSTACLE_CLEARANCE_M:
            return float(agl_m)
        return max(float(agl_m), self.floor_agl_m(p, q))


def upwind_leash_mps(o, rows: np.ndarray, reach_mps: float, max_speed_mps: float,
                     boxes: tuple[np.ndarray, ...] = (), share: float = 0.25) -> np.ndarray:
    """The upwind leash: (R, 2) ground-velocity commands for the drones ``rows`` of the oracle view ``o``,
    NaN where it leaves a drone be. It holds an airborne drone whose way home (the cheapest return leg
    its own autopilot would fly, in its wind estimate: ``o.home_*``) both makes less than ``reach_mps``
    ground speed and would use more than ``share`` of its charge above the autopilot's critical floor
    (no base reachable: both). A held drone flies toward that base at up to ``max_speed_mps`` (half its
    distance a second over the last metres), around the no-fly ``boxes`` (:func:`detour`'s, outer margin
    first). A strong tailwind carries a drone where the headwind back leaves it too little headway (in
    ``storm``, at 60-90 m, 21-23 m/s near the north-east corner against a 21 m/s top airspeed), and near
    zero headway the autopilot's estimate of the way home is too hopeful for its return to make it: the
    leash keeps a drone where it can still get home. A slow way home that is short (near a base in a
    strong wind) does not hold it."""
    out = np.full((len(rows), 2), np.nan)
    if reach_mps <= 0:
        return out
    spare_wh = o.battery_wh[rows] - o.battery_floor_wh
    slow = o.home_ground_speed_mps[rows] < reach_mps
    held = o.alive[rows] & ~o.docked[rows] & slow & (o.home_energy_wh[rows] > share * spare_wh)
    for r in np.nonzero(held)[0]:
        pos, base = o.pos_m[rows[r]], o.map.base_xy[o.home_base[rows[r]]]
        aim = detour(pos, base, *boxes) if len(boxes) else base
        to = aim - pos
        out[r] = to / max(float(np.linalg.norm(to)), 1e-9) * min(max_speed_mps, 0.5 * float(np.linalg.norm(base - pos)))
    return out


def way_ahead_m(pos: np.ndarray, aim: np.ndarray, speed_mps: float) -> np.ndarray:
    """The end of the way ahead from ``pos`` toward ``aim``: ``OBSTACLE_LEAD_S`` at ``speed_mps``, or ``aim`` if
    nearer."""
    d = aim - pos
    dist = float(np.linalg.norm(d))
    return pos + d * min(1.0, OBSTACLE_LEAD_S * speed_mps / dist) if dist > 1e-6 else pos


def _point_segment_distances_m(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance from each point p (S, 2) to the segment a-b (S, 2)."""
    ab = b - a
    t = np.clip(np.einsum("ij,ij->i", p - a, ab) / np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-12), 0.0, 1.0)
    return np.linalg.norm(p - (a + t[:, None] * ab), axis=1)


def _segment_distances_m(p: np.ndarray, q: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance from the segment p-q to each segment a-b (S, 2): 0 where they cross, else the least of the four
    end-to-segment distances."""
    pp, qq = np.broadcast_to(p, a.shape), np.broadcast_to(q, a.shape)
    d = np.minimum.reduce([_point_segment_distances_m(pp, a, b), _point_segment_distances_m(qq, a, b),
                           _point_segment_distances_m(a, pp, qq), _point_segment_distances_m(b, pp, qq)])
    crosses = (_turn(pp, qq, a) * _turn(pp, qq, b) < 0) & (_turn(a, b, pp) * _turn(a, b, qq) < 0)
    return np.where(crosses, 0.0, d)


def _turn(o: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """The z of (u - o) x (v - o) per row: its sign says on which side of o-u each v lies."""
    return (u[:, 0] - o[:, 0]) * (v[:, 1] - o[:, 1]) - (u[:, 1] - o[:, 1]) * (v[:, 0] - o[:, 0])


def lawnmower(border_map, x0_m: float, x1_m: float, spacing_m: float, boxes: np.ndarray,
              step_m: float = 50.0) -> np.ndarray:
    """Boustrophedon waypoints (W, 2) over the corridor between x0 and x1.

    Lanes run along whichever side of the segment needs the shorter path, spaced one
    swath apart and offset from the border so that they follow its curve; waypoints
    inside a no-fly box are dropped (the pilot flies around the box between them)."""
    depth, width = border_map.depth_m, x1_m - x0_m
    across = np.arange(spacing_m / 2, depth, spacing_m)  # lane offsets from the border, along-border lanes
    along = np.arange(x0_m + spacing_m / 2, x1_m, spacing_m)  # lane x positions, across-border lanes
    if len(along) == 0:
        along = np.array([(x0_m + x1_m) / 2])
    len_along_lanes = len(across) * width + depth
    len_across_lanes = len(along) * depth + width
    pts = []
    if len_along_lanes <= len_across_lanes:
        edge = min(spacing_m / 2, width / 2)
        xs = np.linspace(x0_m + edge, x1_m - edge, max(2, int(np.ceil((width - 2 * edge) / step_m)) + 1))
        for k, off in enumerate(across):
            lane_x = xs if k % 2 == 0 else xs[::-1]
            pts.append(np.stack([lane_x, border_map.border_y(lane_x) + off], 1))
    else:
        n_step = max(2, int(np.ceil(depth / step_m)) + 1)
        offs = np.linspace(spacing_m / 2, depth - spacing_m / 2, n_step)
        for k, x in enumerate(along):
            o = offs if k % 2 == 0 else offs[::-1]
            pts.append(np.stack([np.full(len(o), x), border_map.border_y(x) + o], 1))
    wp = np.concatenate(pts)
    keep = ~in_boxes(wp, boxes)
    return wp[keep] if keep.any() else wp


class Pilot:
    """Per-drone on-board flight logic: go to a point, return home, land, recharge, take off."""

    def __init__(self, env, params: FlightParams):
        o = env.oracle()
        sc = env.scenario
        self.p = params
        self.map = o.map
        self.n = len(o.alive)
        self.dt_s = sc.episode.control_dt_s
        self.max_speed_mps = o.max_speed_mps
        self.max_climb_mps = sc.drone.max_climb_mps
        self.capacity_wh = o.battery_capacity_wh
        self.speed_mps = params.speed_mps if params.speed_mps > 0 else o.cruise_speed_mps
        self.boxes = no_fly_boxes(o.map, params.no_fly_margin_m)
        self.inner_boxes = [no_fly_boxes(o.map, m) for m in (0.5 * params.no_fly_margin_m, 0.0)]
        self.obstacles = Obstacles.of(o.map)
        self.patrol_agl_m = patrol_height_m(params, sc)
        self.agl_m = self.patrol_agl_m + (np.arange(self.n) % 5) * params.agl_stagger_m
        self.mode = np.full(self.n, PATROL, dtype=np.int8)
        self.confirm_since: dict[tuple[int, int], float] = {}  # (drone, track id): when it went to re-look
        self.prev_wh = o.battery_wh.copy()
        # Wh per second while airborne, first guess: the minimum-power draw with camera and radio on
        sensors_w = sc.drone.camera_power_w + sc.drone.radio_power_w
        self.drain_whps = np.full(self.n, (o.hover_power_w * 0.8 + sensors_w) / 3600.0)

    def observe(self, o) -> None:
        """Update each drone's own drain-rate estimate from its battery reading."""
        used = (self.prev_wh - o.battery_wh) / self.dt_s
        flying = o.alive & ~o.docked & (used > 0)
        self.drain_whps[flying] = 0.95 * self.drain_whps[flying] + 0.05 * used[flying]
        self.prev_wh = o.battery_wh.copy()

    def nearest_base(self, xy: np.ndarray) -> int:
        return int(np.argmin(np.linalg.norm(self.map.base_xy - xy, axis=1)))

    def home_needed(self, i: int, o, margin: float) -> bool:
        """True when the battery, less the reserve, no longer covers the way home times ``margin``."""
        b = self.nearest_base(o.pos_m[i])
        dist = float(np.linalg.norm(self.map.base_xy[b] - o.pos_m[i]))
        t_home = dist / self.speed_mps + o.agl_m[i] / self.max_climb_mps + 10.0
        need = self.drain_whps[i] * t_home * margin + self.p.reserve_frac * self.capacity_wh
        return o.battery_wh[i] < need

    def _action(self, v_mps: np.ndarray, climb: float, scan: bool) -> np.ndarray:
        frac = v_mps / self.max_speed_mps
        norm = np.linalg.norm(frac)
        if norm > 1:
            frac = frac / norm
        return np.array([frac[0], frac[1], np.clip(climb, -1, 1), 1.0 if scan else -1.0, 1.0], dtype=np.float32)

    def goto(self, i: int, o, target: np.ndarray, arrive: bool = False, agl_m: float | None = None) -> np.ndarray:
        """Fly toward ``target`` at patrol speed and AGL (or ``agl_m``), around no-fly boxes, camera on, and
        above the masts and ridges near the way ahead (:meth:`Obstacles.floor_agl_m`)."""
        pos = o.pos_m[i]
        aim = detour(pos, np.asarray(target, dtype=float), self.boxes, *self.inner_boxes)
        d = aim - pos
        dist = float(np.linalg.norm(d))
        speed = self.speed_mps if not arrive else min(self.speed_mps, 0.5 * dist)
        v = d / dist * speed if dist > 1e-6 else np.zeros(2)
        way_end = aim if arrive else way_ahead_m(pos, aim, self.speed_mps)  # a point to stop over: all the way
        want = self.obstacles.clear_agl_m(self.agl_m[i] if agl_m is None else agl_m, pos, way_end)
        return self._action(v, (want - o.agl_m[i]) / (2.0 * self.max_climb_mps), scan=True)

    def confirming(self, i: int, o) -> np.ndarray | None:
        """Active confirmation: the action that takes drone i over a tentative track to look again
        (down to ``confirm_agl_m``, but above every mast near it or the track:
        :meth:`Obstacles.floor_agl_m`; loitering over it), or None. Drone i takes a tentative track it
        knows within ``confirm_radius_m`` when it is nearer to it than every peer it hears now, and
        gives the track up after ``confirm_dwell_s`` (it then stays a tentative track the others may
        take, or is rejected, or dropped)."""
        p = self.p
        if not p.confirm or not len(o.track_id):
            return None
        mine = o.track_known[i] & (o.track_state == TRACK_STATES.index("tentative"))
        d = np.linalg.norm(o.track_xy - o.pos_m[i], axis=1)
        peers = o.neighbors[i][o.neighbors[i] >= 0]
        if len(peers):
            d_peer = np.linalg.norm(o.track_xy[:, None, :] - o.pos_m[peers][None], axis=2).min(1)
            mine &= d < d_peer
        cand = np.nonzero(mine & (d <= p.confirm_radius_m))[0]
        for k in cand[np.argsort(d[cand], kind="stable")]:
            key = (i, int(o.track_id[k]))
            since = self.confirm_since.setdefault(key, o.t_s)
            if o.t_s - since <= p.confirm_dwell_s:
                return self.goto(i, o, o.track_xy[k], arrive=True, agl_m=p.confirm_agl_m)
        return None

    def fly_home(self, i: int, o) -> np.ndarray | None:
        """Return / land / charge / take off; None once the drone is back on patrol."""
        if self.mode[i] == CHARGE:
            if o.battery_wh[i] < self.p.charge_until_frac * self.capacity_wh:
                return self._action(np.zeros(2), -1.0, scan=False)
            self.mode[i] = PATROL
            return None
        b = self.nearest_base(o.pos_m[i])
        base = self.map.base_xy[b]
        if o.docked[i]:
            self.mode[i] = CHARGE
            return self._action(np.zeros(2), -1.0, scan=False)
        d = base - o.pos_m[i]
        dist = float(np.linalg.norm(d))
        if dist < 0.4 * self.map.base_radius_m[b]:
            return self._action(0.5 * d - 0.3 * o.vel_mps[i], -1.0, scan=False)
        aim = detour(o.pos_m[i], base, self.boxes, *self.inner_boxes)
        da = aim - o.pos_m[i]
        v = da / max(np.linalg.norm(da), 1e-6) * min(self.speed_mps, max(0.5 * dist, 1.0))
        want = self.obstacles.clear_agl_m(self.agl_m[i], o.pos_m[i], way_ahead_m(o.pos_m[i], aim, self.speed_mps))
        return self._action(v, (want - o.agl_m[i]) / (2.0 * self.max_climb_mps), scan=True)

    def maybe_home(self, i: int, o, margin: float | None = None) -> np.ndarray | None:
        """The home action if drone i must (or already does) go home, or the upwind leash's
        (``FlightParams.reach_mps``) if it holds drone i; else None."""
        if self.mode[i] == PATROL and self.home_needed(i, o, self.p.return_margin if margin is None else margin):
            self.mode[i] = RETURN
        if self.mode[i] == PATROL:
            return self.leashed(i, o)
        return self.fly_home(i, o)

    def leashed(self, i: int, o) -> np.ndarray | None:
        """The upwind leash's action for drone i (:func:`upwind_leash_mps`; above the masts and ridges
        near the way ahead, camera on), or None when it leaves the drone be."""
        v = upwind_leash_mps(o, np.array([i]), self.p.reach_mps, self.max_speed_mps, (self.boxes, *self.inner_boxes),
                             self.p.reach_share)[0]
        if np.isnan(v[0]):
            return None
        ahead = way_ahead_m(o.pos_m[i], o.pos_m[i] + v * OBSTACLE_LEAD_S, self.speed_mps)
        want = self.obstacles.clear_agl_m(self.agl_m[i], o.pos_m[i], ahead)
        return self._action(v, (want - o.agl_m[i]) / (2.0 * self.max_climb_mps), scan=True)


class WaypointRoute:
    """A drone's current route: waypoints flown in order, then back (ping-pong)."""

    def __init__(self, waypoints: np.ndarray, start: int = 0):
        self.wp = waypoints
        self.k = int(start)
        self.step = 1

    def target(self, pos: np.ndarray, radius_m: float) -> np.ndarray:
        if len(self.wp) > 1 and np.linalg.norm(self.wp[self.k] - pos) < radius_m:
            if not 0 <= self.k + self.step < len(self.wp):
                self.step = -self.step
            self.k += self.step
        return self.wp[self.k]


@dataclass
class RuleParams:
    """Tuning of the rule-based patrol."""

    flight: FlightParams = field(default_factory=FlightParams)  # minimum-power speed, 80 m AGL


class RulePatrol:
    """Fixed back-and-forth lawnmower over a corridor segment assigned at start."""

    name = "rule"
    uses_global_state = False

    def __init__(self, params: RuleParams | None = None):
        self.params = params or RuleParams()

    def reset(self, env, seed: int | None = None) -> None:
        self.pilot = Pilot(env, self.params.flight)
        o = env.oracle()
        n, length = self.pilot.n, o.map.length_m
        spacing = lane_spacing_m(self.pilot.patrol_agl_m, env.scenario.sensor.fov_deg)
        edges = np.linspace(0.0, length, n + 1)
        self.routes = [WaypointRoute(lawnmower(o.map, edges[i], edges[i + 1], spacing, self.pilot.boxes))
                       for i in range(n)]
        self.index = {a: i for i, a in enumerate(env.possible_agents)}

    def act(self, obs, env):
        o = env.oracle()
        self.pilot.observe(o)
        out = {}
        for a in obs:
            i = self.index[a]
            if not o.alive[i]:
                continue
            home = self.pilot.maybe_home(i, o)
            if home is not None:
                out[a] = home
                continue
            look = self.pilot.confirming(i, o)
            if look is not None:
                out[a] = look
                continue
            tgt = self.routes[i].target(o.pos_m[i], self.params.flight.waypoint_radius_m)
            out[a] = self.pilot.goto(i, o, tgt)
        return out
