"""How far PPO moved each expert's mode from BC's, on demonstration frames.

    .venv/bin/python docs/results/ppo-v4-full-conservative/mode_drift.py BC_DIR RUN_DIR STEP_DIR [STEP_DIR ...]

For each expert: the mean signed and absolute change of (v, omega) of the mode in action units, and
the share of frames on which the discrete heads' modes agree, over the first 2,000 frames of the
first 5 trajectories of RUN_DIR's phase dataset.
"""

import sys
from pathlib import Path

import numpy as np
import torch

from hmer_data.policies.learned import load_policy
from hmer_data.train.data import batches, load_bc_data


def main(bc: str, run: str, steps: list[str]) -> None:
    torch.set_num_threads(1)
    for e in ("nav", "pick", "place"):
        a = load_policy(bc, e)
        data = load_bc_data([Path(run)], e, max_trajectories=5, threads=1)
        idx = np.arange(min(2000, len(data)))
        for d in steps:
            b = load_policy(d, e)
            diffs, agree = [], []
            for bt in batches(data, idx, 500, None):
                with torch.no_grad():
                    ma, mb = a.act(bt, True), b.act(bt, True)
                diffs.append((mb - ma)[:, :2].numpy())
                agree.append((ma[:, 2:] == mb[:, 2:]).all(1).numpy())
            dd, ag = np.concatenate(diffs), np.concatenate(agree)
            print(e, d, "mean signed (v, omega):", dd.mean(0).round(4), "mean abs:", np.abs(dd).mean(0).round(4), "discrete agree:", ag.mean().round(4))


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2], sys.argv[3:])
