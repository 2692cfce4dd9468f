"""The expert policies: one class for the three experts and the monolithic Flat policy.

A policy is an encoder (per expert, paper Sec. V-B) with separate actor and critic MLP heads. The
actor is hybrid. The continuous actions (v, omega) get a diagonal Gaussian, or optionally a mixture
of Gaussians on action bins (``ACTION_BINS``, ``policies.bins``);
their log-std is a state-independent parameter floored at ``log_std_min`` (under behavioural
cloning the NLL of near-deterministic actions would drive it to minus infinity and leave PPO
nothing to explore with). Each discrete action has a categorical head (``DISCRETE_ACTIONS``: the
lift lower / hold / raise, the clamp open / closed).

The navigator and the picker also decide their manoeuvre (``keys.MANOEUVRES``: drive / turn / creep /
align; search / approach / back up / turn / insert / seat / lift): a categorical head of its own,
and, per manoeuvre, its own copy of the action head above (a parameterised action: the manoeuvre,
then that manoeuvre's action; :class:`ManoeuvreDistribution`). The manoeuvre is not an env action:
the skill feeds it back to its pipeline, whose next record carries it as the previous manoeuvre.
Its log-prob and entropy are part of the joint ones, so PPO improves it like the other discrete heads.

The same object serves BC (``fit_log_prob_parts`` of dataset actions and manoeuvres), PPO
(sampling, ``evaluate_actions``, ``value``) and the planner (deterministic ``mode_one`` inside a
:class:`~hmer_data.policies.skill.LearnedSkill`).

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
from torch.distributions import Categorical

from hmer_data.keys import (
    ACTION_NAMES,
    GOAL_NAMES,
    IMAGE_SHAPE,
    LIDAR_BEAMS,
    MANOEUVRES,
    NO_MANOEUVRE,
    OBS_GOAL,
    OBS_IMAGE_FRONT,
    OBS_LIDAR,
    OBS_LIDAR_DYNAMIC,
    OBS_POSE_ERROR,
    OBS_STATE,
    POSE_ERROR_NAMES,
    STATE_NAMES,
    Expert,
)
from hmer_data.planner.pipeline import RECORD_KEYS
from hmer_data.policies.bins import BinnedGaussian, DiagGaussian
from hmer_data.policies.networks import LidarCNN, NatureCNN, mlp

FLAT = "flat"
POLICY_KINDS = ("nav", "pick", "place", FLAT)

# Each policy kind's inputs: feature key -> shape. An expert reads its pipeline's record, exactly
# what its phase dataset stores; flat reads the raw observations from `full`.
INPUTS: dict[str, dict[str, tuple[int, ...]]] = {
    **{e.value: dict(RECORD_KEYS[e]) for e in Expert},
    FLAT: {
        OBS_LIDAR: (LIDAR_BEAMS,),
        OBS_IMAGE_FRONT: IMAGE_SHAPE,
        OBS_STATE: (len(STATE_NAMES),),
        OBS_GOAL: (len(GOAL_NAMES),),
        OBS_POSE_ERROR: (len(POSE_ERROR_NAMES),),
    },
}
IMAGE_KEYS = (OBS_IMAGE_FRONT,)
SCAN_KEYS = (OBS_LIDAR, OBS_LIDAR_DYNAMIC)  # stacked as channels of the 1D-CNN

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

# Discrete action dimensions and the env values of their classes. The lift is lower / hold / raise:
# "hold" is exact (a Gaussian mean near zero integrates into fork drift, and averages the rare
# lower/raise pulses away), and the clamp is the paper's discrete clamping trigger, learned as a
# level (open / closed) rather than as a +-1 pulse inside the env's hysteresis band.
DISCRETE_ACTIONS: dict[str, tuple[float, ...]] = {"h_dot": (-1.0, 0.0, 1.0), "clamp": (-1.0, 1.0)}

DEFAULTS: dict[str, Any] = {
    "hidden": [256, 256],  # actor and critic heads (paper Table I)
    "lidar_embed": 256,
    "image_embed": 512,
    "log_std_init": -0.5,
    "log_std_min": -2.0,  # std >= 0.135 in action units ([-1, 1])
    "action_bins": 0,  # 0: one Gaussian over (v, omega); K > 0: a mixture on K action bins (policies.bins)
    "vector_embed": 0,  # 0: low-dimensional inputs concatenated raw; N > 0: through an MLP to N features first
}
# Bins of the continuous actions per kind (0: one Gaussian). The navigator and the picker switch
# between manoeuvres (stop / go, turn left / right, forward / reverse), which one Gaussian averages;
# a mixture on action bins represents them (``policies.bins``, ``hmer-train-bc --action-bins K``).
# Measured on 100 demonstrations and 8 epochs it cloned worse than one Gaussian (nav: validation
# MSE of the mode 0.0227 against 0.0132; 5 of 20 tuning episodes against 6, collisions 6 against 3;
# docs/results.md), so it is not the default.
ACTION_BINS = {"nav": 0, "pick": 0, "place": 0, FLAT: 0}
# Low-dimensional inputs through their own MLP before they meet the image or scan features. Beside
# the picker's 512 image features its state and target values were nearly ignored: a picker cloned
# on 100 demonstrations turned at a constant rate while its target's lateral offset went from -0.5 to
# +0.3 m. Embedded (128), the same data gave half the validation error (0.0087 against 0.0187) and
# 4 of 12 tuning picks against 0 (docs/notes/manoeuvres). The others are not measured yet.
VECTOR_EMBED = {"nav": 0, "pick": 128, "place": 0, FLAT: 0}
FLAT_DEFAULTS = {"hidden": [512, 512]}  # "one large network"

STD_FLOOR = 1e-3  # a feature constant in the data is centred, not blown up


def resolve_device(name: str) -> torch.device:
    """A ``--device`` value as a torch device: ``auto`` is cuda where available, else cpu."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def policy_config(kind: str, **overrides: Any) -> dict[str, Any]:
    """The full, JSON-serialisable config of a policy of ``kind`` with ``overrides`` applied."""
    if kind not in POLICY_KINDS:
        raise ValueError(f"policy kind must be one of {POLICY_KINDS}, got {kind!r}")
    cfg = {
        "kind": kind,
        **copy.deepcopy(DEFAULTS),
        "action_bins": ACTION_BINS[kind],
        "vector_embed": VECTOR_EMBED[kind],
        **(copy.deepcopy(FLAT_DEFAULTS) if kind == FLAT else {}),
    }
    unknown = set(overrides) - set(cfg)
    if unknown:
        raise ValueError(f"unknown policy options {sorted(unknown)}")
    cfg.update({k: v for k, v in overrides.items() if v is not None})
    # A list of [key, shape] pairs: the order of the features is part of the model (config.json
    # is written with sorted keys, so a dict would lose it).
    cfg["inputs"] = [[k, list(s)] for k, s in INPUTS[kind].items()]
    owned = OWNED_ACTIONS[kind]
    cfg["action_names"] = list(owned)
    cfg["continuous_actions"] = [n for n in owned if n not in DISCRETE_ACTIONS]
    cfg["discrete_actions"] = [[n, list(DISCRETE_ACTIONS[n])] for n in owned if n in DISCRETE_ACTIONS]
    cfg["manoeuvres"] = list(MANOEUVRES[Expert(kind)]) if kind != FLAT else []
    if cfg["manoeuvres"] and cfg["action_bins"]:
        raise ValueError("action bins and a manoeuvre head do not combine: the manoeuvre already separates the modes")
    return cfg


