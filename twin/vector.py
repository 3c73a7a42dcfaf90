"""``BatchEnv``: K copies of the border env stepped as one batch, with dense array I/O for learners.

    env = BatchEnv("normal", seeds=[11, 12, 13])     # K = 3 worlds, one seed stream each
    obs, alive, state = env.reset()                  # (K, N, obs_dim) float32, (K, N) bool, (K, state_dim)
    (obs, alive, state), done = env.step(actions)    # actions (K, N, 5); discrete=True: (K, N) ints
    acted, reward, terminated, truncated, next_obs, next_state, infos = done

The K worlds live in one :class:`twin.world.WorldBatch` (physics, energy and the autopilot run
once for all K x N drones); each world has its own :class:`twin.env.BorderEnv` view for
observations, rewards and records, so a world of the batch is bit-identical to a single env
reset with the same seed and given the same actions (``tests/test_vector.py``).

``scenario`` is one scenario (a name, a path or a :class:`Scenario`) for every copy, or a list of
one per copy: copies may run different maps, weather and intruders, as long as the scenarios
agree on what the batch shares (:data:`twin.world.BATCH_SHARED`; otherwise a one-line
:class:`ScenarioError` naming the key before anything is built).

Copy k draws its episode seeds from ``numpy.random.default_rng(seeds[k])``; a finished episode
resets that copy at once and the others go on. ``acted[k, i]``: drone i was flying before the
step (the transition is for it); ``terminated[k, i]``: it was lost in the step;
``truncated[k, i]``: the episode hit its time limit with it flying (bootstrap from
``next_obs``, its real final observation, while ``obs`` is already the next episode's).
``infos[k]`` is {} unless copy k's episode ended in the step, then ``"episode"`` (the metrics
summary, :meth:`twin.metrics.EpisodeMetrics.summary`, plus ``episode_reward``, the team's
summed reward) and ``"reward_terms"`` (each term summed over drones and steps).
Rows of drones not flying are ignored in ``actions``; the caller checks the rest
(``agents.vec.VecEnv`` does, naming the copy and the drone).
"""

from __future__ import annotations

import numpy as np

from twin.config import Scenario, ScenarioError
from twin.env import REWARD_TERMS, BorderEnv, make_envs
from twin.metrics import EpisodeMetrics
from twin.records import ACTIVE
from twin.wrappers import action_table


class BatchEnv:
    def __init__(self, scenario: str | Scenario | list[str | Scenario], seeds: list[int], discrete: bool = False):
        if len(seeds) < 1:
            raise ValueError("BatchEnv: seeds must hold at least one seed (one per copy)")
        if not isinstance(scenario, str | Scenario) and len(scenario) != len(seeds):
            raise ValueError(f"BatchEnv: {len(scenario)} scenarios for {len(seeds)} seeds")
        self.envs = make_envs(scenario, len(seeds))
        self.scenario = sc = self.envs[0].scenario
        self.batch = self.envs[0].world.batch
        if self.envs[0].pixels:
            raise ValueError(f"BatchEnv: {sc.name}: sensor.obs_mode 'pixels' gives dict observations; the "
                             "batched twin returns vector observations only (obs_mode 'vector')")
        self.rngs = [np.random.default_rng(s) for s in seeds]
        self.metrics = [EpisodeMetrics(tracking_stride=0) for _ in self.envs]  # learners log no tracking quality
        for env, m in zip(self.envs, self.metrics, strict=True):
            env.add_listener(m)
        self.n = self.batch.n
        self.obs_dim, self.state_dim = self.envs[0].obs_dim, self.envs[0].state_dim
        for env in self.envs[1:]:
            if (env.obs_dim, env.state_dim) != (self.obs_dim, self.state_dim):
                raise ScenarioError(f"BatchEnv: scenario '{env.scenario.name}' has observations of "
                                    f"{env.obs_dim} and state of {env.state_dim} values, '{sc.name}' "
                                    f"{self.obs_dim} and {self.state_dim}: they cannot share a batch")
        self.table = action_table() if discrete else None
        self.alive = np.zeros((self.batch.k, self.n), dtype=bool)
        self._ep_reward = [0.0] * self.batch.k
        self._ep_terms = [dict.fromkeys(REWARD_TERMS, 0.0) for _ in self.envs]

    def reset(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Start a new episode in every copy: (obs, alive, state)."""
        cur = [self._reset_copy(k) for k in range(self.batch.k)]
        return tuple(np.stack(x) for x in zip(*cur, strict=True))

    def _reset_copy(self, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        env = self.envs[k]
        self._ep_reward[k] = 0.0
        self._ep_terms[k] = dict.fromkeys(REWARD_TERMS, 0.0)
        obs, _ = env.reset(seed=int(self.rngs[k].integers(0, 2**31 - 1)))
        self.alive[k] = env.world.alive
        return self._dense(env, obs), self.alive[k].copy(), env.state()

    def _dense(self, env: BorderEnv, obs: dict) -> np.ndarray:
        o = np.zeros((self.n, self.obs_dim), dtype=np.float32)
        for a, v in obs.items():
            o[env.agent_index[a]] = v
        return o

    def step(self, actions: np.ndarray):
        """Step every copy; see the module docstring for what comes back."""
        a = self.table[np.asarray(actions, dtype=np.intp)] if self.table is not None else np.asarray(actions)
        a = np.where((self.batch.status == ACTIVE).reshape(self.batch.k, self.n, 1), a, 0.0).astype(np.float64)
        outs = self.batch.step(a)
        fulls = BorderEnv._obs_matrices(self.envs, [np.nonzero(out.alive_before)[0] for out in outs])
        cur, done = [], []
        for k, (env, out, full) in enumerate(zip(self.envs, outs, fulls, strict=True)):
            c, d = self._finish(k, env, out, *env._step_arrays(out, full))
            cur.append(c)
            done.append(d)
        cur = tuple(np.stack(x) for x in zip(*cur, strict=True))
        acted, rew, term, trunc, nobs, nstate, infos = zip(*done, strict=True)
        return cur, (np.stack(acted), np.stack(rew), np.stack(term), np.stack(trunc), np.stack(nobs),
                     np.stack(nstate), list(infos))

    def _finish(self, k: int, env: BorderEnv, out, idx, full, rewards, terms, trunc: bool):
        """Copy k's dense results of the step ``out`` (and its reset, if its episode ended)."""
        acted = self.alive[k].copy()
        r = np.zeros(self.n, dtype=np.float32)
        r[idx] = rewards[idx]
        terminated = out.lost & acted
        truncated = acted & ~out.lost & trunc
        sums = self._ep_terms[k]
        for name, v in terms.items():
            sums[name] += float(np.asarray(v, dtype=float)[idx].sum())
        self._ep_reward[k] += float(r.sum())
        next_obs = np.zeros((self.n, self.obs_dim), dtype=np.float32)
        next_obs[idx] = full
        next_state = env.state()
        info = {}
        if env.agents:
            self.alive[k] = env.world.alive
            cur = (next_obs, self.alive[k].copy(), next_state)
        else:
            info = {"episode": {**self.metrics[k].summary(), "episode_reward": self._ep_reward[k]},
                    "reward_terms": dict(sums)}
            cur = self._reset_copy(k)
        return cur, (acted, r, terminated, truncated, next_obs, next_state, info)
