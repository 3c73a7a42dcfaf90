"""Learned policies: the networks the trainers share, and the ``marl`` / ``.pt`` policies.

``load_shipped(env)`` is the built-in policy ``marl`` (weights in
``agents/weights/marl_mappo.pt``); ``load_checkpoint(path, env)`` loads any
``policy.pt`` or checkpoint written by ``bordertwin train``. Both return a
decentralized :class:`MarlPolicy`: each drone runs the same actor on its own
observation only (the agent index and swarm fraction in the observation are its
role features), so a policy trained at one swarm size flies any other.

Actions are deterministic: the MAPPO Gaussian's mean, the MADDPG actor, or
QMIX's greedy Q-value mapped through ``twin.wrappers.action_table`` (all 27 rows, or
the 9 that hold altitude: :func:`discrete_rows`).
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable
from importlib import resources
from pathlib import Path

import numpy as np
import torch
from torch import nn

from agents import checkpoint
from agents.baselines import (
    OBSTACLE_LEAD_S,
    FlightParams,
    Obstacles,
    Pilot,
    no_fly_boxes,
    patrol_height_m,
    upwind_leash_mps,
)
from agents.experiment import MAX_HIDDEN
from agents.policy import PolicyError
from twin.wrappers import action_table

SHIPPED = "marl_mappo.pt"
SEPARATION_ALT_M = 10.0  # peers further apart vertically than this are not a collision risk
GEOFENCE_LOOKAHEAD_S = 3.0  # how far ahead a command is checked against the no-fly boxes
OBS_AGL_SLACK_M = 0.5  # the obstacle floor ignores a drone this little below it (the float32 observation's rounding)
MAX_OBS_DIM = 1 << 16  # largest observation size a checkpoint may declare (a damaged one is not allocated)


def mlp(n_in: int, hidden: int, n_out: int, out_gain: float = 1.0) -> nn.Sequential:
    net = nn.Sequential(nn.Linear(n_in, hidden), nn.Tanh(), nn.Linear(hidden, hidden), nn.Tanh(),
                        nn.Linear(hidden, n_out))
    for layer in net:
        if isinstance(layer, nn.Linear):
            nn.init.orthogonal_(layer.weight, np.sqrt(2) if layer is not net[-1] else out_gain)
            nn.init.zeros_(layer.bias)
    return net


def polyak(net: nn.Module, target: nn.Module, tau: float) -> None:
    """target <- (1 - tau) target + tau net, parameter by parameter (soft target update)."""
    with torch.no_grad():
        for p, pt in zip(net.parameters(), target.parameters(), strict=True):
            pt.mul_(1 - tau).add_(tau * p)


class GaussianActor(nn.Module):
    """MAPPO actor: diagonal Gaussian over the 5 action dims, state-independent std."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: int, init_log_std: float = -0.5):
        super().__init__()
        self.mean = mlp(obs_dim, hidden, act_dim, out_gain=0.01)
        with torch.no_grad():
            self.mean[-1].bias[3:] = 0.5  # start with camera and radio on (scan, comm > 0)
        self.log_std = nn.Parameter(torch.full((act_dim,), float(init_log_std)))

    def dist(self, obs: torch.Tensor) -> torch.distributions.Normal:
        return torch.distributions.Normal(self.mean(obs), self.log_std.exp().expand(obs.shape[0], -1))

    def deterministic(self, obs: torch.Tensor) -> torch.Tensor:
        return self.mean(obs).clamp(-1.0, 1.0)


