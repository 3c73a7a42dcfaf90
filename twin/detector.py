"""Intrusion detectors for camera frames, their training data, evaluation and alert confirmation.

Interface: ``detector.detect(frames, threshold) -> Detections``. A detector takes a
batch of :class:`twin.camera.Frames` (images, the known-terrain prior rendered at
the same pose, camera poses) and returns every detection with a score in [0, 1],
its pixel and its ground position (projected through the camera pose).

Both detectors start from the same change signal: per frame, the image is fitted
to the prior by least squares (``img ~ a * prior + b`` absorbs fog and gain), and
the residual divided by its standard deviation is a signal-to-noise map.

* :class:`ClassicalDetector` (OpenCV): smooth the SNR map with a 3x3 Gaussian
  (matched filter for a point source), threshold it, take connected components
  (``cv2.connectedComponentsWithStats``), drop blobs larger than a vehicle (with
  its blurred halo) at this ground sample distance, score = peak / (peak + snr_half).
* :class:`CNNDetector` (torch): a four-layer fully convolutional net on
  [normalised image, SNR map] that outputs an objectness logit per 4 x 4 pixel
  cell; peaks (3 x 3 cell maxima) above threshold are refined to the brightest
  SNR pixel in their cell. Training weights positives by ``pos_weight``; the
  shipped weights carry ``logit_offset = -log(pos_weight)`` so that the score is
  a calibrated probability again. It is trained (:func:`train_cnn`,
  ``bordertwin detector train``) on frames the twin renders with exact labels:
  intruders are positives; decoys, clutter and everything else negatives.
  Weights ship in ``twin/weights/detector_cnn.pt`` and load with
  ``torch.load(..., weights_only=True)``.

:func:`sample_frames` draws labelled frames (pose, altitude, heading, speed,
visibility, rain, jamming, people, vehicles and decoys in view) from a seed;
:func:`evaluate` matches detections to true intruders per frame (within
``max(5 m, 3 gsd)``; a duplicate detection of an intruder already matched is
neither a hit nor a false alarm, as in the env) and bins precision, recall and
false alarms per 100 frames by altitude, visibility and land cover;
:func:`average_precision` summarises a detector over all thresholds.

:class:`AlertConfirmer`: a detection becomes an alert when at least ``k``
detections (itself included) fell within ``radius_m`` of it in the last
``window_s`` seconds.
"""

from __future__ import annotations

from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import cv2
import numpy as np
from scipy import ndimage

from twin.camera import DECOY, OBJECT_CONTRAST, PERSON, VEHICLE, Camera, Frames, SceneObjects
from twin.terrain import LAND_COVER_NAMES, BorderMap

CELL_PX = 4
SNR_CLIP = 30.0
DEFAULT_WEIGHTS = "detector_cnn.pt"


@dataclass(frozen=True)
class Detections:
    frame: np.ndarray  # (K,) index of the frame in the batch
    score: np.ndarray  # (K,) in [0, 1]
    uv_px: np.ndarray  # (K, 2) pixel (column, row)
    xy_m: np.ndarray  # (K, 2) ground position

    @staticmethod
    def empty() -> Detections:
        return Detections(np.zeros(0, np.int64), np.zeros(0), np.zeros((0, 2)), np.zeros((0, 2)))

    def above(self, threshold: float) -> Detections:
        """The detections scoring >= threshold (what detecting at that threshold returns)."""
        k = self.score >= threshold
        return Detections(self.frame[k], self.score[k], self.uv_px[k], self.xy_m[k])


