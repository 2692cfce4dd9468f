"""Several hmer-finetune runs' training curves on the same axes (the paper's training-dynamics figure).

    hmer-finetune compare --runs FT_HMER FT_HRL --labels HMER HRL --out curves.png

(``python -m hmer_data.finetune.compare`` runs the same command.)

Reads each run's ``evals.csv`` (what its evaluations measured on tuning seeds every ``--eval-every``
steps) and draws four panels against environment steps, one line per run: success (per task),
collisions, cycle time and placement error (the full task's where the run evaluates it, else the
sub-task's). A panel leaves out a run whose evaluations did not record its measure (runs from
before cycle times were recorded). Prints the step at which each run's success peaks (its first
peak, as a reader of the curve would).
"""

from __future__ import annotations

import csv
import math
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from hmer_data.command_line import parse, run_command
from hmer_data.finetune.rollout import FINETUNE_TASKS


@dataclass
class CompareConfig:
    """hmer-finetune runs whose curves share one figure."""

    runs: tuple[Path, ...]
    """hmer-finetune output folders (each with evals.csv)."""
    out: Path
    """The figure (.png)."""
    labels: tuple[str, ...] = ()
    """A name per run (default: the folders' names)."""


def read_evals(run: Path) -> list[dict[str, float]]:
    f = run / "evals.csv"
    if not f.is_file():
        raise FileNotFoundError(f"{run} holds no evals.csv: not an hmer-finetune output folder")
    with f.open() as fh:
        # An empty cell: a measure a row's evaluation did not record (a run resumed on newer code).
        return [{k: float(v) if v != "" else math.nan for k, v in row.items()} for row in csv.DictReader(fh)]


def peaks(evals: list[dict[str, float]]) -> dict[str, tuple[int, float]]:
    """Per task: (step, success) of the first evaluation with the run's best success."""
    out = {}
    for t in FINETUNE_TASKS:
        if evals and t in evals[0]:
            best = max(r[t] for r in evals)
            first = next(r for r in evals if r[t] == best)
            out[t] = (int(first["step"]), best)
    return out


def compare(cfg: CompareConfig) -> dict[str, dict[str, tuple[int, float]]]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels = list(cfg.labels) or [r.name for r in cfg.runs]
    if len(labels) != len(cfg.runs):
        raise ValueError(f"--labels: {len(labels)} names for {len(cfg.runs)} runs")
    fig, axes = plt.subplots(2, 2, figsize=(11, 7), sharex=True)
    panels = {
        "success": (axes[0, 0], "success on tuning seeds [%]"),
        "collision": (axes[0, 1], "collisions [%]"),
        "cycle_time_s": (axes[1, 0], "cycle time over successes [s]"),
        "placement_cm": (axes[1, 1], "placement error [cm]"),
    }
    result = {}
    for i, (run, label) in enumerate(zip(cfg.runs, labels, strict=True)):
        evals = read_evals(run)
        tasks = [t for t in FINETUNE_TASKS if evals and t in evals[0]]
        steps = [r["step"] for r in evals]
        for j, t in enumerate(tasks):
            style = {"color": f"C{i}", "marker": "o", "ls": ("-", "--", ":", "-.")[j % 4]}
            name = label if len(tasks) == 1 else f"{label}: {t}"
            panels["success"][0].plot(steps, [100 * r[t] for r in evals], label=name, **style)
            if f"{t}_collision" in evals[0]:
                panels["collision"][0].plot(steps, [100 * r[f"{t}_collision"] for r in evals], label=name, **style)
        for measure in ("cycle_time_s", "placement_cm"):
            key = next((f"{t}_{measure}" for t in ("full", "place") if evals and f"{t}_{measure}" in evals[0]), None)
            if key is not None and any(math.isfinite(r[key]) for r in evals):
                panels[measure][0].plot(steps, [r[key] for r in evals], marker="o", color=f"C{i}", label=f"{label}: {key.split('_')[0]}")
        result[label] = peaks(evals)
    for key, (ax, ylabel) in panels.items():
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
        if key in ("success", "collision"):
            ax.set_ylim(-2, 102)
        if ax.has_data():
            ax.legend(fontsize=7)
        else:
            ax.text(0.5, 0.5, "not recorded by these runs", ha="center", va="center", transform=ax.transAxes, color="0.5")
    for ax in axes[1]:
        ax.set_xlabel("environment steps")
    fig.tight_layout()
    cfg.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(cfg.out, dpi=120)
    plt.close(fig)
    return result


PROG = "hmer-finetune compare"


def main(argv: Sequence[str] | None = None) -> int:
    return run_command(PROG, argv, _run)


def _run(args: list[str]) -> None:
    cfg = parse(CompareConfig, args, PROG)
    result = compare(cfg)
    for label, ps in result.items():
        for t, (step, s) in ps.items():
            print(f"{label} {t}: peaks at {s:.0%} first reached at step {step:,}")
    print(f"figure: {cfg.out}")


if __name__ == "__main__":
    sys.exit(main())
