"""``BorderEnv``: a drone swarm guarding a border corridor, as a PettingZoo ParallelEnv.

    env = twin.make_env("normal", seed=0, n_drones=20)
    obs, infos = env.reset(seed=0)
    while env.agents:
        actions = {a: env.action_space(a).sample() for a in env.agents}
        obs, rewards, terminations, truncations, infos = env.step(actions)

Agents are ``drone_0`` .. ``drone_{N-1}``. A drone that crashes, runs flat or
fails is terminated in that step and leaves ``env.agents``; at ``max_steps`` all
remaining drones are truncated.

``step(actions)`` takes a dict {agent: action}. An action for a live agent is an
array-like of shape (5,) of finite real numbers (floats, ints, or bools as 0 and 1,
as gymnasium's ``Box.contains`` takes them); finite values outside [-1, 1] are
clipped to it. A live agent missing from the dict hovers (zero action). Actions for
agents that are already done (in ``possible_agents`` but no longer in ``agents``)
are ignored whatever they hold, as PettingZoo's AEC API steps done agents with
``None``; the observations of a step include the agents that ended in it, so a
policy that maps every observation to an action is fine. ``reset`` takes ``seed``
None or a non-negative int of any size (as ``numpy.random.default_rng``) and
``options`` None or a dict: the env defines no options and ignores its keys
(PettingZoo's API test passes an arbitrary one). Misuse raises
:class:`EnvUsageError` naming the agent or argument and what was expected, before
anything changes: step, state or oracle before ``reset``, step after the episode
ended (``agents`` empty), a key that is not an agent, a malformed action, a bad
seed or options.

Action (Box [-1, 1]^5): ``vx, vy`` horizontal velocity command as a fraction of
``max_speed_mps`` (norm clipped to 1), ``climb`` as a fraction of
``max_climb_mps``, ``scan`` (> 0: camera on, costs power), ``comm`` (> 0:
broadcast and relay this step, costs power).

Observation (Box [-1, 1], float32), in this order:

* own state (12): x, y (map-normalised), vx, vy (/ max speed), AGL (between
  min and max AGL), battery fraction, dx, dy and distance to the nearest base
  (/ corridor length), jamming level, in no-fly zone, docked;
* coverage patch (P x P): the drone's own knowledge of staleness
  (time since seen / tau, clipped) on the knowledge grid, centred on it, row-major
  from south-west; outside the corridor reads -1 (nothing to gain);
* coverage summary (R x C): mean staleness of its knowledge over blocks of the
  corridor (C along the border, R across it);
* neighbours (K x 5): for each peer heard this step, nearest first: dx, dy
  (/ radio range), d_alt (/ 100 m), battery, present flag (absent rows are 0);
* threats (M x 4): nearest alerts the drone knows of: dx, dy (/ 1 km), age
  (/ alert TTL), present flag;
* meta (3): agent index (-1 .. 1), fraction of the swarm alive, episode time.

``env.obs_slices`` maps each block's name (own, patch, summary, neighbors,
threats, meta) to its slice of the vector. ``env.obs_codec``
(:class:`twin.observation.ObservationCodec`) holds this layout and its scales, encodes
every observation and decodes features back to metres for policies.

With ``sensor.obs_mode = "pixels"`` (needs ``sensor.kind = "camera"``) each
observation is a dict: ``vector`` (the above) and ``pixels``, the drone's latest
camera frame ((H, W) uint8; zeros until it first scans).

``env.state()`` (for centralized critics): a coarse map of true coverage
staleness (state_rows x state_cols), then per drone (x, y, vx, vy, AGL,
battery, alive), then time and alive fraction.

Reward per drone, weights from ``[reward]``: +w_coverage * scale per newly
covered cell (or, with ``coverage_credit = "refresh"``, per unit of refresh: each
cell seen pays min(age / tau, 1); with ``"detect"``, refresh times the look's
detectability, :func:`twin.sensing.detectability`), +w_detection per intrusion
detected, -w_redundant * scale per redundant cell, the energy term,
-w_false_alarm per false alert, -w_crash once on loss by crash or empty battery,
-w_no_fly per step in a no-fly zone. The final reward mixes the individual sum
with the team mean: (1 - team_share) * own + team_share * mean.

The energy term, with E the battery energy the drone drew in the step (``energy_used_wh``:
rotor power of ``twin.energy`` plus camera, radio and avionics) and E_hover = hover power x
dt (camera and radio off), by ``reward.energy_form``:

* ``"hover_relative"`` (the default): -w_energy * (E / E_hover - 1): speed costs its physical
  power (a drone at the minimum-power speed, 8.7 m/s for the default drone, earns 0.24 w_energy
  per step against hovering, one at 21 m/s pays 0.83 w_energy more), hovering costs 0.
* ``"physical"``: -w_energy * E / E_hover, the energy drawn counted in hover-steps: the same
  price of speed plus w_energy per airborne step, which makes a drone on a pad (paying 0)
  better off than one patrolling at the training weights (docs/training.md).
* ``"above_hover"`` (the form before issue 16, kept to reproduce old runs):
  -w_energy * max(0, E / E_hover - 1), free up to hover power (14.7 m/s for the default
  drone), linear above.

A drone docked at the end of the step pays 0 (``above_hover``: a pad draws less than hover
anyway), a lost one nothing. Sizes and which form to train with: docs/training.md, "Energy
in the reward".

Infos are numbers only, with the same keys from ``reset`` and ``step``:
``infos[agent]["reward_terms"]`` {term: float} for each of ``REWARD_TERMS`` (zeros at reset),
``"battery_wh"`` (float) and ``"status"`` (int, an index into ``twin.records.DRONE_STATUS``:
0 active). TorchRL's ``PettingZooWrapper`` builds its info spec from the reset infos and
takes no nested dict: wrap the env in ``twin.torchrl_compat.FlatInfos`` first (keys
``"reward_terms/<term>"``; docs/interop.md).

``env.oracle()`` is the documented global view for baselines that are allowed
global knowledge (see :class:`OracleView`); policies that claim to be
decentralized may read only their own row of it.
"""

