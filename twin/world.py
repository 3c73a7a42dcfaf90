"""The simulated world: drones in a pymunk space, altitude, energy, wind, intruders.

A :class:`WorldBatch` holds K worlds and steps them as one (the PettingZoo env is a batch of
one); each :class:`World` resets on its own and rebuilds its pymunk space. The worlds may have
different scenarios (maps, weather, intruders, zones) when those agree on what the batch computes
for all of them at once (:data:`BATCH_SHARED`); :func:`check_batchable` says which key differs.
Horizontal motion is pymunk: each drone is a dynamic circle; each physics substep
its speed loop asks for m (v_cmd - v) / tau plus a feed-forward of the drag at the
commanded airspeed, limited to the tilt-limited thrust m g tan(tilt_max), and
aerodynamic drag -1/2 rho S_FP |v - w| (v - w) acts on the airspeed (w = wind, sampled
once per control step). The autopilot (:mod:`twin.autopilot`) turns the policy's
commands into its own first: failsafes, geofence, position hold. Altitude is separate
state: the autopilot follows the climb command within +-max_climb and keeps AGL within
[min_agl, max_agl] (down to the ground over a base, where a drone docks and recharges,
or anywhere when it lands). Drone-drone contacts count
only when altitudes overlap (within two radii); obstacles only below their height.
Both are crashes. Because pymunk has no continuous collision detection and drones
are small and fast (two drones closing at 40 m/s move 10 m per 0.25 s substep), each
substep also sweeps drone pairs that a k-d tree finds close: if their straight-line
paths come within two radii at overlapping altitude, that is a crash too. The map's
bounding box is a geofence: the autopilot stops a drone at its edge.

Time is simulation time; everything random comes from the generator handed to
:meth:`reset`.
"""

from __future__ import annotations

import functools
import numbers
from collections.abc import Callable
from dataclasses import dataclass, fields, is_dataclass, replace

import numpy as np
import pymunk
import pymunk.batch as pb
from scipy.spatial import cKDTree

from twin.autopilot import Autopilot, tilt_thrust_n
from twin.comms import Comms
from twin.config import Scenario, ScenarioError
from twin.energy import RotorPowerModel
from twin.intruders import Decoys, Intruders
from twin.records import ACTIVE, BATTERY_EMPTY, CRASHED, FAILED, LANDED_OUT, Event
from twin.sensing import EMITTER_SPREAD_M, Coverage, make_sensor, match_alerts, repeat_alerts
from twin.terrain import BorderMap, build_map
from twin.tracking import TrackBank, analytic_covariance, detection_covariance, isotropic_covariance
from twin.wind import WindField, gusts_at

DRONE_CT, OBSTACLE_CT = 1, 2
DOCK_AGL_M = 0.5
WORLD_GAP_M = 1e9  # worlds of a batch sit this far apart in the contact search's third coordinate
CONTACT_SLACK_M = 1e-3  # added to the contact search's radius, against rounding in its bound
_PV_FIELDS = pb.BodyFields.POSITION | pb.BodyFields.VELOCITY
_PV_LAYOUT = pb.get_body_layout(_PV_FIELDS)
_AP_LAYOUT = pb.get_body_layout(pb.BodyFields.ANGLE | pb.BodyFields.POSITION)


def _norm(v: np.ndarray) -> np.ndarray:
    """Euclidean norm over the last axis: what np.linalg.norm computes, without its per-call overhead."""
    return np.sqrt((v * v).sum(-1))


@dataclass(frozen=True)
class WorldStep:
    """What one :meth:`World.step` did, beyond the world's own state after it.

    Per-drone arrays are (N,), indexed like the world's drones; alert arrays are (A,),
    one row per alert kept this step (repeats of a recent alert are merged away)."""

    alive_before: np.ndarray  # (N,) bool, active at the start of the step
    lost: np.ndarray  # (N,) bool, lost during the step (its status says why)
    new_cells: np.ndarray  # (N,) int, corridor cells scanned that were unseen for the revisit window
    redundant_cells: np.ndarray  # (N,) int, corridor cells rescanned within the redundant window
    refresh_cells: np.ndarray  # (N,) float, scanned cells weighted min(age / revisit window, 1)
    detections: np.ndarray  # (N,) float, first true alerts on an intruder raised by the drone
    false_alarms: np.ndarray  # (N,) float, alerts that matched no intruder and repeated no recent alert
    alert_xy_m: np.ndarray  # (A, 2) ground position of each alert
    alert_drone: np.ndarray  # (A,) int, the drone that raised it
    alert_intruder: np.ndarray  # (A,) int, matched intruder id or -1 (false alarm)
    alert_first: np.ndarray  # (A,) bool, first true alert on that intruder
    events: list[Event]  # in the order they happened
    actions: np.ndarray  # (N, 5) float32, the clipped actions applied (zeros for drones not active)


class _PerDrone:
    """A per-drone array of a :class:`World`: its rows of the batch's (K N, ...) array.

    Reading gives a view (writes through it reach the batch); assigning copies into those rows."""

    def __init__(self, name: str):
        self.name = name

    def __get__(self, world, owner=None):
        if world is None:
            return self
        return getattr(world.batch, self.name)[world.rows]

    def __set__(self, world, value) -> None:
        getattr(world.batch, self.name)[world.rows] = value


# (name, trailing shape, dtype) of the per-drone state a batch holds for all its worlds
DRONE_FIELDS = (
    ("pos", (2,), float), ("vel", (2,), float), ("vz", (), float), ("alt_msl", (), float), ("agl", (), float),
    ("battery_wh", (), float), ("status", (), np.int8), ("scanning", (), bool), ("broadcasting", (), bool),
    ("docked", (), bool), ("in_no_fly", (), bool), ("jam", (), float), ("was_jammed", (), bool),
    ("had_links", (), bool), ("command_ok", (), bool), ("energy_used_wh", (), float),
    ("total_energy_wh", (), float), ("landing", (), bool), ("docked_s", (), float), ("wind_est", (2,), float),
    ("wind_now", (2,), float),
)


# what every world of a batch must share: the sections the batch computes with for all its drones
# at once (physics, energy, autopilot, camera and detector, observation layout), the swarm size
# and the radio's message budget (the shape of the link table)
BATCH_SHARED = ("episode", "drone", "battery", "failsafe", "sensor", "observation", "swarm.n_drones",
                "comms.max_messages_per_step")
FAR_M = 1e12  # where a map with fewer bases than another's pads its rows of the batch's base table


def _differing_key(a, b, prefix: str) -> str | None:
    """The first dotted key at which two config values differ (None if they are equal)."""
    if a == b:
        return None
    if not (is_dataclass(a) and is_dataclass(b)):
        return prefix
    for f in fields(a):
        key = _differing_key(getattr(a, f.name), getattr(b, f.name), f"{prefix}.{f.name}")
        if key:
            return key
    return prefix


