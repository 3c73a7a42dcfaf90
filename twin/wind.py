"""Wind: a spatially varying mean field plus Ornstein-Uhlenbeck gusts per drone.

Mean wind at (x, y) is the scenario's mean vector scaled by 1 + v * f(x, y),
with f a smooth field in [-1, 1] from the terrain seed (v = spatial_variation).
Each drone feels its own gust g, an OU process with stationary std sigma and
time constant T, stepped exactly: g <- g e^(-dt/T) + sigma sqrt(1 - e^(-2dt/T)) xi.
Direction follows the meteorological convention: where the wind blows *from*.
"""

from __future__ import annotations

import numpy as np
from scipy.ndimage import gaussian_filter

from twin.config import WindConfig
from twin.terrain import BorderMap


class WindField:
    def __init__(self, cfg: WindConfig, border_map: BorderMap, terrain_seed: int):
        self.cfg = cfg
        to_rad = np.deg2rad((cfg.direction_deg + 180.0) % 360.0)  # blowing towards
        # compass: 0 = north (+y), 90 = east (+x)
        self.mean_mps = cfg.mean_speed_mps * np.array([np.sin(to_rad), np.cos(to_rad)])
        g = border_map.grid
        rng = np.random.default_rng(terrain_seed + 1)
        f = gaussian_filter(rng.standard_normal((g.n_rows, g.n_cols)), max(1.0, 400.0 / g.cell_m))
        f /= max(np.abs(f).max(), 1e-12)
        self._scale = (1.0 + cfg.spatial_variation * f).astype(np.float64)
        self._grid = g
        self.gust_mps = np.zeros((0, 2))

    def reset(self, n: int, rng: np.random.Generator) -> None:
        self.gust_mps = rng.standard_normal((n, 2)) * self.cfg.gust_std_mps

    def step(self, dt_s: float, rng: np.random.Generator) -> None:
        a = np.exp(-dt_s / self.cfg.gust_time_constant_s)
        noise = rng.standard_normal(self.gust_mps.shape)
        self.gust_mps = a * self.gust_mps + self.cfg.gust_std_mps * np.sqrt(1 - a * a) * noise

    def mean_at(self, xy: np.ndarray) -> np.ndarray:
        r, c = self._grid.index(xy)
        return self._scale[r, c, None] * self.mean_mps

    def at(self, xy: np.ndarray) -> np.ndarray:
        """Wind velocity (m/s) at each drone: mean field plus that drone's gust."""
        return self.mean_at(xy) + self.gust_mps