from __future__ import annotations

import functools
import numbers
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from twin.config import Scenario, ScenarioError, apply_overrides, load_scenario
from twin.observation import ObservationCodec, flag, frac_to_unit
from twin.records import ACTIVE, BATTERY_EMPTY, CRASHED, LANDED_OUT, EpisodeHeader, StepRecord
from twin.sensing import detectability, match_alerts
from twin.terrain import BorderMap, Grid
from twin.world import FAR_M, WorldBatch, WorldStep

ACTION_DIM = 5
REWARD_TERMS = ("coverage", "redundant", "energy", "detection", "false_alarm", "crash", "no_fly")
ACTION_EXPECTED = f"expected shape ({ACTION_DIM},) finite numbers in [-1, 1]"


class EnvUsageError(ValueError):
    """A call the env refuses (see the module docstring); the env is left as it was."""


def check_seed(seed, where: str = "reset", optional: bool = True) -> int | None:
    """``seed`` as an int (None stays None where ``optional``), or EnvUsageError: what
    ``numpy.random.default_rng`` takes as an int seed, any non-negative int; bools, floats and
    strings are refused rather than converted."""
    if seed is None and optional:
        return None
    if isinstance(seed, bool) or not isinstance(seed, numbers.Integral):
        what = "None or a non-negative int" if optional else "a non-negative int"
        raise EnvUsageError(f"{where}: seed must be {what}, got {seed!r:.40} ({type(seed).__name__})")
    if seed < 0:
        raise EnvUsageError(f"{where}: seed must be a non-negative int, got {int(seed)}")
    return int(seed)


def _checked_action(agent, v) -> np.ndarray:
    """One live agent's action as an array, or EnvUsageError naming the agent and the fault."""
    head = f"step: action for {agent!r}"
    if v is None or isinstance(v, str | bytes):
        raise EnvUsageError(f"{head} is {v!r:.40} ({type(v).__name__}), {ACTION_EXPECTED}")
    try:
        x = np.asarray(v)
    except (ValueError, TypeError) as e:
        raise EnvUsageError(f"{head} is not an array of numbers ({type(v).__name__}: {e}), {ACTION_EXPECTED}") from None
    if x.dtype.kind not in "biuf":
        raise EnvUsageError(f"{head} has dtype {x.dtype} ({type(v).__name__}), {ACTION_EXPECTED}")
    if x.shape != (ACTION_DIM,):
        raise EnvUsageError(f"{head} has shape {x.shape}, {ACTION_EXPECTED}")
    bad = ~np.isfinite(x)
    if bad.any():
        k = int(np.argmax(bad))
        raise EnvUsageError(f"{head} has {'NaN' if np.isnan(x[k]) else x[k]} at index {k}, {ACTION_EXPECTED}")
    return x


