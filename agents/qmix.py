"""QMIX (Rashid et al., "QMIX: Monotonic Value Function Factorisation for Deep Multi-Agent RL", 2018).

    import dataclasses
    from agents import qmix, scaffold
    exp = dataclasses.replace(qmix.EXPERIMENT, n_drones=8, total_steps=500_000)
    scaffold.train(qmix.Learner, exp, qmix.QMIXConfig(), "runs/qmix")

* Acts through ``twin.wrappers.DiscreteActions`` (27 actions: 8 compass
  directions or stop, x hold / climb / descend; camera and radio on), or only
  its 9 hold-altitude actions with ``climb_actions=False``.
* One agent Q-network shared by all drones on their own observations,
  epsilon-greedy with a linear decay.
* Monotonic mixing network: Q_tot = f(Q_1..Q_N; s) with non-negative weights
  produced by hypernetworks from the global state ``env.state()``; the team
  reward is the mean reward of the live drones.
* Replay of whole joint steps of the episodes (every drone's observation,
  action and alive flag plus the state, at t and t+1); the agent network is
  feed-forward, so sampling steps of stored episodes trains it exactly like
  sampling whole episodes. n-step double-Q targets: up to ``n_step`` team rewards
  summed (not past the episode's end), then gamma^m Q_tot' from the real next
  observation and state. Polyak-averaged target networks (agents and mixer; hard
  copies every ``target_every`` updates with ``tau = 0``); Huber TD loss (squared
  error with ``huber=False``).
* The mixer's hypernetworks read the swarm-size independent part of ``env.state()``
  (coverage map, time, alive fraction: MAPPO's critic input) unless
  ``compact_state=False`` gives them all of it.
* Measured on the tiny test setting (``tests/test_marl.py``, docs/training.md): the
  n-step targets, Polyak targets and compact mixer state are what made QMIX learn
  there (23 % coverage before, below the random walk's 25 %).
* Death masking: lost drones contribute nothing to Q_tot. Time limits are not
  deaths: the target bootstraps from the real final observation and state, and
  only an episode that ended with every drone lost is terminal. The state size grows
  with N, so a run keeps one swarm size: a curriculum whose stages change N is
  rejected. Deterministic given ``seed``.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from agents.experiment import MAX_HIDDEN, ExperimentConfig, require
from agents.marl_policy import MarlPolicy, QNetwork, discrete_rows, polyak
from agents.ray_vec import make_vec
from twin import ScenarioError, make_env

EXPERIMENT = ExperimentConfig(scenario="normal", total_steps=1_000_000)
"""QMIX's experiment defaults (a curriculum must keep one swarm size)."""


