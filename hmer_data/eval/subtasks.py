"""``hmer-eval subtasks``: each expert alone on its sub-task resets, rule-based against BC, on the same seeds.

    hmer-eval subtasks --checkpoints DIR --episodes 50 [--split evaluation] [--backend local|ray] [--out DIR]

(``python -m hmer_data.eval.subtasks`` runs the same command.)

A sub-task reset (``env.reset(seed, options={"task": ...})``) starts the truck where the planner
would hand over to that expert: ``nav`` far from the pick zone with the goal its approach pose,
``pick`` near the approach pose facing the load, ``place`` loaded in front of the slot. ``transport``
is the navigation expert with the load on board: the full task runs under the rule-based planner
until it hands over to ``nav_to_slot``, then the method's navigation expert drives to the slot
approach pose.

The env's parametric ``pick`` and ``place`` resets spread over a box around the approach poses,
at rest; the states the planner actually hands over in are narrower and not quite at rest (the
navigator stops within its tolerance of the approach pose, still turning slowly as it settles).
A picker can score high on the resets and fail after a real hand-over, so half of the ``pick`` and
``place`` episodes start from a hand-over: on odd seeds the rule-based planner runs the full task
until it enters ``pick`` (or ``place``), as for ``transport`` (``starts_at_handover``). Each
episode records its ``start``, and the summary gives the success of each start as well.

An episode succeeds when the expert reaches its sub-goal without a collision:

- nav: the skill says it is done and the truck is within 0.3 m and 6 degrees of the goal pose;
- transport: the same, with the load still lifted and clamped (a load set down is ``dropped``);
- pick: the load is lifted and clamped (stage ``carrying``);
- place: the env's own success (the load released in the slot within tolerance).

Writes ``subtasks.json`` (the summary, and every episode's seed and outcome), ``table.md`` (success
rate with Wilson 95% interval, collisions, mean steps, how the skill ended) and the resolved
``config.json`` into ``--out``, and prints the table.
"""

from __future__ import annotations

import json
import math
import os
import sys
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Literal

from hmer_data.command_line import parse, run_command
from hmer_data.envs import ENV_ID
from hmer_data.eval.stats import wilson_interval
from hmer_data.pool import check_backend, map_jobs
from hmer_data.progress import progress
from hmer_data.provenance import provenance, refuse_nonempty
from hmer_data.seeds import check_span, evaluation_seeds, tuning_seeds

EXPERT_SUBTASKS = ("nav", "transport", "pick", "place")
EXPERT_OF_SUBTASK = {"nav": "nav", "transport": "nav", "pick": "pick", "place": "place"}  # the expert each sub-task tests
GOAL_OF = {"nav": "pick_approach", "transport": "slot_approach", "pick": None, "place": None}
MAX_STEPS = {"nav": 900, "transport": 900, "pick": 900, "place": 900}
HANDOVER_STEPS = 2400  # the rule-based planner's budget to reach nav_to_slot in a transport episode

_w: dict[str, Any] = {}


def _init(method: str, checkpoints: str | None, experts: tuple[str, ...] = ("nav", "pick", "place"), perturb: tuple[str, ...] = ()) -> None:
    os.environ.setdefault("MUJOCO_GL", "egl")
    import gymnasium as gym

    import hmer_data.envs  # noqa: F401
    from hmer_data.envs.perturb import parse_levels, perturbation
    from hmer_data.eval.methods import make_planner
    from hmer_data.planner.rule_based import rule_based_skills

    p = perturbation(parse_levels(perturb))
    env = gym.make(ENV_ID, camera=True, **({"perturb": p} if p.active else {}))
    cfg = env.unwrapped.cfg
    _w["handover"] = make_planner("rule-based-fsm", cfg)  # brings the load to the transport start
    if method == "rule-based":
        skills = rule_based_skills(cfg)
    else:
        import torch

        from hmer_data.keys import Expert
        from hmer_data.policies.learned import LearnedSkill, load_policy

        torch.set_num_threads(1)
        # Only the experts the sub-tasks test: a navigator can be evaluated before a picker is trained.
        skills = {Expert(e): LearnedSkill(Expert(e), load_policy(checkpoints, e), cfg) for e in experts}  # type: ignore[arg-type]
    _w.update(env=env, skills=skills)


