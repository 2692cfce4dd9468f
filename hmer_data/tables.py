"""The CSV tables the tools write beside their outputs (metrics per epoch, per update, per round).

One writer for all of them: a table is written whole to a temporary file and moved into place
(an interruption leaves the previous table, never half of one), or grown a row at a time (a
crash loses at most the row being written). Columns are every row's keys in order of first
appearance: a run resumed from an older version, which logged fewer columns, gains the new ones.
"""

from __future__ import annotations

import csv
import os
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any


def write_csv(path: str | Path, rows: Iterable[Mapping[str, Any]]) -> Path:
    """Write ``rows`` to ``path`` as one CSV table, atomically; returns ``path``."""
    path, rows = Path(path), list(rows)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    with tmp.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(dict.fromkeys(k for r in rows for k in r)), restval="")
        w.writeheader()
        w.writerows(rows)
    tmp.replace(path)
    return path


def write_text_atomic(path: str | Path, text: str) -> Path:
    """Write ``text`` to ``path`` whole or not at all (a temporary file moved into place); returns ``path``."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    tmp.write_text(text)
    tmp.replace(path)
    return path


def append_csv(path: str | Path, row: Mapping[str, Any]) -> None:
    """Add one row to the table at ``path`` (its header first if the table is new), flushed to disk."""
    path = Path(path)
    new = not path.exists() or path.stat().st_size == 0
    if not new and set(row) - set(_header(path)):  # a column the table lacks (a resumed run of a newer version): rewrite it whole
        write_csv(path, [*read_csv(path), row])
        return
    with path.open("a", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(row) if new else _header(path), restval="")
        if new:
            w.writeheader()
        w.writerow(row)


def read_csv(path: str | Path) -> list[dict[str, str]]:
    with Path(path).open(newline="") as f:
        return list(csv.DictReader(f))


def _header(path: Path) -> list[str]:
    with path.open(newline="") as f:
        return next(csv.reader(f))
