"""Intruders (ground truth) and decoys.

Intruders arrive by a Poisson process (``rate_per_h``) at entry points drawn by
weight, on foot or in a vehicle, and walk a waypoint route from the border to the
corridor's far edge. Evasive ones route through forest where they can and freeze
while a drone is within ``evasive_freeze_m``. Decoys are static ground objects that
sensors can mistake for intruders; emitters are false radio sources that make
drones nearby raise alerts. Ground truth is for scoring and the reward only:
observations never contain it.
"""

from __future__ import annotations

import numpy as np

from twin.config import DecoyConfig, IntruderConfig
from twin.terrain import FOREST, BorderMap

FOOT, VEHICLE = 0, 1


class Intruders:
    def __init__(self, cfg: IntruderConfig, border_map: BorderMap):
        self.cfg = cfg
        self.map = border_map
        n_wp = cfg.waypoints + 1
        self._n_wp = n_wp
        self.xy = np.zeros((0, 2))
        self.route = np.zeros((0, n_wp, 2))
        self.leg = np.zeros(0, dtype=np.int64)
        self.speed = np.zeros(0)
        self.kind = np.zeros(0, dtype=np.int8)
        self.evasive = np.zeros(0, dtype=bool)
        self.active = np.zeros(0, dtype=bool)
        self.detected = np.zeros(0, dtype=bool)
        self.spawn_t = np.zeros(0)
        self.detect_t = np.zeros(0)
        self.exit_t = np.zeros(0)
        fy, fx = np.nonzero((border_map.land_cover == FOREST) & border_map.corridor)
        cx, cy = border_map.grid.centers()
        self._forest_xy = np.stack([cx[fy, fx], cy[fy, fx]], 1) if len(fy) else np.zeros((0, 2))

    @property
    def count(self) -> int:
        return len(self.xy)

    def _spawn(self, n: int, t_s: float, rng: np.random.Generator, fraction_done=None) -> None:
        if n == 0:
            return
        m, cfg = self.map, self.cfg
        ex = m.entry_x_m[rng.choice(len(m.entry_x_m), size=n, p=m.entry_weight)]
        ex = np.clip(ex + rng.normal(0.0, 40.0, n), 0.0, m.length_m)
        start = np.stack([ex, m.border_y(ex) + 0.5], 1)
        xe = np.clip(ex + rng.normal(0.0, 300.0, n), 0.0, m.length_m)
        end = np.stack([xe, m.border_y(xe) + m.depth_m + 1.0], 1)
        kind = (rng.random(n) < cfg.vehicle_fraction).astype(np.int8)
        evasive = rng.random(n) < cfg.evasive_fraction
        lo = np.where(kind == VEHICLE, cfg.vehicle_speed_mps[0], cfg.foot_speed_mps[0])
        hi = np.where(kind == VEHICLE, cfg.vehicle_speed_mps[1], cfg.foot_speed_mps[1])
        speed = rng.uniform(lo, hi)
        route = np.zeros((n, self._n_wp, 2))
        for k in range(1, self._n_wp):
            frac = k / self._n_wp
            p = start + (end - start) * frac
            p[:, 0] += rng.normal(0.0, 150.0, n)
            if len(self._forest_xy):
                # evasive intruders swap the waypoint for the nearest of a few forest samples
                cand = self._forest_xy[rng.integers(0, len(self._forest_xy), (n, 8))]
                d = ((cand - p[:, None, :]) ** 2).sum(-1)
                best = cand[np.arange(n), d.argmin(1)]
                p = np.where(evasive[:, None], best, p)
            route[:, k - 1] = p
        route[:, -1] = end
        xy = start
        leg = np.zeros(n, dtype=np.int64)
        if fraction_done is not None:  # initial intruders already part-way along
            xy = start + (route[:, 0] - start) * fraction_done[:, None]
        self.xy = np.concatenate([self.xy, xy])
        self.route = np.concatenate([self.route, route])
        self.leg = np.concatenate([self.leg, leg])
        self.speed = np.concatenate([self.speed, speed])
        self.kind = np.concatenate([self.kind, kind])
        self.evasive = np.concatenate([self.evasive, evasive])
        self.active = np.concatenate([self.active, np.ones(n, dtype=bool)])
        self.detected = np.concatenate([self.detected, np.zeros(n, dtype=bool)])
        self.spawn_t = np.concatenate([self.spawn_t, np.full(n, t_s)])
        self.detect_t = np.concatenate([self.detect_t, np.full(n, np.nan)])
        self.exit_t = np.concatenate([self.exit_t, np.full(n, np.nan)])

    def reset(self, rng: np.random.Generator) -> list[int]:
        self.__init__(self.cfg, self.map)
        n0 = self.cfg.initial_count
        self._spawn(n0, 0.0, rng, fraction_done=rng.uniform(0.0, 1.0, n0))
        return list(range(n0))

    def step(self, t_s: float, dt_s: float, drone_xy: np.ndarray, rng: np.random.Generator):
        """Advance by dt; returns (spawned ids, exited ids)."""
        spawned_from = self.count
        n_new = rng.poisson(self.cfg.rate_per_h * dt_s / 3600.0)
        self._spawn(int(n_new), t_s, rng)
        spawned = list(range(spawned_from, self.count))
        act = np.nonzero(self.active)[0]
        if len(act) == 0:
            return spawned, []
        move = np.ones(len(act), dtype=bool)
        ev = self.evasive[act]
        if ev.any() and len(drone_xy):
            d2 = ((self.xy[act][ev][:, None, :] - drone_xy[None]) ** 2).sum(-1).min(1)
            move[np.nonzero(ev)[0][d2 < self.cfg.evasive_freeze_m**2]] = False
        return spawned, self._walk(act[move], t_s, dt_s)

    def _walk(self, moving: np.ndarray, t_s: float, dt_s: float) -> list[int]:
        """Move the intruders ``moving`` by their speed times dt along their routes; returns the ids that
        reached the route's end. Those that stay on their leg move in one array operation, the others
        (a waypoint reached within the step) leg by leg."""
        budget = self.speed[moving] * dt_s
        d = self.route[moving, self.leg[moving]] - self.xy[moving]
        dist = np.hypot(d[:, 0], d[:, 1])
        on_leg = (budget > 0) & ~(dist <= budget)
        i = moving[on_leg]
        self.xy[i] = self.xy[i] + d[on_leg] / dist[on_leg, None] * budget[on_leg, None]
        return [int(i) for i in moving[~on_leg] if self._walk_legs(i, t_s, dt_s)]

    def _walk_legs(self, i: int, t_s: float, dt_s: float) -> bool:
        """Move intruder ``i`` by its speed times dt, waypoint by waypoint; True if it reached the route's end."""
        budget = self.speed[i] * dt_s
        while budget > 0:
            d = self.route[i, self.leg[i]] - self.xy[i]
            dist = float(np.hypot(d[0], d[1]))
            if not dist <= budget:
                self.xy[i] = self.xy[i] + d / dist * budget
                return False
            self.xy[i] = self.route[i, self.leg[i]]
            budget -= dist
            if self.leg[i] == self._n_wp - 1:
                self.active[i] = False
                self.exit_t[i] = t_s
                return True
            self.leg[i] += 1
        return False


class Decoys:
    def __init__(self, cfg: DecoyConfig, border_map: BorderMap):
        self.cfg = cfg
        self.map = border_map
        self.xy = np.zeros((0, 2))
        self.emitter_xy = np.zeros((0, 2))

    def _place(self, n: int, rng: np.random.Generator) -> np.ndarray:
        x = rng.uniform(0.0, self.map.length_m, n)
        y = self.map.border_y(x) + rng.uniform(0.05, 0.95, n) * self.map.depth_m
        return np.stack([x, y], 1)

    def reset(self, rng: np.random.Generator) -> None:
        self.xy = self._place(self.cfg.count, rng)
        self.emitter_xy = self._place(self.cfg.emitters, rng)
