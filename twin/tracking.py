"""Multi-target tracking: an alert is a confirmed track.

A *track* is the swarm's estimate of one ground object that its sensors have reported:
a constant-velocity Kalman filter (``filterpy``) on the ground plane with state
``x = [x_m, y_m, vx_mps, vy_mps]`` and covariance ``P`` (m^2, m^2/s, m^2/s^2), an id
(unique and increasing within an episode), its life times (``first_t_s``,
``confirm_t_s``, ``last_hit_t_s``), a look history and the drones that know it. One
:class:`TrackBank` holds every track of a world; each drone works on the tracks it
*knows* (``known``, (n_drones, n_tracks) bool: its local picture), which the world
shares over radio links with ``comms.merge(known, nbr, op=np.logical_or)`` and then
calls :meth:`TrackBank.fuse_duplicates`. A track's estimate itself is the bank's, one
for all drones that know it.

Motion model. Between steps every track is predicted with ``F = [[I, dt I], [0, I]]``
and the continuous white-noise acceleration covariance ``Q`` of spectral density
``q = tracking.accel_psd_m2ps3`` (``filterpy.common.Q_continuous_white_noise``:
position variance grows as ``q dt^3 / 3``). The continuous form gives the same
covariance whether a gap between looks is predicted in one jump or in many steps, which
matters here: a target is seen for a few seconds per visit, then not for minutes. A
rejected track (below) is static: ``F = I``, ``Q = 0``, velocity held at 0.

Detections. Each detection is a ground point with a 2x2 covariance ``R``:

* camera (:func:`detection_covariance`): ``(gsd pixel_std_px)^2 + (agl tan(attitude_std))^2
  + gnss_std_m^2`` on each axis, with ``gsd = 2 half_width(agl) / resolution_px`` (the
  footprint's half-width from :mod:`twin.footprint`): the detector's localisation in
  pixels, the camera's pointing error projected from the drone's height (nadir; off nadir
  it grows by up to 2x at the footprint's corner, neglected) and the drone's own position
  error. 1.68 m at the 80 m start height with the defaults; the twin's camera has only the
  first term (0.29 m measured for the shipped CNN at 80 m).
* analytic sensor (:func:`analytic_covariance`): the twin's own draw,
  ``position_noise_m * max(agl, 10 m) / 100 m`` on each axis (6.4 m at 80 m).
* radio emitters: :func:`isotropic_covariance` of their spread; they are not *visual*.

Association (:meth:`TrackBank.step`): each drone's detections against the tracks it
knows. The cost of detection z on track k is the negative log-likelihood
``d^2 + ln det(2 pi S)``, ``S = H P H^T + R``, ``d^2`` the squared Mahalanobis distance of
the innovation; pairs with ``d^2 > gate_chi2`` are not allowed. A detection may instead
start a new track at cost ``-2 ln beta``, beta = ``new_track_density_per_km2`` per m^2,
so a track whose prediction has grown too diffuse (sigma beyond about 400 m with the
default) no longer takes detections. An alerted (confirmed or lost) track takes none either once its
prediction is wider than ``max_alerted_std_m`` (50 m, standard deviation on its largest axis): unseen,
a track's prediction grows by its velocity error times the time since its last hit (250 m after two
minutes at 2 m/s), so it no longer says where its object is, and the detection it would take is
often another intruder, one that crossed at the same hot-spot later; folded into the old track, that
intruder would never raise an alert of its own. The detection starts a new tentative track instead,
which confirms (and alerts) like any other. Per drone, one ``scipy.optimize.linear_sum_assignment``
over [tracks | one new-track column per detection] picks the global nearest neighbour
assignment. All detections of a step are gated against the prediction; each assigned
one then updates its track (the Joseph-form update of ``filterpy.kalman.update``,
batched over tracks), a track hit by several drones once per drone in drone order
(sequential updates: exact for independent errors). Unassigned detections start
tentative tracks known only to their drone (position ``z``, covariance ``R``, velocity
0 +- ``init_speed_std_mps``).

Looks. A look is a scanning drone's square footprint (centre, half-width). A track the
drone knows whose predicted position lies inside, or that one of its detections
updated, gets one look from that drone: a *hit* if the drone's detection updated it,
else a *miss* (lost tracks count no misses). The history keeps the last ``confirm_n``
looks, in drone order within a step, and starts again after ``confirm_gap_s`` without a
look: a track found again after a gap earns its hits anew, so one stray detection in its
grown gate cannot confirm it on the strength of old hits.

States (``TRACK_STATES`` of :mod:`twin.records`, codes ``TENTATIVE`` .. ``REJECTED``). The
transitions, all reported by :class:`TrackEvents`:

* tentative -> confirmed (``confirmed``): at least ``confirm_m`` hits among the last
  ``confirm_n`` looks (no gap), at least one visual hit (a radio emitter's alerts alone never
  confirm a track) and, with ``reject_static``, evidence of motion (below);
* tentative -> rejected (``rejected``, ``reject_static`` only): no evidence of motion,
  hits spanning at least ``static_window_s``, and enough of them to rule motion out: the
  speed's confidence region, ``|v_hat| + sqrt(motion_gate_chi2 lambda_max(P_v)) <=
  min_speed_mps``. A rejected track is a decoy. It is never confirmed; it switches to the
  static model at its fitted position and stays in the bank, so the decoy's re-detections
  update it instead of starting new tracks (its gate stays tight: it takes no
  passer-by's detections, and an object that walks away from it leaves the gate and
  starts a new track);
* confirmed -> lost (``lost``): ``lost_misses`` consecutive misses or no hit for
  ``lost_after_s``; lost -> confirmed (``reacquired``, same id: the same alert) when a
  detection joins it within ``retain_s`` (while it is narrower than ``max_alerted_std_m``);
* dropped (``dropped``, gone from the bank): a tentative track that meets the rule for
  lost (it never was an alert), or of fewer than ``confirm_m`` hits and none for
  ``tentative_coast_s`` (clutter: left coasting, its growing gate would gather unrelated
  detections; a frozen evasive intruder or a decoy seen a few times lasts ``lost_after_s``,
  long enough for the next visit), a rejected one with ``lost_misses`` consecutive misses
  (the object has gone), a lost or rejected one ``retain_s`` after its last hit or its
  loss; merged into an older track by :meth:`TrackBank.fuse_duplicates` (``merged``).

Motion evidence. Besides the filter, each track keeps the information sums of a
weighted least-squares fit of its hits, ``A = sum H_k^T R_k^-1 H_k`` and ``b = sum H_k^T
R_k^-1 (z_k - z_ref)`` with ``H_k = [I, (t_k - t_ref) I]``: the constant-velocity fit is
``A^-1 b`` and the static fit (position only) ``A_pp^-1 b_p`` (:meth:`TrackBank.motion`).
The likelihood-ratio statistic of motion, ``LR = b^T A^-1 b - b_p^T A_pp^-1 b_p`` (the drop
in the weighted residual sum of squares when a velocity is allowed), is chi-square with 2
degrees of freedom for a static object with the stated noise: ``LR >= motion_gate_chi2``
is motion beyond what noise explains, whatever the size of the noise. The test that
counts (:meth:`TrackBank.robust_motion`, on a tentative track's hits) takes the smallest LR
over the fits that leave one hit out: motion no single hit explains. Without it a clutter
detection that falls in a young decoy track's wide gate (its speed is still unknown),
or a jump to a neighbouring decoy, reads as motion (in the twin's adversarial scenario,
seed 0: 6 false confirmations in 10 min without it, 0 with it). It uses all hits of the track, so an evasive
intruder that freezes while a drone is near (twin/intruders.py) and is found elsewhere on
the next visit shows motion then (two hits there suffice), provided the track took the
new detection: its prediction grows while it is not seen. The flag is latched.

Trade-off (tests/test_tracking.py's set-up: 1 Hz looks, a hit each look, 80 m AGL, 20
runs): a walker at speed v needs ``LR ~ v^2 T^3 / (12 sigma^2) >= motion_gate_chi2`` plus
one hit, i.e. 8.6 looks (5-10) at 1.4 m/s with the camera's 1.68 m noise and 19 (15-23)
with the analytic sensor's 6.4 m (1.0 m/s: 11 and 24; 2.0 m/s: 7 and 16; a vehicle at 10
m/s: 4 and 6), against the 8-11 s that a drone crossing the 112 m footprint at 10-15 m/s
sees it, and 3 looks without the motion test. A walker seen on one pass may be confirmed
only on a later visit, or if a drone stays over it. A target frozen during every visit
confirms on the third look of the first visit that finds it displaced. A static object is
rejected after ``static_window_s`` of hits with the camera's noise and after 21-28 s with
the analytic sensor's (30-95 s when it is detected in 30 % of looks). False alarms: of 400
static decoys with the analytic noise, each watched for 60 s, none passed the motion test
(a gate of 13.82, P = 0.001, without leaving a hit out: 5 of 400 over 80 s).
``reject_static = false`` confirms on hits alone, and decoys then confirm too.

In the twin (tracker fed from the world outside it: analytic sensor, 20 drones flying
the ``idleness`` patrol, 600 s, seeds 0 and 1) the old merged alerts raised 158-239 false
alarms; the tracker confirmed 0-1 false tracks on ``normal`` and 2-3 on ``adversarial``,
but only 2 of the 6-7 intruders that were detected at all (1-2 of 4-7 on adversarial): at
6.4 m noise a pass is too short to show a walker's motion. With the analytic noise at
the camera's level (``sensor.position_noise_m = 2.1``: 1.7 m at 80 m) it confirmed 4-5 of
6-7 on ``normal`` (0 false) and 2-4 of 4-7 on ``adversarial`` (0-2 false); without
``reject_static`` 6-7 of 7 with up to 29 false on ``adversarial``.

Detection errors are taken as independent, as the twin draws them; real attitude and GNSS
errors are correlated over a visit, which would make the test see motion between visits
that is only a bias change (raise ``gnss_std_m`` to cover it).

Fusion (:meth:`TrackBank.fuse_duplicates`): two tracks a common drone knows (tentative or
confirmed, or two rejected ones: a rejected track never absorbs a tentative one, which may
be the decoy-like object walking away from it), that no drone's frame ever showed apart
(two detections of one frame that updated or started them are two objects), whose states
lie within ``fuse_gate_chi2`` of each other (``dx^T (P_a + P_b)^-1 dx``, 4 dof) and whose
positions are likelier the same than a new object (the density rule of association, on
``P_a + P_b``: a diffuse old track absorbs no fresh one) become one
with the older id: the union of knowledge, looks and hits, the visual and motion flags
and the least-squares sums, the state by covariance intersection
(``P^-1 = w P_a^-1 + (1 - w) P_b^-1``, w minimising det P). Covariance intersection because
the two estimates' errors are correlated by an unknown amount (one target's manoeuvres
drive both; a drone's own position error can be in both), and information fusion,
which assumes them independent, would be overconfident.

The tracker draws no random numbers: the same inputs give the same tracks.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
from filterpy.common import Q_continuous_white_noise
from scipy.optimize import linear_sum_assignment, minimize_scalar

from twin.config import SensorConfig, TrackingConfig
from twin.footprint import half_width_m
from twin.records import TRACK_STATES  # the state names the step records carry: one copy

TENTATIVE, CONFIRMED, LOST, REJECTED = (TRACK_STATES.index(n) for n in ("tentative", "confirmed", "lost", "rejected"))
H_POS = np.array([[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0]])
EYE4 = np.eye(4)
STATIC_SPEED_VAR = 1e-6  # m^2/s^2: a rejected track's velocity variance (0 would make P singular)
FORBIDDEN = 1e12  # assignment cost of a pair beyond the gate (never cheaper than a new track)

_COLUMNS = {  # per-track arrays: name -> (shape of one track's entry, dtype)
    "ids": ((), np.int64),
    "x": ((4,), np.float64),
    "P": ((4, 4), np.float64),
    "state": ((), np.int8),
    "first_t_s": ((), np.float64),
    "confirm_t_s": ((), np.float64),
    "last_hit_t_s": ((), np.float64),
    "end_t_s": ((), np.float64),
    "hist": ((), np.int64),
    "look_t_s": ((), np.float64),
    "n_looks": ((), np.int64),
    "n_hits": ((), np.int64),
    "miss_run": ((), np.int64),
    "visual": ((), bool),
    "moving": ((), bool),
    "t_ref_s": ((), np.float64),
    "z_ref": ((2,), np.float64),
    "info_a": ((4, 4), np.float64),
    "info_b": ((4,), np.float64),
}


def analytic_position_std_m(cfg: SensorConfig, agl_m) -> np.ndarray:
    """Std (m, each axis) of the analytic sensor's alert positions: ``position_noise_m`` per 100 m
    of height above ground, never less than at 10 m."""
    return cfg.position_noise_m * np.maximum(np.asarray(agl_m, dtype=np.float64), 10.0) / 100.0


def isotropic_covariance(std_m) -> np.ndarray:
    """(K, 2, 2) covariances ``std^2 I`` for stds (K,) (or one std)."""
    s = np.atleast_1d(np.asarray(std_m, dtype=np.float64))
    return s[:, None, None] ** 2 * np.eye(2)


def analytic_covariance(cfg: SensorConfig, agl_m) -> np.ndarray:
    """(K, 2, 2) covariance of analytic-sensor alerts raised from heights ``agl_m`` (K,)."""
    return isotropic_covariance(analytic_position_std_m(cfg, agl_m))


def detection_covariance(sensor: SensorConfig, tracking: TrackingConfig, agl_m) -> np.ndarray:
    """(K, 2, 2) covariance of camera detections from heights ``agl_m`` (K,): pixel quantisation at the
    ground sample distance, the pointing error projected from the drone's height and its position error."""
    agl = np.maximum(np.atleast_1d(np.asarray(agl_m, dtype=np.float64)), 0.0)
    gsd = 2.0 * half_width_m(agl, sensor.fov_deg) / sensor.resolution_px
    pointing = agl * np.tan(np.deg2rad(tracking.attitude_std_deg))
    return isotropic_covariance(np.sqrt((gsd * tracking.pixel_std_px) ** 2 + pointing**2 + tracking.gnss_std_m**2))


