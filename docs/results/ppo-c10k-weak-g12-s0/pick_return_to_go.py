"""How much a collision costs the picker against finishing its pick, on the demonstrator's picks.

    .venv/bin/python docs/results/ppo-c10k-weak-g12-s0/pick_return_to_go.py RUN [COLLISION]

RUN: an hmer-collect run (its ``pick`` dataset; ``next.reward`` is the picker's own reward). For
every frame of every pick, the return from that frame to the pick's end (undiscounted and at
gamma 0.99) against what a collision on that frame would give instead (COLLISION, the env's -10 by
default; the episode ends there). Prints the share of frames where colliding pays more.
"""

import glob
import sys

import numpy as np
import pyarrow.parquet as pq

run, collision = sys.argv[1], float(sys.argv[2]) if len(sys.argv) > 2 else -10.0
files = sorted(glob.glob(f"{run}/pick/data/chunk-*/*.parquet"))
togo, togo_d, returns, lengths = [], [], [], []
for f in files:
    t = pq.read_table(f, columns=["next.reward", "episode_index", "frame_index"]).to_pandas()
    for _, g in t.groupby("episode_index"):
        r = g.sort_values("frame_index")["next.reward"].to_numpy(np.float64)
        togo.append(np.cumsum(r[::-1])[::-1])
        d = np.zeros_like(r)
        acc = 0.0
        for i in range(len(r) - 1, -1, -1):
            acc = r[i] + 0.99 * acc
            d[i] = acc
        togo_d.append(d)
        returns.append(r.sum())
        lengths.append(len(r))
a, ad = np.concatenate(togo), np.concatenate(togo_d)
print(f"{len(returns)} picks, {len(a)} frames; return per pick: mean {np.mean(returns):.1f}, median {np.median(returns):.1f}; {np.mean(lengths):.0f} steps")
print(f"return to the pick's end from a frame, percentiles 10/25/50/75/90: {np.percentile(a, [10, 25, 50, 75, 90]).round(1).tolist()}")
print(f"frames where a collision ({collision:g}) pays more than finishing: {np.mean(a < collision):.1%} (discounted at 0.99: {np.mean(ad < collision):.1%})")
print(f"median cost of a collision against finishing: {np.median(a - collision):.1f} (discounted {np.median(ad - collision):.1f})")
