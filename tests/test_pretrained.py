"""The experts that ship with the repository (``pretrained/``): intact, and loadable by today's code.

``make demo`` and ``hmer-eval --checkpoints pretrained`` use them; a change of the record contract
(a manoeuvre or an input more) that leaves them behind must fail here, not in a newcomer's demo.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import pytest

from hmer_data.keys import MANOEUVRES, Expert
from hmer_data.policies.learned import load_policy, policy_dir

PRETRAINED = Path(__file__).resolve().parent.parent / "pretrained"


def _sums() -> dict[str, str]:
    lines = (PRETRAINED / "SHA256SUMS").read_text().splitlines()
    return {name.strip(): digest for digest, name in (line.split(maxsplit=1) for line in lines if line.strip())}


def test_every_shipped_file_matches_its_checksum():
    sums = _sums()
    shipped = {p.relative_to(PRETRAINED).as_posix() for p in PRETRAINED.rglob("*") if p.is_file()} - {"SHA256SUMS", "README.md"}
    assert shipped == set(sums), "pretrained/SHA256SUMS must list exactly the shipped files"
    for name, digest in sums.items():
        assert hashlib.sha256((PRETRAINED / name).read_bytes()).hexdigest() == digest, name


@pytest.mark.parametrize("kind", [e.value for e in Expert])
def test_the_shipped_experts_load_under_todays_record_contract(kind):
    policy = load_policy(PRETRAINED, kind)
    assert policy.kind == kind
    assert policy_dir(PRETRAINED, kind) == PRETRAINED / kind
    assert list(policy.config.get("manoeuvres", [])) == list(MANOEUVRES[Expert(kind)])
