"""Evaluation methods by name (DESIGN.md's vocabulary) -> a planner that runs them."""

from __future__ import annotations

from pathlib import Path

from hmer_data.envs.forklift_env import EnvConfig
from hmer_data.planner.fsm import PlannerConfig, SemanticTaskPlanner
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
LABELS = {
    "rule-based": "Rule-Based (sequential heuristics)",
    "rule-based-fsm": "Rule-Based + Semantic Planner (demonstrator)",
    "hbc": "HBC (BC experts under the Semantic Planner)",
    "flat-bc": "Flat-BC (one BC policy, no planner)",
    "hmer": "HMER (PPO-fine-tuned experts under the Semantic Planner)",
    "hrl": "HRL (experts trained by PPO from scratch, under the Semantic Planner)",
    "seq-hybrid": "Seq-Hybrid (PPO-fine-tuned experts in fixed sequence, no recovery)",
}

# Methods that run learned policies need --checkpoints: hbc, hmer and hrl are the same runtime (the
# experts under the planner) on BC, hmer-finetune and hmer-finetune --from-scratch checkpoints.
UNDER_PLANNER = ("hbc", "hmer", "hrl")
LEARNED = (*UNDER_PLANNER, "seq-hybrid", "flat-bc")
AVAILABLE = (*RULE_BASED_METHODS, *LEARNED)


def make_planner(method: str, env_cfg: EnvConfig, checkpoints: str | Path | None = None):
    """The controller of ``method``: a SemanticTaskPlanner, or (flat-bc) a planner-free policy."""
    if method in RULE_BASED_METHODS:
        return rule_based_planner(env_cfg, method)
    if method in LEARNED:
        if checkpoints is None:
            raise ValueError(f"method {method!r} needs --checkpoints (a folder of hmer-train-bc outputs)")
        import torch

        from hmer_data.policies.learned import FlatController, learned_skills, load_policy

        torch.set_num_threads(1)  # one episode per process; the networks are small
        if method in UNDER_PLANNER:
            return SemanticTaskPlanner(learned_skills(checkpoints, env_cfg), env_cfg, PlannerConfig(mode="fsm"))  # type: ignore[arg-type]
        if method == "seq-hybrid":
            return SemanticTaskPlanner(learned_skills(checkpoints, env_cfg), env_cfg, PlannerConfig(mode="sequential"))  # type: ignore[arg-type]
        return FlatController(load_policy(checkpoints, "flat"))
    raise ValueError(f"unknown or not yet available method {method!r}; available: {', '.join(AVAILABLE)}")


def label(method: str) -> str:
    if method in LABELS:
        return LABELS[method]
    return PAPER_TABLE_II[method][0] if method in PAPER_TABLE_II else method
