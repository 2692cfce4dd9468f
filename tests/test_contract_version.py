"""The contract version: recorded in every output's provenance, and a dataset or checkpoint of another refused by name."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from hmer_data.dataset_io import PROVENANCE_FILE, DatasetError, check_dataset_contract, dataset_contract
from hmer_data.provenance import provenance
from hmer_data.records import CONTRACT_VERSION, SAME_RECORDS_SINCE, ContractError, check_contract


def test_provenance_records_the_contract_version():
    assert provenance()["contract_version"] == CONTRACT_VERSION


@pytest.mark.parametrize("found", [None, CONTRACT_VERSION])
def test_a_dataset_of_this_contract_or_of_none_recorded_is_read(found):
    check_contract(found, "DIR", "dataset")


@pytest.mark.parametrize("found", [CONTRACT_VERSION - 1, CONTRACT_VERSION + 1, "9", True, 9.0])
def test_a_dataset_of_another_contract_is_refused_by_name(found):
    with pytest.raises(ContractError, match=r"^DIR: a dataset of contract v"):
        check_contract(found, "DIR", "dataset")


def test_checkpoints_are_read_back_to_the_first_contract_with_todays_records():
    for v in range(SAME_RECORDS_SINCE, CONTRACT_VERSION + 1):
        check_contract(v, "CKPT", "checkpoint")
    for v in (SAME_RECORDS_SINCE - 1, CONTRACT_VERSION + 1):
        with pytest.raises(ContractError, match=r"^CKPT: a checkpoint of contract v"):
            check_contract(v, "CKPT", "checkpoint")


def test_a_collected_dataset_records_this_contract_and_bc_refuses_one_of_another(bc_run, tmp_path, capsys):
    from hmer_data.train.cli import main

    assert dataset_contract(bc_run / "place") == CONTRACT_VERSION
    check_dataset_contract(bc_run / "place")
    old = tmp_path / "place"
    shutil.copytree(bc_run / "place", old)
    prov_path = old / "meta" / PROVENANCE_FILE
    prov = json.loads(prov_path.read_text())
    prov["contract_version"] = CONTRACT_VERSION - 1
    prov_path.write_text(json.dumps(prov))
    with pytest.raises(DatasetError, match=f"{old}: a dataset of contract v{CONTRACT_VERSION - 1}"):
        check_dataset_contract(old)
    assert main(["--dataset", str(old), "--expert", "place", "--out", str(tmp_path / "bc"), "--epochs", "1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(old) in err[0] and f"contract v{CONTRACT_VERSION - 1}" in err[0]
    assert not (tmp_path / "bc").exists() or not any((tmp_path / "bc").iterdir())


def test_a_checkpoint_of_a_contract_before_todays_records_is_refused_by_name(tmp_path):
    from hmer_data.policies.learned import checkpoint_contract, load_policy

    pretrained = Path(__file__).resolve().parent.parent / "pretrained"
    ckpt = tmp_path / "ckpt"
    shutil.copytree(pretrained / "place", ckpt / "place")
    assert load_policy(ckpt, "place").kind == "place"  # recorded before versions were: read
    prov_path = ckpt / "place" / "provenance.json"
    prov = json.loads(prov_path.read_text())
    for v in (SAME_RECORDS_SINCE, CONTRACT_VERSION):
        prov_path.write_text(json.dumps({**prov, "contract_version": v}))
        assert checkpoint_contract(ckpt / "place") == v
        assert load_policy(ckpt, "place").kind == "place"
    prov_path.write_text(json.dumps({**prov, "contract_version": SAME_RECORDS_SINCE - 1}))
    with pytest.raises(ContractError, match=f"{ckpt / 'place'}: a checkpoint of contract v{SAME_RECORDS_SINCE - 1}"):
        load_policy(ckpt, "place")
