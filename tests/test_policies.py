"""Expert policies, behavioural cloning and the learned experts under the planner.

A small run (4 trajectories, images in ``full``) is collected once per test session and shared
between xdist workers through a file lock; BC runs on it for a few epochs on one thread.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch

from hmer_data.keys import ACTION, ACTION_NAMES, MANOEUVRES, OBS_IMAGE_FRONT, Expert
from hmer_data.planner.runner import skill_obs
from hmer_data.policies import HOLD_ACTION, INPUTS, OWNED_ACTIONS, POLICY_KINDS, CheckpointError, ExpertPolicy, PolicyConfig, policy_config
from hmer_data.policies.learned import LearnedSkill, load_policy, policy_dir
from hmer_data.seeds import TUNING
from hmer_data.train.data import BCDataError, load_bc_data

ROOT = Path(__file__).resolve().parent.parent


def _batch(kind: str, n: int, seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    out = {}
    for k, shape in INPUTS[kind].items():
        if k == OBS_IMAGE_FRONT:
            out[k] = torch.randint(0, 256, (n, *shape), dtype=torch.uint8, generator=g)
        else:
            out[k] = torch.randn(n, *shape, generator=g)
    return out


def _policy(kind: str, seed: int = 0, bins: int = 0) -> ExpertPolicy:
    torch.manual_seed(seed)
    p = ExpertPolicy(policy_config(kind, action_bins=bins))
    # Non-trivial normalisation, so save/load must carry it.
    stats = {}
    for k in p.low_dim:
        d = INPUTS[kind][k][0]
        stats[k] = {"mean": np.linspace(-1, 1, d), "std": np.linspace(0.5, 2, d)}
    p.set_normalisation(stats)
    if p.n_bins:  # bins spread over the action square, as k-means of real actions would be
        g = torch.Generator().manual_seed(seed + 100)
        p.set_action_bins(torch.rand(p.n_bins, len(p.continuous), generator=g) * 2 - 1)
    return p.eval()


# -- the policy classes ----------------------------------------------------------------------------------

# Action bins and a manoeuvre head do not combine (policy_config refuses it): bins only where there is no manoeuvre.
KIND_BINS = [(k, b) for k in POLICY_KINDS for b in (0, 8) if not (b and policy_config(k)["manoeuvres"])]


def _manoeuvres(p: ExpertPolicy, n: int, seed: int = 0) -> torch.Tensor | None:
    """Random manoeuvres for a policy with a manoeuvre head (None for one without)."""
    if not p.manoeuvres:
        return None
    return torch.randint(0, len(p.manoeuvres), (n,), generator=torch.Generator().manual_seed(seed))


@pytest.mark.parametrize(("kind", "bins"), KIND_BINS)
@pytest.mark.parametrize("n", [1, 32])
def test_save_load_gives_identical_outputs(kind, n, bins, tmp_path):
    torch.set_num_threads(1)
    p = _policy(kind, bins=bins)
    obs = _batch(kind, n)
    act = torch.randn(n, 4)
    man = _manoeuvres(p, n)
    with torch.no_grad():
        out, value = p(obs)
        logp, ent, v2, _ = p.evaluate(obs, act, man)
        mode = p.act(obs)
    m = len(p.manoeuvres)
    width = m * (1 + p.n_continuous_out + sum(p.n_logits)) if m else p.n_continuous_out + sum(p.n_logits)
    assert out.shape == (n, width) and value.shape == (n,) and logp.shape == (n,) and ent.shape == (n,)
    p.save(tmp_path / "policy", provenance={"test": True})
    assert {"config.json", "model.safetensors", "normalization.json", "provenance.json"} <= {
        f.name for f in (tmp_path / "policy").iterdir()
    }
    q = ExpertPolicy.load(tmp_path / "policy")
    assert q.config == p.config
    with torch.no_grad():
        out_q, value_q = q(obs)
        logp_q, ent_q, v2_q, _ = q.evaluate(obs, act, man)
        mode_q = q.act(obs)
    for a, b in ((out, out_q), (value, value_q), (logp, logp_q), (ent, ent_q), (v2, v2_q), (mode, mode_q)):
        assert torch.equal(a, b)
    for k in p.low_dim:  # the normalisation travelled in the file
        assert torch.equal(p.norm[k.replace(".", "__")].std, q.norm[k.replace(".", "__")].std)
    assert torch.equal(p.bin_centers, q.bin_centers)  # and so did the action bins


@pytest.mark.parametrize("kind", POLICY_KINDS)
def test_log_prob_is_largest_at_the_mode(kind):
    torch.set_num_threads(1)
    p = _policy(kind, seed=1)  # one Gaussian (a mixture's mode is its likeliest bin's mean: test_binned_*)
    obs = _batch(kind, 8, seed=2)
    cont = [ACTION_NAMES.index(n) for n in p.continuous]
    with torch.no_grad():
        # Under the mode's manoeuvre (if any), any other action is less likely than the mode's.
        mode, k = p.decide(obs, deterministic=True)
        best = p.log_prob(obs, mode, k)
        g = torch.Generator().manual_seed(3)
        for _ in range(20):
            other = mode.clone()
            other[:, cont] += 0.05 * torch.randn(len(mode), len(cont), generator=g)
            assert bool((p.log_prob(obs, other, k) < best).all())
        for name, values in p.discrete:  # any other class of a discrete action is less likely
            col = ACTION_NAMES.index(name)
            for v in values:
                other = mode.clone()
                other[:, col] = v
                changed = other[:, col] != mode[:, col]
                assert bool((p.log_prob(obs, other, k)[changed] < best[changed]).all())
        if p.manoeuvres:  # the mode's manoeuvre is the likeliest one
            dist, _ = p.distribution(obs)
            assert torch.equal(k, dist.manoeuvre.probs.argmax(-1))
        samples = p.act(obs, deterministic=False)
    assert samples.shape == mode.shape and not torch.equal(samples, mode)


@pytest.mark.parametrize(("kind", "bins"), KIND_BINS)
def test_the_joint_log_prob_and_entropy_are_the_sums_of_their_parts(kind, bins):
    """By hand from the actor's raw output: the parts' log-probs and entropies summed; with a manoeuvre
    head, the manoeuvre's plus the chosen manoeuvre's head's (entropy: H(K) + sum_k p_k H_k)."""
    from torch.distributions import Categorical, Normal

    torch.set_num_threads(1)
    p = _policy(kind, seed=6, bins=bins)
    obs = _batch(kind, 16, seed=7)
    with torch.no_grad():
        act, man = p.decide(obs, deterministic=False)
        logp, ent, _, _ = p.evaluate(obs, act, man)
        out, _ = p(obs)
    m = len(p.manoeuvres)
    if m:
        assert bool((man >= 0).all())
        heads = out[:, m:].reshape(len(out), m, -1)
        want_logp = (
            _head_log_prob(p, heads[torch.arange(len(out)), man], act) + torch.log_softmax(out[:, :m], -1)[torch.arange(len(out)), man]
        )
        h = torch.stack([_head_entropy(p, heads[:, j]) for j in range(m)], dim=1)
        cat = Categorical(logits=out[:, :m])
        torch.testing.assert_close(logp, want_logp, rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(ent, cat.entropy() + (cat.probs * h).sum(-1), rtol=1e-5, atol=1e-5)
        return
    assert bool((man == -1).all())
    nc, k = len(p.continuous), p.n_bins
    std = p.log_std.exp()
    cont = act[:, [ACTION_NAMES.index(n) for n in p.continuous]]
    if k:  # a mixture of Gaussians at the bins' centres plus offsets, computed here by hand
        w = torch.log_softmax(out[:, :k], -1)
        means = p.bin_centers + out[:, k : k * (1 + nc)].reshape(-1, k, nc)
        comp = Normal(means, std).log_prob(cont[:, None, :]).sum(-1)
        want_logp = torch.logsumexp(w + comp, -1)
        want_ent = Categorical(logits=out[:, :k]).entropy() + Normal(torch.zeros(nc), std).entropy().sum()
    else:
        normal = Normal(out[:, :nc], std)
        want_logp = normal.log_prob(cont).sum(-1)
        want_ent = normal.entropy().sum(-1)
    i = p.n_continuous_out
    for name, values in p.discrete:
        cat = Categorical(logits=out[:, i : i + len(values)])
        i += len(values)
        kk = torch.tensor([values.index(float(v)) for v in act[:, ACTION_NAMES.index(name)]])
        want_logp = want_logp + cat.log_prob(kk)
        want_ent = want_ent + cat.entropy()
    torch.testing.assert_close(logp, want_logp, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(ent, want_ent, rtol=1e-5, atol=1e-5)


def _head_log_prob(p: ExpertPolicy, head: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
    """Log-prob of env actions under one action head's raw output (single Gaussian + categoricals), by hand."""
    from torch.distributions import Categorical, Normal

    nc = len(p.continuous)
    cont = act[:, [ACTION_NAMES.index(n) for n in p.continuous]]
    out = Normal(head[:, :nc], p.log_std.exp()).log_prob(cont).sum(-1)
    i = nc
    for name, values in p.discrete:
        kk = torch.tensor([values.index(float(v)) for v in act[:, ACTION_NAMES.index(name)]])
        out = out + Categorical(logits=head[:, i : i + len(values)]).log_prob(kk)
        i += len(values)
    return out


def _head_entropy(p: ExpertPolicy, head: torch.Tensor) -> torch.Tensor:
    from torch.distributions import Categorical, Normal

    nc = len(p.continuous)
    out = Normal(head[:, :nc], p.log_std.exp()).entropy().sum(-1)
    i = nc
    for _, values in p.discrete:
        out = out + Categorical(logits=head[:, i : i + len(values)]).entropy()
        i += len(values)
    return out


def test_binned_mode_is_the_likeliest_bins_mean_and_the_density_integrates_to_one():
    from hmer_data.policies.bins import BinnedGaussian

    g = torch.Generator().manual_seed(0)
    centers = torch.tensor([[0.0, 0.0], [0.0, 0.75], [0.0, -0.75], [0.6, 0.1]])
    logits = torch.randn(5, 4, generator=g) * 2
    means = centers + 0.05 * torch.randn(5, 4, 2, generator=g)
    d = BinnedGaussian(logits, means, torch.tensor([0.2, 0.15]), centers)
    k = logits.argmax(-1)
    assert torch.equal(d.mode(), means[torch.arange(5), k])
    # two equally likely manoeuvres (turn left, turn right): the mode is one of them, not their average
    tie = BinnedGaussian(torch.tensor([[0.0, 5.0, 5.0 - 1e-4, 0.0]]), centers[None].clone(), torch.tensor([0.2, 0.2]), centers)
    assert torch.allclose(tie.mode(), torch.tensor([[0.0, 0.75]]))
    # a proper density: its integral over a wide grid is one
    xs = torch.linspace(-2.5, 2.5, 401)
    grid = torch.cartesian_prod(xs, xs)
    one = BinnedGaussian(logits[:1].expand(len(grid), 4), means[:1].expand(len(grid), 4, 2), torch.tensor([0.2, 0.15]), centers)
    integral = one.log_prob(grid).exp().sum() * (xs[1] - xs[0]) ** 2
    assert abs(float(integral) - 1.0) < 1e-3
    # BC's objective scores each action under its nearest bin
    x = torch.tensor([[0.02, 0.7], [0.55, 0.0]])
    two = BinnedGaussian(logits[:2], means[:2], torch.tensor([0.2, 0.15]), centers)
    assert torch.equal(two.bin_of(x), torch.tensor([1, 3]))


def test_kmeans_finds_separated_clusters_and_is_deterministic():
    from hmer_data.policies.bins import kmeans

    rng = np.random.default_rng(0)
    truth = np.array([[0.0, 0.0], [0.0, 0.75], [0.0, -0.75], [0.7, 0.0], [-0.2, 0.0]])
    x = np.concatenate([c + 0.01 * rng.standard_normal((500, 2)) for c in truth])
    c = kmeans(x, 5, seed=1)
    assert np.array_equal(c, kmeans(x, 5, seed=1))
    assert np.abs(np.sort(c, axis=0) - np.sort(truth, axis=0)).max() < 0.01
    assert kmeans(np.zeros((10, 2)), 4).shape == (4, 2)  # fewer distinct rows than bins


@pytest.mark.parametrize("kind", POLICY_KINDS)
def test_a_batch_of_one_matches_its_row_of_a_batch(kind):
    torch.set_num_threads(1)
    p = _policy(kind)
    obs = _batch(kind, 32)
    with torch.no_grad():
        full, _ = p(obs)
        one, _ = p({k: v[5:6] for k, v in obs.items()})
    torch.testing.assert_close(one[0], full[5], rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("kind", POLICY_KINDS)
def test_the_networks_compute_what_their_layers_compute_as_modules_bit_for_bit(kind):
    # Chain applies each layer's function without a module call per layer; an nn.Sequential of the
    # same layer objects is the reference, forward and backward. The low-dimensional inputs are
    # normalised at once; each key through its own Normaliser is the reference.
    torch.set_num_threads(1)
    p = _policy(kind, seed=3)
    obs = _batch(kind, 4, seed=3)

    def reference(obs):
        def seq(chain, x):
            return torch.nn.Sequential(*chain)(x)

        parts = []
        if p.lidar is not None:
            scans = torch.stack([p.norm[k.replace(".", "__")](obs[k]) for k in p.scan_keys], dim=1)
            parts.append(seq(p.lidar.proj, seq(p.lidar.conv, scans)))
        if p.camera is not None:
            x = obs[OBS_IMAGE_FRONT].permute(0, 3, 1, 2).float() / 255.0
            parts.append(seq(p.camera.proj, seq(p.camera.conv, x)))
        vec = torch.cat([p.norm[k.replace(".", "__")](obs[k]) for k in p.vector_keys], dim=-1)
        parts.append(seq(p.vector_encoder, vec) if p.vector_encoder is not None else vec)
        f = torch.cat(parts, dim=-1)
        return seq(p.actor, f), seq(p.critic, f)

    outs = []
    for fn in (p.forward, reference):
        p.zero_grad()
        a, v = fn(obs)
        (a.square().sum() + v.square().sum()).backward()
        outs.append((a.detach(), v.detach().reshape(-1), {n: q.grad.clone() for n, q in p.named_parameters() if q.grad is not None}))
    (a0, v0, g0), (a1, v1, g1) = outs
    assert torch.equal(a0, a1) and torch.equal(v0, v1)
    assert g0.keys() == g1.keys() and len(g0) > 0
    assert all(torch.equal(g0[n], g1[n]) for n in g0), [n for n in g0 if not torch.equal(g0[n], g1[n])]


@pytest.mark.parametrize(("kind", "bins"), KIND_BINS)
def test_the_mode_of_one_input_is_the_mode_decide_gives(kind, bins):
    torch.set_num_threads(1)
    p = _policy(kind, seed=5, bins=bins)
    obs = _batch(kind, 16, seed=5)
    seen = set()
    for i in range(16):
        inputs = {k: v[i].numpy() for k, v in obs.items()}
        with torch.no_grad():
            mode, k = p.decide(p.batch_of_one(inputs), deterministic=True)
        one, k_one = p.mode_one(inputs)
        assert one.shape == (len(ACTION_NAMES),) and one.dtype == np.float32
        np.testing.assert_array_equal(one, mode[0].numpy())
        assert k_one == int(k[0]) and (k_one >= 0) == bool(p.manoeuvres)
        seen.add(k_one)
    assert len(seen) > 1 or not p.manoeuvres  # the inputs decide the manoeuvre


@pytest.mark.parametrize("kind", POLICY_KINDS)
def test_env_actions_hold_what_the_expert_does_not_own(kind):
    torch.set_num_threads(1)
    p = _policy(kind, seed=4)
    obs = _batch(kind, 6, seed=5)
    owned = [ACTION_NAMES.index(n) for n in OWNED_ACTIONS[kind]]
    held = [i for i in range(len(ACTION_NAMES)) if i not in owned]
    with torch.no_grad():
        for deterministic in (True, False):
            env_a = p.act(obs, deterministic=deterministic)
            assert env_a.shape == (6, len(ACTION_NAMES)) and bool((env_a[:, held] == HOLD_ACTION).all())
            for name, values in p.discrete:  # discrete actions take exactly their classes' values
                assert set(env_a[:, ACTION_NAMES.index(name)].tolist()) <= set(values)
            assert torch.equal(p.env_action(p.owned(env_a)), env_a)
        # log-prob of an env action ignores the held columns: the policy has no density there
        env_a, k = p.decide(obs, deterministic=False)
        noisy = env_a.clone()
        noisy[:, held] += 0.7
        torch.testing.assert_close(p.log_prob(obs, noisy, k), p.log_prob(obs, env_a, k), rtol=0, atol=0)


def test_the_navigation_expert_leaves_lift_and_clamp_alone():
    assert OWNED_ACTIONS["nav"] == ("v", "omega")
    p = ExpertPolicy(policy_config("nav"))
    m = len(p.manoeuvres)
    assert p.continuous == ("v", "omega") and p.discrete == [] and p.actor[-1].out_features == m * (1 + p.n_continuous_out)


def test_lift_and_clamp_are_discrete_for_the_experts_that_own_them():
    for kind in ("pick", "place", "flat"):
        p = ExpertPolicy(policy_config(kind))
        assert p.continuous == ("v", "omega") and [n for n, _ in p.discrete] == ["h_dot", "clamp"]
        # "hold" is a class of its own: a held lift is exactly 0, never a small drifting mean
        assert 0.0 in dict(p.discrete)["h_dot"]


def test_log_std_is_floored():
    p = ExpertPolicy(policy_config("place", log_std_min=-1.5))
    with torch.no_grad():
        p.log_std_param.fill_(-10.0)
    assert torch.equal(p.log_std, torch.full((2,), -1.5))
    obs = _batch("place", 4)
    with torch.no_grad():
        ent = p.evaluate(obs, torch.zeros(4, 4)).entropy
        dist, _ = p.distribution(obs)
    categorical = sum(c.entropy() for c in dist.cats)
    expected = 2 * (0.5 + 0.5 * math.log(2 * math.pi) - 1.5) + categorical
    torch.testing.assert_close(ent, expected)


def test_normalisation_statistics_of_the_wrong_shape_are_refused():
    p = ExpertPolicy(policy_config("nav"))
    stats = {k: {"mean": [0.0] * INPUTS["nav"][k][0], "std": [1.0] * INPUTS["nav"][k][0]} for k in p.low_dim}
    stats["observation.state"] = {"mean": [0.0] * 3, "std": [1.0] * 3}
    with pytest.raises(ValueError, match="shape"):
        p.set_normalisation(stats)


def test_evaluate_on_features_is_evaluate_on_observations_and_a_detached_value_leaves_the_encoder():
    p = _policy("pick")  # image CNN and vector MLP in its encoder, a manoeuvre head
    obs = _batch("pick", 8)
    with torch.no_grad():
        act, man = p.decide(obs, deterministic=False)
        f = p.features(obs)
    on_obs, on_features = p.evaluate(obs, act, man), p.evaluate(None, act, man, features=f)
    for a, b in zip(on_obs[:3], on_features[:3], strict=True):
        assert torch.equal(a, b)
    torch.testing.assert_close(on_obs.log_prob, p.log_prob(obs, act, man), rtol=0, atol=0)
    torch.testing.assert_close(on_obs.value, p.value(obs), rtol=0, atol=0)
    for grad_to_encoder in (True, False):
        p.zero_grad(set_to_none=True)
        p.evaluate(obs, act, man, value_grad_to_encoder=grad_to_encoder).value.sum().backward()
        assert all(q.grad is not None for q in p.critic_parameters())
        reached = [q.grad is not None and bool(q.grad.abs().sum() > 0) for q in p.encoder_parameters()]
        assert all(reached) if grad_to_encoder else not any(reached)


# -- the config ------------------------------------------------------------------------------------------

PRETRAINED = ROOT / "pretrained"


@pytest.mark.parametrize("kind", [e.value for e in Expert])
def test_a_shipped_config_reads_into_its_fields_and_saves_back_to_the_same_bytes(kind, tmp_path):
    shipped = PRETRAINED / kind / "config.json"
    cfg = PolicyConfig.load(shipped)
    assert cfg.kind == kind and cfg.to_dict() == json.loads(shipped.read_text())
    assert cfg == dataclasses.replace(policy_config(kind), log_std_min=cfg.log_std_min)  # today's tables build it
    ExpertPolicy.load(PRETRAINED / kind).save(tmp_path / kind)
    assert (tmp_path / kind / "config.json").read_bytes() == shipped.read_bytes()


def test_a_config_written_before_the_discrete_manoeuvre_and_embedding_options_loads_as_it_was_built(tmp_path):
    old = {
        k: v
        for k, v in policy_config("place").to_dict().items()
        if k not in ("continuous_actions", "discrete_actions", "manoeuvres", "action_bins", "vector_embed")
    }
    cfg = PolicyConfig.from_dict(old)
    assert cfg.continuous_actions == cfg.action_names and cfg.discrete_actions == () and cfg.manoeuvres == ()
    assert cfg.action_bins == 0 and cfg.vector_embed == 0
    p = ExpertPolicy(old)
    assert p.discrete == [] and p.n_continuous_out == len(ACTION_NAMES) and p.vector_encoder is None


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"hidden": []}, "hidden: the heads need at least one hidden layer"),
        ({"hidden": [256, 0]}, "hidden must be an integer >= 1"),
        ({"vector_embed": -1}, "vector_embed must be an integer >= 0"),
        ({"log_std_min": float("nan")}, "log_std_min must be a finite number"),
        ({"action_bins": 2.5}, "action_bins must be an integer >= 0"),
    ],
)
def test_a_config_option_out_of_range_is_refused_by_name(change, message):
    with pytest.raises(ValueError, match=message):
        policy_config("place", **change)


