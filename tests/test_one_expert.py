"""A tool asked about one expert loads only that expert: with only a placer trained, the sub-task
evaluation of ``place`` and a DAgger run on the placer work, and asking for another expert is a
one-line error naming it."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PY = sys.executable
HANG = 3600  # s: a hang fails the test; a busy machine does not


def _run(*args: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "MUJOCO_GL": "egl", "HF_HUB_OFFLINE": "1", "PYTHONPATH": str(ROOT)}
    return subprocess.run([PY, *args], capture_output=True, text=True, env=env, cwd=ROOT, timeout=HANG)


@pytest.fixture
def only_placer(tmp_path) -> Path:
    ckpt = tmp_path / "only-place"
    shutil.copytree(ROOT / "pretrained" / "place", ckpt / "place")
    return ckpt


def _refused(p: subprocess.CompletedProcess, *words: str) -> None:
    """Exit status 2 with a message holding ``words`` (one line, or tyro's box for a config's own check), no traceback."""
    text = " ".join(p.stderr.replace("│", " ").split())
    assert p.returncode == 2 and "Traceback" not in p.stderr, p.stderr[-2000:]
    assert all(w in text for w in words), text


def test_the_sub_task_evaluation_of_the_placer_needs_only_the_placer(only_placer, tmp_path):
    out = tmp_path / "sub"
    common = ["-m", "hmer_data.eval.cli", "subtasks", "--checkpoints", str(only_placer), "--methods", "bc", "--episodes", "1"]
    p = _run(*common, "--tasks", "place", "--split", "tuning", "--workers", "1", "--out", str(out))
    assert p.returncode == 0, p.stderr[-3000:]
    doc = json.loads((out / "subtasks.json").read_text())
    assert list(doc["summary"]["bc"]) == ["place"] and len(doc["results"]["bc"]) == 1
    _refused(_run(*common, "--tasks", "pick", "--out", str(tmp_path / "pick")), "no saved pick policy")
    assert not (tmp_path / "pick").exists()


def test_dagger_on_the_placer_needs_only_the_placer(bc_run, only_placer, tmp_path):
    out = tmp_path / "dagger"
    common = ["-m", "hmer_data.dagger.cli", "--dataset", str(bc_run), "--checkpoints", str(only_placer), "--rounds", "1"]
    common += ["--episodes-per-round", "1", "--epochs", "1", "--eval-episodes", "1", "--workers", "1", "--no-progress"]
    p = _run(*common, "--experts", "place", "--out", str(out))
    assert p.returncode == 0, p.stderr[-3000:]
    for k in (0, 1):
        assert sorted(d.name for d in (out / f"round-{k}").iterdir() if d.name in ("nav", "pick", "place")) == ["place"]
    state = json.loads((out / "round-1" / "round.json").read_text())
    assert list(state["checkpoint_hashes"]) == ["place"] and list(state["eval"]["summary"]) == ["place"]
    assert json.loads((out / "selected" / "selected.json").read_text())["rounds"].keys() == {"place"}
    _refused(_run(*common, "--experts", "nav", "--out", str(tmp_path / "nav")), "hmer-dagger: error:", "no saved nav policy")
    # On the full task every expert acts, so every one is needed.
    _refused(
        _run(*common, "--experts", "place", "--tasks", "full", "--out", str(tmp_path / "full")),
        "hmer-dagger: error:",
        "no saved nav policy",
    )
