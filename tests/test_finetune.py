"""hmer-finetune: GAE, the PPO update, and short runs on the session's BC experts (``trained``)."""

from __future__ import annotations

import csv
import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from hmer_data.finetune.gae import gae
from hmer_data.finetune.ppo import PPOConfig, make_optimizer, ppo_losses, ppo_update
from hmer_data.policies.policy import INPUTS, ExpertPolicy, policy_config


def test_gae_cuts_at_a_hand_over_and_bootstraps_a_truncation_by_hand():
    # Five steps of one expert: a segment of two ending at a hand-over (bootstrapped from 7.0),
    # then three ending at a truncation (bootstrapped from 9.0). gamma 0.9, lambda 0.8.
    r = np.array([1.0, 2.0, 3.0, 4.0, 5.0])
    v = np.array([0.5, 0.4, 0.3, 0.2, 0.1])
    nv = np.array([0.4, 7.0, 0.2, 0.1, 9.0])
    end = np.array([False, True, False, False, True])
    adv, ret = gae(r, v, nv, np.zeros(5, bool), end, gamma=0.9, lam=0.8)
    # deltas: 0.86, 7.9, 2.88, 3.89, 13.0; A_t = delta_t + 0.72 A_{t+1} inside a segment
    expected = np.array([0.86 + 0.72 * 7.9, 7.9, 2.88 + 0.72 * (3.89 + 0.72 * 13.0), 3.89 + 0.72 * 13.0, 13.0])
    np.testing.assert_allclose(adv, expected, rtol=1e-6)
    np.testing.assert_allclose(ret, expected + v, rtol=1e-6)
    # The same stream terminated at the end: no bootstrap there, the rest unchanged.
    term = np.array([False, False, False, False, True])
    adv_t, _ = gae(r, v, nv, term, end, gamma=0.9, lam=0.8)
    np.testing.assert_allclose(adv_t[4], 5.0 - 0.1, rtol=1e-6)
    np.testing.assert_allclose(adv_t[2], 2.88 + 0.72 * (3.89 + 0.72 * 4.9), rtol=1e-6)
    np.testing.assert_allclose(adv_t[:2], expected[:2], rtol=1e-6)


def test_gae_refuses_a_stream_whose_last_segment_is_open():
    with pytest.raises(ValueError, match="must end its segment"):
        gae(np.ones(2), np.ones(2), np.ones(2), np.zeros(2, bool), np.zeros(2, bool), 0.99, 0.95)


def _batch(policy: ExpertPolicy, n: int = 64, seed: int = 0) -> dict:
    g = torch.Generator().manual_seed(seed)
    obs = {k: torch.randn((n, *s), generator=g) for k, s in INPUTS[policy.kind].items()}
    with torch.no_grad():
        dist, _ = policy.distribution(obs)
        actions, manoeuvres = dist.sample_decision()
        logp = dist.log_prob(actions, manoeuvres)
    return {
        "obs": obs,
        "actions": actions,
        "manoeuvres": manoeuvres,
        "log_probs": logp,
        "advantages": torch.randn(n, generator=g),
        "returns": torch.randn(n, generator=g),
    }


def _place_policy() -> ExpertPolicy:
    torch.manual_seed(0)
    return ExpertPolicy(policy_config("place")).eval()


def _exact_cfg(**kw) -> PPOConfig:
    """PPO settings for a unit test of one update: the actor at ``lr``, no warm-up, no ramp, no KL stop."""
    base = {"lr": 1e-3, "actor_lr": None, "critic_warmup_updates": 0, "actor_ramp_updates": 0, "target_kl": None}
    return PPOConfig(**{**base, **kw})


def _total(policy, batch, cfg):
    losses = ppo_losses(policy, batch, cfg)
    return float((losses["policy"] + cfg.value_coef * losses["value"] - cfg.entropy_coef * losses["entropy"]).detach())


def test_a_ppo_update_on_a_fixed_batch_lowers_the_clipped_loss():
    policy = _place_policy()
    batch = _batch(policy)
    cfg = _exact_cfg(epochs=1, minibatch_size=64)
    before = _total(policy, batch, cfg)
    ppo_update(policy, make_optimizer(policy, cfg), batch, cfg, update=0, generator=torch.Generator().manual_seed(0))
    assert _total(policy, batch, cfg) < before


def test_with_lr_zero_the_policy_is_unchanged():
    policy = _place_policy()
    batch = _batch(policy)
    cfg = PPOConfig(lr=0.0, actor_lr=None, epochs=2, minibatch_size=16, critic_warmup_updates=0, actor_ramp_updates=0)
    before = {k: v.clone() for k, v in policy.state_dict().items()}
    ppo_update(policy, make_optimizer(policy, cfg), batch, cfg, update=0, generator=torch.Generator().manual_seed(0))
    for k, v in policy.state_dict().items():
        assert torch.equal(v, before[k]), k


def test_during_critic_warm_up_only_the_critic_learns():
    policy = _place_policy()
    batch = _batch(policy)
    cfg = PPOConfig(lr=1e-3, epochs=1, minibatch_size=64, critic_warmup_updates=2)
    before = {k: v.clone() for k, v in policy.state_dict().items()}
    ppo_update(policy, make_optimizer(policy, cfg), batch, cfg, update=1, generator=torch.Generator().manual_seed(0))
    after = policy.state_dict()
    changed = {k for k in after if not torch.equal(after[k], before[k])}
    assert changed and all(k.startswith("critic.") for k in changed), changed


def test_the_actor_learns_at_its_own_rate_and_the_critic_at_lr():
    batch = _batch(_place_policy())

    def moved(actor_lr):
        policy = _place_policy()
        cfg = _exact_cfg(actor_lr=actor_lr, epochs=1, minibatch_size=64)
        before = {k: v.clone() for k, v in policy.state_dict().items()}
        stats = ppo_update(policy, make_optimizer(policy, cfg), batch, cfg, update=0, generator=torch.Generator().manual_seed(0))
        after = policy.state_dict()
        delta = {k: float((after[k] - before[k]).abs().max()) for k in after if after[k].is_floating_point()}
        actor = max(v for k, v in delta.items() if k.startswith("actor."))
        critic = max(v for k, v in delta.items() if k.startswith("critic."))
        return actor, critic, stats["actor_lr"]

    frozen, critic0, lr0 = moved(0.0)
    small, critic1, lr1 = moved(1e-5)
    same, critic2, lr2 = moved(None)
    assert frozen == 0.0 and 0.0 < small < same, (frozen, small, same)
    assert critic0 == critic1 == critic2 > 0.0  # the critic's step does not depend on the actor's rate
    assert (lr0, lr1, lr2) == (0.0, 1e-5, 1e-3)