def test_a_config_whose_actions_do_not_split_into_continuous_and_discrete_is_refused():
    cfg = policy_config("place")
    with pytest.raises(ValueError, match="must split action_names"):
        dataclasses.replace(cfg, continuous_actions=("v",))
    with pytest.raises(ValueError, match="action_names must be some of the env's"):
        dataclasses.replace(cfg, action_names=("v", "omega", "h_dot", "jump"))
    with pytest.raises(ValueError, match="unknown policy options"):
        policy_config("place", inputs=())


def _corrupt(text: str):
    return lambda d: (d / "config.json").write_text(text)


def _edit_config(edit):
    def apply(d: Path) -> None:
        cfg = json.loads((d / "config.json").read_text())
        edit(cfg)
        (d / "config.json").write_text(json.dumps(cfg))

    return apply


CORRUPT_CHECKPOINTS = {
    "not JSON": (_corrupt('{"kind": "place",'), "config.json: not a readable policy config"),
    "not an object": (_corrupt("[1, 2]"), "config.json: not a policy config"),
    "missing keys": (_edit_config(lambda c: (c.pop("kind"), c.pop("inputs"))), "config.json: missing keys ['kind', 'inputs']"),
    "an unknown key": (_edit_config(lambda c: c.update(hiden=[64])), "config.json: unknown keys ['hiden']"),
    "a wrong type": (_edit_config(lambda c: c.update(lidar_embed="big")), "config.json: lidar_embed must be an integer >= 1"),
    "other weights": (_edit_config(lambda c: c.update(hidden=[64, 64])), "model.safetensors: not the weights of the policy"),
    "corrupt weights": (lambda d: (d / "model.safetensors").write_bytes(b"\x00" * 16), "model.safetensors: not the weights of the policy"),
}


