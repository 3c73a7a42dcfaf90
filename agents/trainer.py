"""What the three MARL trainers share: run folder, TensorBoard, progress bar, evaluation.

A run folder ``OUT`` holds ``tb/<algo>_<scenario>_s<seed>/`` (TensorBoard, tags
grouped as ``train/*``, ``reward/*`` (per-drone episode sums of each reward
term), ``eval/*``, ``losses/*``, ``charts/*``, ``curriculum/*``),
``checkpoints/last.pt`` (every ``checkpoint_every`` agent-steps, what
``--resume`` reads), ``policy.pt`` (the final actor) and ``eval/`` (recordings of
the periodic evaluation episodes, when the caller passes a recorder factory).
Steps are agent-steps: one drone acting once.
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from twin import REWARD_TERMS, make_env
from twin.metrics import EpisodeMetrics


class Run:
    def __init__(self, out_dir: Path | str, algo: str, cfg, start_step: int = 0, progress: bool = True):
        from torch.utils.tensorboard import SummaryWriter

        self.out = Path(out_dir)
        self.out.mkdir(parents=True, exist_ok=True)
        label = Path(str(cfg.scenario)).stem
        self.name = f"{algo}_{label}_s{cfg.seed}"
        self.writer = SummaryWriter(str(self.out / "tb" / self.name), purge_step=start_step or None)
        self.total = cfg.total_steps
        self.bar = tqdm(total=cfg.total_steps, initial=start_step, unit="step", unit_scale=True,
                        disable=not progress, dynamic_ncols=True, desc=algo)
        self.t0, self.step0 = time.perf_counter(), start_step
        self.last_reward = math.nan
        self.last_coverage = math.nan

    @property
    def checkpoint_path(self) -> Path:
        return self.out / "checkpoints" / "last.pt"

    @property
    def policy_path(self) -> Path:
        return self.out / "policy.pt"

    def scalars(self, values: dict, step: int) -> None:
        for k, v in values.items():
            if v is not None and not (isinstance(v, float) and math.isnan(v)):
                self.writer.add_scalar(k, float(v), step)

    def episode(self, info: dict, n_agents: int, step: int) -> None:
        ep = info["episode"]
        self.last_reward = ep["episode_reward"] / n_agents
        self.last_coverage = ep["coverage_pct"]
        self.scalars({f"train/{k}": ep[k] for k in ("coverage_pct", "detection_accuracy_pct", "false_alarms_per_h",
                                                    "energy_wh_per_drone", "drones_lost")}, step)
        self.scalars({"train/episode_reward_per_drone": self.last_reward}, step)
        self.scalars({f"reward/{k}": info["reward_terms"][k] / n_agents for k in REWARD_TERMS}, step)

    def advance(self, step: int) -> float:
        """Move the progress bar to ``step``; returns agent-steps/s since the run (re)started."""
        sps = (step - self.step0) / max(time.perf_counter() - self.t0, 1e-9)
        self.bar.update(step - self.bar.n)
        self.bar.set_postfix(sps=f"{sps:,.0f}", reward=f"{self.last_reward:.2f}", cov=f"{self.last_coverage:.1f}")
        self.scalars({"charts/agent_steps_per_s": sps}, step)
        return sps

    def close(self) -> None:
        self.bar.close()
        self.writer.close()


TRAIN_SENSOR = "analytic"
"""Trainers fly the calibrated analytic sensor (8-9x cheaper than the camera per
agent-step) unless the config's overrides set ``sensor.kind``."""


def scenario_overrides(cfg) -> dict:
    """A trainer config's dotted scenario overrides plus its swarm-size and episode-length
    fields, on the analytic sensor unless the overrides choose ``sensor.kind``."""
    o = {"sensor.kind": TRAIN_SENSOR, **cfg.overrides}
    if cfg.n_drones is not None:
        o["n_drones"] = cfg.n_drones
    if cfg.episode_steps is not None:
        o["max_steps"] = cfg.episode_steps
    return o


def evaluate(policy, scenario, seed: int, recorder=None) -> dict:
    """One deterministic episode of ``policy`` on ``scenario``; the metrics summary plus reward.
    ``recorder(env)``, if given, attaches recorders and returns a function that finishes them."""
    env = make_env(scenario)
    metrics = EpisodeMetrics()
    env.add_listener(metrics)
    finish = recorder(env) if recorder else None
    obs, _ = env.reset(seed=seed)
    policy.reset(env, seed=seed)
    total = 0.0
    while env.agents:
        obs, rew, _, _, _ = env.step(policy.act(obs, env))
        total += float(np.sum(list(rew.values()))) if rew else 0.0
    if finish:
        finish()
    env.close()
    out = metrics.summary()
    out["episode_reward"] = total
    return out


def maybe_evaluate(run: Run, policy, scenario, step: int, seed: int, eval_recorder=None) -> dict:
    """Evaluate and log under ``eval/*``. ``eval_recorder(env, folder, name)`` may attach
    recorders for the episode and return the function that finishes them."""
    def recorder(env):
        return eval_recorder(env, run.out / "eval", f"step_{step:09d}")

    m = evaluate(policy, scenario, seed, recorder if eval_recorder else None)
    run.scalars({f"eval/{k}": v for k, v in m.items()}, step)
    return m
