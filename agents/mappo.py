"""MAPPO (Yu et al., "The Surprising Effectiveness of PPO in Cooperative Multi-Agent Games", 2022).

    import dataclasses
    from agents import mappo, scaffold
    exp = dataclasses.replace(mappo.EXPERIMENT, total_steps=4_000_000)
    scaffold.train(mappo.Learner, exp, mappo.MAPPOConfig(), "runs/mappo")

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
  its later slots are masked out of every loss. Time limits are not deaths: at a
  truncation GAE bootstraps from V(final observation, final state).
* Rollouts from ``n_envs`` env copies of the batched twin, in worker processes or
  Ray actors (``agents.vec``, ``agents.ray_vec``); the run is deterministic given ``seed`` (all sampling uses
  the seeded torch generator in the learner, env seeds come from
  ``numpy.random.SeedSequence``).
* Run folder, resume, checkpoints, evaluation, curriculum and logs: ``agents.scaffold``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from agents import checkpoint
from agents.experiment import MAX_HIDDEN, ExperimentConfig, require
from agents.marl_policy import GaussianActor, MarlPolicy, mlp
from agents.ray_vec import make_vec
from twin import make_env

EXPERIMENT = ExperimentConfig(scenario="curriculum", total_steps=4_000_000, eval_every=500_000)
"""MAPPO's experiment defaults."""


@dataclass(frozen=True)
class MAPPOConfig:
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
    """roll out behind the flight shields of ``MarlPolicy`` (separation, geofence, obstacle floor): the
    env executes the shielded action, the learner keeps the sampled one (the shield is
    part of the environment it learns in, as it is when the policy flies)"""
    critic_warmup_steps: int = 0
    """agent-steps at the start of a run in which only the critic learns (the actor is held):
    a warm-started actor is not pushed around by a fresh critic's advantages"""

    def __post_init__(self):
        require(self, 1, "rollout_steps", "update_epochs", "minibatch_size")
        require(self, 1, "hidden", at_most=MAX_HIDDEN)
        require(self, 0, "lr", "ent_coef", "vf_coef", "max_grad_norm", "clip_coef", "critic_warmup_steps")
        require(self, 0, "gamma", "gae_lambda", at_most=1)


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


def gae(rew, values, last_val, term, trunc, boot, gamma: float, lam: float) -> torch.Tensor:
    """GAE(lambda) advantages over a rollout (T, E, N). A terminated slot ends with nothing to
    bootstrap; a truncated one ends with ``boot`` = V(final observation), not V(next episode)."""
    adv = torch.zeros_like(rew)
    lastgae = torch.zeros_like(last_val)
    for t in reversed(range(rew.shape[0])):
        ended = torch.maximum(term[t], trunc[t])
        nxt = last_val if t == rew.shape[0] - 1 else values[t + 1]
        delta = rew[t] + gamma * ((1.0 - ended) * nxt + trunc[t] * boot[t]) - values[t]
        lastgae = delta + gamma * lam * (1.0 - ended) * lastgae
        adv[t] = lastgae
    return adv


@dataclass
class Rollout:
    """One rollout's tensors, (T, E, N, ...)."""

    obs: torch.Tensor
    cin: torch.Tensor
    act: torch.Tensor
    logp: torch.Tensor
    val: torch.Tensor
    rew: torch.Tensor
    term: torch.Tensor
    trunc: torch.Tensor
    boot: torch.Tensor
    mask: torch.Tensor

    @classmethod
    def empty(cls, t: int, e: int, n: int, obs_dim: int, cin_dim: int) -> Rollout:
        z = torch.zeros
        return cls(z(t, e, n, obs_dim), z(t, e, n, cin_dim), z(t, e, n, 5), *(z(t, e, n) for _ in range(7)))


