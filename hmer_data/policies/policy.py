"""The expert policies' model: one class for the three experts and the monolithic Flat policy.

A policy is an encoder (per expert, paper Sec. V-B) with separate actor and critic MLP heads. What
it reads and decides, and the sizes of its networks, are its :class:`~hmer_data.policies.config.PolicyConfig`;
its actions' distributions are ``policies.distributions``'. The actor is hybrid: the continuous
actions (v, omega) get a diagonal Gaussian, or optionally a mixture of Gaussians on action bins
(``policies.bins``), whose log-std is a state-independent parameter floored at ``log_std_min``;
each discrete action has a categorical head. The navigator and the picker also decide their
manoeuvre (``keys.MANOEUVRES``): a categorical head of its own and, per manoeuvre, its own copy
of the action head (:class:`~hmer_data.policies.distributions.ManoeuvreDistribution`). The
manoeuvre is not an env action: the skill feeds it back to its pipeline, whose next record
carries it as the previous manoeuvre. Its log-prob and entropy are part of the joint ones, so PPO
improves it like the other discrete heads.

The same object serves BC (``fit_log_prob_parts`` of dataset actions and manoeuvres), PPO
(``evaluate``: log-prob, entropy and value of a batch of decisions; ``actor_output`` and
``value_from_features`` for the rollouts) and the planner (deterministic ``mode_one`` inside a
:class:`~hmer_data.policies.learned.LearnedSkill`).

Inputs are the datasets' feature keys (``hmer_data.keys``); low-dimensional inputs are normalised
by statistics stored in the model (buffers, so they travel in ``model.safetensors``), images are
uint8 ``[B, H, W, C]`` scaled to [0, 1].

Saved as ``config.json`` + ``model.safetensors`` (huggingface_hub's ``PyTorchModelHubMixin``, so
``push_to_hub``/``from_pretrained`` work) plus a readable ``normalization.json`` and
``provenance.json``.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import safetensors.torch
import torch
from huggingface_hub import PyTorchModelHubMixin
from safetensors import SafetensorError
from torch import nn
from torch.distributions import Categorical

from hmer_data.keys import ACTION_NAMES, NO_MANOEUVRE, OBS_IMAGE_FRONT
from hmer_data.policies.bins import BinnedGaussian, DiagGaussian
from hmer_data.policies.config import (
    FLAT,
    HOLD_ACTION,
    IMAGE_KEYS,
    INPUTS,
    OWNED_ACTIONS,
    POLICY_KINDS,
    SCAN_KEYS,
    CheckpointError,
    PolicyConfig,
    policy_config,
)
from hmer_data.policies.distributions import HybridDistribution, ManoeuvreDistribution, PolicyDistribution
from hmer_data.policies.networks import LidarCNN, NatureCNN, mlp

__all__ = [
    "FLAT",
    "HOLD_ACTION",
    "INPUTS",
    "OWNED_ACTIONS",
    "POLICY_KINDS",
    "CheckpointError",
    "ExpertPolicy",
    "PolicyConfig",
    "PolicyEvaluation",
    "policy_config",
    "resolve_device",
]

STD_FLOOR = 1e-3  # a feature constant in the data is centred, not blown up


def resolve_device(name: str) -> torch.device:
    """A ``--device`` value as a torch device: ``auto`` is cuda where available, else cpu."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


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

    def __init__(self, config: PolicyConfig | dict[str, Any]):
        super().__init__()
        config = config if isinstance(config, PolicyConfig) else PolicyConfig.from_dict(config)
        self._set_config(config)
        self.kind = config.kind
        self.inputs = dict(config.inputs)
        self.low_dim = [k for k in self.inputs if k not in IMAGE_KEYS]
        self.norm = nn.ModuleDict({_slot(k): Normaliser(self.inputs[k][0]) for k in self.low_dim})
        feat = 0
        self.lidar = self.camera = None
        self.scan_keys = [k for k in SCAN_KEYS if k in self.inputs]
        if self.scan_keys:
            self.lidar = LidarCNN(self.inputs[self.scan_keys[0]][0], embed=config.lidar_embed, in_channels=len(self.scan_keys))
            feat += self.lidar.out_dim
        if OBS_IMAGE_FRONT in self.inputs:
            self.camera = NatureCNN(self.inputs[OBS_IMAGE_FRONT], embed=config.image_embed)  # type: ignore[arg-type]
            feat += self.camera.out_dim
        self.vector_keys = [k for k in self.low_dim if k not in self.scan_keys]
        n_vector = sum(self.inputs[k][0] for k in self.vector_keys)
        embed = config.vector_embed
        self.vector_encoder = mlp(n_vector, [embed, embed], act=nn.ReLU) if embed and n_vector else None
        feat += embed if self.vector_encoder is not None else n_vector
        self.action_names = config.action_names
        self.continuous = config.continuous_actions
        self.discrete = list(config.discrete_actions)
        self.register_buffer("action_index", torch.tensor([ACTION_NAMES.index(n) for n in self.action_names]), persistent=False)
        self.register_buffer(
            "cont_index", torch.tensor([ACTION_NAMES.index(n) for n in self.continuous], dtype=torch.long), persistent=False
        )
        self._disc = [(ACTION_NAMES.index(n), torch.tensor(v)) for n, v in self.discrete]
        self.n_logits = [len(v) for _, v in self.discrete]
        nc = len(self.continuous)
        self.n_bins = config.action_bins if nc else 0
        # The bins' centres are fitted to the training actions (``set_action_bins``) and saved with the weights.
        self.register_buffer("bin_centers", torch.zeros(self.n_bins, nc), persistent=self.n_bins > 0)
        self.n_continuous_out = self.n_bins * (1 + nc) if self.n_bins else nc
        self.manoeuvres = config.manoeuvres
        # The actor's output: [manoeuvre logits (M) | M x head] with a manoeuvre head, else [head];
        # a head is [continuous part | each discrete action's logits].
        self.head_dim = self.n_continuous_out + sum(self.n_logits)
        m = len(self.manoeuvres)
        self.actor = mlp(feat, list(config.hidden), m * (1 + self.head_dim) if m else self.head_dim)
        self.critic = mlp(feat, list(config.hidden), 1)
        self.log_std_param = nn.Parameter(torch.full((len(self.continuous),), config.log_std_init))
        self.feature_dim = feat

    def _set_config(self, config: PolicyConfig) -> None:
        self.config = config
        self._hub_mixin_config = config.to_dict()  # what ``save_pretrained`` and ``push_to_hub`` write as config.json

    def update_config(self, **changes: Any) -> None:
        """Change network options of the config (validated), and what ``save`` writes with it."""
        self._set_config(dataclasses.replace(self.config, **changes))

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
        return self.log_std_param.clamp_min(self.config.log_std_min)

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

    def actor_output(self, f: torch.Tensor) -> torch.Tensor:
        """The actor head's raw output ``[B, D]`` on encoder features ``f`` ``[B, F]`` (``distribution_from_output`` reads it)."""
        return self.actor(f)

    def value_from_features(self, f: torch.Tensor) -> torch.Tensor:
        """The critic's value ``[B]`` on encoder features ``f`` ``[B, F]``."""
        return self.critic(f).squeeze(-1)

    def distribution(self, obs: dict[str, torch.Tensor]) -> tuple[PolicyDistribution, torch.Tensor]:
        f = self.features(obs)
        return self.distribution_from_features(f), self.critic(f).squeeze(-1)

    def distribution_from_features(self, f: torch.Tensor) -> PolicyDistribution:
        """The actor's distribution on encoder features ``f``."""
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

    def sample_one(self, out: torch.Tensor, sample: bool = True, continuous: bool = True) -> tuple[np.ndarray, int, float]:
        """One decision from the actor head's output ``out`` ``[1, D]``: env action, manoeuvre and log-prob.

        The env action ``[4]`` (sampled, or the mode), the manoeuvre (``NO_MANOEUVRE`` without a
        manoeuvre head) and their joint log-prob, as ``distribution_from_output(out)`` gives them.
        ``continuous`` False: the continuous actions at their mean and outside the log-prob, which is
        then the discrete choices' alone (``decision_log_prob``; PPO on the decisions only).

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
        eps = torch.randn(nc).numpy().astype(np.float64) if sample and continuous else np.zeros(nc)
        action = np.full(len(ACTION_NAMES), HOLD_ACTION, np.float64)
        action[self.cont_index.cpu().numpy()] = o[:nc] + np.exp(log_std) * eps
        if continuous:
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

    def evaluate(
        self,
        obs: dict[str, torch.Tensor] | None,
        actions: torch.Tensor,
        manoeuvres: torch.Tensor | None = None,
        *,
        features: torch.Tensor | None = None,
        value_grad_to_encoder: bool = True,
        decisions_only: bool = False,
    ) -> PolicyEvaluation:
        """Joint log-probability ``[B]`` and entropy ``[B]`` of decisions, the value ``[B]`` of their states, and the distribution.

        ``actions`` are env ``[B, 4]`` or owned ``[B, k]``: a policy has no density over actions it
        does not own. A policy with a manoeuvre head needs the decisions' ``manoeuvres`` ``[B]``.
        The states are ``obs``, or ``features``, their encoder features ``[B, F]`` (a frozen
        encoder's, kept by a rollout). ``value_grad_to_encoder`` False: the value is computed on
        detached features, so that its loss does not move the encoder the actor shares.
        ``decisions_only``: the log-probability and entropy of the discrete choices alone (the
        manoeuvre and the discrete actions; ``sample_one(continuous=False)``'s log-prob).
        """
        f = self.features(obs) if features is None else features
        dist = self.distribution_from_features(f)
        value = self.critic(f if value_grad_to_encoder else f.detach()).squeeze(-1)
        env = self._as_env(actions)
        if decisions_only:
            return PolicyEvaluation(dist.decision_log_prob(env, manoeuvres), dist.decision_entropy(), value, dist)
        return PolicyEvaluation(dist.log_prob(env, manoeuvres), dist.entropy(), value, dist)

    def log_prob(self, obs: dict[str, torch.Tensor], actions: torch.Tensor, manoeuvres: torch.Tensor | None = None) -> torch.Tensor:
        """Joint log-probability ``[B]`` of env ``[B, 4]`` or owned ``[B, k]`` actions (and their manoeuvres)."""
        dist, _ = self.distribution(obs)
        return dist.log_prob(self._as_env(actions), manoeuvres)

    def value(self, obs: dict[str, torch.Tensor] | None = None, *, features: torch.Tensor | None = None) -> torch.Tensor:
        """The value ``[B]`` of observations, or of their encoder ``features``."""
        return self.critic(self.features(obs) if features is None else features).squeeze(-1)

    # -- what PPO trains ------------------------------------------------------------------------
    def critic_parameters(self) -> list[nn.Parameter]:
        """The critic head's parameters (the rest is the actor's: encoder, actor head, log-std)."""
        return list(self.critic.parameters())

    def encoder_parameters(self) -> list[nn.Parameter]:
        """What ``features`` computes with: the scan and image CNNs and the vector MLP."""
        return [p for m in (self.lidar, self.camera, self.vector_encoder) if m is not None for p in m.parameters()]

    def actor_output_layer(self) -> nn.Linear:
        """The actor's last linear layer, whose rows are the actor output's entries (``decision_rows``)."""
        return [m for m in self.actor.modules() if isinstance(m, nn.Linear)][-1]

    def decision_rows(self) -> torch.Tensor:
        """Bool ``[D]`` over the actor output: True at the discrete choices' logits (manoeuvre, lift, clamp).

        The output is [manoeuvre logits (M) | M x head] with a manoeuvre head, else [head]; a head is
        [continuous part | each discrete action's logits].
        """
        head = torch.zeros(self.head_dim, dtype=torch.bool)
        head[self.n_continuous_out :] = True
        m = len(self.manoeuvres)
        return torch.cat([torch.ones(m, dtype=torch.bool), head.repeat(m)]) if m else head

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
        """A saved policy (``save``); :class:`CheckpointError` naming the file that is not one."""
        directory = Path(directory)
        if not (directory / "config.json").is_file() or not (directory / "model.safetensors").is_file():
            raise FileNotFoundError(f"{directory} is not a saved policy (needs config.json and model.safetensors)")
        policy = cls(PolicyConfig.load(directory / "config.json"))
        weights = directory / "model.safetensors"
        try:
            safetensors.torch.load_model(policy, weights, strict=True, device=map_location)
        except (SafetensorError, RuntimeError, OSError) as e:
            first = (str(e).strip() or type(e).__name__).splitlines()[0]
            raise CheckpointError(f"{weights}: not the weights of the policy its config.json describes ({first})") from None
        policy.eval()
        return policy


class PolicyEvaluation(NamedTuple):
    """A batch of decisions as the policy sees them now (``ExpertPolicy.evaluate``)."""

    log_prob: torch.Tensor  # [B], joint: continuous, discrete and manoeuvre parts
    entropy: torch.Tensor  # [B]
    value: torch.Tensor  # [B]
    distribution: PolicyDistribution  # for a KL to another policy's
