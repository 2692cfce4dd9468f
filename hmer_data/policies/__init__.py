"""Learned experts: the policy networks, their save/load, and the Skill that runs them."""

from hmer_data.policies.policy import FLAT, HOLD_ACTION, INPUTS, OWNED_ACTIONS, POLICY_KINDS, ExpertPolicy, policy_config

__all__ = ["FLAT", "HOLD_ACTION", "INPUTS", "OWNED_ACTIONS", "POLICY_KINDS", "ExpertPolicy", "policy_config"]
