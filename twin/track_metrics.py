"""Tracking metrics of one episode, from step records: how well the confirmed tracks (the
operator's alerts, ``twin.tracking``) follow the intruders, and what the track events say.

* CLEAR MOT and identity metrics by ``motmetrics`` (Bernardin & Stiefelhagen, "Evaluating
  multiple object tracking performance: the CLEAR MOT metrics", EURASIP JIVP 2008; Ristani et
  al., "Performance measures and a data set for multi-target, multi-camera tracking", ECCV
  2016 workshops): each accumulated step, ground truth is the intruders in the corridor
  (``intruder_id``, ``intruder_xy``) and the hypotheses are the *confirmed* tracks only
  (``track_state == confirmed``; tentative tracks are no claim to the operator). A track and
  an intruder can pair when they are at most ``match_radius_m`` apart (the sensor's radius, the
  one the world matches alerts with). motmetrics is given Euclidean distances in metres (the
  square root of ``norm2squared_matrix`` gated at radius squared), so its MOTP is the mean
  distance of matched pairs in metres, not a mean of squared distances.
* From the events: alerts (``track_confirmed``), their precision, and the time from a true
  track's ``track_new`` to its confirmation.

Steps with neither an intruder nor a confirmed track are not given to motmetrics: they hold
no object, hypothesis or match, so every metric is the same without them. ``stride`` > 1
accumulates only every stride-th step (by ``StepRecord.step``); 0 turns the MOT part off.
"""

from __future__ import annotations

import math

import numpy as np

from twin.records import TRACK_STATES, StepRecord

CONFIRMED = TRACK_STATES.index("confirmed")
MOT_METRICS = ("mota", "motp", "idf1", "num_switches", "num_false_positives", "num_misses", "num_objects",
               "num_predictions")
TRACK_EVENTS = ("track_new", "track_confirmed", "track_rejected", "track_lost")
_HOST = []


def _metrics_host():
    """motmetrics' metrics host, built once (motmetrics and pandas are imported on first use)."""
    if not _HOST:
        import motmetrics

        _HOST.append(motmetrics.metrics.create())
    return _HOST[0]


class TrackMetrics:
    """Accumulates one episode's tracking metrics; :meth:`on_step` per record, :meth:`summary` at the end."""

    def __init__(self, match_radius_m: float, stride: int = 1):
        if stride < 0:
            raise ValueError(f"TrackMetrics: stride must be >= 0, got {stride}")
        self.max_d2 = float(match_radius_m) ** 2
        self.stride = int(stride)
        self.acc = None
        self.new_t: dict[int, float] = {}
        self.confirm_t: dict[int, float] = {}
        self.confirmed_true = 0
        self.confirmed_false = 0
        self.counts = dict.fromkeys(TRACK_EVENTS, 0)

    @property
    def tracker_seen(self) -> bool:
        """Whether any track event came in this episode (the records carry a tracker's output)."""
        return any(self.counts.values())

    def on_step(self, rec: StepRecord) -> None:
        for ev in rec.events:
            if ev.kind not in self.counts:
                continue
            self.counts[ev.kind] += 1
            if ev.kind == "track_new":
                self.new_t.setdefault(ev.track, ev.t_s)
            elif ev.kind == "track_confirmed":
                self.confirmed_true += ev.intruder >= 0
                self.confirmed_false += ev.intruder < 0
                if ev.intruder >= 0:
                    self.confirm_t.setdefault(ev.track, ev.t_s)
        if self.stride and rec.step % self.stride == 0:
            self._frame(rec)

    def _frame(self, rec: StepRecord) -> None:
        conf = np.asarray(rec.track_state) == CONFIRMED
        if not conf.any() and len(rec.intruder_id) == 0:
            return
        import motmetrics

        if self.acc is None:
            self.acc = motmetrics.MOTAccumulator(auto_id=False)
        hyp_xy = np.asarray(rec.track_xy, dtype=float).reshape(-1, 2)[conf]
        gt_xy = np.asarray(rec.intruder_xy, dtype=float).reshape(-1, 2)
        d = np.sqrt(motmetrics.distances.norm2squared_matrix(gt_xy, hyp_xy, max_d2=self.max_d2))
        self.acc.update(np.asarray(rec.intruder_id), np.asarray(rec.track_id)[conf], d, frameid=rec.step)

    def _mot(self) -> dict[str, float]:
        if self.acc is None:
            off = math.nan if self.stride == 0 else 0.0
            return {"tracking_mota": math.nan, "tracking_motp_m": math.nan, "tracking_idf1": math.nan,
                    "id_switches": off, "track_fp_steps": off, "track_miss_steps": off}
        row = _metrics_host().compute(self.acc, metrics=list(MOT_METRICS), name="episode").iloc[0]
        n_obj, n_pred = int(row["num_objects"]), int(row["num_predictions"])
        return {
            "tracking_mota": float(row["mota"]) if n_obj else math.nan,
            "tracking_motp_m": _finite(row["motp"]),
            "tracking_idf1": _finite(row["idf1"]) if n_obj + n_pred else math.nan,
            "id_switches": float(row["num_switches"]),
            "track_fp_steps": float(row["num_false_positives"]),
            "track_miss_steps": float(row["num_misses"]),
        }

    def summary(self) -> dict[str, float]:
        """The MOT metrics, the time to confirm and the track event counts (alerts and their
        precision are :class:`twin.metrics.EpisodeMetrics`' to report: it picks their source)."""
        ttc = [t - self.new_t[k] for k, t in self.confirm_t.items() if k in self.new_t]
        return {
            **self._mot(),
            "time_to_confirm_s": float(np.mean(ttc)) if ttc else math.nan,
            "tracks_started": float(self.counts["track_new"]),
            "tracks_rejected": float(self.counts["track_rejected"]),
            "tracks_lost": float(self.counts["track_lost"]),
        }


def _finite(v) -> float:
    v = float(v)
    return v if math.isfinite(v) else math.nan
