"""A run's checksum manifest, ``RUN/SHA256SUMS``: written as the collection ends, extended by ``render``.

``hmer-collect verify`` checks a run or a copy of it against it; ``sha256sum -c SHA256SUMS`` reads
it too. The writers and the checker share only this module.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

MANIFEST = "SHA256SUMS"
RECORD = "collect.json"


def dataset_dirs(run: Path) -> list[Path]:
    """The run's dataset folders (each holds meta/info.json), in name order; the shards are not among them."""
    return sorted(p for p in run.iterdir() if p.is_dir() and p.name != "shards" and (p / "meta" / "info.json").is_file())


def manifest_files(run: Path) -> list[str]:
    out = [RECORD] if (run / RECORD).is_file() else []
    for d in dataset_dirs(run):
        out += sorted(str(p.relative_to(run)) for p in d.rglob("*") if p.is_file())
    return out


def sha256(path: Path, chunk: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


def write_manifest(run: Path) -> Path:
    """Write ``RUN/SHA256SUMS`` (``sha256sum -c`` reads it) over ``collect.json`` and every dataset file; atomically."""
    run = Path(run)
    lines = [f"{sha256(run / rel)}  {rel}\n" for rel in manifest_files(run)]
    tmp = run / f".{MANIFEST}.tmp-{os.getpid()}"
    tmp.write_text("".join(lines))
    os.replace(tmp, run / MANIFEST)
    return run / MANIFEST


def add_to_manifest(run: Path, folder: Path) -> None:
    """Add the files of a new dataset ``folder`` of ``run`` to its manifest, if it has one; the entries already there stay."""
    run = Path(run)
    if not (run / MANIFEST).is_file():
        return
    entries = read_manifest(run)
    for p in sorted(Path(folder).rglob("*")):
        if p.is_file():
            rel = str(p.relative_to(run))
            entries[rel] = sha256(p)
    tmp = run / f".{MANIFEST}.tmp-{os.getpid()}"
    tmp.write_text("".join(f"{d}  {rel}\n" for rel, d in entries.items()))
    os.replace(tmp, run / MANIFEST)


def read_manifest(run: Path) -> dict[str, str]:
    entries = {}
    for n, line in enumerate((run / MANIFEST).read_text().splitlines(), 1):
        digest, sep, rel = line.partition("  ")
        if not sep or len(digest) != 64:
            raise ValueError(f"{run / MANIFEST} line {n} is not '<sha256>  <path>'")
        entries[rel] = digest
    return entries
