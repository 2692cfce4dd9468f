"""What starts each failure of a full-task evaluation: the episode's first planner retry.

``hmer-eval`` classifies a failure by where it ended (``failure_reason``, ``failure_phase``). A
failure often ends far from its start: a placer that sets the load down out of tolerance makes the
planner re-pick it from the slot, and the episode ends in a collision "while picking". This reads
the planner's events of each episode (``retry:<why>``) and counts the failures by their first
retry (``none:<reason>@<phase>`` where the planner never retried; hmer-eval's
``failures_by_first_retry``, which also reads records written before it existed), and the
successes that recovered from one.

Run: ``.venv/bin/python failure_chains.py EPISODES.jsonl [EPISODES.jsonl ...]`` (``episodes_*.jsonl``
as hmer-eval and hmer-finetune's evaluations write them).
"""

from __future__ import annotations

import json
import sys
from collections import Counter
from pathlib import Path

from hmer_data.eval.evaluate import aggregate, episode_result


def chains(path: Path) -> tuple[int, int, dict, Counter]:
    """(episodes, successes, failures by first retry (hmer-eval's own count), successes by the retry they recovered from)."""
    results = [episode_result(json.loads(line)) for line in path.read_text().splitlines() if line.strip()]
    m = aggregate(results)
    recovered = Counter(r.first_retry for r in results if r.success and r.first_retry)
    return m["episodes"], m["successes"], m["failures_by_first_retry"], recovered


def main(paths: list[str]) -> None:
    if not paths:
        sys.exit(__doc__)
    for p in paths:
        n, ok, failed, recovered = chains(Path(p))
        print(f"{p}: {ok}/{n} succeeded")
        print("  failures by first retry:", ", ".join(f"{k} {v}" for k, v in failed.items()) or "none")
        print("  successes after a retry:", ", ".join(f"{k} {v}" for k, v in recovered.most_common()) or "none")


if __name__ == "__main__":
    main(sys.argv[1:])
