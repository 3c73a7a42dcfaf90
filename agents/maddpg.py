"""MADDPG (Lowe et al., "Multi-Agent Actor-Critic for Mixed Cooperative-Competitive Environments", 2017).

    from agents.maddpg import MADDPGConfig, train
    train(MADDPGConfig(scenario="normal", total_steps=500_000), "runs/maddpg")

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
  sampled afterwards. Deterministic given ``seed``.
"""

from __future__ import annotations

import copy
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import nn

from agents import checkpoint
from agents.curriculum import Schedule
from agents.marl_policy import DeterministicActor, MarlPolicy, mlp
from agents.trainer import Run, maybe_evaluate, scenario_overrides
from agents.vec import VecEnv
from twin import make_env


@dataclass
class MADDPGConfig:
    scenario: str = "normal"
    """built-in scenario, TOML path, or a curriculum (the buffer restarts when the swarm size changes)"""
    total_steps: int = 1_000_000
    """agent-steps to train for (one drone acting once is one step)"""
    seed: int = 0
    """seeds torch, the exploration noise, the replay sampling and the env seeds"""
    n_drones: int | None = None
    """override every stage's swarm size (None: keep the scenario's)"""
    episode_steps: int | None = None
    """override every stage's episode length in control steps (None: keep)"""
    overrides: dict = field(default_factory=dict)
    """further dotted-key scenario overrides for every stage"""
    n_envs: int = 2
    """env copies collecting experience in parallel"""
    subprocess: bool = True
    """run each env copy in its own process (False: inline, for tests)"""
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
    stage_budget: int = 0
    """curriculum: agent-steps after which a stage is promoted anyway (0: only by its metric)"""
    curriculum_stages: int = 0
    """curriculum: use only its first K stages (0: all)"""
    eval_every: int = 250_000
    """agent-steps between deterministic evaluation episodes (0: none)"""
    checkpoint_every: int = 250_000
    """agent-steps between checkpoints"""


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
    """Ring buffer of joint steps for one swarm size."""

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
        self.done = np.zeros(shp, np.float32)
        self.cap, self.pos, self.full = cap, 0, False

    def add(self, **arrays) -> None:
        for k, v in arrays.items():
            getattr(self, k)[self.pos] = v
        self.pos = (self.pos + 1) % self.cap
        self.full = self.full or self.pos == 0

    def sample(self, rng: np.random.Generator, batch: int):
        size = self.cap if self.full else self.pos
        live = np.argwhere(self.alive[:size])
        pick = live[rng.integers(0, len(live), batch)]
        return pick[:, 0], pick[:, 1], pick[:, 2]