def _episode(args: tuple[str, int]) -> dict[str, Any]:
    task, seed = args
    env, skill = _w["env"], _w["skills"][EXPERT_OF_SUBTASK[task]]
    obs, info = start_subtask(env, task, seed, _w["handover"])
    if obs is None:
        return {"task": task, "seed": seed, "start": "handover", "success": False, "collision": False, "steps": 0, "return": 0.0,
                "releases": [], "skill_status": "no_handover", "failure_reason": info.get("failure_reason", "")}  # fmt: skip
    info, steps, ret = run_subtask(env, skill, task, obs, info)
    # ``return``: the expert's own reward summed over the episode (what PPO maximises, undiscounted);
    # ``releases``: [cm, deg] of each set-down in the slot (the env's ``placement_errors``).
    outcome = subtask_outcome(task, skill.status, info)
    start = "handover" if starts_at_handover(task, seed) else "reset"
    return {
        "task": task,
        "seed": seed,
        "start": start,
        **outcome,
        "steps": steps,
        "return": ret,
        "releases": env.unwrapped.placement_errors,
    }


def run_subtask(env, skill, task: str, obs: dict[str, Any], info: dict[str, Any]) -> tuple[dict[str, Any], int, float]:
    """Run ``skill`` alone from a sub-task's start (``start_subtask``) until it is done, gives up, the env ends or ``MAX_STEPS``.

    Returns the last ``info``, the steps taken and the expert's own reward summed over them.
    """
    from hmer_data.planner.runner import skill_obs

    skill.reset(subtask_goal(task, info))
    steps, ret = 0, 0.0
    for _ in range(MAX_STEPS[task]):
        a = skill.act(skill_obs(obs, info))
        if skill.status.done or skill.status.failed:
            break
        obs, _, term, trunc, info = env.step(a)
        steps += 1
        ret += float(info["rewards"][EXPERT_OF_SUBTASK[task]])
        if term or trunc:
            break
    return info, steps, ret


def subtask_goal(task: str, info: dict[str, Any]):
    """The goal pose a sub-task's expert is reset with (None for pick and place)."""
    goal = GOAL_OF[task]
    return tuple(info["targets"][goal]) if goal else None


# The planner state whose entry a hand-over start waits for.
HANDOVER_STATE = {"transport": "nav_to_slot", "pick": "pick", "place": "place"}


def starts_at_handover(task: str, seed: int) -> bool:
    """Whether an episode of ``task`` on ``seed`` starts from the rule-based planner's hand-over (module docstring)."""
    return task == "transport" or (task in ("pick", "place") and seed % 2 == 1)


def start_subtask(env, task: str, seed: int, handover_planner):
    """Reset ``env`` to a sub-task's start; ``(obs, info)``, or ``(None, info)`` when a hand-over is never reached.

    ``handover_planner`` is a rule-based planner (``eval.methods.make_planner("rule-based-fsm", cfg)``):
    it runs the full task to the hand-over (``starts_at_handover``).
    """
    if starts_at_handover(task, seed):
        obs, info = _handover(env, seed, handover_planner, HANDOVER_STATE[task])
    else:
        obs, info = env.reset(seed=seed, options={"task": task})
    env.unwrapped.request_camera(task == "pick")
    return obs, info


def subtask_outcome(task: str, status, info: dict[str, Any]) -> dict[str, Any]:
    """Success, collision and how the skill ended, after an episode of ``task`` (see the module's doc)."""
    from hmer_data.keys import Stage

    collision = bool(info.get("collision", False))
    label = "done" if status.done else (status.reason or "running")
    if task in ("nav", "transport"):
        x, y, yaw = info["privileged"]["base_pose"]
        gx, gy, gyaw = info["targets"][GOAL_OF[task]]
        near = math.hypot(x - gx, y - gy) < 0.3 and abs(math.remainder(yaw - gyaw, 2 * math.pi)) < math.radians(6)
        success = status.done and near
        if task == "transport":
            loaded = info["stage"] == Stage.CARRYING.value and info["predicates"]["clamp"]
            success = success and loaded
            label = label if loaded else "dropped"
    elif task == "pick":
        success = info["stage"] == Stage.CARRYING.value and info["predicates"]["clamp"]
    else:
        success = bool(info.get("is_success", False))
    return {
        "success": bool(success and not collision),
        "collision": collision,
        "skill_status": label,
        "failure_reason": info.get("failure_reason", ""),
    }


