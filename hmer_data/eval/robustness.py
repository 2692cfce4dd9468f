"""``hmer-eval robustness``: methods across perturbation axes and levels, on the same scenarios.

    hmer-eval robustness --method rule-based-fsm hbc --checkpoints BC_DIR --episodes 100 --out DIR [--resume]

(``python -m hmer_data.eval.robustness`` runs the same command.)

Each cell is one ``hmer-eval`` run of every method on the same evaluation scenarios: ``v0`` (no
perturbation), every ``AXIS=LEVEL`` of ``--axes`` x ``--levels`` (``hmer_data.envs.perturb``) and
``moderate`` (every axis at level 1 at once), written to ``DIR/cells/<cell>/``. A cell is finished
when its ``metrics.json`` is written; ``--resume`` runs only the cells not finished, so a sweep of
hours can span several sittings. Then ``DIR/robustness.json`` (each cell's success with its Wilson
interval, its drop from ``v0`` paired by scenario with the exact McNemar p, and the methods paired
with each other), ``DIR/robustness.md`` (the same as tables, and per axis the method that degrades
least) and ``DIR/robustness.png`` (success against level, an axis per panel, a line per method).
"""

from __future__ import annotations

import contextlib
import io
import json
import math
import sys
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Literal

from hmer_data.command_line import parse, run_command
from hmer_data.envs.perturb import AXES, LEVELS, MODERATE
from hmer_data.eval.stats import paired_successes, wilson_interval
from hmer_data.progress import progress
from hmer_data.provenance import changed_settings, provenance, refuse_nonempty

V0 = "v0"
CELLS = "cells"
RESUMABLE_CHANGES = ("axes", "levels", "moderate", "workers", "backend", "resume", "force", "progress")
"""Settings a resumed sweep may change: they choose which cells run and how, not what a cell is."""


@dataclass
class RobustnessConfig:
    """Methods across perturbation axes and levels: one hmer-eval run per cell, on the same scenarios."""

    method: list[str] = field(default_factory=lambda: ["rule-based-fsm"])
    """The methods, as hmer-eval's --method."""
    checkpoints: Path | None = None
    """The learned methods' experts, as hmer-eval's --checkpoints."""
    checkpoints_of: dict[str, Path] = field(default_factory=dict)
    """Per-method folders overriding --checkpoints, as hmer-eval's."""
    axes: list[str] = field(default_factory=lambda: list(AXES))
    """The axes to sweep (all by default)."""
    levels: list[int] = field(default_factory=lambda: list(LEVELS))
    """The levels of each axis."""
    moderate: bool = True
    """Also the combined setting: every axis at level 1 at once."""
    episodes: int = 100
    """Scenarios per method and cell."""
    seed: int = 0
    """Offset into the scenario list, as hmer-eval's."""
    split: Literal["evaluation", "tuning"] = "evaluation"
    workers: int = 2
    backend: Literal["local", "ray"] = "local"
    out: Path = Path("reports/robustness")
    resume: bool = False
    """Run only the cells without a metrics.json in --out, then summarise them all."""
    force: bool = False
    """Allow a non-empty --out without --resume (its cells are run again)."""
    progress: bool = True

    def cells(self) -> list[tuple[str, list[str]]]:
        """(name, hmer-eval --perturb) of every cell, ``v0`` first."""
        out = [(V0, [])]
        out += [(f"{a}={lv}", [f"{a}={lv}"]) for a in self.axes for lv in self.levels]
        if self.moderate:
            out.append((MODERATE, [MODERATE]))
        return out

    def eval_config(self, cell: str, perturb: list[str], resume: bool = False):
        from hmer_data.eval.cli import EvalConfig

        return EvalConfig(
            method=list(self.method),
            checkpoints=self.checkpoints,
            checkpoints_of=dict(self.checkpoints_of),
            episodes=self.episodes,
            seed=self.seed,
            split=self.split,
            out=self.out / CELLS / cell_folder(cell),
            workers=self.workers,
            backend=self.backend,
            force=True,
            resume=resume,
            progress=False,
            perturb=perturb,
        )

    def __post_init__(self) -> None:
        unknown = [a for a in self.axes if a not in AXES]
        if unknown:
            raise ValueError(f"unknown axes {unknown}; axes: {', '.join(AXES)}")
        if not self.levels or any(lv not in LEVELS for lv in self.levels) or len(set(self.levels)) != len(self.levels):
            raise ValueError(f"--levels: distinct levels among {', '.join(map(str, LEVELS))}")
        if len(set(self.axes)) != len(self.axes):
            raise ValueError("each axis once")
        self.eval_config(V0, [])  # hmer-eval's own checks of methods, checkpoints, seeds, workers