class DeterministicActor(nn.Module):
    """MADDPG actor: tanh-bounded action."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: int):
        super().__init__()
        self.net = mlp(obs_dim, hidden, act_dim, out_gain=0.01)
        with torch.no_grad():
            self.net[-1].bias[3:] = 0.5  # start with camera and radio on (scan, comm > 0)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.net(obs))

    def deterministic(self, obs: torch.Tensor) -> torch.Tensor:
        return self(obs)


class QNetwork(nn.Module):
    """QMIX agent network: one Q-value per discrete action."""

    def __init__(self, obs_dim: int, n_actions: int, hidden: int):
        super().__init__()
        self.net = mlp(obs_dim, hidden, n_actions)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.net(obs)


DISCRETE_ACTIONS = {"discrete27": np.arange(27), "discrete9": np.arange(0, 27, 3)}
"""Rows of ``twin.wrappers.action_table`` a discrete actor chooses from: all, or the hold-altitude ones
(the table has (hold, climb, descend) for each of its 9 directions)."""


def discrete_rows(action: str) -> np.ndarray:
    if action not in DISCRETE_ACTIONS:
        raise PolicyError(f"unknown discrete action set {action!r} (one of {', '.join(DISCRETE_ACTIONS)})")
    return DISCRETE_ACTIONS[action]


def build_actor(algo: str, obs_dim: int, hidden: int, action: str = "discrete27") -> nn.Module:
    """A fresh actor of ``algo``; ``action`` (the checkpoint spec's) sets QMIX's number of outputs."""
    if algo == "mappo":
        return GaussianActor(obs_dim, 5, hidden)
    if algo == "maddpg":
        return DeterministicActor(obs_dim, 5, hidden)
    if algo == "qmix":
        return QNetwork(obs_dim, len(discrete_rows(action)), hidden)
    raise PolicyError(f"unknown algorithm {algo!r} (one of mappo, maddpg, qmix)")


class MarlPolicy:
    """A trained actor flying every drone from its own observation, behind four shields
    that act on the actor's output at flight time (training runs the raw actor unless
    MAPPO's ``shield`` option puts the same shields into its rollouts), after the
    classical baselines' active confirmation:

    * active confirmation (``confirm``; False turns it off): a drone that knows of a
      tentative track within ``FlightParams.confirm_radius_m`` and is nearer to it than
      every peer it hears flies over it, down to ``confirm_agl_m``, to look again, for at
      most ``confirm_dwell_s`` (``agents.baselines.Pilot.confirming``, the very logic of
      ``rule``, ``central`` and ``idleness``), flown with ``flight``, the baselines'
      :class:`~agents.baselines.FlightParams` (``--sweep policy.flight.confirm_agl_m=40,50``
      varies one as ``policy.confirm_agl_m`` does for a baseline). What it reads is on-board knowledge: its own
      position, the tracks its tracker holds or heard of, and the peers it hears now
      (``env.oracle()``'s per-drone ``track_known`` and ``neighbors``). Docked drones are
      left to the actor.

    * upwind leash (``reach_mps``; 0 turns it off): an airborne drone whose way home makes less
      than ``reach_mps`` ground speed against the wind and would use more than ``reach_share`` of
      its charge above the autopilot's floor flies toward that base instead of its command until
      one of the two no longer holds (:func:`agents.baselines.upwind_leash_mps`, the
      baselines' ``FlightParams.reach_mps``; the estimate is its own autopilot's, ``env.oracle()``'s
      ``home_ground_speed_mps``), around the geofence's boxes. Applied after confirmation and before
      the other shields.
    * separation (``separation_m``; 0 turns it off): a drone with a peer it hears closer
      than ``separation_m`` horizontally and within ``SEPARATION_ALT_M`` vertically gets
      a velocity command away from it, scaled by how close it is, and a climb (peer
      below) or descent (peer above); from its own neighbour observation only.
    * geofence (``geofence_m``; 0 turns it off): the published no-fly polygons (static
      map data, read once at reset from ``env.oracle().map``), as boxes grown by
      ``geofence_m``. A drone whose command would carry it into a box within
      ``GEOFENCE_LOOKAHEAD_S`` loses the velocity component that points into it (it
      slides along the edge); a drone inside a box is sent out through the nearest
      edge. Its own position comes from its observation.
    * obstacle floor (``obstacle_floor``; False turns it off): the published masts and ridges
      (``agents.baselines.Obstacles``, read once at reset, as the baselines' pilot reads
      them). An airborne drone lower than 10 m above one near its way ahead (its commanded
      velocity for ``OBSTACLE_LEAD_S``) climbs at least as fast as the pilot would make it;
      its own position and AGL come from its observation. Applied last, so no other
      shield can push a drone into a mast.
    * weather ceiling (``weather_ceiling``; False turns it off): in weather that brings the
      baselines' patrol down (:func:`agents.baselines.patrol_height_m`: fog and rain, 60 m in
      ``storm``), an airborne drone above the top of their patrol band there (that height plus
      four ``FlightParams.agl_stagger_m``: 68 m in ``storm``) descends at least (AGL - ceiling) /
      (2 max_climb). The weather is the scenario's forecast, read once at reset; the AGL comes from
      the observation. In clear air, and weather that does not lower the patrol, it never acts."""

    uses_global_state = False

    def __init__(self, algo: str, actor: nn.Module, name: str = "marl", separation_m: float = 15.0,
                 geofence_m: float = 30.0, action: str = "discrete27", confirm: bool = True,
                 obstacle_floor: bool = True, weather_ceiling: bool = True, reach_mps: float = 8.0,
                 reach_share: float = 0.25):
        self.algo, self.actor, self.name = algo, actor.eval(), name
        self.reach_mps, self.reach_share = float(reach_mps), float(reach_share)
        self.weather_ceiling = bool(weather_ceiling)
        self._ceiling_m = np.inf
        self.separation_m = float(separation_m)
        self.geofence_m = float(geofence_m)
        self.confirm = bool(confirm)
        self.obstacle_floor = bool(obstacle_floor)
        self._obstacles, self._max_climb = None, 0.0
        self.flight = FlightParams()  # how a confirming drone flies; its own confirm is not read (``confirm`` is)
        self._pilot, self._env, self._index = None, None, {}
        self.table = torch.from_numpy(action_table()[discrete_rows(action)]) if algo == "qmix" else None
        self._codec, self._polygons, self._max_speed, self._leash_boxes = None, (), 0.0, ()
        self._step = 0  # control steps acted since reset (named when the actor's output is not finite)

    def reset(self, env, seed: int | None = None) -> None:
        self._step = 0
        base = getattr(env, "unwrapped", env)
        self._codec = base.obs_codec  # decodes the own position and the neighbours from an observation
        self._max_speed = base.scenario.drone.max_speed_mps
        m = base.oracle().map
        self._polygons = tuple(m.no_fly_polygons)
        self._obstacles = Obstacles.of(m)
        # the leash flies around the geofence's boxes, then the bare zones
        self._leash_boxes = (no_fly_boxes(m, self.geofence_m), no_fly_boxes(m, 0.0)) if self.geofence_m > 0 else ()
        self._max_climb = base.scenario.drone.max_climb_mps
        self._ceiling_m = self.ceiling_m(base.scenario)
        self._env, self._index = base, {a: i for i, a in enumerate(base.possible_agents)}
        self._pilot = Pilot(base, dataclasses.replace(self.flight, confirm=True)) if self.confirm else None

    def confirming(self, names: list[str], act: np.ndarray, view: Callable | None = None) -> np.ndarray:
        """Active confirmation: ``act`` (N, 5) with each drone that takes a tentative track flying
        over it instead (see the class docstring); unchanged when ``confirm`` is off. ``view``: gives
        the env's oracle view (default ``env.oracle``; :meth:`act` shares one between the two users)."""
        if self._pilot is None:
            return act
        o = (view or self._env.oracle)()
        if not len(o.track_id):
            return act
        out = act.copy()
        for row, name in enumerate(names):
            i = self._index[name]
            look = None if o.docked[i] else self._pilot.confirming(i, o)
            if look is not None:
                out[row] = look
        return out

    def leash(self, names: list[str], act: np.ndarray, view: Callable | None = None) -> np.ndarray:
        """The upwind leash: ``act`` (N, 5) with each drone it holds flying toward its way home's base
        (unchanged before :meth:`reset`, which gives it the env to read); ``view`` as for :meth:`confirming`."""
        if self.reach_mps <= 0 or self._env is None:
            return act
        rows = np.array([self._index[n] for n in names], dtype=np.int64)
        v = upwind_leash_mps((view or self._env.oracle)(), rows, self.reach_mps, self._max_speed, self._leash_boxes,
                             self.reach_share)
        held = ~np.isnan(v[:, 0])
        if not held.any():
            return act
        out = act.copy()
        out[held, 0:2] = v[held] / self._max_speed
        return out

    def geofence(self, obs: np.ndarray, act: np.ndarray) -> np.ndarray:
        """The geofence: ``act`` (N, 5) with commands into a no-fly box (grown by geofence_m) removed."""
        if self.geofence_m <= 0 or not self._polygons:
            return act
        xy = self._codec.own_xy_m(obs)
        v = act[:, 0:2] * self._max_speed
        out = act.copy()
        for poly in self._polygons:
            lo, hi = poly.min(0) - self.geofence_m, poly.max(0) + self.geofence_m
            inside = np.all((xy > lo) & (xy < hi), axis=1)
            ahead = xy + v * GEOFENCE_LOOKAHEAD_S
            entering = ~inside & np.all((ahead > lo) & (ahead < hi), axis=1)
            for i in np.nonzero(entering)[0]:
                into = ((xy[i] <= lo) & (v[i] > 0)) | ((xy[i] >= hi) & (v[i] < 0))  # axes it crosses the box on
                out[i, 0:2] = np.where(into, 0.0, out[i, 0:2])
            for i in np.nonzero(inside)[0]:
                gaps = np.concatenate([xy[i] - lo, hi - xy[i]])  # to the west, south, east, north edges
                k = int(np.argmin(gaps))
                out[i, 0:2] = 0.0
                out[i, k % 2] = -1.0 if k < 2 else 1.0
        return out

    def separate(self, obs: np.ndarray, act: np.ndarray) -> np.ndarray:
        """The shield: ``act`` (N, 5) nudged away from peers closer than ``separation_m``."""
        if self.separation_m <= 0 or self._codec is None:
            return act
        dxy, dalt, _, present = self._codec.neighbors(obs)
        d = np.hypot(dxy[..., 0], dxy[..., 1])
        close = present & (d < self.separation_m) & (np.abs(dalt) < SEPARATION_ALT_M)
        if not close.any():
            return act
        w = np.where(close, 1.0 - d / self.separation_m, 0.0)
        role = self._codec.agent_index_feature(obs)[:, None]
        ang = np.arange(present.shape[1]) * 2.39996 + role * 7.0  # coincident peers: per-drone direction
        unit = np.where((d > 1e-3)[..., None], dxy / np.maximum(d, 1e-3)[..., None],
                        np.stack([np.cos(ang), np.sin(ang)], -1))
        out = act.copy()
        out[:, 0:2] -= 2.0 * (w[..., None] * unit).sum(1)
        out[:, 2] -= (w * np.sign(dalt)).sum(1)
        return np.clip(out, -1.0, 1.0)

    def climb_over(self, obs: np.ndarray, act: np.ndarray) -> np.ndarray:
        """The obstacle floor: ``act`` (N, 5) with each airborne drone lower than the floor of the masts and
        ridges near its way ahead climbing at least (floor - AGL) / (2 max_climb), as the baselines' pilot."""
        if not self.obstacle_floor or self._obstacles is None or not len(self._obstacles.top_m):
            return act
        xy, agl = self._codec.own_xy_m(obs), self._codec.own_agl_m(obs)
        ahead = xy + act[:, 0:2].astype(np.float64) * self._max_speed * OBSTACLE_LEAD_S
        out = act.copy()
        for i in np.nonzero(~self._codec.docked(obs))[0]:
            below_m = self._obstacles.clear_agl_m(agl[i], xy[i], ahead[i]) - agl[i]
            if below_m > OBS_AGL_SLACK_M:
                out[i, 2] = max(out[i, 2], min(below_m / (2.0 * self._max_climb), 1.0))
        return out

    def ceiling_m(self, scenario) -> float:
        """The weather ceiling's AGL in ``scenario``: the top of the baselines' patrol band there
        (:func:`agents.baselines.patrol_height_m` plus four ``agl_stagger_m``), where the weather lowers
        it below ``patrol_agl_m``; no ceiling (inf) in weather that does not, or with the shield off."""
        f = self.flight
        height = patrol_height_m(f, scenario)
        if not self.weather_ceiling or height >= f.patrol_agl_m:
            return float("inf")
        return float(height + 4 * f.agl_stagger_m)

    def descend_under(self, obs: np.ndarray, act: np.ndarray) -> np.ndarray:
        """The weather ceiling: ``act`` (N, 5) with each airborne drone above :meth:`ceiling_m` descending at
        least (AGL - ceiling) / (2 max_climb), the obstacle floor's rate the other way."""
        if not np.isfinite(self._ceiling_m) or self._codec is None:
            return act
        above_m = self._codec.own_agl_m(obs) - self._ceiling_m
        high = np.nonzero((above_m > OBS_AGL_SLACK_M) & ~self._codec.docked(obs))[0]
        if not len(high):
            return act
        out = act.copy()
        out[high, 2] = np.minimum(out[high, 2], -np.minimum(above_m[high] / (2.0 * self._max_climb), 1.0))
        return out

    def shield(self, obs: np.ndarray, act: np.ndarray) -> np.ndarray:
        """The shields on the actions (N, 5) of drones with observations (N, obs_dim), the obstacle floor last."""
        return self.climb_over(obs, self.descend_under(obs, self.separate(obs, self.geofence(obs, act))))

    @torch.no_grad()
    def act_array(self, obs: np.ndarray) -> np.ndarray:
        x = torch.as_tensor(obs, dtype=torch.float32)
        if self.algo == "qmix":
            return self.table[self.actor(x).argmax(-1)].numpy()
        return self.actor.deterministic(x).numpy()

    def act(self, obs: dict, env) -> dict:
        if not obs:
            return {}
        names = list(obs)
        x = np.stack([obs[k] for k in names])
        raw = self.act_array(x)
        if not np.isfinite(raw).all():
            self._non_finite(names, x, raw)
        self._step += 1
        view = functools.cache(self._env.oracle) if self._env is not None else None  # one view a step, if read
        a = self.shield(x, self.leash(names, self.confirming(names, raw, view), view))
        return {k: a[i] for i, k in enumerate(names)}

    def _non_finite(self, names: list[str], x: np.ndarray, raw: np.ndarray) -> None:
        bad = np.nonzero(~np.isfinite(raw).all(axis=1))[0]
        i = int(bad[0])
        cause = "its observation is finite" if np.isfinite(x[i]).all() else "its observation holds NaN or inf"
        raise PolicyError(f"policy {self.name}: NaN or infinite action for {names[i]} at step {self._step} "
                          f"({len(bad)} of {len(names)} drones; {cause})")


def load_checkpoint(path: Path | str, env=None, name: str | None = None, shipped: bool = False) -> MarlPolicy:
    """A ``policy.pt`` or training checkpoint as a policy; with ``env``, its observation size is checked.
    ``shipped``: the file must be listed in its folder's ``SHA256SUMS`` (it is checked whenever it is listed)."""
    data = checkpoint.load(path, digest_required=shipped)
    obs_dim = checkpoint.spec_value(path, data, "spec", "obs_dim")
    action = checkpoint.spec_value(path, data, "spec", "action", str)
    hidden = checkpoint.spec_value(path, data, "config", "hidden")
    have = None if env is None else int(getattr(env, "unwrapped", env).obs_dim)
    if have is not None and obs_dim != have:
        raise checkpoint.CheckpointError(f"{path}: trained for obs_dim={obs_dim}, but this env has obs_dim={have}")
    if not (0 < obs_dim <= MAX_OBS_DIM and 0 < hidden <= MAX_HIDDEN):
        raise checkpoint.CheckpointError(f"{path}: obs_dim={obs_dim} (1..{MAX_OBS_DIM}) or hidden={hidden} "
                                         f"(1..{MAX_HIDDEN}) out of range")
    try:
        actor = build_actor(data["algo"], obs_dim, hidden, action)
    except PolicyError as e:
        raise checkpoint.CheckpointError(f"{path}: {e}") from None
    checkpoint.load_state(actor, data["models"], path, "actor")
    return MarlPolicy(data["algo"], actor, name or str(path), action=action)


def shipped_path() -> Path:
    return Path(str(resources.files("agents") / "weights" / SHIPPED))


def load_shipped(env=None) -> MarlPolicy:
    p = shipped_path()
    if not p.is_file():
        raise PolicyError(f"the shipped MARL weights are missing ({p})")
    return load_checkpoint(p, env, name="marl", shipped=True)
