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


def _write_subtasks(folder, by_method):
    folder.mkdir()
    results = {m: [{"task": t, "seed": s, "success": ok, "steps": 10} for (t, s), ok in eps.items()] for m, eps in by_method.items()}
    (folder / "subtasks.json").write_text(json.dumps({"split": "evaluation", "results": results}))
    return folder


def test_sub_task_episodes_pair_by_task_and_seed_with_a_line_per_task(tmp_path):
    # The same seed in two sub-tasks is two scenarios: pairing by seed alone would merge them.
    a = _write_subtasks(tmp_path / "a", {"bc": {("nav", 1): True, ("transport", 1): False, ("nav", 2): True}})
    b = _write_subtasks(tmp_path / "b", {"bc": {("nav", 1): True, ("transport", 1): True, ("nav", 2): False}})
    r = pair(successes(a), successes(b / "subtasks.json"))
    assert (r["scenarios"], r["only_a"], r["only_b"]) == (3, 1, 1)
    out = subprocess.run([sys.executable, "-m", "hmer_data.eval.pair", str(a), str(b)], capture_output=True, text=True)
    lines = out.stdout.splitlines()
    assert out.returncode == 0 and len(lines) == 3, out.stderr
    assert lines[0].startswith("nav: 2 scenarios in both") and "only A 1, only B 0" in lines[0]
    assert lines[1].startswith("transport: 1 scenarios in both") and "only A 0, only B 1" in lines[1]
    assert lines[2].startswith("all sub-tasks: 3 scenarios in both")


def test_a_sub_task_file_with_several_methods_needs_one_named(tmp_path):
    both = {"bc": {("place", 1): True}, "demonstrator": {("place", 1): False}}
    a = _write_subtasks(tmp_path / "a", both)
    with pytest.raises(ValueError, match="--method"):
        successes(a)
    assert successes(a, "demonstrator") == {("place", 1): False}
    with pytest.raises(ValueError, match="no method 'hbc'"):
        successes(a, "hbc")
    out = subprocess.run([sys.executable, "-m", "hmer_data.eval.pair", str(a), str(a), "--method", "bc"], capture_output=True, text=True)
    assert out.returncode == 0 and out.stdout.startswith("1 scenarios in both: A 1 successes, B 1")
    _write(tmp_path / "full.jsonl", {1: True})
    mixed = subprocess.run(
        [sys.executable, "-m", "hmer_data.eval.pair", str(a), str(tmp_path / "full.jsonl"), "--method", "bc"],
        capture_output=True,
        text=True,
    )
    assert mixed.returncode == 2 and "sub-task evaluation" in mixed.stderr