def test_the_joint_log_prob_of_a_hybrid_action_is_the_sum_of_its_parts():
    policy = _place_policy()  # v, omega Gaussian; h_dot lower/hold/raise and clamp open/closed categorical
    batch = _batch(policy, n=32)
    logp = policy.evaluate(batch["obs"], batch["actions"]).log_prob
    dist, _ = policy.distribution(batch["obs"])
    g, parts, manoeuvre = dist.log_prob_parts(batch["actions"])
    assert len(parts) == 2 and manoeuvre is None
    torch.testing.assert_close(logp, g + parts[0] + parts[1])
    ent = dist.entropy()
    torch.testing.assert_close(ent, dist.cont.entropy() + dist.cats[0].entropy() + dist.cats[1].entropy())


@pytest.mark.parametrize("kind", ["place", "pick"])
def test_a_decision_samples_the_distribution_and_reports_its_log_prob(kind):
    # The rollout's fast path (sample_one) against the distribution objects PPO's loss uses; for the
    # picker (a manoeuvre head) the manoeuvre too, and each action under the manoeuvre drawn.
    torch.manual_seed(0)
    policy = ExpertPolicy(policy_config(kind)).eval()
    torch.manual_seed(1)
    with torch.no_grad():
        out = policy.actor(torch.randn(1, policy.feature_dim)) * 3  # logits far from uniform
        dist = policy.distribution_from_output(out)
    actions, manoeuvres, errors = [], [], []
    for _ in range(3000):
        a, k, logp = policy.sample_one(out)
        actions.append(a)
        manoeuvres.append(k)
        errors.append(logp - float(dist.log_prob(torch.from_numpy(a)[None], torch.tensor([k]))[0].detach()))
    assert max(abs(e) for e in errors) < 1e-4
    mode, k_mode, _ = policy.sample_one(out, sample=False)
    want_mode, want_k = dist.mode_decision()
    np.testing.assert_allclose(mode, want_mode[0].numpy(), atol=1e-6)
    assert k_mode == int(want_k[0])
    acts, ks = np.stack(actions), np.array(manoeuvres)
    if policy.manoeuvres:  # each manoeuvre as often as its probability; the checks below under the commonest
        freq = np.bincount(ks, minlength=len(policy.manoeuvres)) / len(ks)
        np.testing.assert_allclose(freq, dist.manoeuvre.probs[0].numpy(), atol=0.03)
        common = int(np.bincount(ks).argmax())
        acts = acts[ks == common]
        cont_mode = dist.cont_mode(torch.tensor([common]))[0].numpy()
        probs = [torch.softmax(lg, -1)[0].numpy() for lg in dist.discrete_logits(torch.tensor([common]))]
    else:
        assert (ks == -1).all()
        cont_mode = dist.cont_mode()[0].numpy()
        probs = [cat.probs[0].detach().numpy() for cat in dist.cats]
    n = len(acts)
    cont = policy.cont_index.numpy()
    np.testing.assert_allclose(acts[:, cont].mean(0), cont_mode, atol=4 * float(policy.log_std.exp().max().detach()) / np.sqrt(n))
    np.testing.assert_allclose(acts[:, cont].std(0), policy.log_std.exp().detach().numpy(), rtol=0.15)
    for (col, vals), p in zip(policy._disc, probs, strict=True):  # each class as often as its probability
        freq = np.array([(acts[:, col] == float(v)).mean() for v in vals])
        np.testing.assert_allclose(freq, p, atol=4 / np.sqrt(n) + 0.01)


@pytest.mark.parametrize("kind", ["place", "pick"])
def test_a_decision_without_continuous_noise_is_the_mean_and_the_discrete_choices_log_prob(kind):
    # PPOConfig.learn "decisions": the rollout acts on the continuous mean, samples the discrete
    # choices, and reports their log-prob alone, which is what evaluate(decisions_only) gives back.
    torch.manual_seed(0)
    policy = ExpertPolicy(policy_config(kind)).eval()
    with torch.no_grad():
        out = policy.actor(torch.randn(1, policy.feature_dim)) * 3
        dist = policy.distribution_from_output(out)
    cont = policy.cont_index.numpy()
    seen = set()
    for _ in range(400):
        a, k, logp = policy.sample_one(out, continuous=False)
        at = torch.tensor([k])
        np.testing.assert_allclose(a[cont], dist.cont_mode(at if policy.manoeuvres else None)[0].numpy(), atol=1e-6)
        act = torch.from_numpy(a)[None]
        want = dist.decision_log_prob(act, at if policy.manoeuvres else None)
        g, _, _ = dist.log_prob_parts(act, at if policy.manoeuvres else None)
        assert abs(logp - float(want[0])) < 1e-4
        torch.testing.assert_close(want + g, dist.log_prob(act, at if policy.manoeuvres else None))  # the parts add up
        seen.add((k, *a[[c for c, _ in policy._disc]].tolist()))
    assert len(seen) > 1  # the discrete choices are still sampled
    # The entropy of the choices alone: the joint one less the continuous part's, under each manoeuvre.
    if policy.manoeuvres:
        heads_cont = dist.heads.cont.entropy()  # [1, M]
        torch.testing.assert_close(dist.decision_entropy(), dist.entropy() - (dist.manoeuvre.probs * heads_cont).sum(-1))
    else:
        torch.testing.assert_close(dist.decision_entropy(), dist.entropy() - dist.cont.entropy())


