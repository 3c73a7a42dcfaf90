"""MADDPG (Lowe et al., "Multi-Agent Actor-Critic for Mixed Cooperative-Competitive Environments", 2017).

    from agents import maddpg, scaffold
    scaffold.train(maddpg.Learner, maddpg.EXPERIMENT, maddpg.MADDPGConfig(), "runs/maddpg")

* Deterministic tanh actor shared by all drones, acting on its own observation;
  Gaussian exploration noise during training.
* Centralized critic Q(o_i, a_i, neighbours): besides the drone's own observation
  and action it sees its ``k_neighbors`` nearest live drones (true relative
  position and velocity from ``env.state()``, and their actions), so its size is
  independent of the swarm size and it scales past a handful of drones.
* Replay buffer of joint steps (every drone's observation, action, reward,
  neighbour indices); minibatches sample (step, live drone) pairs. Target
  actor and critic with Polyak averaging; the target uses the target actor's
  actions for the neighbours' next observations.
* Death masking: lost drones end with a terminal transition and are never
  sampled afterwards. Time limits are not deaths: the target bootstraps from the
  real final observation (CleanRL's ``real_next_obs``) and is masked by
  ``terminated`` only. Deterministic given ``seed``.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from agents.experiment import MAX_HIDDEN, ExperimentConfig, require
from agents.marl_policy import DeterministicActor, MarlPolicy, mlp, polyak
from agents.ray_vec import make_vec
from twin import make_env

EXPERIMENT = ExperimentConfig(scenario="normal", total_steps=1_000_000)
"""MADDPG's experiment defaults (a curriculum works too: the buffer restarts when the swarm size changes)."""


@dataclass(frozen=True)
class MADDPGConfig:
    buffer_steps: int = 5_000
    """joint env steps kept in the replay buffer (times n_envs x n_drones agent samples)"""
    batch_size: int = 512
    """(step, drone) samples per gradient step"""
    learning_starts: int = 200
    """joint steps collected before the first update"""
    train_every: int = 4
    """joint steps between update rounds"""
    gradient_steps: int = 4
    """gradient steps per update round"""
    actor_lr: float = 1e-3
    """actor Adam learning rate"""
    critic_lr: float = 1e-3
    """critic Adam learning rate"""
    gamma: float = 0.95
    """discount per control step"""
    tau: float = 0.01
    """Polyak factor of the target networks"""
    noise_std: float = 0.3
    """std of the Gaussian exploration noise on each action dim"""
    k_neighbors: int = 3
    """nearest live drones the critic sees"""
    hidden: int = 128
    """units in each of the two hidden layers"""

    def __post_init__(self):
        require(self, 1, "buffer_steps", "batch_size", "train_every", "gradient_steps", "k_neighbors")
        require(self, 1, "hidden", at_most=MAX_HIDDEN)
        require(self, 0, "learning_starts", "actor_lr", "critic_lr", "noise_std")
        require(self, 0, "gamma", "tau", at_most=1)


NBR_FEAT = 4 + 5 + 1  # relative position, velocity, action, present flag


class Critic(nn.Module):
    def __init__(self, obs_dim: int, k: int, hidden: int):
        super().__init__()
        self.net = mlp(obs_dim + 5 + k * NBR_FEAT, hidden, 1)

    def forward(self, obs, act, nbr_kin, nbr_act, nbr_ok):
        nb = torch.cat([nbr_kin, nbr_act, nbr_ok[..., None]], dim=-1) * nbr_ok[..., None]
        return self.net(torch.cat([obs, act, nb.flatten(1)], dim=-1)).squeeze(-1)


def kinematics(state: np.ndarray, n: int, map_cells: int) -> tuple[np.ndarray, np.ndarray]:
    """Per-drone (x, y, vx, vy) and alive flag from ``env.state()`` rows, shape (E, N, 4), (E, N)."""
    per = state[:, map_cells : map_cells + 7 * n].reshape(state.shape[0], n, 7)
    return per[..., :4].astype(np.float32), per[..., 6] > 0


def nearest(kin: np.ndarray, alive: np.ndarray, k: int) -> np.ndarray:
    """(E, N, k) indices of each drone's k nearest live peers, -1 where fewer exist."""
    e, n = alive.shape
    d = np.linalg.norm(kin[:, :, None, :2] - kin[:, None, :, :2], axis=-1)
    d[:, np.arange(n), np.arange(n)] = np.inf
    d = np.where(alive[:, None, :], d, np.inf)
    kk = min(k, n - 1)
    idx = np.argsort(d, axis=-1, kind="stable")[..., :kk]
    ok = np.isfinite(np.take_along_axis(d, idx, axis=-1))
    out = np.full((e, n, k), -1, dtype=np.int64)
    out[..., :kk] = np.where(ok, idx, -1)
    return out


