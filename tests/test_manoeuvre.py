"""The experts decide: the manoeuvre is each expert's own discrete action, never a field of its input.

The nav and pick records carry only the previous step's manoeuvre, fed back by whichever controller
acted; the learned experts predict the manoeuvre with a head of their own (a parameterised action:
the manoeuvre, then that manoeuvre's action), and the datasets store it beside ``action``.
"""

from __future__ import annotations

import json

import gymnasium as gym
import numpy as np
import pytest
import torch

import hmer_data.envs  # noqa: F401  (registers the env)
from hmer_data.collect.features import phase_features
from hmer_data.eval.subtasks import subtask_goal
from hmer_data.finetune.ppo import kl_from
from hmer_data.finetune.rollout import SampledSkill
from hmer_data.keys import MANOEUVRE, MANOEUVRES, NO_MANOEUVRE, OBS_PREV_MANOEUVRE, Expert
from hmer_data.planner.runner import skill_obs
from hmer_data.policies.policy import INPUTS, ExpertPolicy, policy_config
from hmer_data.records import ENV_STATE_KEYS, RECORD_KEYS, environment_state
from hmer_data.seeds import TUNING

FIRST = {Expert.NAV: 0, Expert.PICK: 0}  # drive, search: each expert's manoeuvre after a hand-over


@pytest.mark.parametrize("expert", [Expert.NAV, Expert.PICK])
@pytest.mark.parametrize("sample", [False, True])
def test_a_learned_experts_previous_manoeuvre_input_is_its_own_last_output(expert, sample, monkeypatch):
    """During a learned rollout the manoeuvre input at step t is the policy's own output at t-1, and
    the demonstrator's decision rule (``next_mode``) is never called to make it."""
    from hmer_data.planner import nav, pick

    def forbidden(*args, **kwargs):
        raise AssertionError("next_mode was called while a learned expert acted")

    monkeypatch.setattr(nav, "next_mode", forbidden)
    monkeypatch.setattr(pick, "next_mode", forbidden)
    torch.set_num_threads(1)
    torch.manual_seed(0)
    policy = ExpertPolicy(policy_config(expert.value)).eval()
    env = gym.make("hmer/ForkliftWarehouse-v0", camera=expert == Expert.PICK)
    try:
        skill = SampledSkill(expert, policy, env.unwrapped.cfg, sample=sample)
        obs, info = env.reset(seed=TUNING.start + 5, options={"task": expert.value})
        env.unwrapped.request_camera(expert == Expert.PICK)
        skill.reset(subtask_goal(expert.value, info))
        previous, outputs = FIRST[expert], []
        for _ in range(40):
            action = skill.act(skill_obs(obs, info))
            rec = skill.record
            assert rec[OBS_PREV_MANOEUVRE].sum() == 1.0 and int(rec[OBS_PREV_MANOEUVRE].argmax()) == previous
            assert 0 <= skill.manoeuvre < len(MANOEUVRES[expert])
            previous = skill.manoeuvre
            outputs.append(previous)
            # what LeRobot's policies read holds no manoeuvre at all
            assert environment_state(expert, rec).shape == (sum(RECORD_KEYS[expert][k][0] for k in ENV_STATE_KEYS[expert]),)
            obs, _, terminated, truncated, info = env.step(action)
            if terminated or truncated:
                break
    finally:
        env.close()
    assert len(outputs) > 10
    if sample:  # sampled decisions change, and each change reached the next input (checked above)
        assert len(set(outputs)) > 1, outputs
    assert OBS_PREV_MANOEUVRE not in ENV_STATE_KEYS[expert]


def test_a_hand_over_resets_the_previous_manoeuvre():
    from hmer_data.planner.pipeline import make_pipeline

    env = gym.make("hmer/ForkliftWarehouse-v0", camera=True)
    try:
        obs, info = env.reset(seed=TUNING.start + 1, options={"task": "pick"})
        pipe = make_pipeline(Expert.PICK, env.unwrapped.cfg)
        pipe.reset(None)
        pipe.decided(4)
        assert int(pipe.update(skill_obs(obs, info))[OBS_PREV_MANOEUVRE].argmax()) == 4
        pipe.reset(None)
        assert int(pipe.update(skill_obs(obs, info))[OBS_PREV_MANOEUVRE].argmax()) == FIRST[Expert.PICK]
        with pytest.raises(ValueError, match="not one of"):
            pipe.decided(len(MANOEUVRES[Expert.PICK]))
    finally:
        env.close()


