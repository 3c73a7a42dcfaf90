"""Vectorized rollouts for the MARL trainers: several env copies, in subprocesses or inline.

    vec = VecEnv(scenario, n_envs=2, seed=0, subprocess=True)
    obs, alive, state = vec.reset()           # (E, N, obs_dim), (E, N) bool, (E, state_dim)
    obs, alive, state, rew, done, infos = vec.step(actions)   # actions (E, N, 5) or (E, N) ints

Each copy holds a ``twin`` env with a fixed swarm size N, so per-agent data is a
dense (E, N, ...) array: ``alive[e, i]`` says drone i is flying (its row of
``obs`` is real), ``done[e, i]`` says drone i's trajectory ended this step (lost,
or the episode ended). Finished episodes reset at once with the next seed drawn
from that copy's own ``numpy.random.Generator`` (seeded from ``seed`` and the
copy index), and ``infos[e]["episode"]`` then carries the episode's metrics
(``twin.metrics.EpisodeMetrics.summary()``), its team reward and the summed
reward terms. Results depend only on the seed and the actions, not on timing,
so subprocess and inline runs give the same data.
"""

from __future__ import annotations

import multiprocessing as mp
import os

import numpy as np

from twin import REWARD_TERMS, make_env
from twin.metrics import EpisodeMetrics
from twin.wrappers import DiscreteActions


class EnvCopy:
    """One env with dense array I/O and automatic reset."""

    def __init__(self, scenario, seed: int, discrete: bool = False):
        self.env = make_env(scenario)
        self.base = self.env
        if discrete:
            self.env = DiscreteActions(self.env)
        self.rng = np.random.default_rng(seed)
        self.metrics = EpisodeMetrics()
        self.base.add_listener(self.metrics)
        self.n = len(self.base.possible_agents)
        self.index = self.base.agent_index

    def reset(self):
        self.ep_reward = 0.0
        self.ep_terms = dict.fromkeys(REWARD_TERMS, 0.0)
        obs, _ = self.env.reset(seed=int(self.rng.integers(0, 2**31 - 1)))
        return self._pack(obs)

    def _pack(self, obs):
        o = np.zeros((self.n, self.base.obs_dim), dtype=np.float32)
        alive = np.zeros(self.n, dtype=bool)
        for a in self.env.agents:
            i = self.index[a]
            o[i] = obs[a]
            alive[i] = True
        return o, alive, self.base.state()

    def step(self, actions: np.ndarray):
        act = {a: actions[self.index[a]] for a in self.env.agents}
        obs, rew, term, trunc, infos = self.env.step(act)
        r = np.zeros(self.n, dtype=np.float32)
        done = np.zeros(self.n, dtype=bool)
        for a, v in rew.items():
            i = self.index[a]
            r[i] = v
            done[i] = term[a] or trunc[a]
            for k, x in infos[a]["reward_terms"].items():
                self.ep_terms[k] += x
        self.ep_reward += float(r.sum())
        info = {}
        if not self.env.agents:
            ep = self.metrics.summary()
            ep["episode_reward"] = self.ep_reward
            info["episode"] = ep
            info["reward_terms"] = dict(self.ep_terms)
            o, alive, state = self.reset()
        else:
            o, alive, state = self._pack(obs)
        return o, alive, state, r, done, info


def _worker(conn, scenario, seed, discrete):
    import torch

    torch.set_num_threads(1)
    copy = EnvCopy(scenario, seed, discrete)
    while True:
        cmd, arg = conn.recv()
        if cmd == "reset":
            conn.send(copy.reset())
        elif cmd == "step":
            conn.send(copy.step(arg))
        elif cmd == "close":
            conn.close()
            return


class VecEnv:
    """``n_envs`` copies of one scenario; ``subprocess=True`` runs each in its own process."""

    def __init__(self, scenario, n_envs: int, seed: int, discrete: bool = False, subprocess: bool = False):
        self.n_envs = n_envs
        seeds = [int(s) for s in np.random.SeedSequence(seed).generate_state(n_envs)]
        probe = make_env(scenario)
        self.n_agents = len(probe.possible_agents)
        self.obs_dim = probe.obs_dim
        self.state_dim = probe.state_dim
        self.scenario = probe.scenario
        self.subprocess = subprocess
        if subprocess:
            for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
                os.environ.setdefault(var, "1")  # inherited by the workers: one BLAS thread each
            ctx = mp.get_context("spawn")
            self.conns, self.procs = [], []
            for s in seeds:
                parent, child = ctx.Pipe()
                p = ctx.Process(target=_worker, args=(child, probe.scenario, s, discrete), daemon=True)
                p.start()
                child.close()
                self.conns.append(parent)
                self.procs.append(p)
        else:
            self.copies = [EnvCopy(probe.scenario, s, discrete) for s in seeds]

    def _stack(self, results):
        obs, alive, state = zip(*[r[:3] for r in results], strict=True)
        return np.stack(obs), np.stack(alive), np.stack(state)

    def reset(self):
        if self.subprocess:
            for c in self.conns:
                c.send(("reset", None))
            res = [c.recv() for c in self.conns]
        else:
            res = [c.reset() for c in self.copies]
        return self._stack(res)

    def step(self, actions: np.ndarray):
        if self.subprocess:
            for c, a in zip(self.conns, actions, strict=True):
                c.send(("step", a))
            res = [c.recv() for c in self.conns]
        else:
            res = [c.step(a) for c, a in zip(self.copies, actions, strict=True)]
        obs, alive, state = self._stack(res)
        rew = np.stack([r[3] for r in res])
        done = np.stack([r[4] for r in res])
        return obs, alive, state, rew, done, [r[5] for r in res]

    def close(self) -> None:
        if self.subprocess:
            for c in self.conns:
                c.send(("close", None))
            for p in self.procs:
                p.join(timeout=5)
