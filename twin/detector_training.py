"""Labelled frames, scoring, training and calibration of the intrusion detectors (offline tools).

The runtime detectors live in :mod:`twin.detector`; this module is what
``bordertwin detector train | eval | calibrate``, the tests and the benchmarks use
around them.

* Data: :func:`sample_frames` draws labelled frames (pose, altitude, heading, speed,
  visibility, rain, jamming, people, vehicles and decoys in view) from a seed, as
  :class:`FrameSampler` says; :func:`heatmap_targets` turns their labels into the
  CNN's per-cell targets.
* Scoring: :func:`evaluate` matches detections to true intruders per frame (within
  ``max(5 m, 3 gsd)``; a duplicate detection of an intruder already matched is
  neither a hit nor a false alarm, as in the env) and bins precision, recall and
  false alarms per 100 frames by altitude, visibility and land cover;
  :func:`average_precision` summarises a detector over all thresholds.
* Training: :func:`train_cnn` fits :func:`twin.detector.build_net` on freshly
  rendered frames (intruders are positives; decoys, clutter and everything else
  negatives); :func:`save_weights` writes what :class:`twin.detector.CNNDetector`
  loads.
* Calibration: :func:`calibrate_analytic` fits the analytic sensor's
  :data:`CALIBRATED_KEYS` to a detector's measured per-frame behaviour.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from twin.camera import DECOY, OBJECT_CONTRAST, PERSON, VEHICLE, Camera, Frames, SceneObjects
from twin.detector import CELL_PX, Detections, build_net, net_input
from twin.sensing import altitude_curve
from twin.terrain import FOREST, LAND_COVER_NAMES, OPEN, ROAD, SETTLEMENT, BorderMap

TRAIN_MAP_SEED = 1_000
"""Generator seed of the detector's training maps (``gen-1000-<i>``)."""
HELDOUT_MAP_SEED = 2_000
"""Generator seed of the maps ``bordertwin detector eval --maps N`` scores on (``gen-2000-<i>``), never trained on."""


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


def precision_recall_curve(data: LabelledFrames, det: Detections) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(recall, precision, score) after each detection taken best first (run the detector at a low
    threshold); duplicates count for neither, so they are left out."""
    m = match_frames(data, det)
    order = np.argsort(-det.score, kind="stable")
    tp, fa = m.true_positive[order], m.false_alarm[order]
    keep = tp | fa
    tp, score = tp[keep], det.score[order][keep]
    ctp = np.cumsum(tp)
    recall = ctp / max(len(data.intruder_xy), 1)
    return recall, ctp / np.arange(1, len(tp) + 1), score


def average_precision(data: LabelledFrames, det: Detections) -> float:
    """Area under the precision-recall curve (interpolated precision, VOC style) over the detections' scores."""
    recall, precision, _ = precision_recall_curve(data, det)
    if not len(data.intruder_xy) or not len(recall) or recall[-1] == 0:
        return 0.0
    hit = np.diff(np.concatenate([[0.0], recall])) > 0
    envelope = np.maximum.accumulate(precision[::-1])[::-1]
    return float(envelope[hit].sum() / len(data.intruder_xy))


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
    """Overall, per altitude bin, per visibility bin and per land cover: precision, recall, FA/100 frames; and
    per kind of intruder (person, vehicle): recall only (a false alarm is of no kind)."""
    mt = match_frames(data, det)
    agl = data.frames.poses[:, 2]
    fa_frame = det.frame[mt.false_alarm]
    out = {"overall": _prf(mt.hit, len(fa_frame), len(agl)),
           "decoy_false_alarm_fraction": float(mt.decoy_alarm.sum() / max(mt.false_alarm.sum(), 1)),
           "by_altitude": {}, "by_visibility": {}, "by_land_cover": {}, "by_kind": {}}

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
    for kind, name in ((PERSON, "person"), (VEHICLE, "vehicle")):
        it = data.intruder_kind == kind
        r = _prf(mt.hit[it], 0, len(np.unique(data.intruder_frame[it])))
        out["by_kind"][name] = {**r, "precision": float("nan"), "false_alarms_per_100_frames": float("nan")}
    return out


