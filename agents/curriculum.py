"""Training schedules: a single scenario, or the stages of a curriculum file.

``Schedule.from_arg("curriculum")`` reads ``twin.load_curriculum``; any other name
or path is a one-stage schedule that never promotes. A stage is promoted when the
mean of its ``promote_metric`` over the last ``min_episodes`` training episodes
finished in that stage reaches ``threshold``, or, so that one hard stage cannot
stall a run, when the stage has used ``stage_budget`` agent-steps (logged as
promotion "by budget"). The last stage is never left. ``state_dict`` /
``load_state_dict`` put the stage and its counters into checkpoints.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from twin import IsCurriculumError, Scenario, apply_overrides, load_curriculum, load_scenario
from twin.config import ScenarioError


@dataclass
class Stage:
    name: str
    scenario: Scenario
    promote_metric: str | None
    threshold: float
    min_episodes: int


class Schedule:
    def __init__(self, stages: list[Stage], stage_budget: int = 0):
        self.stages = stages
        self.stage_budget = stage_budget  # agent-steps per stage before a forced promotion; 0: none
        self.index = 0
        self.stage_steps = 0
        self.recent: list[float] = []
        self.history: list[dict] = []

    @classmethod
    def from_arg(cls, name: str, stage_budget: int = 0, max_stages: int = 0, **overrides) -> Schedule:
        """A curriculum (``curriculum`` or a curriculum TOML; only its first ``max_stages``
        stages if > 0) or a single scenario, with overrides."""
        try:
            sc = load_scenario(name)
        except IsCurriculumError:
            cur = load_curriculum(name)
            stages = [Stage(s.name, apply_overrides(s.scenario, **overrides), s.promote_metric, s.threshold,
                            s.min_episodes) for s in cur.stages]
            return cls(stages[:max_stages] if max_stages > 0 else stages, stage_budget)
        return cls([Stage(sc.name, apply_overrides(sc, **overrides), None, math.inf, 1)], 0)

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
                "history": list(self.history), "stage_names": [s.name for s in self.stages]}

    def load_state_dict(self, d: dict) -> None:
        names = [s.name for s in self.stages]
        if list(d["stage_names"]) != names:
            raise ScenarioError(f"checkpoint was trained on stages {d['stage_names']}, not {names}")
        self.index = int(d["index"])
        self.stage_steps = int(d["stage_steps"])
        self.recent = [float(x) for x in d["recent"]]
        self.history = list(d["history"])
