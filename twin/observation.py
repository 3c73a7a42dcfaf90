"""The observation vector: its layout and scaling, in one codec.

:class:`twin.env.BorderEnv` encodes every observation through its ``obs_codec``
(an :class:`ObservationCodec` built from the scenario and map); policies that read
features back (the baselines' return-to-base, the MARL shields) decode through the
same object, so a layout or scale lives only here. The layout is described in the
:mod:`twin.env` docstring; ``slices`` maps each block (own, patch, summary,
neighbors, threats, meta) to its part of the vector.

Decoders take one observation (obs_dim,) or a batch (N, obs_dim) and use the same
float operations as the encoder's inverse everywhere: map positions come back as
float64 metres, neighbour offsets as float32 metres.
"""

from __future__ import annotations

import numpy as np

from twin.config import Scenario
from twin.terrain import BorderMap

OWN_FIELDS = ("x", "y", "vx", "vy", "agl", "battery", "base_dx", "base_dy", "base_dist", "jam", "no_fly", "docked")
X, Y, VX, VY, AGL, BATTERY, BASE_DX, BASE_DY, BASE_DIST, JAM, NO_FLY, DOCKED = range(len(OWN_FIELDS))
NEIGHBOR_FIELDS = ("dx", "dy", "dalt", "battery", "present")
THREAT_FIELDS = ("dx", "dy", "age", "present")
META_FIELDS = ("index", "alive_frac", "time")
ALT_SCALE_M = 100.0  # a neighbour's altitude difference is divided by this
THREAT_SCALE_M = 1000.0  # a threat's offset is divided by this


def to_unit(v, lo, hi):
    """``v`` in [lo, hi] mapped linearly onto [-1, 1]."""
    return (v - lo) / (hi - lo) * 2 - 1


def frac_to_unit(v):
    """A fraction in [0, 1] mapped onto [-1, 1]."""
    return v * 2 - 1


def flag(v):
    """+1 where ``v`` is true, -1 elsewhere."""
    return np.where(v, 1.0, -1.0)