TRAIN_SAMPLER = FrameSampler(visibility_m=(10_000.0, 10_000.0, 3000.0, 1200.0, 800.0, 600.0),
                             rain_mm_per_h=(0.0, 0.0, 0.0, 2.0, 8.0, 8.0), vehicle_fraction=0.35,
                             decoys_per_frame=3.0)
"""What the shipped weights trained on: 35 % of intruders vehicles, twice the decoys, half the frames in fog
(1.2, 0.8 and 0.6 km) and a third in rain. Evaluation and calibration draw the plain :class:`FrameSampler`
(20 % vehicles, 1.5 decoys a frame)."""


@dataclass(frozen=True)
class TrainConfig:
    """The training recipe; the defaults are the shipped weights' (``bordertwin detector train`` with no options)."""

    seed: int = 0  # generator seed for frames and the net's initial weights
    steps: int = 12_000  # optimiser steps
    batch: int = 32  # frames per step
    lr: float = 3e-3  # Adam learning rate (cosine-decayed to 5 %)
    width: int = 16  # channels of the first conv layer
    pos_weight: float = 5.0  # BCE weight of the positive cells; undone at inference (logit - log w)
    scenario: str = "normal"  # whose camera, and whose map joins the generated ones
    maps: int = 12  # generated maps (twin.generator, seed map_seed, indices 0 .. maps-1) beside the scenario's
    map_seed: int = TRAIN_MAP_SEED  # generator seed of those maps; held-out maps use another
    hard_fraction: float = 0.25  # share of each batch replayed from the hard-negative buffer
    hard_buffer: int = 512  # frames the buffer keeps (first in, first out)
    hard_score: float = 0.3  # a frame joins the buffer when a cell without an intruder scores this high
    flip: bool = True  # mirror half the frames left-right (image, prior and targets together)
    sampler: FrameSampler = TRAIN_SAMPLER  # what the training frames show (kinds of intruder, weather)


FrameSource = tuple[Camera, BorderMap]


def generated_sources(sensor, seed: int, n: int) -> list[FrameSource]:
    """Cameras and maps of the generated scenarios ``gen-<seed>-0 .. n-1`` (twin.generator), each seen
    through ``sensor`` (so every map is rendered by the same camera model as the scenario being trained)."""
    if n == 0:
        return []
    from twin.generator import generate_scenario
    from twin.terrain import build_map

    out = []
    for i in range(n):
        sc = generate_scenario(seed, i)
        out.append((Camera(sensor, sc.map), build_map(sc.map, sc.name)))
    return out


def sample_sources(sources: list[FrameSource], n: int, rng: np.random.Generator,
                   spec: FrameSampler | None = None) -> LabelledFrames:
    """``n`` labelled frames spread evenly over ``sources`` (frame ``f`` from source ``f % len``)."""
    counts = [len(range(k, n, len(sources))) for k in range(len(sources))]
    parts = [sample_frames(cam, m, c, rng, spec) for (cam, m), c in zip(sources, counts, strict=True) if c]
    return concat_frames(parts)


def concat_frames(parts: list[LabelledFrames]) -> LabelledFrames:
    """One set of labelled frames from several (frame indices of the later parts shifted)."""
    offs = np.cumsum([0] + [len(p.frames.images) for p in parts[:-1]])

    def cat(name):
        return np.concatenate([getattr(p, name) for p in parts])

    frames = Frames(*(np.concatenate([getattr(p.frames, f) for p in parts])
                      for f in ("images", "prior", "poses", "gsd_m", "valid")))
    return LabelledFrames(
        frames, cat("visibility_m"), cat("rain_mm_per_h"), cat("jam"), cat("frame_cover"),
        np.concatenate([p.intruder_frame + o for p, o in zip(parts, offs, strict=True)]), cat("intruder_xy"),
        cat("intruder_kind"), cat("intruder_cover"),
        np.concatenate([p.decoy_frame + o for p, o in zip(parts, offs, strict=True)]), cat("decoy_xy"))


