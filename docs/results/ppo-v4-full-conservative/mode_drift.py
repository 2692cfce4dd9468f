import torch, numpy as np, sys
torch.set_num_threads(1)
from hmer_data.policies.skill import load_policy
from hmer_data.train.data import load_bc_data, batches
from pathlib import Path
run = Path("/work/runs/v6")
for e in ("nav","pick","place"):
    a = load_policy("/work/ft/bc-snapshot", e)
    for tag, d in (("table1-41k", "/work/ft/full-v7/step-00040960"), ("conservative-41k", "/work/ft/full-v7-conservative/step-00040960")):
        b = load_policy(d, e)
        data = load_bc_data([run], e, max_trajectories=5, threads=1)
        idx = np.arange(min(2000, len(data)))
        diffs=[]; agree=[]
        for bt in batches(data, idx, 500, None):
            with torch.no_grad():
                ma = a.act(bt, True); mb = b.act(bt, True)
            diffs.append((mb-ma)[:, :2].numpy()); agree.append((ma[:,2:]==mb[:,2:]).all(1).numpy())
        dd=np.concatenate(diffs); ag=np.concatenate(agree)
        print(e, tag, "mean signed dv, domega (ppo - bc):", dd.mean(0).round(4), "mean abs", np.abs(dd).mean(0).round(4), "discrete agree", ag.mean().round(4))
