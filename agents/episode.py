"""The one episode loop: reset, act, step until the episode ends, and the metrics summary.

    m = run_episode(env, policy, seed=0)                     # {"coverage_pct": ..., "episode_reward": ..., ...}
    m = run_episode(env, policy, seed=0, listeners=[curve])  # extra env listeners for this episode only
    m = run_episode(env, teacher, seed=0, on_act=mix)        # mix(obs, actions) -> the actions to fly
    ms = run_episodes(twin.make_envs("normal", 8), policies, seeds)  # 8 episodes on one batch of worlds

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
    return run_episodes([env], [policy], [seed], [listeners], max_steps, [on_act])[0]


def run_episodes(envs, policies, seeds, listeners=None, max_steps: int | None = None,
                 on_act=None) -> list[dict[str, float]]:
    """:func:`run_episode` for each (env, policy, seed, listeners, on_act) at once, where the envs
    are the worlds 0..K-1 of one :class:`twin.world.WorldBatch` (``twin.make_envs``): every step
    the batch runs physics, autopilot and the camera's detector once for all K worlds. Each
    episode's result is what :func:`run_episode` gives it alone, bit for bit (the worlds of a
    batch are independent); a world whose episode has ended idles until the others end."""
    k = len(envs)
    listeners = [()] * k if listeners is None else listeners
    on_act = [None] * k if on_act is None else on_act
    batch = _batch_of(envs)
    metrics = [EpisodeMetrics() for _ in envs]
    attached = [[m, *lis] for m, lis in zip(metrics, listeners, strict=True)]
    for env, att in zip(envs, attached, strict=True):
        for lis in att:
            env.add_listener(lis)
    total, steps = [0.0] * k, [0] * k
    try:
        obs = [env.reset(seed=seed)[0] for env, seed in zip(envs, seeds, strict=True)]
        for env, policy, seed in zip(envs, policies, seeds, strict=True):
            policy.reset(env, seed=seed)
        while running := [i for i in range(k) if envs[i].agents and (max_steps is None or steps[i] < max_steps)]:
            actions = {i: _choose(policies[i], obs[i], envs[i], on_act[i]) for i in running}
            for i, (o, rewards, *_) in _step(envs, batch, actions).items():
                obs[i] = o
                total[i] += float(np.sum(list(rewards.values()))) if rewards else 0.0
                steps[i] += 1
    finally:
        for env, att in zip(envs, attached, strict=True):
            for lis in att:
                env.remove_listener(lis)
    out = [m.summary() for m in metrics]
    for o, t, n in zip(out, total, steps, strict=True):
        o["episode_reward"], o["steps"] = t, float(n)
    return out


def _batch_of(envs):
    """The batch the envs are worlds 0..K-1 of (None for a single env, stepped by its own ``step``)."""
    if len(envs) == 1:
        return None
    batch = envs[0].world.batch
    if batch.k != len(envs) or any(env.world is not w for env, w in zip(envs, batch.worlds, strict=True)):
        raise ValueError("run_episodes: the envs must be the worlds 0..K-1 of one batch, in order (twin.make_envs)")
    return batch


def _choose(policy, obs: dict, env, mix) -> dict:
    actions = policy.act(obs, env)
    if mix is not None:
        chosen = mix(obs, actions)
        actions = actions if chosen is None else chosen
    return actions


def _step(envs, batch, actions: dict[int, dict]) -> dict[int, tuple]:
    """Step the envs that have ``actions`` (the others' worlds idle with zero commands)."""
    if batch is None:
        return {i: envs[i].step(a) for i, a in actions.items()}
    mats = np.zeros((batch.k, batch.n, 5))
    for i, a in actions.items():
        mats[i] = envs[i]._action_matrix(a)
    outs = batch.step(mats)
    return {i: envs[i]._finish_step(outs[i]) for i in actions}