def test_ppo_on_the_decisions_leaves_the_continuous_std_and_mean_out_of_its_loss():
    # Without the anchor, the surrogate and entropy of "decisions" give the log-std no gradient
    # (they do at "all"), and the continuous head's output rows none either.
    torch.manual_seed(0)
    policy = ExpertPolicy(policy_config("pick")).eval()
    batch = _batch(policy, n=32)
    with torch.no_grad():
        batch["log_probs"] = policy.evaluate(batch["obs"], batch["actions"], batch["manoeuvres"], decisions_only=True).log_prob
    m, d = len(policy.manoeuvres), policy.head_dim
    cont_rows = [m + j * d + c for j in range(m) for c in range(policy.n_continuous_out)]
    last = policy.actor[-1]
    grads = {}
    for learn in ("all", "decisions"):
        cfg = _exact_cfg(bc_kl_coef=0.0, learn=learn)
        policy.zero_grad(set_to_none=False)
        losses = ppo_losses(policy, batch, cfg)
        (losses["policy"] - cfg.entropy_coef * losses["entropy"]).backward()
        grads[learn] = (float(policy.log_std_param.grad.abs().sum()), float(last.weight.grad[cont_rows].abs().sum()))
        assert float(last.weight.grad.abs().sum()) > 0  # the discrete choices do learn
    assert min(grads["all"]) > 0 and grads["decisions"] == (0.0, 0.0), grads


@pytest.mark.parametrize("learn", ["decisions", "decision-heads"])
def test_ppo_on_the_decisions_is_refused_from_scratch(tmp_path, learn):
    from hmer_data.finetune.run import FinetuneConfig, FinetuneError

    with pytest.raises(FinetuneError, match="needs a BC start"):
        FinetuneConfig(out=tmp_path / "o", from_scratch=True, stats_from=tmp_path, ppo=PPOConfig(learn=learn))


@pytest.mark.parametrize("kind", ["nav", "place"])
def test_ppo_on_the_decision_heads_moves_the_choices_and_nothing_else(kind):
    # With the anchor on, as a warm start runs: "decisions" moves the continuous means through the
    # shared layers; "decision-heads" leaves every parameter but the discrete logits' rows as it was,
    # so the continuous outputs are BC's exactly on any record, while the choices' logits move.
    import copy

    torch.manual_seed(0)
    start = ExpertPolicy(policy_config(kind)).eval()
    batch = _batch(start, n=48)
    with torch.no_grad():
        batch["log_probs"] = start.evaluate(batch["obs"], batch["actions"], batch["manoeuvres"], decisions_only=True).log_prob
    probe = {k: torch.randn((16, *s), generator=torch.Generator().manual_seed(1)) for k, s in INPUTS[kind].items()}
    rows = start.decision_rows()
    assert 0 < int(rows.sum()) < len(rows)
    with torch.no_grad():
        before = start.actor_output(start.features(probe))
    moved = {}
    for learn in ("decisions", "decision-heads"):
        policy = copy.deepcopy(start)
        cfg = _exact_cfg(learn=learn, bc_kl_coef=1.0, epochs=2, minibatch_size=24)
        ppo_update(policy, make_optimizer(policy, cfg), batch, cfg, update=0, generator=torch.Generator().manual_seed(0), reference=start)
        with torch.no_grad():
            after = policy.actor_output(policy.features(probe))
        moved[learn] = (float((after - before)[:, ~rows].abs().max()), float((after - before)[:, rows].abs().max()))
        if learn == "decision-heads":
            changed = [n for (n, a), b in zip(policy.named_parameters(), start.parameters(), strict=True) if not torch.equal(a, b)]
            layer = [n for n, p in policy.named_parameters() if p is policy.actor_output_layer().weight][0]
            assert set(changed) - {"critic." + n for n, _ in policy.critic.named_parameters()} == {layer, layer[: -len("weight")] + "bias"}
    assert moved["decisions"][0] > 0 and moved["decision-heads"][0] == 0.0, moved
    assert moved["decision-heads"][1] > 0, moved


def test_a_frozen_encoder_update_equals_the_update_on_the_observations_and_leaves_the_encoder():
    import copy

    torch.manual_seed(0)
    start = ExpertPolicy(policy_config("pick")).eval()  # image CNN and vector MLP in its encoder
    batch = _batch(start, n=32)
    with torch.no_grad():
        feats = start.features(batch["obs"])
    on_features = {**{k: v for k, v in batch.items() if k != "obs"}, "features": feats}
    cfg = _exact_cfg(epochs=2, minibatch_size=16, train_encoder=False)
    for k, v in ppo_losses(start, batch, cfg).items():
        torch.testing.assert_close(v, ppo_losses(start, on_features, cfg)[k])
    a, b = copy.deepcopy(start), copy.deepcopy(start)
    ppo_update(a, make_optimizer(a, cfg), batch, cfg, update=0, generator=torch.Generator().manual_seed(0))
    ppo_update(b, make_optimizer(b, cfg), on_features, cfg, update=0, generator=torch.Generator().manual_seed(0))
    enc = {id(p) for p in start.encoder_parameters()}
    names = {n for n, p in start.named_parameters() if id(p) in enc}
    assert names and any(n.startswith("camera.") for n in names)
    for n, p in b.named_parameters():
        p0 = dict(start.named_parameters())[n]
        if n in names:
            assert torch.equal(p, p0), n  # the encoder never moves
            assert torch.equal(dict(a.named_parameters())[n], p0), n  # not even when the batch has the observations
        else:  # the same steps up to float rounding, which Adam's normalised steps (lr 1e-3 each) amplify
            torch.testing.assert_close(p, dict(a.named_parameters())[n], atol=2e-4, rtol=0)
    assert not torch.equal(b.actor[0].weight, start.actor[0].weight)


def _rows(path: Path) -> list[dict]:
    with path.open() as f:
        return list(csv.DictReader(f))


def _args(trained, out, **kw) -> list[str]:
    opts = {
        "checkpoints": trained,
        "out": out,
        "experts": "place",
        "tasks": "place",
        "steps": 768,
        "rollout-steps": 256,
        "eval-every": 256,
        "eval-episodes": 4,
        "eval-workers": 1,
        "ppo.critic-warmup-updates": 1,
        "ppo.actor-ramp-updates": 1,
        **kw,
    }
    return [x for k, v in opts.items() for x in (f"--{k}", str(v))] + ["--no-progress"]