@pytest.mark.parametrize("case", list(CORRUPT_CHECKPOINTS))
def test_a_corrupt_checkpoint_is_refused_with_one_line_naming_its_file(case, tmp_path):
    import shutil

    corrupt, message = CORRUPT_CHECKPOINTS[case]
    shutil.copytree(PRETRAINED / "place", tmp_path / "place")
    corrupt(tmp_path / "place")
    with pytest.raises(CheckpointError) as e:
        load_policy(tmp_path, "place")
    assert message in str(e.value) and str(tmp_path / "place") in str(e.value) and "\n" not in str(e.value), str(e.value)
    if "weights" not in case:  # a tool that checks its folders first (hmer-eval) finds it before any worker loads it
        with pytest.raises(CheckpointError, match="config.json"):
            policy_dir(tmp_path, "place")


# -- behavioural cloning on a small run ------------------------------------------------------------------


def test_bc_data_is_split_by_trajectory_and_leaves_out_recoveries_only(bc_run):
    data = load_bc_data(bc_run, "nav")
    tr, va = data.split(0.25, seed=0)
    assert len(tr) + len(va) == len(data) and len(va) > 0
    assert not set(data.trajectory[tr]) & set(data.trajectory[va])
    import pyarrow.parquet as pq

    table = pq.read_table(sorted((bc_run / "nav" / "data").glob("*/*.parquet")), columns=["recovery"])
    assert len(data) == table.num_rows - int(np.sum(table["recovery"].to_numpy()))
    # The picker learns every frame it acted on, the first one after a hand-over (no image yet) included.
    pick = load_bc_data(bc_run, "pick")
    table = pq.read_table(sorted((bc_run / "pick" / "data").glob("*/*.parquet")), columns=["recovery", "camera_rendered"])
    recovery, rendered = table["recovery"].to_numpy(), table["camera_rendered"].to_numpy()
    assert len(pick) == int(np.sum(~recovery)) and int(np.sum(~rendered & ~recovery)) > 0
    assert int((pick.inputs[OBS_IMAGE_FRONT].reshape(len(pick), -1).max(1) == 0).sum()) == int(np.sum(~rendered & ~recovery))
    flat = load_bc_data(bc_run, "flat")
    assert flat.inputs[OBS_IMAGE_FRONT].dtype == np.uint8 and flat.inputs[OBS_IMAGE_FRONT].shape[1:] == (84, 84, 3)
    assert len(flat) == sum(pq.read_metadata(f).num_rows for f in (bc_run / "full" / "data").glob("*/*.parquet"))  # every frame, every file


