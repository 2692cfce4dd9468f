"""``hmer-demo``: the end-to-end demo on a small default, of every stage that exists so far.

Today: pictures rendered by the env -> a small demonstration collection as LeRobot datasets
(nav, pick, place, full) -> the rule-based demonstrator, sequential and under the Semantic Task
Planner, evaluated on the same seeded scenarios -> Table II rows, placement CDF -> a Rerun
recording of the first collected trajectory. Each run writes a
new folder under ``reports/demo/`` and overwrites nothing.
"""

from __future__ import annotations

import logging
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import tyro

from hmer_data.collect.config import CollectConfig
from hmer_data.collect.run import collect
from hmer_data.envs.pictures import render_pictures
from hmer_data.eval.cli import EvalConfig
from hmer_data.eval.cli import run as run_eval
from hmer_data.viz.replay import replay

logger = logging.getLogger("hmer-demo")


@dataclass
class DemoConfig:
    """The end-to-end demo."""

    out: Path = Path("reports/demo")
    """Parent folder; each run writes a new time-stamped folder inside it."""
    trajectories: int = 4
    """Successful demonstrations to collect."""
    episodes: int = 10
    """Evaluation scenarios per method."""
    workers: int = 2
    """Processes for the evaluation."""


def run(cfg: DemoConfig) -> Path:
    run_dir = cfg.out / time.strftime("%Y%m%d-%H%M%S")
    run_dir.mkdir(parents=True, exist_ok=False)
    logger.info("demo output: %s", run_dir)
    logger.info("[1/4] rendering the warehouse and the fork camera")
    pics = render_pictures(run_dir / "pictures")
    logger.info("[2/4] collecting %d demonstrations as LeRobot datasets", cfg.trajectories)
    summary = collect(CollectConfig(out=run_dir / "datasets", trajectories=cfg.trajectories, workers=cfg.workers, shard_size=2))
    logger.info("collected: %s", summary.get("datasets", summary))
    logger.info("[3/4] evaluating rule-based (sequential) and rule-based-fsm on %d scenarios", cfg.episodes)
    run_eval(EvalConfig(method=["rule-based", "rule-based-fsm"], episodes=cfg.episodes, out=run_dir / "eval", workers=cfg.workers))
    logger.info("[4/4] replaying trajectory 0 of the full dataset to Rerun")
    rrd = replay(run_dir / "datasets" / "full", episode=0, save=run_dir / "replay_full_episode0.rrd", spawn=False)
    print(f"\nDemo done. Pictures: {', '.join(str(p) for p in pics.values())}")
    print(f"Datasets (LeRobot v3.0): {run_dir / 'datasets'}/{{nav,pick,place,full}}")
    print(f"Evaluation: {run_dir / 'eval'}/table.md, metrics.json, placement_cdf.png")
    print(f"Rerun recording: {rrd} (open with: rerun {rrd})")
    return run_dir


def main() -> None:
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    try:
        run(tyro.cli(DemoConfig))
    except (ValueError, FileExistsError) as e:
        print(f"hmer-demo: error: {e}", file=sys.stderr)
        sys.exit(2)


if __name__ == "__main__":
    main()