class HybridDistribution:
    """The continuous actions' distribution (``policies.bins``) and one categorical per discrete action.

    Actions are env actions ``[*B, 4]`` (the columns the policy does not own are ignored); a discrete
    column is read as the class whose value is nearest. The joint log-prob and entropy are the sums
    of the parts'. The batch shape ``*B`` may have several dimensions (:class:`ManoeuvreDistribution`
    holds one per manoeuvre). Methods take ``manoeuvres`` for the interface they share with
    :class:`ManoeuvreDistribution`; here there is none, and they are ignored.
    """

    has_manoeuvre = False

    def __init__(
        self, cont: DiagGaussian | BinnedGaussian, cats: list[Categorical], cont_index: torch.Tensor, disc: list[tuple[int, torch.Tensor]]
    ):
        self.cont, self.cats, self.cont_index, self.disc = cont, cats, cont_index, disc

    def classes(self, actions: torch.Tensor) -> list[torch.Tensor]:
        """Class index ``[*B]`` of each discrete action column."""
        return [(actions[..., col, None] - vals.to(actions)).abs().argmin(-1) for col, vals in self.disc]

    def continuous(self, actions: torch.Tensor) -> torch.Tensor:
        return actions.index_select(-1, self.cont_index.to(actions.device))

    def log_prob_parts(self, actions: torch.Tensor, manoeuvres: torch.Tensor | None = None):
        """The continuous part's log-density ``[*B]``, each categorical's log-prob ``[*B]`` and (none here) the manoeuvre's."""
        return self.cont.log_prob(self.continuous(actions)), self._discrete_log_probs(actions), None

    def fit_log_prob_parts(self, actions: torch.Tensor, manoeuvres: torch.Tensor | None = None):
        """As ``log_prob_parts``, with the continuous part's behavioural-cloning objective (``fit_log_prob``)."""
        return self.cont.fit_log_prob(self.continuous(actions)), self._discrete_log_probs(actions), None

    def _discrete_log_probs(self, actions: torch.Tensor) -> list[torch.Tensor]:
        return [c.log_prob(k) for c, k in zip(self.cats, self.classes(actions), strict=True)]

    def log_prob(self, actions: torch.Tensor, manoeuvres: torch.Tensor | None = None) -> torch.Tensor:
        g, parts, _ = self.log_prob_parts(actions)
        return g + sum(parts, torch.zeros_like(g))

    def entropy(self) -> torch.Tensor:
        h = self.cont.entropy()
        return h + sum((c.entropy() for c in self.cats), torch.zeros_like(h))

    def _env(self, cont: torch.Tensor, ks: list[torch.Tensor]) -> torch.Tensor:
        out = torch.full((*cont.shape[:-1], len(ACTION_NAMES)), HOLD_ACTION, dtype=cont.dtype, device=cont.device)
        out[..., self.cont_index.to(cont.device)] = cont
        for (col, vals), k in zip(self.disc, ks, strict=True):
            out[..., col] = vals.to(cont)[k]
        return out

    def mode(self) -> torch.Tensor:
        """The most likely env action ``[*B, 4]`` (the continuous part's mode, each categorical's argmax)."""
        return self._env(self.cont.mode(), [c.logits.argmax(-1) for c in self.cats])

    def sample(self) -> torch.Tensor:
        """A sampled env action ``[*B, 4]`` (continuous columns unclipped)."""
        return self._env(self.cont.sample(), [c.sample() for c in self.cats])

    def _none(self, like: torch.Tensor) -> torch.Tensor:
        return torch.full(like.shape[:-1], NO_MANOEUVRE, dtype=torch.long, device=like.device)

    def mode_decision(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The mode env action ``[*B, 4]`` and the manoeuvre ``[*B]`` (``NO_MANOEUVRE`` here)."""
        a = self.mode()
        return a, self._none(a)

    def sample_decision(self) -> tuple[torch.Tensor, torch.Tensor]:
        a = self.sample()
        return a, self._none(a)

    def cont_mode(self, manoeuvres: torch.Tensor | None = None) -> torch.Tensor:
        """The continuous part's mode ``[*B, len(continuous)]``."""
        return self.cont.mode()

    def discrete_logits(self, manoeuvres: torch.Tensor | None = None) -> list[torch.Tensor]:
        """Each discrete action's logits ``[*B, n]``."""
        return [c.logits for c in self.cats]


class ManoeuvreDistribution:
    """A parameterised action: the manoeuvre (categorical over ``M``), then that manoeuvre's action.

    ``heads`` is a :class:`HybridDistribution` of batch shape ``[B, M]``: row ``k`` is the action's
    distribution under manoeuvre ``k``. The joint density of a decision ``(k, a)`` is
    ``p(k) p_k(a)``, its entropy ``H(K) + sum_k p(k) H_k``. Acting takes the most likely manoeuvre
    and that manoeuvre's mode; sampling draws the manoeuvre, then its action. Behavioural cloning
    fits each manoeuvre's action on the frames where the demonstrator chose it (``fit_log_prob_parts``
    with the demonstrated manoeuvres) and the manoeuvre head by cross-entropy.
    """

    has_manoeuvre = True

    def __init__(self, manoeuvre: Categorical, heads: HybridDistribution):
        self.manoeuvre, self.heads = manoeuvre, heads
        self.cont_index, self.disc = heads.cont_index, heads.disc

    @staticmethod
    def _at(x: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
        """Row ``k[b]`` of ``x[b]``: ``[B, M, ...]`` -> ``[B, ...]``."""
        idx = k.long().reshape(-1, 1, *([1] * (x.dim() - 2))).expand(-1, 1, *x.shape[2:])
        return x.gather(1, idx).squeeze(1)

    def _k(self, manoeuvres: torch.Tensor | None) -> torch.Tensor:
        if manoeuvres is None:
            raise ValueError("a policy with a manoeuvre head needs the manoeuvres of its actions")
        k = manoeuvres.long().reshape(-1)
        if bool((k < 0).any()):
            raise ValueError("a manoeuvre is missing (NO_MANOEUVRE) where the policy needs one")
        return k

    def _expand(self, actions: torch.Tensor) -> torch.Tensor:
        return actions[:, None, :].expand(-1, self.manoeuvre.logits.shape[-1], -1)

    def classes(self, actions: torch.Tensor) -> list[torch.Tensor]:
        return self.heads.classes(actions)

    def _parts(self, actions: torch.Tensor, manoeuvres: torch.Tensor | None, fit: bool):
        k = self._k(manoeuvres)
        parts = self.heads.fit_log_prob_parts if fit else self.heads.log_prob_parts
        g, disc, _ = parts(self._expand(actions))
        return self._at(g, k), [self._at(d, k) for d in disc], self.manoeuvre.log_prob(k)

    def log_prob_parts(self, actions: torch.Tensor, manoeuvres: torch.Tensor | None = None):
        """At the given manoeuvres: the continuous log-density ``[B]``, each categorical's ``[B]``, the manoeuvre's ``[B]``."""
        return self._parts(actions, manoeuvres, fit=False)

    def fit_log_prob_parts(self, actions: torch.Tensor, manoeuvres: torch.Tensor | None = None):
        return self._parts(actions, manoeuvres, fit=True)

    def log_prob(self, actions: torch.Tensor, manoeuvres: torch.Tensor | None = None) -> torch.Tensor:
        g, parts, m = self.log_prob_parts(actions, manoeuvres)
        return g + sum(parts, torch.zeros_like(g)) + m

    def entropy(self) -> torch.Tensor:
        return self.manoeuvre.entropy() + (self.manoeuvre.probs * self.heads.entropy()).sum(-1)

    def mode_decision(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The most likely manoeuvre ``[B]`` and its mode env action ``[B, 4]``."""
        k = self.manoeuvre.logits.argmax(-1)
        return self._at(self.heads.mode(), k), k

    def sample_decision(self) -> tuple[torch.Tensor, torch.Tensor]:
        k = self.manoeuvre.sample()
        return self._at(self.heads.sample(), k), k

    def mode(self) -> torch.Tensor:
        return self.mode_decision()[0]

    def sample(self) -> torch.Tensor:
        return self.sample_decision()[0]

    def _or_mode(self, manoeuvres: torch.Tensor | None) -> torch.Tensor:
        return self.manoeuvre.logits.argmax(-1) if manoeuvres is None else manoeuvres.long().reshape(-1)

    def cont_mode(self, manoeuvres: torch.Tensor | None = None) -> torch.Tensor:
        """The continuous mode ``[B, len(continuous)]`` under ``manoeuvres`` (default: the most likely one)."""
        return self._at(self.heads.cont.mode(), self._or_mode(manoeuvres))

    def discrete_logits(self, manoeuvres: torch.Tensor | None = None) -> list[torch.Tensor]:
        k = self._or_mode(manoeuvres)
        return [self._at(c.logits, k) for c in self.heads.cats]


PolicyDistribution = HybridDistribution | ManoeuvreDistribution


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
        self.scan_keys = [k for k in SCAN_KEYS if k in self.inputs]
        if self.scan_keys:
            self.lidar = LidarCNN(self.inputs[self.scan_keys[0]][0], embed=config["lidar_embed"], in_channels=len(self.scan_keys))
            feat += self.lidar.out_dim
        if OBS_IMAGE_FRONT in self.inputs:
            self.camera = NatureCNN(tuple(self.inputs[OBS_IMAGE_FRONT]), embed=config["image_embed"])  # type: ignore[arg-type]
            feat += self.camera.out_dim
        self.vector_keys = [k for k in self.low_dim if k not in self.scan_keys]
        n_vector = sum(self.inputs[k][0] for k in self.vector_keys)
        # Checkpoints from before this option concatenate the vectors raw.
        embed = int(config.get("vector_embed", 0))
        self.vector_encoder = mlp(n_vector, [embed, embed], act=nn.ReLU) if embed and n_vector else None
        feat += embed if self.vector_encoder is not None else n_vector
        self.action_names = tuple(config["action_names"])
        unknown = set(self.action_names) - set(ACTION_NAMES)
        if unknown:
            raise ValueError(f"unknown action names {sorted(unknown)}; the env's are {ACTION_NAMES}")
        # Checkpoints from before the discrete heads have every owned action continuous.
        self.continuous = tuple(config.get("continuous_actions", self.action_names))
        self.discrete = [(n, tuple(v)) for n, v in config.get("discrete_actions", [])]
        self.register_buffer("action_index", torch.tensor([ACTION_NAMES.index(n) for n in self.action_names]), persistent=False)
        self.register_buffer(
            "cont_index", torch.tensor([ACTION_NAMES.index(n) for n in self.continuous], dtype=torch.long), persistent=False
        )
        self._disc = [(ACTION_NAMES.index(n), torch.tensor(v)) for n, v in self.discrete]
        self.n_logits = [len(v) for _, v in self.discrete]
        nc = len(self.continuous)
        self.n_bins = int(config.get("action_bins", 0)) if nc else 0
        # The bins' centres are fitted to the training actions (``set_action_bins``) and saved with the weights.
        self.register_buffer("bin_centers", torch.zeros(self.n_bins, nc), persistent=self.n_bins > 0)
        self.n_continuous_out = self.n_bins * (1 + nc) if self.n_bins else nc
        # Checkpoints from before the manoeuvre heads have none.
        self.manoeuvres = tuple(config.get("manoeuvres", []))
        if self.manoeuvres and self.n_bins:
            raise ValueError("action bins and a manoeuvre head do not combine")
        # The actor's output: [manoeuvre logits (M) | M x head] with a manoeuvre head, else [head];
        # a head is [continuous part | each discrete action's logits].
        self.head_dim = self.n_continuous_out + sum(self.n_logits)
        m = len(self.manoeuvres)
        self.actor = mlp(feat, config["hidden"], m * (1 + self.head_dim) if m else self.head_dim)
        self.critic = mlp(feat, config["hidden"], 1)
        self.log_std_param = nn.Parameter(torch.full((len(self.continuous),), float(config["log_std_init"])))
        self.feature_dim = feat

    def update_config(self, **changes: Any) -> None:
        """Change options in the config, and in what ``save`` writes (the hub mixin keeps its own copy)."""
        self.config.update(changes)
        if isinstance(self._hub_mixin_config, dict):
            self._hub_mixin_config.update(changes)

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

    def set_action_bins(self, centers: np.ndarray | torch.Tensor) -> None:
        """The centres ``[K, len(continuous)]`` of the continuous actions' bins (``bins.kmeans`` of the training actions)."""
        c = torch.as_tensor(np.asarray(centers, dtype=np.float32))
        if tuple(c.shape) != tuple(self.bin_centers.shape):
            raise ValueError(f"bin centres have shape {tuple(c.shape)}, the policy expects {tuple(self.bin_centers.shape)}")
        self.bin_centers.copy_(c)

    def normalisation(self) -> dict[str, dict[str, list[float]]]:
        return {k: {"mean": self.norm[_slot(k)].mean.tolist(), "std": self.norm[_slot(k)].std.tolist()} for k in self.low_dim}

    # -- the network ------------------------------------------------------------------------------
    def features(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        parts = []
        if self.lidar is not None:
            scans = [self.norm[_slot(k)](obs[k].float()) for k in self.scan_keys]
            parts.append(self.lidar(torch.stack(scans, dim=1)))  # [B, channels, beams]
        if self.camera is not None:
            parts.append(self.camera(obs[OBS_IMAGE_FRONT]))
        if self.vector_keys:
            # One normalisation of the concatenated vectors: the per-key Normaliser's arithmetic,
            # element for element, in two operations instead of two per key (a rollout's batch of one).
            norms = [self.norm[_slot(k)] for k in self.vector_keys]
            x = torch.cat([obs[k].float() for k in self.vector_keys], dim=-1)
            x = (x - torch.cat([n.mean for n in norms])) / torch.cat([n.std for n in norms])
            parts.append(self.vector_encoder(x) if self.vector_encoder is not None else x)
        return torch.cat(parts, dim=-1)

    @property
    def log_std(self) -> torch.Tensor:
        return self.log_std_param.clamp_min(float(self.config["log_std_min"]))

    # -- the policy's own actions inside the env's action ---------------------------------------
    def owned(self, env_actions: torch.Tensor) -> torch.Tensor:
        """The columns of env actions ``[B, 4]`` this policy owns ``[B, len(action_names)]``."""
        return env_actions.index_select(-1, self.action_index.to(env_actions.device))

    def continuous_part(self, env_actions: torch.Tensor) -> torch.Tensor:
        """The continuous columns ``[B, len(continuous)]`` of env actions ``[B, 4]``."""
        return env_actions.index_select(-1, self.cont_index.to(env_actions.device))

    def forward(self, obs: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        """The actor's raw output ``[B, continuous part + logits]`` and the value ``[B]``."""
        f = self.features(obs)
        return self.actor(f), self.critic(f).squeeze(-1)

    def distribution(self, obs: dict[str, torch.Tensor]) -> tuple[PolicyDistribution, torch.Tensor]:
        f = self.features(obs)
        return self.distribution_from_features(f), self.critic(f).squeeze(-1)

    def distribution_from_features(self, f: torch.Tensor) -> PolicyDistribution:
        """The actor's distribution on encoder features ``f`` (PPO detaches them for the critic)."""
        return self.distribution_from_output(self.actor(f))

    def distribution_from_output(self, out: torch.Tensor) -> PolicyDistribution:
        """The distribution of the actor head's raw output ``out`` (PPO's KL anchor keeps the reference's)."""
        m = len(self.manoeuvres)
        if not m:
            return self._head_distribution(out)
        heads = out[..., m:].reshape(*out.shape[:-1], m, self.head_dim)  # [B, M, head]
        return ManoeuvreDistribution(Categorical(logits=out[..., :m], validate_args=False), self._head_distribution(heads))

    def _head_distribution(self, out: torch.Tensor) -> HybridDistribution:
        nc, k = len(self.continuous), self.n_bins
        std = self.log_std.exp()
        if k:
            offsets = out[..., k : k * (1 + nc)].reshape(*out.shape[:-1], k, nc)
            cont: DiagGaussian | BinnedGaussian = BinnedGaussian(out[..., :k], self.bin_centers + offsets, std, self.bin_centers)
        else:
            cont = DiagGaussian(out[..., :nc], std)
        cats, i = [], self.n_continuous_out
        for n in self.n_logits:
            cats.append(Categorical(logits=out[..., i : i + n], validate_args=False))
            i += n
        return HybridDistribution(cont, cats, self.cont_index, self._disc)

    @staticmethod
    def _draw(logits: np.ndarray, u: float | None) -> tuple[int, float]:
        """A class of ``logits`` (the argmax if ``u`` is None, else by inverse CDF at ``u``) and its log-prob."""
        e = np.exp(logits - logits.max())
        log_p = np.log(e / e.sum())
        # Clipped: rounding can leave the last sum below u.
        k = min(int(np.searchsorted(np.cumsum(e), u * e.sum())), len(logits) - 1) if u is not None else int(logits.argmax())
        return k, float(log_p[k])

    def sample_one(self, out: torch.Tensor, sample: bool = True) -> tuple[np.ndarray, int, float]:
        """One decision from the actor head's output ``out`` ``[1, D]``: env action, manoeuvre and log-prob.

        The env action ``[4]`` (sampled, or the mode), the manoeuvre (``NO_MANOEUVRE`` without a
        manoeuvre head) and their joint log-prob, as ``distribution_from_output(out)`` gives them.

        The same distribution without building it: a rollout makes one decision per env step, and
        torch's distribution objects cost more than the network at a batch of one (``BENCHMARKS.md``).
        The noise comes from torch's global generator, as ``sample()``'s does (the manoeuvre's uniform
        first, then the Gaussian's noise, then the discrete actions' uniforms). Single-Gaussian
        policies only (``action_bins`` 0).
        """
        if self.n_bins:
            raise ValueError("sample_one needs a single-Gaussian policy (action_bins 0)")
        o = out.detach().reshape(-1).cpu().numpy().astype(np.float64)
        m, log_prob, manoeuvre = len(self.manoeuvres), 0.0, NO_MANOEUVRE
        if m:
            u = float(torch.rand(1)[0]) if sample else None
            manoeuvre, log_prob = self._draw(o[:m], u)
            o = o[m + manoeuvre * self.head_dim : m + (manoeuvre + 1) * self.head_dim]
        nc = len(self.continuous)
        log_std = self.log_std.detach().cpu().numpy().astype(np.float64)
        eps = torch.randn(nc).numpy().astype(np.float64) if sample else np.zeros(nc)
        action = np.full(len(ACTION_NAMES), HOLD_ACTION, np.float64)
        action[self.cont_index.cpu().numpy()] = o[:nc] + np.exp(log_std) * eps
        log_prob += float(np.sum(-0.5 * eps**2 - log_std - 0.5 * np.log(2 * np.pi)))
        i = self.n_continuous_out
        us = torch.rand(len(self._disc)).numpy() if sample and self._disc else None
        for j, ((col, vals), n) in enumerate(zip(self._disc, self.n_logits, strict=True)):
            k, lp = self._draw(o[i : i + n], None if us is None else float(us[j]))
            i += n
            action[col] = float(vals[k])
            log_prob += lp
        return action.astype(np.float32), manoeuvre, log_prob

    @torch.inference_mode()
    def mode_one(self, inputs: dict[str, np.ndarray]) -> tuple[np.ndarray, int]:
        """The mode env action ``[4]`` and manoeuvre of one env-side input, as ``decide(batch_of_one(inputs))`` gives them.

        The learned skills' per-step call: no critic and no distribution objects (``sample_one``), the
        same numbers. Binned policies go through ``decide``.
        """
        obs = self.batch_of_one(inputs)
        if self.n_bins:
            a, k = self.decide(obs, deterministic=True)
            return a[0].numpy(), int(k[0])
        action, manoeuvre, _ = self.sample_one(self.actor(self.features(obs)), sample=False)
        return action, manoeuvre

    def decide(self, obs: dict[str, torch.Tensor], deterministic: bool = True) -> tuple[torch.Tensor, torch.Tensor]:
        """Env actions ``[B, 4]`` and manoeuvres ``[B]`` (``NO_MANOEUVRE`` without a manoeuvre head): the mode or a sample."""
        dist, _ = self.distribution(obs)
        return dist.mode_decision() if deterministic else dist.sample_decision()

    def act(self, obs: dict[str, torch.Tensor], deterministic: bool = True) -> torch.Tensor:
        """Env actions ``[B, 4]``: the mode (deterministic) or a sample; unowned columns at ``HOLD_ACTION``.

        Continuous columns are unclipped: the env clips to [-1, 1].
        """
        dist, _ = self.distribution(obs)
        return dist.mode() if deterministic else dist.sample()

    def _as_env(self, actions: torch.Tensor) -> torch.Tensor:
        if actions.shape[-1] == len(ACTION_NAMES):
            return actions
        if actions.shape[-1] == len(self.action_names):
            return self.env_action(actions)
        raise ValueError(
            f"actions have {actions.shape[-1]} columns; expected {len(self.action_names)} (owned) or {len(ACTION_NAMES)} (env)"
        )

    def env_action(self, actions: torch.Tensor) -> torch.Tensor:
        """Owned actions ``[B, k]`` as env actions ``[B, 4]``, the others at ``HOLD_ACTION``."""
        full = torch.full((*actions.shape[:-1], len(ACTION_NAMES)), HOLD_ACTION, dtype=actions.dtype, device=actions.device)
        full[..., self.action_index.to(actions.device)] = actions
        return full

    def evaluate_actions(
        self, obs: dict[str, torch.Tensor], actions: torch.Tensor, manoeuvres: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Joint log-probability ``[B]`` and entropy ``[B]`` of ``actions`` (and ``manoeuvres`` ``[B]``), and the value ``[B]``.

        ``actions`` are env ``[B, 4]`` or owned ``[B, k]``: a policy has no density over actions it
        does not own. A policy with a manoeuvre head needs the decisions' manoeuvres.
        """
        dist, value = self.distribution(obs)
        return dist.log_prob(self._as_env(actions), manoeuvres), dist.entropy(), value

    def log_prob(self, obs: dict[str, torch.Tensor], actions: torch.Tensor, manoeuvres: torch.Tensor | None = None) -> torch.Tensor:
        """Joint log-probability ``[B]`` of env ``[B, 4]`` or owned ``[B, k]`` actions (and their manoeuvres)."""
        dist, _ = self.distribution(obs)
        return dist.log_prob(self._as_env(actions), manoeuvres)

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