def train(cfg: MADDPGConfig, out_dir: Path | str, resume: bool = False, progress: bool = True,
          eval_recorder=None) -> Path:
    """Train; write checkpoints, TensorBoard logs and ``policy.pt`` under ``out_dir``; return policy.pt."""
    torch.set_num_threads(1)
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    schedule = Schedule.from_arg(cfg.scenario, cfg.stage_budget, cfg.curriculum_stages, **scenario_overrides(cfg))
    sc0 = schedule.stage.scenario
    map_cells = sc0.observation.state_rows * sc0.observation.state_cols
    obs_dim = make_env(sc0).obs_dim
    spec = {"obs_dim": obs_dim, "action": "box5"}
    k = cfg.k_neighbors
    actor = DeterministicActor(obs_dim, 5, cfg.hidden)
    critic = Critic(obs_dim, k, cfg.hidden)
    actor_t, critic_t = copy.deepcopy(actor), copy.deepcopy(critic)
    opt_a = torch.optim.Adam(actor.parameters(), lr=cfg.actor_lr)
    opt_c = torch.optim.Adam(critic.parameters(), lr=cfg.critic_lr)
    global_step, joint_steps = 0, 0
    out_dir = Path(out_dir)
    ckpt_path = out_dir / "checkpoints" / "last.pt"
    if resume:
        data = checkpoint.load(ckpt_path)
        if data["algo"] != "maddpg" or data["spec"] != spec:
            raise checkpoint.CheckpointError(f"{ckpt_path}: a {data['algo']} run for {data['spec']}, not maddpg for {spec}")
        for name, mod in (("actor", actor), ("critic", critic), ("actor_target", actor_t), ("critic_target", critic_t)):
            mod.load_state_dict(data["models"][name])
        opt_a.load_state_dict(data["optim"]["actor"])
        opt_c.load_state_dict(data["optim"]["critic"])
        schedule.load_state_dict(data["extra"]["schedule"])
        global_step, joint_steps = int(data["extra"]["global_step"]), int(data["extra"]["joint_steps"])
        checkpoint.restore_rng(data, rng)
    run = Run(out_dir, "maddpg", cfg, global_step, progress)
    next_eval = (global_step // cfg.eval_every + 1) * cfg.eval_every if cfg.eval_every else math.inf
    next_ckpt = (global_step // cfg.checkpoint_every + 1) * cfg.checkpoint_every if cfg.checkpoint_every else math.inf

    def save(path):
        return checkpoint.save(path, algo="maddpg", config=asdict(cfg), spec=spec,
                               models={"actor": actor, "critic": critic, "actor_target": actor_t, "critic_target": critic_t},
                               optim={"actor": opt_a, "critic": opt_c},
                               extra={"schedule": schedule.state_dict(), "global_step": global_step,
                                      "joint_steps": joint_steps, "stage": schedule.stage.name}, np_rng=rng)

    def gather(arr, s, e, idx):
        """arr[s, e, idx] for (B,) step/env indices and (B, k) drone indices (-1 -> row 0, masked later)."""
        return arr[s[:, None], e[:, None], np.maximum(idx, 0)]

    def update(buf: Replay) -> tuple[float, float]:
        s, e, i = buf.sample(rng, cfg.batch_size)
        t = {name: torch.from_numpy(v) for name, v in (
            ("obs", buf.obs[s, e, i]), ("act", buf.act[s, e, i]), ("rew", buf.rew[s, e, i]), ("done", buf.done[s, e, i]),
            ("next_obs", buf.next_obs[s, e, i]))}
        nb, nnb = buf.nbr[s, e, i], buf.next_nbr[s, e, i]
        ok, nok = torch.from_numpy((nb >= 0).astype(np.float32)), torch.from_numpy((nnb >= 0).astype(np.float32))
        kin_i, nkin_i = buf.kin[s, e, i][:, None], buf.next_kin[s, e, i][:, None]
        nb_kin = torch.from_numpy(np.concatenate([gather(buf.kin, s, e, nb)[..., :2] - kin_i[..., :2], gather(buf.kin, s, e, nb)[..., 2:]], -1))
        nb_act = torch.from_numpy(gather(buf.act, s, e, nb))
        nnb_kin = torch.from_numpy(np.concatenate([gather(buf.next_kin, s, e, nnb)[..., :2] - nkin_i[..., :2], gather(buf.next_kin, s, e, nnb)[..., 2:]], -1))
        nnb_obs = torch.from_numpy(gather(buf.next_obs, s, e, nnb))
        with torch.no_grad():
            b = nnb_obs.shape[0]
            nnb_act = actor_t(nnb_obs.reshape(b * k, -1)).reshape(b, k, 5)
            q_next = critic_t(t["next_obs"], actor_t(t["next_obs"]), nnb_kin, nnb_act, nok)
            target = t["rew"] + cfg.gamma * (1 - t["done"]) * q_next
        q = critic(t["obs"], t["act"], nb_kin, nb_act, ok)
        c_loss = ((q - target) ** 2).mean()
        opt_c.zero_grad()
        c_loss.backward()
        nn.utils.clip_grad_norm_(critic.parameters(), 10.0)
        opt_c.step()
        a_loss = -critic(t["obs"], actor(t["obs"]), nb_kin, nb_act, ok).mean()
        opt_a.zero_grad()
        a_loss.backward()
        nn.utils.clip_grad_norm_(actor.parameters(), 10.0)
        opt_a.step()
        with torch.no_grad():
            for net, tgt in ((actor, actor_t), (critic, critic_t)):
                for p, pt in zip(net.parameters(), tgt.parameters(), strict=True):
                    pt.mul_(1 - cfg.tau).add_(cfg.tau * p)
        return c_loss.item(), a_loss.item()

    vec = None
    try:
        while global_step < cfg.total_steps:
            if vec is None:
                vec = VecEnv(schedule.stage.scenario, cfg.n_envs, seed=cfg.seed * 1_000_003 + joint_steps,
                             subprocess=cfg.subprocess)
                n = vec.n_agents
                buf = Replay(cfg.buffer_steps, vec.n_envs, n, obs_dim, k)
                obs, alive, state = vec.reset()
                kin, _ = kinematics(state, n, map_cells)
                nbr = nearest(kin, alive, k)
                collected = 0
            with torch.no_grad():
                a = actor(torch.from_numpy(obs).reshape(-1, obs_dim)).numpy().reshape(vec.n_envs, n, 5)
            a = np.clip(a + rng.normal(0.0, cfg.noise_std, a.shape), -1, 1).astype(np.float32)
            next_obs, next_alive, next_state, rew, done, infos = vec.step(a)
            next_kin, _ = kinematics(next_state, n, map_cells)
            next_nbr = nearest(next_kin, next_alive, k)
            buf.add(obs=obs, next_obs=next_obs, act=a, kin=kin, next_kin=next_kin, nbr=nbr, next_nbr=next_nbr,
                    alive=alive, rew=rew, done=done.astype(np.float32))
            n_new = int(alive.sum())
            global_step += n_new
            schedule.add_steps(n_new)
            joint_steps += 1
            collected += 1
            for info in infos:
                if "episode" in info:
                    run.episode(info, n, global_step)
                    schedule.record(info["episode"])
            obs, alive, state, kin, nbr = next_obs, next_alive, next_state, next_kin, next_nbr
            if collected >= cfg.learning_starts and joint_steps % cfg.train_every == 0:
                losses = [update(buf) for _ in range(cfg.gradient_steps)]
                run.scalars({"losses/critic": float(np.mean([x[0] for x in losses])),
                             "losses/actor": float(np.mean([x[1] for x in losses])),
                             "curriculum/stage": schedule.index}, global_step)
                run.advance(global_step)
            reason = schedule.maybe_promote(global_step)
            if reason:
                run.bar.write(f"curriculum: promoted to stage {schedule.index} '{schedule.stage.name}' by {reason}")
                vec.close()
                vec = None
            if global_step >= next_eval:
                next_eval += cfg.eval_every
                maybe_evaluate(run, MarlPolicy("maddpg", actor, "maddpg"), schedule.stage.scenario, global_step,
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
