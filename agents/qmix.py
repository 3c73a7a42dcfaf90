"""QMIX (Rashid et al., "QMIX: Monotonic Value Function Factorisation for Deep Multi-Agent RL", 2018).

    from agents.qmix import QMIXConfig, train
    train(QMIXConfig(scenario="normal", n_drones=8, total_steps=500_000), "runs/qmix")

* Acts through ``twin.wrappers.DiscreteActions`` (27 actions: 8 compass
  directions or stop, x hold / climb / descend; camera and radio on).
* One agent Q-network shared by all drones on their own observations,
  epsilon-greedy with a linear decay.
* Monotonic mixing network: Q_tot = f(Q_1..Q_N; s) with non-negative weights
  produced by hypernetworks from the global state ``env.state()``; the team
  reward is the mean reward of the live drones.
* Replay of whole joint steps of the episodes (every drone's observation,
  action and alive flag plus the state, at t and t+1); the agent network is
  feed-forward, so sampling steps of stored episodes trains it exactly like
  sampling whole episodes. Target networks (agents and mixer) are copied every
  ``target_every`` updates; double-Q targets.
* Death masking: lost drones contribute nothing to Q_tot. The state size grows
  with N, so a run keeps one swarm size: a curriculum whose stages change N is
  rejected. Deterministic given ``seed``.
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
from agents.marl_policy import MarlPolicy, QNetwork
from agents.trainer import Run, maybe_evaluate, scenario_overrides
from agents.vec import VecEnv
from twin import ScenarioError, make_env
from twin.wrappers import action_table


@dataclass
class QMIXConfig:
    scenario: str = "normal"
    """built-in scenario or TOML path (or a curriculum whose stages all have one swarm size)"""
    total_steps: int = 1_000_000
    """agent-steps to train for (one drone acting once is one step)"""
    seed: int = 0
    """seeds torch, epsilon-greedy draws, replay sampling and the env seeds"""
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
    """joint env steps kept in the replay buffer (per env copy)"""
    batch_size: int = 64
    """joint steps per gradient step"""
    learning_starts: int = 200
    """joint steps collected before the first update"""
    train_every: int = 2
    """joint steps between gradient steps"""
    lr: float = 5e-4
    """Adam learning rate (agent networks and mixer)"""
    gamma: float = 0.95
    """discount per control step"""
    target_every: int = 200
    """gradient steps between target network copies"""
    eps_start: float = 1.0
    """initial exploration rate"""
    eps_end: float = 0.05
    """final exploration rate"""
    eps_fraction: float = 0.5
    """fraction of total_steps over which epsilon decays linearly"""
    hidden: int = 128
    """units in the agent network's hidden layers"""
    mixer_embed: int = 32
    """mixing network hidden width"""
    stage_budget: int = 0
    """curriculum: agent-steps after which a stage is promoted anyway (0: only by its metric)"""
    curriculum_stages: int = 0
    """curriculum: use only its first K stages (0: all)"""
    eval_every: int = 250_000
    """agent-steps between deterministic evaluation episodes (0: none)"""
    checkpoint_every: int = 250_000
    """agent-steps between checkpoints"""


