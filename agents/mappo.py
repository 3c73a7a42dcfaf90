"""MAPPO (Yu et al., "The Surprising Effectiveness of PPO in Cooperative Multi-Agent Games", 2022).

    from agents.mappo import MAPPOConfig, train
    train(MAPPOConfig(scenario="curriculum", total_steps=4_000_000), "runs/mappo")

* One actor shared by all drones (parameter sharing); the agent index and
  alive fraction in each observation are its role features. Actions are a
  diagonal Gaussian, clipped to [-1, 1] before they reach the env.
* Centralized value function V(o_i, s_global): the drone's own observation plus
  the swarm-size independent part of ``env.state()`` (the coarse truth coverage
  map, episode time, alive fraction), so the same critic carries across
  curriculum stages with different swarm sizes.
* Value normalization (running mean/variance of the returns), GAE(lambda), PPO
  clipped surrogate, advantage normalization, gradient clipping.
* Death masking: a lost drone's trajectory ends with a terminal transition and
  its later slots are masked out of every loss.
* Rollouts from ``n_envs`` env copies, each in its own subprocess
  (``agents.vec``); the run is deterministic given ``seed`` (all sampling uses
  the seeded torch generator in the learner, env seeds come from
  ``numpy.random.SeedSequence``).
* Curriculum stages, checkpoints and logs: ``agents.curriculum``,
  ``agents.checkpoint``, ``agents.trainer``.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import nn

from agents import checkpoint
from agents.curriculum import Schedule
from agents.marl_policy import GaussianActor, MarlPolicy, mlp
from agents.trainer import Run, maybe_evaluate, scenario_overrides
from agents.vec import VecEnv
from twin import make_env


@dataclass
class MAPPOConfig:
    scenario: str = "curriculum"
    """built-in scenario, TOML path, or ``curriculum`` (or a curriculum TOML)"""
    total_steps: int = 4_000_000
    """agent-steps to train for (one drone acting once is one step)"""
    seed: int = 0
    """seeds torch, the env seeds and the evaluation episodes"""
    n_drones: int | None = None
    """override every stage's swarm size (None: keep the scenario's)"""
    episode_steps: int | None = None
    """override every stage's episode length in control steps (None: keep)"""
    overrides: dict = field(default_factory=dict)
    """further dotted-key scenario overrides for every stage, e.g. {"map.length_m": 1000.0}"""
    n_envs: int = 2
    """env copies collecting rollouts in parallel"""
    subprocess: bool = True
    """run each env copy in its own process (False: inline, for tests)"""
    rollout_steps: int = 128
    """control steps per env copy between updates"""
    lr: float = 3e-4
    """Adam learning rate for actor and critic"""
    anneal_lr: bool = False
    """linearly decay the learning rate to 0 over total_steps"""
    gamma: float = 0.99
    """discount per control step"""
    gae_lambda: float = 0.95
    """GAE lambda"""
    update_epochs: int = 4
    """passes over each rollout"""
    minibatch_size: int = 2048
    """agent-samples per gradient step"""
    clip_coef: float = 0.2
    """PPO ratio clipping"""
    ent_coef: float = 0.0
    """entropy bonus"""
    vf_coef: float = 0.5
    """value loss weight"""
    max_grad_norm: float = 0.5
    """global gradient norm clip"""
    hidden: int = 128
    """units in each of the two hidden layers (actor and critic)"""
    init_log_std: float = -0.5
    """initial log standard deviation of the action Gaussian"""
    init_actor: str = ""
    """warm start: a MAPPO ``policy.pt`` or checkpoint whose actor (and its std) this run
    starts from; the critic starts fresh. Empty: a fresh actor"""
    shield: bool = False
    """roll out behind the flight shields of ``MarlPolicy`` (separation and geofence): the
    env executes the shielded action, the learner keeps the sampled one (the shield is
    part of the environment it learns in, as it is when the policy flies)"""
    critic_warmup_steps: int = 0
    """agent-steps at the start of a run in which only the critic learns (the actor is held):
    a warm-started actor is not pushed around by a fresh critic's advantages"""
    stage_budget: int = 0
    """curriculum: agent-steps after which a stage is promoted anyway (0: only by its metric)"""
    curriculum_stages: int = 0
    """curriculum: use only its first K stages (0: all)"""
    eval_every: int = 500_000
    """agent-steps between deterministic evaluation episodes (0: none)"""
    checkpoint_every: int = 250_000
    """agent-steps between checkpoints (``checkpoints/last.pt``)"""


