"""Synthetic nadir cameras: thermal-like grayscale frames rendered from the terrain raster.

Geometry. Each scanning drone carries a square nadir camera with field of view
``fov_deg`` and ``resolution_px`` pixels a side. At height ``agl`` above ground the
footprint is a square of half-width ``agl * tan(fov / 2)`` centred under the drone,
and the ground sample distance is ``gsd = 2 * half_width / resolution``. The
image is oriented by the drone's compass heading psi (clockwise from north; the
heading follows its velocity): image "up" is the forward direction
``(sin psi, cos psi)`` and image "right" is ``(cos psi, -sin psi)``. Pixel centres
sit at integer coordinates, so the drone's nadir point is at
``((res - 1) / 2, (res - 1) / 2)``; column ``u`` grows to the right, row ``v``
grows backwards. :meth:`Camera.world_to_pixel` and :meth:`Camera.pixel_to_world`
are exact inverses of each other.

Scene. The ground is a grayscale "thermal" radiance raster at
``texture_m_per_px`` built once per map from the land cover (open, forest,
water, road, settlement), hillshaded elevation and fixed fine texture (canopy
crowns in forest). Two rasters exist: the *prior* (what the detector knows of
the terrain) and the *true* ground, which adds small warm clutter (rocks,
bushes, sheds) that the prior does not contain. Each frame is
``cv2.warpAffine`` of the true raster through the camera pose.

Objects are drawn at their true ground size as anisotropic Gaussians blurred by
the optics (PSF sigma ``psf_px``), conserving their radiant energy, so they
shrink to a faint point at high altitude: people (0.5 x 0.3 m, warm),
vehicles (4.4 x 1.8 m) and decoys (2.0 x 1.0 m warm animals or heat blankets,
with a person's radiant energy spread over thirteen times the area). At low
altitude a decoy is visibly bigger and dimmer than a person; from high up both are
one faint blob of similar energy, so decoys cause false alarms. Forest canopy
occludes objects under it by the local canopy density. Then, per frame: motion blur along the flight direction
(``speed * exposure_s / gsd`` pixels), atmospheric contrast loss over the slant
range (Koschmieder, ``exp(-3.912 agl / visibility)`` towards a grey airlight),
sensor noise ``noise_std`` (times ``1 + rain / 10``) from a fixed noise bank at
a random offset, and in jamming zones dropped frames (probability
``jam_drop_factor * jam``) or noise bands. All per-frame randomness comes from
the generator passed to :meth:`Camera.render`, so a seed fixes every pixel.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import cv2
import numpy as np

from twin.config import MapConfig, SensorConfig
from twin.footprint import half_width_m
from twin.terrain import FOREST, OPEN, ROAD, SETTLEMENT, WATER, BorderMap, build_map

AIRLIGHT = 128.0
KOSCHMIEDER = 3.912
PERSON, VEHICLE, DECOY = 0, 1, 2
# semi-axes (m) of each object class seen from above, and its contrast range (grey levels)
OBJECT_SEMI_AXES_M = {PERSON: (0.25, 0.15), VEHICLE: (2.2, 0.9), DECOY: (1.0, 0.5)}
OBJECT_CONTRAST = {PERSON: (200.0, 400.0), VEHICLE: (25.0, 50.0), DECOY: (15.0, 30.0)}
# mean radiance per land-cover class (grey levels) and fine-texture amplitude
COVER_LEVEL = {OPEN: 110.0, FOREST: 92.0, WATER: 60.0, ROAD: 135.0, SETTLEMENT: 140.0}
COVER_GRAIN = {OPEN: 3.0, FOREST: 2.0, WATER: 1.0, ROAD: 1.5, SETTLEMENT: 7.0}
CLUTTER_PER_KM2 = 300.0
NOISE_BANK_PX = 1024


def gsd_m(agl_m, fov_deg: float, resolution_px: int):
    """Ground sample distance: metres of ground per pixel."""
    return 2.0 * half_width_m(agl_m, fov_deg) / resolution_px


def heading_rad(vel_mps: np.ndarray, min_speed_mps: float = 0.5) -> np.ndarray:
    """Compass heading (clockwise from north) of each velocity; 0 (north-up) when slower than min_speed."""
    psi = np.arctan2(vel_mps[:, 0], vel_mps[:, 1])
    return np.where(np.hypot(vel_mps[:, 0], vel_mps[:, 1]) >= min_speed_mps, psi, 0.0)


def _hash01(ids: np.ndarray, salt: float) -> np.ndarray:
    """Deterministic pseudo-random numbers in [0, 1) per object id (stable across steps)."""
    v = np.sin(np.asarray(ids, dtype=np.float64) * 12.9898 + salt * 78.233) * 43758.5453
    return v - np.floor(v)


@dataclass(frozen=True)
class SceneObjects:
    """Objects on the ground for one render call (all frames share them)."""

    xy_m: np.ndarray  # (M, 2)
    kind: np.ndarray  # (M,) PERSON, VEHICLE or DECOY
    angle_rad: np.ndarray  # (M,) orientation of the long axis, math angle from +x
    contrast: np.ndarray  # (M,) grey levels above the ground at full visibility

    @staticmethod
    def empty() -> SceneObjects:
        return SceneObjects(np.zeros((0, 2)), np.zeros(0, np.int64), np.zeros(0), np.zeros(0))

    @staticmethod
    def from_world(intruder_ids, intruder_xy, intruder_kind, decoy_xy) -> SceneObjects:
        """Intruders (FOOT -> PERSON, VEHICLE) and decoys with per-id stable look and pose."""
        ids = np.asarray(intruder_ids, dtype=np.int64)
        kind = np.asarray(intruder_kind, dtype=np.int64)
        dids = np.arange(len(decoy_xy))
        kinds = np.concatenate([np.where(kind == 1, VEHICLE, PERSON), np.full(len(dids), DECOY)])
        u = np.concatenate([_hash01(ids, 1.0), _hash01(dids, 2.0)])
        ang = np.concatenate([_hash01(ids, 3.0), _hash01(dids, 4.0)]) * np.pi
        lo = np.array([OBJECT_CONTRAST[k][0] for k in (PERSON, VEHICLE, DECOY)])[kinds]
        hi = np.array([OBJECT_CONTRAST[k][1] for k in (PERSON, VEHICLE, DECOY)])[kinds]
        xy = np.concatenate([np.asarray(intruder_xy, dtype=float).reshape(-1, 2),
                             np.asarray(decoy_xy, dtype=float).reshape(-1, 2)])
        return SceneObjects(xy, kinds, ang, lo + (hi - lo) * u)


@dataclass(frozen=True)
class Frames:
    """A batch of rendered frames and what a detector may know about them."""

    images: np.ndarray  # (B, H, W) uint8
    prior: np.ndarray  # (B, H, W) float32, the known terrain rendered at the same pose
    poses: np.ndarray  # (B, 4) x_m, y_m, agl_m, heading_rad
    gsd_m: np.ndarray  # (B,)
    valid: np.ndarray  # (B,) bool, False for frames lost to jamming


class GroundTexture:
    """Prior and true radiance rasters, and canopy density, over a map's bounding box."""

    def __init__(self, border_map: BorderMap, m_per_px: float, seed: int):
        g = border_map.grid
        self.m_per_px = s = float(m_per_px)
        self.x0_m, self.y0_m = g.x0_m, g.y0_m
        h, w = int(round(g.n_rows * g.cell_m / s)), int(round(g.n_cols * g.cell_m / s))
        rng = np.random.default_rng(seed)
        lc = border_map.land_cover
        level = np.zeros(lc.shape, np.float32)
        grain = np.zeros(lc.shape, np.float32)
        for c, v in COVER_LEVEL.items():
            level[lc == c] = v
            grain[lc == c] = COVER_GRAIN[c]
        elev = border_map.elevation_m.astype(np.float32)
        gy, gx = np.gradient(elev, g.cell_m)
        shade = np.clip(-(gx * 0.6 + gy * 0.8) * 60.0, -15.0, 15.0).astype(np.float32)
        forest = (lc == FOREST).astype(np.float32)
        up = functools.partial(cv2.resize, dsize=(w, h), interpolation=cv2.INTER_LINEAR)
        fine = rng.standard_normal((h, w), dtype=np.float32)
        fine = cv2.GaussianBlur(fine, (0, 0), 0.8 / s)
        fine /= max(float(fine.std()), 1e-6)
        crowns = cv2.GaussianBlur(rng.standard_normal((h, w), dtype=np.float32), (0, 0), 2.5 / s)
        crowns /= max(float(crowns.std()), 1e-6)
        forest_f = up(forest)
        self.canopy = np.clip((0.55 + 0.35 * crowns) * forest_f, 0.0, 1.0).astype(np.float32)
        prior = up(level + shade) + up(grain) * fine - 12.0 * (self.canopy - 0.55 * forest_f)
        self.prior = np.clip(prior, 0, 255).astype(np.uint8)
        true = prior.copy()
        area_km2 = h * w * s * s / 1e6
        n = rng.poisson(CLUTTER_PER_KM2 * area_km2)
        cx, cy = rng.uniform(0, w, n), rng.uniform(0, h, n)
        rad_px = rng.uniform(0.8, 2.0, n) / s
        amp = rng.uniform(4.0, 12.0, n)
        lc_fine = cv2.resize(lc, (w, h), interpolation=cv2.INTER_NEAREST)
        for x, y, r, a in zip(cx, cy, rad_px, amp, strict=True):
            if lc_fine[int(y), int(x)] not in (OPEN, SETTLEMENT, ROAD):
                continue
            k = int(np.ceil(2 * r)) + 1
            x0, x1 = max(int(x) - k, 0), min(int(x) + k + 1, w)
            y0, y1 = max(int(y) - k, 0), min(int(y) + k + 1, h)
            yy, xx = np.mgrid[y0:y1, x0:x1]
            true[y0:y1, x0:x1] += a * np.exp(-((xx - x) ** 2 + (yy - y) ** 2) / (0.5 * r * r))
        self.true = np.clip(true, 0, 255).astype(np.uint8)
        self.shape = (h, w)

    def canopy_at(self, xy: np.ndarray) -> np.ndarray:
        h, w = self.shape
        j = np.clip(((xy[:, 0] - self.x0_m) / self.m_per_px).astype(np.int64), 0, w - 1)
        i = np.clip(((xy[:, 1] - self.y0_m) / self.m_per_px).astype(np.int64), 0, h - 1)
        return self.canopy[i, j]


