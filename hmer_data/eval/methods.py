"""Evaluation methods by name (DESIGN.md's vocabulary) -> a planner that runs them."""

from __future__ import annotations

from hmer_data.envs.forklift_env import EnvConfig
from hmer_data.planner.fsm import SemanticTaskPlanner
from hmer_data.planner.rule_based import RULE_BASED_METHODS, rule_based_planner

# The paper's Table II, for side-by-side reporting: success %, cycle time s, placement error cm, collisions %.
PAPER_TABLE_II = {
    "flat-bc": ("Flat-BC", 12.4, None, None, 82.5),
    "rule-based": ("Rule-Based (Expert)", 84.2, 55.6, 4.1, 5.8),
    "hbc": ("HBC (Hierarchical BC)", 76.5, 48.2, 3.9, 10.2),
    "hrl": ("HRL (RL from Scratch)", 88.1, 45.0, 1.8, 1.5),
    "seq-hybrid": ("Seq-Hybrid (w/o Planner)", 68.5, 41.8, 1.5, 28.4),
    "hmer": ("HMER (Ours)", 94.2, 42.5, 1.5, 2.1),
}
LABELS = {"rule-based": "Rule-Based (sequential heuristics)", "rule-based-fsm": "Rule-Based + Semantic Planner (demonstrator)"}

AVAILABLE = tuple(RULE_BASED_METHODS)


def make_planner(method: str, env_cfg: EnvConfig) -> SemanticTaskPlanner:
    if method in RULE_BASED_METHODS:
        return rule_based_planner(env_cfg, method)
    raise ValueError(f"unknown or not yet available method {method!r}; available: {', '.join(AVAILABLE)}")


def label(method: str) -> str:
    if method in LABELS:
        return LABELS[method]
    return PAPER_TABLE_II[method][0] if method in PAPER_TABLE_II else method