def _pick_output(seed: int, repeat: int = 1) -> torch.Tensor:
    """A picker's raw actor output on 3 random feature rows (logits far from uniform), each row ``repeat`` times."""
    torch.manual_seed(seed)
    p = ExpertPolicy(policy_config("pick")).eval()
    with torch.no_grad():
        return (p.actor(torch.randn(3, p.feature_dim)) * 2.0).repeat(repeat, 1)


def test_the_manoeuvre_kl_and_entropy_agree_with_monte_carlo_estimates():
    """KL(ref || d) of the parameterised action and its entropy, against averages over 40,000 samples a row."""
    p = ExpertPolicy(policy_config("pick")).eval()
    ref, other = p.distribution_from_output(_pick_output(0)), p.distribution_from_output(_pick_output(1))
    assert torch.equal(kl_from(ref, ref), torch.zeros(3))
    n = 40_000
    big_ref, big_other = p.distribution_from_output(_pick_output(0, n)), p.distribution_from_output(_pick_output(1, n))
    torch.manual_seed(2)
    with torch.no_grad():
        actions, manoeuvres = big_ref.sample_decision()
        lr, lo = big_ref.log_prob(actions, manoeuvres), big_other.log_prob(actions, manoeuvres)
        kl, h = kl_from(ref, other), ref.entropy()
    rows = torch.arange(3).repeat(n)
    for b in range(3):
        d, own = (lr - lo)[rows == b], lr[rows == b]
        assert abs(float(d.mean()) - float(kl[b])) < 5 * float(d.std()) / np.sqrt(n) + 1e-3
        assert abs(float(-own.mean()) - float(h[b])) < 5 * float(own.std()) / np.sqrt(n) + 1e-3


def test_a_policy_with_a_manoeuvre_head_needs_the_manoeuvres_of_its_actions():
    torch.manual_seed(0)
    p = ExpertPolicy(policy_config("nav")).eval()
    obs = {k: torch.randn(2, *s) for k, s in INPUTS["nav"].items()}
    with torch.no_grad(), pytest.raises(ValueError, match="needs the manoeuvres"):
        p.log_prob(obs, torch.zeros(2, 4))
    with torch.no_grad(), pytest.raises(ValueError, match="missing"):
        p.log_prob(obs, torch.zeros(2, 4), torch.tensor([0, NO_MANOEUVRE]))
    with pytest.raises(ValueError, match="do not combine"):
        policy_config("pick", action_bins=4)


def test_the_nav_and_pick_datasets_store_the_manoeuvre_beside_the_action(bc_run):
    for expert in Expert:
        feats = phase_features(expert.value)
        info = json.loads((bc_run / expert.value / "meta" / "info.json").read_text())["features"]
        if MANOEUVRES[expert]:
            assert feats[MANOEUVRE] == {"dtype": "int64", "shape": (1,), "names": list(MANOEUVRES[expert])}
            assert info[MANOEUVRE]["dtype"] == "int64" and info[MANOEUVRE]["names"] == list(MANOEUVRES[expert])
            assert info[OBS_PREV_MANOEUVRE]["names"] == list(MANOEUVRES[expert])
            card = (bc_run / expert.value / "README.md").read_text()
            assert "`manoeuvre`" in card and "previous_manoeuvre" in card
        else:
            assert MANOEUVRE not in feats and MANOEUVRE not in info and OBS_PREV_MANOEUVRE not in info


@pytest.mark.parametrize("kind", ["nav", "pick"])
def test_frames_with_another_previous_manoeuvre_carry_the_demonstrators_labels(bc_run, kind):
    """The copies differ from their originals in the previous manoeuvre alone, their labels are the
    demonstrator's decision on the copy, and no validation frame is copied."""
    from hmer_data.planner.demonstrator import demonstrator_decision
    from hmer_data.train.augment import with_other_previous
    from hmer_data.train.data import load_bc_data

    data = load_bc_data(bc_run, kind)
    train_idx, val_idx = data.split(0.25, seed=0)
    grown, grown_idx = with_other_previous(data, train_idx, 0.5, seed=0)
    n, added = len(data), len(grown) - len(data)
    assert added == round(0.5 * len(train_idx)) == grown.added["other_previous_manoeuvre"]
    assert np.array_equal(grown_idx[: len(train_idx)], train_idx) and np.array_equal(grown_idx[len(train_idx) :], n + np.arange(added))
    assert not set(grown_idx) & set(val_idx)
    prev = grown.inputs[OBS_PREV_MANOEUVRE]
    changed = 0
    for j in range(n, len(grown)):
        i = int(grown.copy_of[j])
        assert i in set(train_idx.tolist()) and all(np.array_equal(v[j], v[i]) for k, v in grown.inputs.items() if k != OBS_PREV_MANOEUVRE)
        assert prev[j].sum() == 1.0 and not np.array_equal(prev[j], prev[i])  # another previous manoeuvre...
        record = {k: v[j] for k, v in grown.inputs.items()}
        action, manoeuvre = demonstrator_decision(kind, record)  # ...and the demonstrator's decision there
        assert np.array_equal(grown.actions[j], action) and grown.manoeuvres[j] == manoeuvre
        changed += int(manoeuvre != data.manoeuvres[i])
        if j > n + 40:
            break
    assert grown.added["manoeuvre_label_changed"] >= changed and (grown.copy_of[:n] == -1).all()
    same, _ = with_other_previous(data, train_idx, 0.0, seed=0)
    assert same is data

