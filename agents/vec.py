"""Vectorized rollouts for the MARL trainers: several env copies, in subprocesses or inline.

    vec = VecEnv(scenario, n_envs=2, seed=0, subprocess=True)   # or a list of one scenario per copy
    obs, alive, state = vec.reset()      # (E, N, obs_dim), (E, N) bool, (E, state_dim)
    step = vec.step(actions)             # actions (E, N, 5), or (E, N) ints with discrete=True
    step.terminated, step.truncated      # (E, N) bool, kept apart
    step.next_obs, step.next_state       # the real observation after the step (final at an episode end)
    step.obs, step.alive, step.state     # what the policy acts on next (after an auto-reset)
    step.acted                           # (E, N) bool: the drones this step's transition is for

The copies are the worlds of a :class:`twin.vector.BatchEnv` (stepped as one batch: the
physics, energy and autopilot run once for all E x N drones), inline, or with
``subprocess=True`` split into one share per core: this process steps the first share as one
batch while a worker process steps each of the others. Both sides poll the pipe for a while
(:data:`SPIN_S`) before they block on it: a core left to sleep between two steps steps its batch
16-41 % slower after it wakes (docs/benchmarks.md, stop 36: 2-3 ms of sleep).

Each copy has a fixed swarm size N, so per-agent data is a dense (E, N, ...) array:
``alive[e, i]`` says drone i is flying (its row of ``obs`` is real); ``acted[e, i]`` that
it was flying before this step. ``terminated[e, i]``: drone i was lost this step (a true
end, nothing to bootstrap from); ``truncated[e, i]``: the episode hit its time limit
with drone i still flying (bootstrap from ``next_obs``, which is its real final
observation, not the first of the next episode). Finished episodes reset at once
with the next seed drawn from that copy's own ``numpy.random.Generator`` (seeded from
``seed`` and the copy index); ``infos[e]["episode"]`` then carries the episode's
metrics (``twin.metrics.EpisodeMetrics.summary()``) and team reward, and
``infos[e]["reward_terms"]`` the summed reward terms. Results depend only on the seed
and the actions, not on timing, so subprocess and inline runs give the same data.
A worker that raises sends its traceback back; ``step``/``reset`` re-raise it as
:class:`WorkerError` instead of hanging.

``n_envs`` must be a positive int and ``seed`` a non-negative int. ``step`` checks the
whole batch before any copy moves, so a refused call leaves every copy as it was: actions
of shape (E, N, 5), numbers, finite on the rows of drones flying (``alive``; finite values
outside [-1, 1] are clipped), or with ``discrete=True`` (E, N) ints in [0, 27) on those
rows; rows of drones not flying are ignored. A refusal, and ``step`` before ``reset``,
raise :class:`twin.env.EnvUsageError` naming the copy and the drone.
"""

from __future__ import annotations

import multiprocessing as mp
import numbers
import os
import time
import traceback
from typing import NamedTuple

import numpy as np

from twin import ACTION_DIM, make_env
from twin.env import EnvUsageError, check_seed
from twin.vector import BatchEnv
from twin.wrappers import action_table


class WorkerError(RuntimeError):
    """An env copy in a worker process raised; the message carries its traceback."""


class VecStep(NamedTuple):
    obs: np.ndarray
    alive: np.ndarray
    state: np.ndarray
    acted: np.ndarray
    reward: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    next_obs: np.ndarray
    next_state: np.ndarray
    infos: list[dict]

    @classmethod
    def of_batch(cls, result) -> VecStep:
        """From what :meth:`twin.vector.BatchEnv.step` returns."""
        cur, done = result
        return cls(*cur, *done[:-1], list(done[-1]))

    @classmethod
    def concat(cls, steps: list[VecStep]) -> VecStep:
        """One step of all the copies from the steps of consecutive slices of them."""
        return cls(*(np.concatenate(x) for x in zip(*(s[:-1] for s in steps), strict=True)),
                   [i for s in steps for i in s.infos])

    @property
    def next_alive(self) -> np.ndarray:
        """Drones whose trajectory goes on from ``next_obs`` (acted, not lost): the bootstrap mask."""
        return self.acted & ~self.terminated


