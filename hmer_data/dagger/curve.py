"""The learning curve of finished hmer-dagger runs on evaluation seeds: every round's experts on their sub-tasks.

    hmer-dagger curve --runs DAGGER_DIR [DAGGER_DIR ...] --episodes 100 --out DIR \
        [--baseline-checkpoints BC_DIR] [--backend local|ray]

(``python -m hmer_data.dagger.curve`` runs the same command.)

``hmer-dagger`` draws its curve on tuning seeds while it runs (that is what a run may look at); this
is the report afterwards, on the evaluation seeds, as ``hmer-eval`` and ``eval.subtasks`` use them.
Each run contributes its own ``--experts`` (two runs may improve different experts side by side),
each round ``k`` evaluated once into ``OUT/<run name>/round-k.json``, so an interrupted report
continues where it stopped. ``OUT/curve.csv`` and ``OUT/curve.png`` hold success (with its Wilson
95% interval) against round and against labelled frames, beside the baseline experts (e.g. BC on
the whole collection) evaluated on the same seeds; ``OUT/config.json`` the resolved settings.

On tuning seeds (``--split tuning``) the report also picks each expert's best round, as
``hmer-dagger`` does on its own few tuning seeds but on as many as ``--episodes`` says, into
``OUT/selected/<expert>`` (``selected.json`` names the run and round): a folder ``hmer-eval
--checkpoints`` takes. Experts no run improves come from the first run's round 0.
"""

from __future__ import annotations

import json
import os
import sys
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from functools import partial
from pathlib import Path
from typing import Any, Literal

from hmer_data.command_line import parse, run_command
from hmer_data.dagger.loop import (
    EXPERT_TASKS,
    SELECTED,
    STATE_FILE,
    _write_json,
    best_rounds,
    beta_of_round,
    curve_rows,
    plot_curve,
    round_dir,
    saved_experts,
    write_selected,
)
from hmer_data.pool import check_backend
from hmer_data.seeds import check_span
from hmer_data.tables import write_csv


@dataclass
class CurveConfig:
    """Every round of finished hmer-dagger runs on evaluation seeds, beside a baseline."""

    runs: tuple[Path, ...]
    """hmer-dagger output folders (each with dagger.json and round-0, round-1, ...)."""
    out: Path
    """Where the per-round results, curve.csv and curve.png go (continued if it exists)."""
    episodes: int = 100
    """Seeds per sub-task."""
    split: Literal["evaluation", "tuning"] = "evaluation"
    baseline_checkpoints: Path | None = None
    """Experts drawn as dashed lines (e.g. BC on the whole collection), on the same seeds."""
    workers: int = max(1, min(2, os.cpu_count() or 1))
    """Processes (or Ray actors) running episodes in parallel."""
    backend: Literal["local", "ray"] = "local"
    """Where the workers run: ``local`` spawns processes here; ``ray`` runs them as Ray actors on the cluster at RAY_ADDRESS
    (``local``: a private instance; unset: a running local cluster, else a new one), as hmer-collect does."""
    progress: bool = True

    def __post_init__(self) -> None:
        check_backend(self.backend)


def _run_experts(run: Path) -> tuple[tuple[str, ...], dict[str, Any]]:
    state = run / STATE_FILE
    if not state.is_file():
        raise FileNotFoundError(f"{run} holds no {STATE_FILE}: not an hmer-dagger output folder")
    cfg = json.loads(state.read_text())["config"]
    return tuple(cfg["experts"]), cfg


def _rounds(run: Path) -> list[int]:
    ks = sorted(int(p.name.split("-")[1]) for p in run.glob("round-*") if (p / "round.json").is_file())
    if not ks:
        raise FileNotFoundError(f"{run} has no finished round")
    return ks


def evaluate(cfg: CurveConfig) -> list[dict[str, Any]]:
    from hmer_data.eval.subtasks import run, summarise
    from hmer_data.provenance import provenance
    from hmer_data.seeds import evaluation_seeds, tuning_seeds

    seeds = (evaluation_seeds if cfg.split == "evaluation" else tuning_seeds)(cfg.episodes)
    cfg.out.mkdir(parents=True, exist_ok=True)
    _write_json(cfg.out / "config.json", provenance({"curve": json.loads(json.dumps(asdict(cfg), default=str))}))

    def once(path: Path, ckpt: Path, tasks: tuple[str, ...]) -> dict[str, Any]:
        if path.is_file():
            doc = json.loads(path.read_text())
            if doc["seeds"] == seeds and tuple(doc["tasks"]) == tasks:
                return doc
        results = run("bc", seeds, str(ckpt), cfg.workers, tasks, cfg.progress, cfg.backend)
        doc = {"checkpoints": str(ckpt), "seeds": seeds, "tasks": list(tasks), "summary": summarise(results), "episodes": results}
        path.parent.mkdir(parents=True, exist_ok=True)
        _write_json(path, doc)
        return doc

    rows: list[dict[str, Any]] = []
    all_tasks: list[str] = []
    sources: dict[str, tuple[Path, int]] = {}
    for r in cfg.runs:
        experts, dcfg = _run_experts(r)
        if overlap := set(experts) & set(sources):
            raise ValueError(f"{r}: {', '.join(sorted(overlap))} improved by an earlier --runs folder too")
        first_row = len(rows)
        tasks = tuple(t for e in experts for t in EXPERT_TASKS[e])
        all_tasks += [t for t in tasks if t not in all_tasks]
        states = []
        for k in _rounds(r):
            data = round_dir(r, k) / "data" / "round.json"
            counts = json.loads(data.read_text()).get("datasets", {}) if data.is_file() else {}
            doc = once(cfg.out / r.name / f"round-{k}.json", round_dir(r, k), tasks)
            states.append({"round": k, "datasets": counts, "eval": {"summary": doc["summary"]}})
        beta_of = partial(beta_of_round, dcfg["beta"], dcfg["beta_decay"])
        rows += [{"run": r.name, **row} for row in curve_rows(experts, beta_of, states)]
        sources.update({e: (r, k) for e, k in best_rounds(rows[first_row:], experts).items()})
    baseline = None
    if cfg.baseline_checkpoints is not None:
        baseline = once(cfg.out / "baseline.json", cfg.baseline_checkpoints, tuple(all_tasks))["summary"]
    write_csv(cfg.out / "curve.csv", rows)
    plot_curve(rows, baseline, cfg.out / "curve.png", split=cfg.split)
    if cfg.split == "tuning":
        for e in saved_experts(round_dir(cfg.runs[0], 0)):
            sources.setdefault(e, (cfg.runs[0], 0))
        write_selected(cfg.out / SELECTED, sources, f"success on {cfg.episodes} tuning seeds per sub-task")
    return rows


PROG = "hmer-dagger curve"


def main(argv: Sequence[str] | None = None) -> int:
    return run_command(PROG, argv, _run)


def _run(args: list[str]) -> None:
    cfg = parse(CurveConfig, args, PROG)
    check_span(cfg.split, 0, cfg.episodes, f"--episodes {cfg.episodes}")  # refused before any run is read
    rows = evaluate(cfg)
    for r in rows:
        print(f"{r['run']} round {r['round']} {r['task']}: {r['success_rate']:.0%} of {r['episodes']}")
    print(f"curve in {cfg.out}/curve.csv and curve.png")


if __name__ == "__main__":
    sys.exit(main())