@functools.lru_cache(maxsize=64)
def cv_model(dt_s: float, q: float) -> tuple[np.ndarray, np.ndarray]:
    """(F, Q) of the constant-velocity model over ``dt_s`` with white-noise acceleration density ``q``
    (read-only; cached, as steps mostly share one dt)."""
    f = np.eye(4)
    f[0, 2] = f[1, 3] = dt_s
    qm = Q_continuous_white_noise(dim=2, dt=dt_s, spectral_density=q, block_size=2, order_by_dim=False)
    f.flags.writeable = qm.flags.writeable = False
    return f, qm


@functools.lru_cache(maxsize=8)
def _new_track_cost(density_per_km2: float) -> float:
    return -2.0 * np.log(density_per_km2 * 1e-6)


@dataclass(frozen=True)
class TrackEvents:
    """What one :meth:`TrackBank.step` (or :meth:`TrackBank.fuse_duplicates`) changed, as track ids. An empty
    field may be a shared read-only array."""

    created: np.ndarray  # (C,) new tentative tracks
    confirmed: np.ndarray  # tentative -> confirmed (a new alert)
    lost: np.ndarray  # confirmed -> lost
    reacquired: np.ndarray  # lost -> confirmed (the same alert again)
    rejected: np.ndarray  # tentative -> rejected (a decoy)
    dropped: np.ndarray  # removed from the bank (merged ones are in ``merged`` only)
    merged: np.ndarray  # (K, 2) [removed id, id it was fused into]
    det_track: np.ndarray  # (D,) id of the track each detection updated or started