def cell_folder(cell: str) -> str:
    return cell.replace("=", "-")


def _episodes(folder: Path, method: str) -> list[dict[str, Any]]:
    path = folder / f"episodes_{method}.jsonl"
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def summarise(cfg: RobustnessConfig) -> dict[str, Any]:
    """Every cell's figures per method, its drop from v0 paired by scenario, and the methods paired."""
    cells: dict[str, Any] = {}
    base = {m: {e["seed"]: bool(e["success"]) for e in _episodes(cfg.out / CELLS / V0, m)} for m in cfg.method}
    for cell, _ in cfg.cells():
        folder = cfg.out / CELLS / cell_folder(cell)
        row: dict[str, Any] = {"methods": {}, "paired": []}
        succ: dict[str, dict[int, bool]] = {}
        for m in cfg.method:
            eps = _episodes(folder, m)
            succ[m] = {e["seed"]: bool(e["success"]) for e in eps}
            k, n = sum(succ[m].values()), len(eps)
            drop = paired_successes(base[m], succ[m])
            row["methods"][m] = {
                "episodes": n,
                "success_rate": k / n,
                "success_rate_ci95": list(wilson_interval(k, n)),
                "collision_rate": sum(bool(e["collision"]) for e in eps) / n,
                "drop_from_v0": round(base_rate(base[m]) - k / n, 12) + 0.0,  # no -0.0, no rounding noise in the ranking
                "v0_only": drop["only_first"],
                "here_only": drop["only_second"],
                "mcnemar_p_vs_v0": drop["mcnemar_p"],
            }
        for i, a in enumerate(cfg.method):
            for b in cfg.method[i + 1 :]:
                p = paired_successes(succ[a], succ[b])
                row["paired"].append(
                    {"first": a, "second": b, "only_first": p["only_first"], "only_second": p["only_second"], "mcnemar_p": p["mcnemar_p"]}
                )
        cells[cell] = row
    per_axis = {}
    for axis in cfg.axes:
        drops = {
            m: round(sum(cells[f"{axis}={lv}"]["methods"][m]["drop_from_v0"] for lv in cfg.levels) / len(cfg.levels), 12) + 0.0
            for m in cfg.method
        }
        per_axis[axis] = {"mean_drop": drops, "degrades_least": min(drops, key=lambda m: (drops[m], cfg.method.index(m)))}
    return {"methods": cfg.method, "episodes": cfg.episodes, "levels": cfg.levels, "cells": cells, "axes": per_axis}


def base_rate(s: dict[int, bool]) -> float:
    return sum(s.values()) / len(s) if s else math.nan


def _pct(v: float) -> str:
    return f"{100 * v:.1f}%"


def table_markdown(summary: dict[str, Any]) -> str:
    methods = summary["methods"]
    lines = [
        f"Success on {summary['episodes']} scenarios per cell, 95% Wilson intervals; in brackets after it the drop from v0 "
        "(paired by scenario, exact McNemar p).",
        "",
        "| cell | " + " | ".join(methods) + " |",
        "|---|" + "---|" * len(methods),
    ]
    for cell, row in summary["cells"].items():
        parts = []
        for m in methods:
            r = row["methods"][m]
            lo, hi = r["success_rate_ci95"]
            s = f"{_pct(r['success_rate'])} [{100 * lo:.1f}, {100 * hi:.1f}]"
            if cell != V0:
                s += f" ({0.0 - 100 * r['drop_from_v0']:+.1f}, p = {r['mcnemar_p_vs_v0']:.2g})"
            parts.append(s)
        lines.append(f"| {cell} | " + " | ".join(parts) + " |")
    if len(methods) > 1:
        lines += ["", "| axis | mean drop over its levels, points | degrades least |", "|---|---|---|"]
        for axis, a in summary["axes"].items():
            drops = ", ".join(f"{m} {100 * d:.1f}" for m, d in a["mean_drop"].items())
            lines.append(f"| {axis} | {drops} | {a['degrades_least']} |")
    return "\n".join(lines) + "\n"