class Learner:
    """MAPPO's rollout and update; the scaffold (``agents.scaffold``) runs the rest."""

    name = algo = "mappo"
    Config = MAPPOConfig

    def __init__(self, exp: ExperimentConfig, cfg: MAPPOConfig, schedule):
        self.exp, self.cfg, self.rng = exp, cfg, None
        obs_cfg = schedule.stage.scenario.observation
        self.map_cells = obs_cfg.state_rows * obs_cfg.state_cols
        self.obs_dim = make_env(schedule.stage.scenario).obs_dim
        self.spec = {"obs_dim": self.obs_dim, "action": "box5"}
        self.actor = GaussianActor(self.obs_dim, 5, cfg.hidden, cfg.init_log_std)
        self.critic = Critic(self.obs_dim + self.map_cells + 2, cfg.hidden)
        self.params = list(self.actor.parameters()) + list(self.critic.parameters())
        self.opt = torch.optim.Adam(self.params, lr=cfg.lr, eps=1e-5)
        self.vnorm = ValueNorm()
        self.update = 0
        self.vec = None
        if cfg.init_actor:
            self._warm_start(cfg.init_actor)

    def _warm_start(self, path: str) -> None:
        warm = checkpoint.load(path)
        obs_dim = checkpoint.spec_value(path, warm, "spec", "obs_dim")
        if warm["algo"] != "mappo" or obs_dim != self.obs_dim:
            raise checkpoint.CheckpointError(f"{path}: a {warm['algo']} actor for obs_dim={obs_dim}, "
                                             f"not a mappo actor for obs_dim={self.obs_dim}")
        checkpoint.load_state(self.actor, warm["models"], path, "actor")

    def modules(self) -> dict:
        return {"actor": self.actor, "critic": self.critic}

    def optimizers(self) -> dict:
        return {"opt": self.opt}

    def state_dict(self) -> dict:
        return {"value_norm": self.vnorm.state_dict(), "update": self.update}

    def load_state_dict(self, d: dict) -> None:
        self.vnorm.load_state_dict(d["value_norm"])
        self.update = int(d["update"])

    def policy(self) -> MarlPolicy:
        return MarlPolicy("mappo", self.actor, "mappo")

    def start(self, scenario) -> None:
        self.vec = make_vec(self.exp, scenario, seed=self.exp.worker_seed(self.update))
        self.cur = self.vec.reset()
        self.shields = None
        if self.cfg.shield:  # one per scenario: each reads its static map
            maps = scenario if isinstance(scenario, list) else [scenario]
            shields = [MarlPolicy("mappo", self.actor, "shield") for _ in maps]
            for sh, sc in zip(shields, maps, strict=True):
                sh.reset(make_env(sc, seed=0))
            self.shields = shields if isinstance(scenario, list) else shields * self.vec.n_envs
            self.actor.train()

    def stop(self) -> None:
        if self.vec is not None:
            self.vec.close()
            self.vec = None

    def _value_in(self, obs_np, state_np) -> torch.Tensor:
        return critic_input(torch.from_numpy(obs_np), torch.from_numpy(state_np), self.map_cells)

    def collect(self, run) -> tuple[Rollout, int]:
        """``rollout_steps`` joint steps of every env copy; returns the rollout and its agent-steps."""
        E, N, T = self.vec.n_envs, self.vec.n_agents, self.cfg.rollout_steps
        b = Rollout.empty(T, E, N, self.obs_dim, self.obs_dim + self.map_cells + 2)
        n_new = 0
        for t in range(T):
            obs_np, alive_np, state_np = self.cur
            obs = torch.from_numpy(obs_np)
            cin = self._value_in(obs_np, state_np)
            with torch.no_grad():
                dist = self.actor.dist(obs.reshape(E * N, -1))
                act = dist.sample()
                b.logp[t], b.val[t] = dist.log_prob(act).sum(-1).reshape(E, N), self.critic(cin)
            b.obs[t], b.cin[t], b.act[t] = obs, cin, act.reshape(E, N, 5)
            b.mask[t] = torch.from_numpy(alive_np.astype(np.float32))
            n_new += int(alive_np.sum())
            env_act = act.clamp(-1, 1).reshape(E, N, 5).numpy()
            if self.shields is not None:
                env_act = np.stack([sh.shield(obs_np[e], env_act[e]) for e, sh in enumerate(self.shields)])
            st = self.vec.step(env_act)
            b.rew[t] = torch.from_numpy(st.reward)
            b.term[t] = torch.from_numpy(st.terminated.astype(np.float32))
            b.trunc[t] = torch.from_numpy(st.truncated.astype(np.float32))
            if st.truncated.any():
                with torch.no_grad():
                    b.boot[t] = self.vnorm.denormalize(self.critic(self._value_in(st.next_obs, st.next_state)))
            self.cur = (st.obs, st.alive, st.state)
            for info in st.infos:
                if "episode" in info:
                    run.episode(info, N, run.global_step + n_new)
        return b, n_new

    def iterate(self, run) -> int:
        cfg = self.cfg
        if cfg.anneal_lr:
            self.opt.param_groups[0]["lr"] = cfg.lr * max(0.0, 1.0 - run.global_step / self.exp.total_steps)
        b, n_new = self.collect(run)
        self.update += 1
        with torch.no_grad():
            last_val = self.vnorm.denormalize(self.critic(self._value_in(self.cur[0], self.cur[2])))
            values = self.vnorm.denormalize(b.val)
            adv = gae(b.rew, values, last_val, b.term, b.trunc, b.boot, cfg.gamma, cfg.gae_lambda)
            returns = adv + values
        m = b.mask.reshape(-1) > 0
        flat = [x.reshape(-1, *x.shape[3:])[m] for x in (b.obs, b.cin, b.act, b.logp, adv, returns)]
        self.vnorm.update(flat[-1])
        flat[-1] = self.vnorm.normalize(flat[-1])
        s = self.learn(*flat, actor_on=run.global_step + n_new > cfg.critic_warmup_steps)
        run.log({"losses/policy": s[0], "losses/value": s[1], "losses/entropy": s[2], "losses/clipfrac": s[3],
                 "charts/action_std": self.actor.log_std.exp().mean().item(),
                 "charts/lr": self.opt.param_groups[0]["lr"]}, run.global_step + n_new)
        return n_new

    def learn(self, obs, cin, act, logp, adv, ret, actor_on: bool) -> np.ndarray:
        """PPO epochs over the flattened rollout; mean (policy, value, entropy, clipfrac) losses."""
        cfg, n, stats = self.cfg, len(obs), []
        for _ in range(cfg.update_epochs):
            perm = torch.randperm(n)
            for s in range(0, n, cfg.minibatch_size):
                idx = perm[s : s + cfg.minibatch_size]
                if len(idx) < 2:  # a 1-sample remainder has no advantage std (NaN)
                    continue
                dist = self.actor.dist(obs[idx])
                ratio = (dist.log_prob(act[idx]).sum(-1) - logp[idx]).exp()
                a = (adv[idx] - adv[idx].mean()) / (adv[idx].std() + 1e-8)
                pg_loss = torch.max(-a * ratio, -a * ratio.clamp(1 - cfg.clip_coef, 1 + cfg.clip_coef)).mean()
                v_loss = 0.5 * ((self.critic(cin[idx]) - ret[idx]) ** 2).mean()
                entropy = dist.entropy().sum(-1).mean()
                loss = cfg.vf_coef * v_loss + ((pg_loss - cfg.ent_coef * entropy) if actor_on else 0.0)
                self.opt.zero_grad()
                loss.backward()
                nn.utils.clip_grad_norm_(self.params, cfg.max_grad_norm)
                self.opt.step()
                clipfrac = ((ratio.detach() - 1).abs() > cfg.clip_coef).float().mean()
                stats.append((pg_loss.item(), v_loss.item(), entropy.item(), clipfrac.item()))
        return np.mean(stats, axis=0) if stats else np.full(4, np.nan)
