"""Frames with another previous manoeuvre, labelled by the demonstrator: against the copycat shortcut.

A learner that sees its previous manoeuvre can score well by copying it: in the demonstrations the
manoeuvre changes on a few frames a segment, so "the same as before" is right almost everywhere
(the copycat failure of history inputs, Wen et al. 2020). In closed loop such a learner stays in a
manoeuvre after the record says to leave it: a turn onto the pallet's axis goes on after the truck
has drifted off the axis, because the demonstrator never drifts and so never shows the way out.

The demonstrator is a pure function of the record (``planner.demonstrator_decision``), so it can
label a frame whose previous manoeuvre is another one: the decision it would take there, and that
manoeuvre's action. ``with_other_previous`` adds such copies of a share of the training frames (the
previous manoeuvre drawn uniformly among the others). Their labels are exact, as in DAgger; only
the previous manoeuvre differs from a recorded frame, and the decision rules read nothing of the
image or the raw scans, so the copies share those with their originals (held once, ``RowView``).
"""

from __future__ import annotations

import numpy as np

from hmer_data.keys import MANOEUVRES, OBS_IMAGE_FRONT, OBS_LIDAR, OBS_LIDAR_DYNAMIC, OBS_PREV_MANOEUVRE, Expert
from hmer_data.planner.demonstrator import demonstrator_decision
from hmer_data.train.data import BCData, RowView

_NOT_READ = (OBS_IMAGE_FRONT, OBS_LIDAR, OBS_LIDAR_DYNAMIC)  # what no decision rule reads (the copies share them)

# hmer-train-bc's default share per kind. The navigator's: a learned navigator cloned without copies
# began a wait about 1 m past the demonstrator's stop distance, because the only frames with
# "drive" before and "wait" to do are the few hundred onsets, one a wait; the copies fill that
# region with exact labels (the boundary moved to about 0.4 m past; HBC on 100 tuning scenarios 84%
# against 79%, the rule fixed before either figure; docs/results.md, v8). The picker's copies cost
# it its pick (timeouts in 52 of 100 tuning scenarios, v5), so it has none.
OTHER_PREVIOUS_SHARE = {"nav": 0.5, "pick": 0.0}

# hmer-train-bc's default ``--speed-share`` per kind (``with_other_speed``). The navigator's 0.5, by a
# rule fixed before its figures (higher HBC success on 100 tuning scenarios, ties to 0): 86% against
# 84%, 14 collisions against 16 (p = 0.73; docs/results.md, v9).
SPEED_SHARE = {"nav": 0.5}
_V = 0  # index of the forward speed in OBS_STATE (keys.STATE_NAMES)

# hmer-train-bc's default ``--gap-share`` per kind (``with_other_gap``). The navigator's 0.25, by a
# rule fixed before its figures (fewer collisions than the v9 defaults' 14 in the 100 tuning
# scenarios of HBC, success not below their 86%): 97% and 2 collisions, none of them the navigator's
# (p = 0.013; docs/results.md, v9 continued).
GAP_SHARE = {"nav": 0.25}
GAP_RANGE_M = 4.0  # the copies' gap ahead is drawn in [0, GAP_RANGE_M] m: where the waits of every speed begin


def _picked(rng: np.random.Generator, train_idx: np.ndarray, share: float) -> np.ndarray:
    """The training frames to copy: ``share`` of ``train_idx`` (with replacement above 1), sorted."""
    return np.sort(rng.choice(train_idx, size=max(1, round(share * len(train_idx))), replace=share > 1.0))


def _relabelled_copies(
    data: BCData, train_idx: np.ndarray, expert: Expert, picked: np.ndarray, key: str, values: np.ndarray, added: tuple[str, str]
) -> tuple[BCData, np.ndarray]:
    """``data`` with relabelled copies of the frames ``picked`` appended, and the grown training indices.

    Each copy's field ``key`` is its row of ``values``; its action and manoeuvre are
    ``demonstrator_decision`` on the copy. ``added`` names the counts of copies and of copies whose
    manoeuvre label changed.
    """
    actions = np.empty((len(picked), data.actions.shape[1]), np.float32)
    manoeuvres = np.empty(len(picked), np.int64)
    keys = [k for k in data.inputs if k not in _NOT_READ]
    for j, i in enumerate(picked):
        record = {k: data.inputs[k][i] for k in keys}
        record[key] = values[j]
        actions[j], manoeuvres[j] = demonstrator_decision(expert, record)
    inputs = {
        k: RowView.of(v).extended(picked) if k in _NOT_READ else np.concatenate([v, values if k == key else v[picked]])
        for k, v in data.inputs.items()
    }
    grown = BCData(
        kind=data.kind,
        source=data.source,
        inputs=inputs,
        actions=np.concatenate([data.actions, actions]),
        trajectory=np.concatenate([data.trajectory, data.trajectory[picked]]),
        manoeuvres=np.concatenate([data.manoeuvres, manoeuvres]),
        stats=data.stats,
        info=data.info,
        dropped=dict(data.dropped),
        copy_of=np.concatenate([np.full(len(data), -1) if data.copy_of is None else data.copy_of, picked]).astype(np.int64),
    )
    grown.added = {**data.added, added[0]: len(picked), added[1]: int((manoeuvres != data.manoeuvres[picked]).sum())}
    return grown, np.concatenate([train_idx, len(data) + np.arange(len(picked))])


