"""``hmer-demo``: the end-to-end demo on a small default, of every stage that exists so far.

Today: pictures rendered by the env -> a small demonstration collection as LeRobot datasets
(nav, pick, place, full) -> behavioural cloning of the three experts -> the rule-based
demonstrator (sequential and under the Semantic Task Planner) and HBC (the BC experts under the
planner) evaluated on the same seeded scenarios -> Table II rows, placement CDF, BC curves and a
``report.md`` -> a Rerun recording of the first collected trajectory. Each run writes a new folder
under ``reports/demo/`` and overwrites nothing.

The BC experts of the demo learn from a handful of demonstrations for a few epochs: expect HBC
to fail most scenarios here; the point is the pipeline. So the demo also evaluates the experts that
ship with the repository (``pretrained/``; their card says what they learned from and what they
score) on the same scenarios: a learned result that works, beside the pipeline that makes one.
"""

from __future__ import annotations

import logging
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

from hmer_data.collect.config import CollectConfig
from hmer_data.collect.run import collect
from hmer_data.command_line import parse, run_command
from hmer_data.envs.pictures import render_pictures
from hmer_data.eval.cli import EvalConfig
from hmer_data.eval.cli import run as run_eval
from hmer_data.train.bc import BCConfig, train
from hmer_data.viz.replay import replay

logger = logging.getLogger("hmer-demo")


@dataclass
class DemoConfig:
    """The end-to-end demo."""

    out: Path = Path("reports/demo")
    """Parent folder; each run writes a new time-stamped folder inside it."""
    trajectories: int = 8
    """Successful demonstrations to collect."""
    episodes: int = 10
    """Evaluation scenarios per method."""
    workers: int = 2
    """Processes for the collection and the evaluation."""
    bc_epochs: dict[str, int] = field(default_factory=lambda: {"nav": 10, "pick": 8, "place": 100})
    """BC epochs per expert (hmer-train-bc's default is 50; the demo's datasets are small)."""
    pretrained: Path | None = Path("pretrained")
    """Shipped experts (the repository's ``pretrained/``, from its root) evaluated as HBC beside the
    demo's own; skipped when the folder is absent or this is None."""


def run(cfg: DemoConfig) -> Path:
    run_dir = cfg.out / time.strftime("%Y%m%d-%H%M%S")
    run_dir.mkdir(parents=True, exist_ok=False)
    logger.info("demo output: %s", run_dir)
    logger.info("[1/6] rendering the warehouse and the fork camera")
    pics = render_pictures(run_dir / "pictures")
    logger.info("[2/6] collecting %d demonstrations as LeRobot datasets", cfg.trajectories)
    datasets = run_dir / "datasets"
    summary = collect(CollectConfig(out=datasets, trajectories=cfg.trajectories, workers=cfg.workers, shard_size=2))
    logger.info("collected: %s", summary.get("datasets", summary))
    logger.info("[3/6] behavioural cloning of the nav, pick and place experts")
    bc = {}
    for expert, epochs in cfg.bc_epochs.items():
        bc[expert] = train(
            BCConfig(
                dataset=datasets,
                expert=expert,
                out=run_dir / "checkpoints" / expert,
                epochs=epochs,
                batch_size=64 if expert == "place" else 256,
            )
        )
    methods = ["rule-based", "rule-based-fsm", "hbc"]
    logger.info("[4/6] evaluating %s on %d scenarios", ", ".join(methods), cfg.episodes)
    run_eval(
        EvalConfig(method=methods, episodes=cfg.episodes, out=run_dir / "eval", workers=cfg.workers, checkpoints=run_dir / "checkpoints")
    )
    if cfg.pretrained is not None and cfg.pretrained.is_dir():
        logger.info("[4/6] evaluating the shipped experts (%s) as HBC on the same scenarios", cfg.pretrained)
        run_eval(
            EvalConfig(
                method=["hbc"], episodes=cfg.episodes, out=run_dir / "eval-pretrained", workers=cfg.workers, checkpoints=cfg.pretrained
            )
        )
    else:
        logger.info("[4/6] no shipped experts at %s: skipped", cfg.pretrained)
    logger.info("[5/6] replaying trajectory 0 of the full dataset to Rerun")
    rrd = replay(datasets / "full", episode=0, save=run_dir / "replay_full_episode0.rrd", spawn=False)
    logger.info("[6/6] writing the report")
    report = write_report(run_dir, bc, rrd, cfg.pretrained)
    print(f"\nDemo done. Report: {report}")
    print(f"Pictures: {', '.join(str(p) for p in pics.values())}")
    print(f"Datasets (LeRobot v3.0): {datasets}/{{nav,pick,place,full}}")
    print(f"BC checkpoints: {run_dir / 'checkpoints'}/{{nav,pick,place}}/deployed (curves.png, metrics.csv beside them)")
    print(f"Evaluation: {run_dir / 'eval'}/table.md, metrics.json, placement_cdf.png")
    if (run_dir / "eval-pretrained").is_dir():
        print(f"Shipped experts ({cfg.pretrained}): {run_dir / 'eval-pretrained'}/table.md")
    print(f"Rerun recording: {rrd} (open with: rerun {rrd})")
    return run_dir


def write_report(run_dir: Path, bc: dict[str, dict], rrd: Path, pretrained: Path | None = None) -> Path:
    """``report.md``: the evaluation table, the BC summaries and links to every picture."""
    lines = [f"# hmer-demo report ({run_dir.name})", "", "## Evaluation", ""]
    lines += (run_dir / "eval" / "table.md").read_text().splitlines()
    lines += ["", "![placement error CDF](eval/placement_cdf.png)", ""]
    if (run_dir / "eval-pretrained" / "table.md").is_file():
        lines += ["## The shipped experts (HBC, same scenarios)", "", f"`{pretrained}`: see its README.md.", ""]
        lines += (run_dir / "eval-pretrained" / "table.md").read_text().splitlines() + [""]
    lines += ["## Behavioural cloning", ""]
    lines += [
        "| expert | train / val frames | epochs | s | deployed epoch | val action MSE | constant predictor | manoeuvre balanced accuracy (where it changes) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for expert, s in bc.items():
        b = s.get("deployed", s["best"])
        manoeuvre = f"{b['val_bacc_manoeuvre']:.3f} ({b['val_bacc_manoeuvre_change']:.3f})" if "val_bacc_manoeuvre" in b else "none"
        lines.append(
            f"| {expert} | {s['train_frames']} / {s['val_frames']} | {s['epochs']} | {s['train_s']:.0f} | {s.get('deployed_epoch', s['best_epoch'])} | "
            f"{b.get('val_mse', float('nan')):.4f} | {b.get('val_mse_const', float('nan')):.4f} | {manoeuvre} |"
        )
    lines += [""] + [f"![BC {e}](checkpoints/{e}/curves.png)" for e in bc]
    lines += ["", "## Pictures and recording", "", "![overview](pictures/overview.png) ![fork camera](pictures/fork_camera_x4.png)", ""]
    lines += [f"Rerun recording of trajectory 0: `{rrd.name}` (open with `rerun {rrd}`)."]
    path = run_dir / "report.md"
    path.write_text("\n".join(lines) + "\n")
    return path


PROG = "hmer-demo"


def main(argv: Sequence[str] | None = None) -> int:
    return run_command(PROG, argv, lambda args: run(parse(DemoConfig, args, PROG)), log_level=logging.INFO)


if __name__ == "__main__":
    sys.exit(main())