class Replay:
    """Ring buffer of joint steps for one swarm size. ``terminated`` (not ``truncated``) masks the
    bootstrap; ``next_obs``/``next_kin`` are the real observation after the step."""

    def __init__(self, cap: int, n_envs: int, n: int, obs_dim: int, k: int):
        shp = (cap, n_envs, n)
        self.obs = np.zeros((*shp, obs_dim), np.float32)
        self.next_obs = np.zeros((*shp, obs_dim), np.float32)
        self.act = np.zeros((*shp, 5), np.float32)
        self.kin = np.zeros((*shp, 4), np.float32)
        self.next_kin = np.zeros((*shp, 4), np.float32)
        self.nbr = np.zeros((*shp, k), np.int64)
        self.next_nbr = np.zeros((*shp, k), np.int64)
        self.alive = np.zeros(shp, bool)
        self.rew = np.zeros(shp, np.float32)
        self.terminated = np.zeros(shp, np.float32)
        # each step's n_live live (copy, drone) pairs, as flat indices copy * n + drone in ascending order
        self.live, self.n_live = np.zeros((cap, n_envs * n), np.int64), np.zeros(cap, np.int64)
        self.cap, self.pos, self.full = cap, 0, False

    def add(self, **arrays) -> None:
        for k, v in arrays.items():
            getattr(self, k)[self.pos] = v
        flat = np.flatnonzero(self.alive[self.pos])
        self.live[self.pos, : len(flat)] = flat
        self.n_live[self.pos] = len(flat)
        self.pos = (self.pos + 1) % self.cap
        self.full = self.full or self.pos == 0

    def sample(self, rng: np.random.Generator, batch: int):
        """``batch`` (step, copy, drone) samples, uniform over the stored live pairs: the j-th pair in
        (step, copy, drone) order, as ``np.argwhere(alive)`` lists them, located from the per-step counts."""
        size = self.cap if self.full else self.pos
        ends = np.cumsum(self.n_live[:size])
        j = rng.integers(0, int(ends[-1]), batch)
        s = np.searchsorted(ends, j, side="right")
        e, i = np.divmod(self.live[s, j - ends[s] + self.n_live[s]], self.alive.shape[2])
        return s, e, i

    def neighbours(self, s, e, i, nbr, kin) -> tuple[torch.Tensor, ...]:
        """For samples (s, e, i): their neighbours' relative kinematics, index (-1 -> row 0) and present flag."""
        idx = nbr[s, e, i]
        rows = kin[s[:, None], e[:, None], np.maximum(idx, 0)]
        own = kin[s, e, i][:, None]
        rel = np.concatenate([rows[..., :2] - own[..., :2], rows[..., 2:]], -1)
        return torch.from_numpy(rel), idx, torch.from_numpy((idx >= 0).astype(np.float32))


