"""The evaluation grid: what to run (:class:`EvalSpec`), one cell of it (:class:`EpisodeKey`),
and :func:`run_one`, which flies one episode in whatever process it is sent to.

Every episode goes through :func:`agents.episode.run_episode`, so metrics are
computed one way everywhere. Seeds are paired: episode (scenario, n_drones, seed,
sweep) is the same world for every policy.
"""

from __future__ import annotations

import itertools
import time
from dataclasses import asdict, dataclass, field

import numpy as np

from agents.episode import run_episode
from agents.registry import make_policy
from bordertwin.keyvalues import parse_key_values
from twin.env import make_env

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
    """Set dotted attributes on ``policy.params`` (or the policy itself); ValueError if unknown."""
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
        if isinstance(old, int | float):
            try:
                value = type(old)(value)
            except (TypeError, ValueError):
                raise ValueError(f"policy '{policy.name}' parameter '{dotted}' is a number "
                                 f"({type(old).__name__}), not {value!r}") from None
        setattr(obj, parts[-1], value)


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


_ENV_CACHE: dict[tuple, object] = {}


def run_one_safe(key: EpisodeKey, record_dir: str = "") -> dict:
    """:func:`run_one`, but an exception comes back as ``{"error": ..., **key}`` instead of
    ending the whole grid (the harness reports it and ``--resume`` retries it)."""
    try:
        return run_one(key, record_dir)
    except Exception as e:
        _ENV_CACHE.clear()
        return asdict(key) | {"error": f"{type(e).__name__}: {e}"}


def run_one(key: EpisodeKey, record_dir: str = "") -> dict:
    """Fly one episode and return its record: the key's fields, every metric, the coverage curve.
    Torch (camera CNN, learned policies) gets one thread: the grid runs one episode per
    CPU, and several multi-threaded workers on the same cores run 5x slower."""
    import torch

    torch.set_num_threads(1)
    ck = (key.scenario, key.n_drones, key.sweep, key.steps)
    if ck not in _ENV_CACHE:
        _ENV_CACHE.clear()
        _ENV_CACHE[ck] = build_env(key)
    env = _ENV_CACHE[ck]
    policy = build_policy(key, env)
    curve = _CoverageCurve()
    recs = []
    if record_dir:
        from recorders import attach_recorders, close_recorders  # rerun is slow to import: only when recording

        name = f"{key.policy.replace('/', '_')}-{key.scenario.replace('/', '_')}-n{key.n_drones}-s{key.seed}"
        if key.sweep:
            name += "-" + "".join(c if c.isalnum() or c in ".=_" else "_" for c in key.sweep)
        recs = attach_recorders(env, record_dir, name, policy_name=key.policy, images=False, force=True)
    t0 = time.perf_counter()
    try:
        metrics = run_episode(env, policy, seed=key.seed, listeners=[curve])
    finally:
        if recs:
            close_recorders(env, recs)
    wall = time.perf_counter() - t0
    values = {k: (None if isinstance(v, float) and np.isnan(v) else float(v)) for k, v in metrics.items()}
    values["steps_flown"] = values.pop("steps")
    rec = asdict(key) | values
    rec["wall_s"] = round(wall, 3)
    rec["coverage_curve_pct"] = curve.points
    return rec
