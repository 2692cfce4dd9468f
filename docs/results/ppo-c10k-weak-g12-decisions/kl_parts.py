"""Which part of an expert's decision moves the PPO ratio: the continuous Gaussian or the discrete choices.

One rollout of 4,096 steps from CHECKPOINTS (tasks full and pick, 2 sub-environments), then for each
expert the minibatch steps of one PPO update at the full actor learning rate (the defaults), measuring
after every step, on the whole batch, the k3 KL of the continuous part, of the discrete parts
(manoeuvre + discrete actions) and of the joint ratio (what the target-KL stop reads).
Usage: python kl_parts.py CHECKPOINTS OUT.csv [LEARN all|decisions] [ACTOR_LR]
"""

import copy
import csv
import sys
import tempfile
from pathlib import Path

import torch

import hmer_data.envs  # noqa
from hmer_data.finetune.actor import merge
from hmer_data.finetune.ppo import PPOConfig, _minibatch, make_optimizer, ppo_losses
from hmer_data.finetune.run import FinetuneConfig, Learners, _start_actors


def parts(policy, batch):
    with torch.no_grad():
        f = policy.features(batch["obs"]) if "obs" in batch else batch["features"]
        d = policy.distribution_from_features(f)
        g, disc, m = d.log_prob_parts(policy._as_env(batch["actions"]), batch["manoeuvres"])
        dd = sum(disc, torch.zeros_like(g)) + (m if m is not None else 0)
        return g, dd


def k3(lr):
    return float(((lr.exp() - 1) - lr).mean())


ckpt, out_csv = Path(sys.argv[1]), Path(sys.argv[2])
learn = sys.argv[3] if len(sys.argv) > 3 else "all"
actor_lr = float(sys.argv[4]) if len(sys.argv) > 4 else 1e-5
torch.set_num_threads(2)
torch.manual_seed(0)
cfg = FinetuneConfig(
    out=Path(tempfile.mkdtemp()),
    checkpoints=ckpt,
    tasks=("full", "pick"),
    envs=2,
    envs_per_process=2,
    rollout_steps=4096,
    progress=False,
    ppo=PPOConfig(learn=learn, actor_lr=actor_lr),
)
run = Learners.start(cfg, torch.device("cpu"))
with _start_actors(cfg, run.policies) as pool:
    pool.call("start")
    rollout = merge(pool.call("collect", 2048))
rows = []
for e in cfg.experts:
    pol = copy.deepcopy(run.learners[e])
    ref = copy.deepcopy(pol).eval().requires_grad_(False)
    batch = rollout.batch(e, pol, cfg.ppo.gamma, cfg.ppo.gae_lambda, torch.device("cpu"))
    g0, d0 = parts(ref, batch)
    opt = make_optimizer(pol, cfg.ppo)
    gen = torch.Generator().manual_seed(0)
    n = len(batch["returns"])
    step = 0
    for epoch in range(cfg.ppo.epochs):
        perm = torch.randperm(n, generator=gen)
        for i in range(0, n, cfg.ppo.minibatch_size):
            mb = _minibatch(batch, perm[i : i + cfg.ppo.minibatch_size])
            pol.train()
            L = ppo_losses(pol, mb, cfg.ppo, ref)
            loss = L["policy"] - cfg.ppo.entropy_coef * L["entropy"] + cfg.ppo.bc_kl_coef * L["bc_kl"] + cfg.ppo.value_coef * L["value"]
            opt.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(pol.parameters(), cfg.ppo.max_grad_norm)
            opt.step()
            pol.eval()
            step += 1
            g, d = parts(pol, batch)
            rows.append(
                {
                    "expert": e,
                    "step": step,
                    "epoch": epoch,
                    "transitions": n,
                    "kl_continuous": k3(g - g0),
                    "kl_discrete": k3(d - d0),
                    "kl_joint": k3(g + d - g0 - d0),
                }
            )
        r = rows[-1]
        print(e, "epoch", epoch, {k: f"{v:.4g}" for k, v in r.items() if k.startswith("kl")}, flush=True)
with out_csv.open("w", newline="") as fh:
    w = csv.DictWriter(fh, fieldnames=list(rows[0]))
    w.writeheader()
    w.writerows(rows)
