"""The autopilot's failsafes and flight envelope: what a real flight controller does
whatever the policy commands.

Each control step, before physics, :meth:`Autopilot.command` puts every airborne drone in
one mode and turns the policy's velocity and climb commands into the autopilot's:

* ``policy`` -- the policy flies.
* ``return`` -- fly straight to the base that costs the least energy to reach, at the
  best-range airspeed, hold altitude, descend over the pad and dock; then back to
  ``policy``. On the way it keeps ``traffic_separation_m`` vertically from every airborne
  drone within ``traffic_radius_m`` horizontally, as a traffic-collision avoidance system
  resolves a conflict: of each such pair the higher climbs and the lower descends (equal
  altitudes: the higher index climbs), each at the full rate, a drone in another mode left as it
  is; one with as many conflicts asking it up as down keeps its command. So drones flying home
  along converging legs pass over one another, and one waits above the pad while the one under it
  docks. Entered when the battery holds no more than the energy to get there
  (``return_legs``: distance, the autopilot's wind estimate and the rotor power
  model, times 1 + ``return_margin``) plus the critical reserve (DJI's smart
  return-to-home), or on data-link loss / at the geofence when those actions say so.
* ``land`` -- descend in place at the maximum rate; touching down away from a base ends
  the drone's mission as ``landed_out`` (not a crash). Entered at the critical charge
  (PX4's BAT_CRIT_THR).
* ``hold`` -- hover where it is (data-link loss with ``hold``, until the link is back;
  at the geofence a held drone still takes commands that point back inside).

A zero horizontal command (and ``hold``) holds *position*, as a multirotor's position
mode does with centred sticks: the spot is latched and gusts are flown back at
0.5 m/s per metre off it (at most 3 m/s).

A docked drone below ``low_fraction`` of its charge stays on the pad. The wind warning
fires when the 10-min mean wind at the drone times the gust factor exceeds its top
airspeed: the speed at which the tilt-limited thrust m g tan(tilt) equals drag. Every
mode change and warning is an :class:`~twin.records.Event`.
"""

from __future__ import annotations

import numpy as np

from twin.config import Scenario
from twin.energy import GRAVITY_MPS2, RotorPowerModel
from twin.records import Event

POLICY, RETURN, LAND, HOLD = 0, 1, 2, 3
MODE_NAMES = ("policy", "return", "land", "hold")
MIN_GROUND_SPEED_MPS = 0.5  # a base that the return leg cannot make this much headway to is unreachable
RETURN_SPEEDS = 12  # airspeeds tried for the return leg: into a headwind the cheapest is faster
WIND_CLEAR = 0.9  # the wind warning clears below this share of its limit
FENCE_CLEAR_M = 20.0  # a drone this far back inside the geofence can trip it again
HOLD_GAIN_PER_S = 0.5  # position hold: speed command per metre off the held spot
HOLD_MAX_MPS = 3.0


def tilt_thrust_n(sc: Scenario) -> float:
    """The largest horizontal force the airframe makes while holding its weight, m g tan(tilt_max)."""
    d = sc.drone
    return float(d.mass_kg * GRAVITY_MPS2 * np.tan(np.deg2rad(d.max_tilt_deg)))


def top_airspeed_mps(sc: Scenario, power: RotorPowerModel) -> float:
    """The airspeed at which drag uses all the tilt-limited thrust."""
    return float(np.sqrt(tilt_thrust_n(sc) / max(power.parasite_coeff, 1e-12)))


def best_range_airspeed_mps(power: RotorPowerModel, top_mps: float) -> float:
    """The airspeed with the least battery energy per metre, P(V) / V, up to ``top_mps``."""
    v = np.linspace(1.0, max(top_mps, 1.0), 400)
    return float(v[np.argmin(power.battery_power_w(v) / v)])