def test_a_short_warm_started_run_on_place_does_not_fall_below_its_bc_success(trained, tmp_path):
    from hmer_data.finetune.cli import main
    from hmer_data.policies.learned import load_policy

    out = tmp_path / "ft"
    # The default actor ramp (10 updates): its first steps are what a warm start must survive.
    assert main(_args(trained, out, **{"steps": 1024, "ppo.actor-ramp-updates": 10})) == 0
    evals = _rows(out / "evals.csv")
    assert [int(r["step"]) for r in evals] == [0, 256, 512, 768, 1024]
    # The BC placer succeeds on these tuning episodes, and no evaluation of the run falls below it.
    start = float(evals[0]["place"])
    assert start > 0 and all(float(r["place"]) >= start for r in evals), evals
    # The reported placement error is the mean over the evaluation's set-downs in the slot [cm],
    # and every success set the load down within the slot's tolerance.
    from hmer_data.envs.forklift_env import EnvConfig
    from hmer_data.eval.subtasks import run as evaluate_subtasks
    from hmer_data.seeds import tuning_seeds

    episodes = evaluate_subtasks("bc", tuning_seeds(4), str(out / "step-00001024"), 1, ("place",), show_progress=False)
    releases = [rel[0] for r in episodes for rel in r["releases"]]
    assert float(evals[-1]["place_placement_cm"]) == pytest.approx(np.mean(releases), rel=1e-9), (evals[-1], releases)
    assert float(evals[-1]["place"]) == np.mean([r["success"] for r in episodes])
    assert all(min(rel[0] for rel in r["releases"]) <= 100 * EnvConfig().tolerances.slot_pos_m for r in episodes if r["success"]), episodes
    # The run kept that evaluation episode by episode beside its checkpoint: the same episodes, and
    # hmer-eval pair reads them (step 0 against the last step, on the same tuning scenarios).
    from hmer_data.eval.pair import pair, successes

    kept = json.loads((out / "step-00001024" / "tuning-subtasks" / "subtasks.json").read_text())["results"]["bc"]
    assert [(r["seed"], r["success"], r["releases"]) for r in kept] == [
        (r["seed"], r["success"], [list(x) for x in r["releases"]]) for r in episodes
    ]
    p = pair(successes(out / "step-00000000" / "tuning-subtasks"), successes(out / "step-00001024" / "tuning-subtasks"))
    assert p["scenarios"] == 4 and p["a_successes"] == round(4 * start) and p["b_successes"] == round(4 * float(evals[-1]["place"]))
    # Not vacuous: after the warm-up the actor did change.
    a, b = load_policy(out / "step-00000000", "place"), load_policy(out / "step-00001024", "place")
    assert not torch.equal(a.actor[0].weight, b.actor[0].weight)
    ups = _rows(out / "updates.csv")
    assert float(ups[0]["place_actor_lr"]) == 0.0 and float(ups[-1]["place_actor_lr"]) > 0.0
    # Every transition is a policy's step: at most the rollout's steps (a finished skill's stop is not one).
    assert all(0 < int(float(r["place_transitions"])) <= 256 for r in ups)


def test_a_short_run_from_scratch_on_place_improves_on_its_first_evaluation(trained, tmp_path):
    from hmer_data.finetune.cli import main

    out = tmp_path / "hrl"
    kw = {"steps": 8192, "rollout-steps": 512, "eval-every": 8192, "eval-episodes": 8, "eval-workers": 2}
    assert main([*_args(trained, out, **kw), "--from-scratch"]) == 0
    first, last = _rows(out / "evals.csv")[0], _rows(out / "evals.csv")[-1]
    # Success needs far more steps than a test has (docs/results.md, HRL); the placer's own return
    # (its reward summed over each tuning episode, by the mode) must rise.
    assert int(last["step"]) == 8192
    assert float(last["place_return"]) > float(first["place_return"]), (first, last)
    cfg = json.loads((out / "config.json").read_text())["config"]["ppo"]
    assert cfg["bc_kl_coef"] == 0.0 and cfg["critic_warmup_updates"] == 0 and cfg["train_encoder"]


def test_resume_after_kill_equals_an_uninterrupted_run(trained, tmp_path):
    from hmer_data.finetune.cli import main
    from hmer_data.policies.learned import load_policy

    whole, parts = tmp_path / "whole", tmp_path / "parts"
    kw = {"steps": 768, "eval-every": 512, "eval-episodes": 1}
    assert main(_args(trained, whole, **kw)) == 0
    env = {**os.environ, "MUJOCO_GL": "egl"}
    proc = subprocess.Popen([sys.executable, "-m", "hmer_data.finetune.cli", *_args(trained, parts, **kw)], env=env, start_new_session=True)
    while proc.poll() is None and not ((parts / "evals.csv").exists() and len(_rows(parts / "evals.csv")) >= 2):
        time.sleep(0.05)  # killed after its first evaluation, or resumed once it finished (a hang is conftest.HANG_S's)
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    assert main([*_args(trained, parts, **kw), "--resume"]) == 0
    for s in ("step-00000512", "step-00000768"):
        a, b = load_policy(whole / s, "place"), load_policy(parts / s, "place")
        for k, v in a.state_dict().items():
            assert torch.equal(v, b.state_dict()[k]), (s, k)
    assert _rows(whole / "evals.csv") == _rows(parts / "evals.csv")
    drop = ("rollout_s", "update_s")  # wall-clock
    strip = lambda rows: [{k: v for k, v in r.items() if k not in drop} for r in rows]  # noqa: E731
    assert strip(_rows(whole / "updates.csv")) == strip(_rows(parts / "updates.csv"))
    chosen = json.loads((parts / "selected.json").read_text())
    assert chosen == json.loads((whole / "selected.json").read_text()) and (parts / chosen["dir"]).is_dir()


def test_experts_that_never_act_in_the_tasks_are_refused(trained, tmp_path, capsys):
    from hmer_data.finetune.cli import main

    with pytest.raises(SystemExit) as e:  # tyro reports a config's own check as a usage error
        main(["--checkpoints", str(trained), "--out", str(tmp_path / "x"), "--experts", "nav", "--tasks", "place"])
    assert e.value.code == 2
    assert "never act" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


