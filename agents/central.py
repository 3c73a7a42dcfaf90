"""Centralized control: one planner with the global view, orders sent over the comms model.

The planner (at the base stations) sees everything in ``env.oracle()``. It splits
the corridor along the border into as many equal segments as there are drones on
patrol, gives each drone the segment nearest to it in west-to-east order, and sends
it a boustrophedon route over that segment (:func:`agents.baselines.lawnmower`,
lanes one camera swath apart), starting at the route's waypoint nearest the drone.
It re-plans whenever the set of drones on patrol changes: a drone is lost, goes home
to recharge or takes off again. It also schedules the returns: it orders a drone home
when its battery covers the way back with a 1.5x margin.

Orders reach a drone only when ``oracle.command_ok`` is true for it that step (range
to a base station and jamming, see ``twin.comms``). A drone that misses a re-plan
keeps flying its last route and the planner retries every step until the order gets
through; a drone that misses the order to go home flies on until its own on-board
failsafe (the same energy rule with margin 1.0) sends it back. That is the real
weakness of centralization, modelled rather than assumed.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from agents.baselines import PATROL, FlightParams, Pilot, WaypointRoute, lane_spacing_m, lawnmower


@dataclass
class CentralParams:
    """Tuning of the central planner."""

    flight: FlightParams = field(default_factory=lambda: FlightParams(speed_mps=12.0))  # as the idleness patroller
    failsafe_margin: float = 1.0  # on-board return margin when the planner's order does not arrive


class CentralControl:
    """Partition, boustrophedon routes, scheduled returns; orders only over working links."""

    name = "central"
    uses_global_state = True

    def __init__(self, params: CentralParams | None = None):
        self.params = params or CentralParams()

    def reset(self, env, seed: int | None = None) -> None:
        self.pilot = Pilot(env, self.params.flight)
        o = env.oracle()
        self.map = o.map
        self.spacing_m = lane_spacing_m(self.pilot.patrol_agl_m, env.scenario.sensor.fov_deg)
        n = self.pilot.n
        self.routes: list[WaypointRoute | None] = [None] * n
        self.pending: list[WaypointRoute | None] = [None] * n
        self.home_ordered = np.zeros(n, dtype=bool)
        self.patrol_set: tuple[int, ...] = ()
        self.index = {a: i for i, a in enumerate(env.possible_agents)}

    def _plan(self, o, drones: list[int]) -> None:
        """New routes for ``drones`` (on patrol), delivered as links allow."""
        order = sorted(drones, key=lambda i: o.pos_m[i, 0])
        edges = np.linspace(0.0, self.map.length_m, len(order) + 1)
        for k, i in enumerate(order):
            wp = lawnmower(self.map, edges[k], edges[k + 1], self.spacing_m, self.pilot.boxes)
            start = int(np.argmin(np.linalg.norm(wp - o.pos_m[i], axis=1)))
            self.pending[i] = WaypointRoute(wp, start)

    def act(self, obs, env):
        o = env.oracle()
        pilot = self.pilot
        pilot.observe(o)
        live = [self.index[a] for a in obs if o.alive[self.index[a]]]
        for i in live:
            if pilot.mode[i] == PATROL and not self.home_ordered[i] and o.command_ok[i] and pilot.home_needed(
                    i, o, self.params.flight.return_margin):
                self.home_ordered[i] = True
        patrol = tuple(i for i in live if pilot.mode[i] == PATROL and not self.home_ordered[i])
        if patrol != self.patrol_set:
            self.patrol_set = patrol
            self._plan(o, list(patrol))
        for i in live:
            if self.pending[i] is not None and o.command_ok[i]:
                self.routes[i], self.pending[i] = self.pending[i], None
        out = {}
        for i in live:
            a = env.possible_agents[i]
            margin = np.inf if self.home_ordered[i] else self.params.failsafe_margin
            home = pilot.maybe_home(i, o, margin)
            if home is not None:
                out[a] = home
                continue
            self.home_ordered[i] = False
            look = pilot.confirming(i, o)
            if look is not None:
                out[a] = look
                continue
            route = self.routes[i]
            if route is None:
                out[a] = pilot.goto(i, o, o.pos_m[i])
                continue
            out[a] = pilot.goto(i, o, route.target(o.pos_m[i], self.params.flight.waypoint_radius_m))
        return out