def _assert_copies_differ_in_alone(grown, n: int, count: int, key: str, unchanged: slice) -> None:
    """The first ``count`` copies (from frame ``n``) equal their originals but in ``key`` (bar its
    ``unchanged`` part), and carry the demonstrator's action and manoeuvre on the copy."""
    from hmer_data.planner.demonstrator import demonstrator_decision

    for j in range(n, min(len(grown), n + count)):
        i = int(grown.copy_of[j])
        for k, v in grown.inputs.items():
            same = v[j] == v[i]
            assert (same[unchanged] if k == key else same).all(), k
        action, manoeuvre = demonstrator_decision("nav", {k: v[j] for k, v in grown.inputs.items()})
        assert np.array_equal(grown.actions[j], action) and grown.manoeuvres[j] == manoeuvre


def test_speed_copies_differ_in_the_speed_alone_and_carry_the_demonstrators_labels(bc_run):
    from hmer_data.keys import OBS_STATE
    from hmer_data.train.augment import with_other_speed
    from hmer_data.train.data import load_bc_data

    data = load_bc_data(bc_run, "nav")
    train_idx, val_idx = data.split(0.25, seed=0)
    grown, grown_idx = with_other_speed(data, train_idx, 0.5, seed=0)
    n, added = len(data), len(grown) - len(data)
    assert added == round(0.5 * len(train_idx)) == grown.added["other_speed"] and not set(grown_idx) & set(val_idx)
    v_max = data.inputs[OBS_STATE][train_idx, 0].max()
    speeds = grown.inputs[OBS_STATE][n:, 0]
    assert speeds.min() >= 0.0 and speeds.max() <= v_max and len(np.unique(speeds)) > added // 2  # drawn, not copied
    _assert_copies_differ_in_alone(grown, n, 40, OBS_STATE, unchanged=slice(1, None))  # the speed, and nothing else
    assert with_other_speed(data, train_idx, 0.0, seed=0)[0] is data
    picker = load_bc_data(bc_run, "pick")
    assert with_other_speed(picker, np.arange(len(picker)), 0.5, seed=0)[0] is picker  # a nav record's augmentation only


def test_the_copies_hold_their_scans_once_and_batches_carry_their_originals_scans(bc_run):
    """The scans no decision rule reads are the recorded arrays themselves, indexed by each frame's
    original: three rounds of copies add no scan, and a batch of copies carries their originals' scans."""
    from hmer_data.keys import OBS_LIDAR, OBS_LIDAR_DYNAMIC, OBS_STATE
    from hmer_data.train.augment import with_other_gap, with_other_previous, with_other_speed
    from hmer_data.train.data import batches, load_bc_data

    data = load_bc_data(bc_run, "nav")
    train_idx, _ = data.split(0.25, seed=0)
    grown, grown_idx = with_other_previous(data, train_idx, 0.5, seed=0)
    grown, grown_idx = with_other_speed(grown, grown_idx, 0.5, seed=0)
    grown, grown_idx = with_other_gap(grown, grown_idx, 0.5, seed=0)
    n = len(data)
    origin = np.arange(len(grown))
    for j in range(n, len(grown)):  # a copy of a copy goes back to the recorded frame
        origin[j] = origin[grown.copy_of[j]]
    for k in (OBS_LIDAR, OBS_LIDAR_DYNAMIC):
        view = grown.inputs[k]
        assert view.base is data.inputs[k] and len(view) == len(grown) and view.shape == (len(grown), *data.inputs[k].shape[1:])
        assert np.array_equal(view.rows, origin)
    copies = np.arange(n, len(grown))
    batch = next(batches(grown, copies, 64, None))
    assert np.array_equal(batch[OBS_LIDAR].numpy(), data.inputs[OBS_LIDAR][origin[copies[:64]]])
    assert np.array_equal(batch[OBS_STATE].numpy(), grown.inputs[OBS_STATE][copies[:64]])


