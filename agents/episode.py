"""The one episode loop: reset, act, step until the episode ends, and the metrics summary.

    m = run_episode(env, policy, seed=0)                     # {"coverage_pct": ..., "episode_reward": ..., ...}
    m = run_episode(env, policy, seed=0, listeners=[curve])  # extra env listeners for this episode only
    m = run_episode(env, teacher, seed=0, on_act=mix)        # mix(obs, actions) -> the actions to fly

Every command, the evaluation grid, training evaluation and behaviour cloning fly
their episodes through :func:`run_episode`, so metrics are computed one way everywhere.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from twin.metrics import EpisodeMetrics


def run_episode(env, policy, seed: int, listeners=(), max_steps: int | None = None,
                on_act: Callable[[dict, dict], dict | None] | None = None) -> dict[str, float]:
    """Reset ``env`` and ``policy`` with ``seed`` and fly until the episode ends (or ``max_steps``).

    ``listeners`` are attached to the env for this episode only (besides the metrics).
    ``on_act(obs, actions)``, if given, sees each step's observations and the policy's
    actions before they are flown and may return other actions to fly instead (``None``:
    fly the policy's). Returns the metrics summary plus ``episode_reward`` (the team's
    total reward) and ``steps`` (control steps flown)."""
    metrics = EpisodeMetrics()
    attached = [metrics, *listeners]
    for lis in attached:
        env.add_listener(lis)
    total, steps = 0.0, 0
    try:
        obs, _ = env.reset(seed=seed)
        policy.reset(env, seed=seed)
        while env.agents and (max_steps is None or steps < max_steps):
            actions = policy.act(obs, env)
            if on_act is not None:
                chosen = on_act(obs, actions)
                actions = actions if chosen is None else chosen
            obs, rewards, _, _, _ = env.step(actions)
            total += float(np.sum(list(rewards.values()))) if rewards else 0.0
            steps += 1
    finally:
        for lis in attached:
            env.remove_listener(lis)
    out = metrics.summary()
    out["episode_reward"] = total
    out["steps"] = float(steps)
    return out
