"""Surveillance metrics, computed from step records (live, or read back from a recording).

Definitions (names are the keys of :meth:`EpisodeMetrics.summary`, units in the name):

* ``coverage_pct``: time-averaged percentage of corridor cells seen within the
  revisit window tau, averaged over steps with t >= tau (before that no cell can
  have been "revisited"; the paper's "percentage of border area monitored over time").
* ``energy_wh_per_drone``: battery energy drawn per drone over the episode (recharge
  not subtracted); ``energy_wh_per_km2``: total energy over corridor area x coverage.
* ``detection_accuracy_pct``: intruders with a true alert before leaving the corridor
  / intruders that entered (the paper's TP / total intrusions); intruders still
  inside at the end and undetected count as missed.
* ``ttd_median_s`` / ``ttd_p90_s``: time from entering the corridor to first true alert.
* ``false_alarms_per_h``: false alerts per hour of episode; ``alert_precision_pct``:
  true alerts / all alerts.
* ``idleness_mean_s`` / ``idleness_worst_s``: time-averaged mean and the maximum over
  the episode of per-cell idleness (Machado et al., "Multi-agent patrolling: an
  empirical analysis of alternative architectures", MABS 2002).
* ``drones_lost``: drones that failed, crashed or ran flat.
"""

from __future__ import annotations

import math

import numpy as np

from twin.records import EpisodeHeader, StepRecord


class EpisodeMetrics:
    """A listener (``env.add_listener``) that accumulates one episode's metrics."""

    def __init__(self):
        self.header: EpisodeHeader | None = None

    def on_reset(self, header: EpisodeHeader) -> None:
        self.header = header
        self.t_s = 0.0
        self.coverage: list[tuple[float, float]] = []
        self.energy_wh = np.zeros(header.n_drones)
        self.idle_mean: list[float] = []
        self.idle_max = 0.0
        self.spawn_t: dict[int, float] = {}
        self.detect_t: dict[int, float] = {}
        self.alerts_true = 0
        self.alerts_false = 0
        self.lost = 0

    def on_step(self, rec: StepRecord) -> None:
        self.t_s = rec.t_s
        self.coverage.append((rec.t_s, rec.coverage_frac))
        self.energy_wh += rec.energy_used_wh
        self.idle_mean.append(rec.idleness_mean_s)
        self.idle_max = max(self.idle_max, rec.idleness_max_s)
        for ev in rec.events:
            if ev.kind == "spawn":
                self.spawn_t[ev.intruder] = ev.t_s
            elif ev.kind == "detection":
                self.detect_t.setdefault(ev.intruder, ev.t_s)
            elif ev.kind in ("failure", "crash", "battery_empty"):
                self.lost += 1
        matched = rec.alert_intruder >= 0
        self.alerts_true += int(matched.sum())
        self.alerts_false += int((~matched).sum())

    def summary(self) -> dict[str, float]:
        h = self.header
        tau = h.revisit_window_s
        cov = [c for t, c in self.coverage if t >= tau] or [c for _, c in self.coverage] or [0.0]
        n_int = len(self.spawn_t)
        ttd = np.array([self.detect_t[i] - self.spawn_t[i] for i in self.detect_t if i in self.spawn_t])
        hours = max(self.t_s, 1e-9) / 3600.0
        total_e = float(self.energy_wh.sum())
        cov_pct = 100.0 * float(np.mean(cov))
        n_alerts = self.alerts_true + self.alerts_false
        return {
            "coverage_pct": cov_pct,
            "energy_wh_per_drone": total_e / h.n_drones,
            "energy_wh_per_km2": total_e / max(h.corridor_area_km2 * cov_pct / 100.0, 1e-9),
            "detection_accuracy_pct": 100.0 * len(ttd) / n_int if n_int else math.nan,
            "ttd_median_s": float(np.median(ttd)) if len(ttd) else math.nan,
            "ttd_p90_s": float(np.percentile(ttd, 90)) if len(ttd) else math.nan,
            "false_alarms_per_h": self.alerts_false / hours,
            "alert_precision_pct": 100.0 * self.alerts_true / n_alerts if n_alerts else math.nan,
            "idleness_mean_s": float(np.mean(self.idle_mean)) if self.idle_mean else math.nan,
            "idleness_worst_s": self.idle_max,
            "intrusions": float(n_int),
            "drones_lost": float(self.lost),
            "duration_s": self.t_s,
        }
