"""The continuous part of a policy's action distribution: one Gaussian, or Gaussians on action bins.

The demonstrators switch between manoeuvres on sharp conditions of the record: stop or go for a
person in the corridor, turn left or right for a path point straight behind, drive on or back onto a
goal beside the truck. A single Gaussian fitted to such data puts its mean between the manoeuvres
(half speed towards the person, no turn at all), which is the commonest way a cloned navigator
fails (docs/results.md). :class:`BinnedGaussian` represents them: the continuous actions are
clustered into K bins (k-means on the training actions, fixed before training), and the policy
predicts a categorical over the bins and, per bin, an offset from its centre. It is a mixture of K
Gaussians with a shared, state-independent std: acting deterministically takes the most probable
bin's mean, so it picks one manoeuvre instead of averaging them; sampling and the density stay
available for PPO. Behavioural cloning fits it with the bin of each demonstrated action
(``fit_log_prob``: the cross-entropy of the nearest bin plus that bin's Gaussian), as
Behavior Transformers do (Shafiullah et al. 2022).
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch.distributions import Categorical, Normal

# The distributions here are built on every decision of a rollout (batches of one) and on every
# minibatch; torch's argument validation would cost about a quarter of a rollout decision, and the
# networks' outputs are in their supports by construction.


class DiagGaussian:
    """A diagonal Gaussian over the continuous actions ``[B, d]``."""

    def __init__(self, mean: torch.Tensor, std: torch.Tensor):
        self.normal = Normal(mean, std.expand_as(mean), validate_args=False)

    def log_prob(self, x: torch.Tensor) -> torch.Tensor:
        return self.normal.log_prob(x).sum(-1)

    def fit_log_prob(self, x: torch.Tensor) -> torch.Tensor:
        return self.log_prob(x)

    def entropy(self) -> torch.Tensor:
        return self.normal.entropy().sum(-1)

    def mode(self) -> torch.Tensor:
        return self.normal.mean

    def sample(self) -> torch.Tensor:
        return self.normal.sample()


class BinnedGaussian:
    """A mixture of Gaussians, one per action bin: bin k's mean is its centre plus a predicted offset.

    ``logits`` ``[B, K]``, ``means`` ``[B, K, d]`` (centres + offsets), ``std`` ``[d]``, ``centers`` ``[K, d]``.
    """

    def __init__(self, logits: torch.Tensor, means: torch.Tensor, std: torch.Tensor, centers: torch.Tensor):
        self.cat = Categorical(logits=logits, validate_args=False)
        self.means, self.std, self.centers = means, std, centers

    def bin_of(self, x: torch.Tensor) -> torch.Tensor:
        """The bin ``[B]`` whose centre is nearest to each action."""
        return ((x[..., None, :] - self.centers) ** 2).sum(-1).argmin(-1)

    def _component_log_prob(self, x: torch.Tensor) -> torch.Tensor:  # [B, K]
        return Normal(self.means, self.std.expand_as(self.means), validate_args=False).log_prob(x[..., None, :]).sum(-1)

    def log_prob(self, x: torch.Tensor) -> torch.Tensor:
        """The mixture's log-density ``[B]``."""
        return torch.logsumexp(self.cat.logits + self._component_log_prob(x), dim=-1)

    def fit_log_prob(self, x: torch.Tensor) -> torch.Tensor:
        """The behavioural-cloning objective: log p(bin of x) + log N(x | that bin's mean)."""
        k = self.bin_of(x)
        comp = self._component_log_prob(x).gather(-1, k[..., None]).squeeze(-1)
        return self.cat.log_prob(k) + comp

    def entropy(self) -> torch.Tensor:
        """The bins' entropy plus one component's: an upper bound of the mixture's (no closed form)."""
        d = self.means.shape[-1]
        gauss = d * (0.5 + 0.5 * math.log(2 * math.pi)) + torch.log(self.std).sum()
        return self.cat.entropy() + gauss

    def _pick(self, k: torch.Tensor) -> torch.Tensor:
        idx = k[..., None, None].expand(*k.shape, 1, self.means.shape[-1])
        return self.means.gather(-2, idx).squeeze(-2)

    def mode(self) -> torch.Tensor:
        """The mean of the most probable bin: one manoeuvre, never an average of two."""
        return self._pick(self.cat.logits.argmax(-1))

    def sample(self) -> torch.Tensor:
        mean = self._pick(self.cat.sample())
        return mean + self.std * torch.randn_like(mean)


def kmeans(x: np.ndarray, k: int, seed: int = 0, iters: int = 30, max_points: int = 50_000) -> np.ndarray:
    """Cluster centres ``[k, d]`` of the rows of ``x`` (k-means++ seeding, then Lloyd iterations).

    Runs on a random subsample of at most ``max_points`` rows; deterministic for a given ``seed``.
    With fewer distinct rows than ``k``, the remaining centres repeat the last one chosen (a
    repeated centre never wins a row, so its bin is simply never demonstrated).
    """
    x = np.asarray(x, dtype=np.float64)
    if x.ndim != 2 or len(x) == 0 or k <= 0:
        raise ValueError(f"kmeans needs rows [N, d] with N > 0 and k > 0, got shape {x.shape} and k={k}")
    rng = np.random.default_rng(seed)
    if len(x) > max_points:
        x = x[rng.choice(len(x), max_points, replace=False)]
    centers = [x[rng.integers(len(x))]]
    d2 = ((x - centers[0]) ** 2).sum(1)
    for _ in range(1, k):
        total = d2.sum()
        if total <= 0:  # every row already sits on a centre
            centers.append(centers[-1])
            continue
        c = x[rng.choice(len(x), p=d2 / total)]
        centers.append(c)
        d2 = np.minimum(d2, ((x - c) ** 2).sum(1))
    c = np.stack(centers)
    for _ in range(iters):
        assign = ((x[:, None, :] - c[None]) ** 2).sum(-1).argmin(1)
        new = c.copy()
        for j in range(k):
            members = x[assign == j]
            if len(members):
                new[j] = members.mean(0)
        if np.allclose(new, c):
            break
        c = new
    return c.astype(np.float32)
