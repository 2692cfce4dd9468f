"""The collection's merge against LeRobot's ``aggregate_datasets`` on the same committed shards.

    python benchmarks/merge_throughput.py --run RUN [--shards 4] [--datasets nav pick place full]

For each phase dataset, the first ``--shards`` committed shards of an hmer-collect run are merged
twice into a temporary folder, in one run and in turn: by ``hmer_data.collect.merge.merge_datasets``
(what ``hmer-collect`` does) and by LeRobot's ``aggregate_datasets`` (what it did before; with the
same speed-ups of its image embedding and feature bookkeeping, and the same restatement of the index
stats). Prints a markdown table: seconds, MiB written, frames per second, and the ratio.
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path


def _size_mib(root: Path) -> float:
    return sum(f.stat().st_size for f in root.rglob("*") if f.is_file()) / 2**20


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--run", type=Path, required=True)
    ap.add_argument("--shards", type=int, default=4)
    ap.add_argument("--datasets", nargs="+", default=["nav", "pick", "place", "full"])
    ap.add_argument("--threads", type=int, default=1, help="threads of merge_datasets (hmer-collect uses --workers)")
    args = ap.parse_args()

    from lerobot.datasets.aggregate import aggregate_datasets

    from hmer_data.collect.merge import merge_datasets
    from hmer_data.collect.shards import shards_root
    from hmer_data.collect.upstream import datasets_cache_in, fast_embed, linear_features, restate_index_stats
    from hmer_data.progress import quiet_library_bars

    quiet_library_bars()
    shards = sorted(shards_root(args.run).iterdir())[: args.shards]
    print(f"{args.run}: the first {len(shards)} shards, merge_datasets with {args.threads} thread(s)\n")
    print("| dataset | frames | merge_datasets s | aggregate_datasets s | ratio | MiB written (ours / theirs) |")
    print("|---|---:|---:|---:|---:|---|")
    with tempfile.TemporaryDirectory(dir=args.run) as tmp:
        tmp = Path(tmp)
        for name in args.datasets:
            roots = [s / name for s in shards if (s / name / "meta" / "info.json").is_file()]
            if not roots:
                continue
            t = time.perf_counter()
            counts = merge_datasets(roots, tmp / "ours", threads=args.threads)
            ours = time.perf_counter() - t
            t = time.perf_counter()
            with fast_embed(), linear_features(), datasets_cache_in(tmp / ".hf"):
                aggregate_datasets(repo_ids=["x"] * len(roots), aggr_repo_id="x", roots=roots, aggr_root=tmp / "theirs")
            restate_index_stats(tmp / "theirs")
            theirs = time.perf_counter() - t
            sizes = f"{_size_mib(tmp / 'ours'):.0f} / {_size_mib(tmp / 'theirs'):.0f}"
            print(f"| {name} | {counts['frames']:,} | {ours:.1f} | {theirs:.1f} | **{theirs / ours:.1f}x** | {sizes} |", flush=True)
            for d in ("ours", "theirs", ".hf"):
                shutil.rmtree(tmp / d, ignore_errors=True)


if __name__ == "__main__":
    main()