def _read_only(a: np.ndarray) -> np.ndarray:
    a.flags.writeable = False
    return a


_NO_IDS = _read_only(np.zeros(0, dtype=np.int64))
_NO_MERGES = _read_only(np.zeros((0, 2), dtype=np.int64))
_NO_EVENTS = TrackEvents(*[_NO_IDS] * 6, merged=_NO_MERGES, det_track=_NO_IDS)


class _Events:
    def __init__(self, n_det: int = 0):
        self.lists = {k: [] for k in ("created", "confirmed", "lost", "reacquired", "rejected", "dropped")}
        self.merged: list[tuple[int, int]] = []
        self.det_track = np.full(n_det, -1, dtype=np.int64) if n_det else _NO_IDS

    def add(self, kind: str, ids: np.ndarray) -> None:
        self.lists[kind] += ids.tolist()

    def result(self) -> TrackEvents:
        if not (self.merged or len(self.det_track) or any(self.lists.values())):
            return _NO_EVENTS
        merged = np.array(self.merged, dtype=np.int64) if self.merged else _NO_MERGES
        return TrackEvents(**{k: np.array(v, dtype=np.int64) if v else _NO_IDS for k, v in self.lists.items()},
                           merged=merged, det_track=self.det_track)


@dataclass(frozen=True)
class TrackSnapshot:
    """The live (tentative and confirmed) tracks, for the step record."""

    ids: np.ndarray  # (T,) int64
    xy: np.ndarray  # (T, 2) m
    cov: np.ndarray  # (T, 2, 2) m^2
    vel: np.ndarray  # (T, 2) m/s
    state: np.ndarray  # (T,) int8, a code of TRACK_STATES
    first_t_s: np.ndarray  # (T,)
    confirm_t_s: np.ndarray  # (T,) NaN while tentative
    known: np.ndarray  # (n_drones, T) bool