@dataclass(frozen=True)
class OracleView:
    """Global facts at the current step, for baselines that may use them.

    Central control may use all of it; a decentralized baseline uses row ``i`` of
    ``knowledge_last_seen`` and ``neighbors`` only (what drone i itself knows).
    Ground-truth intruder positions are deliberately absent."""

    t_s: float
    alive: np.ndarray
    pos_m: np.ndarray
    vel_mps: np.ndarray
    agl_m: np.ndarray
    battery_wh: np.ndarray
    battery_capacity_wh: float
    docked: np.ndarray
    command_ok: np.ndarray  # orders from a base reach this drone this step
    neighbors: np.ndarray  # (N, K) peers heard this step, -1 padded
    knowledge_last_seen: np.ndarray  # (N, kr * kc) each drone's own coverage knowledge
    knowledge_grid: Grid
    knowledge_corridor: np.ndarray  # (kr * kc,) bool
    coverage_last_seen: np.ndarray  # (rows, cols) truth grid
    revisit_window_s: float
    map: BorderMap
    hover_power_w: float
    cruise_speed_mps: float  # minimum-power airspeed of the rotor model
    max_speed_mps: float
    footprint_half_width_m: np.ndarray  # at the current AGL
    track_id: np.ndarray  # (T,) the live tracks (twin.tracking): tentative and confirmed
    track_xy: np.ndarray  # (T, 2) their estimated positions
    track_state: np.ndarray  # (T,) int8 index into twin.records.TRACK_STATES
    track_known: np.ndarray  # (N, T) bool: which drones know each (a decentralized baseline reads row i)
    battery_floor_wh: float  # the charge at which the autopilot lands a drone where it is (critical failsafe)
    _home_legs: Callable = field(repr=False, compare=False)  # twin.world.World.home_legs, computed when read

    @functools.cached_property
    def home_legs(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Each drone's own return-to-home estimate, as its autopilot makes it (twin.world.World.home_legs):
        (N,) each, the base it costs the least energy to reach (index into ``map.base_xy``), the battery
        energy to get there (inf where no base can be reached) and the ground speed the way there makes
        against the wind estimate. Computed on first read (about 0.1 ms at 20 drones)."""
        return self._home_legs()

    @property
    def home_base(self) -> np.ndarray:
        return self.home_legs[0]

    @property
    def home_energy_wh(self) -> np.ndarray:
        return self.home_legs[1]

    @property
    def home_ground_speed_mps(self) -> np.ndarray:
        return self.home_legs[2]


def make_env(scenario: str | Scenario = "normal", *, seed: int | None = None, **overrides) -> BorderEnv:
    """Build a BorderEnv from a built-in name, a TOML path or a Scenario, with overrides."""
    sc = scenario if isinstance(scenario, Scenario) else load_scenario(scenario)
    sc = apply_overrides(sc, **overrides)
    env = BorderEnv(sc)
    if seed is not None:
        env.reset(seed=seed)
    return env


def make_envs(scenario: str | Scenario | list[str | Scenario] = "normal", k: int | None = None,
              **overrides) -> list[BorderEnv]:
    """K PettingZoo envs that are the worlds of one :class:`WorldBatch`: ``scenario`` for each of
    ``k``, or a list of one per world (each with ``overrides``). Step them together with
    :func:`agents.episode.run_episodes` (or ``twin.vector.BatchEnv`` for arrays); one alone
    cannot step (``World.step``)."""
    names = [scenario] * (1 if k is None else k) if isinstance(scenario, str | Scenario) else list(scenario)
    loaded: dict = {}
    scs = []
    for s in names:
        key = s if isinstance(s, str) else id(s)
        if key not in loaded:
            loaded[key] = apply_overrides(s if isinstance(s, Scenario) else load_scenario(s), **overrides)
        scs.append(loaded[key])
    batch = WorldBatch(scs)
    return [BorderEnv(sc, batch, i) for i, sc in enumerate(scs)]


class BlockMean:
    """The mean of values over blocks of cells (cells outside ``mask`` left out, an empty block 0),
    as float32: sums in a fixed order, so the result does not depend on BLAS or its thread count
    (a matrix product's float32 sums did, and inline and worker-process envs differed)."""

    def __init__(self, block: np.ndarray, mask: np.ndarray, n_blocks: int):
        cells = np.nonzero(mask)[0]
        self.order = cells[np.argsort(block[cells], kind="stable")]
        counts = np.bincount(block[cells], minlength=n_blocks)
        self.blocks = np.nonzero(counts)[0]
        self.starts = (np.cumsum(counts) - counts)[self.blocks]
        self.inv_count = 1.0 / counts[self.blocks]
        self.n_blocks = n_blocks

    def __call__(self, values: np.ndarray) -> np.ndarray:
        """``values`` (..., cells) -> (..., n_blocks) float32."""
        return self.of_ordered(np.asarray(values, dtype=np.float64)[..., self.order])

    def of_ordered(self, values: np.ndarray) -> np.ndarray:
        """The same from the values of the cells ``order`` names, in that order (..., len(order)) float64."""
        out = np.zeros((*values.shape[:-1], self.n_blocks), dtype=np.float32)
        if len(self.order):
            out[..., self.blocks] = np.add.reduceat(values, self.starts, axis=-1) * self.inv_count
        return out


def _groups(envs: list[BorderEnv], key) -> list[list[int]]:
    """The indices of ``envs`` grouped by ``key(env)``, in order."""
    out: dict = {}
    for j, env in enumerate(envs):
        out.setdefault(key(env), []).append(j)
    return list(out.values())


def _view_key(env: BorderEnv) -> tuple[int, int, int]:
    """What the envs whose observations and states are encoded together share: batch, scenario and map."""
    return id(env.world.batch), id(env.scenario), id(env.map)


def _batch_rows(envs: list[BorderEnv]) -> slice | np.ndarray:
    """The rows of their batch's per-drone arrays that the envs' worlds hold, env by env: a slice
    where the worlds are consecutive (a batch's worlds in order, or one world), else an index array."""
    n, start = envs[0].world.n, envs[0].world.rows.start
    if all(env.world.rows.start == start + j * n for j, env in enumerate(envs)):
        return slice(start, start + len(envs) * n)
    return np.concatenate([np.arange(env.world.rows.start, env.world.rows.stop) for env in envs])


def _team_means(own: np.ndarray, alive0: np.ndarray) -> np.ndarray:
    """(E, 1): each row's mean of ``own`` (E, N) over its drones ``alive0``, 0 where none, each summed as
    its own array (numpy's pairwise sum: a row with the others masked to 0 would round differently)."""
    flying, counts = own[alive0], alive0.sum(axis=1).tolist()
    ends = np.cumsum(counts).tolist()
    return np.array([[np.add.reduce(flying[e - c:e]) / c if c else 0.0] for c, e in zip(counts, ends, strict=True)])


# the step record's per-drone arrays: (record field, the batch's per-drone array)
_RECORD_DRONE_FIELDS = (
    ("pos_m", "pos"), ("vel_mps", "vel"), ("alt_msl_m", "alt_msl"), ("agl_m", "agl"), ("battery_wh", "battery_wh"),
    ("energy_used_wh", "energy_used_wh"), ("status", "status"), ("scanning", "scanning"),
    ("broadcasting", "broadcasting"), ("docked", "docked"), ("jammed", "jam"),
)


def _drone_records(envs: list[BorderEnv]) -> list[dict[str, np.ndarray]]:
    """Each env's per-drone step-record arrays, its rows of one copy of the batch's arrays for all the envs."""
    b, rows, n = envs[0].world.batch, _batch_rows(envs), envs[0].world.n
    copies = {f: getattr(b, name)[rows].copy() for f, name in _RECORD_DRONE_FIELDS}
    return [{f: v[j * n:(j + 1) * n] for f, v in copies.items()} for j in range(len(envs))]


class _ObsRows:
    """The drones to observe in some worlds of a batch: env ``envs[j]``'s drones ``idxs[j]``
    (sorted), stacked in that order. ``g``: their rows of the batch; ``world_k``: each one's world
    index in the batch; ``ends``: where each env's rows end; ``t_s``, ``step``: per world of the
    batch, its time and step count."""

    def __init__(self, envs: list[BorderEnv], idxs: list[np.ndarray]):
        batch = envs[0].world.batch
        self.envs, self.idxs = envs, idxs
        self.g = np.concatenate([env.world.rows.start + idx for env, idx in zip(envs, idxs, strict=True)])
        self.world_k = self.g // batch.n
        self.ends = np.cumsum([len(idx) for idx in idxs])
        self.t_s = np.array([w.t_s for w in batch.worlds])
        self.step = np.array([w.step_count for w in batch.worlds])

    def worlds(self):
        """(env, its drones, their slice of the stacked rows) for each env."""
        starts = self.ends - [len(idx) for idx in self.idxs]
        for env, idx, a, e in zip(self.envs, self.idxs, starts, self.ends, strict=True):
            yield env, idx, slice(int(a), int(e))


class BorderEnv(ParallelEnv):
    metadata = {"name": "bordertwin_v0", "render_modes": [], "is_parallelizable": True}

    def __init__(self, scenario: Scenario, batch: WorldBatch | None = None, index: int = 0):
        """``batch``, ``index``: this env is a view of world ``index`` of a :class:`WorldBatch` of
        ``scenario`` that its owner steps (``twin.vector.BatchEnv``); by default a batch of one."""
        self.scenario = sc = scenario
        self.world = (batch or WorldBatch(sc, 1)).worlds[index]
        if self.world.sc is not sc:
            raise ValueError(f"BorderEnv: world {index} of the batch runs scenario '{self.world.sc.name}', "
                             f"not '{sc.name}'")
        self.map = self.world.map
        n = sc.swarm.n_drones
        self.possible_agents = [f"drone_{i}" for i in range(n)]
        self.agent_index = {a: i for i, a in enumerate(self.possible_agents)}
        self.agents: list[str] = []
        o = sc.observation
        self.obs_codec = ObservationCodec(sc, self.map)  # layout and scaling; policies decode with it
        self.obs_slices = self.obs_codec.slices
        self.obs_dim = self.obs_codec.dim
        self.state_dim = o.state_rows * o.state_cols + 7 * n + 2
        self._obs_space = spaces.Box(-1.0, 1.0, (self.obs_dim,), np.float32)
        self.pixels = sc.sensor.obs_mode == "pixels"
        if self.pixels:  # Dict observation: the vector above plus the drone's latest camera frame
            if sc.sensor.kind != "camera":
                raise ScenarioError(f"{sc.source_path or sc.name}: key 'sensor.obs_mode': 'pixels' needs "
                                    "sensor.kind = 'camera'")
            r = sc.sensor.resolution_px
            self._obs_space = spaces.Dict({"vector": self._obs_space, "pixels": spaces.Box(0, 255, (r, r), np.uint8)})
        self._act_space = spaces.Box(-1.0, 1.0, (ACTION_DIM,), np.float32)
        self.state_space = spaces.Box(-1.0, 1.0, (self.state_dim,), np.float32)
        self._listeners: list = []
        self._build_summaries()
        speeds = np.linspace(0, sc.drone.max_speed_mps, 200)
        self.cruise_speed_mps = float(speeds[np.argmin(self.world.power.battery_power_w(speeds))])
        self.seed_used: int | None = None
        self._seed_rng: np.random.Generator | None = None
        self.rng: np.random.Generator | None = None

    def observation_space(self, agent):
        """The same space object for every agent and call, as PettingZoo asks."""
        return self._obs_space

    def action_space(self, agent):
        return self._act_space

    def _build_summaries(self) -> None:
        """The block means of the observation summary and of the state map, built once per map of a
        batch of worlds and shared by the envs on it."""
        shared, key = self.world.batch.shared, ("summaries", id(self.map))
        if key not in shared:
            o, cov = self.scenario.observation, self.world.coverage
            kx, ky = cov.kgrid.centers()
            gx, gy = self.map.grid.centers()
            shared[key] = (
                self._block_mean(kx.ravel(), ky.ravel(), cov.k_corridor, o.summary_rows, o.summary_cols),
                self._block_mean(gx.ravel(), gy.ravel(), self.map.corridor.ravel(), o.state_rows, o.state_cols))
        self._summary, self._state_map = shared[key]

    def _block_mean(self, x, y, mask, rows, cols) -> BlockMean:
        """The mean over corridor blocks (along x, across from the border) of values on these cells."""
        m = self.map
        bc = np.clip((x / m.length_m * cols).astype(int), 0, cols - 1)
        br = np.clip(((y - m.border_y(x)) / m.depth_m * rows).astype(int), 0, rows - 1)
        return BlockMean(br * cols + bc, mask, rows * cols)

    def add_listener(self, listener) -> None:
        """Attach an object with ``on_reset(header)``, ``on_step(record)`` and optionally
        ``on_close()``; attribute ``wants_coverage_grid = True`` adds the truth grid to records."""
        self._listeners.append(listener)

    def remove_listener(self, listener) -> None:
        self._listeners.remove(listener)

    def reset(self, seed: int | None = None, options: dict | None = None):
        seed = check_seed(seed)
        if options is not None and not isinstance(options, Mapping):
            raise EnvUsageError(f"reset: options must be None or a dict, got {type(options).__name__} {options!r:.40}")
        if seed is None:
            if self._seed_rng is None:
                self._seed_rng = np.random.default_rng()
            seed = int(self._seed_rng.integers(0, 2**31 - 1))
        else:
            self._seed_rng = np.random.default_rng(seed + 1_000_003)
        self.seed_used = int(seed)
        self.rng = np.random.default_rng(self.seed_used)
        events = self.world.reset(self.rng)
        self.agents = list(self.possible_agents)
        if self.pixels:
            r = self.scenario.sensor.resolution_px
            self._latest_frames = np.zeros((self.world.n, r, r), dtype=np.uint8)
        header = self.episode_header()
        for lis in self._listeners:
            lis.on_reset(header)
        self._pending_events = events
        obs = self._observations()
        zero = dict.fromkeys(REWARD_TERMS, 0.0)
        batt = self.world.battery_wh.tolist()
        infos = {a: {"reward_terms": dict(zero), "battery_wh": batt[i], "status": ACTIVE}
                 for i, a in enumerate(self.agents)}
        return obs, infos

    def step(self, actions: dict):
        return self._finish_step(self.world.step(self._action_matrix(actions)))

    def _finish_step(self, out: WorldStep):
        """Rewards, observations, infos and records of the step ``out`` that the world just took."""
        w = self.world
        idx, full, rewards, terms, trunc = self._step_arrays(out)
        obs = self._obs_dict(idx, full)
        rew, term, truncd, infos = {}, {}, {}, {}
        # Python floats for the whole swarm at once (tolist), then one dict per live agent
        term_lists = {k: np.asarray(v, dtype=float).tolist() for k, v in terms.items()}
        rew_l, lost_l, batt_l, status_l = (np.asarray(rewards, dtype=float).tolist(), out.lost.tolist(),
                                           w.battery_wh.tolist(), w.status.tolist())
        for i in idx.tolist():
            a = self.possible_agents[i]
            rew[a] = rew_l[i]
            term[a] = bool(lost_l[i])
            truncd[a] = bool(trunc and not lost_l[i])
            infos[a] = {
                "reward_terms": {k: v[i] for k, v in term_lists.items()},
                "battery_wh": batt_l[i],
                "status": status_l[i],
            }
        return obs, rew, term, truncd, infos

    def _step_arrays(self, out: WorldStep):
        """The step ``out``'s side effects (latest frames, ``agents``, listeners) and its results as
        arrays: (the drones that acted (A,), their observations (A, obs_dim), rewards (N,), reward
        terms {name: (N,)}, whether the episode hit its time limit)."""
        rewards, terms, trunc = self._step_all([self], [out])
        idx = np.nonzero(out.alive_before)[0]
        return idx, self._obs_matrix(idx), rewards[0], {k: v[0] for k, v in terms.items()}, bool(trunc[0])

    @staticmethod
    def _step_all(envs: list[BorderEnv], outs: list[WorldStep]):
        """The steps ``outs`` that the worlds of ``envs`` (of one batch) just took: their side effects
        (latest frames, ``agents``, listeners) and their results, row j env j's: rewards (E, N) and
        reward terms {name: (E, N)} float64, whether each episode hit its time limit (E,) bool."""
        terms, rewards = BorderEnv._rewards(envs, outs)
        trunc = np.array([env.world.step_count >= env.scenario.episode.max_steps for env in envs])
        drones = _drone_records(envs) if any(env._listeners for env in envs) else None
        for j, (env, out) in enumerate(zip(envs, outs, strict=True)):
            env._publish(out, bool(trunc[j]), rewards[j], {k: v[j] for k, v in terms.items()},
                         drones[j] if drones else None)
        return rewards, terms, trunc

    def _publish(self, out: WorldStep, trunc: bool, rewards: np.ndarray, terms: dict[str, np.ndarray],
                 drones: dict[str, np.ndarray] | None) -> None:
        """The step ``out``'s side effects: latest frames, ``agents``, and its record to the listeners
        (``drones``: the record's per-drone arrays, :func:`_drone_records`)."""
        w, lost = self.world, out.lost
        if self.pixels and w.sensor.frames is not None:
            self._latest_frames[w.sensor.frame_drones] = w.sensor.frames.images
        if trunc:
            self.agents = []
        else:
            self.agents = [a for a in self.agents if not lost[self.agent_index[a]]] if lost.any() else list(self.agents)
        if self._listeners:
            rec = self._record(out, rewards, terms, drones)
            for lis in self._listeners:
                lis.on_step(rec)

    def _require_reset(self, call: str) -> None:
        if self.rng is None:
            raise EnvUsageError(f"{call}: call reset() before {call}()")

    def _action_matrix(self, actions) -> np.ndarray:
        """The (N, 5) float64 actions asked for, zero rows for absent and done agents, or EnvUsageError.
        One vectorised check of the stacked actions; the per-agent loop runs only to name a fault."""
        self._require_reset("step")
        if not self.agents:
            raise EnvUsageError("step: the episode has ended (every agent is done): call reset()")
        if not isinstance(actions, Mapping):
            raise EnvUsageError(f"step: actions must be a dict {{agent: action}}, got {type(actions).__name__}")
        act = np.zeros((self.world.n, ACTION_DIM), dtype=np.float64)
        if not actions:
            return act
        try:
            idx = np.fromiter(map(self.agent_index.__getitem__, actions), np.intp, len(actions))
        except KeyError:
            bad = next(a for a in actions if a not in self.agent_index)
            names = self.possible_agents
            raise EnvUsageError(f"step: unknown agent {bad!r} (agents: {names[0]}..{names[-1]})") from None
        live = self.world.status[idx] == ACTIVE
        try:
            arr = np.asarray(list(actions.values()))
        except (ValueError, TypeError):
            arr = None
        if (arr is None or arr.shape != (len(idx), ACTION_DIM) or arr.dtype.kind not in "biuf"
                or not (np.isfinite(arr).all() or np.isfinite(arr[live]).all())):
            for a, v in actions.items():
                i = self.agent_index[a]
                if self.world.status[i] == ACTIVE:
                    act[i] = _checked_action(a, v)
            return act
        act[idx[live]] = arr[live]
        return act

    def _coverage_credit(self, outs: list[WorldStep], agl_m: np.ndarray) -> np.ndarray:
        """(E, N) coverage credit of the steps ``outs`` (``agl_m``: the AGL each drone scanned at)."""
        kind = self.scenario.reward.coverage_credit
        if kind == "new":
            return np.stack([out.new_cells for out in outs])
        refresh = np.stack([out.refresh_cells for out in outs])
        return refresh if kind == "refresh" else refresh * detectability(self.scenario, agl_m)

    def _energy_term(self, alive0: np.ndarray, energy_used_wh: np.ndarray, docked: np.ndarray) -> np.ndarray:
        """-w_energy x the step's energy in hover-steps (``reward.energy_form``, module docstring)."""
        r, w = self.scenario.reward, self.world
        hover_steps = energy_used_wh / (w.power.hover_power_w * w.dt_s / 3600.0)
        if r.energy_form == "above_hover":
            return -r.w_energy * np.maximum(0.0, hover_steps - 1.0) * alive0
        paid = hover_steps - 1.0 if r.energy_form == "hover_relative" else hover_steps
        return -r.w_energy * paid * (alive0 & ~docked)

    @staticmethod
    def _rewards(envs: list[BorderEnv], outs: list[WorldStep]) -> tuple[dict[str, np.ndarray], np.ndarray]:
        """Reward terms {name: (E, N)} and rewards (E, N), float64, of the steps ``outs`` of the envs'
        worlds (row j env j's), computed together for the envs on one scenario."""
        groups = _groups(envs, lambda env: id(env.scenario))
        if len(groups) == 1:
            return envs[0]._group_rewards(envs, outs)
        terms = {k: np.empty((len(envs), envs[0].world.n)) for k in REWARD_TERMS}
        rewards = np.empty((len(envs), envs[0].world.n))
        for js in groups:
            t, rewards[js] = envs[js[0]]._group_rewards([envs[j] for j in js], [outs[j] for j in js])
            for k, v in t.items():
                terms[k][js] = v
        return terms, rewards

    def _group_rewards(self, envs: list[BorderEnv], outs: list[WorldStep]) -> tuple[dict[str, np.ndarray], np.ndarray]:
        """:meth:`_rewards` of envs on this env's scenario."""
        r, b, rows = self.scenario.reward, self.world.batch, _batch_rows(envs)
        shape = (len(envs), self.world.n)
        alive0, lost = np.stack([out.alive_before for out in outs]), np.stack([out.lost for out in outs])
        st = b.status[rows].reshape(shape)
        lost_bad = lost & ((st == CRASHED) | (st == BATTERY_EMPTY) | (st == LANDED_OUT))
        terms = {
            "coverage": r.w_coverage * r.coverage_scale * self._coverage_credit(outs, b.agl[rows].reshape(shape)),
            "redundant": -r.w_redundant * r.coverage_scale * np.stack([out.redundant_cells for out in outs]),
            "energy": self._energy_term(alive0, b.energy_used_wh[rows].reshape(shape), b.docked[rows].reshape(shape)),
            "detection": r.w_detection * np.stack([out.detections for out in outs]),
            "false_alarm": -r.w_false_alarm * np.stack([out.false_alarms for out in outs]),
            "crash": -r.w_crash * lost_bad,
            "no_fly": -r.w_no_fly * b.in_no_fly[rows].reshape(shape),
        }
        own = sum(terms.values())
        rewards = np.where(alive0, (1 - r.team_share) * own + r.team_share * _team_means(own, alive0), 0.0)
        return {k: np.asarray(v, dtype=np.float64) for k, v in terms.items()}, rewards

    def _observations(self, include=None) -> dict:
        w = self.world
        idx = np.nonzero(w.alive if include is None else include)[0]
        return self._obs_dict(idx, self._obs_matrix(idx)) if len(idx) else {}

    def _obs_dict(self, idx: np.ndarray, full: np.ndarray) -> dict:
        """{agent: observation} for drones ``idx`` from their rows ``full`` of the observation matrix."""
        if self.pixels:
            return {self.possible_agents[i]: {"vector": full[k], "pixels": self._latest_frames[i].copy()}
                    for k, i in enumerate(idx)}
        return {self.possible_agents[i]: full[k] for k, i in enumerate(idx)}

    def _obs_matrix(self, idx: np.ndarray) -> np.ndarray:
        """The (len(idx), obs_dim) float32 observations of drones ``idx`` (sorted)."""
        return self._obs_matrices([self], [idx])[0]

    @staticmethod
    def _obs_matrices(envs: list[BorderEnv], idxs: list[np.ndarray]) -> list[np.ndarray]:
        """Each env's :meth:`_obs_matrix` of its drones ``idxs[j]``: one encoding for all the envs
        that view worlds of one batch on one scenario and map (every row's features are its own,
        so a world's rows come out as they do alone)."""
        out = [np.zeros((0, env.obs_dim), np.float32) for env in envs]
        live = [j for j, idx in enumerate(idxs) if len(idx)]
        for group in _groups([envs[j] for j in live], _view_key):
            js = [live[i] for i in group]
            rows = _ObsRows([envs[j] for j in js], [idxs[j] for j in js])
            parts = np.split(envs[js[0]]._encode_rows(rows), rows.ends[:-1])
            for j, part in zip(js, parts, strict=True):
                out[j] = part
        return out

    def _encode_rows(self, rows: _ObsRows) -> np.ndarray:
        """The observations of the drones ``rows`` of worlds on this env's scenario and map."""
        b, c, g = self.world.batch, self.obs_codec, rows.g
        pos = b.pos[g]
        rel = self.map.base_xy[None] - pos[:, None, :]
        bd = np.linalg.norm(rel, axis=2)
        nb = bd.argmin(1)
        r = np.arange(len(g))
        own = c.encode_own(pos, b.vel[g], b.agl[g], b.battery_wh[g], rel[r, nb], bd[r, nb], b.jam[g], b.in_no_fly[g],
                           b.docked[g])
        patch, summary = self._knowledge_obs(rows, pos)
        n_alive = b.alive.reshape(b.k, b.n).sum(axis=1)[rows.world_k]
        meta = c.encode_meta(g - rows.world_k * b.n, b.n, n_alive, rows.step[rows.world_k])
        return c.assemble(own, patch, summary, self._neighbor_obs(rows, pos), self._threat_obs(rows, pos), meta)

    def _knowledge_obs(self, rows: _ObsRows, pos: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Staleness patch around each drone and block summary, from its own coverage knowledge. Both
        encode only the cells they read: the patch's, and the corridor cells the summary averages
        (world by world, a world's cells fit the cache where the batch's do not)."""
        cov, codec, sm = self.world.coverage, self.obs_codec, self._summary  # grid and corridor: the map's
        kg = cov.kgrid
        kr, kc = kg.index(pos)
        half = codec.patch_cells // 2
        off = np.arange(-half, half + 1)
        rr = kr[:, None, None] + off[None, :, None]
        cc = kc[:, None, None] + off[None, None, :]
        valid = (rr >= 0) & (rr < kg.n_rows) & (cc >= 0) & (cc < kg.n_cols)
        flat = (np.clip(rr, 0, kg.n_rows - 1) * kg.n_cols + np.clip(cc, 0, kg.n_cols - 1)).reshape(len(pos), -1)
        seen_at, seen_frac = np.empty(flat.shape), np.empty((len(pos), sm.n_blocks), np.float32)
        for env, idx, r in rows.worlds():
            know = env.world.coverage.knowledge
            seen_at[r] = know.ravel()[flat[r] + (idx * know.shape[1])[:, None]]  # take_along_axis costs 3x
            seen = (know if len(idx) == env.world.n else know[idx])[:, sm.order]  # know[idx[:, None], order] costs 3x
            seen_frac[r] = sm.of_ordered((codec.encode_staleness(env.world.t_s - seen) + 1) / 2)
        patch = codec.encode_staleness(rows.t_s[rows.world_k][:, None] - seen_at)
        patch = np.where(valid.reshape(len(pos), -1) & cov.k_corridor[flat], patch, -1.0)
        return patch, frac_to_unit(seen_frac)

    def _neighbor_obs(self, rows: _ObsRows, pos: np.ndarray) -> np.ndarray:
        """The peers each drone heard this step, nearest first."""
        b, g = self.world.batch, rows.g
        nbr = b.nbr[g][:, : min(self.obs_codec.n_neighbors, b.nbr.shape[1])]
        j = np.maximum(nbr, 0) + (rows.world_k * b.n)[:, None]  # the peers' rows of the batch
        return self.obs_codec.encode_neighbors(b.pos[j] - pos[:, None, :], b.alt_msl[j] - b.alt_msl[g][:, None],
                                               b.battery_wh[j], nbr >= 0)

    def _threat_obs(self, rows: _ObsRows, pos: np.ndarray) -> np.ndarray:
        """The nearest fresh alerts each drone knows of. Each row's alerts are its world's, padded
        to the most any world holds with slots that sort last (unknown) and encode as the +0 of an
        absent threat (at ``FAR_M``, long ago: positive offset and age times present 0)."""
        c, n = self.obs_codec, len(pos)
        m = max(env.world.alerts_known.shape[1] for env in rows.envs)
        if not (c.n_threats and m):
            return c.encode_threats(np.zeros((n, 0, 2)), np.zeros((n, 0)), np.zeros((n, 0), bool))
        xy, t_alert, known = np.full((n, m, 2), FAR_M), np.full((n, m), -FAR_M), np.zeros((n, m), bool)
        for env, idx, r in rows.worlds():
            w = env.world
            a = w.alerts_known.shape[1]
            xy[r, :a], t_alert[r, :a] = w.alerts_xy, w.alerts_t
            known[r, :a] = w.alerts_known[idx] & (w.alerts_t >= w.t_s - c.alert_ttl_s)
        rel = xy - pos[:, None, :]
        dist = np.where(known, np.linalg.norm(rel, axis=2), np.inf)
        order = np.argsort(dist, axis=1, kind="stable")[:, : min(c.n_threats, m)]
        ok = np.isfinite(np.take_along_axis(dist, order, axis=1))
        relsel = np.take_along_axis(rel, order[..., None], axis=1)
        age = rows.t_s[rows.world_k][:, None] - np.take_along_axis(t_alert, order, axis=1)
        return c.encode_threats(relsel, age, ok)

    def state(self) -> np.ndarray:
        self._require_reset("state")
        return self._states([self])[0]

    @staticmethod
    def _states(envs: list[BorderEnv]) -> np.ndarray:
        """(E, state_dim) float32: each env's :meth:`state`, encoded together for the envs that view
        worlds of one batch on one scenario and map."""
        out = np.empty((len(envs), envs[0].state_dim))
        for js in _groups(envs, _view_key):
            out[js] = envs[js[0]]._encode_states([envs[j] for j in js])
        return np.clip(out, -1, 1, out=out).astype(np.float32)

    def _encode_states(self, envs: list[BorderEnv]) -> np.ndarray:
        """The (E, state_dim) states of envs on this env's scenario and map, before clipping."""
        smap, b, n, e = self._state_map, self.world.batch, self.world.n, len(envs)
        rows, tau_s = _batch_rows(envs), self.world.coverage.tau_s
        out = np.empty((e, self.state_dim))
        for j, env in enumerate(envs):  # world by world: a world's cells fit the cache, the batch's do not
            w = env.world  # staleness of only the cells the map averages (the corridor's)
            stale = np.clip((w.t_s - w.coverage.last_seen.ravel()[smap.order]) / tau_s, 0.0, 1.0).astype(np.float32)
            out[j, :smap.n_blocks] = frac_to_unit(smap.of_ordered(stale.astype(np.float64)))
        per = out[:, smap.n_blocks:-2].reshape(e, n, 7)
        alive = b.alive[rows].reshape(e, n)
        per[..., 0:6] = self.obs_codec.encode_kinematics(b.pos[rows], b.vel[rows], b.agl[rows],
                                                         b.battery_wh[rows]).reshape(e, n, 6)
        per[..., 6] = flag(alive)
        per[~alive, :6] = 0.0
        out[:, -2] = frac_to_unit(np.array([env.world.step_count for env in envs]) / self.scenario.episode.max_steps)
        out[:, -1] = frac_to_unit(alive.sum(axis=1) / n)  # count_nonzero over an axis costs 2x more
        return out

    def oracle(self) -> OracleView:
        self._require_reset("oracle")
        w, sc = self.world, self.scenario
        cov = w.coverage
        snap = w.tracks.snapshot()
        return OracleView(
            t_s=w.t_s,
            alive=w.alive.copy(),
            pos_m=w.pos.copy(),
            vel_mps=w.vel.copy(),
            agl_m=w.agl.copy(),
            battery_wh=w.battery_wh.copy(),
            battery_capacity_wh=sc.battery.capacity_wh,
            docked=w.docked.copy(),
            command_ok=w.command_ok.copy(),
            neighbors=w.nbr.copy(),
            knowledge_last_seen=cov.knowledge.copy(),
            knowledge_grid=cov.kgrid,
            knowledge_corridor=cov.k_corridor,
            coverage_last_seen=cov.last_seen.copy(),
            revisit_window_s=cov.tau_s,
            map=self.map,
            hover_power_w=w.power.hover_power_w,
            cruise_speed_mps=self.cruise_speed_mps,
            max_speed_mps=sc.drone.max_speed_mps,
            footprint_half_width_m=cov.half_width_m(w.agl),
            track_id=snap.ids,
            track_xy=snap.xy,
            track_state=snap.state,
            track_known=snap.known,
            battery_floor_wh=w.autopilot.floor_wh,
            _home_legs=w.home_legs(),
        )

    def episode_header(self) -> EpisodeHeader:
        sc, m, w = self.scenario, self.map, self.world
        return EpisodeHeader(
            scenario_name=sc.name,
            scenario_text=sc.source_text,
            scenario_path=sc.source_path,
            seed=int(self.seed_used if self.seed_used is not None else -1),
            n_drones=w.n,
            control_dt_s=sc.episode.control_dt_s,
            physics_substeps=sc.episode.physics_substeps,
            max_steps=sc.episode.max_steps,
            bounds_m=tuple(float(v) for v in m.bounds),
            border_xy=m.border_xy.copy(),
            corridor_cells=w.coverage.n_cells,
            cell_m=m.grid.cell_m,
            corridor_area_km2=m.corridor_area_km2,
            base_xy=m.base_xy.copy(),
            no_fly_polygons=m.no_fly_polygons,
            jam_center=m.jam_center.copy(),
            jam_radius_m=m.jam_radius_m.copy(),
            decoy_xy=w.decoys.xy.copy(),
            emitter_xy=w.decoys.emitter_xy.copy(),
            revisit_window_s=sc.coverage.revisit_window_s,
            hover_power_w=w.power.hover_power_w,
            battery_capacity_wh=sc.battery.capacity_wh,
            match_radius_m=sc.sensor.match_radius_m,
            fov_deg=sc.sensor.fov_deg,
        )

    def _record(self, out: WorldStep, rewards: np.ndarray, terms: dict[str, np.ndarray],
                drones: dict[str, np.ndarray]) -> StepRecord:
        """The step record of ``out``; ``rewards`` (N,), ``terms`` {name: (N,)} (float64) and ``drones``
        (the per-drone arrays, :func:`_drone_records`) become its own."""
        w = self.world
        act = np.nonzero(w.intruders.active)[0]
        intruder_xy = w.intruders.xy[act]
        covered, idle_mean, idle_max = w.coverage.summary(w.t_s)
        want_grid = any(getattr(lis, "wants_coverage_grid", False) for lis in self._listeners)
        events = tuple(self._pending_events) + tuple(out.events)
        self._pending_events = []
        return StepRecord(
            step=w.step_count,
            t_s=w.t_s,
            **drones,
            actions=out.actions.copy(),
            rewards=rewards,
            reward_terms=terms,
            intruder_id=act,
            intruder_xy=intruder_xy,
            intruder_kind=w.intruders.kind[act],
            intruder_detected=w.intruders.detected[act],
            alert_xy=out.alert_xy_m.copy(),
            alert_drone=out.alert_drone.copy(),
            alert_intruder=out.alert_intruder.copy(),
            alert_first=out.alert_first.copy(),
            coverage_frac=covered,
            new_cells=int(out.new_cells.sum()),
            idleness_mean_s=idle_mean,
            idleness_max_s=idle_max,
            events=events,
            coverage_last_seen=w.coverage.last_seen.astype(np.float32) if want_grid else None,
            camera_frames=self._camera_frames(),
            **self._track_fields(act, intruder_xy),
        )

    def _track_fields(self, act: np.ndarray, intruder_xy: np.ndarray) -> dict[str, np.ndarray]:
        """The step record's track arrays: the live tracks, each matched to the nearest intruder in
        the corridor (ids ``act``, positions ``intruder_xy``) within ``sensor.match_radius_m`` (ground
        truth, for analysis)."""
        ids, xy, cov, state = self.world.tracks.live_estimates()
        match = match_alerts(xy, intruder_xy, act, self.scenario.sensor.match_radius_m)
        return {"track_id": ids, "track_xy": xy, "track_cov": cov, "track_state": state, "track_intruder": match}

    def _camera_frames(self) -> dict[int, np.ndarray] | None:
        """This step's frames by drone, when the camera sensor runs and a listener sets ``wants_camera_frames``."""
        frames = getattr(self.world.sensor, "frames", None)
        if frames is None or not any(getattr(lis, "wants_camera_frames", False) for lis in self._listeners):
            return None
        return {int(i): frames.images[k].copy() for k, i in enumerate(self.world.sensor.frame_drones)}

    def close(self) -> None:
        for lis in self._listeners:
            if hasattr(lis, "on_close"):
                lis.on_close()

    def render(self):
        return None
