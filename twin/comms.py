"""Limited-range radio between drones, with jamming.

A drone that broadcasts this step sends its position, altitude, battery, coverage
knowledge and known alerts. Every live drone hears at most ``max_messages_per_step``
of the nearest broadcasters within ``radio_range_m`` (a k-d tree query, not an
all-pairs loop). Each link drops with probability
1 - (1 - base_drop)(1 - jam(receiver))(1 - jam(sender)), jam() from the map's
jamming zones. ``relay_hops`` > 1 repeats the merge over the same links, so a
broadcaster relays what it just heard (multi-hop). Orders from a base station
(used by central control) reach a drone within ``command_range_m`` of a base,
dropping with 1 - (1 - base_drop)(1 - jam(drone)).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from twin.config import CommsConfig


class Comms:
    def __init__(self, cfg: CommsConfig, base_xy: np.ndarray):
        self.cfg = cfg
        self.base_xy = base_xy

    def links(self, xy, alive, broadcasting, jam, rng):
        """Return (nbr, in_range): nbr (N, K) sender indices heard (-1 = none), in_range (N,) bool
        true where at least one broadcaster was within range before drops."""
        n = len(xy)
        k = self.cfg.max_messages_per_step
        nbr = np.full((n, k), -1, dtype=np.int64)
        senders = np.nonzero(alive & broadcasting)[0]
        in_range = np.zeros(n, dtype=bool)
        receivers = np.nonzero(alive)[0]
        if len(senders) == 0 or len(receivers) == 0:
            return nbr, in_range
        tree = cKDTree(xy[senders])
        kq = min(k + 1, len(senders))
        d, j = tree.query(xy[receivers], k=kq, distance_upper_bound=self.cfg.radio_range_m)
        d = d.reshape(len(receivers), kq)
        j = j.reshape(len(receivers), kq)
        valid = np.isfinite(d)
        cand = np.where(valid, senders[np.minimum(j, len(senders) - 1)], -1)
        cand[cand == receivers[:, None]] = -1  # a drone does not hear itself
        # keep the first k real candidates per row, in distance order
        order = np.argsort(cand < 0, axis=1, kind="stable")
        cand = np.take_along_axis(cand, order, axis=1)[:, :k]
        if cand.shape[1] < k:
            cand = np.pad(cand, ((0, 0), (0, k - cand.shape[1])), constant_values=-1)
        has = cand >= 0
        in_range[receivers] = has.any(1)
        p_ok = (1 - self.cfg.base_drop_prob) * (1 - jam[receivers])[:, None] * (1 - jam[np.maximum(cand, 0)])
        up = has & (rng.random(cand.shape) < p_ok)
        nbr[receivers] = np.where(up, cand, -1)
        return nbr, in_range

    def command_link(self, xy, alive, jam, rng):
        """Whether a base station's orders reach each drone this step."""
        d2 = ((xy[:, None, :] - self.base_xy[None]) ** 2).sum(-1).min(1)
        p_ok = (1 - self.cfg.base_drop_prob) * (1 - jam)
        return alive & (d2 <= self.cfg.command_range_m**2) & (rng.random(len(xy)) < p_ok)

    def merge(self, values: np.ndarray, nbr: np.ndarray, op=np.maximum) -> np.ndarray:
        """One value row per drone merged with what its links carried, ``relay_hops`` times."""
        out = values
        has = nbr >= 0
        if not has.any():
            return out
        safe = np.maximum(nbr, 0)
        for _ in range(self.cfg.relay_hops):
            heard = out[safe]  # (N, K, C)
            if op is np.maximum:
                fill = np.where(has[..., None], heard, -np.inf).max(1)
                out = np.maximum(out, fill)
            else:
                out = out | (heard & has[..., None]).any(1)
        return out