def _handover(env, seed: int, planner, state: str):
    """Run the full task under the rule-based planner until it enters ``state``; (None, info) if it never does."""
    from hmer_data.planner.fsm import FsmState
    from hmer_data.planner.runner import skill_obs

    obs, info = env.reset(seed=seed)
    planner.reset(info)
    for _ in range(HANDOVER_STEPS):
        env.unwrapped.request_camera(planner.wants_camera)
        action, expert = planner.act(skill_obs(obs, info), info)
        if planner.state == FsmState(state):
            return obs, info
        if expert is None:
            break
        obs, _, term, trunc, info = env.step(action)
        if term or trunc:
            break
    return None, info


def _close() -> None:
    _w.pop("env").close()


def run(
    method: str,
    seeds: list[int],
    checkpoints: str | None,
    workers: int,
    tasks: tuple[str, ...] = EXPERT_SUBTASKS,
    show_progress: bool = True,
    backend: str = "local",
    perturb: tuple[str, ...] = (),
) -> list[dict]:
    """Every episode of ``method`` on ``tasks`` x ``seeds`` over ``workers`` workers (``hmer_data.pool``'s ``backend``), sorted."""
    jobs = [(t, s) for t in tasks for s in seeds]
    experts = tuple(sorted({EXPERT_OF_SUBTASK[t] for t in tasks}))
    bar = progress(len(jobs), desc=f"{method} sub-tasks", unit="ep", disable=not show_progress)
    out = []
    for r in map_jobs(_init, (method, checkpoints, experts, tuple(perturb)), _episode, jobs, workers, backend, teardown=_close):
        out.append(r)
        bar.update(1)
    bar.close()
    return sorted(out, key=lambda r: (r["task"], r["seed"]))


def summarise(results: list[dict]) -> dict[str, dict[str, Any]]:
    out = {}
    for task in EXPERT_SUBTASKS:
        rs = [r for r in results if r["task"] == task]
        if not rs:
            continue
        k = sum(r["success"] for r in rs)
        out[task] = {
            "episodes": len(rs),
            "success_rate": k / len(rs),
            "success_ci95": list(wilson_interval(k, len(rs))),
            "collision_rate": sum(r["collision"] for r in rs) / len(rs),
            "mean_steps": sum(r["steps"] for r in rs) / len(rs),
            "outcomes": {s: sum(r["skill_status"] == s for r in rs) for s in sorted({r["skill_status"] for r in rs})},
            "by_start": {
                start: {"episodes": len(sel), "success_rate": sum(r["success"] for r in sel) / len(sel)}
                for start in ("reset", "handover")
                if (sel := [r for r in rs if r.get("start", "reset") == start])
            },
        }
    return out