@dataclass(frozen=True)
class QMIXConfig:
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
    """gradient steps between target network copies (only with tau = 0)"""
    tau: float = 0.01
    """Polyak rate of the target networks per gradient step (0: hard copies every target_every)"""
    n_step: int = 3
    """team rewards summed before bootstrapping (1: one-step TD)"""
    compact_state: bool = True
    """mixer state: coverage map, time and alive fraction of env.state() (False: all of it)"""
    climb_actions: bool = True
    """choose among all 27 actions (False: the 9 that hold altitude)"""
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
    huber: bool = True
    """Huber (smooth L1, unit threshold) TD loss (False: the squared error)"""

    def __post_init__(self):
        require(self, 1, "buffer_steps", "batch_size", "train_every", "target_every")
        require(self, 1, "hidden", "mixer_embed", at_most=MAX_HIDDEN)
        require(self, 1, "n_step", at_most=self.buffer_steps // 2)
        require(self, 0, "learning_starts", "lr")
        require(self, 0, "gamma", "tau", "eps_start", "eps_end", "eps_fraction", at_most=1)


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


class Replay:
    """Ring buffer of joint steps (E env copies each): observations, actions, masks, team reward, and
    whether the step ended its episode (``ended``) and with every drone lost (``terminated``)."""

    def __init__(self, cap: int, n_envs: int, n: int, obs_dim: int, state_dim: int):
        shp = (cap, n_envs)
        self.obs = np.zeros((*shp, n, obs_dim), np.float32)
        self.next_obs = np.zeros((*shp, n, obs_dim), np.float32)
        self.state = np.zeros((*shp, state_dim), np.float32)
        self.next_state = np.zeros((*shp, state_dim), np.float32)
        self.act = np.zeros((*shp, n), np.int64)
        self.alive = np.zeros((*shp, n), np.float32)
        self.next_alive = np.zeros((*shp, n), np.float32)
        self.rew = np.zeros(shp, np.float32)
        self.ended = np.zeros(shp, np.float32)
        self.terminated = np.zeros(shp, np.float32)
        self.cap, self.pos, self.size = cap, 0, 0

    def add(self, **arrays) -> None:
        for k, v in arrays.items():
            getattr(self, k)[self.pos] = v
        self.pos, self.size = (self.pos + 1) % self.cap, min(self.size + 1, self.cap)

    def cut(self) -> None:
        """The next step stored does not follow the last one (new env copies): no n-step sum across."""
        if self.size:
            self.ended[(self.pos - 1) % self.cap] = 1.0

    def sample(self, rng: np.random.Generator, batch: int, n_step: int, gamma: float) -> dict[str, torch.Tensor]:
        """Joint steps whose next ``n_step - 1`` steps are stored, with their n-step return ``ret``, the
        bootstrap discount ``disc`` (gamma^m) and the ``next_*`` / ``terminated`` of the last step summed."""
        oldest = self.pos if self.size == self.cap else 0
        s = (oldest + rng.integers(0, self.size - n_step + 1, batch)) % self.cap
        e = rng.integers(0, self.obs.shape[1], batch)
        ret, disc, going = np.zeros(batch, np.float32), np.ones(batch, np.float32), np.ones(batch, np.float32)
        last = s.copy()
        for k in range(n_step):
            sk = (s + k) % self.cap
            last = np.where(going > 0, sk, last)
            ret += going * disc * self.rew[sk, e]
            disc = np.where(going > 0, disc * gamma, disc).astype(np.float32)
            going = going * (1.0 - self.ended[sk, e])
        out = {k: torch.from_numpy(getattr(self, k)[s, e]) for k in ("obs", "state", "act", "alive")}
        out.update({k: torch.from_numpy(getattr(self, k)[last, e])
                    for k in ("next_obs", "next_state", "next_alive", "terminated")})
        out["rew"], out["disc"] = torch.from_numpy(ret), torch.from_numpy(disc)
        return out


def team_reward(rew: np.ndarray, alive: np.ndarray) -> np.ndarray:
    """(E, N) per-drone rewards -> (E,) mean over the drones that acted."""
    live = alive.sum(1)
    return np.where(live > 0, (rew * alive).sum(1) / np.maximum(live, 1), 0.0)


class Learner:
    """QMIX's collection and update; the scaffold (``agents.scaffold``) runs the rest."""

    name = algo = "qmix"
    Config = QMIXConfig

    def __init__(self, exp: ExperimentConfig, cfg: QMIXConfig, schedule):
        sizes = {s.scenario.swarm.n_drones for s in schedule.stages}
        if len(sizes) > 1:
            raise ScenarioError(f"QMIX keeps one swarm size per run, but the stages use {sorted(sizes)} drones "
                                "(pass --drones N, or use mappo for this curriculum)")
        self.exp, self.cfg = exp, cfg
        self.rng = np.random.default_rng(exp.seed)
        probe = make_env(schedule.stage.scenario)
        self.obs_dim, self.state_dim, self.n = probe.obs_dim, probe.state_dim, len(probe.possible_agents)
        obs_cfg = probe.scenario.observation
        self.map_cells = obs_cfg.state_rows * obs_cfg.state_cols
        action = "discrete27" if cfg.climb_actions else "discrete9"
        self.rows = discrete_rows(action)  # the env's action index of each Q-network output
        self.n_act = len(self.rows)
        self.spec = {"obs_dim": self.obs_dim, "action": action, "n_agents": self.n}
        self.qnet = QNetwork(self.obs_dim, self.n_act, cfg.hidden)
        mixer_in = self.map_cells + 2 if cfg.compact_state else self.state_dim
        self.mixer = Mixer(self.n, mixer_in, cfg.mixer_embed)
        self.qnet_t, self.mixer_t = copy.deepcopy(self.qnet), copy.deepcopy(self.mixer)
        self.params = list(self.qnet.parameters()) + list(self.mixer.parameters())
        self.opt = torch.optim.Adam(self.params, lr=cfg.lr)
        self.buf = Replay(cfg.buffer_steps, exp.n_envs, self.n, self.obs_dim, self.state_dim)
        self.joint_steps, self.updates = 0, 0
        self.vec = None

    def modules(self) -> dict:
        return {"actor": self.qnet, "mixer": self.mixer, "actor_target": self.qnet_t, "mixer_target": self.mixer_t}

    def optimizers(self) -> dict:
        return {"opt": self.opt}

    def state_dict(self) -> dict:
        return {"joint_steps": self.joint_steps, "updates": self.updates}

    def load_state_dict(self, d: dict) -> None:
        self.joint_steps, self.updates = int(d["joint_steps"]), int(d["updates"])

    def policy(self) -> MarlPolicy:
        return MarlPolicy("qmix", self.qnet, "qmix", action=self.spec["action"])

    def start(self, scenario) -> None:
        self.vec = make_vec(self.exp, scenario, seed=self.exp.worker_seed(self.joint_steps), discrete=True)
        self.cur = self.vec.reset()
        self.buf.cut()

    def stop(self) -> None:
        if self.vec is not None:
            self.vec.close()
            self.vec = None

    def epsilon(self, global_step: int) -> float:
        c = self.cfg
        frac = max(0.0, 1 - global_step / (c.eps_fraction * self.exp.total_steps))
        return c.eps_end + (c.eps_start - c.eps_end) * frac

    def mixer_state(self, state: torch.Tensor) -> torch.Tensor:
        return torch.cat([state[:, :self.map_cells], state[:, -2:]], -1) if self.cfg.compact_state else state

    def iterate(self, run) -> int:
        """One joint step of every env copy, then a gradient step when due."""
        cfg, (obs, alive, state) = self.cfg, self.cur
        E, n = self.vec.n_envs, self.n
        eps = self.epsilon(run.global_step)
        with torch.no_grad():
            greedy = self.qnet(torch.from_numpy(obs).reshape(-1, self.obs_dim)).argmax(-1).numpy().reshape(E, n)
        explore = self.rng.random((E, n)) < eps
        act = np.where(explore, self.rng.integers(0, self.n_act, (E, n)), greedy)
        st = self.vec.step(self.rows[act])
        lost_all = ~st.next_alive.any(1) & ~st.truncated.any(1)
        ended = np.array(["episode" in info for info in st.infos], dtype=np.float32)
        self.buf.add(obs=obs, next_obs=st.next_obs, state=state, next_state=st.next_state, act=act, alive=alive,
                     next_alive=st.next_alive, rew=team_reward(st.reward, alive), ended=ended, terminated=lost_all)
        self.cur = (st.obs, st.alive, st.state)
        n_new = int(alive.sum())
        self.joint_steps += 1
        for info in st.infos:
            if "episode" in info:
                run.episode(info, n, run.global_step + n_new)
        if self.buf.size >= max(cfg.learning_starts, cfg.n_step) and self.joint_steps % cfg.train_every == 0:
            loss = self.learn()
            self.updates += 1
            self.update_targets()
            if self.updates % 20 == 0:
                run.log({"losses/td": loss, "charts/epsilon": eps}, run.global_step + n_new)
        return n_new

    def update_targets(self) -> None:
        if self.cfg.tau > 0:
            polyak(self.qnet, self.qnet_t, self.cfg.tau)
            polyak(self.mixer, self.mixer_t, self.cfg.tau)
        elif self.updates % self.cfg.target_every == 0:
            self.qnet_t.load_state_dict(self.qnet.state_dict())
            self.mixer_t.load_state_dict(self.mixer.state_dict())

    @torch.no_grad()
    def td_target(self, t: dict) -> torch.Tensor:
        """ret + disc * (1 - terminated) * Q_tot'(o', s'), with double-Q action choice: ``ret`` the
        n-step team return, ``disc`` gamma^m, o' and s' the real observation and state after the last
        step summed. The drones still flying there (``next_alive``) carry the bootstrap, so a time
        limit is not a death."""
        b, n = len(t["rew"]), self.n
        nq = self.qnet(t["next_obs"].reshape(b * n, -1)).reshape(b, n, self.n_act)
        nq_t = self.qnet_t(t["next_obs"].reshape(b * n, -1)).reshape(b, n, self.n_act)
        best = nq_t.gather(-1, nq.argmax(-1, keepdim=True)).squeeze(-1) * t["next_alive"]
        return t["rew"] + t["disc"] * (1 - t["terminated"]) * self.mixer_t(best, self.mixer_state(t["next_state"]))

    def learn(self) -> float:
        cfg, n = self.cfg, self.n
        t = self.buf.sample(self.rng, cfg.batch_size, cfg.n_step, cfg.gamma)
        q = self.qnet(t["obs"].reshape(cfg.batch_size * n, -1)).reshape(cfg.batch_size, n, self.n_act)
        q_taken = q.gather(-1, t["act"][..., None]).squeeze(-1) * t["alive"]
        err = self.mixer(q_taken, self.mixer_state(t["state"])) - self.td_target(t)
        loss = nn.functional.smooth_l1_loss(err, torch.zeros_like(err)) if cfg.huber else (err ** 2).mean()
        self.opt.zero_grad()
        loss.backward()
        nn.utils.clip_grad_norm_(self.params, 10.0)
        self.opt.step()
        return loss.item()
