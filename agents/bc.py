"""Behaviour cloning with DAgger: a baseline's flying, distilled into the MAPPO actor.

    bordertwin train --algo bc --teacher idleness --scenario normal --steps 480000 --out runs/bc
    bordertwin train --algo mappo --scenario curriculum --init-actor runs/bc/policy.pt ...

The student is the shared Gaussian actor of :mod:`agents.mappo`, on the drone's own
observation only; the teacher is any policy of :mod:`agents.registry` (default the
``idleness`` patroller, which reads its own knowledge row and the neighbours it hears).
What the student cannot see of the teacher's reasoning (its target cell, its Voronoi
region beyond the observation's patch) it has to guess, so it is a decentralized
approximation of the teacher, not a copy; its own measured coverage is logged each round.

* Round 0: the teacher flies; every (observation, teacher action) of a live drone is
  kept. Rounds 1..``dagger_rounds`` (DAgger, Ross, Gordon & Bagnell, AISTATS 2011): the
  student flies, the teacher is asked what it would do in every state the student
  visits (its memory follows the student's trajectory) and the labels are added to the
  data; with ``beta`` each drone's executed action is still the teacher's with probability
  beta**r, which keeps the visited states near the teacher's while the student is poor. Each
  round collects ``total_steps / (dagger_rounds + 1)`` agent-steps.
* After each round the actor's mean is fit to the aggregated teacher actions (clipped to
  the action box) by mean-squared error, and its log-std set to the log of the per-dim
  residual RMS (the maximum-likelihood Gaussian), floored at ``min_std``: the spread a
  MAPPO fine-tune then starts exploring from.
* ``n_envs`` episodes at a time, seeded from ``numpy.random.SeedSequence(seed)``, each with
  its own teacher; the episodes of one scenario fly together on one batch of worlds
  (:func:`agents.episode.run_episodes`), inline or split over one worker process per core
  (``--subprocess``). A curriculum's stages take turns, so the data spans them.
  Deterministic given ``seed``, and the same data inline or in workers. Always on this machine: ``--backend ray``
  (``agents.ray_vec``) is for the MAPPO, MADDPG and QMIX rollouts.
* Output in the MAPPO format (``algo = "mappo"``): ``checkpoints/last.pt`` after every
  round (one scaffold iteration is one round), ``policy_round{r}.pt`` (the student
  after round r) and ``policy.pt`` at the end; it flies as ``--policies
  runs/NAME/policy.pt`` and warm starts MAPPO via ``--init-actor``. TensorBoard tags
  ``bc/*`` (teacher and student episodes), ``losses/bc_mse``; one recorded evaluation
  episode at the end. ``--resume`` continues with the next DAgger round from the saved
  actor; the data of earlier rounds is not kept in the checkpoint.
"""

from __future__ import annotations

import math
import multiprocessing as mp
import os
from dataclasses import dataclass

import numpy as np
import torch

from agents.episode import run_episodes
from agents.experiment import MAX_HIDDEN, ExperimentConfig, require
from agents.marl_policy import GaussianActor, MarlPolicy
from agents.registry import make_policy
from twin import make_env, make_envs

EXPERIMENT = ExperimentConfig(scenario="normal", total_steps=480_000, eval_every=480_000, checkpoint_every=1)
"""BC's experiment defaults: a checkpoint after every round, one evaluation at the end."""

EPISODE_LOG = ("coverage_pct", "detection_accuracy_pct", "false_alarms_per_h", "drones_lost")


@dataclass(frozen=True)
class BCConfig:
    teacher: str = "idleness"
    """the policy to imitate (a built-in name of agents.registry or a checkpoint path)"""
    dagger_rounds: int = 0
    """rounds after the first in which the student flies and the teacher labels (measured:
    they can hurt when the teacher knows more than the observation shows; docs/training.md)"""
    beta: float = 0.5
    """DAgger mixing: in round r each drone's executed action is the teacher's with probability
    beta**r, else the student's (0: the student alone from round 1)"""
    lr: float = 1e-3
    """Adam learning rate of the fit"""
    epochs: int = 8
    """passes over the aggregated data after each round"""
    minibatch_size: int = 4096
    """samples per gradient step"""
    hidden: int = 128
    """units in each of the two hidden layers (the MAPPO actor's shape)"""
    min_std: float = 0.1
    """floor of the fitted action standard deviation"""

    def __post_init__(self):
        require(self, 1, "epochs", "minibatch_size")
        require(self, 1, "hidden", at_most=MAX_HIDDEN)
        require(self, 0, "dagger_rounds", "lr", "min_std")
        require(self, 0, "beta", at_most=1)


