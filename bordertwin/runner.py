"""Run one episode of a policy in an env and return its metrics."""

from __future__ import annotations

import numpy as np

from twin.metrics import EpisodeMetrics


def run_episode(env, policy, seed: int, listeners=(), max_steps: int | None = None) -> dict[str, float]:
    """Reset ``env`` with ``seed``, fly ``policy`` until the episode ends (or ``max_steps``),
    and return the metrics summary plus the team's total reward as ``episode_reward``."""
    metrics = EpisodeMetrics()
    attached = [metrics, *listeners]
    for lis in attached:
        env.add_listener(lis)
    try:
        obs, _ = env.reset(seed=seed)
        policy.reset(env, seed=seed)
        total = 0.0
        steps = 0
        while env.agents and (max_steps is None or steps < max_steps):
            obs, rewards, _, _, _ = env.step(policy.act(obs, env))
            total += float(np.sum(list(rewards.values()))) if rewards else 0.0
            steps += 1
    finally:
        for lis in attached:
            env.remove_listener(lis)
    out = metrics.summary()
    out["episode_reward"] = total
    out["steps"] = float(steps)
    return out
