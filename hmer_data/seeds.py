"""Disjoint seed ranges for collection, tuning and evaluation, and the shipped scenario list.

Every scenario is the env's ``reset(seed)``: the seed fixes the start, cargo and slot poses, cargo
mass, floor friction and the moving obstacles. The ranges never overlap, so a demonstrator tuned on
tuning seeds and a policy trained on collection seeds are evaluated on scenarios neither has seen.
Every entry point that takes a seed, an offset or a count of scenarios checks with
:func:`check_span` that what it will use stays inside its range.
"""

from __future__ import annotations

import json
from importlib import resources

COLLECTION = range(0, 1_000_000)
TUNING = range(1_000_000, 2_000_000)
EVALUATION = range(2_000_000, 3_000_000)
RANGES = {"collection": COLLECTION, "tuning": TUNING, "evaluation": EVALUATION}


def check_span(split: str, offset: int, count: int, what: str | None = None) -> None:
    """Raise ``ValueError`` unless ``count`` seeds from ``offset`` into the ``split`` range lie inside it.

    ``what`` names the input at fault in the message (e.g. ``"--seed 7"``); the message always
    names the range and its bounds.
    """
    seeds = RANGES[split]
    if offset < 0 or offset + count > len(seeds):
        first, last = seeds.start + offset, seeds.start + offset + count - 1
        who = what or f"{count} {split} seeds from offset {offset}"
        raise ValueError(f"{who}: seeds {first} to {last} leave the {split} seed range [{seeds.start}, {seeds.stop})")


def tuning_seeds(episodes: int, offset: int = 0) -> list[int]:
    """Scenarios for tuning the demonstrator and hyper-parameters: never used to report results."""
    if episodes <= 0 or offset < 0:
        raise ValueError("episodes must be positive and offset >= 0")
    check_span("tuning", offset, episodes)
    return [TUNING.start + offset + i for i in range(episodes)]


def evaluation_seeds(episodes: int, offset: int = 0) -> list[int]:
    """The evaluation scenarios: ``episodes`` seeds starting ``offset`` into the shipped list.

    The first 500 are listed in ``scenarios_v0.json`` (the paper's 500 evaluation trials); beyond
    that the range continues in order.
    """
    if episodes <= 0:
        raise ValueError(f"episodes must be positive, got {episodes}")
    if offset < 0:
        raise ValueError(f"seed offset must be >= 0, got {offset}")
    check_span("evaluation", offset, episodes)
    shipped = json.loads(resources.files("hmer_data").joinpath("scenarios_v0.json").read_text())["seeds"]
    return [shipped[i] if i < len(shipped) else EVALUATION.start + i for i in range(offset, offset + episodes)]
