"""The experiment configuration every trainer shares (BenchMARL's split): what is trained
on, for how long, with what seed, how many env copies, and how often it is evaluated and
checkpointed. Algorithm configs (``MAPPOConfig``, ``MADDPGConfig``, ``QMIXConfig``,
``BCConfig``) hold only the algorithm's own fields; ``agents.scaffold.train`` takes one
of each. Each algorithm module has an ``EXPERIMENT`` instance with its defaults
(``dataclasses.replace(mappo.EXPERIMENT, total_steps=...)``).

Steps are agent-steps: one drone acting once.
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field
from typing import Annotated, Literal, get_args

import tyro

TRAIN_SENSOR = "analytic"
"""Trainers fly the calibrated analytic sensor (8-9x cheaper than the camera per
agent-step) unless ``overrides`` set ``sensor.kind``."""

class ConfigError(ValueError):
    """A config field with a value outside what it accepts (the message names the field)."""


def require(cfg, at_least: float, *names: str, at_most: float | None = None) -> None:
    """Raise :class:`ConfigError` unless each named field of ``cfg`` (None passes) is a finite
    number in [at_least, at_most]."""
    for name in names:
        v = getattr(cfg, name)
        if v is None:
            continue
        ok = isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v) and v >= at_least
        if ok and (at_most is None or v <= at_most):
            continue
        hi = "" if at_most is None else f" and <= {at_most:d}" if isinstance(at_most, int) else f" and <= {at_most:g}"
        raise ConfigError(f"{type(cfg).__name__}.{name}: expected a number >= {at_least:g}{hi}, got {v!r}")


MAX_HIDDEN = 4096
"""Widest hidden layer a config accepts (a hidden x hidden layer of 4096 is 64 MB; wider is a typo)."""

SEED_MAX = 2**32 - 1
"""Largest seed any command accepts (seeds are 0..SEED_MAX: what every generator and env reset takes)."""

BACKENDS = Literal["local", "ray"]
"""Where a run's env copies step (``ExperimentConfig.backend``)."""

EVAL_SEED_OFFSET = 10_000
"""Evaluation episodes use ``seed + EVAL_SEED_OFFSET``: seeds no training episode draws first."""


