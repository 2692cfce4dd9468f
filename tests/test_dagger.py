"""hmer-dagger: the learners' own states labelled by the demonstrator, as LeRobot datasets, resumable.

Runs on the session's small collection (``bc_run``) and its BC experts (``trained``).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
from conftest import wait_for

from hmer_data.keys import ACTION, Expert

ROOT = Path(__file__).resolve().parent.parent


def _cfg(bc_run, trained, out, **kw):
    from hmer_data.dagger.loop import DaggerConfig

    base = dict(
        dataset=(bc_run,),
        checkpoints=trained,
        out=out,
        experts=("place",),
        rounds=1,
        episodes_per_round=2,
        epochs=1,
        eval_episodes=1,
        workers=1,
        progress=False,
    )
    return DaggerConfig(**{**base, **kw})


@pytest.fixture(scope="module")
def dagger_run(bc_run, trained, tmp_path_factory) -> Path:
    from hmer_data.dagger.loop import run_dagger

    out = tmp_path_factory.mktemp("dagger") / "run"
    run_dagger(_cfg(bc_run, trained, out, beta=0.5))
    return out


def test_round_datasets_load_and_their_labels_are_the_demonstrators(dagger_run):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from hmer_data.dagger.writer import EXECUTED_ACTION, EXECUTED_BY
    from hmer_data.keys import OBS_ENV_STATE
    from hmer_data.planner.demonstrator import demonstrator_action
    from hmer_data.records import RECORD_KEYS, split_environment_state

    root = dagger_run / "round-1" / "data" / "place"
    ds = LeRobotDataset("local/dagger_round1_place", root=root)
    assert ds.num_episodes == 2 and len(ds) > 0
    executed_by = []
    for i in range(len(ds)):
        f = ds[i]
        # LeRobot's own loader gives the environment state; the record's other fields are cut from it
        parts = split_environment_state(Expert.PLACE, f[OBS_ENV_STATE].numpy())
        rec = {k: parts[k] if k in parts else f[k].numpy().astype(np.float32) for k in RECORD_KEYS[Expert.PLACE]}
        label = f[ACTION].numpy()
        assert np.array_equal(label, demonstrator_action("place", rec)), i
        by = int(f[EXECUTED_BY])
        executed_by.append(by)
        if by == 1:  # the demonstrator acted: what was executed is the label
            assert np.array_equal(f[EXECUTED_ACTION].numpy(), label)
    assert set(executed_by) == {0, 1}  # beta 0.5 mixes both controllers
    # the curve and every round's experts are there, loadable by hmer-eval's layout
    curve = (dagger_run / "curve.csv").read_text().splitlines()
    assert curve[0].startswith("round,") and len(curve) == 3  # rounds 0 and 1, the place sub-task
    assert (dagger_run / "curve.png").stat().st_size > 0
    from hmer_data.policies.learned import load_policy

    for k in (0, 1):
        for e in ("nav", "pick", "place"):
            assert load_policy(dagger_run / f"round-{k}", e).kind == e
    # the selected experts: place from its best tuning round (a tie goes to round 1), the rest from round 0
    rows = [r.split(",") for r in curve[1:]]
    best = max(range(2), key=lambda k: (float(rows[k][5]), k))
    chosen = json.loads((dagger_run / "selected" / "selected.json").read_text())["rounds"]
    assert {e: c["round"] for e, c in chosen.items()} == {"nav": 0, "pick": 0, "place": best}
    assert load_policy(dagger_run / "selected", "place").kind == "place"
    prov = json.loads((dagger_run / "round-1" / "place" / "best" / "provenance.json").read_text())
    assert prov["dagger"]["round"] == 1 and prov["dagger"]["beta"] == 0.5 and len(prov["dagger"]["init_hash"]) == 16


def _assert_score_interval(k: int, n: int, interval: tuple[float, float]) -> None:
    """``interval`` is the 95% Wilson score interval of ``k`` successes in ``n``, by its definition.

    Its ends are the proportions p the score test just fails to reject: (k/n - p)^2 = z^2 p (1 - p) / n.
    """
    z = 1.959963984540054  # the two-sided 95% normal quantile
    lo, hi = interval
    assert 0.0 <= lo <= k / n <= hi <= 1.0, (k, n, interval)
    for p in (lo, hi):
        assert (k / n - p) ** 2 == pytest.approx(z * z * p * (1 - p) / n, abs=1e-12), (k, n, interval, p)
    assert lo < hi


@pytest.mark.parametrize(("k", "n"), [(0, 1), (1, 1), (0, 20), (7, 20), (20, 20), (25, 100)])
def test_the_success_interval_is_the_wilson_score_interval(k, n):
    from hmer_data.eval.stats import wilson_interval

    _assert_score_interval(k, n, wilson_interval(k, n))


def test_the_curve_report_evaluates_each_round_once_and_continues(dagger_run, trained, tmp_path):
    from hmer_data.dagger.curve import CurveConfig, evaluate

    cfg = CurveConfig(
        runs=(dagger_run,), out=tmp_path / "curve", episodes=1, split="tuning", baseline_checkpoints=trained, workers=1, progress=False
    )
    rows = evaluate(cfg)
    assert [(r["round"], r["task"]) for r in rows] == [(0, "place"), (1, "place")]
    for r in rows:
        _assert_score_interval(round(r["success_rate"] * r["episodes"]), r["episodes"], (r["ci95_low"], r["ci95_high"]))
    assert rows[1]["labelled_frames"] > 0 == rows[0]["labelled_frames"]
    first = {p.name: p.stat().st_mtime_ns for p in (tmp_path / "curve" / dagger_run.name).glob("round-*.json")}
    assert evaluate(cfg) == rows  # a second report reuses every round's result
    assert {p.name: p.stat().st_mtime_ns for p in (tmp_path / "curve" / dagger_run.name).glob("round-*.json")} == first
    assert (tmp_path / "curve" / "curve.png").stat().st_size > 0 and (tmp_path / "curve" / "baseline.json").is_file()
    # on tuning seeds it picks the best round per expert (a tie to the later one)
    chosen = json.loads((tmp_path / "curve" / "selected" / "selected.json").read_text())["rounds"]
    assert chosen["place"]["round"] == max(range(2), key=lambda k: (rows[k]["success_rate"], k))
    assert chosen["nav"]["round"] == chosen["pick"]["round"] == 0


def test_max_trajectories_limits_the_demonstrations_not_the_rounds(bc_run, dagger_run):
    from hmer_data.train.data import load_bc_data

    rounds = dagger_run / "round-1" / "data"
    whole = load_bc_data([bc_run, rounds], "place")
    cut = load_bc_data([bc_run, rounds], "place", max_trajectories=1)
    only_round = load_bc_data(rounds, "place")
    n_round = len(np.unique(only_round.trajectory))
    assert n_round == 2  # the round's two episodes
    assert len(np.unique(cut.trajectory)) == 1 + n_round < len(np.unique(whole.trajectory))
    # the round's frames are all there, after the one demonstration's
    assert len(cut.trajectory) - int(np.sum(cut.trajectory == cut.trajectory[0])) == len(only_round.trajectory)


def test_a_full_task_round_labels_each_expert_while_it_acts_under_the_planner(bc_run, trained, tmp_path):
    from hmer_data.dagger.loop import rollouts
    from hmer_data.dagger.rollout import TASK_OF_STATE
    from hmer_data.keys import MANOEUVRES, NO_MANOEUVRE, OBS_PREV_MANOEUVRE
    from hmer_data.planner.demonstrator import demonstrator_decision

    cfg = _cfg(bc_run, trained, tmp_path / "full", experts=("nav", "pick", "place"), tasks="full", episodes_per_round=1, beta=0.5)
    segments = rollouts(cfg, trained, 1)
    assert segments and segments[0].task == "nav"  # the full task starts in nav_to_pick
    assert {s.seed for s in segments} == set(cfg.rollout_seeds(1))
    for seg in segments:
        assert seg.task in TASK_OF_STATE.values() and seg.steps > 0
        assert len(seg.records) == len(seg.labels) == len(seg.label_manoeuvres) == len(seg.executed) == len(seg.rewards) == seg.steps
        steps = zip(seg.records, seg.labels, seg.label_manoeuvres, seg.executed, seg.by_demonstrator, strict=True)
        for t, (rec, label, manoeuvre, executed, by_demo) in enumerate(steps):
            # the label is the demonstrator's decision given the previous manoeuvre the record carries
            want, want_manoeuvre = demonstrator_decision(seg.expert, rec)
            assert np.array_equal(label, want) and manoeuvre == want_manoeuvre
            assert (manoeuvre == NO_MANOEUVRE) == (not MANOEUVRES[Expert(seg.expert)])
            if by_demo:
                assert np.array_equal(executed, label)
                # whichever controller acted feeds its manoeuvre back: here the demonstrator's
                if manoeuvre != NO_MANOEUVRE and t + 1 < seg.steps:
                    assert int(np.argmax(seg.records[t + 1][OBS_PREV_MANOEUVRE])) == manoeuvre
    by = [b for seg in segments for b in seg.by_demonstrator]
    assert 0 < sum(by) < len(by)  # beta 0.5 mixes both controllers


class _CollisionIn(gym.Wrapper):
    """The env, with a collision that ends the episode on the ``n``-th step the planner takes in ``state``."""

    def __init__(self, env, planner, state: str, n: int):
        super().__init__(env)
        self.planner, self.state, self.n, self.steps_in_state = planner, state, n, 0

    def step(self, action):
        obs, reward, term, trunc, info = self.env.step(action)
        if self.planner.state.value == self.state:
            self.steps_in_state += 1
            if self.steps_in_state == self.n:
                info = {**info, "collision": True, "is_success": False, "failure_reason": "collision"}
                term = True
        return obs, reward, term, trunc, info


def test_a_collision_marks_the_full_task_segment_it_happened_in_and_no_earlier_one(trained):
    from hmer_data.dagger.rollout import run_dagger_full_episode
    from hmer_data.planner.fsm import PlannerConfig, SemanticTaskPlanner
    from hmer_data.policies.learned import learned_skills

    torch.set_num_threads(1)
    base = gym.make("hmer/ForkliftWarehouse-v0", camera=True)
    cfg = base.unwrapped.cfg
    planner = SemanticTaskPlanner(learned_skills(trained, cfg), cfg, PlannerConfig(mode="fsm"))
    env = _CollisionIn(base, planner, "pick", n=5)
    try:
        # beta 1: the demonstrator drives, so the truck reaches the pallet and the pick segment begins
        segments = run_dagger_full_episode(env, planner, 500_001, 1.0, ("nav", "pick", "place"), np.random.default_rng(0))
    finally:
        env.close()
    assert env.steps_in_state == 5, "the planner never took five steps in pick"
    *earlier, last = segments
    assert earlier and last.task == "pick"
    assert last.outcome == {"success": False, "collision": True, "ended": "collision"}
    for seg in earlier:  # ended by their skills, not by the episode: done or given up, never collided
        assert seg.outcome["collision"] is False and seg.outcome["success"] == (seg.outcome["ended"] == "done"), seg.outcome


def test_with_beta_one_a_rounds_frames_are_the_demonstration(bc_run, trained):
    import gymnasium as gym

    import hmer_data.envs  # noqa: F401
    from hmer_data.dagger.rollout import run_dagger_episode
    from hmer_data.eval.methods import make_planner
    from hmer_data.eval.subtasks import start_subtask
    from hmer_data.planner.demonstrator import DemonstratorSkill
    from hmer_data.planner.runner import skill_obs
    from hmer_data.policies.learned import learned_skills

    torch.set_num_threads(1)
    env = gym.make("hmer/ForkliftWarehouse-v0", camera=True)
    cfg = env.unwrapped.cfg
    try:
        seed = 500_122  # even: the env's place reset (odd seeds start from the planner's hand-over)
        ep = run_dagger_episode(
            env,
            learned_skills(trained, cfg)[Expert.PLACE],
            "place",
            seed,
            1.0,
            make_planner("rule-based-fsm", cfg),
            np.random.default_rng(0),
        )
        assert ep is not None and ep.steps > 20 and all(ep.by_demonstrator)
        demo = DemonstratorSkill("place", cfg)
        obs, info = start_subtask(env, "place", seed, make_planner("rule-based-fsm", cfg))
        demo.reset(None)
        for t in range(ep.steps):
            a = demo.act(skill_obs(obs, info))
            for k, v in ep.records[t].items():
                assert np.array_equal(v, demo.record[k]), (t, k)
            assert np.array_equal(a, ep.labels[t]) and np.array_equal(a, ep.executed[t]), t
            obs, *_, info = env.step(a)
    finally:
        env.close()


@pytest.mark.slow
def test_a_round_killed_then_resumed_equals_an_uninterrupted_run(bc_run, trained, tmp_path):
    from safetensors.torch import load_file

    from hmer_data.dagger.loop import run_dagger

    whole = tmp_path / "whole"
    run_dagger(_cfg(bc_run, trained, whole, epochs=2))
    parts = tmp_path / "parts"
    args = [sys.executable, "-m", "hmer_data.dagger.cli", "--dataset", str(bc_run), "--checkpoints", str(trained), "--out", str(parts)]
    args += ["--experts", "place", "--rounds", "1", "--episodes-per-round", "2", "--epochs", "2", "--eval-episodes", "1"]
    args += ["--workers", "1", "--no-progress"]
    env = {**os.environ, "MUJOCO_GL": "egl"}
    proc = subprocess.Popen(args, env=env, cwd=ROOT, start_new_session=True)
    wait_for((parts / "round-1" / "place" / "resume.pt").exists, proc, "the round's BC saved its first epoch", poll_s=0.2)
    os.killpg(proc.pid, signal.SIGKILL)  # killed in the round's BC, its data committed
    proc.wait()
    assert not (parts / "round-1" / "round.json").exists()
    done = subprocess.run([*args, "--resume"], env=env, cwd=ROOT, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    for rel in ("round-1/place/best/model.safetensors", "round-1/place/last/model.safetensors"):
        a, b = load_file(whole / rel), load_file(parts / rel)
        assert all(torch.equal(a[k], b[k]) for k in a), rel
    a = json.loads((whole / "round-1" / "data" / "round.json").read_text())["episodes"]
    b = json.loads((parts / "round-1" / "data" / "round.json").read_text())["episodes"]
    assert a == b
    assert (whole / "curve.csv").read_text() == (parts / "curve.csv").read_text()
