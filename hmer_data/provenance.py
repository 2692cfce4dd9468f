"""Provenance records written beside every output: what made it, with which code and packages."""

from __future__ import annotations

import hashlib
import json
import platform
import subprocess
import sys
from datetime import UTC, datetime
from importlib import metadata
from pathlib import Path
from typing import Any

PACKAGES = ("hmer-data", "mujoco", "gymnasium", "numpy", "lerobot", "torch", "rerun-sdk", "opencv-python-headless")


def git_commit() -> str | None:
    root = Path(__file__).resolve().parent.parent
    try:
        out = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5, check=True)
        dirty = subprocess.run(
            ["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"], capture_output=True, text=True, timeout=5
        )
        return out.stdout.strip() + ("-dirty" if dirty.stdout.strip() else "")
    except (OSError, subprocess.SubprocessError):
        return None


def package_versions() -> dict[str, str | None]:
    out: dict[str, str | None] = {}
    for name in PACKAGES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = None
    return out


def model_hash() -> str:
    """SHA-256 of the env's compiled MJCF: changes with any change of the physics model."""
    from hmer_data.envs.scene import build_mjcf

    return hashlib.sha256(build_mjcf().encode()).hexdigest()[:16]


def refuse_nonempty(out: Path, force: bool) -> None:
    """Raise ``FileExistsError`` if ``out`` exists and is not empty, unless ``force``.

    The CLIs that write into ``--out`` call it first: nothing a user made is written over unasked.
    A file at ``out`` is refused even with ``force``: the output is a folder.
    """
    if out.exists() and not out.is_dir():
        raise FileExistsError(f"{out} is a file, not a folder; choose another --out")
    if out.exists() and any(out.iterdir()) and not force:
        raise FileExistsError(f"{out} exists and is not empty; choose another --out or pass --force")


def changed_settings(before: dict[str, Any], cfg: Any, free: tuple[str, ...], predates: dict[str, Any] | None = None) -> list[str]:
    """The settings of dataclass ``cfg`` that differ from a run's saved ``before`` (its ``asdict``).

    ``free`` names the settings a resumed run may change. A setting the saved run predates counts
    at its default, so adding an option does not make older runs unresumable, unless ``predates``
    gives the value such runs ran with (dotted for a nested config: ``{"ppo.actor_lr": None}``),
    as it must where a new option's default changes what older runs did. A nested config's
    differences are named as ``ppo.name``.
    """
    from dataclasses import MISSING, asdict, fields, is_dataclass

    def default(f: Any) -> Any:
        if f.default is not MISSING:
            return f.default
        if f.default_factory is not MISSING:
            v = f.default_factory()
            return asdict(v) if is_dataclass(v) else v
        return MISSING

    now = json.loads(json.dumps(asdict(cfg), default=str))
    defaults = json.loads(json.dumps({f.name: d for f in fields(cfg) if (d := default(f)) is not MISSING}, default=str))
    old = json.loads(json.dumps(predates or {}, default=str))

    def saved(k: str) -> Any:
        v = before.get(k, old.get(k, defaults.get(k)))
        if isinstance(v, dict) and isinstance(defaults.get(k), dict):  # a nested config: its newer settings too
            older = {n.split(".", 1)[1]: x for n, x in old.items() if n.startswith(k + ".")}
            return {**defaults[k], **older, **v}
        return v

    out = []
    for k in now:
        was = saved(k)
        if k in free or was == now[k]:
            continue
        if isinstance(was, dict) and isinstance(now[k], dict):
            out += [f"{k}.{n}" for n in now[k] if was.get(n) != now[k][n]]
        else:
            out.append(k)
    return out


def provenance(extra: dict[str, Any] | None = None) -> dict[str, Any]:
    from hmer_data.envs.forklift_env import ENV_ID, ENV_VERSION
    from hmer_data.records import CONTRACT_VERSION

    rec = {
        "created": datetime.now(UTC).isoformat(timespec="seconds"),
        "env_id": ENV_ID,
        "env_version": ENV_VERSION,
        "contract_version": CONTRACT_VERSION,
        "model_hash": model_hash(),
        "physics_timestep_s": 0.001,
        "git_commit": git_commit(),
        "python": sys.version.split()[0],
        "platform": platform.platform(),
        "packages": package_versions(),
    }
    if extra:
        rec.update(extra)
    return rec