@pytest.mark.parametrize("kind", ["nav", "pick", "place"])
def test_copies_and_change_weight_default_to_the_kinds_and_explicit_values_are_kept(bc_run, kind, tmp_path):
    """The resolved values are what the saved config records; ``--other-previous-share 0 --change-weight 1`` stay so."""
    from hmer_data.train.augment import OTHER_PREVIOUS_SHARE
    from hmer_data.train.bc import CHANGE_WEIGHT, BCConfig

    default = BCConfig(dataset=bc_run, expert=kind, out=tmp_path / "a")
    assert default.other_previous_share == OTHER_PREVIOUS_SHARE.get(kind, 0.0)
    assert default.change_weight == CHANGE_WEIGHT.get(kind, 1.0)
    plain = BCConfig(dataset=bc_run, expert=kind, out=tmp_path / "b", other_previous_share=0.0, change_weight=1.0)
    assert (plain.other_previous_share, plain.change_weight) == (0.0, 1.0)


def test_the_change_weight_scales_the_manoeuvre_loss_on_change_frames_only():
    """Keyframe weighting: on frames whose manoeuvre is the previous one the loss does not depend on
    --change-weight; where every frame changes, the loss grows linearly with it (the manoeuvre's
    cross-entropy, and nothing else, is scaled)."""
    from hmer_data.keys import ACTION
    from hmer_data.train.bc import bc_loss

    torch.manual_seed(0)
    policy = ExpertPolicy(policy_config("nav"))
    n, m = 16, len(MANOEUVRES[Expert.NAV])
    batch = {k: torch.randn(n, *s) for k, s in INPUTS["nav"].items()}
    batch[ACTION] = torch.rand(n, 4) * 2 - 1
    k = torch.randint(0, m, (n,))
    batch[MANOEUVRE] = k
    weights = [torch.ones(len(v)) for _, v in policy.discrete]
    with torch.no_grad():
        batch[OBS_PREV_MANOEUVRE] = torch.nn.functional.one_hot(k, m).float()  # no frame changes
        same = [float(bc_loss(policy, batch, weights, change_weight=c)[0]) for c in (1.0, 5.0)]
        assert same[0] == same[1]
        batch[OBS_PREV_MANOEUVRE] = torch.nn.functional.one_hot((k + 1) % m, m).float()  # every frame changes
        loss = [float(bc_loss(policy, batch, weights, change_weight=c)[0]) for c in (1.0, 2.0, 3.0)]
    assert loss[1] > loss[0]
    assert loss[2] - loss[0] == pytest.approx(2 * (loss[1] - loss[0]), rel=1e-4)


def test_gap_copies_differ_in_the_obstacle_gaps_alone_and_carry_the_demonstrators_labels(bc_run):
    from hmer_data.keys import OBS_OBSTACLES, OBSTACLE_NAMES
    from hmer_data.planner.nav import NAV
    from hmer_data.train.augment import GAP_RANGE_M, with_other_gap
    from hmer_data.train.data import load_bc_data

    data = load_bc_data(bc_run, "nav")
    train_idx, val_idx = data.split(0.25, seed=0)
    grown, grown_idx = with_other_gap(data, train_idx, 0.5, seed=0)
    n, added = len(data), len(grown) - len(data)
    assert added == round(0.5 * len(train_idx)) == grown.added["other_gap"] and not set(grown_idx) & set(val_idx)
    ahead, sweep = OBSTACLE_NAMES.index("ahead_m"), OBSTACLE_NAMES.index("sweep_m")
    gaps = grown.inputs[OBS_OBSTACLES][n:]
    assert gaps[:, ahead].min() >= 0.0 and gaps[:, ahead].max() <= GAP_RANGE_M and len(np.unique(gaps[:, ahead])) > added // 2
    original = data.inputs[OBS_OBSTACLES][grown.copy_of[n:]]
    # the sweep gap: never wider than the original's, nor than an obstacle straight ahead at the new gap
    assert (gaps[:, sweep] <= original[:, sweep]).all() and (gaps[:, sweep] <= gaps[:, ahead] + NAV.front_extent + 1e-5).all()
    _assert_copies_differ_in_alone(grown, n, 60, OBS_OBSTACLES, unchanged=slice(0, 0))  # the gaps, and nothing else
    assert grown.added["other_gap_label_changed"] > 0  # the near gaps make waits of drives
    assert with_other_gap(data, train_idx, 0.0, seed=0)[0] is data
    picker = load_bc_data(bc_run, "pick")
    assert with_other_gap(picker, np.arange(len(picker)), 0.5, seed=0)[0] is picker
