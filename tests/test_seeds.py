"""The seed ranges stay apart: every entry point refuses a seed, offset or count that would leave its range."""

from __future__ import annotations

import sys
from types import SimpleNamespace

import pytest

from hmer_data.seeds import COLLECTION, EVALUATION, TUNING, evaluation_seeds, tuning_seeds


def _one_line_error(capsys, prog: str, *words: str) -> str:
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith(f"{prog}: error:"), err
    for w in words:
        assert w in err, err
    return err


def _config_error(capsys, *words: str) -> None:
    """A refusal of the config's own checks, which tyro prints boxed and wrapped (exit status 2)."""
    err = " ".join(w for w in capsys.readouterr().err.split() if w.strip("│╭╮╰╯─-"))
    for w in words:
        assert w in err, err


# -- the ranges themselves -------------------------------------------------------------------------
@pytest.mark.parametrize(("seeds", "rng", "name"), [(tuning_seeds, TUNING, "tuning"), (evaluation_seeds, EVALUATION, "evaluation")])
def test_seed_lists_end_where_their_range_does(seeds, rng, name):
    assert seeds(2, len(rng) - 2) == [rng.stop - 2, rng.stop - 1]
    with pytest.raises(ValueError, match=f"leave the {name} seed range \\[{rng.start}, {rng.stop}\\)"):
        seeds(3, len(rng) - 2)
    with pytest.raises(ValueError, match=name):
        seeds(1, len(rng))


def test_the_ranges_are_disjoint_and_their_lists_stay_inside():
    assert COLLECTION.stop <= TUNING.start and TUNING.stop <= EVALUATION.start
    assert set(tuning_seeds(600)) <= set(TUNING) and set(evaluation_seeds(600)) <= set(EVALUATION)


# -- hmer-eval and the sub-task evaluation ---------------------------------------------------------
@pytest.mark.parametrize(
    ("split", "args"),
    [
        ("evaluation", ["--seed", str(len(EVALUATION) - 1), "--episodes", "2"]),
        ("tuning", ["--seed", str(len(TUNING)), "--episodes", "1"]),
        ("evaluation", ["--seed", "-1"]),
    ],
)
def test_hmer_eval_refuses_an_offset_past_its_split(split, args, capsys, monkeypatch, tmp_path):
    from hmer_data.eval import cli

    monkeypatch.setattr(sys, "argv", ["hmer-eval", "--split", split, *args, "--out", str(tmp_path / "out")])
    with pytest.raises(SystemExit) as e:
        cli.main()
    assert e.value.code == 2
    rng = {"evaluation": EVALUATION, "tuning": TUNING}[split]
    _config_error(capsys, f"{split} seed range [{rng.start}, {rng.stop})", "--seed")
    assert not (tmp_path / "out").exists()


def test_hmer_eval_takes_the_last_scenarios_of_its_split():
    from hmer_data.eval.cli import EvalConfig

    assert EvalConfig(seed=len(TUNING) - 1, episodes=1, split="tuning").seed == len(TUNING) - 1


def test_subtask_evaluation_refuses_more_episodes_than_its_split_holds(capsys, monkeypatch, tmp_path):
    from hmer_data.eval import subtasks

    args = ["--methods", "rule-based", "--split", "tuning", "--episodes", str(len(TUNING) + 1), "--out", str(tmp_path / "out")]
    monkeypatch.setattr(sys, "argv", ["subtasks", *args])
    with pytest.raises(SystemExit) as e:
        subtasks.main()
    assert e.value.code == 2
    _config_error(capsys, "--episodes", f"tuning seed range [{TUNING.start}, {TUNING.stop})")
    assert not (tmp_path / "out").exists()


# -- hmer-dagger -------------------------------------------------------------------------------------
def _dagger(tmp_path, *args: str) -> list[str]:
    return ["--dataset", str(tmp_path), "--checkpoints", str(tmp_path / "no-experts"), "--out", str(tmp_path / "out"), *args]


