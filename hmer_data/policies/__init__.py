"""Learned experts: their config, action distributions and networks, their save/load, and the Skill that runs them."""

from hmer_data.policies.config import FLAT, HOLD_ACTION, INPUTS, OWNED_ACTIONS, POLICY_KINDS, CheckpointError, PolicyConfig, policy_config
from hmer_data.policies.policy import ExpertPolicy

__all__ = [
    "FLAT",
    "HOLD_ACTION",
    "INPUTS",
    "OWNED_ACTIONS",
    "POLICY_KINDS",
    "CheckpointError",
    "ExpertPolicy",
    "PolicyConfig",
    "policy_config",
]
