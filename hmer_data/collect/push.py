"""``hmer-collect push``: upload a run's datasets to the Hugging Face Hub with LeRobot's ``push_to_hub``.

``--dry-run`` uploads nothing: it writes into OUT/<repo name>/ exactly the files a push would upload
(LeRobot's ``upload_folder`` with its ignore patterns) and the card it would write over README.md,
checks them against the Hub's repository limits, and loads each copy back with plain
``LeRobotDataset`` from that layout. ``OUT/upload.json`` lists every file and size.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path
from typing import Any

from hmer_data.collect.cards import card_kwargs, card_tags, hub_card, read_provenance
from hmer_data.collect.config import CollectError, ConfigError, PushConfig
from hmer_data.collect.merge import link_or_copy
from hmer_data.collect.upstream import scratch_datasets_cache
from hmer_data.dataset_io import read_info

# The Hub's repository recommendations (huggingface.co/docs/hub/repositories-recommendations):
# files under 20 GB (50 GB is refused), fewer than 100k files per repository and 10k entries per folder.
MAX_FILE_BYTES = 20 * 10**9
MAX_FILES = 100_000
MAX_FOLDER_ENTRIES = 10_000
# What LeRobotDataset.push_to_hub leaves out (its ignore_patterns), besides huggingface_hub's defaults.
PUSH_IGNORE = ["images/"]


def _roots(cfg: PushConfig) -> dict[str, Path]:
    if "/" in cfg.namespace or not cfg.namespace:
        raise ConfigError(f"--namespace must be a Hub user or organisation name, got {cfg.namespace!r}")
    roots = {name: Path(cfg.run) / name for name in cfg.datasets}
    missing = [str(r) for r in roots.values() if not (r / "meta" / "info.json").exists()]
    if missing:
        raise ConfigError(f"not a dataset folder: {', '.join(missing)}")
    return roots


def repo_id_of(cfg: PushConfig, name: str) -> str:
    return f"{cfg.namespace}/{Path(cfg.run).resolve().name}_{name}"


def push(cfg: PushConfig) -> list[str]:
    """Push each dataset of the run to NAMESPACE/<run>_<dataset>; returns the repo ids pushed (or, with --dry-run, written).

    The Hub card is :func:`~hmer_data.collect.cards.hub_card`'s (LeRobot builds it from the same fields).
    Needs a Hub token with write access (``huggingface-cli login`` or ``HF_TOKEN``).
    """
    if cfg.dry_run:
        return [r["repo_id"] for r in dry_run(cfg)["repos"]]
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    pushed = []
    for name, root in _roots(cfg).items():
        repo_id = repo_id_of(cfg, name)
        with scratch_datasets_cache():
            ds = LeRobotDataset(repo_id, root=root)
        kwargs = card_kwargs(root, name, repo_id, read_provenance(root))
        ds.push_to_hub(tags=card_tags(name), license=cfg.license, private=cfg.private, **kwargs)
        pushed.append(repo_id)
    return pushed


def upload_files(root: Path) -> list[str]:
    """The paths under ``root`` that ``LeRobotDataset.push_to_hub`` uploads (sorted)."""
    from huggingface_hub.utils import DEFAULT_IGNORE_PATTERNS, filter_repo_objects

    rel = sorted(str(p.relative_to(root)) for p in root.rglob("*") if p.is_file())
    return sorted(filter_repo_objects(rel, ignore_patterns=[*DEFAULT_IGNORE_PATTERNS, *PUSH_IGNORE]))


def _limits(files: list[dict[str, Any]]) -> list[str]:
    problems = [f"{f['path']} is {f['bytes'] / 1e9:.1f} GB (the Hub recommends under 20 GB)" for f in files if f["bytes"] > MAX_FILE_BYTES]
    if len(files) >= MAX_FILES:
        problems.append(f"{len(files)} files (the Hub recommends fewer than {MAX_FILES})")
    folders: dict[str, int] = {}
    for f in files:
        parent = str(Path(f["path"]).parent)
        folders[parent] = folders.get(parent, 0) + 1
    problems += [f"{d}/ holds {n} entries (the Hub recommends fewer than {MAX_FOLDER_ENTRIES})" for d, n in folders.items() if n >= MAX_FOLDER_ENTRIES]
    return problems


def dry_run_folder(cfg: PushConfig) -> Path:
    """Where ``--dry-run`` writes: ``--out``, else ``<run>-hub`` beside the run."""
    return Path(cfg.out) if cfg.out is not None else Path(cfg.run).resolve().parent / f"{Path(cfg.run).resolve().name}-hub"


def dry_run(cfg: PushConfig) -> dict[str, Any]:
    """Write what a push would upload into ``cfg.out``, check it, load it back; returns (and writes) OUT/upload.json."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    roots = _roots(cfg)
    out = dry_run_folder(cfg)
    targets = {name: out / repo_id_of(cfg, name).split("/", 1)[1] for name in roots}
    taken = [str(t) for t in targets.values() if t.exists()]
    if taken:
        raise ConfigError(f"{', '.join(taken)} exists; choose another --out (nothing is overwritten)")
    repos = []
    for name, root in roots.items():
        repo_id, dst = repo_id_of(cfg, name), targets[name]
        tmp = dst.with_name(f".{dst.name}.tmp-{os.getpid()}")
        shutil.rmtree(tmp, ignore_errors=True)
        for rel in upload_files(root):
            if rel != "README.md":
                link_or_copy(root / rel, tmp / rel)
        hub_card(root, name, repo_id, read_provenance(root), cfg.license).save(str(tmp / "README.md"))
        os.rename(tmp, dst)
        files = [{"path": rel, "bytes": (dst / rel).stat().st_size} for rel in upload_files(dst)]
        problems = _limits(files)
        info = read_info(root)
        with scratch_datasets_cache(out):
            back = LeRobotDataset(repo_id, root=dst, video_backend="pyav")  # plain LeRobot, from the upload's layout
            if (back.num_episodes, back.num_frames) != (info["total_episodes"], info["total_frames"]):
                problems.append(
                    f"{dst} loads {back.num_episodes} episodes / {back.num_frames} frames, the run has {info['total_episodes']} / {info['total_frames']}"
                )
            back[0], back[back.num_frames - 1]  # noqa: B018  (the first and last frames decode)
        repos.append(
            {
                "repo_id": repo_id,
                "folder": str(dst),
                "files": files,
                "total_bytes": sum(f["bytes"] for f in files),
                "episodes": back.num_episodes,
                "frames": back.num_frames,
                "license": cfg.license,
                "private": cfg.private,
                "problems": problems,
            }
        )
    doc = {"dry_run": True, "run": str(cfg.run), "namespace": cfg.namespace, "repos": repos}
    (out / "upload.json").write_text(json.dumps(doc, indent=1))
    bad = [p for r in repos for p in r["problems"]]
    if bad:
        raise CollectError(f"the upload would not meet the Hub's limits: {'; '.join(bad)}")
    return doc