def test_a_full_task_evaluation_keeps_its_episodes_beside_the_checkpoint(trained, tmp_path):
    # What evals.csv reports of the full task is what its episodes_hbc.jsonl holds, and hmer-eval
    # pair reads that file.
    import shutil

    from hmer_data.eval.pair import pair, successes
    from hmer_data.finetune.run import TUNING_FULL, FinetuneConfig, evaluate
    from hmer_data.seeds import tuning_seeds

    cfg = FinetuneConfig(out=tmp_path / "o", checkpoints=trained, tasks=("full",), eval_episodes=2, eval_workers=1)
    step = tmp_path / "step-00000000"  # the session's checkpoints are shared: evaluate a copy
    shutil.copytree(trained, step, ignore=shutil.ignore_patterns("flat"))
    out = evaluate(step, cfg)
    lines = [json.loads(x) for x in (step / TUNING_FULL / "episodes_hbc.jsonl").read_text().splitlines()]
    assert [r["seed"] for r in lines] == list(tuning_seeds(2))
    assert out["full"] == np.mean([r["success"] for r in lines]) and out["full_collision"] == np.mean([r["collision"] for r in lines])
    p = pair(successes(step / TUNING_FULL), successes(step / TUNING_FULL))
    assert p["scenarios"] == 2 and p["only_a"] == p["only_b"] == 0


def test_the_finetuned_methods_run_the_experts_under_the_planner_or_in_sequence(trained):
    from hmer_data.envs.forklift_env import EnvConfig
    from hmer_data.eval.methods import make_planner
    from hmer_data.policies.learned import LearnedSkill

    for method, mode in (("hmer", "fsm"), ("hrl", "fsm"), ("seq-hybrid", "sequential"), ("hbc", "fsm")):
        planner = make_planner(method, EnvConfig(), trained)
        assert planner.cfg.mode == mode, method
        assert all(isinstance(s, LearnedSkill) for s in planner.skills.values())


def test_eval_takes_per_method_checkpoints_and_refuses_unknown_ones(trained, tmp_path):
    from hmer_data.eval.cli import EvalConfig

    cfg = EvalConfig(method=["hbc", "hmer"], checkpoints_of={"hbc": trained, "hmer": trained}, out=tmp_path / "e")
    assert cfg.checkpoints_for("hmer") == trained and cfg.checkpoints_for("rule-based") is None
    with pytest.raises(ValueError, match="not in --method"):
        EvalConfig(method=["hbc"], checkpoints=trained, checkpoints_of={"hmer": trained})
    with pytest.raises(ValueError, match="needs --checkpoints"):
        EvalConfig(method=["hmer"])
    with pytest.raises(ValueError, match="no saved"):
        EvalConfig(method=["hmer"], checkpoints_of={"hmer": tmp_path}).check_checkpoints()


def test_the_kl_anchor_keeps_an_update_closer_to_the_starting_policy():
    import copy

    from hmer_data.policies.distributions import kl_from

    start = _place_policy()
    batch = _batch(start)
    kls = {}
    for coef in (0.0, 50.0):
        policy = copy.deepcopy(start)
        cfg = _exact_cfg(epochs=3, minibatch_size=32, bc_kl_coef=coef)
        ppo_update(policy, make_optimizer(policy, cfg), batch, cfg, update=0, generator=torch.Generator().manual_seed(0), reference=start)
        with torch.no_grad():
            kls[coef] = float(kl_from(start.distribution(batch["obs"])[0], policy.distribution(batch["obs"])[0]).mean())
    assert 0.0 < kls[50.0] < kls[0.0], kls


def test_compare_draws_runs_on_one_figure_and_finds_each_first_peak(tmp_path):
    from hmer_data.finetune.compare import CompareConfig, compare

    rows = {"a": [(0, 0.5), (2048, 0.9), (4096, 0.9), (6144, 0.7)], "b": [(0, 0.0), (2048, 0.0), (4096, 0.1), (6144, 0.0)]}
    for name, pts in rows.items():
        (tmp_path / name).mkdir()
        lines = ["step,update,full,full_collision"] + [f"{s},{i},{v},0.1" for i, (s, v) in enumerate(pts)]
        (tmp_path / name / "evals.csv").write_text("\n".join(lines) + "\n")
    out = tmp_path / "fig" / "curves.png"
    result = compare(CompareConfig(runs=(tmp_path / "a", tmp_path / "b"), labels=("HMER", "HRL"), out=out))
    assert result == {"HMER": {"full": (2048, 0.9)}, "HRL": {"full": (4096, 0.1)}}
    assert out.stat().st_size > 0
    with pytest.raises(ValueError, match="labels"):
        compare(CompareConfig(runs=(tmp_path / "a",), labels=("x", "y"), out=out))


def test_compare_reads_measures_that_only_later_evaluations_recorded(tmp_path):
    """A run resumed on code that records cycle times has them only in its later rows: those read as NaN, not a failure."""
    from hmer_data.finetune.compare import CompareConfig, compare, read_evals
    from hmer_data.tables import write_csv

    run = tmp_path / "resumed"
    run.mkdir()
    old = [{"step": 0, "update": 0, "full": 0.8, "full_collision": 0.1, "full_placement_cm": 4.0}]
    new = [{"step": 4096, "update": 1, "full": 0.9, "full_collision": 0.05, "full_placement_cm": 3.5, "full_cycle_time_s": 70.0}]
    write_csv(run / "evals.csv", old + new)
    evals = read_evals(run)
    assert math.isnan(evals[0]["full_cycle_time_s"]) and evals[1]["full_cycle_time_s"] == 70.0
    out = tmp_path / "curves.png"
    assert compare(CompareConfig(runs=(run,), out=out)) == {"resumed": {"full": (4096, 0.9)}}
    assert out.stat().st_size > 0


def test_a_run_saved_before_newer_settings_resumes_at_their_defaults_and_refuses_other_changes():
    from dataclasses import asdict

    from hmer_data.finetune.run import PREDATES, RESUMABLE_CHANGES, FinetuneConfig
    from hmer_data.provenance import changed_settings

    cfg = FinetuneConfig(checkpoints=Path("bc"), out=Path("ft"))
    before = json.loads(json.dumps(asdict(cfg), default=str))
    del before["ppo"]["train_encoder"], before["update_threads"]  # as a run saved before these options
    assert changed_settings(before, cfg, RESUMABLE_CHANGES) == []
    longer = FinetuneConfig(checkpoints=Path("bc"), out=Path("ft"), steps=10**6, update_threads=1, eval_workers=1)
    assert changed_settings(before, longer, RESUMABLE_CHANGES) == []
    frozen = FinetuneConfig(checkpoints=Path("bc"), out=Path("ft"), ppo=PPOConfig(train_encoder=False))
    assert changed_settings(before, frozen, RESUMABLE_CHANGES) == ["ppo.train_encoder"]
    assert changed_settings(before, FinetuneConfig(checkpoints=Path("bc"), out=Path("ft"), envs=4), RESUMABLE_CHANGES) == ["envs"]
    # A run saved before ppo.actor_lr trained its actor at lr: resumed, it must keep doing so.
    del before["ppo"]["actor_lr"]
    at_lr = FinetuneConfig(checkpoints=Path("bc"), out=Path("ft"), ppo=PPOConfig(actor_lr=None))
    assert changed_settings(before, at_lr, RESUMABLE_CHANGES, PREDATES) == []
    own = FinetuneConfig(checkpoints=Path("bc"), out=Path("ft"), ppo=PPOConfig(actor_lr=1e-5))
    assert changed_settings(before, own, RESUMABLE_CHANGES, PREDATES) == ["ppo.actor_lr"]


