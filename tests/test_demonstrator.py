"""The imitation contract: the demonstrator is a function of the record its phase dataset stores.

Every rule-based decision reads the expert's record (``planner.pipeline``), so a frame's recorded
action and manoeuvre can be recomputed from its recorded observation alone, and the live
demonstrator does exactly that.
"""

from __future__ import annotations

import glob
import json

import gymnasium as gym
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch

from hmer_data.collect.features import RECOVERY
from hmer_data.dataset_io import decode_png, unpack_record_fields
from hmer_data.keys import ACTION, ACTION_NAMES, MANOEUVRE, MANOEUVRES, NO_MANOEUVRE, OBS_IMAGE_FRONT, OBS_STATE, STATE_NAMES, Expert
from hmer_data.planner import demonstrator_action, demonstrator_decision
from hmer_data.planner.rule_based import rule_based_planner
from hmer_data.planner.runner import run_episode
from hmer_data.records import RECORD_KEYS
from hmer_data.seeds import TUNING

_CLAMP_ACTION = ACTION_NAMES.index("clamp")
_CLAMP_STATE = STATE_NAMES.index("clamp")


def _frames(run, expert: Expert) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray]:
    """A phase dataset's records, actions and recovery tags, as stored (``_manoeuvres``: its manoeuvre column)."""
    features = json.loads((run / expert.value / "meta" / "info.json").read_text())["features"]
    tab = unpack_record_fields(pa.concat_tables([pq.read_table(f) for f in sorted(glob.glob(f"{run}/{expert.value}/data/*/*.parquet"))]), features)
    obs = {}
    for k, shape in RECORD_KEYS[expert].items():
        col = tab[k].to_pylist()
        if k == OBS_IMAGE_FRONT:
            obs[k] = np.stack([decode_png(c["bytes"]) for c in col])
        else:  # a feature of shape (1,) is stored as a plain column
            obs[k] = np.asarray(col, dtype=np.float32).reshape(len(col), *shape)
    return obs, np.asarray(tab[ACTION].to_pylist(), dtype=np.float32), np.asarray(tab[RECOVERY].to_pylist(), dtype=bool)


def _manoeuvres(run, expert: Expert) -> np.ndarray:
    if not MANOEUVRES[expert]:
        return np.full(0, NO_MANOEUVRE)
    tab = pa.concat_tables([pq.read_table(f, columns=[MANOEUVRE]) for f in sorted(glob.glob(f"{run}/{expert.value}/data/*/*.parquet"))])
    return np.asarray(tab[MANOEUVRE].to_pylist(), dtype=np.int64).reshape(-1)


@pytest.mark.parametrize("expert", list(Expert))
def test_the_demonstrator_reproduces_every_recorded_action_and_manoeuvre_from_its_record(bc_run, expert):
    obs, actions, recovery = _frames(bc_run, expert)
    rows = np.flatnonzero(~recovery)
    assert len(rows) > 50
    decisions = [demonstrator_decision(expert, {k: v[i] for k, v in obs.items()}) for i in rows]
    replayed = np.stack([a for a, _ in decisions])
    mismatch = np.flatnonzero(~(replayed == actions[rows]).all(axis=1))
    assert len(mismatch) == 0, f"{len(mismatch)} of {len(rows)} frames differ, first at row {rows[mismatch[0]]}"
    manoeuvres = np.array([k for _, k in decisions])
    if MANOEUVRES[expert]:
        recorded = _manoeuvres(bc_run, expert)[rows]
        assert (manoeuvres == recorded).all(), f"{int((manoeuvres != recorded).sum())} of {len(rows)} manoeuvres differ"
        assert len(np.unique(manoeuvres)) >= 3
    else:
        assert (manoeuvres == NO_MANOEUVRE).all()


def test_the_live_demonstrator_acts_on_its_record_and_a_rerun_repeats_it():
    env = gym.make("hmer/ForkliftWarehouse-v0", camera=True)
    try:
        runs = []
        for _ in range(2):
            planner = rule_based_planner(env.unwrapped.cfg)
            steps: list[tuple[np.ndarray, np.ndarray]] = []
            manoeuvres: list[tuple[int, int]] = []

            def hook(obs, action, expert, info, planner=planner, steps=steps, manoeuvres=manoeuvres):
                if not info.get("predicates") or planner.state.value == "backoff":
                    return
                replayed, manoeuvre = demonstrator_decision(expert, planner.record)
                steps.append((np.asarray(action).copy(), replayed))
                manoeuvres.append((planner.manoeuvre, manoeuvre))

            result = run_episode(env, planner, TUNING.start + 3, on_step=hook)
            runs.append((result, steps))
    finally:
        env.close()
    (r1, s1), (r2, s2) = runs
    assert r1.success and len(s1) > 100
    assert all(np.array_equal(a, b) for a, b in s1), "an action was not the demonstrator's on the record it acted on"
    assert all(live == replayed for live, replayed in manoeuvres), "a manoeuvre was not the demonstrator's on its record"
    assert (r1.success, r1.steps, r1.cycle_time_s) == (r2.success, r2.steps, r2.cycle_time_s)
    assert all(np.array_equal(a1, a2) for (a1, _), (a2, _) in zip(s1, s2, strict=True))


def test_the_demonstrator_has_no_memory(bc_run):
    """Every recorded frame of every expert, asked in a shuffled order with the experts interleaved,
    gets the recorded action and manoeuvre: nothing of an earlier call carries over into a later one."""
    frames = {e: (_frames(bc_run, e), _manoeuvres(bc_run, e)) for e in Expert}
    calls = [(e, i) for e, ((_, _, recovery), _) in frames.items() for i in np.flatnonzero(~recovery)]
    assert {e for e, _ in calls} == set(Expert)
    for j in np.random.default_rng(0).permutation(len(calls)):
        e, i = calls[j]
        (obs, actions, _), manoeuvres = frames[e]
        action, manoeuvre = demonstrator_decision(e, {k: v[i] for k, v in obs.items()})
        assert np.array_equal(action, actions[i]), (e.value, int(i))
        assert manoeuvre == (manoeuvres[i] if MANOEUVRES[e] else NO_MANOEUVRE), (e.value, int(i))
    rec = {k: v[0] for k, v in frames[Expert.PLACE][0][0].items()}
    with pytest.raises(ValueError, match="expert must be one of"):
        demonstrator_action("forklift", rec)


def test_bc_with_the_discrete_clamp_releases_where_the_demonstrator_does(trained, bc_run):
    """The place expert's clamp head opens on the demonstrator's release frames and holds before them."""
    from hmer_data.policies import ExpertPolicy

    obs, actions, recovery = _frames(bc_run, Expert.PLACE)
    closed = obs[OBS_STATE][:, _CLAMP_STATE] > 0.5
    release = ~recovery & closed & (actions[:, _CLAMP_ACTION] < 0)  # the frames that open the clamp
    hold = ~recovery & closed & (actions[:, _CLAMP_ACTION] > 0)
    assert release.sum() >= 3 and hold.sum() > 10 * release.sum()  # rare, as in every place episode
    policy = ExpertPolicy.load(trained / "place" / "best")
    with torch.no_grad():
        mode = policy.act({k: torch.from_numpy(v) for k, v in obs.items()})[:, _CLAMP_ACTION].numpy()
    assert (mode[release] < 0).mean() >= 0.75, mode[release]
    assert (mode[hold] > 0).mean() >= 0.95