def with_other_previous(data: BCData, train_idx: np.ndarray, share: float, seed: int) -> tuple[BCData, np.ndarray]:
    """``data`` with relabelled copies of ``share`` of ``train_idx`` appended, and the grown training indices.

    Each copy's previous manoeuvre is another class than the original's, drawn uniformly; its
    action and manoeuvre are ``demonstrator_decision`` on the copy. Validation frames are never copied.
    """
    expert = Expert(data.kind) if data.kind in {e.value for e in Expert} else None
    if share <= 0 or expert is None or not MANOEUVRES[expert] or data.manoeuvres is None or len(train_idx) == 0:
        return data, train_idx
    n_classes = len(MANOEUVRES[expert])
    rng = np.random.default_rng(seed)
    picked = _picked(rng, train_idx, share)
    prev = data.inputs[OBS_PREV_MANOEUVRE][picked].argmax(1)
    other = (prev + rng.integers(1, n_classes, size=len(picked))) % n_classes  # any class but the recorded one
    new_prev = np.eye(n_classes, dtype=np.float32)[other]
    return _relabelled_copies(
        data, train_idx, expert, picked, OBS_PREV_MANOEUVRE, new_prev, ("other_previous_manoeuvre", "manoeuvre_label_changed")
    )


def with_other_speed(data: BCData, train_idx: np.ndarray, share: float, seed: int) -> tuple[BCData, np.ndarray]:
    """``data`` with copies of ``share`` of ``train_idx`` at another speed, relabelled, appended; and the grown training indices.

    The navigator's wait depends on the speed (its stop distance grows with v squared), but in the
    demonstrations the truck reaches an obstacle at speed only on the one frame a wait begins: the
    frames past the stop distance at speed, where a learner that waits late finds itself, are never
    shown. A copy keeps every field of its record but the forward speed in ``observation.state``,
    drawn uniformly between 0 and the fastest training frame's; no other field of a nav record
    depends on the speed, so the copy is a state the truck can be in, and ``demonstrator_decision``
    labels it exactly (its manoeuvre and action). Validation frames are never copied.
    """
    from hmer_data.keys import OBS_STATE

    if share <= 0 or data.kind != Expert.NAV.value or data.manoeuvres is None or len(train_idx) == 0:
        return data, train_idx
    rng = np.random.default_rng(seed + 1)  # not the other-previous copies' draws
    picked = _picked(rng, train_idx, share)
    state = data.inputs[OBS_STATE][picked].copy()
    state[:, _V] = rng.uniform(0.0, float(data.inputs[OBS_STATE][train_idx, _V].max()), size=len(picked)).astype(np.float32)
    return _relabelled_copies(data, train_idx, Expert.NAV, picked, OBS_STATE, state, ("other_speed", "other_speed_label_changed"))


def with_other_gap(data: BCData, train_idx: np.ndarray, share: float, seed: int) -> tuple[BCData, np.ndarray]:
    """``data`` with copies of ``share`` of ``train_idx`` with a moving obstacle ahead at another gap, relabelled, appended.

    The wait's boundary is a curve in (gap ahead, speed): the stop distance v^2 / (2 a_max) plus a
    margin. The demonstrations cross it once per wait, at the speed the truck had, so the learner
    sees a handful of frames on each side of it and learns it blurred (a wait about 0.3 m late in
    the v9 diagnosis, docs/results.md). A copy keeps every field of its record but
    ``observation.obstacles``: the gap ahead drawn uniformly in [0, ``GAP_RANGE_M``] m and the gap
    from the axle in any direction (the turns' sweep) no wider than an obstacle straight ahead at that
    gap would leave it, so the copy is a reading the truck can have, and
    ``demonstrator_decision``, which reads the gaps and not the scans, labels it exactly. The scans
    are the original's: the copies ask the learner to read the gaps, which are what the waits
    follow. Validation frames are never copied.
    """
    from hmer_data.keys import OBS_OBSTACLES, OBSTACLE_NAMES
    from hmer_data.planner.nav import NAV

    if share <= 0 or data.kind != Expert.NAV.value or data.manoeuvres is None or len(train_idx) == 0:
        return data, train_idx
    ahead, sweep = OBSTACLE_NAMES.index("ahead_m"), OBSTACLE_NAMES.index("sweep_m")
    rng = np.random.default_rng(seed + 2)  # not the other copies' draws
    picked = _picked(rng, train_idx, share)
    gaps = data.inputs[OBS_OBSTACLES][picked].copy()
    gaps[:, ahead] = rng.uniform(0.0, GAP_RANGE_M, size=len(picked)).astype(np.float32)
    gaps[:, sweep] = np.minimum(gaps[:, sweep], gaps[:, ahead] + np.float32(NAV.front_extent))
    return _relabelled_copies(data, train_idx, Expert.NAV, picked, OBS_OBSTACLES, gaps, ("other_gap", "other_gap_label_changed"))