def test_from_scratch_needs_no_checkpoints_its_inputs_normalised_by_the_collection(bc_run, tmp_path):
    from hmer_data.finetune.cli import main
    from hmer_data.policies.learned import load_policy

    out = tmp_path / "hrl"
    args = [x for x in _args(None, out, steps=256, **{"eval-every": 256, "eval-episodes": 2}) if x not in ("--checkpoints", "None")]
    assert main([*args, "--from-scratch", "--stats-from", str(bc_run)]) == 0
    from hmer_data.finetune.run import TUNING_FULL, TUNING_SUBTASKS

    saved = sorted(p.name for p in (out / "step-00000000").iterdir() if p.name not in (TUNING_FULL, TUNING_SUBTASKS))
    assert saved == ["place"]  # only the expert that acts (beside the evaluation's episodes)
    fresh = load_policy(out / "step-00000000", "place")
    from hmer_data.dataset_io import unpack_stats

    features = json.loads((bc_run / "place" / "meta" / "info.json").read_text())["features"]
    stats = unpack_stats(json.loads((bc_run / "place" / "meta" / "stats.json").read_text()), features)
    for k, v in fresh.normalisation().items():
        np.testing.assert_allclose(v["mean"], np.asarray(stats[k]["mean"], np.float32).reshape(-1), rtol=1e-6)


@pytest.mark.parametrize(
    "extra, message",
    [
        ([], "--checkpoints is needed for the start of PPO from BC"),
        (["--from-scratch", "--tasks", "full", "--experts", "place"], "the experts that act untrained (nav, pick)"),
        (["--from-scratch"], "needs --stats-from"),
    ],
)
def test_finetune_without_checkpoints_says_what_needs_them(tmp_path, capsys, extra, message):
    from hmer_data.finetune.cli import main

    argv = ["--out", str(tmp_path / "x"), "--experts", "place", "--tasks", "place"]
    with pytest.raises(SystemExit) as e:
        main([*argv, *extra])
    err = " ".join(w for w in capsys.readouterr().err.split() if w not in "│╭╮╰╯─")  # tyro boxes and wraps it
    assert e.value.code == 2 and message in err, err
    assert not (tmp_path / "x").exists()


@pytest.mark.parametrize("kind", ["nav", "pick"])
def test_batched_decisions_are_the_batch_of_one_decisions_drawn_in_slot_order(trained, bc_run, kind):
    """Three threads' skills decide through one broker: each decision is the one its skill makes
    alone (the mode), and sampled ones are the batch-of-one draws made in slot order."""
    from hmer_data.envs.forklift_env import EnvConfig
    from hmer_data.finetune.broker import DecisionBroker, SubEnvThread
    from hmer_data.finetune.rollout import SampledSkill
    from hmer_data.keys import Expert
    from hmer_data.policies.learned import load_policy
    from hmer_data.train.data import load_bc_data

    policy = load_policy(trained, kind)
    data = load_bc_data(bc_run, kind)
    records = [{k: data.inputs[k][i] for k in policy.inputs} for i in range(0, 60, 4)]  # 15 records, 5 per thread
    for sample in (False, True):
        broker = DecisionBroker()
        skills = [SampledSkill(Expert(kind), policy, EnvConfig(), sample, broker=(broker, j)) for j in range(3)]
        skills = [s for s in skills if not s._finished(records[0])] or pytest.skip("a finished record")
        alone = SampledSkill(Expert(kind), policy, EnvConfig(), sample)
        threads = [SubEnvThread(f"t{j}") for j in range(3)]

        def task(j, skills=skills):
            return [(skills[j].decide(records[j + 3 * n]), skills[j].decision) for n in range(5)]

        torch.manual_seed(7)
        got = broker.run(threads, [lambda j=j: task(j) for j in range(3)])
        for t in threads:
            t.stop()
        torch.manual_seed(7)
        for n in range(5):  # batch n holds the n-th decision of every thread, drawn in slot order
            for j in range(3):
                alone.decide(records[j + 3 * n])
                want, (_, d) = alone.decision, got[j][n]
                np.testing.assert_allclose(d.action, want.action, atol=1e-4)
                assert d.manoeuvre == want.manoeuvre and abs(d.log_prob - want.log_prob) < 1e-3
                assert abs(d.value - want.value) < 1e-4
        assert broker.batches == 5 and broker.decisions == 15


def test_sub_environments_sharing_a_process_collect_the_same_run_whatever_the_thread_timing(trained, tmp_path):
    """Four sub-environments in two processes: the run is the same twice over (the batches do not
    depend on how the threads were scheduled), and every sub-environment contributed transitions."""
    from hmer_data.finetune.cli import main

    kw = {"envs": 4, "envs-per-process": 2, "steps": 512, "eval-every": 512, "eval-episodes": 1}
    runs = [tmp_path / "a", tmp_path / "b"]
    for out in runs:
        assert main(_args(trained, out, **kw)) == 0
    drop = ("rollout_s", "update_s")
    a, b = ([{k: v for k, v in r.items() if k not in drop} for r in _rows(out / "updates.csv")] for out in runs)
    assert a == b and len(a) == 2
    assert all(float(r["place_transitions"]) > 0 for r in a)
    cfg = json.loads((runs[0] / "config.json").read_text())["config"]
    assert cfg["envs"] == 4 and cfg["envs_per_process"] == 2