SPIN_S = 0.02
"""seconds a process waiting on an env pipe polls it before it blocks (the wait between two
steps of a rollout is a few milliseconds; a longer one, such as a learner's update, then sleeps)"""


def _recv(conn, spin_s: float = SPIN_S):
    """The next message on ``conn``, polled for up to ``spin_s`` before a blocking read."""
    end = time.perf_counter() + spin_s
    while not conn.poll() and time.perf_counter() < end:
        pass
    return conn.recv()


def _worker(conn, scenario, seeds, discrete):
    import torch

    torch.set_num_threads(1)
    try:
        batch = BatchEnv(scenario, seeds, discrete)
    except Exception:
        conn.send(("error", traceback.format_exc()))
        return
    conn.send(("ok", None))
    while True:
        cmd, arg = _recv(conn)
        if cmd == "close":
            conn.close()
            return
        try:
            conn.send(("ok", batch.reset() if cmd == "reset" else batch.step(arg)))
        except Exception:
            conn.send(("error", traceback.format_exc()))


def per_copy(scenario, n_envs: int, where: str) -> list | None:
    """``scenario`` as one scenario per env copy (a list or tuple of ``n_envs``), or None for one
    scenario shared by all; a list of another length is an EnvUsageError."""
    if isinstance(scenario, list | tuple):
        if len(scenario) != n_envs:
            raise EnvUsageError(f"{where}: {len(scenario)} scenarios for {n_envs} env copies "
                                "(give one, or one per copy)")
        return list(scenario)
    return None


