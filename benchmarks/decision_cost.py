"""What one decision of each expert costs at a batch of one, as the evaluations and the rollouts make it.

- evaluation: ``LearnedSkill.decide`` (the mode; ``hmer-eval``, the planner's learned experts);
- rollout: ``SampledSkill.decide`` (a sampled action, its log-prob and the critic's value; every
  step of ``hmer-finetune``'s rollouts).

Both on one record of the expert's inputs (random values, the ego state at rest), one torch
thread. The pipelines and the env step are not in these figures (``rollout_breakdown.py`` has
them). ``--baseline-tree`` times another checkout's code in the same run, in alternating
processes, for a before/after of a change on the same host minutes:

    git worktree add /tmp/base HEAD~1
    MUJOCO_GL=egl .venv/bin/python benchmarks/decision_cost.py --checkpoints BC_DIR --baseline-tree /tmp/base

Without ``--checkpoints`` the policies are untrained ones of the default architectures (the cost
of a decision does not depend on the weights).
"""

from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import tyro

EXPERTS = ("nav", "pick", "place")
KINDS = ("evaluation", "rollout")


@dataclass
class Config:
    """Decision cost settings."""

    checkpoints: Path | None = None
    """BC experts (hmer-train-bc outputs) or an hmer-finetune step folder; untrained policies if not given."""
    baseline_tree: Path | None = None
    """Another checkout of this repository whose code is timed in the same run, alternating with this one."""
    rounds: int = 5
    """Processes per tree; the figures are medians over rounds."""
    calls: int = 300
    """Decisions per expert and kind in each round (the picker's image CNN: a third of them)."""
    child: bool = False
    """Internal: measure one round in this process and print it as JSON."""


def measure(cfg: Config) -> dict[str, dict[str, float]]:
    """Seconds per decision, by kind and expert, on the code this process imports."""
    import numpy as np
    import torch

    from hmer_data.envs.forklift_env import EnvConfig
    from hmer_data.finetune.rollout import SampledSkill
    from hmer_data.keys import OBS_PLACE_MEMORY, OBS_STATE, Expert
    from hmer_data.policies.learned import LearnedSkill, load_policy
    from hmer_data.policies.policy import ExpertPolicy, policy_config

    torch.set_num_threads(1)
    rng = np.random.default_rng(0)
    env_cfg = EnvConfig()
    out: dict[str, dict[str, float]] = {k: {} for k in KINDS}
    for e in EXPERTS:
        policy = load_policy(cfg.checkpoints, e) if cfg.checkpoints else ExpertPolicy(policy_config(e)).eval()
        record = {}
        for k, shape in policy.inputs.items():
            if len(shape) == 3:
                record[k] = rng.integers(0, 256, shape, dtype=np.uint8)
            elif k in (OBS_STATE, OBS_PLACE_MEMORY):
                record[k] = np.zeros(shape, np.float32)  # at rest: no sub-task is finished
            else:
                record[k] = rng.standard_normal(shape).astype(np.float32)
        skills = {
            "evaluation": LearnedSkill(Expert(e), policy, env_cfg),
            "rollout": SampledSkill(Expert(e), policy, env_cfg, sample=True),
        }
        n = cfg.calls // 3 if e == "pick" else cfg.calls
        for kind, skill in skills.items():
            for _ in range(20):
                skill.decide(record)
            t = time.perf_counter()
            for _ in range(n):
                skill.decide(record)
            out[kind][e] = (time.perf_counter() - t) / n
    return out


def run_round(cfg: Config, tree: Path | None) -> dict[str, dict[str, float]]:
    args = [sys.executable, str(Path(__file__).resolve()), "--child", "--calls", str(cfg.calls)]
    if cfg.checkpoints:
        args += ["--checkpoints", str(cfg.checkpoints)]
    env = dict(os.environ)
    env.setdefault("MUJOCO_GL", "egl")
    if tree is not None:  # ahead of the installed checkout: the other tree's hmer_data is imported
        env["PYTHONPATH"] = os.pathsep.join([str(tree.resolve()), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    done = subprocess.run(args, env=env, capture_output=True, text=True, check=True)
    return json.loads(done.stdout.strip().splitlines()[-1])


def main(cfg: Config) -> None:
    if cfg.child:
        print(json.dumps(measure(cfg)))
        return
    if cfg.baseline_tree is not None and not (cfg.baseline_tree / "hmer_data").is_dir():
        raise SystemExit(f"--baseline-tree {cfg.baseline_tree} is not a checkout of this repository (no hmer_data/ in it)")
    trees: dict[str, Path | None] = {"this tree": None}
    if cfg.baseline_tree is not None:
        trees["baseline"] = cfg.baseline_tree
    rows: dict[str, dict[str, dict[str, list[float]]]] = {t: {k: {e: [] for e in EXPERTS} for k in KINDS} for t in trees}
    for _ in range(cfg.rounds):
        for name, tree in trees.items():
            r = run_round(cfg, tree)
            for k in KINDS:
                for e in EXPERTS:
                    rows[name][k][e].append(r[k][e])

    def med(t: str, k: str, e: str) -> float:
        return 1e3 * statistics.median(rows[t][k][e])

    print(f"\nms per decision, batch of one, one thread; medians of {cfg.rounds} rounds\n")
    head = "| decision | expert | this tree |" + (" baseline | baseline / this tree |" if len(trees) > 1 else "")
    print(head)
    print("|---|---|---:|" + ("---:|---:|" if len(trees) > 1 else ""))
    for k in KINDS:
        for e in EXPERTS:
            line = f"| {k} | {e} | {med('this tree', k, e):.3f} |"
            if len(trees) > 1:
                ratios = [b / a for a, b in zip(rows["this tree"][k][e], rows["baseline"][k][e], strict=True)]
                line += f" {med('baseline', k, e):.3f} | {statistics.median(ratios):.2f}x |"
            print(line)


if __name__ == "__main__":
    main(tyro.cli(Config))