@dataclass(frozen=True)
class ExperimentConfig:
    scenario: str = "normal"
    """built-in scenario, TOML path, ``curriculum`` (or a curriculum TOML), or a folder of scenario files
    (domain randomization: the env copies fly files drawn from it, ``agents.curriculum``)"""
    total_steps: Annotated[int, tyro.conf.arg(aliases=("--steps",))] = 1_000_000
    """agent-steps to train for (one drone acting once is one step)"""
    seed: int = 0
    """seeds torch, the learner's numpy generator, the env seeds and the evaluation episodes"""
    n_drones: Annotated[int | None, tyro.conf.arg(aliases=("--drones",))] = None
    """override every stage's swarm size (None: keep the scenario's)"""
    episode_steps: int | None = None
    """override every stage's episode length in control steps (None: keep)"""
    overrides: Annotated[dict, tyro.conf.Suppress] = field(default_factory=dict)
    """further dotted-key scenario overrides for every stage, e.g. {"map.length_m": 1000.0}
    (``--set KEY=VALUE`` on the command line)"""
    n_envs: Annotated[int, tyro.conf.arg(aliases=("--envs",))] = 2
    """env copies collecting experience in parallel"""
    subprocess: bool = True
    """step the env copies in worker processes, one per core, each stepping its share as one batch of the
    batched twin (False: all of them as one batch in this process; the data is the same)"""
    backend: BACKENDS = "local"
    """where the env copies step: local (this machine, see --subprocess) or ray (Ray actors, agents.ray_vec;
    the learner stays here and the data is the same). MAPPO, MADDPG and QMIX; BC's episodes always run locally"""
    workers: int = 2
    """--backend ray: Ray actors (1 CPU each) the n_envs env copies are split over (1 <= workers <= n_envs)"""
    ray_address: str | None = None
    """--backend ray: the cluster to connect to (HOST:PORT of its head, ray://HOST:PORT or auto; None:
    RAY_ADDRESS if set, else a local Ray instance with --workers CPUs)"""
    stage_budget: int = 0
    """curriculum: agent-steps after which a stage is promoted anyway (0: only by its metric)"""
    curriculum_stages: int = 0
    """curriculum: use only its first K stages (0: all)"""
    domain_episodes: int = 1
    """scenario folder: the env copies draw new files once they have finished this many training episodes
    each on average (they restart; episodes in flight are dropped)"""
    eval_every: int = 250_000
    """agent-steps between deterministic evaluation episodes, also run once at the end (0: none)"""
    checkpoint_every: int = 250_000
    """agent-steps between checkpoints (``checkpoints/last.pt``; one is always written at the end)"""

    def __post_init__(self):
        require(self, 1, "n_envs", "n_drones", "episode_steps", "domain_episodes")
        require(self, 0, "total_steps", "stage_budget", "curriculum_stages", "eval_every", "checkpoint_every")
        require(self, 0, "seed", at_most=SEED_MAX)
        if self.backend not in get_args(BACKENDS):
            raise ConfigError(f"ExperimentConfig.backend: expected one of {get_args(BACKENDS)}, got {self.backend!r}")
        require(self, 1, "workers")
        if self.backend == "ray" and self.workers > self.n_envs:
            raise ConfigError(f"ExperimentConfig.workers: expected <= n_envs ({self.n_envs}; each Ray worker holds "
                              f">= 1 env copy), got {self.workers}")
        if self.ray_address is not None and not isinstance(self.ray_address, str):
            raise ConfigError(f"ExperimentConfig.ray_address: expected an address or None, got {self.ray_address!r}")

    @property
    def eval_seed(self) -> int:
        return self.seed + EVAL_SEED_OFFSET

    def worker_seed(self, counter: int) -> int:
        """Seed of the env copies started at learner ``counter`` (a new set per curriculum stage)."""
        return self.seed * 1_000_003 + counter

    def scenario_overrides(self) -> dict:
        """The dotted scenario overrides plus the swarm-size and episode-length fields, on the
        analytic sensor unless the overrides choose ``sensor.kind``."""
        o = {"sensor.kind": TRAIN_SENSOR, **self.overrides}
        if self.n_drones is not None:
            o["n_drones"] = self.n_drones
        if self.episode_steps is not None:
            o["max_steps"] = self.episode_steps
        return o


RESUMABLE_CHANGES = ("total_steps", "eval_every", "checkpoint_every", "subprocess", "backend", "workers",
                     "ray_address")
"""Experiment fields a resumed run may change (they do not change what is learned so far)."""


def flat_config(exp: ExperimentConfig, algo) -> dict:
    """One dict of both configs, as checkpoints store them (their field names are disjoint)."""
    a, b = dataclasses.asdict(exp), dataclasses.asdict(algo)
    clash = set(a) & set(b)
    if clash:
        raise TypeError(f"{type(algo).__name__} repeats experiment fields {sorted(clash)}")
    return {**a, **b}


def split_config(flat: dict, algo_cls) -> tuple[ExperimentConfig, object]:
    """The inverse of :func:`flat_config` (unknown keys are ignored)."""
    names = {f.name for f in dataclasses.fields(ExperimentConfig)}
    algo_names = {f.name for f in dataclasses.fields(algo_cls)}
    exp = ExperimentConfig(**{k: v for k, v in flat.items() if k in names})
    return exp, algo_cls(**{k: v for k, v in flat.items() if k in algo_names})


def config_changes(saved: dict, now: dict) -> dict[str, tuple]:
    """``{key: (saved, now)}`` for every key whose value differs (JSON-normalised)."""
    def norm(v):
        return json.loads(json.dumps(v, default=str))

    keys = sorted(set(saved) | set(now))
    return {k: (saved.get(k), now.get(k)) for k in keys if norm(saved.get(k)) != norm(now.get(k))}
