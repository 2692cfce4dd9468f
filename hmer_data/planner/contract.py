"""Check the imitation contract on a collected run: the demonstrator gives back every recorded decision.

    hmer-collect contract --run RUN [--out FILE.json]

(``python -m hmer_data.planner.contract`` runs the same command.)

For every frame of the ``nav``, ``pick`` and ``place`` datasets of ``RUN`` that is not a recovery
motion of the planner, ``demonstrator_decision(expert, record)`` on the stored record is compared
with the stored action, bit for bit, and (nav, pick) with the stored manoeuvre. Prints and writes,
per expert, how many frames it reproduces (both halves: ``reproduced``; each: ``action_reproduced``,
``manoeuvre_reproduced``).
"""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from hmer_data.dataset_io import RECOVERY, column_array, decode_png, read_info, unpack_record_fields
from hmer_data.keys import ACTION, MANOEUVRE, MANOEUVRES, NO_MANOEUVRE, OBS_IMAGE_FRONT, Expert
from hmer_data.planner.demonstrator import demonstrator_decision
from hmer_data.progress import progress
from hmer_data.records import RECORD_KEYS


def check_expert(dataset: Path, expert: Expert) -> dict[str, float]:
    """Frames, non-recovery frames and how many of those ``demonstrator_decision`` reproduces (action and manoeuvre)."""
    files = sorted(dataset.glob("data/*/*.parquet"))
    if not files:
        raise FileNotFoundError(f"{dataset} holds no data files")
    features = read_info(dataset)["features"]
    tab = unpack_record_fields(pa.concat_tables([pq.read_table(f) for f in files]), features)
    # Whole columns at once: to_pylist makes a Python float of every value (tens of GB for 1,000 trajectories' scans).
    recovery = column_array(tab[RECOVERY]).astype(bool).reshape(-1)
    actions = column_array(tab[ACTION]).astype(np.float32)
    if MANOEUVRES[expert] and MANOEUVRE not in tab.column_names:
        raise KeyError(f"{dataset} has no {MANOEUVRE!r} column: it was collected before the manoeuvre was the expert's action")
    manoeuvres = (
        column_array(tab[MANOEUVRE]).astype(np.int64).reshape(-1) if MANOEUVRES[expert] else np.full(len(tab), NO_MANOEUVRE)
    )
    cols = {}
    for k, shape in RECORD_KEYS[expert].items():
        if k == OBS_IMAGE_FRONT:  # decoded frame by frame: a run's images need not fit in memory
            cols[k] = tab[k].combine_chunks().field("bytes").to_numpy(zero_copy_only=False)
        else:  # a feature of shape (1,) is stored as a plain column
            cols[k] = column_array(tab[k]).astype(np.float32).reshape(len(tab), *shape)
    rows = np.flatnonzero(~recovery)
    same = same_action = same_manoeuvre = 0
    with progress(len(rows), desc=f"contract {expert.value}", unit="frame") as bar:
        for i in rows:
            record = {k: decode_png(v[i]) if k == OBS_IMAGE_FRONT else v[i] for k, v in cols.items()}
            action, manoeuvre = demonstrator_decision(expert, record)
            a_ok, m_ok = bool(np.array_equal(action, actions[i])), manoeuvre == int(manoeuvres[i])
            same_action += a_ok
            same_manoeuvre += m_ok
            same += a_ok and m_ok
            bar.update(1)
    n = max(1, len(rows))
    return {
        "frames": len(recovery),
        "non_recovery": len(rows),
        "reproduced": same,
        "share": same / n,
        "action_reproduced": same_action,
        "manoeuvre_reproduced": same_manoeuvre,
    }


@dataclass
class ContractConfig:
    """Replay every non-recovery frame of a run's phase datasets through demonstrator_decision."""

    run: Path
    """Run folder of hmer-collect (holding nav/, pick/, place/)."""
    out: Path | None = None
    """Also write the result here (JSON)."""


PROG = "hmer-collect contract"


def main(argv: list[str] | None = None) -> int:
    from hmer_data.command_line import run_command

    return run_command(PROG, argv, _run, errors=(KeyError,))


def _run(args: list[str]) -> None:
    from hmer_data.command_line import parse

    cfg = parse(ContractConfig, args, PROG)
    result = {e.value: check_expert(cfg.run / e.value, e) for e in Expert}
    for name, r in result.items():
        print(
            f"{name}: {r['reproduced']} of {r['non_recovery']} non-recovery frames reproduced ({r['share']:.4%}; action "
            f"{r['action_reproduced']}, manoeuvre {r['manoeuvre_reproduced']}); {r['frames']} frames"
        )
    if cfg.out is not None:
        cfg.out.write_text(json.dumps({"run": str(cfg.run), "experts": result}, indent=2))


if __name__ == "__main__":
    sys.exit(main())