def check_batchable(scenarios: list[Scenario]) -> None:
    """Raise :class:`ScenarioError` (one line) unless every scenario agrees with the first on
    :data:`BATCH_SHARED`."""
    first = scenarios[0]
    for sc in scenarios[1:]:
        for path in BATCH_SHARED:
            a, b = first, sc
            for part in path.split("."):
                a, b = getattr(a, part), getattr(b, part)
            key = _differing_key(a, b, path)
            if key:
                raise ScenarioError(
                    f"WorldBatch: scenario '{sc.source_path or sc.name}' cannot share a batch with "
                    f"'{first.source_path or first.name}': key '{key}' differs ({_value_at(sc, key)!r:.40} vs "
                    f"{_value_at(first, key)!r:.40}); a batch needs the same {', '.join(BATCH_SHARED)}")


def _value_at(sc: Scenario, key: str):
    v = sc
    for part in key.split("."):
        v = getattr(v, part)
    return v


class RowMaps:
    """The worlds' maps as the batch's drone rows see them: each distinct map with its mean wind
    field and the rows of the worlds on it, and per-row tables of the bases (B = the most bases of
    any map; a map with fewer pads its rows at ``FAR_M`` with radius 0, ``base_ok`` False) and of
    the map's bounds. A batch of one map computes exactly what the map itself does."""

    def __init__(self, maps: list[BorderMap], winds: list[WindField], n: int):
        groups: dict[int, tuple] = {}
        for k, (m, w) in enumerate(zip(maps, winds, strict=True)):
            groups.setdefault(id(m), (m, w, []))[2].append(k)
        if len(groups) == 1:
            self.groups = [(maps[0], winds[0], slice(None))]
        else:
            self.groups = [(m, w, np.concatenate([np.arange(k * n, (k + 1) * n) for k in ks]))
                           for m, w, ks in groups.values()]
        rows, nb = len(maps) * n, max(len(m.base_xy) for m in maps)
        self.base_xy = np.full((rows, nb, 2), FAR_M)
        self.base_radius_m = np.zeros((rows, nb))
        self.base_ok = np.zeros((rows, nb), dtype=bool)
        self.lo, self.hi = np.zeros((rows, 2)), np.zeros((rows, 2))
        for k, m in enumerate(maps):
            r, b = slice(k * n, (k + 1) * n), len(m.base_xy)
            self.base_xy[r, :b], self.base_radius_m[r, :b], self.base_ok[r, :b] = m.base_xy, m.base_radius_m, True
            x0, y0, x1, y1 = m.bounds
            self.lo[r], self.hi[r] = (x0, y0), (x1, y1)

    def elevation_at(self, pos: np.ndarray) -> np.ndarray:
        return self._per_map(lambda m, w, p, a: m.elevation_at(p), pos)

    def mean_wind(self, pos: np.ndarray, agl_m: np.ndarray) -> np.ndarray:
        return self._per_map(lambda m, w, p, a: w.mean_at(p, a), pos, agl_m)

    def _per_map(self, fn, pos: np.ndarray, agl_m: np.ndarray | None = None) -> np.ndarray:
        if len(self.groups) == 1:
            m, w, _ = self.groups[0]
            return fn(m, w, pos, agl_m)
        out = None
        for m, w, r in self.groups:
            v = fn(m, w, pos[r], None if agl_m is None else agl_m[r])
            if out is None:
                out = np.empty((len(pos), *v.shape[1:]), dtype=v.dtype)
            out[r] = v
        return out


class _Routed:
    """Where a phase run over every world's drones at once sends its events: an event's drone is
    the flat index (world * N + drone); ``append`` files it in that world's list, at that world's time."""

    def __init__(self, events: list[list[Event]], t_s: list[float], n: int):
        self.events, self.t_s, self.n = events, t_s, n

    def append(self, ev: Event) -> None:
        k, i = divmod(ev.drone, self.n)
        self.events[k].append(replace(ev, t_s=self.t_s[k], drone=i))


def _scenarios_of(scenario: Scenario | list[Scenario], n_worlds) -> list[Scenario]:
    """One scenario per world, from one scenario and a count or from a list (and a matching count)."""
    if isinstance(scenario, Scenario):
        n_worlds = 1 if n_worlds is None else n_worlds
        if isinstance(n_worlds, bool) or not isinstance(n_worlds, numbers.Integral) or n_worlds < 1:
            raise ValueError(f"WorldBatch: n_worlds must be an int >= 1, got {n_worlds!r:.40}")
        return [scenario] * int(n_worlds)
    scenarios = list(scenario)
    if not scenarios or not all(isinstance(sc, Scenario) for sc in scenarios):
        raise ValueError("WorldBatch: give a Scenario or a non-empty list of them")
    if n_worlds is not None and n_worlds != len(scenarios):
        raise ValueError(f"WorldBatch: {len(scenarios)} scenarios for n_worlds = {n_worlds!r:.40}")
    return scenarios


def _maps_of(scenarios: list[Scenario], border_map: BorderMap | None) -> list[BorderMap]:
    """Each world's map, built once per distinct map config (``border_map``: the map of them all)."""
    if border_map is not None:
        if any(sc.map != scenarios[0].map for sc in scenarios):
            raise ValueError("WorldBatch: border_map given for scenarios with different maps")
        return [border_map] * len(scenarios)
    built: list[tuple[Scenario, BorderMap]] = []
    out = []
    for sc in scenarios:
        m = next((bm for s, bm in built if s is sc or s.map == sc.map), None)
        if m is None:
            m = build_map(sc.map, sc.source_path or sc.name)
            built.append((sc, m))
        out.append(m)
    return out


