"""Manoeuvre counts and the lengths of the navigator's waits in a collection's nav dataset.

python docs/results/diag-nav/waits.py RUN
"""

import glob
import sys

import numpy as np
import pandas as pd

from hmer_data.keys import NAV_MANOEUVRES

WAIT = NAV_MANOEUVRES.index("wait")
files = glob.glob(f"{sys.argv[1]}/nav/data/**/*.parquet", recursive=True)
df = pd.concat([pd.read_parquet(f, columns=["manoeuvre", "episode_index", "frame_index"]) for f in files])
df = df.sort_values(["episode_index", "frame_index"])
k = df.manoeuvre.to_numpy()
print(dict(zip(NAV_MANOEUVRES, np.bincount(k[k >= 0], minlength=len(NAV_MANOEUVRES)).tolist(), strict=True)))
runs = []
for _, g in df.groupby("episode_index"):
    n = 0
    for x in g.manoeuvre.to_numpy():
        if x == WAIT:
            n += 1
        elif n:
            runs.append(n)
            n = 0
runs = np.array(runs)
print(f"waits {len(runs)}, of one frame {(runs == 1).sum()}, of at most 3 frames {(runs <= 3).sum()}, median {np.median(runs):g} frames")
