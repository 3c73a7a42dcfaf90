"""One interface for every policy, learned or not.

A policy maps the PettingZoo observation dict to an action dict::

    policy = agents.make_policy("idleness", env)
    obs, _ = env.reset(seed=0)
    policy.reset(env, seed=0)
    while env.agents:
        obs, *_ = env.step(policy.act(obs, env))

``act`` receives the env so that policies allowed global knowledge can read
``env.state()`` or ``env.oracle()`` (``uses_global_state = True``); decentralized
ones read only their own observation (and, where documented, their own row of
the oracle's per-drone knowledge). No policy touches private env attributes.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np


class PolicyError(ValueError):
    """Unknown policy name, or an unreadable or mismatched checkpoint."""


@runtime_checkable
class Policy(Protocol):
    name: str
    uses_global_state: bool

    def reset(self, env, seed: int | None = None) -> None: ...

    def act(self, obs: dict[str, np.ndarray], env) -> dict[str, np.ndarray]: ...