class Labeller:
    """Keeps every live drone's (observation, teacher action) of an episode, and with a student
    decides what is flown: the student's action, or the teacher's with probability ``p_teacher``."""

    def __init__(self, student: MarlPolicy | None, p_teacher: float, rng: np.random.Generator):
        self.student, self.p_teacher, self.rng = student, p_teacher, rng
        self.xs, self.ys = [], []

    def __call__(self, obs: dict, label: dict) -> dict | None:
        names = [k for k in obs if k in label]  # a teacher may leave a drone out (it keeps its last command)
        self.xs.append(np.stack([obs[k] for k in names]))
        self.ys.append(np.stack([label[k] for k in names]))
        if self.student is None:
            return None
        every = list(obs)
        act = dict(zip(every, self.student.act_array(np.stack([obs[k] for k in every])), strict=True))
        for k in names:
            if self.rng.random() < self.p_teacher:
                act[k] = label[k]
        return act


def _episodes(job):
    """Fly a group of episodes of one scenario on one batch of worlds; return each one's every live
    drone's (observation, teacher action) and its metrics, in order."""
    scenario, seeds, teacher_name, actor_state, hidden, p_teacher = job
    torch.set_num_threads(1)
    envs = make_envs(scenario, len(seeds))
    student = None
    if actor_state is not None:
        actor = GaussianActor(envs[0].obs_dim, 5, hidden)
        actor.load_state_dict(actor_state)
        student = MarlPolicy("mappo", actor, "student")  # flies its raw actor (act_array), no shields
    labels = [Labeller(student, p_teacher, np.random.default_rng(seed)) for seed in seeds]
    metrics = run_episodes(envs, [make_policy(teacher_name, env) for env in envs], seeds, on_act=labels)
    out = []
    for lab, m in zip(labels, metrics, strict=True):
        x = np.concatenate(lab.xs).astype(np.float32)
        y = np.clip(np.concatenate(lab.ys), -1.0, 1.0).astype(np.float32)
        out.append((x, y, m))
    return out


def _groups(episodes: list[tuple], n_workers: int) -> list[list[tuple]]:
    """(scenario, seed) episodes in order, cut into ``n_workers`` contiguous shares and each share
    into runs of one scenario: the batches the workers fly."""
    out: list[list[tuple]] = []
    for share in np.array_split(np.arange(len(episodes)), n_workers):
        first = len(out)
        for i in share.tolist():
            if len(out) > first and out[-1][-1][0] is episodes[i][0]:
                out[-1].append(episodes[i])
            else:
                out.append([episodes[i]])
    return out


def fit(actor: GaussianActor, opt, x: torch.Tensor, y: torch.Tensor, cfg: BCConfig, gen: torch.Generator) -> float:
    """MSE fit of the actor mean to (x, y); sets log_std to the residual RMS. Returns the final MSE."""
    n = len(x)
    for _ in range(cfg.epochs):
        perm = torch.randperm(n, generator=gen)
        for s in range(0, n, cfg.minibatch_size):
            idx = perm[s : s + cfg.minibatch_size]
            loss = ((actor.mean(x[idx]) - y[idx]) ** 2).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
    with torch.no_grad():
        res = torch.cat([(actor.mean(x[s : s + 65536]).clamp(-1, 1) - y[s : s + 65536]) for s in range(0, n, 65536)])
        rms = res.pow(2).mean(0).sqrt().clamp_min(cfg.min_std)
        actor.log_std.copy_(rms.log())
        return float(res.pow(2).mean())


