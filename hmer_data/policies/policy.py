"""The expert policies: one class for the three experts and the monolithic Flat policy.

A policy is an encoder (per expert, paper Sec. V-B) with separate actor and critic MLP heads. The
actor is a diagonal Gaussian whose mean comes from the actor head and whose log-std is a
state-independent parameter, floored at ``log_std_min``: under behavioural cloning the NLL of
near-deterministic action dimensions (the clamp command is always exactly -1 or +1) would drive the
log-std to minus infinity and leave PPO nothing to explore with later. The same object serves
BC (``log_prob`` of dataset actions), PPO (sampling, ``evaluate_actions``, ``value``) and the
planner (deterministic ``act`` inside a :class:`~hmer_data.policies.skill.LearnedSkill`).

Inputs are the datasets' feature keys (``hmer_data.keys``); low-dimensional inputs are normalised
by statistics stored in the model (buffers, so they travel in ``model.safetensors``), images are
uint8 ``[B, H, W, C]`` scaled to [0, 1].

Saved as ``config.json`` + ``model.safetensors`` (huggingface_hub's ``PyTorchModelHubMixin``, so
``push_to_hub``/``from_pretrained`` work) plus a readable ``normalization.json`` and
``provenance.json``.
"""

from __future__ import annotations

import contextlib
import copy
import io
import json
from pathlib import Path
from typing import Any

import numpy as np
import torch
from huggingface_hub import PyTorchModelHubMixin
from torch import nn
from torch.distributions import Normal

from hmer_data.keys import (
    ACTION_NAMES,
    GOAL_NAMES,
    IMAGE_SHAPE,
    LIDAR_BEAMS,
    OBS_GOAL,
    OBS_IMAGE_FRONT,
    OBS_LIDAR,
    OBS_POSE_ERROR,
    OBS_STATE,
    POSE_ERROR_NAMES,
    STATE_NAMES,
)
from hmer_data.planner.skill import PICK_STATE
from hmer_data.policies.networks import LidarCNN, NatureCNN, mlp

FLAT = "flat"
POLICY_KINDS = ("nav", "pick", "place", FLAT)

# Each policy kind's inputs: feature key -> shape. The phase datasets store exactly these keys
# (pick's state is the four entries of skill.PICK_STATE); flat reads them from `full`.
INPUTS: dict[str, dict[str, tuple[int, ...]]] = {
    "nav": {OBS_LIDAR: (LIDAR_BEAMS,), OBS_GOAL: (len(GOAL_NAMES),), OBS_STATE: (len(STATE_NAMES),)},
    "pick": {OBS_IMAGE_FRONT: IMAGE_SHAPE, OBS_STATE: (len(PICK_STATE),)},
    "place": {OBS_POSE_ERROR: (len(POSE_ERROR_NAMES),), OBS_STATE: (len(STATE_NAMES),)},
    FLAT: {
        OBS_LIDAR: (LIDAR_BEAMS,),
        OBS_IMAGE_FRONT: IMAGE_SHAPE,
        OBS_STATE: (len(STATE_NAMES),),
        OBS_GOAL: (len(GOAL_NAMES),),
        OBS_POSE_ERROR: (len(POSE_ERROR_NAMES),),
    },
}
IMAGE_KEYS = (OBS_IMAGE_FRONT,)

# Each kind's own action space (paper Sec. I: "each expert ... its specific action space"). The
# Navigation expert drives the chassis only; the lift and the clamp keep their state while it acts
# (h_dot = 0 holds the fork height, clamp = 0 keeps the latch). The rule-based navigator commands
# exactly that, so nothing is lost; a learned h_dot, however small its error, would integrate into
# fork drift over a 30 s transport and set a carried load down (HBC at 0% on v0 data, docs/results.md).
OWNED_ACTIONS: dict[str, tuple[str, ...]] = {
    "nav": ("v", "omega"),
    "pick": ACTION_NAMES,
    "place": ACTION_NAMES,
    FLAT: ACTION_NAMES,
}
HOLD_ACTION = 0.0  # the value of an action an expert does not own

DEFAULTS: dict[str, Any] = {
    "hidden": [256, 256],  # actor and critic heads (paper Table I)
    "lidar_embed": 256,
    "image_embed": 512,
    "log_std_init": -0.5,
    "log_std_min": -2.0,  # std >= 0.135 in action units ([-1, 1])
}
FLAT_DEFAULTS = {"hidden": [512, 512]}  # "one large network"

STD_FLOOR = 1e-3  # a feature constant in the data is centred, not blown up


