"""Add ``observation.environment_state`` to phase datasets collected before it was exported.

LeRobot's ACT and Diffusion read only ``observation.state``, ``observation.images.*`` and
``observation.environment_state``. Phase datasets now store the rest of the expert's record in the
last (``records.ENV_STATE_KEYS``); an older run's datasets lack it, and this writes a copy
of each with the column computed from the record columns it already holds (nothing re-simulated),
its statistics beside the others' in ``meta/stats.json``.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

from hmer_data.collect.config import CollectError, ConfigError, EnvStateConfig
from hmer_data.collect.features import PHASES, env_state_feature
from hmer_data.collect.upstream import scratch_datasets_cache
from hmer_data.dataset_io import read_info
from hmer_data.keys import OBS_ENV_STATE, Expert
from hmer_data.records import ENV_STATE_KEYS

EXTRA_META = ("hmer_provenance.json",)  # our files in meta/ that LeRobot's copy leaves behind


def _expert_of(root: Path) -> Expert:
    features = read_info(root)["features"]
    matches = [e for e in PHASES if all(k in features for k in ENV_STATE_KEYS[Expert(e)])]
    if len(matches) != 1:
        raise ConfigError(f"{root} is not a phase dataset (its features match none of {', '.join(PHASES)})")
    return Expert(matches[0])


def env_state_values(root: Path, expert: Expert) -> np.ndarray:
    """The environment state of every frame, in the order LeRobot's feature copy visits the data files."""
    parts = []
    for path in sorted((root / "data").glob("*/*.parquet")):
        table = pq.read_table(path, columns=list(ENV_STATE_KEYS[expert]))
        parts.append(np.concatenate([np.asarray(table[k].to_pylist(), dtype=np.float32).reshape(len(table), -1) for k in ENV_STATE_KEYS[expert]], axis=1))
    return np.concatenate(parts)


def add_environment_state(src: Path, dst: Path) -> Path:
    """Write a copy of the phase dataset ``src`` with ``observation.environment_state`` into ``dst``."""
    from lerobot.datasets.compute_stats import get_feature_stats
    from lerobot.datasets.dataset_tools import add_features
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    if not (src / "meta" / "info.json").is_file():
        raise ConfigError(f"{src} is not a LeRobot dataset (no meta/info.json)")
    info = read_info(src)
    if OBS_ENV_STATE in info["features"]:
        raise ConfigError(f"{src} already has {OBS_ENV_STATE}")
    if dst.exists():
        raise ConfigError(f"{dst} exists; choose a new --out")
    expert = _expert_of(src)
    values = env_state_values(src, expert)
    if len(values) != info["total_frames"]:
        raise CollectError(f"{src}: {len(values)} frames in data/, {info['total_frames']} in meta/info.json")
    with scratch_datasets_cache():
        ds = LeRobotDataset(f"local/{src.name}", root=src, video_backend="pyav")
        add_features(ds, {OBS_ENV_STATE: (values, env_state_feature(expert))}, output_dir=dst, repo_id=f"local/{dst.name}")
    # LeRobot's copy keeps the old features' statistics only; normalisation needs the new one's too.
    stats = json.loads((dst / "meta" / "stats.json").read_text())
    stats[OBS_ENV_STATE] = {k: np.asarray(v).tolist() for k, v in get_feature_stats(values, axis=0, keepdims=False).items()}
    (dst / "meta" / "stats.json").write_text(json.dumps(stats, indent=4))
    for name in EXTRA_META:
        if (src / "meta" / name).is_file():
            shutil.copy2(src / "meta" / name, dst / "meta" / name)
    return dst


def add_environment_state_run(cfg: EnvStateConfig) -> list[Path]:
    """``hmer-collect env-state``: each requested phase dataset of ``cfg.run`` copied into ``cfg.out``."""
    cfg.validate()
    return [add_environment_state(cfg.run / e, cfg.out / e) for e in cfg.datasets]