def snr_maps(frames: Frames) -> tuple[np.ndarray, np.ndarray]:
    """(SNR of the residual against the prior, image standardised per frame), both (B, H, W) float32."""
    img = frames.images.astype(np.float32)
    b = len(img)
    # statistics on every other pixel (4096 samples a frame): as good, four times cheaper
    xs = frames.prior[:, ::2, ::2].reshape(b, -1)
    ys = img[:, ::2, ::2].reshape(b, -1)
    xm, ym = xs.mean(1), ys.mean(1)
    xc = xs - xm[:, None]
    a = (xc * (ys - ym[:, None])).mean(1) / np.maximum((xc * xc).mean(1), 1e-6)
    rs = ys - ym[:, None] - a[:, None] * xc
    sd = rs.std(1, keepdims=True)  # inflated by bright objects and jamming bands: clip, then mean |res|
    noise = np.maximum(1.2533 * np.minimum(np.abs(rs), 3.0 * sd).mean(1), 0.5)
    # snr = (img - ym - a (prior - xm)) / noise, as one fused affine map per frame
    inv = (1.0 / noise)[:, None, None].astype(np.float32)
    snr = img * inv
    snr -= frames.prior * (a[:, None, None] * inv).astype(np.float32)
    snr += ((a * xm - ym)[:, None, None] * inv).astype(np.float32)
    np.clip(snr, -SNR_CLIP, SNR_CLIP, out=snr)
    ystd = np.maximum(ys.std(1), 1.0)
    norm = img - ym[:, None, None]
    norm *= (1.0 / ystd)[:, None, None].astype(np.float32)
    snr[~frames.valid] = 0.0
    norm[~frames.valid] = 0.0
    return snr, norm


class ClassicalDetector:
    """Known-terrain background subtraction + blob analysis (OpenCV)."""

    name = "classical"

    def __init__(self, camera: Camera, snr_thresh: float = 3.5, snr_half: float = 14.0):
        self.camera = camera
        self.snr_thresh = snr_thresh  # smoothed-SNR level that starts a blob
        self.snr_half = snr_half  # peak SNR that scores 0.5 (its best F1 on training-like frames is at 0.3)

    def detect(self, frames: Frames, threshold: float = 0.5) -> Detections:
        snr, _ = snr_maps(frames)
        sm = _smooth3(snr) * 1.6  # 3x3 binomial: noise std 0.375 -> 0.6 after the gain
        mask = sm > self.snr_thresh
        out_f, out_s, out_uv = [], [], []
        for f in np.nonzero(mask.reshape(len(mask), -1).any(1) & frames.valid)[0]:
            n, lab, stats, cent = cv2.connectedComponentsWithStats(mask[f].astype(np.uint8), connectivity=8)
            max_area = 4.0 * np.pi * 2.2 * 0.9 / frames.gsd_m[f] ** 2 + 16.0  # a vehicle and its halo
            ks = np.arange(1, n)
            ks = ks[stats[ks, cv2.CC_STAT_AREA] <= max_area]
            if len(ks) == 0:
                continue
            peak = np.asarray(ndimage.maximum(sm[f], lab, ks))
            score = peak / (peak + self.snr_half)
            keep = score >= threshold
            out_f += [f] * int(keep.sum())
            out_s += list(score[keep])
            out_uv += list(cent[ks[keep]])
        return _finish(self.camera, frames, out_f, out_s, out_uv)


def _smooth3(x: np.ndarray) -> np.ndarray:
    """Separable [1 2 1] / 4 smoothing of a (B, H, W) batch, edges replicated."""
    p = np.pad(x, ((0, 0), (1, 1), (1, 1)), mode="edge")
    r = 0.25 * p[:, :-2] + 0.5 * p[:, 1:-1] + 0.25 * p[:, 2:]
    return 0.25 * r[:, :, :-2] + 0.5 * r[:, :, 1:-1] + 0.25 * r[:, :, 2:]


def _finish(camera, frames, f, s, uv) -> Detections:
    if not f:
        return Detections.empty()
    f = np.asarray(f, dtype=np.int64)
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    return Detections(f, np.asarray(s, dtype=np.float64), uv, camera.pixel_to_world(frames.poses[f], uv))