def test_committed_shards_train_like_the_merged_dataset(bc_run, tmp_path):
    # A run still being collected has only committed shards: BC reads them all, with pooled stats.
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "shards").symlink_to(bc_run / "shards")
    for kind in ("nav", "place"):
        merged, shards = load_bc_data(bc_run, kind), load_bc_data(tmp_path / "run", kind)
        assert len(list((bc_run / "shards").glob("shard-*"))) > 1
        assert np.array_equal(merged.actions, shards.actions) and np.array_equal(merged.trajectory, shards.trajectory)
        for k in merged.inputs:
            assert np.array_equal(merged.inputs[k], shards.inputs[k])
            for stat in ("mean", "std"):
                np.testing.assert_allclose(shards.stats[k][stat], merged.stats[k][stat], rtol=1e-4, atol=1e-5)


def test_several_datasets_train_together_with_their_trajectories_kept_apart(bc_run):
    one = load_bc_data(bc_run, "nav")
    two = load_bc_data([bc_run, bc_run], "nav")
    n = len(one)
    assert len(two) == 2 * n and np.array_equal(two.actions[:n], one.actions) and np.array_equal(two.actions[n:], one.actions)
    k = len(np.unique(one.trajectory))
    assert set(two.trajectory[:n]) == set(range(k)) and set(two.trajectory[n:]) == set(range(k, 2 * k))
    tr, va = two.split(0.25, seed=0)
    assert not set(two.trajectory[tr]) & set(two.trajectory[va])
    for key in one.inputs:  # the pooled statistics of a dataset with itself are its own
        np.testing.assert_allclose(two.stats[key]["mean"], one.stats[key]["mean"], rtol=1e-5, atol=1e-6)


