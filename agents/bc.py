"""Behaviour cloning with DAgger: a baseline's flying, distilled into the MAPPO actor.

    bordertwin train --algo bc --hp teacher=idleness --scenario normal --steps 480000 --out runs/bc
    bordertwin train --algo mappo --scenario curriculum --hp init_actor=runs/bc/policy.pt ...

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
* Episodes run in ``n_envs`` worker processes, each with its own env and teacher, seeded
  from ``numpy.random.SeedSequence(seed)``; a curriculum's stages take turns, so the data
  spans them. Deterministic given ``seed``.
* Output in the MAPPO format (``algo = "mappo"``): ``checkpoints/last.pt`` after every
  round, ``policy_round{r}.pt`` (the student after round r) and ``policy.pt`` at the end; it flies as ``--policies runs/NAME/policy.pt`` and warm
  starts MAPPO via ``--hp init_actor``. TensorBoard tags ``bc/*`` (student episodes),
  ``losses/bc_mse``; one recorded evaluation episode at the end. ``--resume`` continues with the next DAgger round from the saved
  actor; the data of earlier rounds is not kept in the checkpoint.
"""

from __future__ import annotations

import math
import multiprocessing as mp
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from agents import checkpoint
from agents.curriculum import Schedule
from agents.marl_policy import GaussianActor, MarlPolicy
from agents.registry import make_policy
from agents.trainer import Run, maybe_evaluate, scenario_overrides
from twin import make_env
from twin.metrics import EpisodeMetrics


@dataclass
class BCConfig:
    scenario: str = "normal"
    """built-in scenario, TOML path, or ``curriculum`` (its stages take turns)"""
    total_steps: int = 480_000
    """agent-steps collected over all rounds (the size of the final data set)"""
    seed: int = 0
    """seeds torch and the episode seeds"""
    n_drones: int | None = None
    """override every stage's swarm size (None: keep the scenario's)"""
    episode_steps: int | None = None
    """override every stage's episode length in control steps (None: keep)"""
    overrides: dict = field(default_factory=dict)
    """further dotted-key scenario overrides, e.g. {"wind.mean_speed_mps": 0.0}"""
    teacher: str = "idleness"
    """the policy to imitate (a built-in name of agents.registry or a checkpoint path)"""
    dagger_rounds: int = 0
    """rounds after the first in which the student flies and the teacher labels (measured:
    they can hurt when the teacher knows more than the observation shows; docs/training.md)"""
    beta: float = 0.5
    """DAgger mixing: in round r each drone's executed action is the teacher's with probability
    beta**r, else the student's (0: the student alone from round 1)"""
    n_envs: int = 2
    """worker processes collecting episodes"""
    subprocess: bool = True
    """collect in worker processes (False: inline, for tests)"""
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
    curriculum_stages: int = 0
    """curriculum: use only its first K stages (0: all)"""


def _episode(job):
    """Fly one episode; return every live drone's (observation, teacher action) and the metrics."""
    scenario, seed, teacher_name, actor_state, hidden, p_teacher = job
    torch.set_num_threads(1)
    env = make_env(scenario)
    teacher = make_policy(teacher_name, env)
    student = None
    if actor_state is not None:
        actor = GaussianActor(env.obs_dim, 5, hidden)
        actor.load_state_dict(actor_state)
        student = MarlPolicy("mappo", actor, "student")  # flies its raw actor (act_array), no shields
    metrics = EpisodeMetrics()
    env.add_listener(metrics)
    mix = np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed)
    teacher.reset(env, seed=seed)
    xs, ys = [], []
    while env.agents:
        label = teacher.act(obs, env)
        names = [k for k in obs if k in label]  # a teacher may leave a drone out (it keeps its last command)
        xs.append(np.stack([obs[k] for k in names]))
        ys.append(np.stack([label[k] for k in names]))
        act = label
        if student is not None:
            every = list(obs)
            act = dict(zip(every, student.act_array(np.stack([obs[k] for k in every])), strict=True))
            for k in names:
                if mix.random() < p_teacher:
                    act[k] = label[k]
        obs, *_ = env.step(act)
    env.close()
    x = np.concatenate(xs).astype(np.float32)
    y = np.clip(np.concatenate(ys), -1.0, 1.0).astype(np.float32)
    return x, y, metrics.summary()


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


