"""``hmer-eval pair A B``: two evaluations of the same scenarios, paired (``python -m hmer_data.eval.pair`` is the same).

Each of ``A`` and ``B`` is an ``episodes_<method>.jsonl`` that hmer-eval wrote (or its folder, when
it holds one such file). Prints the scenarios both ran, the successes of each, those only one of
them succeeded in, and the two-sided exact McNemar p-value: the paired figures of docs/results.md.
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


def episodes_file(path: Path) -> Path:
    if path.is_dir():
        found = sorted(path.glob("episodes_*.jsonl"))
        if len(found) != 1:
            raise ValueError(f"{path} holds {len(found)} episodes_*.jsonl files; name one")
        return found[0]
    if not path.is_file():
        raise ValueError(f"{path}: no such file or folder")
    return path


def successes(path: Path) -> dict[int, bool]:
    """Seed -> success of every episode in one ``episodes_*.jsonl``."""
    out: dict[int, bool] = {}
    for n, line in enumerate(episodes_file(path).read_text().splitlines(), 1):
        if line.strip():
            try:
                e = json.loads(line)
                out[int(e["seed"])] = bool(e["success"])
            except (ValueError, KeyError, TypeError):
                raise ValueError(f"{path}: line {n} is not an episode record with a seed and a success") from None
    return out


def pair(a: dict[int, bool], b: dict[int, bool]) -> dict[str, float | int]:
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


def report(cfg: PairConfig) -> None:
    """Print the pairing of ``cfg.a`` and ``cfg.b``."""
    r = pair(successes(cfg.a), successes(cfg.b))
    if r["scenarios"] == 0:
        raise ValueError("the two evaluations share no scenario")
    print(
        f"{r['scenarios']} scenarios in both: A {r['a_successes']} successes, B {r['b_successes']}; "
        f"only A {r['only_a']}, only B {r['only_b']}; exact McNemar p = {r['p']:.2g}"
    )


def main(argv: Sequence[str] | None = None) -> int:
    return run_command(PROG, argv, lambda args: report(parse(PairConfig, args, PROG)))


if __name__ == "__main__":
    sys.exit(main())