class HardNegatives:
    """Frames on which the net, while training, scored a cell without an intruder at ``hard_score`` or more:
    decoys, clutter, forest edges. They are replayed in later batches until the buffer pushes them out."""

    def __init__(self, capacity: int):
        self.capacity = capacity
        self.x: list = []
        self.y: list = []

    def add(self, x, y, prob, min_score: float) -> None:
        neg = prob.detach() * (1.0 - y)
        for k in np.nonzero((neg.flatten(1).max(1).values >= min_score).numpy())[0]:
            self.x.append(x[k].clone())
            self.y.append(y[k].clone())
        del self.x[:-self.capacity], self.y[:-self.capacity]

    def draw(self, n: int, rng: np.random.Generator):
        import torch

        pick = rng.integers(0, len(self.x), n)
        return torch.stack([self.x[i] for i in pick]), torch.stack([self.y[i] for i in pick])


def _flip_half(x, y, rng: np.random.Generator):
    """Mirror a random half of the batch left-right. Heading stays along the image's vertical axis, so the
    motion blur keeps its direction; the scene is a plausible mirrored ground."""
    m = rng.random(len(x)) < 0.5
    if m.any():
        x, y = x.clone(), y.clone()
        x[m] = x[m].flip(-1)
        y[m] = y[m].flip(-1)
    return x, y


def _batch(sources: list[FrameSource], cfg: TrainConfig, rng: np.random.Generator, hard: HardNegatives):
    import torch

    n_hard = min(len(hard.x), int(round(cfg.hard_fraction * cfg.batch)))
    cam, m = sources[int(rng.integers(0, len(sources)))]
    data = sample_frames(cam, m, cfg.batch - n_hard, rng, cfg.sampler)
    x, _ = net_input(data.frames)
    y = torch.from_numpy(heatmap_targets(cam, data))
    if cfg.flip:
        x, y = _flip_half(x, y, rng)
    if n_hard:
        hx, hy = hard.draw(n_hard, rng)
        x, y = torch.cat([x.contiguous(), hx]), torch.cat([y, hy])
    return x.contiguous(), y


def train_cnn(sources: list[FrameSource], cfg: TrainConfig, progress=None):
    """Train the detector net on freshly rendered frames from ``sources`` (one source per step, drawn
    uniformly), with ``cfg.hard_fraction`` of each batch replayed hard negatives; returns (net, losses)."""
    import torch

    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    net = build_net(cfg.width)
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, cfg.steps, eta_min=cfg.lr * 0.05)
    pos_w = torch.tensor(cfg.pos_weight)
    hard = HardNegatives(cfg.hard_buffer)
    offset = -float(np.log(cfg.pos_weight))
    losses = []
    for _ in range(cfg.steps):
        x, y = _batch(sources, cfg, rng, hard)
        logit = net(x)[:, 0]
        loss = torch.nn.functional.binary_cross_entropy_with_logits(logit, y, pos_weight=pos_w)
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        if cfg.hard_fraction > 0:
            hard.add(x, y, torch.sigmoid(logit + offset), cfg.hard_score)
        losses.append(loss.item())
        if progress is not None:
            progress(losses[-1])
    return net.eval(), losses


def fit_logit_offset(net, sources: list[FrameSource], n: int, rng: np.random.Generator) -> float:
    """The offset b that makes sigmoid(logit + b) a calibrated probability per cell: b minimises the unweighted
    cross-entropy on ``n`` fresh frames spread over ``sources``. Training weights positives and replays hard
    negatives, which shifts the net's logits by a constant that -log(pos_weight) alone would not undo."""
    import torch
    from scipy.optimize import minimize_scalar

    data = sample_sources(sources, n, rng)
    with torch.inference_mode():
        z = net(net_input(data.frames)[0].contiguous())[:, 0].numpy().ravel().astype(np.float64)
    y = heatmap_targets(sources[0][0], data).ravel().astype(np.float64)  # the cameras differ in ground only

    def loss(b: float) -> float:
        return float(np.mean(np.logaddexp(0.0, z + b) - y * (z + b)))

    return float(minimize_scalar(loss, bounds=(-10.0, 10.0), method="bounded").x)


