"""The border map: corridor geometry, grids, procedural terrain and zones.

Frame: x runs east along the border (0 .. length_m), y runs north into the
protected side. The border is a polyline y = b(x); the surveillance corridor is
b(x) <= y <= b(x) + depth_m. Every grid (coverage cells, elevation, land cover)
shares one bounding box anchored at (0, y0) with square cells; row i covers
y in [y0 + i*cell, y0 + (i+1)*cell), column j covers x in [j*cell, (j+1)*cell).

Elevation is smooth random relief (hills about 250 m across, 0 .. ``terrain_relief_m``); a
river border runs along the bottom of a valley, the relief falling to the water at 0 m over
``RIVER_BANK_M`` (250 m) on each side.

Terrain (elevation, land cover, random hot-spots) comes from ``map.terrain_seed``
only, so every episode of a scenario flies over the same ground; what varies per
episode (intruders, wind gusts, failures) comes from the episode generator.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.ndimage import gaussian_filter, map_coordinates

from twin.config import MapConfig, ScenarioError

OPEN, FOREST, WATER, ROAD, SETTLEMENT = 0, 1, 2, 3, 4
LAND_COVER_NAMES = ("open", "forest", "water", "road", "settlement")


@dataclass(frozen=True)
class Grid:
    """A square-cell raster over the map's bounding box."""

    x0_m: float
    y0_m: float
    cell_m: float
    n_rows: int
    n_cols: int

    def index(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Row and column of the cell holding each point, clipped to the grid."""
        r = np.floor((xy[..., 1] - self.y0_m) / self.cell_m).astype(np.int64)
        c = np.floor((xy[..., 0] - self.x0_m) / self.cell_m).astype(np.int64)
        return np.minimum(np.maximum(r, 0), self.n_rows - 1), np.minimum(np.maximum(c, 0), self.n_cols - 1)

    def bilinear(self, values: np.ndarray, xy: np.ndarray) -> np.ndarray:
        """``values`` (n_rows, n_cols), sampled at the cell centres, interpolated at each point
        (clamped to the outer centres beyond them)."""
        fy = (xy[..., 1] - self.y0_m) / self.cell_m - 0.5
        fx = (xy[..., 0] - self.x0_m) / self.cell_m - 0.5
        coords = np.stack([fy.reshape(-1), fx.reshape(-1)])
        out = map_coordinates(values, coords, output=np.float64, order=1, mode="nearest")
        return out.reshape(fy.shape)

    def centers(self) -> tuple[np.ndarray, np.ndarray]:
        """Cell-centre coordinates as two (n_rows, n_cols) arrays (x, y)."""
        xs = self.x0_m + (np.arange(self.n_cols) + 0.5) * self.cell_m
        ys = self.y0_m + (np.arange(self.n_rows) + 0.5) * self.cell_m
        return np.meshgrid(xs, ys)


@dataclass(frozen=True)
class BorderMap:
    """Everything static about one scenario's ground, as arrays."""

    length_m: float
    depth_m: float
    border_xy: np.ndarray  # (P, 2) border polyline, x increasing
    grid: Grid
    corridor: np.ndarray  # (rows, cols) bool, cell centre inside the corridor
    elevation_m: np.ndarray  # (rows, cols) float32, metres above the lowest point
    land_cover: np.ndarray  # (rows, cols) uint8, codes OPEN..SETTLEMENT
    no_fly: np.ndarray  # (rows, cols) bool
    no_fly_polygons: tuple[np.ndarray, ...]
    entry_x_m: np.ndarray  # (E,) crossing hot-spots along the border
    entry_weight: np.ndarray  # (E,) normalised to sum 1
    jam_center: np.ndarray  # (J, 2)
    jam_radius_m: np.ndarray  # (J,)
    jam_strength: np.ndarray  # (J,)
    jam_eirp_dbm: np.ndarray  # (J,) jammer radiated power (twin.comms)
    base_xy: np.ndarray  # (B, 2)
    base_radius_m: np.ndarray  # (B,)
    mast_xy: np.ndarray  # (M, 2)
    mast_radius_m: np.ndarray
    mast_height_m: np.ndarray
    ridges: tuple[tuple[np.ndarray, float, float], ...]  # (polyline, radius_m, height_m)

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        g = self.grid
        return (g.x0_m, g.y0_m, g.x0_m + g.n_cols * g.cell_m, g.y0_m + g.n_rows * g.cell_m)

    @property
    def corridor_area_km2(self) -> float:
        return float(self.corridor.sum()) * self.grid.cell_m**2 / 1e6

    def border_y(self, x: np.ndarray | float) -> np.ndarray:
        return np.interp(x, self.border_xy[:, 0], self.border_xy[:, 1])

    def elevation_at(self, xy: np.ndarray) -> np.ndarray:
        """Ground elevation (m) at each point, bilinear between cell centres (flat beyond the outer centres)."""
        return self.grid.bilinear(self.elevation_m, xy)

    def land_cover_at(self, xy: np.ndarray) -> np.ndarray:
        r, c = self.grid.index(xy)
        return self.land_cover[r, c]

    def in_no_fly(self, xy: np.ndarray) -> np.ndarray:
        r, c = self.grid.index(xy)
        return self.no_fly[r, c]

    def jamming_at(self, xy: np.ndarray) -> np.ndarray:
        """Link-drop probability from jamming at each point: strength*(1-(d/r)^2) inside a zone."""
        if len(self.jam_center) == 0:
            return np.zeros(xy.shape[:-1])
        d2 = ((xy[..., None, :] - self.jam_center) ** 2).sum(-1)
        frac = 1.0 - d2 / self.jam_radius_m**2
        return (np.clip(frac, 0.0, 1.0) * self.jam_strength).max(-1)

    def in_corridor(self, xy: np.ndarray) -> np.ndarray:
        b = self.border_y(xy[..., 0])
        return (xy[..., 0] >= 0) & (xy[..., 0] <= self.length_m) & (xy[..., 1] >= b) & (
            xy[..., 1] <= b + self.depth_m
        )


def points_in_polygon(x: np.ndarray, y: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """Even-odd rule, vectorised over the points."""
    inside = np.zeros(np.shape(x), dtype=bool)
    n = len(poly)
    for k in range(n):
        x1, y1 = poly[k]
        x2, y2 = poly[(k + 1) % n]
        crosses = (y1 > y) != (y2 > y)
        with np.errstate(divide="ignore", invalid="ignore"):
            xint = (x2 - x1) * (y - y1) / (y2 - y1) + x1
        inside ^= crosses & (x < xint)
    return inside


RIVER_BANK_M = 250.0  # a river's valley side, water's edge to full relief: the hills' scale (_elevation)


def _smooth_noise(rng: np.random.Generator, shape, sigma_cells: float) -> np.ndarray:
    f = gaussian_filter(rng.standard_normal(shape), sigma_cells, mode="reflect")
    f -= f.min()
    return f / max(f.max(), 1e-12)


def border_polyline(cfg: MapConfig, rng: np.random.Generator) -> np.ndarray:
    xs = np.linspace(0.0, cfg.length_m, max(32, int(cfg.length_m / 25.0)) + 1)
    a = cfg.border_amplitude_m
    if cfg.border_shape == "straight":
        ys = np.zeros_like(xs)
    elif cfg.border_shape == "curved":
        phase = rng.uniform(0, 2 * np.pi)
        ys = a * np.sin(2 * np.pi * xs / cfg.length_m * 1.5 + phase)
    else:  # river: two superposed meanders
        p1, p2 = rng.uniform(0, 2 * np.pi, 2)
        ys = a * (0.7 * np.sin(2 * np.pi * xs / 900.0 + p1) + 0.3 * np.sin(2 * np.pi * xs / 370.0 + p2))
    return np.stack([xs, ys], axis=1)


def _rasterize_line(mask: np.ndarray, grid: Grid, pts: np.ndarray, width_m: float) -> None:
    for a, b in zip(pts[:-1], pts[1:], strict=True):
        n = int(np.hypot(*(b - a)) / (grid.cell_m * 0.5)) + 2
        seg = a + (b - a) * np.linspace(0, 1, n)[:, None]
        half = max(0, int(width_m / grid.cell_m / 2))
        r, c = grid.index(seg)
        for dr in range(-half, half + 1):
            for dc in range(-half, half + 1):
                mask[np.clip(r + dr, 0, grid.n_rows - 1), np.clip(c + dc, 0, grid.n_cols - 1)] = True


def _bounding_box(cfg: MapConfig, border: np.ndarray) -> tuple[float, float, float, float]:
    """(x_lo, y_lo, x_hi, y_hi): the border and the corridor behind it, with two cells to spare north and south."""
    y0 = float(border[:, 1].min()) - 2 * cfg.cell_m
    y1 = float(border[:, 1].max()) + cfg.depth_m + 2 * cfg.cell_m
    return 0.0, y0, cfg.length_m, y1


def _grid_over(cfg: MapConfig, bounds: tuple[float, float, float, float]) -> Grid:
    _, y0, _, y1 = bounds
    return Grid(0.0, y0, cfg.cell_m, int(np.ceil((y1 - y0) / cfg.cell_m)), int(np.ceil(cfg.length_m / cfg.cell_m)))


def _elevation(cfg: MapConfig, rng: np.random.Generator, shape: tuple[int, int]) -> np.ndarray:
    """Smooth random relief, 0 .. terrain_relief_m, with hills about 250 m across."""
    sigma = max(1.0, 250.0 / cfg.cell_m)
    return (_smooth_noise(rng, shape, sigma) * cfg.terrain_relief_m).astype(np.float32)


def _forest_cover(cfg: MapConfig, rng: np.random.Generator, shape: tuple[int, int]) -> np.ndarray:
    """Land cover that is OPEN except for forest_fraction of the cells, in clumps about 120 m across."""
    cover = np.zeros(shape, dtype=np.uint8)
    forest_noise = _smooth_noise(rng, shape, max(1.0, 120.0 / cfg.cell_m))
    if cfg.forest_fraction > 0:
        cover[forest_noise > np.quantile(forest_noise, 1.0 - cfg.forest_fraction)] = FOREST
    return cover


def river_half_width_m(cfg: MapConfig) -> float:
    """Half the width of a river border's water, centred on the border line."""
    return max(cfg.cell_m, 30.0)


def _flood_river(cfg: MapConfig, cover: np.ndarray, elevation: np.ndarray, cy: np.ndarray, by: np.ndarray) -> None:
    """On a river border, turn the cells along the border line into water at elevation 0, at the bottom of a
    valley: the relief falls to 0 over ``RIVER_BANK_M`` from the water's edge (a smoothstep), instead of standing
    over the water as a wall of up to ``terrain_relief_m`` (a 92-m step in one 20-m cell crashed drones flying
    at 80 m into it)."""
    if cfg.border_shape == "river":
        half = river_half_width_m(cfg)
        off = np.abs(cy - by)
        s = np.clip((off - half) / RIVER_BANK_M, 0.0, 1.0)
        elevation *= (s * s * (3.0 - 2.0 * s)).astype(elevation.dtype)
        cover[off <= half] = WATER


def _add_settlements(
    cfg: MapConfig, rng: np.random.Generator, cover: np.ndarray, border: np.ndarray, cx: np.ndarray, cy: np.ndarray
) -> None:
    """Stamp settlement_count round settlements, 80-160 m in radius, into the corridor's rear two thirds."""
    for _ in range(cfg.settlement_count):
        sx, sy = rng.uniform(0.1, 0.9) * cfg.length_m, rng.uniform(0.3, 0.9)
        sy = float(np.interp(sx, border[:, 0], border[:, 1])) + sy * cfg.depth_m
        rad = rng.uniform(80.0, 160.0)
        cover[(cx - sx) ** 2 + (cy - sy) ** 2 <= rad**2] = SETTLEMENT


def _add_roads(cfg: MapConfig, rng: np.random.Generator, cover: np.ndarray, grid: Grid, border: np.ndarray) -> None:
    """Draw road_count bent roads, 8 m wide, across the whole corridor; they bridge water but never replace it."""
    road = np.zeros(cover.shape, dtype=bool)
    for _ in range(cfg.road_count):
        xa, xb = rng.uniform(0, cfg.length_m, 2)
        ya = float(np.interp(xa, border[:, 0], border[:, 1])) - 50.0
        yb = float(np.interp(xb, border[:, 0], border[:, 1])) + cfg.depth_m + 50.0
        mid = np.array([(xa + xb) / 2 + rng.normal(0, 200.0), (ya + yb) / 2])
        _rasterize_line(road, grid, np.array([[xa, ya], mid, [xb, yb]]), 8.0)
    cover[road & (cover != WATER)] = ROAD


def _no_fly(cfg: MapConfig, cx: np.ndarray, cy: np.ndarray) -> tuple[tuple[np.ndarray, ...], np.ndarray]:
    """The no-fly polygons and the mask of cells whose centre lies in any of them."""
    polys = tuple(np.asarray(z.polygon, dtype=float) for z in cfg.no_fly)
    no_fly = np.zeros(cx.shape, dtype=bool)
    for p in polys:
        no_fly |= points_in_polygon(cx, cy, p)
    return polys, no_fly


def _entry_points(cfg: MapConfig, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Crossing hot-spots (x along the border, weight summing to 1): the configured ones, then the random ones.

    With none at all, a single hot-spot at the middle of the border. ``twin.config`` has checked that they lie
    on the border and that their weights do not all vanish.
    """
    entry_x = [e.x_m for e in cfg.entry_points]
    entry_w = [e.weight for e in cfg.entry_points]
    entry_x += list(rng.uniform(0.05, 0.95, cfg.n_random_entry_points) * cfg.length_m)
    entry_w += list(rng.uniform(0.5, 1.5, cfg.n_random_entry_points))
    if not entry_x:
        entry_x, entry_w = [cfg.length_m / 2], [1.0]
    ew = np.asarray(entry_w, dtype=float)
    return np.asarray(entry_x, dtype=float), ew / ew.sum()


def _bases(cfg: MapConfig, border: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Base centres and radii: the configured ones, else one 40 m base per ~2.5 km, 80 % of the way back."""
    if cfg.bases:
        base_xy = np.array([b.position for b in cfg.bases], dtype=float)
        base_r = np.array([b.radius_m for b in cfg.bases], dtype=float)
    else:
        n_b = max(1, round(cfg.length_m / 2500.0))
        bx = (np.arange(n_b) + 0.5) * cfg.length_m / n_b
        base_xy = np.stack([bx, np.interp(bx, border[:, 0], border[:, 1]) + 0.8 * cfg.depth_m], 1)
        base_r = np.full(n_b, 40.0)
    return base_xy, base_r


def _check_inside_map(
    cfg: MapConfig, base_xy: np.ndarray, bounds: tuple[float, float, float, float], label: str
) -> None:
    """Raise ScenarioError for the first base or obstacle point outside the map's bounding box."""
    x_lo, y_lo, x_hi, y_hi = bounds

    def inside(pt, key):
        if not (x_lo <= pt[0] <= x_hi and y_lo <= pt[1] <= y_hi):
            raise ScenarioError(
                f"{label}: key '{key}': point {tuple(pt)} is outside the map "
                f"[{x_lo:.0f}, {x_hi:.0f}] x [{y_lo:.0f}, {y_hi:.0f}]"
            )

    for i, b in enumerate(base_xy):
        inside(b, f"map.bases[{i}].position")
    for i, o in enumerate(cfg.obstacles):
        for p in o.points:
            inside(p, f"map.obstacles[{i}].points")


def _check_bases_clear(polys: tuple[np.ndarray, ...], base_xy: np.ndarray, label: str) -> None:
    """Raise ScenarioError for a no-fly zone over a base's centre (drones launch and dock there)."""
    for k, p in enumerate(polys):
        hit = points_in_polygon(base_xy[:, 0], base_xy[:, 1], p)
        if hit.any():
            x, y = base_xy[int(np.argmax(hit))]
            raise ScenarioError(f"{label}: key 'map.no_fly[{k}].polygon': covers the base at ({x:.0f}, {y:.0f}); "
                                "drones launch and dock there")


def build_map(cfg: MapConfig, label: str = "scenario") -> BorderMap:
    """Generate the static map for a scenario's [map] table.

    Every random draw comes from one Generator seeded with ``terrain_seed``, in this order: border, elevation,
    forest, settlements, roads, random entry points. Reordering them changes every scenario's ground.
    """
    rng = np.random.default_rng(cfg.terrain_seed)
    border = border_polyline(cfg, rng)
    bounds = _bounding_box(cfg, border)
    grid = _grid_over(cfg, bounds)
    cx, cy = grid.centers()
    by = np.interp(cx, border[:, 0], border[:, 1])
    corridor = (cy >= by) & (cy <= by + cfg.depth_m)

    elevation = _elevation(cfg, rng, corridor.shape)
    cover = _forest_cover(cfg, rng, corridor.shape)
    _flood_river(cfg, cover, elevation, cy, by)
    _add_settlements(cfg, rng, cover, border, cx, cy)
    _add_roads(cfg, rng, cover, grid, border)
    polys, no_fly = _no_fly(cfg, cx, cy)
    entry_x, entry_weight = _entry_points(cfg, rng)
    base_xy, base_r = _bases(cfg, border)
    _check_inside_map(cfg, base_xy, bounds, label)
    _check_bases_clear(polys, base_xy, label)

    masts = [o for o in cfg.obstacles if o.kind == "mast"]
    ridges = tuple(
        (np.asarray(o.points, dtype=float), o.radius_m, o.height_m) for o in cfg.obstacles if o.kind == "ridge"
    )
    return BorderMap(
        length_m=cfg.length_m,
        depth_m=cfg.depth_m,
        border_xy=border,
        grid=grid,
        corridor=corridor,
        elevation_m=elevation,
        land_cover=cover,
        no_fly=no_fly,
        no_fly_polygons=polys,
        entry_x_m=entry_x,
        entry_weight=entry_weight,
        jam_center=np.array([z.center for z in cfg.jamming], dtype=float).reshape(-1, 2),
        jam_radius_m=np.array([z.radius_m for z in cfg.jamming], dtype=float),
        jam_strength=np.array([z.strength for z in cfg.jamming], dtype=float),
        jam_eirp_dbm=np.array([z.eirp_dbm for z in cfg.jamming], dtype=float),
        base_xy=base_xy,
        base_radius_m=base_r,
        mast_xy=np.array([o.points[0] for o in masts], dtype=float).reshape(-1, 2),
        mast_radius_m=np.array([o.radius_m for o in masts], dtype=float),
        mast_height_m=np.array([o.height_m for o in masts], dtype=float),
        ridges=ridges,
    )