def cheapest_legs(energy_wh: np.ndarray, ground_mps: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(base, energy_wh, ground_speed_mps), each (N,): of the (N, B) return legs, each drone's cheapest
    (ground speed 0 where no base can be reached)."""
    best = np.argmin(energy_wh, axis=1)
    r = np.arange(len(best))
    wh = energy_wh[r, best]
    return best, wh, np.where(np.isfinite(wh), ground_mps[r, best], 0.0)


class Autopilot:
    def __init__(self, sc: Scenario, maps, power: RotorPowerModel):
        """``maps``: the batch's :class:`twin.world.RowMaps` (bases and bounds per drone row)."""
        self.cfg, self.sc, self.maps, self.power = sc.failsafe, sc, maps, power
        self.top_airspeed_mps = top_airspeed_mps(sc, power)
        self.return_airspeed_mps = best_range_airspeed_mps(power, self.top_airspeed_mps)
        self.wind_limit_mps = self.top_airspeed_mps / self.cfg.gust_factor
        # the return leg's candidate airspeeds, from the still-air best-range speed up to (nearly) the top;
        # camera and radio on: the estimate must hold whatever the policy switches
        self.leg_airspeed_mps = np.linspace(self.return_airspeed_mps, 0.98 * self.top_airspeed_mps, RETURN_SPEEDS)
        self.leg_power_w = power.battery_power_w(self.leg_airspeed_mps, 0.0, True, True)
        self.hover_power_w = power.hover_power_w
        self.mode = np.zeros(0, dtype=np.int8)

    @property
    def floor_wh(self) -> float:
        """The charge at which the critical failsafe acts: the unusable share plus the critical reserve."""
        cap = self.sc.battery.capacity_wh
        return (1.0 - self.sc.battery.usable_fraction) * cap + self.cfg.critical_fraction * cap

    def reset(self, n: int) -> None:
        """State for ``n`` drones (all the drones of a batch of worlds), every one in policy mode."""
        self.mode = np.zeros(n, dtype=np.int8)
        self.target = np.zeros(n, dtype=np.int64)
        self.link_down_s = np.zeros(n)
        self.link_lost = np.zeros(n, dtype=bool)
        self.warned = np.zeros(n, dtype=bool)
        self.low_warned = np.zeros(n, dtype=bool)
        self.fenced = np.zeros(n, dtype=bool)
        self.hold_xy = np.full((n, 2), np.nan)

    def reset_rows(self, rows: slice) -> None:
        """Back to the start state for the drones in ``rows`` (one world of a batch starting anew)."""
        for name in ("mode", "target", "link_down_s", "link_lost", "warned", "low_warned", "fenced"):
            getattr(self, name)[rows] = 0
        self.hold_xy[rows] = np.nan

    def return_legs(self, xy: np.ndarray, agl_m: np.ndarray, wind_mps: np.ndarray,
                    rows: slice | np.ndarray = slice(None)) -> tuple[np.ndarray, np.ndarray]:
        """(energy_wh, ground_speed_mps), each (N, B): the battery energy to fly straight to each
        base in the wind ``wind_mps`` (N, 2) and descend onto it, at the airspeed (from the
        best-range one up to the top) that costs the least energy per ground metre, and the
        ground speed it makes; inf energy where no airspeed makes headway. ``rows``: the batch's
        rows the drones are (default all)."""
        base_xy, base_ok = self.maps.base_xy[rows], self.maps.base_ok[rows]
        d = base_xy - xy[:, None]  # (N, B, 2)
        dist = np.sqrt((d * d).sum(-1))
        u = d / np.maximum(dist, 1e-9)[..., None]
        w_along = (wind_mps[:, None] * u).sum(-1)[..., None]  # (N, B, 1)
        w_cross2 = np.maximum((wind_mps**2).sum(-1)[:, None, None] - w_along**2, 0.0)
        va2 = self.leg_airspeed_mps**2  # (V,)
        ground = w_along + np.sqrt(np.maximum(va2 - w_cross2, 0.0))  # (N, B, V)
        ok = (w_cross2 < va2) & (ground > MIN_GROUND_SPEED_MPS)
        per_m = np.where(ok, self.leg_power_w / np.maximum(ground, MIN_GROUND_SPEED_MPS), np.inf)
        best = np.argmin(per_m, axis=-1)[..., None]
        cruise_wh = np.where(base_ok, dist * np.take_along_axis(per_m, best, -1)[..., 0] / 3600.0, np.inf)
        descend_wh = self.hover_power_w * np.maximum(agl_m, 0.0) / self.sc.drone.max_climb_mps / 3600.0
        return cruise_wh + descend_wh[:, None], np.take_along_axis(ground, best, -1)[..., 0]

    def home_legs(self, xy: np.ndarray, agl_m: np.ndarray, wind_mps: np.ndarray,
                  rows: slice | np.ndarray = slice(None)) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(base, energy_wh, ground_speed_mps), each (N,): each drone's cheapest return leg of
        :meth:`return_legs`, the one the low-battery return flies."""
        return cheapest_legs(*self.return_legs(xy, agl_m, wind_mps, rows))

    def command(self, t: float, w, wind: np.ndarray, v_cmd: np.ndarray, climb_cmd: np.ndarray,
                events: list[Event]) -> np.ndarray:
        """Update the modes from the world ``w`` and its mean wind estimate ``wind`` (N, 2), and
        override the commands in place; return which drones descend to the ground wherever
        they are (``land``)."""
        alive, cap = w.alive, self.sc.battery.capacity_wh
        self._wind_warning(t, alive, wind, events)
        self.mode[w.docked & ((self.mode == RETURN) | (self.mode == LAND))] = POLICY  # home, or landed on a pad
        airborne = alive & ~w.docked
        e_base, self._ground_mps = self.return_legs(w.pos, w.agl, wind)
        self._battery(t, w, airborne, e_base, events)
        self._link(t, w, airborne, events)
        self._geofence(t, w, airborne, v_cmd, events)
        self.mode[~alive] = POLICY
        self._fly(w, v_cmd, climb_cmd)
        on_pad_low = w.on_pad() & (w.battery_wh < self.cfg.low_fraction * cap)
        v_cmd[on_pad_low] = 0.0
        climb_cmd[on_pad_low] = np.minimum(climb_cmd[on_pad_low], 0.0)
        return self.mode == LAND

    def _enter(self, t: float, idx: np.ndarray, mode: int, why: str, events: list[Event], w) -> None:
        for i in idx:
            self.mode[i] = mode
            events.append(Event(t, f"failsafe_{MODE_NAMES[mode]}", drone=int(i), x_m=float(w.pos[i, 0]),
                                y_m=float(w.pos[i, 1]), text=why))

    def _wind_warning(self, t: float, alive: np.ndarray, wind: np.ndarray, events: list[Event]) -> None:
        speed = np.sqrt((wind * wind).sum(1))
        over = alive & ((speed > self.wind_limit_mps) | (self.warned & (speed > WIND_CLEAR * self.wind_limit_mps)))
        for i in np.nonzero(over & ~self.warned)[0]:
            events.append(Event(t, "wind_warning", drone=int(i), text=f"mean wind {speed[i]:.1f} m/s, "
                                f"limit {self.wind_limit_mps:.1f} m/s"))
        self.warned = over

    def _battery(self, t: float, w, airborne: np.ndarray, e_base: np.ndarray, events: list[Event]) -> None:
        cfg, floor_wh = self.cfg, self.floor_wh
        crit = airborne & (w.battery_wh <= floor_wh)
        if cfg.critical_action == "land":
            self._enter(t, np.nonzero(crit & (self.mode != LAND))[0], LAND, "critical battery", events, w)
        best, home_wh, _ = cheapest_legs(e_base, self._ground_mps)
        need = home_wh * (1.0 + cfg.return_margin) + floor_wh
        # no base reachable against the wind: nothing to return to (the critical level lands it)
        flying_itself = (self.mode == POLICY) | (self.mode == HOLD)
        low = airborne & ~crit & np.isfinite(need) & (w.battery_wh <= need) & flying_itself
        if cfg.low_battery_action == "warn":
            for i in np.nonzero(low & ~self.low_warned)[0]:
                events.append(Event(t, "battery_low", drone=int(i), text=f"{w.battery_wh[i]:.1f} Wh"))
            self.low_warned = low
            return
        self.target[low] = best[low]
        mode = RETURN if cfg.low_battery_action == "return" else LAND
        self._enter(t, np.nonzero(low)[0], mode, "low battery", events, w)

    def _link(self, t: float, w, airborne: np.ndarray, events: list[Event]) -> None:
        cfg = self.cfg
        self.link_down_s = np.where(w.command_ok, 0.0, self.link_down_s + w.dt_s)
        lost = airborne & (self.link_down_s >= cfg.link_loss_timeout_s)
        for i in np.nonzero(lost & ~self.link_lost)[0]:
            events.append(Event(t, "link_lost", drone=int(i), text=f"no ground-station link for "
                                f"{self.link_down_s[i]:.0f} s, action {cfg.link_loss_action}"))
        new = lost & ~self.link_lost & (self.mode == POLICY)
        if cfg.link_loss_action == "hold":
            self._enter(t, np.nonzero(new)[0], HOLD, "data-link loss", events, w)
        elif cfg.link_loss_action == "return":
            self.target[new] = self._nearest_base(new, w.pos[new])
            self._enter(t, np.nonzero(new)[0], RETURN, "data-link loss", events, w)
        self.mode[~lost & (self.mode == HOLD)] = POLICY
        self.link_lost = lost

    def _geofence(self, t: float, w, airborne: np.ndarray, v_cmd: np.ndarray, events: list[Event]) -> None:
        """At the fence: hold (only commands pointing back inside pass) or return."""
        lo, hi, m = self.maps.lo, self.maps.hi, w.FENCE_MARGIN_M
        low = w.pos <= lo + m
        high = w.pos >= hi - m
        at = airborne & (low | high).any(1)
        near = (w.pos <= lo + m + FENCE_CLEAR_M) | (w.pos >= hi - m - FENCE_CLEAR_M)
        for i in np.nonzero(at & ~self.fenced)[0]:
            events.append(Event(t, "geofence", drone=int(i), x_m=float(w.pos[i, 0]), y_m=float(w.pos[i, 1]),
                                text=f"action {self.cfg.geofence_action}"))
        if self.cfg.geofence_action == "return":
            new = at & ~self.fenced & (self.mode == POLICY)
            self.target[new] = self._nearest_base(new, w.pos[new])
            self._enter(t, np.nonzero(new)[0], RETURN, "geofence", events, w)
        else:
            outward = (low & (v_cmd < 0)) | (high & (v_cmd > 0))
            v_cmd[at[:, None] & outward] = 0.0
        self.fenced = at | (self.fenced & airborne & near.any(1))

    def _hold_position(self, w, v_cmd: np.ndarray) -> None:
        """Zero commands fly back to the spot latched when the drone's command went to zero."""
        still = ~(v_cmd != 0.0).any(1) & w.alive & ~w.docked
        fresh = still & np.isnan(self.hold_xy[:, 0])
        self.hold_xy[fresh] = w.pos[fresh]
        self.hold_xy[~still] = np.nan
        back = (self.hold_xy[still] - w.pos[still]) * HOLD_GAIN_PER_S
        sp = np.sqrt((back * back).sum(1))[:, None]
        v_cmd[still] = back * np.minimum(1.0, HOLD_MAX_MPS / np.maximum(sp, 1e-9))

    def _nearest_base(self, rows: np.ndarray, xy: np.ndarray) -> np.ndarray:
        """The nearest base of each of the drones ``rows`` (a mask), at ``xy``."""
        return np.argmin(((xy[:, None] - self.maps.base_xy[rows]) ** 2).sum(-1), axis=1)

    def _fly(self, w, v_cmd: np.ndarray, climb_cmd: np.ndarray) -> None:
        """Commands of the drones the autopilot flies."""
        d = self.sc.drone
        hold, land, ret = self.mode == HOLD, self.mode == LAND, self.mode == RETURN
        v_cmd[hold | land] = 0.0
        climb_cmd[hold] = 0.0
        self._hold_position(w, v_cmd)
        climb_cmd[land] = -d.max_climb_mps
        if not ret.any():
            return
        rows = np.nonzero(ret)[0]
        to = self.maps.base_xy[rows, self.target[ret]] - w.pos[ret]
        dist = np.sqrt((to * to).sum(1))
        ground = self._ground_mps[rows, self.target[ret]]
        ground = np.where(ground > MIN_GROUND_SPEED_MPS, ground, d.max_speed_mps)  # no headway: try anyway
        speed = np.minimum(np.minimum(ground, d.max_speed_mps), dist / 2.0)  # slow down over the last metres
        v_cmd[ret] = to / np.maximum(dist, 1e-9)[:, None] * speed[:, None]
        over = dist <= 0.5 * self.maps.base_radius_m[rows, self.target[ret]]
        climb_cmd[ret] = np.where(over, -d.max_climb_mps, 0.0)
        self._traffic(w, ret, climb_cmd)

    def _traffic(self, w, ret: np.ndarray, climb_cmd: np.ndarray) -> None:
        """Vertical resolution of conflicts for the drones flying home (``ret``): see the module docstring."""
        cfg = self.cfg
        idx = np.nonzero(w.alive & ~w.docked)[0]
        if cfg.traffic_radius_m <= 0 or len(idx) < 2:
            return
        a, b = w.pairs_within(idx, cfg.traffic_radius_m)
        alt = w.alt_msl
        close = (np.abs(alt[a] - alt[b]) < cfg.traffic_separation_m) & (ret[a] | ret[b])
        a, b = a[close], b[close]
        a_up = np.where((alt[a] > alt[b]) | ((alt[a] == alt[b]) & (a > b)), 1, -1)
        vote = np.zeros(len(ret), dtype=np.int64)  # climbs minus descents each drone's conflicts ask for
        np.add.at(vote, a, a_up)
        np.add.at(vote, b, -a_up)
        move = ret & (vote != 0)
        climb_cmd[move] = np.sign(vote[move]) * self.sc.drone.max_climb_mps
