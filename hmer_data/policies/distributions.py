"""The action distributions of a policy: the hybrid action, and the manoeuvre before it.

:class:`HybridDistribution` is one decision of the policy's own action space: the continuous actions
(v, omega) under a diagonal Gaussian or a mixture on action bins (``policies.bins``), and one
categorical per discrete action (``config.DISCRETE_ACTIONS``: the lift lower / hold / raise, the
clamp open / closed). :class:`ManoeuvreDistribution` is the parameterised action of the navigator
and the picker: the manoeuvre (``keys.MANOEUVRES``), then that manoeuvre's hybrid action. Both take
and give env actions ``[*B, 4]`` (the columns a policy does not own at ``HOLD_ACTION``), and
:func:`kl_from` is the KL between two of the same kind (PPO's anchor to the starting policy).
``decision_log_prob`` and ``decision_entropy`` are those of the discrete choices alone (the manoeuvre
and the discrete actions), what PPO learns with ``PPOConfig.learn`` "decisions".
"""

from __future__ import annotations

import torch
from torch.distributions import Categorical

from hmer_data.keys import ACTION_NAMES, NO_MANOEUVRE
from hmer_data.policies.bins import BinnedGaussian, DiagGaussian
from hmer_data.policies.config import HOLD_ACTION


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

    def decision_log_prob(self, actions: torch.Tensor, manoeuvres: torch.Tensor | None = None) -> torch.Tensor:
        """The log-prob ``[*B]`` of the discrete choices alone (here the discrete actions'; 0 without any)."""
        return sum(self._discrete_log_probs(actions), torch.zeros(actions.shape[:-1], dtype=actions.dtype, device=actions.device))

    def decision_entropy(self) -> torch.Tensor:
        """The entropy ``[*B]`` of the discrete choices alone."""
        h = self.cont.entropy()
        return sum((c.entropy() for c in self.cats), torch.zeros_like(h))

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

    def decision_log_prob(self, actions: torch.Tensor, manoeuvres: torch.Tensor | None = None) -> torch.Tensor:
        """The log-prob ``[B]`` of the discrete choices alone: the manoeuvre's, and its discrete actions'."""
        _, disc, m = self._parts(actions, manoeuvres, fit=False)
        return m + sum(disc, torch.zeros_like(m))

    def decision_entropy(self) -> torch.Tensor:
        """The entropy ``[B]`` of the discrete choices alone: H(K) + sum_k p(k) H(discrete actions | k)."""
        return self.manoeuvre.entropy() + (self.manoeuvre.probs * self.heads.decision_entropy()).sum(-1)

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


def kl_from(reference: PolicyDistribution, dist: PolicyDistribution) -> torch.Tensor:
    """KL(reference || dist) ``[B]`` of two policy distributions.

    Of two hybrid ones: the Gaussians' plus each categorical's. With a manoeuvre head (the chain
    rule of the parameterised action): the manoeuvre's KL plus each manoeuvre's action KL weighted
    by the reference's probability of that manoeuvre.
    """
    from torch.distributions import kl_divergence

    if reference.has_manoeuvre != dist.has_manoeuvre:
        raise ValueError("the KL anchor needs two policies of the same kind (both with a manoeuvre head or neither)")
    if isinstance(reference, ManoeuvreDistribution) and isinstance(dist, ManoeuvreDistribution):
        heads = kl_from(reference.heads, dist.heads)  # [B, M]
        return kl_divergence(reference.manoeuvre, dist.manoeuvre) + (reference.manoeuvre.probs * heads).sum(-1)
    if not (isinstance(reference, HybridDistribution) and isinstance(dist, HybridDistribution)):
        raise TypeError(f"no KL of a {type(reference).__name__} and a {type(dist).__name__}")
    if not (isinstance(reference.cont, DiagGaussian) and isinstance(dist.cont, DiagGaussian)):
        raise ValueError("the KL anchor needs single-Gaussian policies (action_bins 0)")
    kl = kl_divergence(reference.cont.normal, dist.cont.normal).sum(-1)
    for r, c in zip(reference.cats, dist.cats, strict=True):
        kl = kl + kl_divergence(r, c)
    return kl