class Mixer(nn.Module):
    """Q_tot from per-agent Q-values, monotonic in each (hypernetwork weights pass through abs)."""

    def __init__(self, n_agents: int, state_dim: int, embed: int):
        super().__init__()
        self.n, self.embed = n_agents, embed
        self.w1 = nn.Sequential(nn.Linear(state_dim, embed), nn.ReLU(), nn.Linear(embed, n_agents * embed))
        self.b1 = nn.Linear(state_dim, embed)
        self.w2 = nn.Sequential(nn.Linear(state_dim, embed), nn.ReLU(), nn.Linear(embed, embed))
        self.v = nn.Sequential(nn.Linear(state_dim, embed), nn.ReLU(), nn.Linear(embed, 1))

    def forward(self, q: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        b = q.shape[0]
        w1 = self.w1(state).abs().view(b, self.n, self.embed)
        hidden = nn.functional.elu(torch.bmm(q[:, None, :], w1).squeeze(1) + self.b1(state))
        w2 = self.w2(state).abs()
        return (hidden * w2).sum(-1) + self.v(state).squeeze(-1)


def train(cfg: QMIXConfig, out_dir: Path | str, resume: bool = False, progress: bool = True,
          eval_recorder=None) -> Path:
    """Train; write checkpoints, TensorBoard logs and ``policy.pt`` under ``out_dir``; return policy.pt."""
    torch.set_num_threads(1)
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    schedule = Schedule.from_arg(cfg.scenario, cfg.stage_budget, cfg.curriculum_stages, **scenario_overrides(cfg))
    sizes = {s.scenario.swarm.n_drones for s in schedule.stages}
    if len(sizes) > 1:
        raise ScenarioError(f"QMIX keeps one swarm size per run, but the stages use {sorted(sizes)} drones "
                            "(pass --drones N, or use mappo for this curriculum)")
    probe = make_env(schedule.stage.scenario)
    obs_dim, state_dim, n = probe.obs_dim, probe.state_dim, len(probe.possible_agents)
    n_act = len(action_table())
    spec = {"obs_dim": obs_dim, "action": "discrete27", "n_agents": n}
    qnet = QNetwork(obs_dim, n_act, cfg.hidden)
    mixer = Mixer(n, state_dim, cfg.mixer_embed)
    qnet_t, mixer_t = copy.deepcopy(qnet), copy.deepcopy(mixer)
    params = list(qnet.parameters()) + list(mixer.parameters())
    opt = torch.optim.Adam(params, lr=cfg.lr)
    global_step, joint_steps, updates = 0, 0, 0
    out_dir = Path(out_dir)
    ckpt_path = out_dir / "checkpoints" / "last.pt"
    if resume:
        data = checkpoint.load(ckpt_path)
        if data["algo"] != "qmix" or data["spec"] != spec:
            raise checkpoint.CheckpointError(f"{ckpt_path}: a {data['algo']} run for {data['spec']}, not qmix for {spec}")
        for name, mod in (("actor", qnet), ("mixer", mixer), ("actor_target", qnet_t), ("mixer_target", mixer_t)):
            mod.load_state_dict(data["models"][name])
        opt.load_state_dict(data["optim"]["opt"])
        schedule.load_state_dict(data["extra"]["schedule"])
        global_step, joint_steps, updates = (int(data["extra"][k]) for k in ("global_step", "joint_steps", "updates"))
        checkpoint.restore_rng(data, rng)
    run = Run(out_dir, "qmix", cfg, global_step, progress)
    next_eval = (global_step // cfg.eval_every + 1) * cfg.eval_every if cfg.eval_every else math.inf
    next_ckpt = (global_step // cfg.checkpoint_every + 1) * cfg.checkpoint_every if cfg.checkpoint_every else math.inf

    def save(path):
        return checkpoint.save(path, algo="qmix", config=asdict(cfg), spec=spec,
                               models={"actor": qnet, "mixer": mixer, "actor_target": qnet_t, "mixer_target": mixer_t},
                               optim={"opt": opt},
                               extra={"schedule": schedule.state_dict(), "global_step": global_step, "joint_steps": joint_steps,
                                      "updates": updates, "stage": schedule.stage.name}, np_rng=rng)

    E, cap = cfg.n_envs, cfg.buffer_steps
    buf = {
        "obs": np.zeros((cap, E, n, obs_dim), np.float32), "next_obs": np.zeros((cap, E, n, obs_dim), np.float32),
        "state": np.zeros((cap, E, state_dim), np.float32), "next_state": np.zeros((cap, E, state_dim), np.float32),
        "act": np.zeros((cap, E, n), np.int64), "alive": np.zeros((cap, E, n), np.float32),
        "next_alive": np.zeros((cap, E, n), np.float32), "rew": np.zeros((cap, E), np.float32),
        "done": np.zeros((cap, E), np.float32),
    }
    pos, size = 0, 0

    def update() -> float:
        s = rng.integers(0, size, cfg.batch_size)
        e = rng.integers(0, E, cfg.batch_size)
        t = {k: torch.from_numpy(v[s, e]) for k, v in buf.items()}
        b = cfg.batch_size
        q = qnet(t["obs"].reshape(b * n, -1)).reshape(b, n, n_act)
        q_taken = q.gather(-1, t["act"][..., None]).squeeze(-1) * t["alive"]
        with torch.no_grad():
            nq = qnet(t["next_obs"].reshape(b * n, -1)).reshape(b, n, n_act)
            nq_t = qnet_t(t["next_obs"].reshape(b * n, -1)).reshape(b, n, n_act)
            best = nq_t.gather(-1, nq.argmax(-1, keepdim=True)).squeeze(-1) * t["next_alive"]
            target = t["rew"] + cfg.gamma * (1 - t["done"]) * mixer_t(best, t["next_state"])
        loss = ((mixer(q_taken, t["state"]) - target) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        nn.utils.clip_grad_norm_(params, 10.0)
        opt.step()
        return loss.item()

    vec = None
    try:
        while global_step < cfg.total_steps:
            if vec is None:
                vec = VecEnv(schedule.stage.scenario, E, seed=cfg.seed * 1_000_003 + joint_steps, discrete=True,
                             subprocess=cfg.subprocess)
                obs, alive, state = vec.reset()
            eps = cfg.eps_end + (cfg.eps_start - cfg.eps_end) * max(0.0, 1 - global_step / (cfg.eps_fraction * cfg.total_steps))
            with torch.no_grad():
                greedy = qnet(torch.from_numpy(obs).reshape(-1, obs_dim)).argmax(-1).numpy().reshape(E, n)
            explore = rng.random((E, n)) < eps
            act = np.where(explore, rng.integers(0, n_act, (E, n)), greedy)
            next_obs, next_alive, next_state, rew, done, infos = vec.step(act)
            ended = np.array(["episode" in info for info in infos])
            live = alive.sum(1)
            team = np.where(live > 0, (rew * alive).sum(1) / np.maximum(live, 1), 0.0)
            for k, v in (("obs", obs), ("next_obs", next_obs), ("state", state), ("next_state", next_state), ("act", act),
                         ("alive", alive), ("next_alive", next_alive & ~done), ("rew", team), ("done", ended)):
                buf[k][pos] = v
            pos, size = (pos + 1) % cap, min(size + 1, cap)
            n_new = int(alive.sum())
            global_step += n_new
            schedule.add_steps(n_new)
            joint_steps += 1
            for info in infos:
                if "episode" in info:
                    run.episode(info, n, global_step)
                    schedule.record(info["episode"])
            obs, alive, state = next_obs, next_alive, next_state
            if size >= cfg.learning_starts and joint_steps % cfg.train_every == 0:
                loss = update()
                updates += 1
                if updates % cfg.target_every == 0:
                    qnet_t.load_state_dict(qnet.state_dict())
                    mixer_t.load_state_dict(mixer.state_dict())
                if updates % 20 == 0:
                    run.scalars({"losses/td": loss, "charts/epsilon": eps, "curriculum/stage": schedule.index}, global_step)
                    run.advance(global_step)
            reason = schedule.maybe_promote(global_step)
            if reason:
                run.bar.write(f"curriculum: promoted to stage {schedule.index} '{schedule.stage.name}' by {reason}")
                vec.close()
                vec = None
            if global_step >= next_eval:
                next_eval += cfg.eval_every
                maybe_evaluate(run, MarlPolicy("qmix", qnet, "qmix"), schedule.stage.scenario, global_step,
                               seed=cfg.seed + 10_000, eval_recorder=eval_recorder)
                qnet.train()
            if global_step >= next_ckpt:
                next_ckpt += cfg.checkpoint_every
                save(ckpt_path)
    finally:
        if vec is not None:
            vec.close()
        run.close()
    save(ckpt_path)
    return checkpoint.export_policy(ckpt_path, run.policy_path)