class Critic(nn.Module):
    def __init__(self, n_in: int, hidden: int):
        super().__init__()
        self.net = mlp(n_in, hidden, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x).squeeze(-1)


class ValueNorm:
    """Running mean and variance of the value targets (the critic predicts normalized values)."""

    def __init__(self):
        self.mean, self.var, self.count = 0.0, 1.0, 1e-4

    def update(self, x: torch.Tensor) -> None:
        m, v, n = float(x.mean()), float(x.var(unbiased=False)), x.numel()
        tot = self.count + n
        delta = m - self.mean
        self.mean += delta * n / tot
        self.var = (self.var * self.count + v * n + delta**2 * self.count * n / tot) / tot
        self.count = tot

    def normalize(self, x):
        return (x - self.mean) / math.sqrt(self.var + 1e-8)

    def denormalize(self, x):
        return x * math.sqrt(self.var + 1e-8) + self.mean

    def state_dict(self) -> dict:
        return {"mean": self.mean, "var": self.var, "count": self.count}

    def load_state_dict(self, d: dict) -> None:
        self.mean, self.var, self.count = float(d["mean"]), float(d["var"]), float(d["count"])


def critic_input(obs: torch.Tensor, state: torch.Tensor, map_cells: int) -> torch.Tensor:
    """(E, N, obs) + (E, S) -> (E, N, obs + map_cells + 2): own obs, coverage map, time, alive fraction."""
    glob = torch.cat([state[:, :map_cells], state[:, -2:]], dim=-1)
    return torch.cat([obs, glob[:, None, :].expand(-1, obs.shape[1], -1)], dim=-1)


