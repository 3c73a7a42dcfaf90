"""Wind: a mean field that grows with height, plus a gust field shared by all drones.

**Mean wind** at (x, y) and height z above ground: the scenario's mean vector (the 10-min
mean at ``reference_height_m``, 10 m as meteorologists measure it) scaled by
1 + v f(x, y), with f a smooth field in [-1, 1] from the terrain seed (v =
``spatial_variation``), and by the power law (z / z_ref)^alpha (alpha = ``shear_exponent``,
1/7 for neutral air over open ground; z floored at 1 m). Direction follows the
meteorological convention: where the wind blows *from*.

**Gusts** are one random field over the map, not a process per drone, so neighbours feel
the same gust: g(x, t) = sigma / sqrt(M) sum_m [A_m(t) cos(k_m . x) + B_m(t) sin(k_m . x)]
for each horizontal component, with M random Fourier modes (Rahimi & Recht's random
features). Wavevectors are drawn once per episode from the 2-D Cauchy density
(k = g / (L |s|), g ~ N(0, I), s ~ N(0, 1)), whose Fourier transform is
exp(-|r| / L): the field's spatial correlation is Dryden's longitudinal form with the
correlation length L = ``gust_length_m``. Each amplitude is an Ornstein-Uhlenbeck process
with time constant T = ``gust_time_constant_s``, stepped exactly:
a <- a e^(-dt/T) + sqrt(1 - e^(-2dt/T)) xi, so each point's gust is stationary with std
sigma = ``gust_std_mps`` and correlation e^(-dt/T) in time. The random draws per step do
not depend on the number of drones. Gusts are horizontal and do not grow with height.
"""

from __future__ import annotations

import numpy as np
from scipy.ndimage import gaussian_filter

from twin.config import WindConfig
from twin.terrain import BorderMap

GUST_MODES = 32
MIN_SHEAR_HEIGHT_M = 1.0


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
        self.k_per_m = np.zeros((GUST_MODES, 2))
        self.amp = np.zeros((2, GUST_MODES, 2))  # (cos/sin, mode, x/y component)

    def reset(self, rng: np.random.Generator) -> None:
        """Draw the episode's gust modes and their stationary amplitudes."""
        g = rng.standard_normal((GUST_MODES, 2))
        s = np.abs(rng.standard_normal((GUST_MODES, 1)))
        self.k_per_m = g / (self.cfg.gust_length_m * np.maximum(s, 1e-12))
        self.amp = rng.standard_normal((2, GUST_MODES, 2))

    def step(self, dt_s: float, rng: np.random.Generator) -> None:
        a = np.exp(-dt_s / self.cfg.gust_time_constant_s)
        self.amp = a * self.amp + np.sqrt(1 - a * a) * rng.standard_normal(self.amp.shape)

    def shear(self, agl_m: np.ndarray) -> np.ndarray:
        """Mean-wind factor (z / z_ref)^alpha at each height above ground."""
        z = np.maximum(np.asarray(agl_m, dtype=float), MIN_SHEAR_HEIGHT_M)
        return (z / self.cfg.reference_height_m) ** self.cfg.shear_exponent

    def mean_at(self, xy: np.ndarray, agl_m: np.ndarray) -> np.ndarray:
        """The 10-min mean wind (m/s, (N, 2)) at each point and height: what an autopilot estimates."""
        r, c = self._grid.index(xy)
        return (self._scale[r, c] * self.shear(agl_m))[:, None] * self.mean_mps

    def gust_at(self, xy: np.ndarray) -> np.ndarray:
        """The gust field (m/s, (N, 2)) at each point."""
        return gusts_at([self], xy[None])[0]


def gusts_at(fields: list[WindField], xy: np.ndarray) -> np.ndarray:
    """Each field's gusts (m/s) at its own points, for all at once: ``xy`` (K, N, 2) holds field k's
    points in row k; returns (K, N, 2)."""
    out = np.zeros(xy.shape)
    live = [k for k, f in enumerate(fields) if f.cfg.gust_std_mps != 0.0]
    if not live:
        return out
    kx, ky = (np.stack([fields[k].k_per_m[:, c, None] for k in live]) for c in (0, 1))  # (K, M, 1)
    x, y = (np.ascontiguousarray(xy[live, None, :, c]) for c in (0, 1))  # (K, 1, N)
    phase = kx * x + ky * y  # (K, M, N)
    amp = np.stack([fields[k].amp for k in live])[..., None]  # (K, cos/sin, M, 2, 1)
    # summed mode after mode, each point on its own (no BLAS): a drone's gust does not depend on
    # how many others are evaluated with it (batched and single worlds stay bit-identical)
    g = (amp[:, 0] * np.cos(phase)[:, :, None]).sum(1) + (amp[:, 1] * np.sin(phase)[:, :, None]).sum(1)
    std = np.array([fields[k].cfg.gust_std_mps for k in live])
    out[live] = g.transpose(0, 2, 1) * (std / np.sqrt(GUST_MODES))[:, None, None]
    return out
