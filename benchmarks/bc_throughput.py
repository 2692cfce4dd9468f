"""BC throughput per expert: end-to-end from the datasets against the optimizer alone.

For each expert, in one run and on the same data:

- **end-to-end**: the training loop of ``hmer-train-bc`` (``hmer_data.train.data.batches``: shuffled
  mini-batches assembled, images decoded if they were not decoded up front, in a background thread)
  feeding the same Adam step on the policy's NLL;
- **optimizer alone**: the same number of Adam steps on mini-batches already in memory as tensors;
- the dataset's one-time load (parquet -> arrays, PNG decode) is timed separately and also shown
  amortised over 50 epochs.

    python benchmarks/bc_throughput.py --run DATASETS_RUN [--experts nav pick place flat] [--batches 60]

Prints a markdown table; ratio = end-to-end samples/s / optimizer-alone samples/s.
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
import torch

from hmer_data.policies import ExpertPolicy, policy_config
from hmer_data.train.bc import bc_loss, class_weights
from hmer_data.train.data import batches, load_bc_data


def step(policy: ExpertPolicy, opt: torch.optim.Optimizer, b: dict[str, torch.Tensor], weights: list[torch.Tensor]) -> None:
    loss, _ = bc_loss(policy, b, weights)
    opt.zero_grad(set_to_none=True)
    loss.backward()
    opt.step()


def bench(run: Path, kind: str, n_batches: int, batch_size: int, image_cache_gb: float, repeats: int) -> dict:
    t = time.perf_counter()
    data = load_bc_data(run, kind, image_cache_gb=image_cache_gb)
    load_s = time.perf_counter() - t
    idx = np.arange(len(data))
    n_batches = min(n_batches, len(idx) // batch_size)
    rng = np.random.default_rng(0)
    policy = ExpertPolicy(policy_config(kind))
    policy.set_normalisation(data.stats)
    opt = torch.optim.Adam(policy.parameters(), lr=1e-3)
    w = class_weights(policy, data.actions)
    # Warm-up (allocator, kernels), then preload the optimizer-alone batches.
    for i, b in enumerate(batches(data, idx, batch_size, rng)):
        step(policy, opt, b, w)
        if i >= 2:
            break
    pre = [b for _, b in zip(range(n_batches), batches(data, idx, batch_size, rng), strict=False)]
    e2e, alone = [], []
    for _ in range(repeats):  # interleaved, so both see the same machine
        t = time.perf_counter()
        for _, b in zip(range(n_batches), batches(data, idx, batch_size, rng), strict=False):
            step(policy, opt, b, w)
        e2e.append(n_batches * batch_size / (time.perf_counter() - t))
        t = time.perf_counter()
        for b in pre:
            step(policy, opt, b, w)
        alone.append(n_batches * batch_size / (time.perf_counter() - t))
    e2e_s, alone_s = float(np.median(e2e)), float(np.median(alone))
    epoch_s = len(idx) / e2e_s
    return {
        "expert": kind,
        "frames": len(idx),
        "images": "decoded up front"
        if data.images_decoded and kind in ("pick", "flat")
        else ("streamed" if kind in ("pick", "flat") else "-"),
        "load_s": load_s,
        "e2e": e2e_s,
        "alone": alone_s,
        "ratio": e2e_s / alone_s,
        "e2e_50": 50 * len(idx) / (50 * epoch_s + load_s),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", type=Path, required=True, help="an hmer-collect run folder (with images in full for flat)")
    ap.add_argument("--experts", nargs="+", default=["nav", "pick", "place", "flat"])
    ap.add_argument("--batches", type=int, default=60, help="mini-batches per timed pass")
    ap.add_argument("--batch-size", type=int, default=256)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--image-cache-gb", type=float, default=8.0, help="0 streams the images (decoded per batch)")
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: default)")
    a = ap.parse_args()
    if a.threads:
        torch.set_num_threads(a.threads)
    print(f"torch threads: {torch.get_num_threads()}, batch size {a.batch_size}, {a.batches} batches x {a.repeats} repeats (median)\n")
    print(
        "| expert | frames | images | load s | end-to-end samples/s | optimizer alone samples/s | ratio | end-to-end over 50 epochs incl. load |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for kind in a.experts:
        r = bench(a.run, kind, a.batches, a.batch_size, a.image_cache_gb, a.repeats)
        print(
            f"| {r['expert']} | {r['frames']} | {r['images']} | {r['load_s']:.1f} | {r['e2e']:.0f} | {r['alone']:.0f} | "
            f"**{r['ratio']:.2f}** | {r['e2e_50']:.0f} |",
            flush=True,
        )


if __name__ == "__main__":
    main()