class Learner:
    """MADDPG's collection and update; the scaffold (``agents.scaffold``) runs the rest."""

    name = algo = "maddpg"
    Config = MADDPGConfig

    def __init__(self, exp: ExperimentConfig, cfg: MADDPGConfig, schedule):
        self.exp, self.cfg = exp, cfg
        self.rng = np.random.default_rng(exp.seed)
        sc0 = schedule.stage.scenario
        self.map_cells = sc0.observation.state_rows * sc0.observation.state_cols
        self.obs_dim = make_env(sc0).obs_dim
        self.spec = {"obs_dim": self.obs_dim, "action": "box5"}
        self.actor = DeterministicActor(self.obs_dim, 5, cfg.hidden)
        self.critic = Critic(self.obs_dim, cfg.k_neighbors, cfg.hidden)
        self.actor_t, self.critic_t = copy.deepcopy(self.actor), copy.deepcopy(self.critic)
        self.opt_a = torch.optim.Adam(self.actor.parameters(), lr=cfg.actor_lr)
        self.opt_c = torch.optim.Adam(self.critic.parameters(), lr=cfg.critic_lr)
        self.joint_steps = 0
        self.vec = self.n = self.buf = None

    def modules(self) -> dict:
        return {"actor": self.actor, "critic": self.critic, "actor_target": self.actor_t,
                "critic_target": self.critic_t}

    def optimizers(self) -> dict:
        return {"actor": self.opt_a, "critic": self.opt_c}

    def state_dict(self) -> dict:
        return {"joint_steps": self.joint_steps}

    def load_state_dict(self, d: dict) -> None:
        self.joint_steps = int(d["joint_steps"])

    def policy(self) -> MarlPolicy:
        return MarlPolicy("maddpg", self.actor, "maddpg")

    def start(self, scenario) -> None:
        self.vec = make_vec(self.exp, scenario, seed=self.exp.worker_seed(self.joint_steps))
        if self.n != self.vec.n_agents:  # a new swarm size (curriculum stage): a new buffer
            self.n = self.vec.n_agents
            self.buf = Replay(self.cfg.buffer_steps, self.vec.n_envs, self.n, self.obs_dim, self.cfg.k_neighbors)
        obs, alive, state = self.vec.reset()
        kin, _ = kinematics(state, self.n, self.map_cells)
        self.cur = (obs, alive, kin, nearest(kin, alive, self.cfg.k_neighbors))
        self.collected = 0

    def stop(self) -> None:
        if self.vec is not None:
            self.vec.close()
            self.vec = None

    def iterate(self, run) -> int:
        """One joint step of every env copy, then an update round when due."""
        cfg, k = self.cfg, self.cfg.k_neighbors
        obs, alive, kin, nbr = self.cur
        with torch.no_grad():
            a = self.actor(torch.from_numpy(obs).reshape(-1, self.obs_dim)).numpy().reshape(self.vec.n_envs, self.n, 5)
        a = np.clip(a + self.rng.normal(0.0, cfg.noise_std, a.shape), -1, 1).astype(np.float32)
        st = self.vec.step(a)
        next_kin, _ = kinematics(st.next_state, self.n, self.map_cells)
        next_nbr = nearest(next_kin, st.next_alive, k)
        self.buf.add(obs=obs, next_obs=st.next_obs, act=a, kin=kin, next_kin=next_kin, nbr=nbr,
                     next_nbr=next_nbr, alive=alive, rew=st.reward, terminated=st.terminated.astype(np.float32))
        if any(st.infos):  # an episode ended and its copy reset: the next step starts from the reset state
            next_kin, _ = kinematics(st.state, self.n, self.map_cells)
            next_nbr = nearest(next_kin, st.alive, k)
        self.cur = (st.obs, st.alive, next_kin, next_nbr)
        n_new = int(alive.sum())
        self.joint_steps += 1
        self.collected += 1
        for info in st.infos:
            if "episode" in info:
                run.episode(info, self.n, run.global_step + n_new)
        if self.collected >= cfg.learning_starts and self.joint_steps % cfg.train_every == 0:
            losses = np.mean([self.learn() for _ in range(cfg.gradient_steps)], axis=0)
            run.log({"losses/critic": losses[0], "losses/actor": losses[1]}, run.global_step + n_new)
        return n_new

    @torch.no_grad()
    def td_target(self, rew, terminated, next_obs, nnb_kin, nnb_obs, nnb_ok) -> torch.Tensor:
        """r + gamma * (1 - terminated) * Q'(o', mu'(o'), neighbours'): a time limit (truncated,
        not terminated) still bootstraps from the real next observation."""
        b, k = len(rew), self.cfg.k_neighbors
        nnb_act = self.actor_t(nnb_obs.reshape(b * k, -1)).reshape(b, k, 5)
        q_next = self.critic_t(next_obs, self.actor_t(next_obs), nnb_kin, nnb_act, nnb_ok)
        return rew + self.cfg.gamma * (1 - terminated) * q_next

    def learn(self) -> tuple[float, float]:
        cfg, buf = self.cfg, self.buf
        s, e, i = buf.sample(self.rng, cfg.batch_size)
        obs, act = torch.from_numpy(buf.obs[s, e, i]), torch.from_numpy(buf.act[s, e, i])
        rew, term = torch.from_numpy(buf.rew[s, e, i]), torch.from_numpy(buf.terminated[s, e, i])
        next_obs = torch.from_numpy(buf.next_obs[s, e, i])
        nb_kin, nb, ok = buf.neighbours(s, e, i, buf.nbr, buf.kin)
        nnb_kin, nnb, nok = buf.neighbours(s, e, i, buf.next_nbr, buf.next_kin)
        nb_act = torch.from_numpy(buf.act[s[:, None], e[:, None], np.maximum(nb, 0)])
        nnb_obs = torch.from_numpy(buf.next_obs[s[:, None], e[:, None], np.maximum(nnb, 0)])
        target = self.td_target(rew, term, next_obs, nnb_kin, nnb_obs, nok)
        c_loss = ((self.critic(obs, act, nb_kin, nb_act, ok) - target) ** 2).mean()
        self.opt_c.zero_grad()
        c_loss.backward()
        nn.utils.clip_grad_norm_(self.critic.parameters(), 10.0)
        self.opt_c.step()
        a_loss = -self.critic(obs, self.actor(obs), nb_kin, nb_act, ok).mean()
        self.opt_a.zero_grad()
        a_loss.backward()
        nn.utils.clip_grad_norm_(self.actor.parameters(), 10.0)
        self.opt_a.step()
        polyak(self.actor, self.actor_t, cfg.tau)
        polyak(self.critic, self.critic_t, cfg.tau)
        return c_loss.item(), a_loss.item()
