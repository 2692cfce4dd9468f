"""What BC's training data hold in memory: the frames one expert learns from, its copies included.

Loads the data ``hmer-train-bc`` would train on (``train.bc._training_data``: the phase dataset,
the split, the copies at the kind's default shares) in a fresh process and reports the arrays it
holds against the process's peak resident memory. One process per call, so the peak is this load's.

    python benchmarks/bc_data_memory.py --run RUN --expert nav [--max-trajectories 1000]

Prints a markdown table row.
"""

from __future__ import annotations

import argparse
import os
import resource
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

from hmer_data.train.bc import BCConfig, _training_data
from hmer_data.train.data import RowView


def _bytes(a) -> int:
    """An array's bytes, the PNG frames of an object array included."""
    return a.nbytes + (sum(len(b) for b in a) if a.dtype == object else 0)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--run", type=Path, required=True, help="an hmer-collect run folder")
    p.add_argument("--expert", default="nav", choices=["nav", "pick", "place", "flat"])
    p.add_argument("--max-trajectories", type=int, default=None)
    a = p.parse_args()
    t = time.perf_counter()
    cfg = BCConfig(dataset=a.run, expert=a.expert, out=Path("unused"), max_trajectories=a.max_trajectories)
    data, train_idx, val_idx = _training_data(cfg)
    seconds = time.perf_counter() - t
    held = sum(_bytes(v.base if isinstance(v, RowView) else v) for v in data.inputs.values()) + data.actions.nbytes
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024  # kB on Linux
    print("| run | expert | trajectories | frames (copies included) | arrays held | peak RSS | load s |")
    print("|---|---|---:|---:|---:|---:|---:|")
    print(
        f"| {a.run.name} | {a.expert} | {len(set(data.trajectory.tolist())):,} | {len(data):,} | "
        f"{held / 1e9:.2f} GB | {peak / 1e9:.2f} GB | {seconds:.0f} |"
    )


if __name__ == "__main__":
    main()
