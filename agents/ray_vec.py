"""Rollouts on Ray: the env copies of :class:`agents.vec.VecEnv` split over Ray actors, the learner local.

    vec = make_vec(exp, scenario, seed)        # VecEnv, or RayVecEnv when exp.backend == "ray"
    vec = RayVecEnv(scenario, n_envs=8, seed=0, workers=4, address=None)
    obs, alive, state = vec.reset()            # as VecEnv: (E, N, obs_dim), (E, N), (E, state_dim)
    step = vec.step(actions)                   # a VecStep over all E copies

:class:`RayVecEnv` is a drop-in for ``VecEnv`` (same arguments, methods, attributes and
arrays). Its ``n_envs`` copies are split into ``workers`` consecutive slices, each held by
one Ray actor (1 CPU) as an inline ``VecEnv`` over copies ``lo..hi-1`` (``copy_offset=lo``),
so every copy gets the seed it has in ``VecEnv(scenario, n_envs, seed)``: the data is the
same as a local run's, bit for bit on nodes of one CPU kind, for any ``workers``. ``step`` checks the whole batch
before any actor moves (VecEnv's check and messages), sends each actor its slice and
concatenates the answers in copy order. An actor that raises, or dies, is a
:class:`agents.vec.WorkerError` carrying its traceback; actors that cannot be placed
(a cluster with fewer free CPUs than ``workers``) are one after ``START_TIMEOUT_S``.

Ray is started by :func:`agents.ray_cluster.start_ray` (``address``, else ``RAY_ADDRESS``,
else a local instance with ``workers`` CPUs) unless it is already initialized;
``close()`` kills the actors and shuts Ray down only if this object started it.
``agents.scaffold.train`` holds one Ray session for the whole run (:func:`session`), so
curriculum stages reuse it.
"""

from __future__ import annotations

import contextlib
import numbers
import traceback

import numpy as np

from agents.ray_cluster import start_ray
from agents.vec import VecEnv, VecStep, WorkerError, per_copy
from twin.env import EnvUsageError, check_seed

START_TIMEOUT_S = 120.0
"""How long the actors may take to start (placed, env built) before the constructor gives up."""


class _Rollouts:
    """The Ray actor: an inline VecEnv over one slice; answers ("ok", result) or ("error", traceback)."""

    def __init__(self, scenario, n_envs: int, seed: int, discrete: bool, copy_offset: int):
        self.vec, self.error = None, None
        try:
            self.vec = VecEnv(scenario, n_envs, seed, discrete=discrete, subprocess=False, copy_offset=copy_offset)
        except Exception:
            self.error = traceback.format_exc()

    def spec(self):
        if self.error:
            return "error", self.error
        v = self.vec
        return "ok", {"agent_names": v.agent_names, "n_agents": v.n_agents, "n_actions": v.n_actions,
                      "obs_dim": v.obs_dim, "state_dim": v.state_dim, "scenario": v.scenario}

    def call(self, cmd: str, actions=None):
        try:
            return "ok", self.vec.reset() if cmd == "reset" else self.vec.step(actions)
        except Exception:
            return "error", traceback.format_exc()