class Learner:
    """Behaviour cloning as a scaffold learner: one ``iterate`` is one DAgger round."""

    name, algo = "bc", "mappo"
    Config = BCConfig

    def __init__(self, exp: ExperimentConfig, cfg: BCConfig, schedule):
        self.exp, self.cfg, self.rng = exp, cfg, None
        self.scenarios = [sc for st in schedule.stages for sc in (st.pool or (st.scenario,))]
        probe = make_env(self.scenarios[0])
        make_policy(cfg.teacher, probe)  # an unknown teacher fails here, before anything is written
        self.spec = {"obs_dim": probe.obs_dim, "action": "box5"}
        self.actor = GaussianActor(probe.obs_dim, 5, cfg.hidden)
        self.opt = torch.optim.Adam(self.actor.parameters(), lr=cfg.lr)
        self.gen = torch.Generator().manual_seed(exp.seed)
        self.seeds = np.random.SeedSequence(exp.seed).generate_state(100_000)
        self.round, self.episode = 0, 0
        self.xs, self.ys = [], []
        self.pool = None

    def modules(self) -> dict:
        return {"actor": self.actor}

    def optimizers(self) -> dict:
        return {"opt": self.opt}

    def state_dict(self) -> dict:
        return {"round": self.round, "episode": self.episode}

    def load_state_dict(self, d: dict) -> None:
        self.round, self.episode = int(d["round"]), int(d["episode"])

    def policy(self) -> MarlPolicy:
        return MarlPolicy("mappo", self.actor, "bc")

    def start(self, scenario) -> None:
        if self.exp.subprocess and self.pool is None:
            self.pool = mp.get_context("spawn").Pool(self._n_workers())

    def _n_workers(self) -> int:
        return min(self.exp.n_envs, os.cpu_count() or 1) if self.exp.subprocess else 1

    def stop(self) -> None:
        if self.pool is not None:
            self.pool.terminate()
            self.pool = None

    def collect(self, run, quota: int) -> int:
        """Episodes of this round until ``quota`` samples; returns how many were added."""
        state = None if self.round == 0 else {k: v.clone() for k, v in self.actor.state_dict().items()}
        who, got = ("teacher" if self.round == 0 else "student"), 0
        while got < quota:
            episodes = [(self.scenarios[(self.episode + j) % len(self.scenarios)],
                         int(self.seeds[(self.episode + j) % len(self.seeds)])) for j in range(self.exp.n_envs)]
            self.episode += len(episodes)
            jobs = [(g[0][0], [seed for _, seed in g], self.cfg.teacher, state, self.cfg.hidden,
                     self.cfg.beta**self.round) for g in _groups(episodes, self._n_workers())]
            done = self.pool.map(_episodes, jobs) if self.pool else [_episodes(j) for j in jobs]
            for x, y, m in (ep for group in done for ep in group):
                self.xs.append(torch.from_numpy(x))
                self.ys.append(torch.from_numpy(y))
                got += len(x)
                run.log({f"bc/{who}_{k}": m[k] for k in EPISODE_LOG}, run.global_step + got)
                run.last_coverage = m["coverage_pct"]
            run.advance(run.global_step + got)
        return got

    def iterate(self, run) -> int:
        rounds = self.cfg.dagger_rounds + 1
        quota = min(math.ceil(self.exp.total_steps / rounds), self.exp.total_steps - run.global_step)
        got = self.collect(run, quota)
        mse = fit(self.actor, self.opt, torch.cat(self.xs), torch.cat(self.ys), self.cfg, self.gen)
        n_samples = sum(len(x) for x in self.xs)
        run.log({"losses/bc_mse": mse, "charts/action_std": self.actor.log_std.exp().mean().item(),
                 "bc/round": self.round, "bc/samples": n_samples}, run.global_step + got)
        run.write(f"bc: round {self.round} fit on {n_samples:,} samples, mse {mse:.4f}, "
                  f"last coverage {run.last_coverage:.1f} %")
        run.save_policy(run.out / f"policy_round{self.round}.pt", run.global_step + got)
        self.round += 1
        return got
