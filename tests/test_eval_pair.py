"""Pairing two evaluations of the same scenarios (``hmer-eval pair``)."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from hmer_data.eval.pair import pair, successes
from hmer_data.eval.stats import mcnemar_exact


def _write(path, outcomes):
    path.write_text("".join(json.dumps({"seed": s, "success": ok, "cycle_time_s": 1.0}) + "\n" for s, ok in outcomes.items()))
    return path


def test_only_the_shared_scenarios_are_paired_and_the_discordant_ones_counted(tmp_path):
    a = {1: True, 2: True, 3: False, 4: False, 5: True}
    b = {2: False, 3: True, 4: False, 5: True, 6: True}  # 1 and 6 are not shared
    r = pair(successes(_write(tmp_path / "a.jsonl", a)), successes(_write(tmp_path / "b.jsonl", b)))
    assert (r["scenarios"], r["a_successes"], r["b_successes"], r["only_a"], r["only_b"]) == (4, 2, 2, 1, 1)
    assert r["p"] == mcnemar_exact(1, 1) == 1.0
    swapped = pair(successes(tmp_path / "b.jsonl"), successes(tmp_path / "a.jsonl"))
    assert (swapped["only_a"], swapped["only_b"], swapped["p"]) == (r["only_b"], r["only_a"], r["p"])


def test_a_lopsided_pairing_is_significant_and_the_cli_prints_it(tmp_path):
    a = {s: False for s in range(20)}
    b = {s: True for s in range(20)}
    (tmp_path / "b").mkdir()
    _write(tmp_path / "a.jsonl", a)
    _write(tmp_path / "b" / "episodes_hbc.jsonl", b)
    assert pair(a, b)["p"] < 1e-5
    out = subprocess.run(
        [sys.executable, "-m", "hmer_data.eval.pair", str(tmp_path / "a.jsonl"), str(tmp_path / "b")], capture_output=True, text=True
    )
    assert out.returncode == 0 and "only A 0, only B 20" in out.stdout
    sub = subprocess.run(  # hmer-eval pair: the same command
        [sys.executable, "-m", "hmer_data.eval.cli", "pair", str(tmp_path / "a.jsonl"), str(tmp_path / "b")], capture_output=True, text=True
    )
    assert sub.returncode == 0 and sub.stdout == out.stdout


@pytest.mark.parametrize("content", ["not json\n", '{"seed": 1}\n'])
def test_a_file_that_is_not_an_evaluation_is_refused_by_name(tmp_path, content):
    bad = tmp_path / "episodes_x.jsonl"
    bad.write_text(content)
    out = subprocess.run([sys.executable, "-m", "hmer_data.eval.pair", str(bad), str(bad)], capture_output=True, text=True)
    assert out.returncode == 2 and str(bad) in out.stderr and "Traceback" not in out.stderr