def plot(summary: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    axes = list(summary["axes"])
    panels = [*axes, MODERATE] if MODERATE in summary["cells"] else axes
    cols = 4
    rows = max(1, math.ceil(len(panels) / cols))
    fig, grid = plt.subplots(rows, cols, figsize=(3.2 * cols, 2.6 * rows), sharey=True, squeeze=False)
    levels = [0, *summary["levels"]]
    for i, panel in enumerate(panels):
        ax = grid[i // cols][i % cols]
        for m in summary["methods"]:
            names = [V0] + ([f"{panel}={lv}" for lv in summary["levels"]] if panel != MODERATE else [MODERATE])
            xs = levels if panel != MODERATE else [0, 1]
            rs = [summary["cells"][c]["methods"][m] for c in names]
            y = [100 * r["success_rate"] for r in rs]
            err = [  # Wilson bounds can sit a rounding error inside the point at 0% and 100%
                [max(0.0, y[j] - 100 * r["success_rate_ci95"][0]) for j, r in enumerate(rs)],
                [max(0.0, 100 * r["success_rate_ci95"][1] - y[j]) for j, r in enumerate(rs)],
            ]
            ax.errorbar(xs, y, yerr=err, marker="o", capsize=3, label=m)
        ax.set_title(panel, fontsize=9)
        ax.set_xticks(levels if panel != MODERATE else [0, 1])
        if panel == MODERATE:
            ax.set_xticklabels([V0, "every axis at 1"])
        ax.set_ylim(0, 102)
        ax.grid(alpha=0.3)
    for j in range(len(panels), rows * cols):
        grid[j // cols][j % cols].axis("off")
    grid[0][0].set_ylabel("success %")
    grid[0][0].legend(fontsize=7)
    fig.suptitle(f"Success against perturbation level ({summary['episodes']} scenarios per point, 95% Wilson)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def sweep(cfg: RobustnessConfig) -> dict[str, Any]:
    from hmer_data.eval.cli import run

    if not cfg.resume:
        refuse_nonempty(cfg.out, cfg.force)
    elif (cfg.out / "config.json").is_file():
        # A finished cell is reused only for the same methods, experts and scenarios; the cells swept may grow.
        before = json.loads((cfg.out / "config.json").read_text())["config"]
        diff = changed_settings(before, cfg, free=RESUMABLE_CHANGES)
        if diff:
            raise ValueError(f"--resume with settings that differ from the sweep in {cfg.out}: {', '.join(diff)}")
    cfg.out.mkdir(parents=True, exist_ok=True)
    (cfg.out / "config.json").write_text(json.dumps({"config": asdict(cfg), "provenance": provenance()}, indent=2, default=str))
    cells = cfg.cells()
    todo = [(c, p) for c, p in cells if not (cfg.resume and (cfg.out / CELLS / cell_folder(c) / "metrics.json").is_file())]
    bar = progress(len(cells), desc="robustness", unit="cell", disable=not cfg.progress)
    bar.update(len(cells) - len(todo))
    for cell, perturb in todo:
        bar.set_postfix(cell=cell)
        started = cfg.resume and (cfg.out / CELLS / cell_folder(cell) / "config.json").is_file()  # keeps its finished episodes
        with contextlib.redirect_stdout(io.StringIO()):  # each cell's table: in its folder, not on the screen
            run(cfg.eval_config(cell, perturb, resume=started))
        bar.update(1)
    bar.close()
    summary = summarise(cfg)
    (cfg.out / "robustness.json").write_text(json.dumps(summary, indent=2))
    (cfg.out / "robustness.md").write_text(table_markdown(summary))
    plot(summary, cfg.out / "robustness.png")
    print(table_markdown(summary))
    return summary


PROG = "hmer-eval robustness"


def main(argv: Sequence[str] | None = None) -> int:
    return run_command(PROG, argv, lambda args: sweep(parse(RobustnessConfig, args, PROG)))


if __name__ == "__main__":
    sys.exit(main())
