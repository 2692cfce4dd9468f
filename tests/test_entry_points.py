"""Entry points on malformed datasets: one line naming the file at fault, exit status 2, nothing written."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from hmer_data.dataset_io import DatasetInfoError, read_info

MALFORMED_INFO = {
    "features-not-a-mapping": '{"features": 3}',
    "not-json": "{features: ",
    "not-an-object": "[1, 2]",
    "no-features": '{"fps": 10}',
    "shape-not-a-list": '{"features": {"action": {"dtype": "float32", "shape": 4}}}',
    "feature-not-a-mapping": '{"features": {"action": "float32"}}',
    "frames-not-a-count": '{"features": {}, "total_frames": "many"}',
}


def _train_bc(argv: list[str], capsys) -> str:
    from hmer_data.train.cli import main

    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("hmer-train-bc: error:"), err
    return err


@pytest.mark.parametrize("expert", ["place", "flat"])
@pytest.mark.parametrize("text", MALFORMED_INFO.values(), ids=MALFORMED_INFO.keys())
def test_train_bc_names_a_malformed_info_json(tmp_path, capsys, text, expert):
    info = tmp_path / "run" / ("full" if expert == "flat" else expert) / "meta" / "info.json"
    info.parent.mkdir(parents=True)
    info.write_text(text)
    err = _train_bc(["--dataset", str(tmp_path / "run"), "--expert", expert, "--out", str(tmp_path / "out")], capsys)
    assert str(info) in err, err
    assert not (tmp_path / "out").exists()


def test_train_bc_names_a_malformed_stats_json(bc_run, tmp_path, capsys):
    place = tmp_path / "place"
    shutil.copytree(bc_run / "place", place)
    (place / "meta" / "stats.json").write_text('{"action": ')
    err = _train_bc(["--dataset", str(place), "--expert", "place", "--out", str(tmp_path / "out"), "--epochs", "1"], capsys)
    assert str(place / "meta" / "stats.json") in err and "not valid JSON" in err, err


@pytest.mark.parametrize("dataset", ["nav", "pick", "place", "full"])
def test_read_info_returns_a_collected_dataset_info_as_stored(bc_run, dataset):
    root = bc_run / dataset
    assert read_info(root) == json.loads((root / "meta" / "info.json").read_text())


def test_read_info_names_a_missing_file(tmp_path):
    with pytest.raises(DatasetInfoError, match="meta/info.json does not exist"):
        read_info(tmp_path)


def test_hmer_eval_names_a_corrupt_checkpoint_in_one_line_before_it_starts(tmp_path, capsys):
    from hmer_data.eval.cli import main

    pretrained = Path(__file__).resolve().parent.parent / "pretrained"
    ckpt = tmp_path / "ckpt"
    for e in ("nav", "pick", "place"):
        shutil.copytree(pretrained / e, ckpt / e)
    (ckpt / "pick" / "config.json").write_text("{not json")
    out = tmp_path / "out"
    assert main(["--method", "hbc", "--checkpoints", str(ckpt), "--episodes", "1", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("hmer-eval: error:") and str(ckpt / "pick" / "config.json") in err[0], err
    assert not out.exists()
