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
        self._ep_reward = np.zeros(self.batch.k)  # each copy's episode so far: the team's summed reward
        self._ep_terms = np.zeros((self.batch.k, len(REWARD_TERMS)))  # and each term's sum, REWARD_TERMS order

    def reset(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Start a new episode in every copy: (obs, alive, state)."""
        cur = [self._reset_copy(k) for k in range(self.batch.k)]
        return tuple(np.stack(x) for x in zip(*cur, strict=True))

    def _reset_copy(self, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        env = self.envs[k]
        self._ep_reward[k] = 0.0
        self._ep_terms[k] = 0.0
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
        acted = self.alive.copy()
        fulls = BorderEnv._obs_matrices(self.envs, [np.nonzero(out.alive_before)[0] for out in outs])
        rewards, terms, trunc = BorderEnv._step_all(self.envs, outs)
        next_state = BorderEnv._states(self.envs)
        next_obs = np.zeros((self.batch.k, self.n, self.obs_dim), dtype=np.float32)
        next_obs[acted] = np.concatenate(fulls)
        r = np.where(acted, rewards, 0.0).astype(np.float32)
        lost = np.stack([out.lost for out in outs])
        self._ep_reward += r.sum(axis=1)
        self._ep_terms += self._term_sums(terms, acted)
        self.alive[:] = self.batch.alive.reshape(self.batch.k, self.n)
        cur_obs, cur_state, infos = next_obs.copy(), next_state.copy(), [{} for _ in self.envs]
        for k, env in enumerate(self.envs):
            if not env.agents:
                infos[k] = self._episode_info(k)
                cur_obs[k], _, cur_state[k] = self._reset_copy(k)
        return (cur_obs, self.alive.copy(), cur_state), (acted, r, lost & acted, acted & ~lost & trunc[:, None],
                                                          next_obs, next_state, infos)

    @staticmethod
    def _term_sums(terms: dict[str, np.ndarray], acted: np.ndarray) -> np.ndarray:
        """(K, len(REWARD_TERMS)): each copy's reward terms (K, N) summed over the drones that acted,
        each sum over those drones' values alone (np.compress keeps each term's row contiguous, which numpy
        sums as it sums the row alone; a strided row would round differently)."""
        stacked = np.stack([terms[name] for name in REWARD_TERMS], axis=1)
        return np.stack([np.compress(row, stacked[k], axis=1).sum(axis=1) for k, row in enumerate(acted)])

    def _episode_info(self, k: int) -> dict:
        """Copy k's info at the end of its episode (module docstring)."""
        return {"episode": {**self.metrics[k].summary(), "episode_reward": float(self._ep_reward[k])},
                "reward_terms": dict(zip(REWARD_TERMS, self._ep_terms[k].tolist(), strict=True))}