@pytest.mark.parametrize(
    ("args", "words"),
    [
        (["--seed", "5"], ["--seed 5", f"collection seed range [{COLLECTION.start}, {COLLECTION.stop})", "0 to 4"]),
        (["--seed", "-1"], ["--seed -1", "collection seed range"]),
        (["--episodes-per-round", "1001"], ["--episodes-per-round 1001", "[500000, 600000)"]),
        (["--seed", "4", "--rounds", "100"], ["--rounds 100", "[900000, 1000000)"]),
        (["--eval-episodes", str(len(TUNING) + 1)], ["--eval-episodes", "tuning seed range"]),
    ],
)
def test_hmer_dagger_refuses_rollouts_outside_its_seed_block(args, words, tmp_path, capsys):
    from hmer_data.dagger.cli import main

    assert main(_dagger(tmp_path, *args)) == 2
    _one_line_error(capsys, "hmer-dagger", *words)


def test_hmer_dagger_takes_its_last_seed_block_whole(tmp_path, capsys):
    """The largest settings inside the range pass the seed checks (and stop at the missing experts instead)."""
    from hmer_data.dagger.cli import main
    from hmer_data.dagger.loop import DaggerConfig

    assert main(_dagger(tmp_path, "--seed", "4", "--rounds", "99", "--episodes-per-round", "1000")) == 2
    err = _one_line_error(capsys, "hmer-dagger")
    assert "seed" not in err, err
    # what those settings roll out: up to the top of the collection range, never past it
    last = SimpleNamespace(seed=4, episodes_per_round=1000)
    assert max(DaggerConfig.rollout_seeds(last, 99)) == COLLECTION.stop - 1


def test_the_dagger_curve_refuses_more_episodes_than_its_split_holds(tmp_path, capsys, monkeypatch):
    from hmer_data.dagger import curve

    args = ["--runs", str(tmp_path), "--out", str(tmp_path / "out"), "--episodes", str(len(EVALUATION) + 1)]
    assert curve.main(args) == 2
    _one_line_error(capsys, "hmer-dagger curve", f"evaluation seed range [{EVALUATION.start}, {EVALUATION.stop})")
    assert not (tmp_path / "out").exists()


# -- hmer-finetune -----------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("args", "words"),
    [
        (["--seed", "5"], ["--seed 5", f"collection seed range [{COLLECTION.start}, {COLLECTION.stop})"]),
        (["--eval-episodes", str(len(TUNING) + 1)], ["--eval-episodes", f"tuning seed range [{TUNING.start}, {TUNING.stop})"]),
    ],
)
def test_hmer_finetune_refuses_seeds_outside_its_ranges(args, words, tmp_path, capsys):
    from hmer_data.finetune.cli import main

    with pytest.raises(SystemExit) as e:
        main(["--checkpoints", str(tmp_path), "--out", str(tmp_path / "out"), *args])
    assert e.value.code == 2
    _config_error(capsys, *words)
    assert not (tmp_path / "out").exists()


def test_hmer_finetune_takes_the_last_seed():
    from hmer_data.finetune.run import TRAINING_SEEDS_START, FinetuneConfig

    cfg = FinetuneConfig(out="x", checkpoints="x", seed=4)
    assert TRAINING_SEEDS_START + 100_000 * cfg.seed < COLLECTION.stop


# -- hmer-collect -------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "args",
    [["--seed", str(COLLECTION.stop)], ["--seed", str(COLLECTION.stop - 1), "--trajectories", "2"], ["--seed", "-1"]],
)
def test_hmer_collect_refuses_seeds_outside_the_collection_range(args, tmp_path, capsys):
    from hmer_data.collect.cli import main

    assert main(["--out", str(tmp_path / "out"), *args]) == 2
    _one_line_error(capsys, "hmer-collect", "--seed", f"collection seed range [{COLLECTION.start}", f"{COLLECTION.stop}")
    assert not (tmp_path / "out").exists()