def build_net(width: int = 8):
    """The detector CNN: 128 px in, one objectness logit per 4 x 4 cell out (receptive field 15 px)."""
    import torch.nn as nn

    net = nn.Sequential(
        nn.Conv2d(2, width, 3, stride=2, padding=1), nn.ReLU(),
        nn.Conv2d(width, 2 * width, 3, stride=2, padding=1), nn.ReLU(),
        nn.Conv2d(2 * width, 2 * width, 3, padding=1), nn.ReLU(),
        nn.Conv2d(2 * width, 1, 1),
    )
    nn.init.constant_(net[-1].bias, -4.6)  # start at P(intruder) = 0.01 per cell: features must fire for it
    return net


def net_input(frames: Frames):
    import torch

    snr, norm = snr_maps(frames)
    x = np.empty(snr.shape + (2,), np.float32)  # NHWC: torch's channels_last layout, ~25 % faster convs
    np.clip(norm, -5.0, 5.0, out=x[..., 0])
    np.multiply(snr, np.float32(0.2), out=x[..., 1])
    return torch.from_numpy(x).permute(0, 3, 1, 2), snr


def default_weights_path() -> Path:
    return Path(str(resources.files("twin").joinpath("weights", DEFAULT_WEIGHTS)))


class CNNDetector:
    """Small fully convolutional net trained on the twin's own frames."""

    name = "cnn"

    def __init__(self, camera: Camera, weights: str | Path = "", net=None, logit_offset: float = 0.0):
        import torch

        self.camera = camera
        if net is None:
            path = Path(weights) if weights else default_weights_path()
            if not path.is_file():
                raise FileNotFoundError(f"{path}: no detector weights (train with `bordertwin detector train`)")
            blob = torch.load(path, map_location="cpu", weights_only=True)
            net = build_net(int(blob["width"]))
            net.load_state_dict(blob["state_dict"])
            logit_offset = float(blob["logit_offset"])
        self.net = net.eval().to(memory_format=torch.channels_last)
        self.logit_offset = logit_offset

    def probabilities(self, frames: Frames) -> tuple[np.ndarray, np.ndarray]:
        """Per-cell intruder probability (B, H/4, W/4), and the SNR map."""
        import torch

        x, snr = net_input(frames)
        with torch.inference_mode():
            logit = self.net(x)[:, 0].numpy()
        p = 1.0 / (1.0 + np.exp(-(logit + self.logit_offset)))
        p[~frames.valid] = 0.0
        return p, snr

    def detect(self, frames: Frames, threshold: float = 0.5) -> Detections:
        if len(frames.images) == 0 or not frames.valid.any():
            return Detections.empty()
        p, snr = self.probabilities(frames)
        f, ci, cj = np.nonzero(p >= threshold)
        if len(f) == 0:
            return Detections.empty()
        pad = np.pad(p, ((0, 0), (1, 1), (1, 1)))
        peak = np.max([pad[f, ci + di, cj + dj] for di in range(3) for dj in range(3)], axis=0)
        keep = p[f, ci, cj] >= peak  # local maxima over 3 x 3 cells
        f, ci, cj = f[keep], ci[keep], cj[keep]
        blocks = snr.reshape(len(snr), snr.shape[1] // CELL_PX, CELL_PX, snr.shape[2] // CELL_PX, CELL_PX)
        cell = blocks[f, ci, :, cj, :].reshape(len(f), -1)
        k = cell.argmax(1)
        uv = np.stack([cj * CELL_PX + k % CELL_PX, ci * CELL_PX + k // CELL_PX], 1).astype(np.float64)
        return _finish(self.camera, frames, list(f), list(p[f, ci, cj]), uv)


def make_detector(kind: str, camera: Camera, weights: str | Path = ""):
    """``"cnn"`` (shipped or given weights) or ``"classical"``."""
    if kind == "classical":
        return ClassicalDetector(camera)
    if kind == "cnn":
        return CNNDetector(camera, weights)
    raise ValueError(f"unknown detector {kind!r} (expected 'cnn' or 'classical')")


class AlertConfirmer:
    """k detections within radius and window make an alert; k = 1 passes every detection."""

    def __init__(self, k: int, window_s: float, radius_m: float):
        self.k, self.window_s, self.radius_m = k, window_s, radius_m
        self.reset()

    def reset(self) -> None:
        self.t = np.zeros(0)
        self.xy = np.zeros((0, 2))

    def confirm(self, t_s: float, xy: np.ndarray) -> np.ndarray:
        keep = self.t > t_s - self.window_s
        self.t = np.concatenate([self.t[keep], np.full(len(xy), t_s)])
        self.xy = np.concatenate([self.xy[keep], xy])
        if self.k <= 1 or len(xy) == 0:
            return np.ones(len(xy), dtype=bool)
        d2 = ((xy[:, None, :] - self.xy[None]) ** 2).sum(-1)
        return (d2 <= self.radius_m**2).sum(1) >= self.k


# ----------------------------------------------------------------------------- data


@dataclass(frozen=True)
class LabelledFrames:
    frames: Frames
    visibility_m: np.ndarray  # (B,)
    rain_mm_per_h: np.ndarray  # (B,)
    jam: np.ndarray  # (B,)
    frame_cover: np.ndarray  # (B,) land cover under the frame centre
    intruder_frame: np.ndarray  # (T,) which frame each true intruder is in
    intruder_xy: np.ndarray  # (T, 2)
    intruder_kind: np.ndarray  # (T,) PERSON or VEHICLE
    intruder_cover: np.ndarray  # (T,) land cover under it
    decoy_frame: np.ndarray  # (D,)
    decoy_xy: np.ndarray  # (D, 2)


@dataclass(frozen=True)
class FrameSampler:
    """How :func:`sample_frames` draws frames; one generator seed fixes all of it."""

    agl_m: tuple[float, float] = (30.0, 150.0)  # uniform flight height
    visibility_m: tuple[float, ...] = (10_000.0, 10_000.0, 3000.0, 1200.0, 600.0)  # drawn uniformly
    rain_mm_per_h: tuple[float, ...] = (0.0, 0.0, 0.0, 2.0, 8.0)  # drawn uniformly
    jam_fraction: float = 0.1  # frames inside a jamming zone (level uniform 0.1-0.9)
    intruders_per_frame: float = 1.5  # Poisson mean, uniform over the footprint
    vehicle_fraction: float = 0.2
    decoys_per_frame: float = 1.5
    forest_bias: float = 0.3  # fraction of frames centred over forest


def sample_frames(camera: Camera, border_map: BorderMap, n: int, rng: np.random.Generator,
                  spec: FrameSampler | None = None) -> LabelledFrames:
    """Render ``n`` labelled frames at random poses over ``border_map``."""
    spec = spec or FrameSampler()
    m = border_map
    fy, fx = np.nonzero(m.land_cover == 1)
    gx, gy = m.grid.centers()
    poses = np.zeros((n, 4))
    x = rng.uniform(0.0, m.length_m, n)
    y = m.border_y(x) + rng.uniform(0.0, m.depth_m, n)
    forest = rng.random(n) < spec.forest_bias
    if len(fy):
        pick = rng.integers(0, len(fy), n)
        x = np.where(forest, gx[fy[pick], fx[pick]], x)
        y = np.where(forest, gy[fy[pick], fx[pick]], y)
    poses[:, 0], poses[:, 1] = x, y
    poses[:, 2] = rng.uniform(*spec.agl_m, n)
    poses[:, 3] = rng.uniform(-np.pi, np.pi, n)
    speed = rng.uniform(0.0, 21.0, n)
    vis = np.asarray(spec.visibility_m)[rng.integers(0, len(spec.visibility_m), n)]
    rain = np.asarray(spec.rain_mm_per_h)[rng.integers(0, len(spec.rain_mm_per_h), n)]
    jam = np.where(rng.random(n) < spec.jam_fraction, rng.uniform(0.1, 0.9, n), 0.0)
    images, priors, gsds, valid = [], [], [], []
    it_f, it_xy, it_k, dc_f, dc_xy = [], [], [], [], []
    for f in range(n):
        ni, nd = rng.poisson(spec.intruders_per_frame), rng.poisson(spec.decoys_per_frame)
        uv = rng.uniform(-0.5, camera.res - 0.5, (ni + nd, 2))
        pts = camera.pixel_to_world(np.repeat(poses[f:f + 1], ni + nd, 0), uv)
        kind = np.where(rng.random(ni) < spec.vehicle_fraction, VEHICLE, PERSON)
        kinds = np.concatenate([kind, np.full(nd, DECOY)]).astype(np.int64)
        lo = np.array([OBJECT_CONTRAST[k][0] for k in (PERSON, VEHICLE, DECOY)])[kinds]
        hi = np.array([OBJECT_CONTRAST[k][1] for k in (PERSON, VEHICLE, DECOY)])[kinds]
        objs = SceneObjects(pts, kinds, rng.uniform(0, np.pi, ni + nd), rng.uniform(lo, hi))
        fr = camera.render(poses[f:f + 1], speed[f:f + 1], vis[f:f + 1], rain[f:f + 1], jam[f:f + 1], objs, rng)
        images.append(fr.images[0])
        priors.append(fr.prior[0])
        gsds.append(fr.gsd_m[0])
        valid.append(fr.valid[0])
        it_f += [f] * ni
        it_xy.append(pts[:ni])
        it_k.append(kind)
        dc_f += [f] * nd
        dc_xy.append(pts[ni:])
    frames = Frames(np.stack(images), np.stack(priors), poses, np.asarray(gsds), np.asarray(valid))
    it_xy = np.concatenate(it_xy).reshape(-1, 2)
    return LabelledFrames(
        frames, vis, rain, jam, m.land_cover_at(poses[:, :2]), np.asarray(it_f, np.int64), it_xy,
        np.concatenate(it_k).astype(np.int64), m.land_cover_at(it_xy),
        np.asarray(dc_f, np.int64), np.concatenate(dc_xy).reshape(-1, 2))


def heatmap_targets(camera: Camera, data: LabelledFrames) -> np.ndarray:
    """(B, H/4, W/4) float32: 1 in the cell holding each intruder's centre."""
    res = camera.res
    n = len(data.frames.images)
    t = np.zeros((n, res // CELL_PX, res // CELL_PX), np.float32)
    if len(data.intruder_xy):
        uv = np.array([camera.world_to_pixel(data.frames.poses[f:f + 1], data.intruder_xy[k:k + 1])[0, 0]
                       for k, f in enumerate(data.intruder_frame)])
        ok = (uv >= 0).all(1) & (uv <= res - 1).all(1) & data.frames.valid[data.intruder_frame]
        c = np.clip(np.round(uv[ok]).astype(np.int64) // CELL_PX, 0, res // CELL_PX - 1)
        t[data.intruder_frame[ok], c[:, 1], c[:, 0]] = 1.0
    return t


# ----------------------------------------------------------------------------- scoring


@dataclass(frozen=True)
class Matched:
    """Per-frame matching of detections to true intruders."""

    hit: np.ndarray  # (T,) bool per true intruder
    true_positive: np.ndarray  # (K,) bool per detection: it claimed an intruder
    false_alarm: np.ndarray  # (K,) bool per detection
    decoy_alarm: np.ndarray  # (K,) bool: false alarm within the radius of a decoy


def match_frames(data: LabelledFrames, det: Detections) -> Matched:
    hit = np.zeros(len(data.intruder_xy), dtype=bool)
    tp = np.zeros(len(det.frame), dtype=bool)
    fa = np.zeros(len(det.frame), dtype=bool)
    decoy = np.zeros(len(det.frame), dtype=bool)
    radius = np.maximum(5.0, 3.0 * data.frames.gsd_m)
    for f in np.unique(det.frame):
        dk = np.nonzero(det.frame == f)[0]
        dk = dk[np.argsort(-det.score[dk], kind="stable")]
        ti = np.nonzero(data.intruder_frame == f)[0]
        di = np.nonzero(data.decoy_frame == f)[0]
        r2 = radius[f] ** 2
        for k in dk:
            p = det.xy_m[k]
            d2 = ((data.intruder_xy[ti] - p) ** 2).sum(1) if len(ti) else np.zeros(0)
            near = ti[d2 <= r2]
            if len(near):
                free = near[~hit[near]]
                if len(free):
                    hit[free[np.argmin(((data.intruder_xy[free] - p) ** 2).sum(1))]] = True
                    tp[k] = True
                continue
            fa[k] = True
            if len(di) and (((data.decoy_xy[di] - p) ** 2).sum(1) <= r2).any():
                decoy[k] = True
    return Matched(hit, tp, fa, decoy)


def average_precision(data: LabelledFrames, det: Detections) -> float:
    """Area under the precision-recall curve over the detections' scores (run the detector
    at a low threshold). Detections are taken best first; duplicates count for neither."""
    m = match_frames(data, det)
    order = np.argsort(-det.score, kind="stable")
    tp, fa = m.true_positive[order], m.false_alarm[order]
    keep = tp | fa
    tp, fa = tp[keep], fa[keep]
    if not len(data.intruder_xy) or not tp.any():
        return 0.0
    ctp = np.cumsum(tp)
    precision = ctp / np.arange(1, len(tp) + 1)
    envelope = np.maximum.accumulate(precision[::-1])[::-1]  # interpolated precision (VOC style)
    return float(envelope[tp].sum() / len(data.intruder_xy))


def _prf(hit, fa_count, n_frames) -> dict:
    tp = int(np.count_nonzero(hit))
    n_true = int(len(hit))
    return {
        "frames": int(n_frames),
        "intruders": n_true,
        "recall": tp / n_true if n_true else float("nan"),
        "precision": tp / (tp + fa_count) if tp + fa_count else float("nan"),
        "false_alarms_per_100_frames": 100.0 * fa_count / n_frames if n_frames else float("nan"),
    }


AGL_BINS_M = (30.0, 50.0, 70.0, 90.0, 110.0, 130.0, 150.0)
VISIBILITY_BINS = (("clear >= 5 km", 5000.0, np.inf), ("haze 1-5 km", 1000.0, 5000.0), ("fog < 1 km", 0.0, 1000.0))


def evaluate(data: LabelledFrames, det: Detections) -> dict:
    """Overall, per altitude bin, per visibility bin and per land cover: precision, recall, FA/100 frames."""
    mt = match_frames(data, det)
    agl = data.frames.poses[:, 2]
    fa_frame = det.frame[mt.false_alarm]
    out = {"overall": _prf(mt.hit, len(fa_frame), len(agl)),
           "decoy_false_alarm_fraction": float(mt.decoy_alarm.sum() / max(mt.false_alarm.sum(), 1)),
           "by_altitude": {}, "by_visibility": {}, "by_land_cover": {}}

    def subset(frame_mask):
        it = frame_mask[data.intruder_frame]
        return _prf(mt.hit[it], int(frame_mask[fa_frame].sum()), int(frame_mask.sum()))

    for lo, hi in zip(AGL_BINS_M[:-1], AGL_BINS_M[1:], strict=True):
        out["by_altitude"][f"{lo:.0f}-{hi:.0f} m"] = subset((agl >= lo) & (agl < hi + (hi == AGL_BINS_M[-1])))
    for name, lo, hi in VISIBILITY_BINS:
        out["by_visibility"][name] = subset((data.visibility_m >= lo) & (data.visibility_m < hi))
    for c, name in enumerate(LAND_COVER_NAMES):
        fm = data.frame_cover == c
        it = data.intruder_cover == c
        if fm.any() or it.any():
            out["by_land_cover"][name] = _prf(mt.hit[it], int(fm[fa_frame].sum()), int(fm.sum()))
    return out


# ----------------------------------------------------------------------------- training


@dataclass(frozen=True)
class TrainConfig:
    seed: int = 0  # generator seed for frames and the net's initial weights
    steps: int = 2500  # optimiser steps (the shipped weights)
    batch: int = 32  # frames per step, freshly rendered each step
    lr: float = 3e-3  # Adam learning rate (cosine-decayed to 5 %)
    width: int = 8  # channels of the first conv layer
    pos_weight: float = 5.0  # BCE weight of the positive cells; undone at inference (logit - log w)
    scenario: str = "normal"  # whose map and camera the frames come from


def train_cnn(camera: Camera, border_map: BorderMap, cfg: TrainConfig, progress=None):
    """Train the detector net on freshly rendered frames; returns (net, list of per-step losses)."""
    import torch

    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    net = build_net(cfg.width)
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, cfg.steps, eta_min=cfg.lr * 0.05)
    pos_w = torch.tensor(cfg.pos_weight)
    losses = []
    for _ in range(cfg.steps):
        data = sample_frames(camera, border_map, cfg.batch, rng)
        x, _ = net_input(data.frames)
        y = torch.from_numpy(heatmap_targets(camera, data))
        logit = net(x)[:, 0]
        loss = torch.nn.functional.binary_cross_entropy_with_logits(logit, y, pos_weight=pos_w)
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        losses.append(loss.item())
        if progress is not None:
            progress(losses[-1])
    return net.eval(), losses


def save_weights(net, path: str | Path, cfg: TrainConfig) -> None:
    import torch

    torch.save({"width": cfg.width, "seed": cfg.seed, "steps": cfg.steps,
                "logit_offset": -float(np.log(cfg.pos_weight)),
                "state_dict": {k: v.detach().clone() for k, v in net.state_dict().items()}}, path)


# ----------------------------------------------------------------------------- calibration


def _altitude_factor(agl, best_agl_m, agl_scale_m):
    over = np.maximum(np.asarray(agl) - best_agl_m, 0.0) / agl_scale_m
    return np.exp(-(over**2))


CALIBRATED_KEYS = ("p_max", "best_agl_m", "agl_scale_m", "forest_factor", "settlement_factor", "decoy_confusion",
                   "clutter_per_frame", "fog_extinction")
"""The ``[sensor]`` keys :func:`calibrate_analytic` fits (its result holds each)."""


def calibrate_analytic(camera: Camera, border_map: BorderMap, detector, rng: np.random.Generator,
                       frames_per_bin: int = 150, threshold: float = 0.5) -> dict:
    """Fit the analytic sensor's parameters to ``detector``'s measured per-frame behaviour.

    Clear-weather frames in 10 m altitude bins from 30 to 150 m. Per-frame recall of
    intruders on unoccluded ground (open, road) gives p_max, best_agl_m and agl_scale_m
    (least squares of p_max * a(agl)); forest and settlement factors are hits over the
    fitted prediction for intruders on that cover; decoy_confusion is decoy false alarms
    over the fitted P(detect) * (1.5 - a(agl)) summed over decoys in view; clutter_per_frame
    is false alarms on frames with neither intruders nor decoys in view over the summed
    (1 - a(agl)) of those frames; fog_extinction k solves, for intruders on unoccluded
    ground in frames at 1.2 and 0.6 km visibility, sum of p_max a(agl) exp(-k agl / vis)
    = hits."""
    from scipy.optimize import brentq, curve_fit

    from twin.terrain import FOREST, OPEN, ROAD, SETTLEMENT

    edges = np.arange(30.0, 151.0, 10.0)
    parts = []
    for lo, hi in zip(edges[:-1], edges[1:], strict=True):
        spec = FrameSampler(agl_m=(lo, hi), visibility_m=(1e9,), rain_mm_per_h=(0.0,), jam_fraction=0.0)
        parts.append(sample_frames(camera, border_map, frames_per_bin, rng, spec))
    agl_i, hit_i, cov_i, agl_d, dec_fa = [], [], [], [], 0
    for data in parts:
        det = detector.detect(data.frames, threshold)
        m = match_frames(data, det)
        agl_i.append(data.frames.poses[data.intruder_frame, 2])
        hit_i.append(m.hit)
        cov_i.append(data.intruder_cover)
        agl_d.append(data.frames.poses[data.decoy_frame, 2])
        dec_fa += int(m.decoy_alarm.sum())
    empty_spec = FrameSampler(agl_m=(30.0, 150.0), visibility_m=(1e9,), rain_mm_per_h=(0.0,), jam_fraction=0.0,
                              intruders_per_frame=0.0, decoys_per_frame=0.0)
    empty = sample_frames(camera, border_map, 8 * frames_per_bin, rng, empty_spec)
    empty_fa = len(detector.detect(empty.frames, threshold).frame)
    fog_spec = FrameSampler(agl_m=(30.0, 150.0), visibility_m=(1200.0, 600.0), rain_mm_per_h=(0.0,), jam_fraction=0.0)
    fog = sample_frames(camera, border_map, 4 * frames_per_bin, rng, fog_spec)
    fog_hit = match_frames(fog, detector.detect(fog.frames, threshold)).hit
    fog_agl = fog.frames.poses[fog.intruder_frame, 2]
    fog_vis = fog.visibility_m[fog.intruder_frame]
    fog_sel = np.isin(fog.intruder_cover, (OPEN, ROAD))
    agl_i, hit_i, cov_i = np.concatenate(agl_i), np.concatenate(hit_i), np.concatenate(cov_i)
    agl_d = np.concatenate(agl_d)
    n_frames = sum(len(p.frames.images) for p in parts) + len(empty.frames.images) + len(fog.frames.images)
    clear = np.isin(cov_i, (OPEN, ROAD))
    mids = (edges[:-1] + edges[1:]) / 2
    b = np.digitize(agl_i, edges[1:-1])
    rec = np.array([hit_i[clear & (b == k)].mean() for k in range(len(mids))])

    def model(agl, p_max, best, scale):
        return p_max * _altitude_factor(agl, best, scale)

    (p_max, best, scale), _ = curve_fit(model, mids, rec, p0=(rec.max(), 40.0, 60.0),
                                        bounds=([0.0, 1.0, 1.0], [1.0, 150.0, 500.0]))

    def factor(cover):
        sel = cov_i == cover
        pred = model(agl_i[sel], p_max, best, scale).sum()
        return float(np.clip(hit_i[sel].sum() / pred, 0.0, 1.0)) if pred > 0 else 1.0

    decoy_pred = (model(agl_d, p_max, best, scale) * (1.5 - _altitude_factor(agl_d, best, scale))).sum()
    clutter_pred = (1.0 - _altitude_factor(empty.frames.poses[:, 2], best, scale)).sum()
    fog_clear = model(fog_agl[fog_sel], p_max, best, scale)
    fog_ratio = fog_agl[fog_sel] / fog_vis[fog_sel]

    def fog_gap(k):
        return (fog_clear * np.exp(-k * fog_ratio)).sum() - fog_hit[fog_sel].sum()

    fog_k = float(brentq(fog_gap, 0.0, 20.0)) if fog_gap(0.0) > 0 > fog_gap(20.0) else (0.0 if fog_gap(0.0) <= 0 else 20.0)
    return {
        "p_max": float(p_max), "best_agl_m": float(best), "agl_scale_m": float(scale),
        "forest_factor": factor(FOREST), "settlement_factor": factor(SETTLEMENT),
        "decoy_confusion": float(np.clip(dec_fa / decoy_pred, 0.0, 1.0)) if decoy_pred > 0 else 0.0,
        "clutter_per_frame": float(empty_fa / clutter_pred) if clutter_pred > 0 else 0.0,
        "fog_extinction": fog_k,
        "measured_recall_by_altitude": {f"{m:.0f}": float(r) for m, r in zip(mids, rec, strict=True)},
        "frames": int(n_frames),
    }