class RayVecEnv:
    """``n_envs`` copies of one scenario (or a list of one per copy) over ``workers`` Ray actors; the
    same data as ``VecEnv``."""

    def __init__(self, scenario, n_envs: int, seed: int, discrete: bool = False, workers: int = 2,
                 address: str | None = None):
        for name, v in (("n_envs", n_envs), ("workers", workers)):
            if isinstance(v, bool) or not isinstance(v, numbers.Integral) or v < 1:
                raise EnvUsageError(f"RayVecEnv: {name} must be a positive int, got {v!r:.40} ({type(v).__name__})")
        if workers > n_envs:
            raise EnvUsageError(f"RayVecEnv: workers ({workers}) must be <= n_envs ({n_envs}): each holds >= 1 copy")
        self.n_envs, self.workers, self.address = int(n_envs), int(workers), address
        seed = check_seed(seed, "RayVecEnv", optional=False)
        self.discrete = discrete
        self._alive = None
        self.actors = []
        sizes = [self.n_envs // self.workers + (k < self.n_envs % self.workers) for k in range(self.workers)]
        bounds = np.concatenate([[0], np.cumsum(sizes)]).tolist()
        self.slices = [(lo, hi) for lo, hi in zip(bounds[:-1], bounds[1:], strict=True)]
        scenarios = per_copy(scenario, self.n_envs, "RayVecEnv")  # checked before Ray starts
        self.started = start_ray(address, self.workers)
        try:
            self._start_actors(scenarios or scenario, seed, discrete)
        except BaseException:
            self.close()
            raise

    def _start_actors(self, scenario, seed: int, discrete: bool) -> None:
        """``scenario``: one for every copy, or a list of one per copy (each actor gets its slice)."""
        import ray

        actor = ray.remote(num_cpus=1, max_restarts=0, max_task_retries=0)(_Rollouts)
        self.actors = [actor.remote(scenario[lo:hi] if isinstance(scenario, list) else scenario, hi - lo, seed,
                                    discrete, lo)
                       for lo, hi in self.slices]
        refs = [a.spec.remote() for a in self.actors]
        try:
            ready, _ = ray.wait(refs, num_returns=len(refs), timeout=START_TIMEOUT_S)
        except ray.exceptions.RayError as e:
            raise WorkerError(f"ray rollout workers did not start: {e}") from None
        if len(ready) < len(refs):
            cpus = ray.cluster_resources().get("CPU", 0)
            raise WorkerError(f"{len(refs) - len(ready)} of {self.workers} Ray rollout workers (1 CPU each) did not "
                              f"start within {START_TIMEOUT_S:g} s (the cluster has {cpus:g} CPUs)")
        spec = self._gather(refs)[0]
        for k, v in spec.items():
            setattr(self, k, v)

    def _gather(self, refs) -> list:
        import ray

        out = []
        for k, ref in enumerate(refs):
            lo, hi = self.slices[k]
            try:
                status, payload = ray.get(ref)
            except ray.exceptions.RayError as e:
                raise WorkerError(f"ray rollout worker {k} (env copies {lo}..{hi - 1}) died: {e}") from None
            if status == "error":
                raise WorkerError(f"ray rollout worker {k} (env copies {lo}..{hi - 1}) raised:\n{payload}")
            out.append(payload)
        return out

    def reset(self):
        res = self._gather([a.call.remote("reset") for a in self.actors])
        out = tuple(np.concatenate(x) for x in zip(*res, strict=True))
        self._alive = out[1]
        return out

    def step(self, actions: np.ndarray) -> VecStep:
        a = VecEnv._checked_actions(self, actions)  # the whole batch, before any actor moves
        res = self._gather([w.call.remote("step", a[lo:hi]) for w, (lo, hi) in zip(self.actors, self.slices,
                                                                                      strict=True)])
        st = VecStep.concat(res)
        self._alive = st.alive
        return st

    def close(self) -> None:
        if not (self.actors or self.started):
            return
        import ray

        for a in self.actors:
            with contextlib.suppress(Exception):
                ray.kill(a)
        self.actors = []
        if self.started:
            ray.shutdown()
            self.started = False


def make_vec(exp, scenario, seed: int, discrete: bool = False):
    """The rollouts ``exp`` asks for: a local :class:`VecEnv` (``exp.subprocess``) or, with
    ``exp.backend == "ray"``, a :class:`RayVecEnv` over ``exp.workers`` actors."""
    if exp.backend == "ray":
        return RayVecEnv(scenario, exp.n_envs, seed, discrete=discrete, workers=exp.workers, address=exp.ray_address)
    return VecEnv(scenario, exp.n_envs, seed, discrete=discrete, subprocess=exp.subprocess)


@contextlib.contextmanager
def session(exp):
    """Ray up for a whole training run when ``exp.backend == "ray"`` (one start, shared by the
    RayVecEnvs of every curriculum stage); shut down at the end if this started it."""
    started = exp.backend == "ray" and start_ray(exp.ray_address, exp.workers)
    try:
        yield
    finally:
        if started:
            import ray

            ray.shutdown()
