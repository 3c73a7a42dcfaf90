"""Training schedules: a single scenario, or the stages of a curriculum file.

``Schedule.from_arg("curriculum")`` reads ``twin.load_curriculum``; any other name
or path is a one-stage schedule that never promotes. A stage is promoted when the
mean of its ``promote_metric`` over the last ``min_episodes`` training episodes
finished in that stage reaches ``threshold``, or, so that one hard stage cannot
stall a run, when the stage has used ``stage_budget`` agent-steps (logged as
promotion "by budget"). The last stage is never left. ``state_dict`` /
``load_state_dict`` put the stage and its counters into checkpoints.

**Domain randomization**: ``Schedule.from_arg(FOLDER)`` is one stage over every scenario file
of a folder (``twin.scenario_files``, e.g. what ``bordertwin scenario generate`` writes): its
``pool``. The env copies fly scenarios drawn from it (:meth:`Schedule.rollout_scenarios`:
one per copy, without replacement while the pool is large enough, from a generator seeded
with the run's seed and the draw's number), and draw again once they have finished
``domain_episodes`` episodes each on average (:meth:`Schedule.draw_due`); evaluation flies
the folder's first file. The files must agree on what a batch shares
(:data:`twin.world.BATCH_SHARED`; ``--drones N`` sets one swarm size for all).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from twin import IsCurriculumError, Scenario, apply_overrides, load_curriculum, load_scenario, scenario_files
from twin.config import ScenarioError
from twin.world import check_batchable


@dataclass
class Stage:
    name: str
    scenario: Scenario
    promote_metric: str | None
    threshold: float
    min_episodes: int
    pool: tuple[Scenario, ...] = ()
    """domain randomization: the scenarios the env copies draw from (``scenario`` is the first)"""


def folder_stage(folder: str, **overrides) -> Stage:
    """The domain-randomization stage over a folder's scenario files, with overrides."""
    pool = tuple(apply_overrides(load_scenario(f), **overrides) for f in scenario_files(folder))
    try:
        check_batchable(list(pool))
    except ScenarioError as e:
        hint = " (--drones N gives every file one swarm size)" if "swarm.n_drones" in str(e) else ""
        raise ScenarioError(f"scenario folder {folder}: its files cannot share a batch: {e}{hint}") from None
    return Stage(Path(folder).name or "folder", pool[0], None, math.inf, 1, pool)


class Schedule:
    def __init__(self, stages: list[Stage], stage_budget: int = 0, seed: int = 0):
        self.stages = stages
        self.stage_budget = stage_budget  # agent-steps per stage before a forced promotion; 0: none
        self.seed = seed  # seeds the draws from a stage's pool
        self.index = 0
        self.stage_steps = 0
        self.recent: list[float] = []
        self.history: list[dict] = []
        self.draws = 0  # draws from a pool so far
        self.since_draw = 0  # training episodes finished since the last draw

    @classmethod
    def from_arg(cls, name: str, stage_budget: int = 0, max_stages: int = 0, seed: int = 0,
                 **overrides) -> Schedule:
        """A curriculum (``curriculum`` or a curriculum TOML; only its first ``max_stages``
        stages if > 0), a folder of scenario files (domain randomization) or a single
        scenario, with overrides."""
        if Path(name).is_dir():
            return cls([folder_stage(name, **overrides)], 0, seed)
        try:
            sc = load_scenario(name)
        except IsCurriculumError:
            cur = load_curriculum(name)
            stages = [Stage(s.name, apply_overrides(s.scenario, **overrides), s.promote_metric, s.threshold,
                            s.min_episodes) for s in cur.stages]
            return cls(stages[:max_stages] if max_stages > 0 else stages, stage_budget)
        return cls([Stage(sc.name, apply_overrides(sc, **overrides), None, math.inf, 1)], 0)

    def rollout_scenarios(self, n_envs: int) -> Scenario | list[Scenario]:
        """What the env copies fly next: the stage's scenario, or ``n_envs`` new draws from its pool."""
        pool = self.stage.pool
        if not pool:
            return self.stage.scenario
        rng = np.random.default_rng([self.seed, self.draws])
        self.draws += 1
        self.since_draw = 0
        return [pool[i] for i in rng.choice(len(pool), n_envs, replace=n_envs > len(pool))]

    def draw_due(self, episodes: int) -> bool:
        """Whether a pool stage's copies have finished ``episodes`` training episodes since their draw."""
        return bool(self.stage.pool) and self.since_draw >= episodes

    @property
    def stage(self) -> Stage:
        return self.stages[self.index]

    @property
    def is_curriculum(self) -> bool:
        return len(self.stages) > 1

    def add_steps(self, n: int) -> None:
        self.stage_steps += n

    def record(self, metrics: dict) -> None:
        """One finished training episode of the current stage."""
        st = self.stage
        self.since_draw += 1
        if st.promote_metric is not None:
            v = metrics.get(st.promote_metric, math.nan)
            if not math.isnan(v):
                self.recent = (self.recent + [float(v)])[-st.min_episodes:]

    def maybe_promote(self, global_step: int) -> str | None:
        """Advance to the next stage if due; returns the reason ("metric"/"budget") or None."""
        if self.index >= len(self.stages) - 1:
            return None
        st = self.stage
        reason = None
        if len(self.recent) >= st.min_episodes and sum(self.recent) / len(self.recent) >= st.threshold:
            reason = "metric"
        elif self.stage_budget and self.stage_steps >= self.stage_budget:
            reason = "budget"
        if reason is None:
            return None
        self.history.append({"stage": st.name, "reason": reason, "global_step": int(global_step),
                             "metric": float(sum(self.recent) / len(self.recent)) if self.recent else math.nan})
        self.index += 1
        self.stage_steps = 0
        self.recent = []
        return reason

    def state_dict(self) -> dict:
        return {"index": self.index, "stage_steps": self.stage_steps, "recent": list(self.recent),
                "history": list(self.history), "stage_names": [s.name for s in self.stages], "draws": self.draws,
                "pools": [[sc.name for sc in s.pool] for s in self.stages]}

    def load_state_dict(self, d: dict) -> None:
        names = [s.name for s in self.stages]
        if list(d["stage_names"]) != names:
            raise ScenarioError(f"checkpoint was trained on stages {d['stage_names']}, not {names}")
        pools = [[sc.name for sc in s.pool] for s in self.stages]
        if "pools" in d and [list(p) for p in d["pools"]] != pools:
            raise ScenarioError("checkpoint was trained on other scenario files in its folder than the folder "
                                f"holds now ({sum(map(len, d['pools']))} then, {sum(map(len, pools))} now)")
        self.index = int(d["index"])
        self.stage_steps = int(d["stage_steps"])
        self.recent = [float(x) for x in d["recent"]]
        self.history = list(d["history"])
        self.draws = int(d.get("draws", 0))  # checkpoints from before domain randomization have none
