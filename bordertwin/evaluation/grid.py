"""The evaluation grid: what to run (:class:`EvalSpec`), one cell of it (:class:`EpisodeKey`),
and :func:`run_group`, which flies a few episodes of one env key on one batch of worlds
(:func:`groups_of`; ``bordertwin eval --worlds K``) in whatever process it is sent to.

Every episode goes through :func:`agents.episode.run_episodes`, so metrics are
computed one way everywhere. Seeds are paired: episode (scenario, n_drones, seed,
sweep) is the same world for every policy.
"""

from __future__ import annotations

import itertools
import time
from dataclasses import asdict, dataclass, field

import numpy as np

from agents.episode import run_episodes
from agents.registry import make_policy
from bordertwin.keyvalues import parse_key_values
from twin.env import make_env, make_envs
from twin.metrics import coverage_bound_pct

CURVE_EVERY_S = 10.0  # coverage-over-time samples kept per episode


@dataclass(frozen=True)
class EpisodeKey:
    """One episode of the grid; ``sweep`` is '' or 'key=value;key=value'."""

    policy: str
    scenario: str
    n_drones: int
    seed: int
    sweep: str = ""
    steps: int = 0  # 0: the scenario's own episode length

    @property
    def id(self) -> str:
        return f"{self.policy}|{self.scenario}|{self.n_drones}|{self.seed}|{self.sweep}|{self.steps}"


@dataclass
class EvalSpec:
    """A whole evaluation: the cartesian product of its lists."""

    policies: list[str]  # built-in names or checkpoint paths
    scenarios: list[str]  # built-in names or TOML paths
    seeds: list[int]  # paired across policies
    drones: list[int]  # swarm sizes
    sweeps: list[list[tuple[str, object]]] = field(default_factory=lambda: [[]])  # each: one setting
    steps: int = 0  # 0: the scenario's episode length
    record_dir: str = ""  # '' : no recording; else one MCAP per episode here

    def episodes(self) -> list[EpisodeKey]:
        out = []
        for sc, n, sw, seed, pol in itertools.product(self.scenarios, self.drones, self.sweeps, self.seeds,
                                                      self.policies):
            out.append(EpisodeKey(pol, sc, n, seed, format_sweep(sw), self.steps))
        return out


def format_sweep(setting: list[tuple[str, object]]) -> str:
    return ";".join(f"{k}={v}" for k, v in setting)


def parse_sweep_string(sweep: str) -> list[tuple[str, object]]:
    """The setting of an :attr:`EpisodeKey.sweep` string back (the inverse of :func:`format_sweep`)."""
    return list(parse_key_values(sweep.split(";"), "--sweep").items()) if sweep else []


def split_overrides(setting: list[tuple[str, object]]) -> tuple[dict, dict]:
    """Scenario overrides (dotted keys) and policy parameters (keys starting 'policy.')."""
    scen, pol = {}, {}
    for k, v in setting:
        (pol if k.startswith("policy.") else scen)[k.removeprefix("policy.")] = v
    return scen, pol


def set_policy_params(policy, params: dict) -> None:
    """Set dotted attributes on ``policy.params`` (or the policy itself); ValueError if unknown, or if
    the params' own ``check()`` (where they have one) finds a value out of range."""
    for dotted, value in params.items():
        obj = getattr(policy, "params", policy)
        parts = dotted.split(".")
        for p in parts[:-1]:
            if not hasattr(obj, p):
                raise ValueError(f"policy '{policy.name}' has no parameter '{dotted}'")
            obj = getattr(obj, p)
        if not hasattr(obj, parts[-1]):
            raise ValueError(f"policy '{policy.name}' has no parameter '{dotted}'")
        old = getattr(obj, parts[-1])
        if isinstance(old, bool):
            if not isinstance(value, bool):
                raise ValueError(f"policy '{policy.name}' parameter '{dotted}' is a switch (true or false), "
                                 f"not {value!r}")
        elif isinstance(old, int | float):
            try:
                value = type(old)(value)
            except (TypeError, ValueError):
                raise ValueError(f"policy '{policy.name}' parameter '{dotted}' is a number "
                                 f"({type(old).__name__}), not {value!r}") from None
        setattr(obj, parts[-1], value)
    check = getattr(getattr(policy, "params", None), "check", None)
    if params and check is not None:
        check()


def build_env(key: EpisodeKey):
    scen, _ = split_overrides(parse_sweep_string(key.sweep))
    overrides = {"n_drones": key.n_drones, **scen}
    if key.steps:
        overrides["max_steps"] = key.steps
    return make_env(key.scenario, **overrides)


def build_policy(key: EpisodeKey, env):
    policy = make_policy(key.policy, env)
    _, pol = split_overrides(parse_sweep_string(key.sweep))
    set_policy_params(policy, pol)
    return policy