@dataclass(frozen=True)
class _Detections:
    xy: np.ndarray
    cov: np.ndarray
    drone: np.ndarray
    visual: np.ndarray
    info: np.ndarray  # (D, 2, 2) inverse covariances

    @staticmethod
    def check(n_drones: int, xy, cov, drone, visual) -> _Detections:
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        d = len(xy)
        cov = np.asarray(cov, dtype=np.float64).reshape(d, 2, 2)
        drone = np.asarray(drone).reshape(-1)
        visual = np.asarray(visual, dtype=bool).reshape(-1)
        if len(drone) != d or len(visual) != d:
            raise ValueError(f"detections: {d} positions but {len(drone)} drones and {len(visual)} visual flags")
        if d == 0:
            return _NO_DETECTIONS
        if not np.issubdtype(drone.dtype, np.integer):
            raise ValueError("detections: drone indices must be integers")
        drone = drone.astype(np.int64)
        if drone.min() < 0 or drone.max() >= n_drones:
            raise ValueError(f"detections: drone index outside [0, {n_drones})")
        if not (np.isfinite(xy).all() and np.isfinite(cov).all()):
            raise ValueError("detections: positions and covariances must be finite")
        skew = np.abs(cov[:, 0, 1] - cov[:, 1, 0]) > 1e-9 * (np.abs(cov[:, 0, 0]) + np.abs(cov[:, 1, 1]))
        cov = 0.5 * (cov + cov.transpose(0, 2, 1))
        det2 = cov[:, 0, 0] * cov[:, 1, 1] - cov[:, 0, 1] ** 2
        if skew.any() or (cov[:, 0, 0] <= 0).any() or (det2 <= 0).any():
            raise ValueError("detections: covariances must be symmetric positive definite")
        return _Detections(xy, cov, drone, visual, np.linalg.inv(cov))


_NO_DETECTIONS = _Detections(*(_read_only(np.zeros((0, *shape), dtype=dtype)) for shape, dtype in
                               (((2,), np.float64), ((2, 2), np.float64), ((), np.int64), ((), bool),
                                ((2, 2), np.float64))))


def _check_looks(n_drones: int, drone, xy, half_m) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    drone = np.asarray(drone, dtype=np.int64).reshape(-1)
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    half = np.asarray(half_m, dtype=np.float64).reshape(-1)
    if not len(drone) == len(xy) == len(half):
        raise ValueError(f"looks: {len(drone)} drones, {len(xy)} centres and {len(half)} half-widths")
    if len(drone) and (drone.min() < 0 or drone.max() >= n_drones):
        raise ValueError(f"looks: drone index outside [0, {n_drones})")
    if not (np.isfinite(xy).all() and np.isfinite(half).all()):
        raise ValueError("looks: centres and half-widths must be finite")
    return drone, xy, half


