"""Check the imitation contract on a collected run: the demonstrator gives back every recorded action.

    python -m hmer_data.planner.contract --run RUN [--out FILE.json]

For every frame of the ``nav``, ``pick`` and ``place`` datasets of ``RUN`` that is not a recovery
motion of the planner, ``demonstrator_action(expert, record)`` on the stored record is compared with
the stored action, bit for bit. Prints and writes, per expert, how many frames it reproduces.
"""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import tyro

from hmer_data.collect.features import RECOVERY
from hmer_data.keys import ACTION, OBS_IMAGE_FRONT, Expert
from hmer_data.planner.demonstrator import demonstrator_action
from hmer_data.planner.pipeline import RECORD_KEYS
from hmer_data.progress import progress


def check_expert(dataset: Path, expert: Expert) -> dict[str, float]:
    """Frames, non-recovery frames and how many of those ``demonstrator_action`` reproduces."""
    from hmer_data.train.data import decode_png

    files = sorted(dataset.glob("data/*/*.parquet"))
    if not files:
        raise FileNotFoundError(f"{dataset} holds no data files")
    tab = pa.concat_tables([pq.read_table(f) for f in files])
    recovery = np.asarray(tab[RECOVERY].to_pylist(), dtype=bool)
    actions = np.asarray(tab[ACTION].to_pylist(), dtype=np.float32)
    cols = {}
    for k, shape in RECORD_KEYS[expert].items():
        if k == OBS_IMAGE_FRONT:  # decoded frame by frame: a run's images need not fit in memory
            cols[k] = tab[k].combine_chunks().field("bytes").to_numpy(zero_copy_only=False)
        else:  # a feature of shape (1,) is stored as a plain column
            cols[k] = np.asarray(tab[k].to_pylist(), dtype=np.float32).reshape(len(tab), *shape)
    rows = np.flatnonzero(~recovery)
    same = 0
    with progress(len(rows), desc=f"contract {expert.value}", unit="frame") as bar:
        for i in rows:
            record = {k: decode_png(v[i]) if k == OBS_IMAGE_FRONT else v[i] for k, v in cols.items()}
            same += bool(np.array_equal(demonstrator_action(expert, record), actions[i]))
            bar.update(1)
    return {"frames": len(recovery), "non_recovery": len(rows), "reproduced": same, "share": same / max(1, len(rows))}


@dataclass
class ContractConfig:
    """Replay every non-recovery frame of a run's phase datasets through demonstrator_action."""

    run: Path
    """Run folder of hmer-collect (holding nav/, pick/, place/)."""
    out: Path | None = None
    """Also write the result here (JSON)."""


def main() -> None:
    cfg = tyro.cli(ContractConfig)
    try:
        result = {e.value: check_expert(cfg.run / e.value, e) for e in Expert}
    except (FileNotFoundError, KeyError) as err:
        print(f"hmer_data.planner.contract: error: {err}", file=sys.stderr)
        sys.exit(2)
    for name, r in result.items():
        print(f"{name}: {r['reproduced']} of {r['non_recovery']} non-recovery frames reproduced ({r['share']:.4%}); {r['frames']} frames")
    if cfg.out is not None:
        cfg.out.write_text(json.dumps({"run": str(cfg.run), "experts": result}, indent=2))


if __name__ == "__main__":
    main()