class World:
    """One world of a :class:`WorldBatch`: its pymunk space, intruders, coverage, alerts and random
    streams, and views of its drones' rows of the batch's arrays. Phases that need only this world
    (collisions, losses, zones, intruders, sensing, radio links) run here; the batch runs the rest
    for all its worlds at once."""

    FENCE_MARGIN_M = 1.0  # the geofence sits this far inside the map's bounding box

    def __init__(self, batch: WorldBatch, index: int, scenario: Scenario, border_map: BorderMap,
                 like: World | None = None):
        """``like``: a world of the same scenario and map, whose radio model and camera this one shares."""
        self.batch, self.index = batch, index
        self.sc, self.map = scenario, border_map
        self.power = batch.power
        self.autopilot: Autopilot | None = None  # the batch's, set once it has built every world
        self.comms = like.comms if like else Comms(scenario.comms, border_map)
        self.wind = WindField(scenario.wind, self.map, scenario.map.terrain_seed)
        self.coverage = Coverage(scenario, self.map)
        self.sensor = make_sensor(scenario, self.map, like.sensor if like else None)
        self.intruders = Intruders(scenario.intruders, self.map)
        self.decoys = Decoys(scenario.decoys, self.map)
        self.n = scenario.swarm.n_drones
        self.tracks = TrackBank(scenario.tracking, self.n)
        self.rows = slice(index * self.n, (index + 1) * self.n)
        self.dt_s = scenario.episode.control_dt_s
        self.t_s = 0.0
        self.step_count = 0
        self.alerts_xy = np.zeros((0, 2))
        self.alerts_t = np.zeros(0)
        self.alerts_known = np.zeros((self.n, 0), dtype=bool)
        self._angle_col = _AP_LAYOUT[pb.BodyFields.ANGLE][0]

    def reset(self, rng: np.random.Generator) -> list[Event]:
        sc, n, m = self.sc, self.n, self.map
        # one child stream per subsystem, all from the episode generator: a policy or a
        # sensor that draws more or fewer numbers leaves the wind, intruders and failures
        # of a seed unchanged, so episodes on one seed stay paired across policies and sensors
        self.rng_wind, self.rng_failures, self.rng_intruders, self.rng_sensor, self.rng_comms = rng.spawn(5)
        self.t_s = 0.0
        self.step_count = 0
        base_i = np.arange(n) % len(m.base_xy)
        ang = rng.uniform(0, 2 * np.pi, n)
        rad = sc.swarm.launch_spread_m * np.sqrt(rng.uniform(0, 1, n))
        pos = m.base_xy[base_i] + np.stack([np.cos(ang), np.sin(ang)], 1) * rad[:, None]
        x0, y0, x1, y1 = m.bounds
        pos[:, 0] = np.clip(pos[:, 0], x0 + 1, x1 - 1)
        pos[:, 1] = np.clip(pos[:, 1], y0 + 1, y1 - 1)
        self.pos = pos
        self.vel = 0.0
        self.vz = 0.0
        self.alt_msl = m.elevation_at(pos) + sc.drone.start_agl_m
        self.agl = self.alt_msl - m.elevation_at(pos)
        cap = sc.battery.capacity_wh
        frac = sc.battery.initial_fraction - rng.uniform(0, sc.battery.initial_spread, n)
        self.battery_wh = np.clip(frac, 0.0, 1.0) * cap
        self.status = ACTIVE
        for name in ("scanning", "broadcasting", "docked", "in_no_fly", "had_links", "landing"):
            setattr(self, name, False)
        self.jam = m.jamming_at(pos)
        self.was_jammed = self.jam > 0
        self.nbr = -1
        self.command_ok = True
        for name in ("energy_used_wh", "total_energy_wh", "docked_s"):
            setattr(self, name, 0.0)
        self.wind.reset(self.rng_wind)
        self.autopilot.reset_rows(self.rows)
        self.coverage.reset(n)
        self.decoys.reset(self.rng_intruders)
        spawned = self.intruders.reset(self.rng_intruders)
        self.alerts_xy = np.zeros((0, 2))
        self.alerts_t = np.zeros(0)
        self.alerts_known = np.zeros((n, 0), dtype=bool)
        self.tracks.reset(n)
        self._alerted: set[int] = set()  # tracks that raised their alert
        self._failures_done = np.zeros(len(sc.failures.scheduled), dtype=bool)
        self._build_space()
        return [Event(0.0, "spawn", intruder=i, x_m=float(self.intruders.xy[i, 0]),
                      y_m=float(self.intruders.xy[i, 1])) for i in spawned]

    def _build_space(self) -> None:
        d, m = self.sc.drone, self.map
        space = pymunk.Space()
        space.gravity = (0.0, 0.0)
        self.bodies = []
        self._shape_drone: dict[pymunk.Shape, int] = {}
        for i in range(self.n):
            body = pymunk.Body(d.mass_kg, float("inf"))
            body.position = tuple(self.pos[i])
            body.angle = float(i + 1)  # identifies the body's row in batch reads (see _refresh_order)
            shape = pymunk.Circle(body, d.radius_m)
            shape.collision_type = DRONE_CT
            shape.elasticity = 0.3
            space.add(body, shape)
            self.bodies.append(body)
            self._shape_drone[shape] = i
        self._obstacle_height: dict[pymunk.Shape, float] = {}
        sb = space.static_body
        for xy, r, h in zip(m.mast_xy, m.mast_radius_m, m.mast_height_m, strict=True):
            s = pymunk.Circle(sb, float(r), tuple(xy))
            s.collision_type = OBSTACLE_CT
            space.add(s)
            self._obstacle_height[s] = float(h)
        for pts, r, h in m.ridges:
            for a, b in zip(pts[:-1], pts[1:], strict=True):
                s = pymunk.Segment(sb, tuple(a), tuple(b), float(r))
                s.collision_type = OBSTACLE_CT
                space.add(s)
                self._obstacle_height[s] = float(h)
        space.on_collision(DRONE_CT, DRONE_CT, pre_solve=self._drone_contact)
        space.on_collision(DRONE_CT, OBSTACLE_CT, pre_solve=self._obstacle_contact)
        self.space = space
        self._crashed_now: set[int] = set()
        self._refresh_order()

    def _refresh_order(self) -> None:
        """Map pymunk's native body order (what the batch API reads and writes) to drones.

        Each drone body carries angle = index + 1 (its moment is infinite, so the angle
        never changes); the static body reads angle 0. The batch API's body ids are not
        usable in pymunk 7.4, and its rows include the static body."""
        buf = pb.Buffer()
        pb.get_space_bodies(self.space, pb.BodyFields.ANGLE | pb.BodyFields.POSITION, buf)
        stride = _AP_LAYOUT.float_stride
        rows = np.frombuffer(memoryview(buf.float_buf()), dtype=np.float64).reshape(-1, stride)
        angle = np.rint(rows[:, self._angle_col]).astype(np.int64)
        self._rows = np.nonzero(angle >= 1)[0]
        self._order = angle[self._rows] - 1
        self._n_rows = len(rows)

    def _drone_contact(self, arbiter, space, data) -> None:
        a, b = (self._shape_drone[s] for s in arbiter.shapes)
        if abs(self.alt_msl[a] - self.alt_msl[b]) < 2 * self.sc.drone.radius_m and not (
            self.docked[a] or self.docked[b]
        ):
            self._crashed_now.update((a, b))
        else:
            arbiter.process_collision = False

    def _obstacle_contact(self, arbiter, space, data) -> None:
        drone_shape, obstacle = arbiter.shapes
        i = self._shape_drone[drone_shape]
        if self.agl[i] < self._obstacle_height[obstacle]:
            self._crashed_now.add(i)
        else:
            arbiter.process_collision = False

    @property
    def alive(self) -> np.ndarray:
        return self.status == ACTIVE

    def _fence(self, idx: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> None:
        """Stop drones ``idx`` (outside [lo, hi]) at the fence: clip the position, zero the outward speed."""
        for i in idx:
            p = np.clip(self.pos[i], lo, hi)
            v = np.where((self.pos[i] < lo) | (self.pos[i] > hi), 0.0, self.vel[i])
            self.bodies[i].position, self.bodies[i].velocity = tuple(p), tuple(v)
            self.pos[i], self.vel[i] = p, v

    def place(self, i: int, xy, agl_m: float) -> None:
        """Teleport drone ``i`` to ``xy`` at ``agl_m``, at rest (tests and the fidelity measurements)."""
        self.bodies[i].position = tuple(float(v) for v in xy)
        self.bodies[i].velocity = (0.0, 0.0)
        self.pos[i], self.vel[i] = xy, 0.0
        self.alt_msl[i] = self.map.elevation_at(np.asarray(xy, dtype=float)[None])[0] + agl_m
        self.agl[i] = agl_m

    def home_legs(self) -> Callable[[], tuple[np.ndarray, np.ndarray, np.ndarray]]:
        """A call giving (base, energy_wh, ground_speed_mps), each (N,): the return leg the autopilot's
        low-battery failsafe would fly from where each drone is now, in its wind estimate
        (:meth:`Autopilot.home_legs`). It holds copies of the positions now (the mean wind field and the
        bases are fixed), so calling it later gives the same."""
        return functools.partial(self._home_legs_at, self.pos.copy(), self.agl.copy())

    def _home_legs_at(self, pos: np.ndarray, agl_m: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return self.autopilot.home_legs(pos, agl_m, self.wind.mean_at(pos, agl_m), self.rows)

    def step(self, actions: np.ndarray) -> WorldStep:
        """Advance this world one control step (it must be its batch's only world): see :meth:`WorldBatch.step`."""
        if self.batch.k != 1:
            raise ValueError("World.step: this world is one of a batch of "
                             f"{self.batch.k}; step the batch (WorldBatch.step)")
        return self.batch.step(np.asarray(actions)[None])[0]

    def _after_physics(self, t: float, alive0: np.ndarray, over_base: np.ndarray, events: list[Event]):
        """The phases of a step after the physics, up to the sensor's look: docking and losses,
        zones, intruders, coverage. Returns ((lost, new, redundant, refresh), the camera frames
        to detect on or None)."""
        self.t_s = t
        self.step_count += 1
        self._dock(t, alive0, over_base, events)
        lost = self._losses(t, alive0, events)
        alive = self.alive
        self._zones(t, alive, events)
        self._move_intruders(t, alive, events)
        new, red, refresh = self.coverage.scan(t, self.pos, self.agl, self.scanning)
        frames = self._look(t)
        return (lost, new, red, refresh), frames

    def _dock(self, t: float, alive0: np.ndarray, over_base: np.ndarray, events: list[Event]) -> None:
        """Drones on a pad dock (and stop scanning); events for the ones that docked or left."""
        docked_now = alive0 & over_base & (self.agl <= DOCK_AGL_M)
        for i in np.nonzero(docked_now != self.docked)[0]:
            events.append(Event(t, "dock" if docked_now[i] else "undock", drone=int(i)))
        self.docked = docked_now
        self.scanning &= ~self.docked

    def _losses(self, t: float, alive0: np.ndarray, events: list[Event]) -> np.ndarray:
        """Retire the drones lost this step (crashes, terrain, battery, failures); return them (N,) bool."""
        lost_reason = self._loss_reasons(t, alive0)
        lost = lost_reason >= 0
        kinds = {CRASHED: "crash", BATTERY_EMPTY: "battery_empty", FAILED: "failure", LANDED_OUT: "landed_out"}
        for i in np.nonzero(lost)[0]:
            self.status[i] = lost_reason[i]
            events.append(Event(t, kinds[int(lost_reason[i])], drone=int(i), x_m=float(self.pos[i, 0]),
                                y_m=float(self.pos[i, 1])))
            body = self.bodies[i]
            self.space.remove(body, *body.shapes)
            self.bodies[i] = None
        if lost.any():
            self._refresh_order()
        alive = self.alive
        self.vel[~alive] = 0.0
        self.scanning &= alive
        self.broadcasting &= alive
        return lost

    def _loss_reasons(self, t: float, alive0: np.ndarray) -> np.ndarray:
        """Per drone the status it is lost with this step, or -1; a crash wins over an empty battery,
        which wins over landing out (touching down away from a base), which wins over a failure."""
        lost_reason = np.full(self.n, -1, dtype=np.int8)
        crashed = self.agl < -1e-6  # into the terrain
        if self._crashed_now:
            crashed[list(self._crashed_now)] = True
        lost_reason[alive0 & crashed] = CRASHED
        self._crashed_now = set()
        empty_wh = (1.0 - self.sc.battery.usable_fraction) * self.sc.battery.capacity_wh
        flat = alive0 & (self.battery_wh <= empty_wh) & (lost_reason < 0)
        lost_reason[flat] = BATTERY_EMPTY
        out = alive0 & self.landing & ~self.docked & (self.agl <= DOCK_AGL_M) & (lost_reason < 0)
        lost_reason[out] = LANDED_OUT
        fail = self._failures(t, alive0, lost_reason)
        lost_reason[fail & (lost_reason < 0)] = FAILED
        return lost_reason

    def _failures(self, t: float, alive0: np.ndarray, lost_reason: np.ndarray) -> np.ndarray:
        """Drones hit by a scheduled failure due by ``t`` or by a random one this step, (N,) bool."""
        sc = self.sc
        fail = np.zeros(self.n, dtype=bool)
        for k, ev in enumerate(sc.failures.scheduled):
            if not self._failures_done[k] and t >= ev.time_s:
                self._failures_done[k] = True
                cand = np.nonzero(alive0 & (lost_reason < 0))[0]
                n_fail = int(round(ev.fraction * np.count_nonzero(alive0)))
                if n_fail and len(cand):
                    fail[self.rng_failures.choice(cand, size=min(n_fail, len(cand)), replace=False)] = True
        if sc.failures.random_rate_per_h > 0:
            p_fail = 1.0 - np.exp(-sc.failures.random_rate_per_h * self.dt_s / 3600.0)
            fail |= alive0 & (self.rng_failures.random(self.n) < p_fail) & (lost_reason < 0)
        return fail

    def _zones(self, t: float, alive: np.ndarray, events: list[Event]) -> None:
        """Jamming and no-fly state of the drones, with enter/leave events."""
        m = self.map
        self.jam = m.jamming_at(self.pos) * alive
        jammed = self.jam > 0
        for i in np.nonzero(alive & (jammed != self.was_jammed))[0]:
            events.append(Event(t, "jam_enter" if jammed[i] else "jam_leave", drone=int(i)))
        self.was_jammed = jammed
        nf = m.in_no_fly(self.pos) & alive & ~self.docked
        for i in np.nonzero(nf & ~self.in_no_fly)[0]:
            events.append(Event(t, "no_fly_enter", drone=int(i)))
        self.in_no_fly = nf

    def _move_intruders(self, t: float, alive: np.ndarray, events: list[Event]) -> None:
        """Intruders move (and new ones spawn); spawn and exit events."""
        it = self.intruders
        spawned, exited = it.step(t, self.dt_s, self.pos[alive], self.rng_intruders)
        for i in spawned:
            events.append(Event(t, "spawn", intruder=i, x_m=float(it.xy[i, 0]), y_m=float(it.xy[i, 1])))
        for i in exited:
            events.append(Event(t, "exit", intruder=i, text="detected" if it.detected[i] else "missed"))

    def _look(self, t: float):
        """The sensor's look from the scanning drones: the camera's frames (None: no frames to detect on)."""
        it = self.intruders
        half = self.coverage.half_width_m(self.agl)
        act = np.nonzero(it.active)[0]
        return self.sensor.look(self.pos, self.agl, half, self.scanning, it.xy[act], self.decoys.xy,
                                self.decoys.emitter_xy, self.rng_sensor, vel_mps=self.vel, jam=self.jam,
                                intruder_ids=act, intruder_kind=it.kind[act], t_s=t)

    def _detect(self, t: float, events: list[Event], det) -> tuple[np.ndarray, np.ndarray, tuple[np.ndarray, ...]]:
        """Alerts from the look (``det``: the detector's detections on its frames), matched to intruders
        and merged with recent ones. Returns per-drone detections and false alarms, and the kept
        alerts (xy, drone, intruder, first)."""
        sc, it = self.sc, self.intruders
        act = np.nonzero(it.active)[0]
        a_drone, a_xy, a_visual = self.sensor.alerts(det)
        a_track = None
        if sc.tracking.enabled:
            a_track, a_xy, a_drone = self._track(t, a_drone, a_xy, a_visual, events)
        merged = np.zeros(len(a_xy), dtype=bool)
        if a_track is None and sc.sensor.alert_merge_s > 0:
            recent = self.alerts_xy[self.alerts_t > t - sc.sensor.alert_merge_s]
            merged = repeat_alerts(a_xy, recent, sc.sensor.match_radius_m)
        a_match = match_alerts(a_xy, it.xy[act], act, sc.sensor.match_radius_m)
        detections, false_alarms, a_first = self._score_alerts(t, a_xy, a_drone, a_match, merged, events, a_track)
        keep = ~merged | a_first
        a_xy, a_drone, a_match, a_first = a_xy[keep], a_drone[keep], a_match[keep], a_first[keep]
        self._add_alerts(t, a_xy, a_drone)
        return detections, false_alarms, (a_xy, a_drone, a_match, a_first)

    def _score_alerts(self, t: float, a_xy: np.ndarray, a_drone: np.ndarray, a_match: np.ndarray,
                      merged: np.ndarray, events: list[Event], a_track: np.ndarray | None = None
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Credit each alert: a first true alert is a detection, an unmatched one that repeats no
        recent alert a false alarm (``a_track``: the track each alert is, for the events; with the
        tracker also a ``track_confirmed`` event per alert). Returns (detections (N,), false alarms
        (N,), first (A,) bool)."""
        it = self.intruders
        a_first = np.zeros(len(a_xy), dtype=bool)
        detections = np.zeros(self.n)
        false_alarms = np.zeros(self.n)
        for k in range(len(a_xy)):
            j, i = int(a_match[k]), int(a_drone[k])
            where = {"drone": i, "x_m": float(a_xy[k, 0]), "y_m": float(a_xy[k, 1])}
            if a_track is not None:
                where["track"] = int(a_track[k])
                events.append(Event(t, "track_confirmed", intruder=j, **where))
            if j < 0:
                if merged[k]:
                    continue
                false_alarms[i] += 1
                events.append(Event(t, "false_alarm", **where))
            elif not it.detected[j]:
                it.detected[j] = True
                it.detect_t[j] = t
                a_first[k] = True
                detections[i] += 1
                events.append(Event(t, "detection", intruder=j, text=f"time to detect {t - it.spawn_t[j]:.0f} s",
                                    **where))
        return detections, false_alarms, a_first

    def _track(self, t: float, a_drone: np.ndarray, a_xy: np.ndarray, a_visual: np.ndarray,
               events: list[Event]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """This step's detections into the tracker; returns the alerts: (track id, xy, drone whose
        detection confirmed it) of each track confirmed now that has not alerted yet (a track fused
        into one that had alerted carries that alert over). Duplicates the last step's sharing
        revealed are fused first."""
        bank = self.tracks
        fused = bank.fuse_duplicates()
        for removed, kept in fused.merged.tolist():
            if removed in self._alerted:
                self._alerted.add(kept)
        look = np.nonzero(self.scanning)[0]
        half = self.coverage.half_width_m(self.agl[look])
        close = a_visual & (self.agl[a_drone] <= self.sc.tracking.confirm_max_agl_m)
        ev = bank.step(t, a_xy, self._alert_cov(a_drone, a_visual), a_drone, close, look, self.pos[look], half)
        row = {i: k for k, i in enumerate(bank.ids.tolist())}  # bank index of each track id
        for kind, ids in (("track_new", ev.created), ("track_rejected", ev.rejected), ("track_lost", ev.lost)):
            for i in ids.tolist():
                xy = bank.x[row[i], :2] if i in row else (np.nan, np.nan)
                events.append(Event(t, kind, track=i, x_m=float(xy[0]), y_m=float(xy[1])))
        confirmed = (*fused.confirmed.tolist(), *ev.confirmed.tolist())
        if not confirmed:
            return np.zeros(0, dtype=np.int64), np.zeros((0, 2)), np.zeros(0, dtype=np.int64)
        live = bank.live
        new = [i for i in confirmed if i not in self._alerted and i in row and live[row[i]]]
        self._alerted.update(new)
        by_det = {int(i): int(d) for d, i in zip(a_drone.tolist(), ev.det_track.tolist(), strict=True)}
        drone = [by_det.get(i, int(np.argmax(bank.known[:, row[i]]))) for i in new]
        return np.array(new, dtype=np.int64), bank.x[[row[i] for i in new], :2], np.array(drone, dtype=np.int64)

    def _alert_cov(self, a_drone: np.ndarray, a_visual: np.ndarray) -> np.ndarray:
        """(A, 2, 2) covariance of each alert's ground position: the sensor's, or an emitter's spread."""
        sc, agl = self.sc, self.agl[a_drone]
        if len(agl) == 0:
            return np.zeros((0, 2, 2))
        if sc.sensor.kind == "camera":
            cov = detection_covariance(sc.sensor, sc.tracking, agl)
        else:
            cov = analytic_covariance(sc.sensor, agl)
        if not a_visual.all():
            cov[~a_visual] = isotropic_covariance(EMITTER_SPREAD_M)[0]
        return cov.reshape(-1, 2, 2)

    def _links(self, t: float, alive: np.ndarray, events: list[Event], nbr: np.ndarray, in_range: np.ndarray) -> None:
        """This step's radio links ``nbr`` (from :meth:`Comms.links_batch`), with comms-loss events."""
        self.nbr = nbr
        heard = (nbr >= 0).any(1)
        for i in np.nonzero(alive & self.broadcasting & in_range & ~heard & self.had_links)[0]:
            events.append(Event(t, "comms_loss", drone=int(i)))
        self.had_links = heard

    def _share(self) -> None:
        """Coverage knowledge and alerts shared over this step's links."""
        self.coverage.knowledge = self.comms.merge(self.coverage.knowledge, self.nbr)
        if len(self.tracks):
            self.tracks.known = self.comms.merge(self.tracks.known, self.nbr, op=np.logical_or)
        if self.alerts_known.shape[1]:
            self.alerts_known = self.comms.merge(self.alerts_known, self.nbr, op=np.logical_or)

    def _add_alerts(self, t: float, xy: np.ndarray, drone: np.ndarray) -> None:
        keep = self.alerts_t >= t - self.sc.comms.alert_ttl_s
        self.alerts_xy = np.concatenate([self.alerts_xy[keep], xy])
        self.alerts_t = np.concatenate([self.alerts_t[keep], np.full(len(xy), t)])
        known_new = np.zeros((self.n, len(xy)), dtype=bool)
        known_new[drone, np.arange(len(xy))] = True
        self.alerts_known = np.concatenate([self.alerts_known[:, keep], known_new], axis=1)


for _field in (*(f[0] for f in DRONE_FIELDS), "nbr"):
    setattr(World, _field, _PerDrone(_field))


class _BodyTable:
    """Where the drones of a batch's worlds sit in their pymunk body records (what :mod:`pymunk.batch`
    reads and writes, in each space's native order, world after world), with the buffers of those
    reads and writes. Built from each world's record map (:meth:`World._refresh_order`); stale once a
    world has rebuilt its map."""

    def __init__(self, worlds: list[World]):
        self.orders = [w._order for w in worlds]
        starts = np.cumsum([0, *(w._n_rows for w in worlds)])
        self.record = np.concatenate([s + w._rows for s, w in zip(starts[:-1], worlds, strict=True)])
        self.drone = np.concatenate([w.rows.start + w._order for w in worlds])
        self.force = np.zeros((starts[-1], 2))  # records that are no drone (the static body) stay at 0
        self.force_bufs = []
        for a, b in zip(starts[:-1], starts[1:], strict=True):
            buf = pb.Buffer()
            buf.set_float_buf(self.force[a:b])
            self.force_bufs.append(buf)
        self.state = pb.Buffer()

    def current(self, worlds: list[World]) -> bool:
        return all(o is w._order for o, w in zip(self.orders, worlds, strict=True))


class WorldBatch:
    """K worlds stepped as one: the per-drone state of all of them in (K N, ...) arrays (world k's
    drones are rows k N .. k N + N - 1), so the speed loop, drag, climb, energy and autopilot run
    once for every drone of every world. Each :class:`World` keeps what is its own (scenario, map,
    pymunk space, intruders, coverage, alerts, random streams) and is reset on its own. Every
    operation on the batch's arrays is elementwise per drone, and each world draws from its own
    streams in the order a single world does, so world k of a batch is bit-identical to a single
    world of its scenario reset with the same generator.

    ``scenario``: one scenario for all ``n_worlds`` worlds, or a list of one per world (then
    ``n_worlds`` may be left out); they must agree on :data:`BATCH_SHARED`."""

    def __init__(self, scenario: Scenario | list[Scenario], n_worlds: int | None = None,
                 border_map: BorderMap | None = None):
        scenarios = _scenarios_of(scenario, n_worlds)
        check_batchable(scenarios)
        self.scenarios, self.k = scenarios, len(scenarios)
        self.sc = scenario = scenarios[0]
        maps = _maps_of(scenarios, border_map)
        self.power = RotorPowerModel.from_config(scenario.drone)
        self.n = n = scenario.swarm.n_drones
        self.max_force_n = tilt_thrust_n(scenario)
        self.dt_s = scenario.episode.control_dt_s
        self.sub = scenario.episode.physics_substeps
        self.FENCE_MARGIN_M = World.FENCE_MARGIN_M
        self.shared: dict = {}  # what the env views of its worlds derive from the scenario alike, built once
        rows = self.k * n
        for name, shape, dtype in DRONE_FIELDS:
            setattr(self, name, np.zeros((rows, *shape), dtype=dtype))
        self.nbr = np.full((rows, scenario.comms.max_messages_per_step), -1, dtype=np.int64)
        self.worlds: list[World] = []
        for k, (sc, m) in enumerate(zip(scenarios, maps, strict=True)):
            like = next((w for w in self.worlds if w.sc is sc and w.map is m), None)
            self.worlds.append(World(self, k, sc, m, like=like))
        # each world's wind field draws its own gusts; the mean field is its scenario's
        self.maps = RowMaps(maps, [w.wind for w in self.worlds], n)
        self.autopilot = Autopilot(scenario, self.maps, self.power)
        self.autopilot.reset(rows)
        for w in self.worlds:
            w.autopilot = self.autopilot

    @property
    def alive(self) -> np.ndarray:
        return self.status == ACTIVE

    def over_base(self) -> np.ndarray:
        """(K N,) bool: within a base of its world's map (horizontally)."""
        m = self.maps
        dx, dy = self.pos[:, 0, None] - m.base_xy[..., 0], self.pos[:, 1, None] - m.base_xy[..., 1]
        return (dx * dx + dy * dy <= m.base_radius_m**2).any(1)

    def on_pad(self) -> np.ndarray:
        """(K N,) bool: live and on a pad now (over a base and low enough to dock)."""
        return self.alive & self.over_base() & (self.agl <= DOCK_AGL_M)

    def reset(self, k: int, rng: np.random.Generator) -> list[Event]:
        """Start a new episode in world ``k`` from ``rng``; the others go on."""
        return self.worlds[k].reset(rng)

    def step(self, actions: np.ndarray) -> list[WorldStep]:
        """Advance every world one control step. ``actions``: (K, N, 5) in [-1, 1]; rows of lost
        drones ignored. Returns one :class:`WorldStep` per world.

        Phases in order: actuate (the autopilot's failsafes override the policy), physics
        substeps, docking and losses, zones, intruders, coverage and sensing, comms."""
        actions = np.asarray(actions).reshape(self.k * self.n, -1)
        t = [w.t_s + self.dt_s for w in self.worlds]
        events: list[list[Event]] = [[] for _ in self.worlds]
        alive0, a, v_cmd, climb_cmd = self._actuate(actions, _Routed(events, t, self.n))
        over_base = self._physics(alive0, v_cmd, climb_cmd)
        after = [w._after_physics(t[k], alive0[w.rows], over_base[w.rows], events[k])
                 for k, w in enumerate(self.worlds)]
        dets = self._detect_all([frames for _, frames in after])
        after = [(*cov, *w._detect(t[k], events[k], det))
                 for k, (w, (cov, _), det) in enumerate(zip(self.worlds, after, dets, strict=True))]
        self._comms(t, events)
        a = a.astype(np.float32)
        return [WorldStep(alive_before=alive0[w.rows], lost=lost, new_cells=new, redundant_cells=red,
                          refresh_cells=refresh, detections=det, false_alarms=fa, alert_xy_m=a_xy,
                          alert_drone=a_drone, alert_intruder=a_match, alert_first=a_first, events=events[k],
                          actions=a[w.rows])
                for k, (w, (lost, new, red, refresh, det, fa, (a_xy, a_drone, a_match, a_first)))
                in enumerate(zip(self.worlds, after, strict=True))]

    def _detect_all(self, frames: list) -> list:
        """The detector on every world's frames in one call; per world its detections (frame
        indices its own), or None where it had no frames."""
        have = [f for f in frames if f is not None]
        if not have:
            return [None] * self.k
        from twin.camera import Frames
        from twin.detector import Detections

        detector = self.worlds[0].sensor.detector
        if len(have) == 1:
            det = detector.detect(have[0], self.sc.sensor.threshold)
            return [det if f is not None else None for f in frames]
        joined = Frames(**{f.name: np.concatenate([getattr(x, f.name) for x in have]) for f in fields(Frames)})
        det = detector.detect(joined, self.sc.sensor.threshold)
        out, start = [], 0
        for f in frames:
            if f is None:
                out.append(None)
                continue
            stop = start + len(f.images)
            k = (det.frame >= start) & (det.frame < stop)
            out.append(Detections(det.frame[k] - start, det.score[k], det.uv_px[k], det.xy_m[k]))
            start = stop
        return out

    def _actuate(self, actions: np.ndarray, events: _Routed) -> tuple[np.ndarray, ...]:
        """Clip the actions and turn them into commands: (alive before the step, clipped
        actions, horizontal velocity command (K N, 2) m/s, climb command (K N,) m/s), after the
        autopilot's overrides. Sets the scanning and broadcasting switches."""
        d = self.sc.drone
        alive0 = self.alive.copy()
        a = np.clip(np.nan_to_num(actions, nan=0.0), -1.0, 1.0)
        a[~alive0] = 0.0
        v_cmd = a[:, 0:2] * d.max_speed_mps
        sp = _norm(v_cmd)[:, None]
        v_cmd = np.where(sp > d.max_speed_mps, v_cmd / np.maximum(sp, 1e-9) * d.max_speed_mps, v_cmd)
        climb_cmd = a[:, 2] * d.max_climb_mps
        self.scanning = alive0 & (a[:, 3] > 0)
        self.broadcasting = alive0 & (a[:, 4] > 0)
        self.wind_est = self.maps.mean_wind(self.pos, self.agl)  # what the autopilot estimates
        self.landing = self.autopilot.command(float("nan"), self, self.wind_est, v_cmd, climb_cmd, events)
        return alive0, a, v_cmd, climb_cmd

    def _physics(self, alive0: np.ndarray, v_cmd: np.ndarray, climb_cmd: np.ndarray) -> np.ndarray:
        """Run the physics substeps of one control step, then the drone-drone contacts of all of them
        (nothing in the substeps reads those); return which drones end it over a base.

        The drones' ``pos`` and ``vel`` mirror their bodies between steps (every write to a body
        writes them too), so the step starts from them."""
        h = self.dt_s / self.sub
        self.energy_used_wh = np.zeros(self.k * self.n)
        over_base = np.zeros(self.k * self.n, dtype=bool)
        # the wind is sampled once per control step and held over the substeps (gusts change
        # over seconds and hundreds of metres; a drone moves at most a few metres per substep)
        gust = gusts_at([w.wind for w in self.worlds], self.pos.reshape(self.k, self.n, 2))
        self.wind_now = self.wind_est + gust.reshape(-1, 2)
        for w in self.worlds:
            w.wind.step(self.dt_s, w.rng_wind)
        path, alt_msl = [self.pos.copy()], []
        for _ in range(self.sub):
            alt_msl.append(self.alt_msl.copy())
            over_base = self._substep(h, alive0, v_cmd, climb_cmd)
            path.append(self.pos.copy())
        self._swept_contacts(np.stack(path), np.stack(alt_msl), alive0)
        self.total_energy_wh += self.energy_used_wh
        return over_base

    def _substep(self, h: float, alive0: np.ndarray, v_cmd: np.ndarray, climb_cmd: np.ndarray) -> np.ndarray:
        """One physics substep of ``h`` seconds; return which drones are over a base."""
        over_base, grounded = self._climb(h, alive0, climb_cmd)
        air_speed, force = self._forces(h, alive0, v_cmd, grounded)
        self._set_forces(force)
        for w in self.worlds:
            w.space.step(h)
        self._get_bodies()
        self._geofence()
        self.alt_msl = self.alt_msl + self.vz * h
        self._draw_energy(h, alive0, grounded, air_speed)
        elev = self.maps.elevation_at(self.pos)
        ground_ok = (over_base | self.landing) & (self.alt_msl < elev)
        self.alt_msl = np.where(ground_ok, elev, self.alt_msl)
        self.agl = self.alt_msl - elev
        return over_base

    _bodies: _BodyTable | None = None  # built on the first step, rebuilt when a world rebuilt its space or lost drones

    def _body_table(self) -> _BodyTable:
        if self._bodies is None or not self._bodies.current(self.worlds):
            self._bodies = _BodyTable(self.worlds)
        return self._bodies

    def _set_forces(self, force: np.ndarray) -> None:
        """Apply ``force`` (K N, 2) N to the drones' bodies, world by world."""
        tab = self._body_table()
        tab.force[tab.record] = force[tab.drone]
        for w, buf in zip(self.worlds, tab.force_bufs, strict=True):
            pb.set_space_bodies(w.space, pb.BodyFields.FORCE, buf)

    def _get_bodies(self) -> None:
        """Read every world's bodies (one buffer, world after world) into ``pos`` and ``vel``."""
        tab = self._body_table()
        buf = tab.state
        buf.clear()
        for w in self.worlds:
            pb.get_space_bodies(w.space, _PV_FIELDS, buf)
        rec = np.frombuffer(memoryview(buf.float_buf()), dtype=np.float64).reshape(-1, _PV_LAYOUT.float_stride)
        rec = rec[tab.record]
        p, v = _PV_LAYOUT[pb.BodyFields.POSITION][0], _PV_LAYOUT[pb.BodyFields.VELOCITY][0]
        self.pos[tab.drone] = rec[:, p : p + 2]
        self.vel[tab.drone] = rec[:, v : v + 2]

    def _geofence(self) -> None:
        """Stop the live drones that left their map's box (less 1 m) at its edge."""
        lo, hi = self.maps.lo + 1.0, self.maps.hi - 1.0
        out = np.nonzero(((self.pos < lo) | (self.pos > hi)).any(1) & self.alive)[0]
        if len(out):
            k = out // self.n
            for kk in np.unique(k).tolist():
                r = kk * self.n
                self.worlds[kk]._fence(out[k == kk] - r, lo[r], hi[r])

    def _swept_contacts(self, path: np.ndarray, alt_msl: np.ndarray, alive: np.ndarray) -> None:
        """Crashes between drones whose straight paths over a substep came within two radii at
        overlapping altitude (the altitude at the substep's start). ``path``: (S + 1, K N, 2) the
        positions at the control step's start and after each of its S substeps; ``alt_msl``: (S, K N).

        A pair that comes that close in substep s is within two radii plus twice the largest move of
        any drone in s at the end of s, so within that plus twice the largest drift of any drone from
        its end-of-step position now: one search (:meth:`pairs_within`) at that radius over the
        end positions gives a superset of every substep's candidates, and the exact test decides."""
        idx = np.nonzero(alive & ~self.docked)[0]
        if len(idx) < 2:
            return
        r2 = 2 * self.sc.drone.radius_m
        p = path[:, idx]
        move = _norm(p[1:] - p[:-1]).max()
        drift = _norm(p - p[-1]).max()
        a, b = self.pairs_within(idx, r2 + 2 * move + 2 * drift + CONTACT_SLACK_M)
        if len(a) == 0:
            return
        d0 = path[:-1, a] - path[:-1, b]
        dd = (path[1:, a] - path[1:, b]) - d0
        t = np.clip(-(d0 * dd).sum(-1) / np.maximum((dd * dd).sum(-1), 1e-12), 0.0, 1.0)
        closest = _norm(d0 + t[..., None] * dd)
        hit = ((closest < r2) & (np.abs(alt_msl[:, a] - alt_msl[:, b]) < r2)).any(0)
        for i in (*a[hit].tolist(), *b[hit].tolist()):
            k, j = divmod(i, self.n)
            self.worlds[k]._crashed_now.add(j)

    def pairs_within(self, idx: np.ndarray, radius_m: float) -> tuple[np.ndarray, np.ndarray]:
        """(a, b): the pairs of drone rows ``idx`` of one world within ``radius_m`` horizontally, from one
        k-d tree over every world (the world index as a third coordinate ``WORLD_GAP_M`` apart)."""
        pts = np.column_stack([self.pos[idx], (idx // self.n) * WORLD_GAP_M])
        pairs = cKDTree(pts).query_pairs(radius_m, output_type="ndarray").reshape(-1, 2)
        return idx[pairs[:, 0]], idx[pairs[:, 1]]

    def _climb(self, h: float, alive0: np.ndarray, climb_cmd: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Autopilot climb rate within the AGL band (down to the ground over a base); set ``vz``
        and return (over a base, grounded on a pad)."""
        d = self.sc.drone
        over_base = self.over_base()
        floor = np.where(over_base | self.landing, 0.0, d.min_agl_m)
        lo = np.clip((floor - self.agl) / h, -d.max_climb_mps, d.max_climb_mps)
        hi = np.clip((d.max_agl_m - self.agl) / h, -d.max_climb_mps, d.max_climb_mps)
        self.vz = np.where(alive0, np.clip(climb_cmd, lo, np.maximum(lo, hi)), 0.0)
        grounded = alive0 & over_base & (self.agl <= DOCK_AGL_M) & (self.vz <= 0.0)
        return over_base, grounded

    def _forces(self, h: float, alive0: np.ndarray, v_cmd: np.ndarray, grounded: np.ndarray):
        """The speed loop's thrust plus drag on each body, (K N, 2) N, and the airspeed (K N,) m/s.

        The speed loop is proportional with a drag feed-forward: it asks for
        m (v_cmd - v) / tau + c |v_cmd - w_est| (v_cmd - w_est), w_est the mean wind it
        estimates, so it holds the commanded ground velocity in steady wind; the total is
        limited to the tilt-limited thrust, beyond which the drone loses ground."""
        d = self.sc.drone
        air = self.vel - self.wind_now
        air_speed = _norm(air)
        air_cmd = v_cmd - self.wind_est
        c = self.power.parasite_coeff
        f_ctrl = d.mass_kg * (v_cmd - self.vel) / d.velocity_time_constant_s
        f_ctrl += c * _norm(air_cmd)[:, None] * air_cmd
        fn = _norm(f_ctrl)[:, None]
        f_ctrl = np.where(fn > self.max_force_n, f_ctrl / np.maximum(fn, 1e-9) * self.max_force_n, f_ctrl)
        f_drag = -c * air_speed[:, None] * air
        force = f_ctrl + f_drag
        force[grounded] = -d.mass_kg * self.vel[grounded] / h  # on the pad: held in place
        force[~alive0] = 0.0
        return air_speed, force

    def _draw_energy(self, h: float, alive0: np.ndarray, grounded: np.ndarray, air_speed: np.ndarray) -> None:
        """Battery drain over ``h`` seconds (avionics only on a pad, which also charges, or
        swaps the pack for a full one after ``swap_time_s`` on the pad)."""
        bat = self.sc.battery
        p_air = self.power.battery_power_w(air_speed, self.vz, self.scanning, self.broadcasting)
        p = np.where(grounded, self.power.avionics_w, p_air) * alive0
        self.energy_used_wh += p * h / 3600.0
        self.docked_s = np.where(grounded, self.docked_s + h, 0.0)
        if bat.swap_time_s > 0:
            swapped = grounded & (self.docked_s >= bat.swap_time_s) & (self.docked_s - h < bat.swap_time_s)
            self.battery_wh = np.where(swapped, bat.capacity_wh, self.battery_wh - p * h / 3600.0)
            return
        charge = np.where(grounded, bat.charge_w, 0.0)
        self.battery_wh = np.minimum(self.battery_wh + (charge - p) * h / 3600.0, bat.capacity_wh)

    def _comms(self, t: list[float], events: list[list[Event]]) -> None:
        """Links, knowledge and alert sharing, and orders from the bases. The link budgets of the worlds
        that share a radio model go through one call (:meth:`Comms.links_batch`); the merges stay per
        world (over one world's rows they keep in cache; over the whole batch they were 6x slower)."""
        alive = self.alive
        for comms, ks, rows in self._radio_groups():
            rngs = [self.worlds[k].rng_comms for k in ks]
            nbr, in_range, terms = comms.links_batch(self.pos[rows], self.alt_msl[rows], alive[rows],
                                                     self.broadcasting[rows], rngs)
            for j, k in enumerate(ks):
                w, r = self.worlds[k], slice(j * self.n, (j + 1) * self.n)
                w._links(t[k], alive[w.rows], events[k], nbr[r], in_range[r])
                w._share()
            self.command_ok[rows] = comms.commands(alive[rows], rngs, terms)

    def _radio_groups(self) -> list[tuple[Comms, list[int], slice | np.ndarray]]:
        """The worlds grouped by the radio model they share, in world order: (model, worlds, their rows)."""
        groups: dict[int, tuple[Comms, list[int]]] = {}
        for k, w in enumerate(self.worlds):
            groups.setdefault(id(w.comms), (w.comms, []))[1].append(k)
        if len(groups) == 1:
            return [(*groups.popitem()[1], slice(None))]
        return [(c, ks, np.concatenate([np.arange(k * self.n, (k + 1) * self.n) for k in ks]))
                for c, ks in groups.values()]