def policy_config(kind: str, **overrides: Any) -> dict[str, Any]:
    """The full, JSON-serialisable config of a policy of ``kind`` with ``overrides`` applied."""
    if kind not in POLICY_KINDS:
        raise ValueError(f"policy kind must be one of {POLICY_KINDS}, got {kind!r}")
    cfg = {"kind": kind, **copy.deepcopy(DEFAULTS), **(copy.deepcopy(FLAT_DEFAULTS) if kind == FLAT else {})}
    unknown = set(overrides) - set(cfg)
    if unknown:
        raise ValueError(f"unknown policy options {sorted(unknown)}")
    cfg.update({k: v for k, v in overrides.items() if v is not None})
    # A list of [key, shape] pairs: the order of the features is part of the model (config.json
    # is written with sorted keys, so a dict would lose it).
    cfg["inputs"] = [[k, list(s)] for k, s in INPUTS[kind].items()]
    cfg["action_names"] = list(OWNED_ACTIONS[kind])
    return cfg


def _slot(key: str) -> str:
    return key.replace(".", "__")  # module and buffer names cannot contain dots


class Normaliser(nn.Module):
    def __init__(self, dim: int):
        super().__init__()
        self.register_buffer("mean", torch.zeros(dim))
        self.register_buffer("std", torch.ones(dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.mean) / self.std


class ExpertPolicy(nn.Module, PyTorchModelHubMixin, library_name="hmer-data", tags=["robotics", "hmer", "forklift"]):
    """Actor-critic policy of one expert (``nav``, ``pick``, ``place``) or the Flat baseline (``flat``).

    Build with ``ExpertPolicy(policy_config("nav"))``; load with ``ExpertPolicy.load(dir)``.
    """

    def __init__(self, config: dict[str, Any]):
        super().__init__()
        self.config = config
        self.kind = config["kind"]
        self.inputs = {k: tuple(s) for k, s in config["inputs"]}
        self.low_dim = [k for k in self.inputs if k not in IMAGE_KEYS]
        self.norm = nn.ModuleDict({_slot(k): Normaliser(self.inputs[k][0]) for k in self.low_dim})
        feat = 0
        self.lidar = self.camera = None
        if OBS_LIDAR in self.inputs:
            self.lidar = LidarCNN(self.inputs[OBS_LIDAR][0], embed=config["lidar_embed"])
            feat += self.lidar.out_dim
        if OBS_IMAGE_FRONT in self.inputs:
            self.camera = NatureCNN(tuple(self.inputs[OBS_IMAGE_FRONT]), embed=config["image_embed"])  # type: ignore[arg-type]
            feat += self.camera.out_dim
        self.vector_keys = [k for k in self.low_dim if k != OBS_LIDAR]
        feat += sum(self.inputs[k][0] for k in self.vector_keys)
        self.action_names = tuple(config["action_names"])
        unknown = set(self.action_names) - set(ACTION_NAMES)
        if unknown:
            raise ValueError(f"unknown action names {sorted(unknown)}; the env's are {ACTION_NAMES}")
        self.register_buffer("action_index", torch.tensor([ACTION_NAMES.index(n) for n in self.action_names]), persistent=False)
        n_act = len(self.action_names)
        self.actor = mlp(feat, config["hidden"], n_act)
        self.critic = mlp(feat, config["hidden"], 1)
        self.log_std_param = nn.Parameter(torch.full((n_act,), float(config["log_std_init"])))
        self.feature_dim = feat

    # -- normalisation ------------------------------------------------------------------------------
    def set_normalisation(self, stats: dict[str, dict[str, Any]]) -> None:
        """Set the low-dimensional inputs' mean/std from LeRobot-style stats (``meta/stats.json``)."""
        for k in self.low_dim:
            if k not in stats:
                raise KeyError(f"no statistics for {k!r}")
            mean = torch.as_tensor(np.asarray(stats[k]["mean"], dtype=np.float32)).reshape(-1)
            std = torch.as_tensor(np.asarray(stats[k]["std"], dtype=np.float32)).reshape(-1)
            n = self.norm[_slot(k)]
            if mean.shape != n.mean.shape:
                raise ValueError(f"statistics of {k!r} have shape {tuple(mean.shape)}, the policy expects {tuple(n.mean.shape)}")
            n.mean.copy_(mean)
            n.std.copy_(std.clamp_min(STD_FLOOR))

    def normalisation(self) -> dict[str, dict[str, list[float]]]:
        return {k: {"mean": self.norm[_slot(k)].mean.tolist(), "std": self.norm[_slot(k)].std.tolist()} for k in self.low_dim}

    # -- the network ------------------------------------------------------------------------------
    def features(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        parts = []
        if self.lidar is not None:
            parts.append(self.lidar(self.norm[_slot(OBS_LIDAR)](obs[OBS_LIDAR].float())))
        if self.camera is not None:
            parts.append(self.camera(obs[OBS_IMAGE_FRONT]))
        parts += [self.norm[_slot(k)](obs[k].float()) for k in self.vector_keys]
        return torch.cat(parts, dim=-1)

    @property
    def log_std(self) -> torch.Tensor:
        return self.log_std_param.clamp_min(float(self.config["log_std_min"]))

    # -- the policy's own actions inside the env's action ---------------------------------------
    def owned(self, env_actions: torch.Tensor) -> torch.Tensor:
        """The columns of env actions ``[B, 4]`` this policy owns ``[B, len(action_names)]``."""
        return env_actions.index_select(-1, self.action_index.to(env_actions.device))

    def env_action(self, actions: torch.Tensor) -> torch.Tensor:
        """Owned actions ``[B, k]`` as env actions ``[B, 4]``, the others at ``HOLD_ACTION``."""
        full = torch.full((*actions.shape[:-1], len(ACTION_NAMES)), HOLD_ACTION, dtype=actions.dtype, device=actions.device)
        full[..., self.action_index.to(actions.device)] = actions
        return full

    def forward(self, obs: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean of the owned actions ``[B, len(action_names)]`` and value ``[B]``."""
        f = self.features(obs)
        return self.actor(f), self.critic(f).squeeze(-1)

    def distribution(self, obs: dict[str, torch.Tensor]) -> tuple[Normal, torch.Tensor]:
        mean, value = self(obs)
        return Normal(mean, self.log_std.exp().expand_as(mean)), value

    def act(self, obs: dict[str, torch.Tensor], deterministic: bool = True) -> torch.Tensor:
        """The mean of the owned actions (deterministic) or a sample, unclipped.

        The env clips to [-1, 1]; ``env_action`` makes it an env action.
        """
        dist, _ = self.distribution(obs)
        return dist.mean if deterministic else dist.sample()

    def _as_owned(self, actions: torch.Tensor) -> torch.Tensor:
        if actions.shape[-1] == len(self.action_names):
            return actions
        if actions.shape[-1] == len(ACTION_NAMES):
            return self.owned(actions)
        raise ValueError(
            f"actions have {actions.shape[-1]} columns; expected {len(self.action_names)} (owned) or {len(ACTION_NAMES)} (env)"
        )

    def evaluate_actions(self, obs: dict[str, torch.Tensor], actions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Log-probability ``[B]`` and entropy ``[B]`` of ``actions``, and the value ``[B]``.

        ``actions`` are owned ``[B, k]`` or env ``[B, 4]``: a policy has no density over actions it
        does not own.
        """
        dist, value = self.distribution(obs)
        return dist.log_prob(self._as_owned(actions)).sum(-1), dist.entropy().sum(-1), value

    def log_prob(self, obs: dict[str, torch.Tensor], actions: torch.Tensor) -> torch.Tensor:
        """Log-probability ``[B]`` of owned ``[B, k]`` or env ``[B, 4]`` actions."""
        dist, _ = self.distribution(obs)
        return dist.log_prob(self._as_owned(actions)).sum(-1)

    def value(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        return self.critic(self.features(obs)).squeeze(-1)

    # -- one observation from the env --------------------------------------------------------------
    def batch_of_one(self, inputs: dict[str, np.ndarray]) -> dict[str, torch.Tensor]:
        """An env-side expert input (``planner.skill.*_input``) as a batch of one."""
        return {k: torch.from_numpy(np.ascontiguousarray(inputs[k]))[None] for k in self.inputs}

    # -- save / load ----------------------------------------------------------------------------
    def save(self, directory: str | Path, provenance: dict[str, Any] | None = None) -> Path:
        """``config.json`` + ``model.safetensors`` + ``normalization.json`` (+ ``provenance.json``)."""
        directory = Path(directory)
        self.save_pretrained(directory)
        (directory / "normalization.json").write_text(json.dumps(self.normalisation(), indent=1))
        if provenance is not None:
            (directory / "provenance.json").write_text(json.dumps(provenance, indent=2, default=str))
        return directory

    @classmethod
    def load(cls, directory: str | Path, map_location: str = "cpu") -> ExpertPolicy:
        directory = Path(directory)
        if not (directory / "config.json").is_file() or not (directory / "model.safetensors").is_file():
            raise FileNotFoundError(f"{directory} is not a saved policy (needs config.json and model.safetensors)")
        with contextlib.redirect_stdout(io.StringIO()):  # the mixin prints where it loads from
            policy = cls.from_pretrained(str(directory), map_location=map_location, strict=True)
        policy.eval()
        return policy
