"""The rule-based demonstrator: heuristic skills, under the planner or in a fixed sequence."""

from __future__ import annotations

from hmer_data.envs.forklift_env import EnvConfig
from hmer_data.keys import Expert
from hmer_data.planner.demonstrator import DemonstratorSkill
from hmer_data.planner.fsm import PlannerConfig, SemanticTaskPlanner
from hmer_data.planner.skill import Skill

# Method names (DESIGN.md): the paper's Rule-Based row, and the default demonstrator.
RULE_BASED_METHODS = {"rule-based": "sequential", "rule-based-fsm": "fsm"}


def rule_based_skills(env_cfg: EnvConfig) -> dict[Expert, Skill]:
    return {e: DemonstratorSkill(e, env_cfg) for e in Expert}


def rule_based_planner(env_cfg: EnvConfig, method: str = "rule-based-fsm") -> SemanticTaskPlanner:
    if method not in RULE_BASED_METHODS:
        raise ValueError(f"unknown rule-based method {method!r}; choose from {sorted(RULE_BASED_METHODS)}")
    return SemanticTaskPlanner(rule_based_skills(env_cfg), env_cfg, PlannerConfig(mode=RULE_BASED_METHODS[method]))
