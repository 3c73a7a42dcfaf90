"""``DiscreteActions``: a fixed discrete action table for value-based methods (QMIX, DQN).

Each agent picks one of 27 indices: 9 horizontal choices (stop, or one of 8 compass
directions at ``speed_frac`` of max speed) x 3 vertical (hold, climb, descend at
``climb_frac`` of max climb). Scan and communicate are always on. Index
``h * 3 + v`` with h = 0 stop, 1..8 = N, NE, E, SE, S, SW, W, NW and v = 0 hold,
1 climb, 2 descend. Observations, rewards and the rest pass through unchanged.

An action for a live agent is an int in [0, 27) (a Python or numpy integer or a
0-d integer array; a bool counts as 0 or 1, as in gymnasium's ``Discrete``); anything
else (a float, a negative index, a string, None) raises
:class:`twin.env.EnvUsageError` naming the agent. Actions for done agents and unknown
keys go on to the env, which ignores the first and refuses the second.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
from gymnasium import spaces
from pettingzoo.utils.wrappers import BaseParallelWrapper

from twin.env import EnvUsageError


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
        if not isinstance(actions, Mapping) or not actions:
            return self.env.step(actions)
        try:
            k = np.asarray(list(actions.values()))
        except (ValueError, TypeError):
            k = None
        n = len(self.table)
        if k is None or k.shape != (len(actions),) or k.dtype.kind not in "biu" or k.min() < 0 or k.max() >= n:
            return self.env.step(self._rows_checked(actions))
        return self.env.step(dict(zip(actions, self.table[k.astype(np.intp)], strict=True)))

    def _rows_checked(self, actions: Mapping) -> dict:
        """Table rows for the live agents' indices, or EnvUsageError; other keys pass through to the env."""
        live, n = set(self.env.agents), len(self.table)
        out = {}
        for a, v in actions.items():
            if a not in live:
                out[a] = v
                continue
            try:
                k = np.asarray(v)
            except (ValueError, TypeError):
                k = np.asarray(None)
            if k.shape != () or k.dtype.kind not in "biu" or not 0 <= int(k) < n:
                raise EnvUsageError(f"step: action for {a!r} is {v!r:.40} ({type(v).__name__}), "
                                    f"expected an int in [0, {n}) (DiscreteActions)")
            out[a] = self.table[int(k)]
        return out

    def state(self):
        return self.env.state()