def train(cfg: BCConfig, out_dir: Path | str, resume: bool = False, progress: bool = True,
          eval_recorder=None) -> Path:
    """Collect, label and fit; write checkpoints, logs and ``policy.pt`` under ``out_dir``; return policy.pt."""
    torch.set_num_threads(1)
    torch.manual_seed(cfg.seed)
    gen = torch.Generator().manual_seed(cfg.seed)
    schedule = Schedule.from_arg(cfg.scenario, 0, cfg.curriculum_stages, **scenario_overrides(cfg))
    scenarios = [st.scenario for st in schedule.stages]
    probe = make_env(scenarios[0])
    make_policy(cfg.teacher, probe)  # an unknown teacher fails here, before anything is written
    obs_dim = probe.obs_dim
    spec = {"obs_dim": obs_dim, "action": "box5"}
    actor = GaussianActor(obs_dim, 5, cfg.hidden)
    opt = torch.optim.Adam(actor.parameters(), lr=cfg.lr)
    out_dir = Path(out_dir)
    ckpt_path = out_dir / "checkpoints" / "last.pt"
    start_round, global_step, episode = 0, 0, 0
    if resume:
        data = checkpoint.load(ckpt_path)
        if data["algo"] != "mappo" or data["extra"].get("trainer") != "bc":
            raise checkpoint.CheckpointError(f"{ckpt_path}: not a bc run")
        if data["spec"] != spec:
            raise checkpoint.CheckpointError(f"{ckpt_path}: trained for {data['spec']}, this env is {spec}")
        actor.load_state_dict(data["models"]["actor"])
        opt.load_state_dict(data["optim"]["opt"])
        start_round, global_step = int(data["extra"]["round"]) + 1, int(data["extra"]["global_step"])
        episode = int(data["extra"]["episode"])
        checkpoint.restore_rng(data)
    run = Run(out_dir, "bc", cfg, global_step, progress)
    rounds = cfg.dagger_rounds + 1
    per_round = math.ceil(cfg.total_steps / rounds)
    seeds = np.random.SeedSequence(cfg.seed).generate_state(100_000)
    xs, ys = [], []
    pool = mp.get_context("spawn").Pool(cfg.n_envs) if cfg.subprocess else None
    try:
        for rnd in range(start_round, rounds):
            state = None if rnd == 0 else {k: v.clone() for k, v in actor.state_dict().items()}
            got = 0
            while got < per_round and global_step < cfg.total_steps:
                jobs = [(scenarios[(episode + j) % len(scenarios)], int(seeds[(episode + j) % len(seeds)]),
                         cfg.teacher, state, cfg.hidden, cfg.beta**rnd) for j in range(cfg.n_envs)]
                episode += len(jobs)
                results = pool.map(_episode, jobs) if pool else [_episode(j) for j in jobs]
                for x, y, m in results:
                    xs.append(torch.from_numpy(x))
                    ys.append(torch.from_numpy(y))
                    got += len(x)
                    global_step += len(x)
                    who = "teacher" if rnd == 0 else "student"
                    run.scalars({f"bc/{who}_{k}": m[k] for k in ("coverage_pct", "detection_accuracy_pct",
                                                                   "false_alarms_per_h", "drones_lost")}, global_step)
                    run.last_coverage = m["coverage_pct"]
                run.advance(global_step)
            mse = fit(actor, opt, torch.cat(xs), torch.cat(ys), cfg, gen)
            n_samples = sum(len(x) for x in xs)
            run.scalars({"losses/bc_mse": mse, "charts/action_std": actor.log_std.exp().mean().item(),
                         "bc/round": rnd, "bc/samples": n_samples}, global_step)
            run.bar.write(f"bc: round {rnd} fit on {n_samples:,} samples, mse {mse:.4f}, "
                          f"last coverage {run.last_coverage:.1f} %")
            checkpoint.save(ckpt_path, algo="mappo", config=asdict(cfg), spec=spec, models={"actor": actor},
                            optim={"opt": opt}, extra={"trainer": "bc", "round": rnd, "global_step": global_step,
                                                       "episode": episode, "stage": schedule.stages[-1].name})
            checkpoint.export_policy(ckpt_path, out_dir / f"policy_round{rnd}.pt")
            if global_step >= cfg.total_steps:
                break
        maybe_evaluate(run, MarlPolicy("mappo", actor, "bc"), scenarios[-1], global_step,
                       seed=cfg.seed + 10_000, eval_recorder=eval_recorder)
    finally:
        if pool is not None:
            pool.terminate()
        run.close()
    return checkpoint.export_policy(ckpt_path, run.policy_path)
