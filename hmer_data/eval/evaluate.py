"""Run methods over the same seeded scenarios and aggregate the metrics of Table II."""

from __future__ import annotations

import logging
import math
import os
from collections import Counter
from collections.abc import Callable, Iterable
from typing import Any

from hmer_data.envs import ENV_ID
from hmer_data.eval.stats import mean_interval, paired_successes, wilson_interval
from hmer_data.planner.runner import EpisodeResult
from hmer_data.pool import map_jobs
from hmer_data.progress import progress as progress_bar

logger = logging.getLogger(__name__)

# Worker state: one env and planner per process, built once.
_worker: dict[str, Any] = {}


def _init_worker(method: str, env_kwargs: dict[str, Any], checkpoints: str | None = None) -> None:
    os.environ.setdefault("MUJOCO_GL", "egl")
    import gymnasium as gym

    import hmer_data.envs  # noqa: F401 - registers the env
    from hmer_data.eval.methods import make_planner

    env = gym.make(ENV_ID, camera=True, **env_kwargs)
    _worker["env"] = env
    _worker["planner"] = make_planner(method, env.unwrapped.cfg, checkpoints)


def _run_one(seed: int, runner: Callable[..., EpisodeResult] | None = None) -> dict[str, Any]:
    from hmer_data.planner.runner import run_episode

    return (runner or run_episode)(_worker["env"], _worker["planner"], seed).to_dict()


def run_method(
    method: str,
    seeds: list[int],
    workers: int,
    env_kwargs: dict[str, Any] | None = None,
    progress: bool = True,
    checkpoints: str | None = None,
    runner: Callable[..., EpisodeResult] | None = None,
    backend: str = "local",
    on_result: Callable[[dict[str, Any]], None] | None = None,
    done: Iterable[EpisodeResult] = (),
) -> list[EpisodeResult]:
    """Episodes of ``method`` on ``seeds`` over ``workers`` workers (``hmer_data.pool``'s ``backend``), in seed order.

    ``runner(env, planner, seed)`` replaces ``run_episode`` (``hmer-eval --rerun`` logs episodes
    with it); it runs every episode in this process. ``on_result(episode)`` sees each episode's
    record as it finishes; the seeds of ``done`` (episodes run before) are not run again, and
    their results are returned with the others.
    """
    env_kwargs = env_kwargs or {}
    wanted = set(seeds)
    results: list[dict[str, Any]] = [r.to_dict() for r in done if r.seed in wanted]
    ran = {r["seed"] for r in results}
    seeds = [s for s in seeds if s not in ran]
    bar = progress_bar(len(seeds) + len(results), desc=method, unit="ep", disable=not progress)
    bar.update(len(results))
    done_ok = sum(bool(r["success"]) for r in results)

    def consume(it: Iterable[dict[str, Any]]) -> None:
        nonlocal done_ok
        for r in it:
            results.append(r)
            if on_result is not None:
                on_result(r)
            done_ok += bool(r["success"])
            bar.update(1)
            bar.set_postfix(success=f"{done_ok / len(results):.1%}")

    if seeds and runner is not None:
        _init_worker(method, env_kwargs, checkpoints)
        consume(_run_one(s, runner) for s in seeds)
    elif seeds:
        consume(map_jobs(_init_worker, (method, env_kwargs, checkpoints), _run_one, seeds, workers, backend))
    bar.close()
    results.sort(key=lambda r: r["seed"])
    return [episode_result(r) for r in results]


def episode_result(record: dict[str, Any]) -> EpisodeResult:
    """An ``EpisodeResult`` from its record (``to_dict``, or a line of ``episodes_<method>.jsonl``)."""
    return EpisodeResult(**{**record, "events": [tuple(e) for e in record["events"]]})


def _ci(lo_hi: tuple[float, float]) -> list[float]:
    return [round(v, 6) if math.isfinite(v) else None for v in lo_hi]  # type: ignore[misc]


def aggregate(results: list[EpisodeResult]) -> dict[str, Any]:
    """Table II metrics with 95% confidence intervals, failures by reason and phase and by first retry, retries."""
    n = len(results)
    succ = sum(r.success for r in results)
    coll = sum(r.collision for r in results)
    cycle = [r.cycle_time_s for r in results if r.success]
    releases = [rel for r in results for rel in r.releases]
    cm = [rel[0] for rel in releases]
    deg = [rel[1] for rel in releases]
    under = sum(c < 2.0 for c in cm)
    ct, ct_lo, ct_hi = mean_interval(cycle)
    pe, pe_lo, pe_hi = mean_interval(cm)
    pd, _, _ = mean_interval(deg)
    retries: Counter = Counter()
    for r in results:
        retries.update(r.retries)
    failed = [r for r in results if not r.success]

    def num(v: float) -> float | None:
        return round(v, 6) if math.isfinite(v) else None

    return {
        "episodes": n,
        "successes": succ,
        "success_rate": succ / n if n else None,
        "success_rate_ci95": _ci(wilson_interval(succ, n)),
        "collisions": coll,
        "collision_rate": coll / n if n else None,
        "collision_rate_ci95": _ci(wilson_interval(coll, n)),
        "mean_cycle_time_s": num(ct),
        "mean_cycle_time_s_ci95": _ci((ct_lo, ct_hi)),
        "releases": len(releases),
        "mean_placement_error_cm": num(pe),
        "mean_placement_error_cm_ci95": _ci((pe_lo, pe_hi)),
        "mean_placement_error_deg": num(pd),
        "share_releases_under_2cm": under / len(releases) if releases else None,
        "share_releases_under_2cm_ci95": _ci(wilson_interval(under, len(releases))) if releases else [None, None],
        "failures_by_reason": dict(Counter(r.failure_reason for r in failed).most_common()),
        "failures_by_phase": dict(Counter(r.failure_phase for r in failed).most_common()),
        "failures_by_reason_and_phase": dict(Counter(f"{r.failure_reason}@{r.failure_phase}" for r in failed).most_common()),
        "failures_by_skill_failure": dict(Counter(r.skill_failure or "-" for r in failed).most_common()),
        # What started each failure: its first recovery, or where it ended when the planner never recovered.
        "failures_by_first_retry": dict(
            Counter(r.first_retry or f"none:{r.failure_reason}@{r.failure_phase}" for r in failed).most_common()
        ),
        "retries": dict(retries.most_common()),
        "episodes_with_retries": sum(bool(r.retries) for r in results),
        "successes_after_retries": sum(bool(r.retries) and r.success for r in results),
        "mean_steps": sum(r.steps for r in results) / n if n else None,
    }


def paired_comparison(a: list[EpisodeResult], b: list[EpisodeResult]) -> dict[str, Any]:
    """McNemar's exact test on success over the same scenarios (seeds must match)."""
    sa = {r.seed: r.success for r in a}
    sb = {r.seed: r.success for r in b}
    if set(sa) != set(sb):
        raise ValueError("paired comparison needs the same scenarios for both methods")
    return paired_successes(sa, sb)


def fixed_by_second(a: list[EpisodeResult], b: list[EpisodeResult]) -> dict[str, int]:
    """For scenarios the first method failed and the second solved: the first's failure reasons."""
    sb = {r.seed: r for r in b}
    return dict(
        Counter(
            f"{r.failure_reason}@{r.failure_phase}({r.skill_failure or '-'})" for r in a if not r.success and sb[r.seed].success
        ).most_common()
    )