@functools.lru_cache(maxsize=4)
def ground_texture(map_cfg: MapConfig, m_per_px: float) -> GroundTexture:
    """One texture per map (terrain is fixed by the map table alone), shared read-only."""
    return GroundTexture(build_map(map_cfg), m_per_px, map_cfg.terrain_seed + 1009)


class Camera:
    """Renders batches of nadir frames for drones over one map."""

    def __init__(self, cfg: SensorConfig, map_cfg: MapConfig):
        self.cfg = cfg
        self.res = int(cfg.resolution_px)
        self.fov_deg = cfg.fov_deg
        self.tex = ground_texture(map_cfg, float(cfg.texture_m_per_px))
        bank = np.random.default_rng(map_cfg.terrain_seed + 2017).standard_normal(
            (NOISE_BANK_PX, NOISE_BANK_PX), dtype=np.float32)
        self.noise_bank = bank

    # geometry --------------------------------------------------------------
    def gsd_m(self, agl_m):
        return gsd_m(agl_m, self.fov_deg, self.res)

    def _axes(self, poses: np.ndarray):
        psi = poses[:, 3]
        fwd = np.stack([np.sin(psi), np.cos(psi)], -1)
        right = np.stack([np.cos(psi), -np.sin(psi)], -1)
        return fwd, right

    def world_to_pixel(self, poses: np.ndarray, xy: np.ndarray) -> np.ndarray:
        """(B, M, 2) pixel (u, v) of ground points ``xy`` (M, 2) in each frame."""
        fwd, right = self._axes(poses)
        g = self.gsd_m(poses[:, 2])
        rel = xy[None, :, :] - poses[:, None, :2]
        c = (self.res - 1) / 2.0
        u = c + (rel * right[:, None, :]).sum(-1) / g[:, None]
        v = c - (rel * fwd[:, None, :]).sum(-1) / g[:, None]
        return np.stack([u, v], -1)

    def pixel_to_world(self, poses: np.ndarray, uv: np.ndarray) -> np.ndarray:
        """Ground points of pixel coordinates: ``poses`` (K, 4) and ``uv`` (K, 2), one per row."""
        fwd, right = self._axes(poses)
        g = self.gsd_m(poses[:, 2])
        c = (self.res - 1) / 2.0
        return poses[:, :2] + right * ((uv[:, 0] - c) * g)[:, None] + fwd * ((c - uv[:, 1]) * g)[:, None]

    def _affine(self, pose: np.ndarray) -> np.ndarray:
        """2x3 matrix from image pixel (u, v) to texture pixel (col, row), for WARP_INVERSE_MAP."""
        x, y, agl, psi = pose
        g = float(self.gsd_m(agl))
        s, c = self.tex.m_per_px, (self.res - 1) / 2.0
        fx, fy, rx, ry = np.sin(psi), np.cos(psi), np.cos(psi), -np.sin(psi)
        ox = (x - self.tex.x0_m) / s - 0.5
        oy = (y - self.tex.y0_m) / s - 0.5
        return np.array([
            [g * rx / s, -g * fx / s, ox - g * (rx - fx) * c / s],
            [g * ry / s, -g * fy / s, oy - g * (ry - fy) * c / s],
        ])

    def warp(self, raster: np.ndarray, pose: np.ndarray) -> np.ndarray:
        return cv2.warpAffine(raster, self._affine(pose), (self.res, self.res),
                              flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_REPLICATE)

    # rendering --------------------------------------------------------------
    def _draw_objects(self, img: np.ndarray, uv: np.ndarray, objs: SceneObjects, idx: np.ndarray,
                      gsd: float, psi: float, vis: np.ndarray) -> None:
        psf = self.cfg.psf_px
        res = self.res
        for k in idx:
            a_m, b_m = OBJECT_SEMI_AXES_M[int(objs.kind[k])]
            s1 = np.hypot(a_m / 2 / gsd, psf)
            s2 = np.hypot(b_m / 2 / gsd, psf)
            energy = objs.contrast[k] * vis[k] * np.pi * a_m * b_m / gsd**2
            th = objs.angle_rad[k]
            # long axis in image coordinates: u = o . right, v = -(o . forward)
            ou = np.cos(th) * np.cos(psi) - np.sin(th) * np.sin(psi)
            ov = -(np.cos(th) * np.sin(psi) + np.sin(th) * np.cos(psi))
            u, v = uv[k]
            r = int(np.ceil(3 * s1)) + 1
            cu, cv = int(np.floor(u)), int(np.floor(v))
            if cu + r + 2 <= 0 or cv + r + 2 <= 0 or cu - r >= res or cv - r >= res:
                continue
            du = np.arange(cu - r, cu + r + 2)[None, :] - u
            dv = np.arange(cv - r, cv + r + 2)[:, None] - v
            p = du * ou + dv * ov
            q = -du * ov + dv * ou
            blob = np.exp(-0.5 * (p * p / (s1 * s1) + q * q / (s2 * s2)))
            blob *= energy / blob.sum()  # pixels integrate the radiance: the samples sum to the energy
            u0, v0 = max(cu - r, 0), max(cv - r, 0)
            u1, v1 = min(cu + r + 2, res), min(cv + r + 2, res)
            img[v0:v1, u0:u1] += blob[v0 - (cv - r):v1 - (cv - r), u0 - (cu - r):u1 - (cu - r)].astype(np.float32)

    def render(self, poses: np.ndarray, speed_mps: np.ndarray, visibility_m: np.ndarray,
               rain_mm_per_h: np.ndarray, jam: np.ndarray, objs: SceneObjects,
               rng: np.random.Generator) -> Frames:
        """Render one frame per pose (rows of ``poses``: x, y, agl, heading)."""
        cfg, res = self.cfg, self.res
        b = len(poses)
        poses = np.asarray(poses, dtype=np.float64).reshape(b, 4)
        gsd = self.gsd_m(poses[:, 2])
        images = np.zeros((b, res, res), np.float32)
        prior = np.zeros((b, res, res), np.float32)
        if len(objs.xy_m) and b:
            uv_all = self.world_to_pixel(poses, objs.xy_m)
            vis_all = 1.0 - 0.9 * self.tex.canopy_at(objs.xy_m)
        contrast = np.exp(-KOSCHMIEDER * poses[:, 2] / np.asarray(visibility_m, dtype=np.float64))
        sigma = cfg.noise_std * (1.0 + np.asarray(rain_mm_per_h, dtype=np.float64) / 10.0)
        off = rng.integers(0, NOISE_BANK_PX - res, (b, 2))
        blur = np.rint(np.asarray(speed_mps, dtype=np.float64) * cfg.exposure_s / gsd).astype(np.int64)
        for f in range(b):
            prior[f] = self.warp(self.tex.prior, poses[f])
            img = images[f]
            img[:] = self.warp(self.tex.true, poses[f])
            if len(objs.xy_m):
                uv = uv_all[f]
                inside = np.nonzero((uv > -8).all(1) & (uv < res + 8).all(1))[0]
                if len(inside):
                    self._draw_objects(img, uv, objs, inside, float(gsd[f]), float(poses[f, 3]), vis_all)
            if blur[f] >= 2:
                img[:] = cv2.blur(img, (1, int(blur[f])))
            img *= np.float32(contrast[f])
            img += np.float32((1.0 - contrast[f]) * AIRLIGHT)
            img += np.float32(sigma[f]) * self.noise_bank[off[f, 0]:off[f, 0] + res, off[f, 1]:off[f, 1] + res]
        noise = self.noise_bank
        jam = np.asarray(jam, dtype=np.float64)
        u_drop = rng.random(b)
        valid = u_drop >= cfg.jam_drop_factor * jam
        for f in np.nonzero(jam > 0)[0]:
            n_bands = int(np.ceil(6 * jam[f]))
            rows = rng.integers(0, res, n_bands)
            heights = rng.integers(2, 9, n_bands)
            levels = rng.normal(0.0, 40.0 * jam[f], n_bands)
            for r, hgt, lev in zip(rows, heights, levels, strict=True):
                hh = images[f, r:r + hgt].shape[0]
                images[f, r:r + hh] += lev + noise[r:r + hh, :res] * 4.0 * sigma[f]
        images[~valid] = 0.0
        np.rint(images, out=images)
        out = np.clip(images, 0.0, 255.0, out=images).astype(np.uint8)
        return Frames(out, prior, poses, gsd, valid)