def test_bc_resumed_after_an_epoch_equals_an_uninterrupted_run(bc_run, tmp_path):
    from safetensors.torch import load_file

    from hmer_data.train.bc import BCConfig, train
    from hmer_data.train.data import BCDataError

    def cfg(out, epochs, **kw):
        # A constant rate: under cosine the rates depend on --epochs, which a resume may not change.
        return BCConfig(
            dataset=bc_run, expert="place", out=out, epochs=epochs, batch_size=64, threads=1, progress=False, lr_schedule="constant", **kw
        )

    train(cfg(tmp_path / "whole", 3))
    train(cfg(tmp_path / "parts", 2))
    train(cfg(tmp_path / "parts", 3, resume=True))
    for d in ("last", "best"):
        a, b = load_file(tmp_path / "whole" / d / "model.safetensors"), load_file(tmp_path / "parts" / d / "model.safetensors")
        assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    rows = [(tmp_path / r / "metrics.csv").read_text().splitlines() for r in ("whole", "parts")]
    assert len(rows[0]) == len(rows[1]) == 4
    # the training loss of every epoch is the same (timings differ)
    assert [r.split(",")[1] for r in rows[0]] == [r.split(",")[1] for r in rows[1]]
    with pytest.raises(BCDataError, match="differ"):
        train(cfg(tmp_path / "parts", 4, resume=True, lr=1e-4))
    state = tmp_path / "parts" / "resume.pt"
    state.write_bytes(state.read_bytes()[:100])  # a copy cut short
    with pytest.raises(BCDataError, match="resume.pt is not a training state"):
        train(cfg(tmp_path / "parts", 4, resume=True))
    (tmp_path / "parts" / "config.json").write_text("{not json")
    with pytest.raises(BCDataError, match="config.json is not the config.json"):
        train(cfg(tmp_path / "parts", 4, resume=True))


