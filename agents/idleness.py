"""Decentralized idleness-greedy patrol over a Voronoi partition among neighbours.

The strong classical baseline (the paper has none like it). Each drone, using only
what it knows itself:

* its own row of ``knowledge_last_seen`` (what it saw plus what peers' broadcasts
  merged into it, on the knowledge grid) and its own position, AGL and battery;
* the positions carried by the messages it heard (``oracle.neighbors[i]``), kept
  for ``forget_s`` seconds: a neighbour not heard for longer has vanished (failed,
  jammed, out of range) and the partition is recomputed without it.

Its region is the Voronoi cell of its position among itself and the neighbours it
remembers. It flies to the region cell with the highest score
``min(idleness, cap) - travel_weight * travel time`` (idleness-greedy with a
distance cost, after Chevaleyre, "Theoretical analysis of the multi-agent patrolling
problem", IAT 2004, and Machado et al., MABS 2002), keeps that target until the
cell is seen (by anyone it hears of) or leaves its region, and picks again.
Cells in or near no-fly zones are never targets and the pilot flies around them.
With ``border_weight`` > 0 the idleness of a cell at depth d into the corridor counts
``1 + border_weight * exp(-d / border_band_m)`` times (a priority-weighted idleness):
every intruder crosses the border band first, so looking there more often finds
intruders sooner after they enter, at the price of looking less often deeper in.
The extra weight also follows the map's crossing hot-spots (``map.entry_x_m`` and
``map.entry_weight``: the scenario's ``entry_points`` and the map builder's, the prior
an operator briefs a patrol with): a cell at along-border position x and depth d
counts ``entry_weight * h(x) * exp(-d / border_band_m)`` more, where h is the
hot-spots' weight-mixed Gaussian bump (``entry_spread_m`` wide) scaled to 1 at its
peak. This is on by default (``entry_weight`` 10): on the camera over 10 seeds it
raised detection from 78.0 to 90.2 % in ``normal`` and from 67.4 to 80.7 % in
``adversarial`` for 2.6 and 6.3 points of coverage (docs/detector.md); 0 gives the
plain idleness patrol, which covers the most. In the twin intruders do cross at the
hot-spots, so the prior is exact here; a real briefing is not.

Flight: patrol AGL 80 m (112 m camera swath at the 70 degree FOV, one knowledge cell
wide, above the 70 m mast; per-frame detection there, :func:`twin.sensing.detectability`,
is 79 % of its best-altitude value in clear air with the default sensor), lower in fog
and rain (:func:`agents.baselines.patrol_height_m`: 60 m in ``storm``), ground speed
12 m/s, above the 9.3 m/s minimum-power speed: it draws 96 W against 91 W but sweeps
30 % more ground per second, and a 1200 s episode uses under half the battery. Every
drone broadcasts every step (its knowledge is worth the 2 W). Battery returns as in :class:`agents.baselines.Pilot`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from agents.baselines import FlightParams, Pilot, in_boxes


@dataclass
class IdlenessParams:
    """Tuning of the idleness-greedy patroller."""

    flight: FlightParams = field(default_factory=lambda: FlightParams(speed_mps=12.0))  # see module doc
    forget_s: float = 10.0  # a neighbour not heard for this long is dropped from the partition
    idleness_cap_tau: float = 2.0  # idleness above cap * tau counts as cap * tau (never-seen cells)
    travel_weight: float = 0.5  # seconds of idleness traded per second of flight to the cell
    border_weight: float = 0.0  # a cell at the border counts its idleness (1 + this) times (module doc)
    border_band_m: float = 250.0  # ... and the extra weight falls off as exp(-depth / band) into the corridor
    entry_weight: float = 10.0  # a border cell at the busiest hot-spot counts its idleness 1 + this times (doc)
    entry_spread_m: float = 100.0  # standard deviation of each hot-spot's bump along the border

    def check(self) -> None:
        """ValueError naming the first parameter out of its range."""
        positive = ("idleness_cap_tau", "border_band_m", "entry_spread_m")
        names = ("forget_s", "idleness_cap_tau", "travel_weight", "border_weight", "border_band_m",
                 "entry_weight", "entry_spread_m")
        for name in names:
            value = getattr(self, name)
            ok = value > 0 if name in positive else value >= 0
            if not (ok and np.isfinite(value)):
                want = "> 0" if name in positive else ">= 0"
                raise ValueError(f"idleness parameter {name} is {value}, expected a finite number {want}")


class IdlenessPatroller:
    """Each drone: go to the stalest reachable cell of its own Voronoi region."""

    name = "idleness"
    uses_global_state = False

    def __init__(self, params: IdlenessParams | None = None):
        self.params = params or IdlenessParams()

    def reset(self, env, seed: int | None = None) -> None:
        p = self.params
        p.check()
        self.pilot = Pilot(env, p.flight)
        o = env.oracle()
        kx, ky = o.knowledge_grid.centers()
        centers = np.stack([kx.ravel(), ky.ravel()], 1)
        ok = o.knowledge_corridor & ~in_boxes(centers, self.pilot.boxes)
        self.cells = np.nonzero(ok)[0]
        self.centers = centers[self.cells]
        depth_m = np.maximum(self.centers[:, 1] - self.pilot.map.border_y(self.centers[:, 0]), 0.0)
        self.weight = 1.0 + self._border_bonus(self.centers[:, 0], depth_m)
        self.tau_s = o.revisit_window_s
        self.reach_m = 0.5 * o.knowledge_grid.cell_m
        n = self.pilot.n
        self.heard_t = np.full((n, n), -np.inf)
        self.heard_xy = np.zeros((n, n, 2))
        self.target = np.full(n, -1, dtype=np.int64)
        self.target_seen = np.zeros(n)
        self.index = {a: i for i, a in enumerate(env.possible_agents)}

    def _border_bonus(self, x_m: np.ndarray, depth_m: np.ndarray) -> np.ndarray:
        """The extra weight of cells at along-border position x and depth d (module doc)."""
        p, m = self.params, self.pilot.map
        bonus = np.full(len(x_m), p.border_weight)
        if p.entry_weight > 0 and len(m.entry_x_m):
            z = (x_m[:, None] - m.entry_x_m[None]) / p.entry_spread_m
            hot = np.exp(-0.5 * z**2) @ m.entry_weight
            bonus = bonus + p.entry_weight * hot / hot.max()
        return bonus * np.exp(-depth_m / p.border_band_m)

    def _listen(self, o) -> None:
        for i in np.nonzero(o.alive)[0]:
            js = o.neighbors[i]
            js = js[js >= 0]
            self.heard_t[i, js] = o.t_s
            self.heard_xy[i, js] = o.pos_m[js]  # the position each message carried

    def _region(self, i: int, o) -> np.ndarray:
        """Drone i's Voronoi region (indices into ``self.cells``) and its distance to every cell."""
        recent = (o.t_s - self.heard_t[i] <= self.params.forget_s)
        recent[i] = False
        dx = self.centers - o.pos_m[i]
        d_me = np.sqrt(np.einsum("ij,ij->i", dx, dx))
        if not recent.any():
            return np.arange(len(self.cells)), d_me
        dn = self.centers[:, None, :] - self.heard_xy[i, recent][None]
        d_nb2 = np.einsum("ijk,ijk->ij", dn, dn).min(1)
        mine = np.nonzero(d_me**2 <= d_nb2)[0]
        return (mine if len(mine) else np.arange(len(self.cells))), d_me

    def _choose(self, i: int, o, region: np.ndarray | None = None, d_me: np.ndarray | None = None) -> int:
        p = self.params
        if region is None:
            region, d_me = self._region(i, o)
        know = o.knowledge_last_seen[i, self.cells[region]]
        idle = np.minimum(o.t_s - know, p.idleness_cap_tau * self.tau_s)
        score = self.weight[region] * idle - p.travel_weight * d_me[region] / self.pilot.speed_mps
        return int(region[np.argmax(score)])

    def act(self, obs, env):
        o = env.oracle()
        self.pilot.observe(o)
        self._listen(o)
        out = {}
        for a in obs:
            i = self.index[a]
            if not o.alive[i]:
                continue
            home = self.pilot.maybe_home(i, o)
            if home is not None:
                self.target[i] = -1
                out[a] = home
                continue
            look = self.pilot.confirming(i, o)
            if look is not None:
                out[a] = look
                continue
            k = self.target[i]
            region, d_me = self._region(i, o)
            if k >= 0:
                seen = o.knowledge_last_seen[i, self.cells[k]] > self.target_seen[i]
                reached = d_me[k] < self.reach_m
                if seen or reached or not np.isin(k, region):
                    k = -1
            if k < 0:
                k = self._choose(i, o, region, d_me)
                self.target[i] = k
                self.target_seen[i] = o.knowledge_last_seen[i, self.cells[k]]
            out[a] = self.pilot.goto(i, o, self.centers[k])
        return out