def _shift_info(a: np.ndarray, b: np.ndarray, dz: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares sums re-expressed for a reference ``dz`` metres and ``dt`` seconds earlier
    (``z - z_ref' = (z - z_ref) + dz``, ``t - t_ref' = (t - t_ref) + dt``)."""
    m = np.eye(4)
    m[0, 2] = m[1, 3] = dt
    u = np.concatenate([dz, np.zeros(2)])
    return m.T @ a @ m, m.T @ (b + a @ u)


def _covariance_intersection(xa, pa, xb, pb) -> tuple[np.ndarray, np.ndarray]:
    """Fused (x, P) of two estimates with unknown cross-correlation, w minimising det P."""
    ia, ib = np.linalg.inv(pa), np.linalg.inv(pb)

    def logdet_p(w: float) -> float:
        return -np.linalg.slogdet(w * ia + (1.0 - w) * ib)[1]

    w = float(minimize_scalar(logdet_p, bounds=(0.0, 1.0), method="bounded", options={"xatol": 1e-6}).x)
    p = np.linalg.inv(w * ia + (1.0 - w) * ib)
    return p @ (w * ia @ xa + (1.0 - w) * ib @ xb), 0.5 * (p + p.T)


class TrackBank:
    """Every track of one world (see the module docstring). Per-track arrays, in the bank's order (creation
    order; ids increase along it): ``ids``, ``x`` (T, 4), ``P`` (T, 4, 4), ``state`` (int8 codes of
    ``TRACK_STATES``), ``first_t_s``, ``confirm_t_s`` and ``end_t_s`` (NaN until confirmed, lost or rejected),
    ``last_hit_t_s``, ``hist`` (the last ``confirm_n`` looks as bits, newest lowest, 1 a hit), ``n_looks``,
    ``n_hits``, ``miss_run`` (consecutive misses), ``visual``, ``moving`` (motion evidence seen), and the
    least-squares sums ``info_a``, ``info_b`` about ``t_ref_s``, ``z_ref``; ``known`` is (n_drones, T). All
    tracks are predicted to ``t_s``, the time of the last step. An empty bank has ``len`` 0 (and is falsy)."""

    def __init__(self, cfg: TrackingConfig, n_drones: int = 0):
        self.cfg = cfg
        self.reset(n_drones)

    def reset(self, n_drones: int) -> None:
        """An empty bank for a new episode of ``n_drones`` drones (ids start again at 0)."""
        self.n_drones = int(n_drones)
        self.t_s = -np.inf
        self._next_id = 0
        for name, (shape, dtype) in _COLUMNS.items():
            setattr(self, name, np.zeros((0, *shape), dtype=dtype))
        self._known = np.zeros((self.n_drones, 0), dtype=bool)
        self._apart: set[tuple[int, int]] = set()  # id pairs one frame showed apart: never fused
        self._hits: dict[int, list[tuple[float, np.ndarray, np.ndarray]]] = {}  # tentative tracks': (t, z, R^-1)
        self._dirty: set[int] = set()  # ids whose hits changed since the last motion test

    def __len__(self) -> int:
        return len(self.ids)

    @property
    def known(self) -> np.ndarray:
        """(n_drones, n_tracks) bool: which drones know each track. Assign the merged matrix back."""
        return self._known

    @known.setter
    def known(self, value: np.ndarray) -> None:
        value = np.asarray(value, dtype=bool)
        if value.shape != self._known.shape:
            raise ValueError(f"known: expected shape {self._known.shape}, got {value.shape}")
        self._known = value.copy()

    def _append(self, cols: dict[str, np.ndarray], known_cols: np.ndarray) -> None:
        """Add tracks: one entry per new track in every column, and their columns of ``known``."""
        for name in _COLUMNS:
            setattr(self, name, np.concatenate([getattr(self, name), cols[name]]))
        self._known = np.concatenate([self._known, known_cols], axis=1)

    def _keep(self, keep: np.ndarray) -> None:
        keep = np.flatnonzero(keep)  # take by index: cheaper than a mask per column
        for name in _COLUMNS:
            setattr(self, name, getattr(self, name).take(keep, axis=0))
        self._known = self._known.take(keep, axis=1)
        ids = set(self.ids.tolist())
        self._apart = {pair for pair in self._apart if pair[0] in ids and pair[1] in ids}
        self._hits = {i: h for i, h in self._hits.items() if i in ids}

    @property
    def live(self) -> np.ndarray:
        """(T,) bool: the tentative and confirmed tracks."""
        return (self.state == TENTATIVE) | (self.state == CONFIRMED)

    def snapshot(self) -> TrackSnapshot:
        """The live tracks' arrays (copies: boolean indexing copies)."""
        live = self.live
        ids, xy, cov, state = self._estimates(live)
        return TrackSnapshot(ids, xy, cov, self.x[live, 2:], state, self.first_t_s[live], self.confirm_t_s[live],
                             self._known[:, live])

    def live_estimates(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(ids, xy, cov, state) of the live tracks, as in :meth:`snapshot`: what a step record holds."""
        return self._estimates(self.live)

    def _estimates(self, live: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        return self.ids[live], self.x[live, :2], self.P[live, :2, :2], self.state[live]

    def step(self, t_s: float, det_xy, det_cov, det_drone, det_visual, look_drone, look_xy,
             look_half_m) -> TrackEvents:
        """Advance to ``t_s`` with this step's detections ((D, 2) ground points, (D, 2, 2) covariances, (D,)
        drone indices, (D,) visual flags: False for a radio emitter's alert) and looks ((L,) drone indices,
        (L, 2) footprint centres, (L,) half-widths)."""
        t_s = float(t_s)
        if not math.isfinite(t_s) or t_s < self.t_s:
            raise ValueError(f"step at t = {t_s} s after t = {self.t_s} s: time must not go back (reset first)")
        det = _Detections.check(self.n_drones, det_xy, det_cov, det_drone, det_visual)
        looks = _check_looks(self.n_drones, look_drone, look_xy, look_half_m)
        self._predict(t_s)
        ev = _Events(len(det.xy))
        n_old = len(self)
        if n_old == 0 and len(det.xy) == 0:  # nothing to track
            return ev.result()
        hits, births = self._associate(det, ev)
        self._record_looks(hits, n_old, *looks)
        self._birth(det, births, ev)
        self._mark_apart(det.drone, ev.det_track)
        self._advance(np.array(sorted({k for k, _ in hits}), dtype=np.int64), ev)
        if len(det.xy):  # without detections no track gains evidence: the last judgement stands
            self._judge(ev)
        return ev.result()

    def _mark_apart(self, drone: np.ndarray, det_track: np.ndarray) -> None:
        """Tracks that detections of one drone's frame updated or started are different objects."""
        if len(drone) < 2:
            return
        for i in np.unique(drone):
            ids = sorted(det_track[drone == i].tolist())
            self._apart.update((a, b) for n, a in enumerate(ids) for b in ids[n + 1 :])

    def _predict(self, t_s: float) -> None:
        dt = t_s - self.t_s
        self.t_s = t_s
        if dt <= 0 or len(self) == 0:
            return
        cv = self.state != REJECTED
        n_cv = np.count_nonzero(cv)
        if n_cv == 0:
            return
        f, q = cv_model(dt, self.cfg.accel_psd_m2ps3)
        if n_cv == len(cv):
            cv = slice(None)  # views, not copies
        self.x[cv] = self.x[cv] @ f.T
        p = f @ self.P[cv] @ f.T + q
        self.P[cv] = 0.5 * (p + p.transpose(0, 2, 1))

    def _costs(self, det: _Detections) -> np.ndarray:
        """(D, T) negative log-likelihoods of each detection on each track, FORBIDDEN where the detection's
        drone does not know the track or the pair is beyond the gate."""
        s = self.P[None, :, :2, :2] + det.cov[:, None]
        nu = det.xy[:, None, :] - self.x[None, :, :2]
        d2 = (nu * np.linalg.solve(s, nu[..., None])[..., 0]).sum(-1)
        ok = (d2 <= self.cfg.gate_chi2) & self._known[det.drone] & ~self._astray()[None, :]
        cost = np.full(d2.shape, FORBIDDEN)
        if ok.any():  # the determinants only where they count (batched slogdet works matrix by matrix)
            cost[ok] = d2[ok] + np.linalg.slogdet(2.0 * np.pi * s[ok])[1]
        return cost

    def _astray(self) -> np.ndarray:
        """(T,) alerted (confirmed or lost) tracks whose predicted position is less certain than
        ``max_alerted_std_m`` (standard deviation, largest axis): they take no detections and fuse with
        no track."""
        astray = (self.state == CONFIRMED) | (self.state == LOST)
        if astray.any():
            astray[astray] = np.linalg.eigvalsh(self.P[astray, :2, :2])[:, -1] > self.cfg.max_alerted_std_m**2
        return astray

    def _new_cost(self) -> float:
        """-2 ln(beta): the cost of a detection being a new object rather than a known track."""
        return _new_track_cost(self.cfg.new_track_density_per_km2)

    def _associate(self, det: _Detections, ev: _Events) -> tuple[set[tuple[int, int]], np.ndarray]:
        """Global nearest neighbour per drone over the tracks it knows, all gated against the prediction;
        updates the hit tracks and returns the (track, drone) hits and the detections that start new tracks."""
        pairs: list[tuple[int, int]] = []  # (track, detection), in drone order
        if len(det.xy) == 0:
            return set(), np.zeros(0, dtype=np.int64)
        cost = self._costs(det) if len(self) else np.zeros((len(det.xy), 0))
        reach = cost < FORBIDDEN
        new_cost = self._new_cost()
        joined = np.zeros(len(det.xy), dtype=bool)
        for i in np.unique(det.drone[reach.any(1)]).tolist():  # the drones with a track in reach
            rows = np.nonzero(det.drone == i)[0]
            cand = np.nonzero(reach[rows].any(0))[0]
            m = np.full((len(rows), len(cand) + len(rows)), FORBIDDEN)
            m[:, : len(cand)] = cost[np.ix_(rows, cand)]
            m[np.arange(len(rows)), len(cand) + np.arange(len(rows))] = new_cost
            r, c = linear_sum_assignment(m)
            took = c < len(cand)
            joined[rows[r[took]]] = True
            pairs += zip(cand[c[took]].tolist(), rows[r[took]].tolist(), strict=True)
        by_drone = np.argsort(det.drone, kind="stable")
        births = by_drone[~joined[by_drone]]  # in drone order, then detection order
        k, j = np.asarray(pairs, dtype=np.int64).reshape(-1, 2).T
        ev.det_track[j] = self.ids[k]
        hits = set(zip(k.tolist(), det.drone[j].tolist(), strict=True))
        while len(k):  # a track hit by several drones: one update each, in drone order
            first = np.unique(k, return_index=True)[1]
            self._hit(k[first], j[first], det)
            rest = np.ones(len(k), dtype=bool)
            rest[first] = False
            k, j = k[rest], j[rest]
        return hits, births

    def _hit(self, k: np.ndarray, j: np.ndarray, det: _Detections) -> None:
        """Detections j update tracks k (distinct): the filter (the Joseph-form update of
        :func:`filterpy.kalman.update`, batched), the least-squares sums, the last hit and the visual flag."""
        z, r, w = det.xy[j], det.cov[j], det.info[j]
        x, p = self.x[k], self.P[k]
        gain = p[:, :, :2] @ np.linalg.inv(p[:, :2, :2] + r)
        x = x + (gain @ (z - x[:, :2])[..., None])[..., 0]
        ikh = EYE4 - gain @ H_POS
        p = ikh @ p @ ikh.transpose(0, 2, 1) + gain @ r @ gain.transpose(0, 2, 1)
        self.x[k], self.P[k] = x, 0.5 * (p + p.transpose(0, 2, 1))
        tau = (self.t_s - self.t_ref_s[k])[:, None, None]
        dz = (w @ (z - self.z_ref[k])[..., None])[..., 0]
        a = np.empty((len(k), 4, 4))
        a[:, :2, :2], a[:, :2, 2:], a[:, 2:, :2], a[:, 2:, 2:] = w, tau * w, tau * w, tau**2 * w
        self.info_a[k] += a
        self.info_b[k] += np.concatenate([dz, tau[:, 0] * dz], axis=1)
        self.last_hit_t_s[k] = self.t_s
        self.n_hits[k] += 1
        self.visual[k] |= det.visual[j]
        for kk, jj in zip(k[self.state[k] == TENTATIVE].tolist(), j[self.state[k] == TENTATIVE].tolist(), strict=True):
            self._hits.setdefault(int(self.ids[kk]), []).append((self.t_s, det.xy[jj], det.info[jj]))
            self._dirty.add(int(self.ids[kk]))

    def _record_looks(self, hits: set[tuple[int, int]], n_old: int, drone: np.ndarray, xy: np.ndarray,
                      half: np.ndarray) -> None:
        """One look per (track, drone) pair: the drone's footprint holds the track, or its detection hit it."""
        entries = hits
        if n_old and len(drone):
            pos = self.x[None, :n_old, :2]
            inside = self._known[drone, :n_old] & (self.state[:n_old] != LOST)
            inside &= (np.abs(pos - xy[:, None, :]) <= half[:, None, None]).all(-1)
            li, k = np.nonzero(inside)
            entries = hits | set(zip(k.tolist(), drone[li].tolist(), strict=True))
        mask = (1 << self.cfg.confirm_n) - 1
        for k, d in sorted(entries):
            hit = (k, d) in hits
            older = int(self.hist[k]) if self.t_s - self.look_t_s[k] <= self.cfg.confirm_gap_s else 0
            self.hist[k] = ((older << 1) | hit) & mask
            self.look_t_s[k] = self.t_s
            self.n_looks[k] += 1
            self.miss_run[k] = 0 if hit else self.miss_run[k] + 1

    def _birth(self, det: _Detections, births: np.ndarray, ev: _Events) -> None:
        """Tentative tracks from unassigned detections, known only to the drone that made each."""
        j = np.asarray(births, dtype=np.int64)
        n = len(j)
        if n == 0:
            return
        ids = self._next_id + np.arange(n, dtype=np.int64)
        self._next_id += n
        p = np.zeros((n, 4, 4))
        p[:, :2, :2] = det.cov[j]
        p[:, 2, 2] = p[:, 3, 3] = self.cfg.init_speed_std_mps**2
        a = np.zeros((n, 4, 4))
        a[:, :2, :2] = det.info[j]
        now, nan = np.full(n, self.t_s), np.full(n, np.nan)
        one, zero = np.ones(n, dtype=np.int64), np.zeros(n, dtype=np.int64)
        cols = dict(ids=ids, x=np.hstack([det.xy[j], np.zeros((n, 2))]), P=p, state=np.full(n, TENTATIVE),
                    first_t_s=now, confirm_t_s=nan, last_hit_t_s=now, end_t_s=nan, hist=one, look_t_s=now,
                    n_looks=one, n_hits=one, miss_run=zero, visual=det.visual[j], moving=np.zeros(n, dtype=bool),
                    t_ref_s=now, z_ref=det.xy[j], info_a=a, info_b=np.zeros((n, 4)))
        cols = {k: np.asarray(v, dtype=_COLUMNS[k][1]) for k, v in cols.items()}  # no copy where it already is
        known = np.zeros((self.n_drones, n), dtype=bool)
        known[det.drone[j], np.arange(n)] = True
        self._append(cols, known)
        new = zip(ids.tolist(), j.tolist(), strict=True)
        self._hits.update({i: [(self.t_s, det.xy[k], det.info[k])] for i, k in new})
        ev.det_track[j] = ids
        ev.add("created", ids)

    def _advance(self, hit: np.ndarray, ev: _Events) -> None:
        """Reacquire (tracks ``hit`` now, bank order), lose and drop by hits, misses and time."""
        c, t, st = self.cfg, self.t_s, self.state
        if len(st) == 0:
            return
        back = hit[st[hit] == LOST]
        if len(back):
            st[back] = CONFIRMED
            self.end_t_s[back] = np.nan
            ev.add("reacquired", self.ids[back])
        missed = self.miss_run >= c.lost_misses
        unseen_s = t - self.last_hit_t_s
        stale = missed | (unseen_s > c.lost_after_s)
        lose = (st == CONFIRMED) & stale
        if lose.any():
            st[lose] = LOST
            self.end_t_s[lose] = t
            ev.add("lost", self.ids[lose])
        since = t - np.fmax(self.last_hit_t_s, self.end_t_s)  # fmax skips the NaN of tracks not ended
        weak = (self.n_hits < c.confirm_m) & (unseen_s > c.tentative_coast_s)
        rejected = st == REJECTED
        drop = ((st == TENTATIVE) & (stale | weak)) | (rejected & missed)
        drop |= ((st == LOST) | rejected) & (since > c.retain_s)
        if drop.any():
            ev.add("dropped", self.ids[drop])
            self._keep(~drop)

    def motion(self, idx) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """For tracks ``idx`` with hits at two or more times: the motion statistic LR (K,), the fitted velocity
        (K, 2) and its covariance (K, 2, 2), and the static fit's position (K, 2) and covariance (K, 2, 2)."""
        idx = np.asarray(idx, dtype=np.int64).reshape(-1)
        a, b = self.info_a[idx], self.info_b[idx]
        cov = np.linalg.inv(a)
        sol = (cov @ b[..., None])[..., 0]
        cov_static = np.linalg.inv(a[:, :2, :2])
        pos = (cov_static @ b[:, :2, None])[..., 0]
        lr = (b * sol).sum(1) - (b[:, :2] * pos).sum(1)
        return lr, sol[:, 2:], cov[:, 2:, 2:], pos + self.z_ref[idx], cov_static

    def robust_motion(self, track_id: int) -> float:
        """The motion statistic LR of a tentative track's hits with its least favourable hit left out: the
        motion no single hit explains (a stray detection in the gate, a jump to a neighbouring object)."""
        hits = self._hits.get(track_id, [])
        if len(hits) < 3:
            return 0.0
        t = np.array([h[0] for h in hits])
        z = np.array([h[1] for h in hits]) - hits[0][1]
        w = np.array([h[2] for h in hits])
        tau = (t - t[0])[:, None, None]
        a = np.empty((len(t), 4, 4))
        a[:, :2, :2], a[:, :2, 2:], a[:, 2:, :2], a[:, 2:, 2:] = w, tau * w, tau * w, tau**2 * w
        wz = (w @ z[..., None])[..., 0]
        b = np.concatenate([wz, tau[:, 0] * wz], axis=1)
        a_out, b_out = a.sum(0) - a, b.sum(0) - b  # leave each hit out in turn
        spans = [np.ptp(np.delete(t, i)) > 0 for i in range(len(t))]
        if not all(spans):
            return 0.0
        lr = (b_out * np.linalg.solve(a_out, b_out[..., None])[..., 0]).sum(1)
        lr -= (b_out[:, :2] * np.linalg.solve(a_out[:, :2, :2], b_out[:, :2, None])[..., 0]).sum(1)
        return float(lr.min())

    def _judge(self, ev: _Events) -> None:
        """Tentative tracks: latch motion evidence, then confirm or reject."""
        c, st = self.cfg, self.state
        tent = (st == TENTATIVE) & (self.last_hit_t_s > self.first_t_s)  # hits at two or more times
        fresh = [k for k in np.nonzero(tent)[0].tolist() if int(self.ids[k]) in self._dirty and not self.moving[k]]
        if fresh:
            self.moving[fresh] = [self.robust_motion(int(self.ids[k])) >= c.motion_gate_chi2 for k in fresh]
        ok = (self._recent_hits() >= c.confirm_m) & self.visual & (self.moving | (not c.reject_static))
        confirm = (st == TENTATIVE) & ok
        if confirm.any():
            st[confirm] = CONFIRMED
            self.confirm_t_s[confirm] = self.t_s
            ev.add("confirmed", self.ids[confirm])
        span = self.last_hit_t_s - self.first_t_s
        reject = tent & (st == TENTATIVE) & ~self.moving & (span >= c.static_window_s) & c.reject_static
        if reject.any():
            idx = np.nonzero(reject)[0]
            _, v, pv, pos, cov = self.motion(idx)
            bound = np.hypot(v[:, 0], v[:, 1]) + np.sqrt(c.motion_gate_chi2 * np.linalg.eigvalsh(pv)[:, -1])
            static = bound <= c.min_speed_mps
            reject[idx] = static
            for k, p, s in zip(idx[static].tolist(), pos[static], cov[static], strict=True):
                self._make_static(k, p, s)
            st[reject] = REJECTED
            self.end_t_s[reject] = self.t_s
            ev.add("rejected", self.ids[reject])
        for i in self.ids[st != TENTATIVE].tolist():
            self._hits.pop(i, None)
        self._dirty.clear()

    def _recent_hits(self) -> np.ndarray:
        """Hits among the last confirm_n looks, counting none once confirm_gap_s has passed since the last look."""
        hits = np.bitwise_count(self.hist.astype(np.uint64)).astype(np.int64)
        return np.where(self.t_s - self.look_t_s <= self.cfg.confirm_gap_s, hits, 0)

    def _make_static(self, k: int, pos: np.ndarray, cov: np.ndarray) -> None:
        self.x[k] = np.concatenate([pos, np.zeros(2)])
        self.P[k] = 0.0
        self.P[k, :2, :2] = 0.5 * (cov + cov.T)
        self.P[k, 2:, 2:] = STATIC_SPEED_VAR * np.eye(2)

    def fuse_duplicates(self) -> TrackEvents:
        """Fuse every pair of tracks that a common drone knows and whose states agree (see the module
        docstring), closest pair first, the older id kept; then confirm or reject on the pooled evidence."""
        ev = _Events()
        while (pair := self._duplicate_pair()) is not None:
            a, b = pair
            before = int(self.state[a])
            self._fuse(a, b)
            if self.state[a] != before:
                ev.add("confirmed" if self.state[a] == CONFIRMED else "rejected", self.ids[a : a + 1])
            ev.merged.append((int(self.ids[b]), int(self.ids[a])))
            self._keep(np.arange(len(self)) != b)
        if ev.merged:  # else the last judgement stands
            self._judge(ev)
        return ev.result()

    def _duplicate_pair(self) -> tuple[int, int] | None:
        """(older, newer) bank indices of the closest fusable pair within the gate, or None. The gate comes
        before the density test and the frame test (``_apart``): few pairs pass it. Each pair's numbers are
        those of the full set's (batched linalg works matrix by matrix), so the order of the tests does not
        change the pair."""
        st = self.state
        idx = np.nonzero((st != LOST) & ~self._astray())[0]
        if len(idx) < 2:
            return None
        k = self._known[:, idx]
        rejected = st[idx] == REJECTED
        i, j = np.nonzero((k.T @ k) & (rejected[:, None] == rejected))  # a drone knows both, of one kind
        upper = i < j
        a, b = idx[i[upper]], idx[j[upper]]
        if len(a) == 0:
            return None
        dx, s = self.x[a] - self.x[b], self.P[a] + self.P[b]
        d2 = (dx * np.linalg.solve(s, dx[..., None])[..., 0]).sum(1)
        near = np.nonzero(d2 <= self.cfg.fuse_gate_chi2)[0]  # seldom any: the density test only for these
        if len(near) == 0:
            return None
        a, b, dx, s, d2 = a[near], b[near], dx[near], s[near], d2[near]
        d2_pos = (dx[:, :2] * np.linalg.solve(s[:, :2, :2], dx[:, :2, None])[..., 0]).sum(1)
        likely = np.nonzero(d2_pos + np.linalg.slogdet(2.0 * np.pi * s[:, :2, :2])[1] <= self._new_cost())[0]
        for n in likely[np.argsort(d2[likely], kind="stable")].tolist():  # closest first
            if (int(self.ids[a[n]]), int(self.ids[b[n]])) not in self._apart:
                return int(a[n]), int(b[n])  # a < b in bank order: a is the older id
        return None

    def _fuse(self, a: int, b: int) -> None:
        """Track b into track a (see :meth:`fuse_duplicates`)."""
        sa, sb = int(self.state[a]), int(self.state[b])
        self.x[a], self.P[a] = _covariance_intersection(self.x[a], self.P[a], self.x[b], self.P[b])
        ab, bb = _shift_info(self.info_a[b], self.info_b[b], self.z_ref[b] - self.z_ref[a],
                             self.t_ref_s[b] - self.t_ref_s[a])
        self.info_a[a] += ab
        self.info_b[a] += bb
        self.first_t_s[a] = min(self.first_t_s[a], self.first_t_s[b])
        self.last_hit_t_s[a] = max(self.last_hit_t_s[a], self.last_hit_t_s[b])
        self.confirm_t_s[a] = np.fmin(self.confirm_t_s[a], self.confirm_t_s[b])
        self.end_t_s[a] = np.fmin(self.end_t_s[a], self.end_t_s[b])  # NaN unless both are rejected
        fresh = self.t_s - self.look_t_s[[a, b]] <= self.cfg.confirm_gap_s
        self.hist[a] = np.bitwise_or.reduce(self.hist[[a, b]][fresh]) if fresh.any() else 0
        self.look_t_s[a] = max(self.look_t_s[a], self.look_t_s[b])
        self.n_looks[a] = max(self.n_looks[a], self.n_looks[b])
        self.n_hits[a] += self.n_hits[b]
        self.miss_run[a] = min(self.miss_run[a], self.miss_run[b])
        self.visual[a] |= self.visual[b]
        self.moving[a] |= self.moving[b]
        self._known[:, a] |= self._known[:, b]
        ia, ib = int(self.ids[a]), int(self.ids[b])
        self._apart |= {tuple(sorted((ia, p[0] if p[1] == ib else p[1]))) for p in self._apart if ib in p}
        self._hits[ia] = sorted(self._hits.get(ia, []) + self._hits.pop(ib, []), key=lambda h: h[0])
        self._dirty.add(ia)
        if CONFIRMED in (sa, sb):
            self.state[a] = CONFIRMED
        elif sa == REJECTED:  # and sb
            self._make_static(a, self.x[a, :2].copy(), self.P[a, :2, :2].copy())