def test_cosine_schedule_decays_within_the_run_and_binds_its_epochs(bc_run, tmp_path):
    from hmer_data.train.bc import BCConfig, lr_at, train
    from hmer_data.train.data import BCDataError

    def cfg(out, epochs, **kw):
        return BCConfig(dataset=bc_run, expert="place", out=out, epochs=epochs, batch_size=64, threads=1, progress=False, **kw)

    c = cfg(tmp_path / "x", 8)
    assert c.lr_schedule == "cosine"  # the default
    rates = [lr_at(c, e) for e in range(1, 9)]
    assert rates[0] == c.lr and all(a > b > 0 for a, b in zip(rates, rates[1:], strict=False))
    assert all(lr_at(cfg(tmp_path / "y", 8, lr_schedule="constant"), e) == 1e-3 for e in range(1, 9))
    # a cosine run's schedule is fixed by its epochs: resuming with more of them is refused
    train(cfg(tmp_path / "cos", 1, lr_schedule="cosine"))
    with pytest.raises(BCDataError, match="lr-schedule"):
        train(cfg(tmp_path / "cos", 2, lr_schedule="cosine", resume=True))


def test_default_epochs_pass_at_most_the_sample_budget_and_resume_as_resolved(bc_run, tmp_path, monkeypatch):
    from hmer_data.train import bc
    from hmer_data.train.bc import EPOCHS, SAMPLE_BUDGET, BCConfig, default_epochs, train

    for n in (1, 1000, 89_901, SAMPLE_BUDGET // EPOCHS, SAMPLE_BUDGET // EPOCHS + 1, 938_521, SAMPLE_BUDGET, 10 * SAMPLE_BUDGET):
        e = default_epochs(n)
        assert 1 <= e <= EPOCHS
        # within the budget, or one epoch over it at most (an epoch is not cut short)
        assert e == 1 or (e - 1) * n < SAMPLE_BUDGET
        assert e == EPOCHS or e * n >= SAMPLE_BUDGET
    # a small budget on a real run: its epochs follow it, are saved resolved, and a resume keeps them
    monkeypatch.setattr(bc, "SAMPLE_BUDGET", 1)
    cfg = BCConfig(dataset=bc_run, expert="place", out=tmp_path / "b", batch_size=64, threads=1, progress=False)
    assert cfg.epochs is None
    summary = train(cfg)
    assert summary["epochs"] == 1
    saved = json.loads((tmp_path / "b" / "config.json").read_text())["config"]
    assert saved["epochs"] == 1
    monkeypatch.setattr(bc, "SAMPLE_BUDGET", 3 * summary["train_frames"])
    again = BCConfig(dataset=bc_run, expert="place", out=tmp_path / "b", batch_size=64, threads=1, progress=False, resume=True)
    assert train(again)["epochs"] == 1  # resolved as when the run started, not under today's budget
    fresh = BCConfig(dataset=bc_run, expert="place", out=tmp_path / "c", batch_size=64, threads=1, progress=False)
    assert train(fresh)["epochs"] == 3


def test_a_step_budget_takes_exactly_its_steps_and_decays_over_them(bc_run, tmp_path):
    """--steps: as many epochs as the steps need, the last cut short; equal budgets on unequal data
    take equal steps; the cosine rate falls every step, from --lr towards 0."""
    import math

    from hmer_data.train.bc import BCConfig, lr_at_step, train
    from hmer_data.train.data import BCDataError

    def cfg(out, **kw):
        return BCConfig(dataset=bc_run, expert="place", out=out, batch_size=64, threads=1, progress=False, **kw)

    whole = train(cfg(tmp_path / "whole", epochs=1))
    per_epoch = whole["gradient_steps"]
    assert per_epoch == math.ceil(whole["train_frames"] / 64)
    s = train(cfg(tmp_path / "steps", steps=per_epoch + 3))
    assert (s["epochs"], s["gradient_steps"]) == (2, per_epoch + 3)
    assert len((tmp_path / "steps" / "metrics.csv").read_text().splitlines()) == 1 + 2
    fewer = train(cfg(tmp_path / "fewer", steps=per_epoch + 3, max_trajectories=2))
    assert fewer["train_frames"] < s["train_frames"] and fewer["gradient_steps"] == per_epoch + 3
    c = cfg(tmp_path / "x", steps=10)
    rates = [lr_at_step(c, i) for i in range(10)]
    assert rates[0] == c.lr and all(a > b > 0 for a, b in zip(rates, rates[1:], strict=False))
    with pytest.raises(BCDataError, match="instead of --epochs"):
        cfg(tmp_path / "y", steps=10, epochs=2)
    with pytest.raises(BCDataError, match="--steps must be positive"):
        cfg(tmp_path / "z", steps=0)


def test_streamed_images_equal_decoded_images(bc_run):
    from hmer_data.train.data import batches

    cached = load_bc_data(bc_run, "pick")
    streamed = load_bc_data(bc_run, "pick", image_cache_gb=0.0)
    assert streamed.inputs[OBS_IMAGE_FRONT].dtype == object
    idx = np.arange(0, len(cached), 7)
    for a, b in zip(batches(cached, idx, 16, None), batches(streamed, idx, 16, None), strict=True):
        assert torch.equal(a[OBS_IMAGE_FRONT], b[OBS_IMAGE_FRONT]) and torch.equal(a[ACTION], b[ACTION])


@pytest.mark.parametrize("kind", POLICY_KINDS)
def test_bc_beats_a_constant_predictor_on_held_out_trajectories(trained, kind):
    """On the validation score (MSE of the mode plus the discrete heads' mean miss rate), against a
    constant: the training mean and, for each discrete head (the manoeuvre's too), one class
    (balanced accuracy 1/K).

    The score rather than the MSE alone: on the small run the held-out picking episode's speeds
    barely vary (a constant's MSE 0.004), while the lift and clamp are what a picker must learn.
    """
    s = json.loads((trained / kind / "summary.json").read_text())
    assert s["val_frames"] > 0
    policy = ExpertPolicy.load(trained / kind / "best")
    sizes = [len(v) for _, v in policy.discrete] + ([len(policy.manoeuvres)] if policy.manoeuvres else [])
    const_score = s["best"]["val_mse_const"] + (np.mean([1.0 - 1.0 / k for k in sizes]) if sizes else 0.0)
    assert s["best"]["val_score"] < const_score, s["best"]
    if policy.manoeuvres:  # the manoeuvre head is scored overall and where the demonstrator's manoeuvre changes
        assert 1.0 / len(policy.manoeuvres) < s["best"]["val_bacc_manoeuvre"] <= 1.0
        assert s["best"]["val_change_frames"] > 0 and 0.0 <= s["best"]["val_bacc_manoeuvre_change"] <= 1.0
    rows = (trained / kind / "metrics.csv").read_text().splitlines()
    assert len(rows) == 1 + s["epochs"]
    for sub in ("best", "last", "deployed"):
        ExpertPolicy.load(trained / kind / sub)
    # The loaders' checkpoint is the one --deploy named before training (the last epoch by default).
    assert s["deploy"] == "last" and s["deployed_epoch"] == s["epochs"] == s["last"]["epoch"]
    assert policy_dir(trained, kind) == trained / kind / "deployed"
    deployed, last = ((trained / kind / d / "model.safetensors").read_bytes() for d in ("deployed", "last"))
    assert deployed == last


def _place_episode(env, skill: LearnedSkill, seed: int, steps: int = 600) -> tuple[float, float]:
    """The place expert's return and the smallest load-to-slot distance [m] from a place reset."""
    obs, info = env.reset(seed=seed, options={"task": "place"})
    skill.reset(None)
    best = env.unwrapped.task.slot_error()[0]
    ret = 0.0
    for _ in range(steps):
        a = skill.act(skill_obs(obs, info))
        if skill.status.done or skill.status.failed:
            break
        obs, _, term, trunc, info = env.step(a)
        ret += info["rewards"][Expert.PLACE.value]
        best = min(best, env.unwrapped.task.slot_error()[0])
        if term or trunc:
            break
    return ret, best


def test_trained_place_expert_beats_an_untrained_one_on_its_sub_task(trained):
    torch.set_num_threads(1)
    env = gym.make("hmer/ForkliftWarehouse-v0")
    try:
        cfg = env.unwrapped.cfg
        learned = LearnedSkill(Expert.PLACE, ExpertPolicy.load(trained / "place" / "best"), cfg)
        torch.manual_seed(0)
        untrained = ExpertPolicy(policy_config("place"))
        untrained.set_normalisation(json.loads((trained / "place" / "best" / "normalization.json").read_text()))
        blind = LearnedSkill(Expert.PLACE, untrained.eval(), cfg)
        seeds = [TUNING.start + 10 + i for i in range(2)]
        r_learned, d_learned = zip(*[_place_episode(env, learned, s) for s in seeds], strict=True)
        r_blind, d_blind = zip(*[_place_episode(env, blind, s) for s in seeds], strict=True)
    finally:
        env.close()
    # Judged by the sub-task's own objective, the place expert's reward. (The closest approach alone
    # says little: the place reset faces the slot, so even driving straight ahead comes close.)
    assert np.mean(r_learned) > np.mean(r_blind), {"return": (r_learned, r_blind), "closest_m": (d_learned, d_blind)}


def test_learned_skills_refuse_the_wrong_policy(trained):
    env = gym.make("hmer/ForkliftWarehouse-v0")
    try:
        with pytest.raises(ValueError, match="cannot act"):
            LearnedSkill(Expert.NAV, ExpertPolicy.load(trained / "place" / "best"), env.unwrapped.cfg)
    finally:
        env.close()


# -- the command line --------------------------------------------------------------------------------------


def _cli(*args: str) -> subprocess.CompletedProcess:
    env = dict(os.environ, MUJOCO_GL="egl", HF_HUB_OFFLINE="1", PYTHONPATH=str(ROOT))
    return subprocess.run([sys.executable, "-m", "hmer_data.train.cli", *args], capture_output=True, text=True, env=env)


def test_train_bc_refuses_a_dataset_lacking_the_experts_features(bc_run, tmp_path):
    # A run folder whose full dataset has no images: a copy of the metadata with the image feature removed.
    import shutil

    run = tmp_path / "run"
    shutil.copytree(bc_run / "full", run / "full")
    info_path = run / "full" / "meta" / "info.json"
    info = json.loads(info_path.read_text())
    del info["features"][OBS_IMAGE_FRONT]
    info_path.write_text(json.dumps(info))
    r = _cli("--dataset", str(run), "--expert", "flat", "--out", str(tmp_path / "out"), "--no-progress")
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "lacks 'observation.images.front'" in lines[0], r.stderr
    assert not (tmp_path / "out").exists()
    with pytest.raises(BCDataError, match="holds no LeRobot dataset"):
        load_bc_data(tmp_path / "nowhere", "nav")


def test_train_bc_refuses_a_non_empty_output(bc_run, tmp_path):
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "mine.txt").write_text("keep me")
    r = _cli("--dataset", str(bc_run), "--expert", "place", "--out", str(tmp_path / "out"), "--epochs", "1", "--no-progress")
    assert r.returncode == 2 and "not empty" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    assert (tmp_path / "out" / "mine.txt").read_text() == "keep me"


