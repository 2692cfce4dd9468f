"""Every tool is an ``hmer-*`` command or sub-command, served by the one command-line helper."""

from __future__ import annotations

import contextlib
import importlib
import io
import tomllib
from pathlib import Path

import pytest

from hmer_data import cli_docs
from hmer_data.command_line import run_command

ROOT = Path(__file__).resolve().parent.parent
SCRIPTS = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]
SUBS = [(prog, sub) for prog, subs in cli_docs.SUBCOMMANDS.items() for sub in subs]


@pytest.mark.parametrize(("prog", "sub"), SUBS, ids=[f"{p} {s}" for p, s in SUBS])
def test_each_sub_command_is_served_by_its_commands_main_under_its_own_name(prog, sub, capsys):
    main = importlib.import_module(SCRIPTS[prog].split(":")[0]).main
    with pytest.raises(SystemExit) as e:
        main([sub, "--help"])
    assert e.value.code == 0
    assert capsys.readouterr().out.startswith(f"usage: {prog} {sub} ")
    assert f"{prog} {sub}" in cli_docs.BY_NAME


@pytest.mark.parametrize(("module", "name"), sorted(cli_docs.MODULE_COMMANDS.items()))
def test_the_older_module_form_still_runs_the_same_parser(module, name, capsys):
    command = cli_docs.BY_NAME[name]
    mod = importlib.import_module(module.removeprefix("python -m "))
    assert mod.__name__ == command.main_module
    with pytest.raises(SystemExit) as e:
        mod.main(["--help"])
    assert e.value.code == 0 and capsys.readouterr().out.startswith(f"usage: {name} ")


class _Failed(RuntimeError):
    pass


def _status(body, **kw) -> tuple[int, str]:
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        status = run_command("hmer-x", [], body, failures=(_Failed,), interrupted="stopped; kept", **kw)
    return status, err.getvalue()


def _raise(e: BaseException):
    def body(args):
        raise e

    return body


def test_a_users_mistake_is_one_line_and_status_2_a_failure_status_1_ctrl_c_130():
    assert _status(_raise(FileNotFoundError("no such run: R\nsecond line"))) == (2, "hmer-x: error: no such run: R\n")
    assert _status(_raise(_Failed("the merge failed"))) == (1, "hmer-x: error: the merge failed\n")
    assert _status(_raise(KeyboardInterrupt())) == (130, "hmer-x: stopped; kept\n")
    assert _status(lambda args: 3) == (3, "")
    assert _status(lambda args: {"a": 1}) == (0, "")
    with pytest.raises(KeyError):  # not ours: a bug keeps its traceback
        _status(_raise(KeyError("k")))
