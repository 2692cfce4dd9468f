"""Generalised advantage estimation over one expert's transitions, cut at every segment end.

An expert's transitions in one env form segments: from the step it takes over (a sub-task reset, a
hand-over from the planner) to the step it stops acting. A segment ends in one of two ways:

- **terminal**: the episode terminated (success, collision) or the expert reached its sub-goal; the
  return stops there (``next_value`` is ignored);
- **cut**: anything else — truncation at the time limit, a hand-over to another expert or to a
  recovery motion, the end of a rollout. The return is bootstrapped from ``next_value``, the
  critic's value of the state the expert would have acted on next.

Inside a segment ``next_value[t]`` is the value of the expert's next transition. gymnasium 1.x's
terminated/truncated split maps onto exactly these two cases, so the bootstrap after a time limit
is never zeroed (the common bug this module exists to avoid).
"""

from __future__ import annotations

import numpy as np


def gae(
    rewards: np.ndarray,
    values: np.ndarray,
    next_values: np.ndarray,
    terminal: np.ndarray,
    segment_end: np.ndarray,
    gamma: float,
    lam: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Advantages and returns (``advantage + value``) of one ordered stream of transitions.

    Args:
        rewards: ``[T]``, the expert's (scaled) reward of each step.
        values: ``[T]``, the critic's value of the state each step acted in.
        next_values: ``[T]``, V of the state after step ``t`` (the bootstrap where a segment is cut).
        terminal: ``[T]`` bool, the episode (or the expert's sub-task) ended at ``t``: no bootstrap.
        segment_end: ``[T]`` bool, the expert's segment ends at ``t`` (implied by ``terminal``): the
            advantage recursion does not reach across it.
        gamma: the discount.
        lam: GAE's lambda.
    """
    r = np.asarray(rewards, dtype=np.float64)
    v = np.asarray(values, dtype=np.float64)
    nv = np.asarray(next_values, dtype=np.float64)
    term = np.asarray(terminal, dtype=bool)
    end = np.asarray(segment_end, dtype=bool) | term
    if not (r.shape == v.shape == nv.shape == term.shape == end.shape) or r.ndim != 1:
        raise ValueError("rewards, values, next_values, terminal and segment_end must be 1-D of one length")
    if len(r) and not end[-1]:
        raise ValueError("the last transition of a stream must end its segment (cut or terminal)")
    adv = np.zeros_like(r)
    running = 0.0
    for t in range(len(r) - 1, -1, -1):
        delta = r[t] + (0.0 if term[t] else gamma * nv[t]) - v[t]
        running = delta + (0.0 if end[t] else gamma * lam * running)
        adv[t] = running
    return adv.astype(np.float32), (adv + v).astype(np.float32)