def test_envs_must_fill_whole_processes(trained, tmp_path, capsys):
    from hmer_data.finetune.cli import main

    with pytest.raises(SystemExit) as e:
        main(_args(trained, tmp_path / "x", **{"envs": 3, "envs-per-process": 2, "rollout-steps": 258}))
    err = " ".join(w for w in capsys.readouterr().err.split() if w not in "│╭╮╰╯─")  # tyro boxes and wraps it
    assert e.value.code == 2 and "must be a multiple of --envs-per-process (2)" in err, err
    assert not (tmp_path / "x").exists()


def test_a_demonstrator_driven_actor_steps_the_rollout_machinery_and_collects_no_transitions():
    """The throughput baseline of PPO (benchmarks/ppo_throughput.py): the same actor, runner and
    planner with the rule-based skills deciding; on the place sub-task its episodes succeed."""
    from hmer_data.finetune.actor import RolloutActor
    from hmer_data.finetune.run import TRAINING_SEEDS_START

    actor = RolloutActor(0, 1, "place", {}, (), (TRAINING_SEEDS_START, TRAINING_SEEDS_START + 100), 0, 0.99, demonstrator=True)
    try:
        actor.start()
        r = actor.collect(600)
    finally:
        actor.close()
    assert r.env_steps == 600 and not r.transitions
    assert r.episodes and all(ep.success for ep in r.episodes), [(ep.seed, ep.failure_reason) for ep in r.episodes]


def test_the_sb3_view_renames_the_keys_rewards_the_expert_and_trains_under_multi_input_policy():
    from hmer_data.finetune.sb3 import SB3SubtaskEnv

    env = SB3SubtaskEnv("place", seed_start=1_500_000)
    try:
        assert env.observation_space.spaces and not any("." in k for k in env.observation_space.spaces)
        obs, _ = env.reset(seed=123)  # a VecEnv's seed is ignored: the view's own stream
        assert set(obs) == set(env.observation_space.spaces) and env.observation_space.contains(obs)
        _, reward, _, _, info = env.step(env.action_space.sample())
        assert reward == info["rewards"]["place"]
    finally:
        env.close()
    sb3 = pytest.importorskip("stable_baselines3")
    from stable_baselines3.common.vec_env import DummyVecEnv

    model = sb3.PPO("MultiInputPolicy", DummyVecEnv([lambda: SB3SubtaskEnv("place")]), n_steps=32, batch_size=32, n_epochs=1, device="cpu")
    model.learn(total_timesteps=64)
    assert model.num_timesteps == 64


def test_the_checkpoint_handed_on_has_the_best_tuning_success_then_fewer_collisions_then_the_earlier_step():
    from hmer_data.finetune.run import select_checkpoint

    evals = [
        {"step": 0, "full": 0.80, "full_collision": 0.10, "place": 0.9, "place_collision": 0.0},
        {"step": 100, "full": 0.90, "full_collision": 0.08, "place": 0.5, "place_collision": 0.1},
        {"step": 200, "full": 0.90, "full_collision": 0.05, "place": 1.0, "place_collision": 0.0},
        {"step": 300, "full": 0.90, "full_collision": 0.05, "place": 0.7, "place_collision": 0.2},
    ]
    assert select_checkpoint(evals, ("full",))["dir"] == "step-00000200"  # a tie on success, then collisions, then the earlier
    assert select_checkpoint(evals, ("full", "place"))["step"] == 200  # the full task's success where it is trained on
    assert select_checkpoint(evals, ("place",))["step"] == 200
    got = select_checkpoint(evals[:2], ("place",))
    assert got["step"] == 0 and got["success"] == 0.9 and got["collisions"] == 0.0


# -- the actor pool and the entry points -------------------------------------------------------------

PRETRAINED = Path(__file__).resolve().parent.parent / "pretrained"


class _Counter:
    """A stand-in actor: it counts its calls (of step and fail_at) and says where it runs."""

    def __init__(self, index: int):
        self.index, self.calls = index, 0

    def step(self, k: int) -> tuple[int, int, int]:
        self.calls += 1
        return self.index, k * self.index, os.getpid()

    def count(self) -> int:
        return self.calls

    def fail_at(self, index: int) -> int:
        self.calls += 1
        if self.index == index:
            raise ArithmeticError(f"actor {index} fails")
        return self.index

    def exit_at(self, index: int) -> None:
        if self.index == index:
            os._exit(3)

    def close(self) -> None:
        pass


def test_the_actor_pool_runs_actor_0_here_and_each_other_in_its_own_process_with_results_in_actor_order():
    import functools

    from hmer_data.finetune.pool import ActorPool, ActorPoolError

    with ActorPool([functools.partial(_Counter, i) for i in range(3)]) as pool:
        results = pool.call("step", 5)
        assert [(i, v) for i, v, _ in results] == [(0, 0), (1, 5), (2, 10)]
        pids = [pid for _, _, pid in results]
        assert pids[0] == os.getpid() and len(set(pids)) == 3
        assert [v for _, v, _ in pool.call_each("step", [(1,), (2,), (3,)])] == [0, 2, 6]
        with pytest.raises(ActorPoolError, match="rollout actor 2 raised during fail_at") as e:
            pool.call("fail_at", 2)
        assert isinstance(e.value.__cause__, ArithmeticError)
        assert pool.call("count") == [3, 3, 3]  # every actor ran every call, and no reply was left behind
        with pytest.raises(ArithmeticError):  # actor 0's own error, once the others have answered
            pool.call("fail_at", 0)
        assert pool.call("count") == [4, 4, 4]
        with pytest.raises(ActorPoolError, match="rollout actor 1's process exited"):
            pool.call("exit_at", 1)
    assert pool.closed


def test_an_actor_that_cannot_be_built_is_named():
    import functools

    from hmer_data.finetune.pool import ActorPool, ActorPoolError

    with pytest.raises(ActorPoolError, match="rollout actor 1 raised during building the actor"):
        ActorPool([functools.partial(_Counter, 0), functools.partial(_Counter, "one", "two")])


def _corrupt_checkpoint(tmp_path: Path, text: str) -> Path:
    import shutil

    shutil.copytree(PRETRAINED / "place", tmp_path / "bad" / "place")
    (tmp_path / "bad" / "place" / "config.json").write_text(text)
    return tmp_path / "bad"


