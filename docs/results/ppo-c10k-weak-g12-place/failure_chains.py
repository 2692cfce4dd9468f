"""What starts each failure of a full-task evaluation: the episode's first planner retry.

``hmer-eval`` classifies a failure by where it ended (``failure_reason``, ``failure_phase``). A
failure often ends far from its start: a placer that sets the load down out of tolerance makes the
planner re-pick it from the slot, and the episode ends in a collision "while picking". This reads
the planner's events of each episode (``retry:<why>``) and counts the failures by their first
retry (``none:<reason>@<phase>`` where the planner never retried), and the successes that
recovered from one.

Run: ``.venv/bin/python failure_chains.py EPISODES.jsonl [EPISODES.jsonl ...]`` (``episodes_*.jsonl``
as hmer-eval and hmer-finetune's evaluations write them).
"""

from __future__ import annotations

import json
import sys
from collections import Counter
from pathlib import Path


def first_retry(record: dict) -> str:
    """The reason of the episode's first planner retry, or ``none:<failure_reason>@<failure_phase>``."""
    for _, event in record["events"]:
        if event.startswith("retry:"):
            return event.split(":", 1)[1]
    return f"none:{record['failure_reason']}@{record['failure_phase']}"


def chains(path: Path) -> tuple[int, int, Counter, Counter]:
    """(episodes, successes, failures by first retry, successes by the retry they recovered from)."""
    records = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    failed = Counter(first_retry(r) for r in records if not r["success"])
    recovered = Counter(first_retry(r) for r in records if r["success"] and any(e.startswith("retry:") for _, e in r["events"]))
    return len(records), sum(bool(r["success"]) for r in records), failed, recovered


def main(paths: list[str]) -> None:
    if not paths:
        sys.exit(__doc__)
    for p in paths:
        n, ok, failed, recovered = chains(Path(p))
        print(f"{p}: {ok}/{n} succeeded")
        print("  failures by first retry:", ", ".join(f"{k} {v}" for k, v in failed.most_common()) or "none")
        print("  successes after a retry:", ", ".join(f"{k} {v}" for k, v in recovered.most_common()) or "none")


if __name__ == "__main__":
    main(sys.argv[1:])