def test_refuse_nonempty_keeps_what_is_there(tmp_path):
    from hmer_data.provenance import refuse_nonempty

    refuse_nonempty(tmp_path / "new", force=False)  # absent: fine
    (tmp_path / "empty").mkdir()
    refuse_nonempty(tmp_path / "empty", force=False)
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "mine.txt").write_text("keep me")
    with pytest.raises(FileExistsError, match="not empty"):
        refuse_nonempty(tmp_path / "full", force=False)
    refuse_nonempty(tmp_path / "full", force=True)
    (tmp_path / "a_file").write_text("keep me")
    for force in (False, True):
        with pytest.raises(FileExistsError, match="is a file"):
            refuse_nonempty(tmp_path / "a_file", force=force)
    assert (tmp_path / "a_file").read_text() == "keep me"


def test_a_checkpoint_of_another_record_contract_is_refused_by_name(tmp_path):
    """A navigator trained before its manoeuvres changed reads a one-hot of another length: the
    loader names the folder and the contract instead of failing inside a forward pass."""
    from hmer_data.keys import OBS_PREV_MANOEUVRE
    from hmer_data.policies.policy import policy_config

    ExpertPolicy(policy_config("nav")).save(tmp_path / "now" / "nav" / "deployed", {})
    assert list(load_policy(tmp_path / "now", "nav").manoeuvres) == list(MANOEUVRES[Expert.NAV])
    now = policy_config("nav")
    before_wait = now.manoeuvres[:-1]  # the contract before "wait"
    inputs = [(k, (len(before_wait),) if k == OBS_PREV_MANOEUVRE else s) for k, s in now.inputs]
    old = dataclasses.replace(now, manoeuvres=before_wait, inputs=inputs)
    ExpertPolicy(old).save(tmp_path / "old" / "nav" / "deployed", {})
    with pytest.raises(ValueError, match=r"nav/deployed was trained on another record contract"):
        load_policy(tmp_path / "old", "nav")