@pytest.mark.parametrize("text", ["{not json", '{"kind": "place"}'], ids=["not JSON", "missing keys"])
def test_finetune_on_a_corrupt_checkpoint_ends_in_one_line_naming_its_config_and_makes_nothing(tmp_path, capsys, text):
    from hmer_data.finetune.cli import main

    bad = _corrupt_checkpoint(tmp_path, text)
    assert main(_args(bad, tmp_path / "out")) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("hmer-finetune: error: ") and str(bad / "place" / "config.json") in err and "\n" not in err, err
    assert not (tmp_path / "out").exists()


def test_finetune_on_one_sub_task_loads_only_its_expert(tmp_path):
    import shutil

    from hmer_data.finetune.run import FinetuneConfig, load_start

    shutil.copytree(PRETRAINED / "place", tmp_path / "only" / "place")  # no navigator, no picker
    loaded = load_start(FinetuneConfig(checkpoints=tmp_path / "only", out=tmp_path / "out", experts=("place",), tasks=("place",)))
    assert list(loaded) == ["place"] and loaded["place"].kind == "place"
    with pytest.raises(Exception, match="no saved nav policy"):  # the full task needs all three
        load_start(FinetuneConfig(checkpoints=tmp_path / "only", out=tmp_path / "out", experts=("place",), tasks=("full",)))


def test_from_scratch_on_statistics_that_are_not_a_dataset_s_is_refused_naming_them(bc_run, tmp_path):
    import shutil

    from hmer_data.finetune.run import FinetuneConfig, FinetuneError, load_start

    shutil.copytree(bc_run / "place" / "meta", tmp_path / "run" / "place" / "meta")
    cfg = FinetuneConfig(out=tmp_path / "out", experts=("place",), tasks=("place",), from_scratch=True, stats_from=tmp_path / "run")
    assert set(load_start(cfg)) == {"place"}
    (tmp_path / "run" / "place" / "meta" / "stats.json").write_text("{truncated")
    with pytest.raises(FinetuneError, match=r"--stats-from .*place/meta is not a dataset's meta folder"):
        load_start(cfg)


def test_the_training_env_takes_the_runs_reward_coefficients():
    """--rewards reaches the env the experts train in: the same step, rewarded with another time term, differs by exactly that."""
    from hmer_data.envs.forklift_env import EnvConfig
    from hmer_data.envs.task import RewardConfig
    from hmer_data.finetune.rollout import make_env

    got = []
    for time_term in (-0.01, -0.5):
        env = make_env("nav", EnvConfig(rewards=RewardConfig(nav_time=time_term)))
        try:
            env.reset(seed=3, options={"task": "nav"})
            _, _, _, _, info = env.step(np.zeros(4, np.float32))
            got.append(info["rewards"]["nav"])
        finally:
            env.close()
    assert got[1] - got[0] == pytest.approx(-0.49)


@pytest.mark.parametrize(
    ("events", "ended", "success", "paid"),
    [
        (["enter:pick", "enter:nav_to_slot"], False, False, True),  # the picker's phase completed
        (["enter:pick", "retry:pick", "enter:backoff"], False, False, False),  # the planner recovered from it
        (["enter:pick"], True, False, False),  # the episode failed while picking
        (["enter:pick"], False, False, None),  # still picking: not paid yet
        (["enter:backoff", "enter:nav_to_pick"], True, False, None),  # no other expert's phase began
        (["enter:place"], True, True, True),  # the placer's phase ends with the episode's success
        (["enter:place", "retry:released_out_of_tolerance"], False, False, False),
    ],
)
def test_a_hand_over_is_paid_once_by_the_outcome_of_the_next_experts_phase(trained, events, ended, success, paid):
    """The navigator's last transition before the planner hands over: +handover if the next phase
    completes, -handover if it is recovered from or the episode fails in it, nothing while it runs."""
    from hmer_data.envs.forklift_env import EnvConfig
    from hmer_data.finetune.actor import SeedStream
    from hmer_data.finetune.rollout import Rollout, RolloutRunner, Transition, make_env
    from hmer_data.finetune.run import TRAINING_SEEDS_START
    from hmer_data.planner.fsm import FsmState
    from hmer_data.policies.learned import load_policy

    policies = {e: load_policy(trained, e) for e in ("nav", "pick", "place")}
    stream = SeedStream(TRAINING_SEEDS_START, TRAINING_SEEDS_START + 10, offset=0, stride=1)
    runner = RolloutRunner(make_env("full"), "full", policies, ("nav",), EnvConfig(), stream, 0.99, handover=5.0)
    try:
        runner.start()
        d = runner.pending
        assert d is not None and d.expert == "nav" and runner.controller.state == FsmState.NAV_TO_PICK
        t = Transition(0, d, reward=0.3, raw_reward=0.3)
        runner.last["nav"] = t
        runner._close("nav", terminal=True)  # its sub-goal reached
        for e in events:
            runner.controller.log.add(1.0, e)
        rollout = Rollout()
        runner._pay_handover(rollout, ended=ended, success=success)
        runner._pay_handover(rollout, ended=ended, success=success)  # once only
    finally:
        runner.env.close()
    scale = max(runner.scalers["nav"].std, 1e-8)
    if paid is None:
        assert t.raw_reward == 0.3 and not rollout.handovers
        return
    sign = 1.0 if paid else -1.0
    assert t.raw_reward == pytest.approx(0.3 + sign * 5.0) and t.reward == pytest.approx(0.3 + sign * 5.0 / scale)
    assert rollout.handovers == {"nav": [paid]} and t.terminal


def test_without_a_hand_over_reward_nothing_is_held_for_payment(trained):
    from hmer_data.envs.forklift_env import EnvConfig
    from hmer_data.finetune.actor import SeedStream
    from hmer_data.finetune.rollout import RolloutRunner, Transition, make_env
    from hmer_data.finetune.run import TRAINING_SEEDS_START
    from hmer_data.policies.learned import load_policy

    policies = {e: load_policy(trained, e) for e in ("nav", "pick", "place")}
    for task, handover in (("full", 0.0), ("nav", 5.0)):  # no reward, or no planner to hand over
        stream = SeedStream(TRAINING_SEEDS_START, TRAINING_SEEDS_START + 10, offset=0, stride=1)
        runner = RolloutRunner(make_env(task), task, policies, ("nav",), EnvConfig(), stream, 0.99, handover=handover)
        try:
            runner.start()
            runner.last["nav"] = Transition(0, runner.pending, reward=0.3, raw_reward=0.3)
            runner._close("nav", terminal=True)
        finally:
            runner.env.close()
        assert runner.handover is None, task
