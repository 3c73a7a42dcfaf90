"""Surveillance metrics, computed from step records (live, or read back from a recording).

Definitions (names are the keys of :meth:`EpisodeMetrics.summary`, units in the name;
``docs/metrics.md`` has the full list with sources):

* ``coverage_pct``: time-averaged percentage of corridor cells seen within the
  revisit window tau, averaged over steps with t >= tau (before that no cell can
  have been "revisited"; the paper's "percentage of border area monitored over time").
* ``energy_wh_per_drone``: battery energy drawn per drone over the episode (recharge
  not subtracted); ``energy_wh_per_km2``: total energy over corridor area x coverage.
* ``detection_accuracy_pct``: intruders with a true alert before leaving the corridor
  / intruders that entered (the paper's TP / total intrusions); intruders still
  inside at the end and undetected count as missed.
* censoring by the episode's end (tau = ``coverage.revisit_window_s``): ``late_intrusions`` entered less
  than tau before the end and are still in the corridor at the end; ``censored_intrusions`` are the late
  ones not detected (their outcome is unknown, not a miss); ``detection_censored_pct``: detected /
  (intrusions - censored); ``detection_ceiling_pct``: 100 x (intrusions - censored) / intrusions, the
  most the strict metric could read had every other intrusion been detected (strict = censored-aware x
  ceiling / 100).
* why the undetected intrusions were missed, each a share of all intrusions (``detection_accuracy_pct`` plus
  the three make 100): ``missed_unseen_pct`` never inside a scanning drone's footprint (the coverage
  square, ``twin.footprint``, from the header's ``fov_deg``); ``missed_unreported_pct`` inside one but
  never within ``match_radius_m`` of a track (the sensor did not report it, or only in a drone's last
  frame before it stopped looking); ``missed_unconfirmed_pct`` a track matched it, and no alert marked it
  before it left or the episode ended (the track never confirmed, or had confirmed on another
  intruder). :meth:`EpisodeMetrics.intrusion_views` gives the same per intruder (``bordertwin audit``
  prints it).
* ``ttd_median_s`` / ``ttd_p90_s``: time from entering the corridor to first true alert.
* ``alerts``, ``false_alarms_per_h``, ``alert_precision_pct``: alerts, false alerts per hour
  of episode, true alerts / all alerts. An alert is a confirmed track (``track_confirmed``
  events, true when its ``intruder`` >= 0) in an episode with track events; in records without
  any (before the tracker) it is a row of the step's ``alert_*`` arrays, as it was then. One
  source per episode, never both.
* tracking (``twin.track_metrics``): ``tracking_mota``, ``tracking_motp_m``, ``tracking_idf1``,
  ``id_switches``, ``track_fp_steps``, ``track_miss_steps`` by motmetrics over confirmed
  tracks against the intruders; ``time_to_confirm_s``;
  ``tracks_started``, ``tracks_rejected``, ``tracks_lost``.
* ``idleness_mean_s`` / ``idleness_worst_s``: time-averaged mean and the maximum over
  the episode of per-cell idleness (Machado et al., "Multi-agent patrolling: an
  empirical analysis of alternative architectures", MABS 2002).
* ``crossing_detect_weakest_pct`` / ``crossing_detect_mean_pct``: probability that a
  crossing is looked at, at the weakest entry segment and on average over segments
  (after Agmon, Kaminka & Kraus, "Multi-robot perimeter patrol in adversarial
  settings", ICRA 2008). The border is cut into ``segment_m`` segments; from every
  segment, every ``crossing_every_s`` seconds from t = tau on, a virtual intruder
  walks straight across the corridor at ``crossing_speed_mps``. It counts as looked
  at if any step finds its cell scanned in that step. Only crossings that end
  inside the episode count. This is the geometric (camera footprint) probability;
  the sensor's per-frame detection probability is not applied. Needs the coverage
  grid in the records (``wants_coverage_grid``), NaN without it.
* resilience (NaN when no drone is lost, or the windows do not fit the episode, or the
  before window would reach into the first tau, where coverage is still building up): the
  loss time t_f is the step in which most drones were lost (earliest on ties);
  ``*_before_loss`` averages over [t_f - tau, t_f), ``*_after_loss`` over
  [t_f + tau, t_f + 2 tau) (tau after the loss, once the cells the lost drones kept
  fresh have gone stale and the survivors have re-planned). ``resilience_*_pct`` is
  after / before x 100 for coverage and detection (100: no degradation; lower is
  worse) and before / after x 100 for idleness (so lower is worse there too).
  Detection before/after counts intruders by the window their entry falls in.
* ``agl_mean_m``: mean AGL of airborne (alive, not docked) drones over drone-steps.
* ``drones_lost``: drones that failed, crashed, ran flat or landed out (``LOSS_KINDS``).
* ``drones_landed_out``: of those, drones the autopilot landed away from a base (critical battery).
* ``drones_failed``: of those, hardware failures (``failure`` events: the scenario's scheduled and
  random failures, which no policy causes); ``drones_lost - drones_failed`` are the policy's losses.
* ``failsafes``: times the autopilot took over a drone (``failsafe_*`` events: return, land, hold).
* ``no_fly_entries``: times a flying drone entered a no-fly zone (``no_fly_enter`` events).

:func:`coverage_bound_pct` is the physical upper bound on ``coverage_pct`` for a scenario and swarm
size (``bordertwin eval`` puts it beside each episode's coverage).
"""