def test_bc_interrupted_within_an_epoch_resumes_from_its_save_as_if_never_stopped(bc_run, tmp_path, monkeypatch):
    from safetensors.torch import load_file

    import hmer_data.train.bc as bc

    def cfg(out, **kw):
        return bc.BCConfig(dataset=bc_run, expert="place", out=out, steps=11, batch_size=64, threads=1, progress=False, **kw)

    whole = bc.train(cfg(tmp_path / "whole"))
    per_epoch = whole["gradient_steps"] // (whole["epochs"] - 1) if whole["epochs"] > 1 else 11
    assert whole["epochs"] >= 2 and per_epoch > 2  # saves land inside the epochs, not only at their ends

    real_save, saves = bc._save_state, []

    def save_then_stop(out, state):  # a save within the second epoch, then the process "dies"
        real_save(out, state)
        saves.append(state["partial"] and state["partial"]["steps"])
        if state["partial"] and state["epoch"] == 1 and state["partial"]["steps"] == 2:
            raise KeyboardInterrupt

    monkeypatch.setattr(bc, "_save_state", save_then_stop)
    with pytest.raises(KeyboardInterrupt):
        bc.train(cfg(tmp_path / "parts", save_minutes=1e-9))  # a save after every step
    monkeypatch.undo()
    assert saves[-1] == 2 and torch.load(tmp_path / "parts" / "resume.pt", weights_only=False)["partial"]["steps"] == 2
    again = bc.train(cfg(tmp_path / "parts", resume=True, save_minutes=0))
    assert again["gradient_steps"] == whole["gradient_steps"] == 11
    for d in ("last", "best"):
        a, b = load_file(tmp_path / "whole" / d / "model.safetensors"), load_file(tmp_path / "parts" / d / "model.safetensors")
        assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    rows = [(tmp_path / r / "metrics.csv").read_text().splitlines() for r in ("whole", "parts")]
    # every epoch's training loss, the interrupted one included, is the uninterrupted run's
    assert [r.split(",")[1:3] for r in rows[0]] == [r.split(",")[1:3] for r in rows[1]]
    with pytest.raises(bc.BCDataError, match="save-minutes"):
        cfg(tmp_path / "x", save_minutes=-1)


def test_images_decoded_in_chunks_are_the_frames_decoded_one_by_one():
    import cv2

    from hmer_data.dataset_io import decode_many, decode_png

    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, (7, 84, 84, 3), dtype=np.uint8)
    blobs = np.empty(7, object)
    blobs[:] = [cv2.imencode(".png", cv2.cvtColor(f, cv2.COLOR_RGB2BGR))[1].tobytes() for f in frames]
    for chunk in (1, 3, 7, 100):  # chunks that split the frames unevenly, and one that holds them all
        out = decode_many(blobs, threads=2, chunk=chunk)
        assert out.dtype == np.uint8 and np.array_equal(out, frames) and np.array_equal(out[4], decode_png(blobs[4]))
