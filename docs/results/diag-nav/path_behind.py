"""The navigator's frames with the previous manoeuvre drive and the path point behind: their labels.

python docs/results/diag-nav/path_behind.py RUN
"""

import sys

import numpy as np

from hmer_data.keys import NAV_MANOEUVRES, OBS_NAV_GOAL, OBS_PATH, OBS_PREV_MANOEUVRE
from hmer_data.train.data import load_bc_data

d = load_bc_data(sys.argv[1], "nav")
prev = d.inputs[OBS_PREV_MANOEUVRE].argmax(1)
none = d.inputs[OBS_PREV_MANOEUVRE].max(1) == 0
p = d.inputs[OBS_PATH]
alpha = np.degrees(np.arctan2(p[:, 1], p[:, 0]))
g = d.inputs[OBS_NAV_GOAL]
dist = np.hypot(g[:, 0], g[:, 1])
for lo in (150, 120, 90, 35):
    m = (np.abs(alpha) > lo) & (prev == 0) & ~none
    print(
        f"|alpha|>{lo} deg, previous drive: {m.sum()} frames; labels",
        {NAV_MANOEUVRES[k]: int(c) for k, c in zip(*np.unique(d.manoeuvres[m], return_counts=True), strict=True)},
        "dist<0.3:",
        int((m & (dist < 0.3)).sum()),
    )
print("frames without a previous manoeuvre:", int(none.sum()))