from __future__ import annotations

import math

import numpy as np

from twin.config import Scenario, SensorConfig
from twin.footprint import half_width_m
from twin.records import ACTIVE, LOSS_KINDS, EpisodeHeader, StepRecord
from twin.track_metrics import TrackMetrics


class EpisodeMetrics:
    """A listener (``env.add_listener``) that accumulates one episode's metrics.

    ``match_radius_m``: how close a confirmed track must be to an intruder to pair with it in
    the tracking metrics; None: the header's ``match_radius_m`` (the scenario's
    ``sensor.match_radius_m``), or the sensor default for headers without one.
    ``tracking_stride``: feed motmetrics every this many steps (1: every step; 0: no MOT metrics)."""

    wants_coverage_grid = True

    def __init__(self, segment_m: float = 100.0, crossing_speed_mps: float = 1.5,
                 crossing_every_s: float = 10.0, match_radius_m: float | None = None, tracking_stride: int = 1):
        self.header: EpisodeHeader | None = None
        self.segment_m = segment_m
        self.crossing_speed_mps = crossing_speed_mps
        self.crossing_every_s = crossing_every_s
        self.match_radius_m = match_radius_m
        self.tracking_stride = tracking_stride

    def on_reset(self, header: EpisodeHeader) -> None:
        self.header = header
        self.t_s = 0.0
        self.coverage: list[tuple[float, float]] = []
        self.energy_wh = np.zeros(header.n_drones)
        self.idle_mean: list[float] = []
        self.idle_max = 0.0
        self.spawn_t: dict[int, float] = {}
        self.detect_t: dict[int, float] = {}
        self.inside_ids = np.zeros(0, dtype=np.int64)
        self.alerts_true = 0
        self.alerts_false = 0
        self.lost = 0
        self.landed_out = 0
        self.failed = 0
        self.failsafes = 0
        self.no_fly_entries = 0
        self.lost_per_step: list[int] = []
        self.agl_sum = 0.0
        self.agl_count = 0
        radius = self.match_radius_m
        if radius is None:
            radius = header.match_radius_m
            if not np.isfinite(radius):
                radius = SensorConfig().match_radius_m
        self.tracks = TrackMetrics(radius, self.tracking_stride)
        fov = header.fov_deg if np.isfinite(header.fov_deg) else SensorConfig().fov_deg
        self.fov_deg = float(fov)
        self.views: dict[int, list[float]] = {}  # intruder -> [steps in a footprint, lowest AGL seeing it]
        self.tracked: set[int] = set()  # intruders a track has matched
        self._setup_crossings(header)

    def _setup_crossings(self, h: EpisodeHeader) -> None:
        x0, y0, x1, _ = h.bounds_m
        length = x1 - x0
        self.depth_m = h.corridor_area_km2 * 1e6 / length
        n_seg = max(1, int(round(length / self.segment_m)))
        self.seg_x = x0 + (np.arange(n_seg) + 0.5) * length / n_seg
        self.seg_y0 = np.interp(self.seg_x, h.border_xy[:, 0], h.border_xy[:, 1])
        self.grid_y0, self.grid_x0, self.cell_m = y0, x0, h.cell_m
        self.cross_s = self.depth_m / self.crossing_speed_mps
        end = h.max_steps * h.control_dt_s
        self.launch_t = np.arange(h.revisit_window_s, end - self.cross_s + 1e-9, self.crossing_every_s)
        self.looked = np.zeros((len(self.launch_t), n_seg), dtype=bool)
        self.seg_col: np.ndarray | None = None
        self.have_grid = False

    def _observe_crossings(self, rec: StepRecord) -> None:
        grid = rec.coverage_last_seen
        if grid is None or len(self.launch_t) == 0:
            return
        self.have_grid = True
        t = rec.t_s
        # launch_t is sorted: the crossings under way at t are among those launched in (t - cross_s - 1 s, t)
        lo, hi = self.launch_t.searchsorted(t - self.cross_s - 1.0), self.launch_t.searchsorted(t)
        launch = self.launch_t[lo:hi]
        under_way = (launch < t) & (t <= launch + self.cross_s + 1e-9)
        if not under_way.any():
            return
        y = self.seg_y0[None, :] + self.crossing_speed_mps * (t - launch[:, None])
        r = np.clip(np.floor((y - self.grid_y0) / self.cell_m).astype(np.int64), 0, grid.shape[0] - 1)
        if self.seg_col is None:  # the segments' grid columns, the same for every record of the episode
            self.seg_col = np.clip(np.floor((self.seg_x - self.grid_x0) / self.cell_m).astype(np.int64), 0,
                                   grid.shape[1] - 1)
        seen = grid[r, self.seg_col[None, :]] >= t - 0.5 * self.header.control_dt_s
        self.looked[lo:hi] |= seen & under_way[:, None]

    def on_step(self, rec: StepRecord) -> None:
        self.t_s = rec.t_s
        self.coverage.append((rec.t_s, rec.coverage_frac))
        self.energy_wh += rec.energy_used_wh
        self.idle_mean.append(rec.idleness_mean_s)
        self.idle_max = max(self.idle_max, rec.idleness_max_s)
        lost_now = 0
        for ev in rec.events:
            if ev.kind == "spawn":
                self.spawn_t[ev.intruder] = ev.t_s
            elif ev.kind == "detection":
                self.detect_t.setdefault(ev.intruder, ev.t_s)
            elif ev.kind == "no_fly_enter":
                self.no_fly_entries += 1
            elif ev.kind in LOSS_KINDS:
                self.lost += 1
                lost_now += 1
                self.landed_out += ev.kind == "landed_out"
                self.failed += ev.kind == "failure"
            elif ev.kind.startswith("failsafe_"):
                self.failsafes += 1
        self.lost_per_step.append(lost_now)
        self.inside_ids = rec.intruder_id
        if len(rec.alert_intruder):  # most steps raise no alert
            n_true = int(np.count_nonzero(rec.alert_intruder >= 0))
            self.alerts_true += n_true
            self.alerts_false += len(rec.alert_intruder) - n_true
        airborne = (rec.status == ACTIVE) & ~rec.docked
        self.agl_sum += float(rec.agl_m[airborne].sum())
        self.agl_count += int(np.count_nonzero(airborne))
        self.tracks.on_step(rec)
        self._observe_crossings(rec)
        self._observe_views(rec, airborne)

    def _observe_views(self, rec: StepRecord, airborne: np.ndarray) -> None:
        """Which intruders are inside a scanning ``airborne`` drone's footprint, and which a track matches."""
        if len(rec.track_intruder):
            self.tracked.update(rec.track_intruder[rec.track_intruder >= 0].tolist())
        looking = np.nonzero(rec.scanning & airborne)[0]
        if not len(rec.intruder_id) or not len(looking):
            return
        agl = rec.agl_m[looking]
        half = half_width_m(agl, self.fov_deg)
        inside = (np.abs(rec.intruder_xy[:, None, :] - rec.pos_m[looking][None]) <= half[None, :, None]).all(-1)
        for j in np.nonzero(inside.any(1))[0]:
            v = self.views.setdefault(int(rec.intruder_id[j]), [0, math.inf])
            v[0] += 1
            v[1] = min(v[1], float(agl[inside[j]].min()))

    def intrusion_views(self) -> dict[int, dict]:
        """Per intruder that entered: ``view_steps`` (steps inside a scanning drone's footprint), ``lowest_agl_m``
        (the lowest drone that had it in view, None if none did), ``tracked`` (a track matched it),
        ``detected``, ``why_missed``: None if detected, else ``unseen``, ``unreported`` or ``unconfirmed``
        (the module docstring's ``missed_*``), and ``late`` (entered less than tau before the end, still inside)."""
        out, late = {}, set(self._late())
        for i in self.spawn_t:
            steps, low = self.views.get(i, [0, math.inf])
            detected = i in self.detect_t
            why = None if detected else "unseen" if not steps else "unconfirmed" if i in self.tracked else "unreported"
            out[i] = {"view_steps": int(steps), "lowest_agl_m": None if math.isinf(low) else low,
                      "tracked": i in self.tracked, "detected": detected, "why_missed": why, "late": i in late}
        return out

    def _misses(self) -> dict[str, float]:
        n = len(self.spawn_t)
        why = [v["why_missed"] for v in self.intrusion_views().values()]
        return {f"missed_{k}_pct": 100.0 * why.count(k) / n if n else math.nan
                for k in ("unseen", "unreported", "unconfirmed")}

    def coverage_series(self) -> tuple[np.ndarray, np.ndarray]:
        """Step times (s) and covered fraction (0..1) at each step."""
        if not self.coverage:
            return np.zeros(0), np.zeros(0)
        t, c = zip(*self.coverage, strict=True)
        return np.array(t), np.array(c)

    def _crossings(self) -> dict[str, float]:
        done = self.launch_t + self.cross_s <= self.t_s + 1e-9
        if not self.have_grid or not done.any():
            return {"crossing_detect_weakest_pct": math.nan, "crossing_detect_mean_pct": math.nan}
        per_segment = 100.0 * self.looked[done].mean(0)
        return {"crossing_detect_weakest_pct": float(per_segment.min()),
                "crossing_detect_mean_pct": float(per_segment.mean())}

    def _detection_in(self, lo: float, hi: float) -> float:
        ids = [i for i, t in self.spawn_t.items() if lo <= t < hi]
        return 100.0 * sum(i in self.detect_t for i in ids) / len(ids) if ids else math.nan

    def _resilience(self) -> dict[str, float]:
        keys = ("loss_time_s", "coverage_before_loss_pct", "coverage_after_loss_pct", "resilience_coverage_pct",
                "idleness_before_loss_s", "idleness_after_loss_s", "resilience_idleness_pct",
                "detection_before_loss_pct", "detection_after_loss_pct", "resilience_detection_pct")
        out = dict.fromkeys(keys, math.nan)
        if not any(self.lost_per_step):
            return out
        k = int(np.argmax(self.lost_per_step))
        t_f = self.coverage[k][0]
        tau = self.header.revisit_window_s
        t, c = self.coverage_series()
        idle = np.array(self.idle_mean)
        before = (t >= t_f - tau) & (t < t_f)
        after = (t >= t_f + tau) & (t < t_f + 2 * tau)
        out["loss_time_s"] = t_f
        if t_f - tau < tau or not before.any() or not after.any():
            return out
        cb, ca = 100.0 * c[before].mean(), 100.0 * c[after].mean()
        ib, ia = idle[before].mean(), idle[after].mean()
        db, da = self._detection_in(t_f - tau, t_f), self._detection_in(t_f + tau, t_f + 2 * tau)
        out.update({
            "coverage_before_loss_pct": cb, "coverage_after_loss_pct": ca,
            "resilience_coverage_pct": 100.0 * ca / cb if cb > 0 else math.nan,
            "idleness_before_loss_s": ib, "idleness_after_loss_s": ia,
            "resilience_idleness_pct": 100.0 * ib / ia if ia > 0 else math.nan,
            "detection_before_loss_pct": db, "detection_after_loss_pct": da,
            "resilience_detection_pct": 100.0 * da / db if db > 0 else math.nan,
        })
        return out

    def _detection(self) -> dict[str, float]:
        """Strict detection accuracy and its censoring-aware companions (module docstring)."""
        n = len(self.spawn_t)
        detected = sum(i in self.detect_t for i in self.spawn_t)
        late = self._late()
        censored = sum(i not in self.detect_t for i in late)
        return {
            "detection_accuracy_pct": 100.0 * detected / n if n else math.nan,
            "detection_censored_pct": 100.0 * detected / (n - censored) if n > censored else math.nan,
            "detection_ceiling_pct": 100.0 * (n - censored) / n if n else math.nan,
            "censored_intrusions": float(censored),
            "late_intrusions": float(len(late)),
        }

    def _late(self) -> list[int]:
        """Intruders that entered less than tau before the end and are still inside (module docstring)."""
        inside = set(self.inside_ids.tolist())
        tau = self.header.revisit_window_s
        return [i for i, t in self.spawn_t.items() if self.t_s - t < tau and i in inside]

    def _alerts(self) -> tuple[int, int]:
        """(true, false) alerts: confirmed tracks when the episode has track events, else the alert arrays."""
        tr = self.tracks
        if tr.tracker_seen:
            return tr.confirmed_true, tr.confirmed_false
        return self.alerts_true, self.alerts_false

    def summary(self) -> dict[str, float]:
        h = self.header
        tau = h.revisit_window_s
        cov = [c for t, c in self.coverage if t >= tau] or [c for _, c in self.coverage] or [0.0]
        n_int = len(self.spawn_t)
        ttd = np.array([self.detect_t[i] - self.spawn_t[i] for i in self.detect_t if i in self.spawn_t])
        hours = max(self.t_s, 1e-9) / 3600.0
        total_e = float(self.energy_wh.sum())
        cov_pct = 100.0 * float(np.mean(cov))
        a_true, a_false = self._alerts()
        n_alerts = a_true + a_false
        return {
            "coverage_pct": cov_pct,
            "energy_wh_per_drone": total_e / h.n_drones,
            "energy_wh_per_km2": total_e / max(h.corridor_area_km2 * cov_pct / 100.0, 1e-9),
            **self._detection(),
            **self._misses(),
            "ttd_median_s": float(np.median(ttd)) if len(ttd) else math.nan,
            "ttd_p90_s": float(np.percentile(ttd, 90)) if len(ttd) else math.nan,
            "alerts": float(n_alerts),
            "false_alarms_per_h": a_false / hours,
            "alert_precision_pct": 100.0 * a_true / n_alerts if n_alerts else math.nan,
            **self.tracks.summary(),
            "idleness_mean_s": float(np.mean(self.idle_mean)) if self.idle_mean else math.nan,
            "idleness_worst_s": self.idle_max,
            **self._crossings(),
            **self._resilience(),
            "agl_mean_m": self.agl_sum / self.agl_count if self.agl_count else math.nan,
            "intrusions": float(n_int),
            "drones_lost": float(self.lost),
            "drones_landed_out": float(self.landed_out),
            "drones_failed": float(self.failed),
            "failsafes": float(self.failsafes),
            "no_fly_entries": float(self.no_fly_entries),
            "duration_s": self.t_s,
        }


def coverage_bound_pct(scenario: Scenario, header: EpisodeHeader) -> float:
    """Physical upper bound on ``coverage_pct`` (%) for ``scenario``'s drone and camera on the episode's
    corridor and swarm (``header``): every drone airborne and scanning all the time at the camera's
    widest footprint (``drone.max_agl_m``) and the top commanded ground speed (``drone.max_speed_mps``),
    never overlapping. A cell counts when its centre is in a footprint, so the cells one drone can have
    seen within tau lie in the path swept by a square of side S = footprint side + one cell; over a path
    of length v tau that is at most S^2 + sqrt(2) S v tau (sqrt(2) S: the square's diagonal, its widest
    extent across a diagonal track). Bound = 100 N (S^2 + sqrt(2) S v tau) / corridor area, capped at 100."""
    d = scenario.drone
    side_m = 2.0 * float(half_width_m(d.max_agl_m, scenario.sensor.fov_deg)) + header.cell_m
    per_drone_m2 = side_m**2 + math.sqrt(2.0) * side_m * d.max_speed_mps * header.revisit_window_s
    corridor_m2 = header.corridor_cells * header.cell_m**2
    return min(100.0, 100.0 * header.n_drones * per_drone_m2 / corridor_m2)