class ObservationCodec:
    """Layout, scales, encoders and decoders of one scenario's observation vector."""

    def __init__(self, scenario: Scenario, border_map: BorderMap):
        o, d = scenario.observation, scenario.drone
        self.bounds_m = tuple(np.float64(v) for v in border_map.bounds)  # x0, y0, x1, y1
        self.length_m = border_map.length_m  # base offsets are in corridor lengths
        self.max_speed_mps = d.max_speed_mps
        self.min_agl_m, self.max_agl_m = d.min_agl_m, d.max_agl_m
        self.capacity_wh = scenario.battery.capacity_wh
        self.radio_range_m = scenario.comms.radio_range_m  # neighbour offsets are divided by it
        self.alert_ttl_s = scenario.comms.alert_ttl_s
        self.revisit_window_s = scenario.coverage.revisit_window_s
        self.max_steps = scenario.episode.max_steps
        self.patch_cells = o.patch_cells
        self.n_neighbors, self.n_threats = o.n_neighbors, o.n_threats
        sizes = {"own": len(OWN_FIELDS), "patch": o.patch_cells**2, "summary": o.summary_rows * o.summary_cols,
                 "neighbors": len(NEIGHBOR_FIELDS) * o.n_neighbors, "threats": len(THREAT_FIELDS) * o.n_threats,
                 "meta": len(META_FIELDS)}
        ends = np.cumsum(list(sizes.values()))
        self.slices = {k: slice(int(e - n), int(e)) for (k, n), e in zip(sizes.items(), ends, strict=True)}
        self.dim = int(ends[-1])

    def encode_kinematics(self, pos_m, vel_mps, agl_m, battery_wh) -> np.ndarray:
        """(N, 6): x, y, vx, vy, AGL, battery, the first own features (and the state's per-drone ones)."""
        x0, y0, x1, y1 = (float(v) for v in self.bounds_m)
        out = np.empty((len(pos_m), 6))
        out[:, X] = to_unit(pos_m[:, 0], x0, x1)
        out[:, Y] = to_unit(pos_m[:, 1], y0, y1)
        out[:, VX:VY + 1] = vel_mps / self.max_speed_mps
        out[:, AGL] = to_unit(agl_m, self.min_agl_m, self.max_agl_m)
        out[:, BATTERY] = frac_to_unit(battery_wh / self.capacity_wh)
        return out

    def encode_own(self, pos_m, vel_mps, agl_m, battery_wh, base_dxy_m, base_dist_m, jam, in_no_fly,
                   docked) -> np.ndarray:
        """(N, 12) own-state block; ``base_dxy_m``, ``base_dist_m``: offset and distance to the nearest base."""
        own = np.empty((len(pos_m), len(OWN_FIELDS)))
        own[:, X:BATTERY + 1] = self.encode_kinematics(pos_m, vel_mps, agl_m, battery_wh)
        own[:, BASE_DX:BASE_DY + 1] = base_dxy_m / self.length_m
        own[:, BASE_DIST] = frac_to_unit(base_dist_m / self.length_m)
        own[:, JAM] = frac_to_unit(jam)
        own[:, NO_FLY] = flag(in_no_fly)
        own[:, DOCKED] = flag(docked)
        return own

    def encode_staleness(self, age_s) -> np.ndarray:
        """Time since a cell was seen, over the revisit window, clipped to [0, 1] and mapped onto [-1, 1]."""
        return frac_to_unit(np.clip(age_s / self.revisit_window_s, 0.0, 1.0))

    def encode_neighbors(self, dxy_m, dalt_m, battery_wh, present) -> np.ndarray:
        """(N, K * 5) neighbour block from the first kk <= K peers (N, kk, ...); absent rows are 0."""
        n, kk = present.shape
        feat = np.zeros((n, self.n_neighbors, len(NEIGHBOR_FIELDS)))
        feat[:, :kk, 0:2] = dxy_m / self.radio_range_m
        feat[:, :kk, 2] = dalt_m / ALT_SCALE_M
        feat[:, :kk, 3] = frac_to_unit(battery_wh / self.capacity_wh)
        feat[:, :kk, 4] = 1.0
        feat[:, :kk] *= present[..., None]
        return feat.reshape(n, -1)

    def encode_threats(self, dxy_m, age_s, present) -> np.ndarray:
        """(N, M * 4) threat block from the nearest take <= M alerts (N, take, ...); absent rows are 0."""
        n, take = present.shape
        thr = np.zeros((n, self.n_threats, len(THREAT_FIELDS)))
        thr[:, :take, 0:2] = dxy_m / THREAT_SCALE_M
        thr[:, :take, 2] = frac_to_unit(age_s / self.alert_ttl_s)
        thr[:, :take, 3] = 1.0
        thr[:, :take] *= present[..., None]
        return thr.reshape(n, -1)

    def encode_meta(self, index, n_drones: int, n_alive, step) -> np.ndarray:
        """(N, 3): agent index, fraction of the swarm alive, episode time (``n_alive``, ``step``: one
        for all rows, or one per row, of its world)."""
        meta = np.empty((len(index), len(META_FIELDS)))
        meta[:, 0] = frac_to_unit(index / max(n_drones - 1, 1))
        meta[:, 1] = frac_to_unit(n_alive / n_drones)
        meta[:, 2] = frac_to_unit(step / self.max_steps)
        return meta

    def assemble(self, own, patch, summary, neighbors, threats, meta) -> np.ndarray:
        """The (N, dim) float32 observations, blocks in layout order, clipped to [-1, 1]."""
        full = np.concatenate([own, patch, summary, neighbors, threats, meta], axis=1)
        return np.clip(full, -1.0, 1.0).astype(np.float32)

    def own_xy_m(self, obs: np.ndarray) -> np.ndarray:
        """(..., 2) map position in metres (float64)."""
        x0, y0, x1, y1 = self.bounds_m
        return np.stack([(obs[..., X] + 1) / 2 * (x1 - x0) + x0, (obs[..., Y] + 1) / 2 * (y1 - y0) + y0], -1)

    def own_agl_m(self, obs: np.ndarray):
        """Own height above ground in metres; heights below ``min_agl_m`` (landing, docked) read as ``min_agl_m``."""
        return (obs[..., AGL].astype(np.float64) + 1) / 2 * (self.max_agl_m - self.min_agl_m) + self.min_agl_m

    def battery_frac(self, obs: np.ndarray):
        """Own battery as a fraction of capacity."""
        return (obs[..., BATTERY] + 1) / 2

    def docked(self, obs: np.ndarray):
        """Whether the drone stands on a base pad."""
        return obs[..., DOCKED] > 0

    def base_offset(self, obs: np.ndarray) -> np.ndarray:
        """(..., 2) offset to the nearest base in corridor lengths (multiply by ``length_m`` for metres)."""
        return np.array(obs[..., BASE_DX:BASE_DY + 1])

    def agent_index_feature(self, obs: np.ndarray):
        """The encoded agent index in [-1, 1], a per-drone constant."""
        return obs[..., self.slices["meta"].start]

    def neighbors(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Peers heard, nearest first: offset (..., K, 2) and altitude difference (..., K) in metres,
        battery fraction (..., K) and present flag (..., K) bool."""
        nb = obs[..., self.slices["neighbors"]].reshape(*obs.shape[:-1], -1, len(NEIGHBOR_FIELDS))
        return nb[..., 0:2] * self.radio_range_m, nb[..., 2] * ALT_SCALE_M, (nb[..., 3] + 1) / 2, nb[..., 4] > 0.5
