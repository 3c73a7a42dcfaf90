"""``DiscreteActions``: a fixed discrete action table for value-based methods (QMIX, DQN).

Each agent picks one of 27 indices: 9 horizontal choices (stop, or one of 8 compass
directions at ``speed_frac`` of max speed) x 3 vertical (hold, climb, descend at
``climb_frac`` of max climb). Scan and communicate are always on. Index
``h * 3 + v`` with h = 0 stop, 1..8 = N, NE, E, SE, S, SW, W, NW and v = 0 hold,
1 climb, 2 descend. Observations, rewards and the rest pass through unchanged.
"""

from __future__ import annotations

import numpy as np
from gymnasium import spaces
from pettingzoo.utils.wrappers import BaseParallelWrapper


def action_table(speed_frac: float = 0.7, climb_frac: float = 0.5) -> np.ndarray:
    dirs = [(0.0, 0.0)] + [(np.sin(np.deg2rad(a)), np.cos(np.deg2rad(a))) for a in range(0, 360, 45)]
    rows = []
    for dx, dy in dirs:
        for vz in (0.0, climb_frac, -climb_frac):
            rows.append([dx * speed_frac, dy * speed_frac, vz, 1.0, 1.0])
    return np.asarray(rows, dtype=np.float32)


class DiscreteActions(BaseParallelWrapper):
    def __init__(self, env, speed_frac: float = 0.7, climb_frac: float = 0.5):
        super().__init__(env)
        self.table = action_table(speed_frac, climb_frac)
        self._space = spaces.Discrete(len(self.table))

    def action_space(self, agent):
        return self._space

    def step(self, actions):
        return self.env.step({a: self.table[int(k)] for a, k in actions.items()})

    def state(self):
        return self.env.state()