class _CoverageCurve:
    """Listener keeping coverage (%) every CURVE_EVERY_S seconds."""

    def on_reset(self, header) -> None:
        self.points: list[float] = []
        self.next_t = CURVE_EVERY_S

    def on_step(self, rec) -> None:
        if rec.t_s >= self.next_t - 1e-9:
            self.points.append(round(100.0 * rec.coverage_frac, 3))
            self.next_t += CURVE_EVERY_S


_ENV_CACHE: dict[tuple, list] = {}


def env_key(key: EpisodeKey) -> tuple:
    """What an episode's env is built from: episodes that share it can fly on one batch of worlds."""
    return (key.scenario, key.n_drones, key.sweep, key.steps)


def groups_of(keys: list[EpisodeKey], worlds: int) -> list[list[EpisodeKey]]:
    """The keys in order, cut into runs of at most ``worlds`` consecutive keys with one env key."""
    out: list[list[EpisodeKey]] = []
    for k in keys:
        if out and len(out[-1]) < worlds and env_key(out[-1][0]) == env_key(k):
            out[-1].append(k)
        else:
            out.append([k])
    return out


def run_group_safe(keys: list[EpisodeKey], record_dir: str = "") -> list[dict]:
    """:func:`run_group`, but an exception comes back as ``{"error": ..., **key}`` for each of its
    episodes instead of ending the whole grid (the harness reports it and ``--resume`` retries it)."""
    try:
        return run_group(keys, record_dir)
    except Exception as e:
        _ENV_CACHE.clear()
        return [asdict(key) | {"error": f"{type(e).__name__}: {e}"} for key in keys]


def _envs(keys: list[EpisodeKey]) -> list:
    """K envs for the keys (one env key), the worlds of one batch; kept for the next group."""
    ck = (*env_key(keys[0]), len(keys))
    if ck not in _ENV_CACHE:
        _ENV_CACHE.clear()
        if len(keys) == 1:
            _ENV_CACHE[ck] = [build_env(keys[0])]
        else:
            env = build_env(keys[0])
            _ENV_CACHE[ck] = make_envs(env.scenario, len(keys))
    return _ENV_CACHE[ck]


def run_group(keys: list[EpisodeKey], record_dir: str = "") -> list[dict]:
    """Fly the keys' episodes (one env key) on one batch of worlds and return their records: each
    key's fields, the scenario's ``name`` (``scenario_name``: what reports label it by), every metric,
    the physical coverage bound (``coverage_bound_pct``, :func:`twin.metrics.coverage_bound_pct`), the
    coverage curve; ``wall_s`` is the group's wall time over its episodes. Results are those of
    flying each alone (:func:`agents.episode.run_episodes`).
    Torch (camera CNN, learned policies) gets one thread: the grid runs one group per CPU, and
    several multi-threaded workers on the same cores run 5x slower."""
    import torch

    torch.set_num_threads(1)
    envs = _envs(keys)
    policies = [build_policy(key, env) for key, env in zip(keys, envs, strict=True)]
    curves = [_CoverageCurve() for _ in keys]
    recs = []
    if record_dir:
        from recorders import attach_recorders, close_recorders  # rerun is slow to import: only when recording

        recs = [attach_recorders(env, record_dir, _record_name(key), policy_name=key.policy, images=False, force=True)
                for key, env in zip(keys, envs, strict=True)]
    t0 = time.perf_counter()
    try:
        results = run_episodes(envs, policies, [key.seed for key in keys], [[c] for c in curves])
    finally:
        for env, r in zip(envs, recs, strict=False):
            close_recorders(env, r)
    wall = (time.perf_counter() - t0) / len(keys)
    out = []
    for key, env, metrics, curve in zip(keys, envs, results, curves, strict=True):
        values = {k: (None if isinstance(v, float) and np.isnan(v) else float(v)) for k, v in metrics.items()}
        values["steps_flown"] = values.pop("steps")
        values["coverage_bound_pct"] = coverage_bound_pct(env.scenario, env.episode_header())
        rec = asdict(key) | {"scenario_name": env.scenario.name} | values
        rec["wall_s"] = round(wall, 3)
        rec["coverage_curve_pct"] = curve.points
        out.append(rec)
    return out


def run_one(key: EpisodeKey, record_dir: str = "") -> dict:
    """Fly one episode and return its record (:func:`run_group` of one)."""
    return run_group([key], record_dir)[0]


def _record_name(key: EpisodeKey) -> str:
    name = f"{key.policy.replace('/', '_')}-{key.scenario.replace('/', '_')}-n{key.n_drones}-s{key.seed}"
    if key.sweep:
        name += "-" + "".join(c if c.isalnum() or c in ".=_" else "_" for c in key.sweep)
    return name
