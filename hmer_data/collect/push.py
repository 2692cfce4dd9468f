"""``hmer-collect push``: upload a run's datasets to the Hugging Face Hub with LeRobot's ``push_to_hub``."""

from __future__ import annotations

from pathlib import Path

from hmer_data.collect.cards import card_body, read_provenance
from hmer_data.collect.config import ConfigError, PushConfig


def push(cfg: PushConfig) -> list[str]:
    """Push each dataset of the run to NAMESPACE/<run>_<dataset>; returns the repo ids pushed.

    The Hub card is the local README.md's content (LeRobot adds the dataset structure to it).
    Needs a Hub token with write access (``huggingface-cli login`` or ``HF_TOKEN``).
    """
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    if "/" in cfg.namespace or not cfg.namespace:
        raise ConfigError(f"--namespace must be a Hub user or organisation name, got {cfg.namespace!r}")
    run_name = Path(cfg.run).resolve().name
    roots = {name: Path(cfg.run) / name for name in cfg.datasets}
    missing = [str(r) for r in roots.values() if not (r / "meta" / "info.json").exists()]
    if missing:
        raise ConfigError(f"not a dataset folder: {', '.join(missing)}")
    pushed = []
    for name, root in roots.items():
        repo_id = f"{cfg.namespace}/{run_name}_{name}"
        ds = LeRobotDataset(repo_id, root=root)
        body = card_body(name, repo_id, ds.meta.features, read_provenance(root))
        ds.push_to_hub(tags=["hmer", "forklift", "mujoco", name], license=cfg.license, private=cfg.private, dataset_description=body)
        pushed.append(repo_id)
    return pushed