def save_weights(net, path: str | Path, cfg: TrainConfig, logit_offset: float | None = None) -> None:
    """``logit_offset``: from :func:`fit_logit_offset`; None: -log(pos_weight), the offset of plain training."""
    import torch

    offset = -float(np.log(cfg.pos_weight)) if logit_offset is None else float(logit_offset)
    torch.save({"width": cfg.width, "seed": cfg.seed, "steps": cfg.steps, "maps": cfg.maps, "map_seed": cfg.map_seed,
                "hard_fraction": cfg.hard_fraction, "flip": cfg.flip, "logit_offset": offset,
                "sampler": asdict(cfg.sampler),
                "state_dict": {k: v.detach().clone() for k, v in net.state_dict().items()}}, path)


CALIBRATED_KEYS = ("p_max", "best_agl_m", "agl_scale_m", "forest_factor", "settlement_factor", "decoy_confusion",
                   "clutter_per_frame", "fog_extinction")
"""The ``[sensor]`` keys :func:`calibrate_analytic` fits (its result holds each)."""

_CALIBRATION_AGL_EDGES_M = np.arange(30.0, 151.0, 10.0)


@dataclass(frozen=True)
class _Measured:
    """What :func:`calibrate_analytic` counts of a detector's behaviour, before fitting."""

    intruder_agl: np.ndarray  # (T,) true intruders in the clear-weather altitude bins
    intruder_hit: np.ndarray  # (T,)
    intruder_cover: np.ndarray  # (T,)
    decoy_agl: np.ndarray  # (D,) decoys in view in those bins
    decoy_alarms: int  # false alarms on them
    empty_agl: np.ndarray  # (E,) frames with neither intruders nor decoys in view
    empty_alarms: int  # detections on those frames
    fog_agl: np.ndarray  # (F,) intruders on unoccluded ground at 1.2 and 0.6 km visibility
    fog_visibility_m: np.ndarray  # (F,)
    fog_hits: int
    frames: int


def _clear_sampler(agl_m: tuple[float, float], **kw) -> FrameSampler:
    return FrameSampler(agl_m=agl_m, visibility_m=(1e9,), rain_mm_per_h=(0.0,), jam_fraction=0.0, **kw)


def _measure(camera: Camera, border_map: BorderMap, detector, rng: np.random.Generator,
             frames_per_bin: int, threshold: float) -> _Measured:
    edges = _CALIBRATION_AGL_EDGES_M
    parts = [sample_frames(camera, border_map, frames_per_bin, rng, _clear_sampler((lo, hi)))
             for lo, hi in zip(edges[:-1], edges[1:], strict=True)]
    agl_i, hit_i, cov_i, agl_d, dec_fa = [], [], [], [], 0
    for data in parts:
        m = match_frames(data, detector.detect(data.frames, threshold))
        agl_i.append(data.frames.poses[data.intruder_frame, 2])
        hit_i.append(m.hit)
        cov_i.append(data.intruder_cover)
        agl_d.append(data.frames.poses[data.decoy_frame, 2])
        dec_fa += int(m.decoy_alarm.sum())
    empty_spec = _clear_sampler((30.0, 150.0), intruders_per_frame=0.0, decoys_per_frame=0.0)
    empty = sample_frames(camera, border_map, 8 * frames_per_bin, rng, empty_spec)
    empty_fa = len(detector.detect(empty.frames, threshold).frame)
    fog_spec = FrameSampler(agl_m=(30.0, 150.0), visibility_m=(1200.0, 600.0), rain_mm_per_h=(0.0,), jam_fraction=0.0)
    fog = sample_frames(camera, border_map, 4 * frames_per_bin, rng, fog_spec)
    fog_hit = match_frames(fog, detector.detect(fog.frames, threshold)).hit
    fog_sel = np.isin(fog.intruder_cover, (OPEN, ROAD))
    n_frames = sum(len(p.frames.images) for p in parts) + len(empty.frames.images) + len(fog.frames.images)
    return _Measured(
        np.concatenate(agl_i), np.concatenate(hit_i), np.concatenate(cov_i), np.concatenate(agl_d), dec_fa,
        empty.frames.poses[:, 2], empty_fa, fog.frames.poses[fog.intruder_frame, 2][fog_sel],
        fog.visibility_m[fog.intruder_frame][fog_sel], int(fog_hit[fog_sel].sum()), int(n_frames))


