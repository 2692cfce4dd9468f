"""``hmer-eval pair A B``: two evaluations of the same scenarios, paired (``python -m hmer_data.eval.pair`` is the same).

Each of ``A`` and ``B`` is an ``episodes_<method>.jsonl`` that hmer-eval wrote (or its folder, when
it holds one such file), or the ``subtasks.json`` of ``hmer-eval subtasks`` (or its folder), whose
episodes pair by sub-task and seed. Prints the scenarios both ran, the successes of each, those only
one of them succeeded in, and the two-sided exact McNemar p-value: the paired figures of
docs/results.md; for sub-tasks also a line per sub-task.
"""

from __future__ import annotations

import json
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import tyro

from hmer_data.command_line import parse, run_command
from hmer_data.eval.stats import paired_successes


@dataclass
class PairConfig:
    """Two evaluations of the same scenarios, paired by seed (exact McNemar on success)."""

    a: tyro.conf.Positional[Path]
    """An hmer-eval ``episodes_<method>.jsonl``, or a folder holding exactly one."""
    b: tyro.conf.Positional[Path]
    """The same for the other evaluation."""
    method: str | None = None
    """The method to read from a ``subtasks.json`` that holds several (each side must hold it)."""


SUBTASKS_FILE = "subtasks.json"


def episodes_file(path: Path) -> Path:
    if path.is_dir():
        if (path / SUBTASKS_FILE).is_file():
            return path / SUBTASKS_FILE
        found = sorted(path.glob("episodes_*.jsonl"))
        if len(found) != 1:
            raise ValueError(f"{path} holds {len(found)} episodes_*.jsonl files and no {SUBTASKS_FILE}; name one")
        return found[0]
    if not path.is_file():
        raise ValueError(f"{path}: no such file or folder")
    return path


def successes(path: Path, method: str | None = None) -> dict:
    """The success of every episode: by seed in an ``episodes_*.jsonl``, by (sub-task, seed) in a ``subtasks.json``."""
    path = episodes_file(path)
    if path.suffix == ".json":
        return _subtask_successes(path, method)
    out: dict[int, bool] = {}
    for n, line in enumerate(path.read_text().splitlines(), 1):
        if line.strip():
            try:
                e = json.loads(line)
                out[int(e["seed"])] = bool(e["success"])
            except (ValueError, KeyError, TypeError):
                raise ValueError(f"{path}: line {n} is not an episode record with a seed and a success") from None
    return out


def _subtask_successes(path: Path, method: str | None) -> dict[tuple[str, int], bool]:
    try:
        results = json.loads(path.read_text())["results"]
        if not isinstance(results, dict):
            raise TypeError
    except (ValueError, KeyError, TypeError):
        raise ValueError(f"{path} is not the results of hmer-eval subtasks (no 'results' by method)") from None
    if method is None:
        if len(results) != 1:
            raise ValueError(f"{path} holds the methods {', '.join(sorted(results))}; name one with --method")
        (method,) = results
    if method not in results:
        raise ValueError(f"{path} holds no method {method!r} (it holds {', '.join(sorted(results)) or 'none'})")
    try:
        return {(str(e["task"]), int(e["seed"])): bool(e["success"]) for e in results[method]}
    except (KeyError, TypeError, ValueError):
        raise ValueError(f"{path}: the {method} results are not episode records with a task, a seed and a success") from None


def pair(a: dict, b: dict) -> dict[str, float | int]:
    """``stats.paired_successes`` over the seeds both ran, with each side's successes."""
    r = paired_successes(a, b)
    return {
        "scenarios": r["scenarios"],
        "a_successes": r["both_succeed"] + r["only_first"],
        "b_successes": r["both_succeed"] + r["only_second"],
        "only_a": r["only_first"],
        "only_b": r["only_second"],
        "p": r["mcnemar_p"],
    }


PROG = "hmer-eval pair"


def _line(r: dict[str, float | int]) -> str:
    return (
        f"{r['scenarios']} scenarios in both: A {r['a_successes']} successes, B {r['b_successes']}; "
        f"only A {r['only_a']}, only B {r['only_b']}; exact McNemar p = {r['p']:.2g}"
    )


def report(cfg: PairConfig) -> None:
    """Print the pairing of ``cfg.a`` and ``cfg.b``."""
    a, b = successes(cfg.a, cfg.method), successes(cfg.b, cfg.method)
    if any(isinstance(k, tuple) for k in a) != any(isinstance(k, tuple) for k in b):
        raise ValueError("one side is a sub-task evaluation and the other a full-task one; they share no scenario")
    r = pair(a, b)
    if r["scenarios"] == 0:
        raise ValueError("the two evaluations share no scenario")
    tasks = sorted({k[0] for k in a if isinstance(k, tuple)} & {k[0] for k in b if isinstance(k, tuple)})
    if len(tasks) > 1:
        for t in tasks:
            print(f"{t}: " + _line(pair({k: v for k, v in a.items() if k[0] == t}, {k: v for k, v in b.items() if k[0] == t})))
        print("all sub-tasks: " + _line(r))
    else:
        print(_line(r))


def main(argv: Sequence[str] | None = None) -> int:
    return run_command(PROG, argv, lambda args: report(parse(PairConfig, args, PROG)))


if __name__ == "__main__":
    sys.exit(main())