def train(cfg: MAPPOConfig, out_dir: Path | str, resume: bool = False, progress: bool = True,
          eval_recorder=None) -> Path:
    """Train; write checkpoints, TensorBoard logs and ``policy.pt`` under ``out_dir``; return policy.pt."""
    torch.set_num_threads(1)
    torch.manual_seed(cfg.seed)
    schedule = Schedule.from_arg(cfg.scenario, cfg.stage_budget, cfg.curriculum_stages, **scenario_overrides(cfg))
    sc0 = schedule.stage.scenario
    obs_cfg = sc0.observation
    map_cells = obs_cfg.state_rows * obs_cfg.state_cols
    obs_dim = make_env(sc0).obs_dim
    spec = {"obs_dim": obs_dim, "action": "box5"}
    actor = GaussianActor(obs_dim, 5, cfg.hidden, cfg.init_log_std)
    critic = Critic(obs_dim + map_cells + 2, cfg.hidden)
    params = list(actor.parameters()) + list(critic.parameters())
    opt = torch.optim.Adam(params, lr=cfg.lr, eps=1e-5)
    vnorm = ValueNorm()
    global_step, update = 0, 0
    out_dir = Path(out_dir)
    ckpt_path = out_dir / "checkpoints" / "last.pt"
    if cfg.init_actor and not resume:
        warm = checkpoint.load(cfg.init_actor)
        if warm["algo"] != "mappo" or int(warm["spec"]["obs_dim"]) != obs_dim:
            raise checkpoint.CheckpointError(f"{cfg.init_actor}: a {warm['algo']} actor for obs_dim="
                                             f"{warm['spec']['obs_dim']}, not a mappo actor for obs_dim={obs_dim}")
        actor.load_state_dict(warm["models"]["actor"])
    if resume:
        data = checkpoint.load(ckpt_path)
        if data["algo"] != "mappo":
            raise checkpoint.CheckpointError(f"{ckpt_path}: a {data['algo']} run, not mappo")
        if data["spec"] != spec:
            raise checkpoint.CheckpointError(f"{ckpt_path}: trained for {data['spec']}, this env is {spec}")
        actor.load_state_dict(data["models"]["actor"])
        critic.load_state_dict(data["models"]["critic"])
        opt.load_state_dict(data["optim"]["opt"])
        vnorm.load_state_dict(data["extra"]["value_norm"])
        schedule.load_state_dict(data["extra"]["schedule"])
        global_step, update = int(data["extra"]["global_step"]), int(data["extra"]["update"])
        checkpoint.restore_rng(data)
    run = Run(out_dir, "mappo", cfg, global_step, progress)
    next_eval = (global_step // cfg.eval_every + 1) * cfg.eval_every if cfg.eval_every else math.inf
    next_ckpt = (global_step // cfg.checkpoint_every + 1) * cfg.checkpoint_every if cfg.checkpoint_every else math.inf

    def save(path):
        return checkpoint.save(path, algo="mappo", config=asdict(cfg), spec=spec,
                               models={"actor": actor, "critic": critic}, optim={"opt": opt},
                               extra={"value_norm": vnorm.state_dict(), "schedule": schedule.state_dict(),
                                      "global_step": global_step, "update": update, "stage": schedule.stage.name})

    vec = None
    try:
        while global_step < cfg.total_steps:
            if vec is None:
                vec = VecEnv(schedule.stage.scenario, cfg.n_envs, seed=cfg.seed * 1_000_003 + update,
                             subprocess=cfg.subprocess)
                obs_np, alive_np, state_np = vec.reset()
                shield = None
                if cfg.shield:
                    shield = MarlPolicy("mappo", actor, "shield")
                    shield.reset(make_env(schedule.stage.scenario, seed=0))  # reads the static map
                    actor.train()
                E, N, T = vec.n_envs, vec.n_agents, cfg.rollout_steps
                b_obs = torch.zeros(T, E, N, obs_dim)
                b_cin = torch.zeros(T, E, N, obs_dim + map_cells + 2)
                b_act = torch.zeros(T, E, N, 5)
                b_logp = torch.zeros(T, E, N)
                b_val = torch.zeros(T, E, N)
                b_rew = torch.zeros(T, E, N)
                b_done = torch.zeros(T, E, N)
                b_mask = torch.zeros(T, E, N)
            if cfg.anneal_lr:
                opt.param_groups[0]["lr"] = cfg.lr * max(0.0, 1.0 - global_step / cfg.total_steps)
            n_new = 0
            for t in range(T):
                obs = torch.from_numpy(obs_np)
                cin = critic_input(obs, torch.from_numpy(state_np), map_cells)
                with torch.no_grad():
                    dist = actor.dist(obs.reshape(E * N, -1))
                    act = dist.sample()
                    logp = dist.log_prob(act).sum(-1)
                    val = critic(cin)
                b_obs[t], b_cin[t], b_act[t] = obs, cin, act.reshape(E, N, 5)
                b_logp[t], b_val[t] = logp.reshape(E, N), val
                b_mask[t] = torch.from_numpy(alive_np.astype(np.float32))
                n_new += int(alive_np.sum())
                env_act = act.clamp(-1, 1).reshape(E, N, 5).numpy()
                if shield is not None:
                    env_act = np.stack([shield.shield(obs_np[e], env_act[e]) for e in range(E)])
                obs_np, alive_np, state_np, rew, done, infos = vec.step(env_act)
                b_rew[t] = torch.from_numpy(rew)
                b_done[t] = torch.from_numpy(done.astype(np.float32))
                for info in infos:
                    if "episode" in info:
                        run.episode(info, N, global_step + n_new)
                        schedule.record(info["episode"])
            global_step += n_new
            schedule.add_steps(n_new)
            update += 1
            # GAE on denormalized values
            with torch.no_grad():
                last_val = vnorm.denormalize(critic(critic_input(torch.from_numpy(obs_np), torch.from_numpy(state_np), map_cells)))
                values = vnorm.denormalize(b_val)
                adv = torch.zeros_like(b_rew)
                lastgae = torch.zeros(E, N)
                for t in reversed(range(T)):
                    nxt = last_val if t == T - 1 else values[t + 1]
                    nonterm = 1.0 - b_done[t]
                    delta = b_rew[t] + cfg.gamma * nxt * nonterm - values[t]
                    lastgae = delta + cfg.gamma * cfg.gae_lambda * nonterm * lastgae
                    adv[t] = lastgae
                returns = adv + values
            m = b_mask.reshape(-1) > 0
            f_obs, f_cin, f_act = b_obs.reshape(-1, obs_dim)[m], b_cin.reshape(-1, b_cin.shape[-1])[m], b_act.reshape(-1, 5)[m]
            f_logp, f_adv, f_ret = b_logp.reshape(-1)[m], adv.reshape(-1)[m], returns.reshape(-1)[m]
            vnorm.update(f_ret)
            f_ret_n = vnorm.normalize(f_ret)
            n = f_obs.shape[0]
            stats = []
            for _ in range(cfg.update_epochs):
                perm = torch.randperm(n)
                for s in range(0, n, cfg.minibatch_size):
                    idx = perm[s : s + cfg.minibatch_size]
                    if len(idx) < 2:  # a 1-sample remainder has no advantage std (NaN)
                        continue
                    dist = actor.dist(f_obs[idx])
                    new_logp = dist.log_prob(f_act[idx]).sum(-1)
                    ratio = (new_logp - f_logp[idx]).exp()
                    a = f_adv[idx]
                    a = (a - a.mean()) / (a.std() + 1e-8)
                    pg_loss = torch.max(-a * ratio, -a * ratio.clamp(1 - cfg.clip_coef, 1 + cfg.clip_coef)).mean()
                    v_loss = 0.5 * ((critic(f_cin[idx]) - f_ret_n[idx]) ** 2).mean()
                    entropy = dist.entropy().sum(-1).mean()
                    loss = cfg.vf_coef * v_loss
                    if global_step > cfg.critic_warmup_steps:
                        loss = loss + pg_loss - cfg.ent_coef * entropy
                    opt.zero_grad()
                    loss.backward()
                    nn.utils.clip_grad_norm_(params, cfg.max_grad_norm)
                    opt.step()
                    with torch.no_grad():
                        clipfrac = ((ratio - 1).abs() > cfg.clip_coef).float().mean()
                    stats.append((pg_loss.item(), v_loss.item(), entropy.item(), clipfrac.item()))
            s = np.mean(stats, axis=0)
            run.scalars({"losses/policy": s[0], "losses/value": s[1], "losses/entropy": s[2], "losses/clipfrac": s[3],
                         "charts/action_std": actor.log_std.exp().mean().item(), "charts/lr": opt.param_groups[0]["lr"],
                         "curriculum/stage": schedule.index}, global_step)
            run.advance(global_step)
            reason = schedule.maybe_promote(global_step)
            if reason:
                run.bar.write(f"curriculum: promoted to stage {schedule.index} '{schedule.stage.name}' "
                              f"by {reason} at step {global_step}")
                vec.close()
                vec = None
            if global_step >= next_eval:
                next_eval += cfg.eval_every
                maybe_evaluate(run, MarlPolicy("mappo", actor, "mappo"), schedule.stage.scenario, global_step,
                               seed=cfg.seed + 10_000, eval_recorder=eval_recorder)
                actor.train()
            if global_step >= next_ckpt:
                next_ckpt += cfg.checkpoint_every
                save(ckpt_path)
    finally:
        if vec is not None:
            vec.close()
        run.close()
    save(ckpt_path)
    return checkpoint.export_policy(ckpt_path, run.policy_path)
