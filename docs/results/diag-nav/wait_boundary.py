"""Where a learned navigator starts to wait: P(wait) against the margin to the demonstrator's stop.

python docs/results/diag-nav/wait_boundary.py RUN CHECKPOINTS

On the navigator's validation trajectories (hmer-train-bc's split, seed 0), the frames whose
demonstrated manoeuvre is drive or wait and whose previous one is drive or wait, given to the
learned navigator once with the previous manoeuvre set to drive and once to wait. The margin is
the gap ahead minus the demonstrator's stop distance for the speed (v^2 / (2 a_max) + stop_margin):
the demonstrator driving waits below 0, and a wait ends above +wait_release_m (0.5 m).
"""

import sys

import numpy as np
import torch

from hmer_data.envs.forklift_env import EnvConfig
from hmer_data.keys import NAV_MANOEUVRES, OBS_OBSTACLES, OBS_PREV_MANOEUVRE, OBS_STATE, STATE_NAMES, index
from hmer_data.planner import nav
from hmer_data.policies.learned import load_policy
from hmer_data.train.data import load_bc_data

torch.set_num_threads(1)
run, checkpoints = sys.argv[1], sys.argv[2]
data = load_bc_data(run, "nav")
policy = load_policy(checkpoints, "nav").eval()
_, val = data.split(0.1, 0)
prev = data.inputs[OBS_PREV_MANOEUVRE].argmax(1)
drive_or_wait = (nav.DRIVE, nav.WAIT)
sel = val[np.isin(data.manoeuvres[val], drive_or_wait) & np.isin(prev[val], drive_or_wait)]
v = np.maximum(0.0, data.inputs[OBS_STATE][sel, index(STATE_NAMES, "v")].astype(np.float64))
margin = data.inputs[OBS_OBSTACLES][sel, 0] - (v**2 / (2 * EnvConfig().accel_max) + nav.NAV.stop_margin)
obs = {k: torch.as_tensor(np.asarray(a[sel])) for k, a in data.inputs.items()}
edges = [-3.0, -1.0, -0.5, -0.25, 0.0, 0.25, 0.5, 1.0, 2.0, np.inf]
print(f"{checkpoints}: {len(sel)} validation frames")
for name, k in (("drive", nav.DRIVE), ("wait", nav.WAIT)):
    obs[OBS_PREV_MANOEUVRE] = torch.nn.functional.one_hot(torch.full((len(sel),), k), len(NAV_MANOEUVRES)).float()
    with torch.no_grad():
        p_wait = torch.cat(
            [
                policy.distribution({kk: vv[i : i + 2048] for kk, vv in obs.items()})[0].manoeuvre.probs[:, nav.WAIT]
                for i in range(0, len(sel), 2048)
            ]
        ).numpy()
    print(f"previous manoeuvre {name}: margin [m] | frames | mean P(wait) | share with P(wait) > 0.5")
    for a, b in zip(edges[:-1], edges[1:], strict=True):
        m = (margin >= a) & (margin < b)
        if m.any():
            print(f"  [{a:+.2f}, {b:+.2f}) | {m.sum():5d} | {p_wait[m].mean():.3f} | {np.mean(p_wait[m] > 0.5):.3f}")