class VecEnv:
    """``n_envs`` copies of one scenario (or a list of one per copy: domain randomization, all
    sharing :data:`twin.world.BATCH_SHARED`); ``subprocess=True`` steps all shares of them but the
    first in worker processes, one per core."""

    def __init__(self, scenario, n_envs: int, seed: int, discrete: bool = False, subprocess: bool = False,
                 copy_offset: int = 0):
        """``copy_offset``: this VecEnv's copy i is copy ``copy_offset + i`` of ``seed``'s numbering, so
        VecEnvs over consecutive slices hold the same data as one over them all (``agents.ray_vec``)."""
        if isinstance(n_envs, bool) or not isinstance(n_envs, numbers.Integral) or n_envs < 1:
            raise EnvUsageError(f"VecEnv: n_envs must be a positive int, got {n_envs!r:.40} ({type(n_envs).__name__})")
        self.n_envs = n_envs = int(n_envs)
        seed = check_seed(seed, "VecEnv", optional=False)
        if isinstance(copy_offset, bool) or not isinstance(copy_offset, numbers.Integral) or copy_offset < 0:
            raise EnvUsageError(f"VecEnv: copy_offset must be a non-negative int, got {copy_offset!r:.40}")
        seeds = [int(s) for s in np.random.SeedSequence(seed).generate_state(copy_offset + n_envs)[copy_offset:]]
        self.scenarios = per_copy(scenario, n_envs, "VecEnv")
        probe = make_env(self.scenarios[0] if self.scenarios else scenario)
        self.agent_names = list(probe.possible_agents)
        self.n_agents = len(probe.possible_agents)
        self.discrete = discrete
        self.n_actions = len(action_table())
        self._alive = None
        self.obs_dim = probe.obs_dim
        self.state_dim = probe.state_dim
        self.scenario = probe.scenario
        self.subprocess = subprocess
        self.conns, self.procs = [], []
        n_shares = min(n_envs, os.cpu_count() or 1) if subprocess else 1
        self._slices = np.array_split(np.arange(n_envs), n_shares)
        own = self._slices[0]
        self._own = slice(0, len(own))
        if n_shares > 1:
            self._start_workers(seeds, discrete)
        try:
            self.batch = BatchEnv([self.scenarios[i] for i in own] if self.scenarios else probe.scenario,
                                  [seeds[i] for i in own], discrete)
            self._gather()  # every worker has built its batch
        except BaseException:
            self.close()
            raise

    def _start_workers(self, seeds, discrete) -> None:
        """One worker process for each share of the copies but the first (this process steps that
        one), each stepping its share as one batch."""
        for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
            os.environ.setdefault(var, "1")  # inherited by the workers: one BLAS thread each
        ctx = mp.get_context("spawn")
        for sl in self._slices[1:]:
            parent, child = ctx.Pipe()
            scenario = [self.scenarios[i] for i in sl] if self.scenarios else self.scenario
            p = ctx.Process(target=_worker, args=(child, scenario, [seeds[i] for i in sl], discrete), daemon=True)
            p.start()
            child.close()
            self.conns.append(parent)
            self.procs.append(p)

    def _gather(self) -> list:
        out = []
        for k, c in enumerate(self.conns):
            try:
                status, payload = _recv(c)
            except EOFError:
                raise WorkerError(f"env worker {k} died (exit code {self.procs[k].exitcode})") from None
            if status == "error":
                raise WorkerError(f"env worker {k} raised:\n{payload}")
            out.append(payload)
        return out

    def _run(self, cmd: str, actions: np.ndarray | None = None) -> list:
        """``cmd`` ("reset" or "step") on every share: the workers' first, then this process's;
        the results in copy order. The workers' answers are read even if this process's share raised."""
        for c, sl in zip(self.conns, self._slices[1:], strict=True):
            c.send((cmd, None if actions is None else actions[sl]))
        try:
            own = self.batch.reset() if cmd == "reset" else self.batch.step(actions[self._own])
        finally:
            rest = self._gather()
        return [own, *rest]

    def reset(self):
        parts = self._run("reset")
        out = parts[0] if len(parts) == 1 else tuple(np.concatenate(x) for x in zip(*parts, strict=True))
        self._alive = out[1]
        return out

    def _checked_actions(self, actions) -> np.ndarray:
        """``actions`` as an array once the whole batch passes, or EnvUsageError (no copy has moved)."""
        if self._alive is None:
            raise EnvUsageError("VecEnv.step: call reset() before step()")
        try:
            a = np.asarray(actions)
        except (ValueError, TypeError) as e:
            raise EnvUsageError(f"VecEnv.step: actions are not an array ({type(actions).__name__}: {e})") from None
        if self.discrete:
            want, kinds, what = (self.n_envs, self.n_agents), "biu", f"ints in [0, {self.n_actions})"
        else:
            want, kinds, what = (self.n_envs, self.n_agents, ACTION_DIM), "biuf", "finite numbers"
        if a.shape != want or a.dtype.kind not in kinds:
            raise EnvUsageError(f"VecEnv.step: actions have shape {a.shape} and dtype {a.dtype}, "
                                f"expected {want} {what}")
        live = a[self._alive]
        bad = (live < 0) | (live >= self.n_actions) if self.discrete else ~np.isfinite(live)
        if bad.any():
            row = int(np.argmax(bad.reshape(len(live), -1).any(1)))
            e, i = np.argwhere(self._alive)[row]
            raise EnvUsageError(f"VecEnv.step: action for {self.agent_names[i]!r} in env copy {e} is {a[e, i]}, "
                                f"expected {what}")
        return a

    def step(self, actions: np.ndarray) -> VecStep:
        parts = [VecStep.of_batch(r) for r in self._run("step", self._checked_actions(actions))]
        st = parts[0] if len(parts) == 1 else VecStep.concat(parts)
        self._alive = st.alive
        return st

    def close(self) -> None:
        for c in self.conns:
            try:
                c.send(("close", None))
            except (BrokenPipeError, OSError):
                pass
        for p in self.procs:
            p.join(timeout=5)
            if p.is_alive():
                p.terminate()
        self.conns, self.procs = [], []
