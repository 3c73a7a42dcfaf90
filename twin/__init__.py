"""bordertwin's digital twin: the world, the scenarios and the PettingZoo environment.

``twin`` imports nothing from ``agents``, ``recorders`` or ``replay``.
"""

from twin.config import (
    Curriculum,
    IsCurriculumError,
    Scenario,
    ScenarioError,
    apply_overrides,
    builtin_scenarios,
    load_curriculum,
    load_scenario,
    scenario_files,
)
from twin.env import ACTION_DIM, REWARD_TERMS, BorderEnv, EnvUsageError, OracleView, make_env, make_envs
from twin.records import EpisodeHeader, Event, StepRecord

__all__ = [
    "ACTION_DIM",
    "REWARD_TERMS",
    "BorderEnv",
    "Curriculum",
    "EnvUsageError",
    "EpisodeHeader",
    "Event",
    "IsCurriculumError",
    "OracleView",
    "Scenario",
    "ScenarioError",
    "StepRecord",
    "apply_overrides",
    "builtin_scenarios",
    "load_curriculum",
    "load_scenario",
    "make_env",
    "make_envs",
    "scenario_files",
]
