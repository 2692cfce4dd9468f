"""Several hmer-finetune runs' training curves on the same axes (the paper's training-dynamics figure).

    hmer-finetune compare --runs FT_HMER FT_HRL --labels HMER HRL --out curves.png

(``python -m hmer_data.finetune.compare`` runs the same command.)

Reads each run's ``evals.csv`` (success, and collisions, on its tuning seeds every ``--eval-every``
steps) and draws success against environment steps, one line per run and task, with the
collision rate dashed beneath. Prints the step at which each run's success peaks (its first
peak, as a reader of the curve would).
"""

from __future__ import annotations

import csv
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
        return [{k: float(v) for k, v in row.items()} for row in csv.DictReader(fh)]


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
    fig, ax = plt.subplots(figsize=(7, 4))
    result = {}
    for i, (run, label) in enumerate(zip(cfg.runs, labels, strict=True)):
        evals = read_evals(run)
        for t in FINETUNE_TASKS:
            if evals and t in evals[0]:
                steps = [r["step"] for r in evals]
                ax.plot(steps, [100 * r[t] for r in evals], marker="o", color=f"C{i}", label=f"{label}: {t} success")
                if f"{t}_collision" in evals[0]:
                    ax.plot(
                        steps, [100 * r[f"{t}_collision"] for r in evals], ls="--", color=f"C{i}", alpha=0.6, label=f"{label}: collisions"
                    )
        result[label] = peaks(evals)
    ax.set_xlabel("environment steps")
    ax.set_ylabel("on tuning seeds [%]")
    ax.set_ylim(-2, 102)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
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
