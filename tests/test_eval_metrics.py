"""Table II's aggregation of episode records: failures counted by what started them."""

from __future__ import annotations

from hmer_data.eval.evaluate import aggregate, episode_result
from hmer_data.eval.report import table_markdown
from hmer_data.planner.runner import EpisodeResult


def _episode(seed: int, success: bool, events: list[str], reason: str = "none", phase: str = "place") -> EpisodeResult:
    return EpisodeResult(
        seed=seed,
        success=success,
        collision=reason.startswith("collision"),
        failure_reason=reason,
        failure_phase=phase,
        skill_failure="",
        cycle_time_s=60.0 if success else float("nan"),
        steps=600,
        releases=[],
        events=[(float(i), e) for i, e in enumerate(events)],
    )


def test_a_failure_counts_by_its_first_recovery_and_one_without_by_where_it_ended():
    results = [
        # set down out of tolerance, then picked again from the slot and hit the rack: started by the release
        _episode(
            0,
            False,
            ["enter:nav_to_pick", "enter:pick", "enter:place", "retry:released_out_of_tolerance", "enter:pick", "retry:pick"],
            "collision_static",
            "pick",
        ),  # fmt: skip
        _episode(1, False, ["enter:nav_to_pick", "enter:nav_to_slot"], "collision_obstacle", "nav_to_slot"),
        _episode(2, True, ["enter:nav_to_pick", "retry:replan", "enter:pick"]),  # recovered: not a failure
        _episode(3, False, ["enter:nav_to_pick", "retry:replan", "enter:nav_to_pick"], "timeout", "nav_to_pick"),
    ]
    m = aggregate(results)
    assert m["failures_by_first_retry"] == {
        "released_out_of_tolerance": 1,
        "none:collision_obstacle@nav_to_slot": 1,
        "replan": 1,
    }
    assert sum(m["failures_by_first_retry"].values()) == m["episodes"] - m["successes"]
    assert m["failures_by_reason_and_phase"]["collision_static@pick"] == 1  # where it ended, kept beside it
    # the records as hmer-eval writes them (events as lists) give the same
    assert aggregate([episode_result(r.to_dict()) for r in results])["failures_by_first_retry"] == m["failures_by_first_retry"]
    table = table_markdown({"hbc": m})
    assert "Failures by what started them" in table and "released_out_of_tolerance 1" in table


def test_no_failures_print_no_attribution():
    m = aggregate([_episode(0, True, ["enter:nav_to_pick"])])
    assert m["failures_by_first_retry"] == {}
    assert "what started them" not in table_markdown({"hbc": m})
