"""Intrusion detectors for camera frames, and alert confirmation: what the env runs every step.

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
  a calibrated probability again. It is trained
  (:func:`twin.detector_training.train_cnn`, ``bordertwin detector train``) on
  frames the twin renders with exact labels. Weights ship in
  ``twin/weights/detector_cnn.pt`` and load with ``torch.load(..., weights_only=True)``
  (:func:`load_weights`): the file must match its sha256 in the folder's ``SHA256SUMS``
  (required for the shipped folder; ``record_digest`` writes it), hold the CNN's tensors
  in the shapes of the width it declares, all finite, or it is a :class:`DetectorWeightsError`.

Labelled frames, scoring, training and calibration: :mod:`twin.detector_training`.

:class:`AlertConfirmer`: a detection becomes an alert when at least ``k``
detections (itself included) fell within ``radius_m`` of it in the last
``window_s`` seconds.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import cv2
import numpy as np
from scipy import ndimage

from twin.camera import Camera, Frames
from twin.config import ScenarioError
from twin.digests import compare_tensors, digest_problem, read_torch

CELL_PX = 4
SNR_CLIP = 30.0
DEFAULT_WEIGHTS = "detector_cnn.pt"
WEIGHTS_KEYS = ("width", "state_dict", "logit_offset")
MAX_WIDTH = 1024
NET_CHUNK = 8
"""Frames per forward pass of the CNN. The kernels oneDNN picks depend on the batch size, and so
does a frame's output in its last bits; a fixed size makes each frame's output its own, whatever
else is detected with it (the worlds of a batch share one call and stay bit-identical to single
worlds). Calls are padded to whole chunks."""


class DetectorWeightsError(ScenarioError):
    """A detector weights file (``sensor.weights``) that is missing, unreadable, damaged or of another kind."""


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


def load_weights(path: str | Path):
    """(net, logit_offset) from a weights file written by ``bordertwin detector train``; anything else, a damaged
    file, or one that does not match the shipped digest raises :class:`DetectorWeightsError` naming the file."""
    path = Path(path)
    if not path.is_file():
        raise DetectorWeightsError(f"{path}: no detector weights (train with `bordertwin detector train`)")
    problem = digest_problem(path, required=path.parent.resolve() == default_weights_path().parent.resolve())
    if problem:
        raise DetectorWeightsError(problem)
    blob = read_torch(path, DetectorWeightsError, "loadable detector weights")
    _check_blob(path, blob)
    net = build_net(int(blob["width"]))
    _check_tensors(path, blob["state_dict"], net.state_dict(), int(blob["width"]))
    net.load_state_dict(blob["state_dict"])
    return net, float(blob["logit_offset"])


def _check_blob(path: Path, blob) -> None:
    if isinstance(blob, dict) and str(blob.get("format", "")).startswith("bordertwin-marl"):
        raise DetectorWeightsError(f"{path}: a MARL policy or training checkpoint ({blob['format']}), not detector "
                                   f"weights (a dict of {', '.join(WEIGHTS_KEYS)})")
    if not isinstance(blob, dict) or any(k not in blob for k in WEIGHTS_KEYS):
        found = ", ".join(map(str, blob)) if isinstance(blob, dict) else type(blob).__name__
        raise DetectorWeightsError(f"{path}: not detector weights (expected a dict of {', '.join(WEIGHTS_KEYS)}; "
                                   f"found {found or 'an empty dict'})")
    width = blob["width"]
    if isinstance(width, bool) or not isinstance(width, int) or not 1 <= width <= MAX_WIDTH:
        raise DetectorWeightsError(f"{path}: width must be an integer in [1, {MAX_WIDTH}], not {width!r}")
    off = blob["logit_offset"]
    if isinstance(off, bool) or not isinstance(off, int | float) or not math.isfinite(off):
        raise DetectorWeightsError(f"{path}: logit_offset must be a finite number, not {off!r}")
    if not isinstance(blob["state_dict"], dict):
        raise DetectorWeightsError(f"{path}: state_dict is a {type(blob['state_dict']).__name__}, not a dict")


def _check_tensors(path: Path, found: dict, expected: dict, width: int) -> None:
    """``found`` has exactly the tensors of the width-``width`` CNN, each of the expected shape and finite."""
    import torch

    diff = compare_tensors(found, expected)
    if diff is not None and diff.shape is None:
        raise DetectorWeightsError(f"{path}: not the detector CNN's tensors ({diff.names()})")
    if diff is not None:
        k, got, want = diff.shape
        raise DetectorWeightsError(f"{path}: tensor {k} is {got}, the width-{width} detector CNN it declares "
                                   f"expects {want}")
    for k, got in found.items():
        if not torch.isfinite(got).all():
            raise DetectorWeightsError(f"{path}: tensor {k} holds NaN or infinite values")


class CNNDetector:
    """Small fully convolutional net trained on the twin's own frames."""

    name = "cnn"

    def __init__(self, camera: Camera, weights: str | Path = "", net=None, logit_offset: float = 0.0):
        import torch

        self.camera = camera
        if net is None:
            net, logit_offset = load_weights(Path(weights) if weights else default_weights_path())
        self.net = net.eval().to(memory_format=torch.channels_last)
        self.logit_offset = logit_offset

    def probabilities(self, frames: Frames) -> tuple[np.ndarray, np.ndarray]:
        """Per-cell intruder probability (B, H/4, W/4), and the SNR map."""
        import torch

        x, snr = net_input(frames)
        n = len(x)
        if n % NET_CHUNK:  # pad to whole chunks (zero frames, dropped below)
            x = torch.cat([x, x.new_zeros((NET_CHUNK - n % NET_CHUNK, *x.shape[1:]))])
        with torch.inference_mode():
            logit = torch.cat([self.net(x[i : i + NET_CHUNK])[:, 0] for i in range(0, len(x), NET_CHUNK)])
        logit = logit[:n].numpy()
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