@dataclass
class SubtaskConfig:
    """Each expert alone on its sub-task resets: rule-based against BC, on the same seeds."""

    checkpoints: Path | None = None
    """Folder of hmer-train-bc outputs, DIR/{nav,pick,place}/deployed (needed for method bc)."""
    episodes: int = 50
    """Seeds per sub-task and method."""
    split: Literal["evaluation", "tuning"] = "evaluation"
    """Which shipped scenario list the seeds come from."""
    workers: int = max(1, min(2, os.cpu_count() or 1))
    """Processes (or Ray actors) running episodes in parallel."""
    backend: Literal["local", "ray"] = "local"
    """Where the workers run: ``local`` spawns processes here; ``ray`` runs them as Ray actors on the cluster at RAY_ADDRESS
    (``local``: a private instance; unset: a running local cluster, else a new one), as hmer-collect does."""
    methods: tuple[Literal["rule-based", "bc"], ...] = ("rule-based", "bc")
    """Which experts: the rule-based skills, the BC policies, or both."""
    tasks: tuple[Literal["nav", "transport", "pick", "place"], ...] = EXPERT_SUBTASKS
    """Which sub-tasks."""
    out: Path = Path("reports/subtasks")
    """Output folder; refused if it exists and is not empty, unless --force."""
    force: bool = False
    """Allow writing into a non-empty output folder (files with the same names are replaced)."""
    perturb: tuple[str, ...] = ()
    """Conditions beyond training, as hmer-eval's --perturb (AXIS=LEVEL, or moderate). The rule-based hand-over
    to a transport, pick or place start runs in the same perturbed world; one that fails is `no_handover`."""
    progress: bool = True
    """Show a progress bar (a line every 30 s where the output is not a terminal)."""

    def __post_init__(self) -> None:
        from hmer_data.envs.perturb import parse_levels

        parse_levels(self.perturb)  # an unknown axis or level is refused before anything runs
        if self.episodes <= 0:
            raise ValueError("--episodes must be positive")
        check_span(self.split, 0, self.episodes, f"--episodes {self.episodes}")
        if self.workers <= 0:
            raise ValueError("--workers must be positive")
        check_backend(self.backend)
        if not self.methods or len(set(self.methods)) != len(self.methods):
            raise ValueError("--methods: one or more, each once")
        if not self.tasks or len(set(self.tasks)) != len(self.tasks):
            raise ValueError("--tasks: one or more, each once")
        if "bc" in self.methods:
            if self.checkpoints is None:
                raise ValueError("method bc needs --checkpoints (a folder of hmer-train-bc outputs)")
            from hmer_data.policies.learned import policy_dir

            # Checked here: a policy missing inside a worker process would only surface there.
            for kind in sorted({EXPERT_OF_SUBTASK[t] for t in self.tasks}):
                try:
                    policy_dir(self.checkpoints, kind)
                except FileNotFoundError as e:
                    raise ValueError(str(e)) from None


def table_markdown(summary: dict[str, dict[str, dict[str, Any]]], methods: tuple[str, ...], tasks: tuple[str, ...]) -> str:
    lines = [
        "| expert | method | success | 95% CI | by start | collisions | mean steps | how the skill ended |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for task in tasks:
        for m in methods:
            s = summary[m][task]
            lo, hi = s["success_ci95"]
            starts = ", ".join(f"{k} {v['success_rate']:.0%} of {v['episodes']}" for k, v in s["by_start"].items())
            lines.append(
                f"| {task} | {m} | {s['success_rate']:.1%} | [{lo:.1%}, {hi:.1%}] | {starts} | {s['collision_rate']:.1%} | "
                f"{s['mean_steps']:.0f} | {', '.join(f'{k} {v}' for k, v in s['outcomes'].items())} |"
            )
    return "\n".join(lines) + "\n"


def evaluate_subtasks(cfg: SubtaskConfig) -> dict[str, Any]:
    """Run every method on every sub-task and write the outputs; returns the summary per method."""
    out = cfg.out
    refuse_nonempty(out, cfg.force)
    out.mkdir(parents=True, exist_ok=True)
    seeds = (evaluation_seeds if cfg.split == "evaluation" else tuning_seeds)(cfg.episodes)
    (out / "config.json").write_text(
        json.dumps({"config": asdict(cfg), "seeds": [seeds[0], seeds[-1]], "provenance": provenance()}, indent=2, default=str)
    )
    ckpt = None if cfg.checkpoints is None else str(cfg.checkpoints)
    results = {
        m: run(m, seeds, ckpt, cfg.workers, cfg.tasks, show_progress=cfg.progress, backend=cfg.backend, perturb=cfg.perturb)
        for m in cfg.methods
    }
    summary = {m: summarise(rs) for m, rs in results.items()}
    doc = {"split": cfg.split, "episodes": cfg.episodes, "perturb": list(cfg.perturb), "summary": summary, "results": results}
    (out / "subtasks.json").write_text(json.dumps(doc, indent=2))
    perturbed = f", perturbed: {' '.join(cfg.perturb)}" if cfg.perturb else ""
    table = f"Sub-task resets, {cfg.episodes} {cfg.split} seeds each{perturbed}\n\n" + table_markdown(summary, cfg.methods, cfg.tasks)
    (out / "table.md").write_text(table)
    print(f"\n{table}")
    return doc


PROG = "hmer-eval subtasks"


def main(argv: Sequence[str] | None = None) -> int:
    return run_command(PROG, argv, lambda args: evaluate_subtasks(parse(SubtaskConfig, args, PROG)))


if __name__ == "__main__":
    sys.exit(main())
