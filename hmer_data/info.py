"""A LeRobot dataset's ``meta/info.json``, checked before anything reads inside it.

A hand-edited, truncated or foreign ``info.json`` would otherwise surface deep in a reader as a
``KeyError`` or ``TypeError``; :func:`read_info` turns it into one line naming the file.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

INFO = Path("meta") / "info.json"


class DatasetInfoError(ValueError):
    """A dataset's ``meta/info.json`` that is missing, not JSON, or not shaped as LeRobot writes it."""


def read_info(root: Path) -> dict[str, Any]:
    """The parsed ``root/meta/info.json``, with its ``features`` each a ``{dtype, shape}`` mapping.

    Raises :class:`DatasetInfoError` (a one-line message naming the file) on anything else.
    """
    path = Path(root) / INFO
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise DatasetInfoError(f"{path} does not exist: {root} is not a LeRobot dataset") from None
    except (OSError, UnicodeDecodeError) as e:
        raise DatasetInfoError(f"{path} cannot be read: {e}") from None
    try:
        info = json.loads(text)
    except json.JSONDecodeError as e:
        raise DatasetInfoError(f"{path} is not valid JSON ({e.msg} at line {e.lineno}, column {e.colno})") from None
    if not isinstance(info, dict):
        raise DatasetInfoError(f"{path} must hold a JSON object, not {type(info).__name__}")
    features = info.get("features")
    if not isinstance(features, dict):
        got = "nothing" if features is None else type(features).__name__
        raise DatasetInfoError(f"{path}: 'features' must map each feature name to its dtype and shape, got {got}")
    for name, spec in features.items():
        if not (isinstance(spec, dict) and isinstance(spec.get("dtype"), str) and _is_shape(spec.get("shape"))):
            raise DatasetInfoError(f"{path}: feature {name!r} must have a string 'dtype' and a list of integers as 'shape', got {spec!r}")
    for key in ("total_episodes", "total_frames"):
        if key in info and not _is_count(info[key]):
            raise DatasetInfoError(f"{path}: {key!r} must be a non-negative integer, got {info[key]!r}")
    return info


def _is_shape(shape: Any) -> bool:
    return isinstance(shape, list | tuple) and all(_is_count(n) for n in shape)


def _is_count(n: Any) -> bool:
    return isinstance(n, int) and not isinstance(n, bool) and n >= 0