def _fog_extinction(clear_pred: np.ndarray, agl_over_vis: np.ndarray, hits: int) -> float:
    """k with sum(clear_pred * exp(-k agl / vis)) = hits, clipped to [0, 20]."""
    from scipy.optimize import brentq

    def gap(k):
        return (clear_pred * np.exp(-k * agl_over_vis)).sum() - hits

    if gap(0.0) > 0 > gap(20.0):
        return float(brentq(gap, 0.0, 20.0))
    return 0.0 if gap(0.0) <= 0 else 20.0


def calibrate_analytic(camera: Camera, border_map: BorderMap, detector, rng: np.random.Generator,
                       frames_per_bin: int = 150, threshold: float = 0.5) -> dict:
    """Fit the analytic sensor's parameters to ``detector``'s measured per-frame behaviour.

    Clear-weather frames in 10 m altitude bins from 30 to 150 m. Per-frame recall of
    intruders on unoccluded ground (open, road) gives p_max, best_agl_m and agl_scale_m
    (least squares of p_max * a(agl), a = :func:`twin.sensing.altitude_curve`); forest and
    settlement factors are hits over the fitted prediction for intruders on that cover;
    decoy_confusion is decoy false alarms over the fitted P(detect) * (1.5 - a(agl)) summed
    over decoys in view; clutter_per_frame is false alarms on frames with neither intruders
    nor decoys in view over the summed (1 - a(agl)) of those frames; fog_extinction k solves,
    for intruders on unoccluded ground in frames at 1.2 and 0.6 km visibility, sum of
    p_max a(agl) exp(-k agl / vis) = hits."""
    from scipy.optimize import curve_fit

    ms = _measure(camera, border_map, detector, rng, frames_per_bin, threshold)
    edges = _CALIBRATION_AGL_EDGES_M
    clear = np.isin(ms.intruder_cover, (OPEN, ROAD))
    mids = (edges[:-1] + edges[1:]) / 2
    b = np.digitize(ms.intruder_agl, edges[1:-1])
    rec = np.array([ms.intruder_hit[clear & (b == k)].mean() for k in range(len(mids))])

    def model(agl, p_max, best, scale):
        return p_max * altitude_curve(agl, best, scale)

    (p_max, best, scale), _ = curve_fit(model, mids, rec, p0=(rec.max(), 40.0, 60.0),
                                        bounds=([0.0, 1.0, 1.0], [1.0, 150.0, 500.0]))

    def factor(cover):
        sel = ms.intruder_cover == cover
        pred = model(ms.intruder_agl[sel], p_max, best, scale).sum()
        return float(np.clip(ms.intruder_hit[sel].sum() / pred, 0.0, 1.0)) if pred > 0 else 1.0

    decoy_pred = (model(ms.decoy_agl, p_max, best, scale) * (1.5 - altitude_curve(ms.decoy_agl, best, scale))).sum()
    clutter_pred = (1.0 - altitude_curve(ms.empty_agl, best, scale)).sum()
    fog_clear = model(ms.fog_agl, p_max, best, scale)
    return {
        "p_max": float(p_max), "best_agl_m": float(best), "agl_scale_m": float(scale),
        "forest_factor": factor(FOREST), "settlement_factor": factor(SETTLEMENT),
        "decoy_confusion": float(np.clip(ms.decoy_alarms / decoy_pred, 0.0, 1.0)) if decoy_pred > 0 else 0.0,
        "clutter_per_frame": float(ms.empty_alarms / clutter_pred) if clutter_pred > 0 else 0.0,
        "fog_extinction": _fog_extinction(fog_clear, ms.fog_agl / ms.fog_visibility_m, ms.fog_hits),
        "measured_recall_by_altitude": {f"{m:.0f}": float(r) for m, r in zip(mids, rec, strict=True)},
        "frames": ms.frames,
    }
