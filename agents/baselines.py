"""Simple baselines: random walk and rule-based lawnmower patrol.

Both are decentralized and read only their own observation vector (layout in
``twin.env``), except for RulePatrol's one-off segment assignment at reset,
which uses the map geometry from ``env.oracle()`` as a mission planner would.
"""

from __future__ import annotations

import numpy as np

# observation indices (see twin.env module docstring)
OBS_X, OBS_Y, OBS_AGL, OBS_BATT, OBS_BASE_DX, OBS_BASE_DY, OBS_DOCKED = 0, 1, 4, 5, 6, 7, 11


def _return_to_base(o: np.ndarray, reserve: float) -> np.ndarray | None:
    """Action that flies home and lands when the battery is below ``reserve`` (fraction)."""
    batt = (o[OBS_BATT] + 1) / 2
    docked = o[OBS_DOCKED] > 0
    if docked:
        return np.array([0, 0, -1, -1, 1], dtype=np.float32) if batt < 0.95 else None
    if batt >= reserve:
        return None
    d = np.array([o[OBS_BASE_DX], o[OBS_BASE_DY]])
    dist = np.linalg.norm(d)
    v = d / dist if dist > 1e-3 else np.zeros(2)
    v *= min(1.0, dist * 40)  # slow down over the pad (dx is in corridor lengths)
    climb = -1.0 if dist < 0.008 else 0.0
    return np.array([v[0], v[1], climb, -1, 1], dtype=np.float32)


class RandomWalk:
    """Uncoordinated random headings, held for a random time; returns to recharge."""

    name = "random"
    uses_global_state = False

    def __init__(self, hold_s: float = 30.0, reserve: float = 0.3):
        self.hold_s, self.reserve = hold_s, reserve

    def reset(self, env, seed: int | None = None) -> None:
        self.rng = np.random.default_rng(seed)
        self.cmd: dict[str, np.ndarray] = {}
        self.until: dict[str, float] = {}
        self.dt = env.scenario.episode.control_dt_s
        self.t = 0.0

    def act(self, obs, env):
        self.t += self.dt
        out = {}
        for a, o in obs.items():
            home = _return_to_base(o, self.reserve)
            if home is not None:
                out[a] = home
                continue
            if self.t >= self.until.get(a, 0.0):
                ang = self.rng.uniform(0, 2 * np.pi)
                sp = self.rng.uniform(0.3, 0.8)
                self.cmd[a] = np.array([sp * np.cos(ang), sp * np.sin(ang), self.rng.uniform(-0.5, 0.5), 1, 1], dtype=np.float32)
                self.until[a] = self.t + self.rng.exponential(self.hold_s)
            out[a] = self.cmd[a]
        return out
