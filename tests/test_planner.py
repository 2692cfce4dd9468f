"""The Semantic Task Planner's transition table, recovery under injected faults, and each
rule-based skill alone on its sub-task."""

from __future__ import annotations

import json
import math
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import hmer_data.envs  # noqa: F401
from hmer_data.envs.forklift_env import DomainRandomization, EnvConfig
from hmer_data.keys import OBS_TARGET, Expert, Stage
from hmer_data.planner.demonstrator import DemonstratorSkill
from hmer_data.planner.fsm import FsmState, PlannerConfig, SemanticTaskPlanner
from hmer_data.planner.rule_based import rule_based_planner
from hmer_data.planner.runner import run_episode, skill_obs
from hmer_data.planner.skill import SkillStatus
from hmer_data.seeds import TUNING

ENV_CFG = EnvConfig()


class ScriptedSkill:
    """A skill whose status the test sets; records the goals it was reset with."""

    def __init__(self, expert: Expert):
        self.expert = expert
        self.status = SkillStatus()
        self.goals: list = []
        self.record: dict = {}

    def observe(self, obs):
        self.record = dict(obs)
        return self.record

    def reset(self, goal):
        self.status = SkillStatus()
        self.goals.append(goal)

    def act(self, obs):
        return np.zeros(4, dtype=np.float32)


TARGETS = {"pick_approach": [3.5, -6.0, 0.0], "slot_approach": [0.8, 5.0, math.pi / 2], "slot": [0.8, 8.6, math.pi / 2]}
OBS = {"observation.state": np.zeros(6, dtype=np.float32)}


def info(stage=Stage.UNLOADED, lifted=False, clamp=False, in_slot=False, success=False):
    return {
        "stage": stage.value,
        "targets": TARGETS,
        "is_success": success,
        "cycle_time_s": 0.0,
        "predicates": {"lifted": lifted, "clamp": clamp, "in_slot": in_slot},
    }


def make(mode="fsm"):
    skills = {e: ScriptedSkill(e) for e in Expert}
    planner = SemanticTaskPlanner(skills, ENV_CFG, PlannerConfig(mode=mode, max_retries=3))
    planner.reset(info())
    return planner, skills


def finish_backoff(planner, inf):
    """Run the recovery motion to its end (it backs off by odometry: feed a reversing speed)."""
    assert planner.state == FsmState.BACKOFF
    obs = {"observation.state": np.array([-0.4, 0, 0, 0, 0, 0], dtype=np.float32)}
    for _ in range(200):
        planner.act(obs, inf)
        if planner.state != FsmState.BACKOFF:
            return
    raise AssertionError("backoff never finished")


def test_nominal_sequence_of_experts_and_goals():
    planner, skills = make()
    assert planner.state == FsmState.NAV_TO_PICK and planner.active_expert == Expert.NAV
    assert skills[Expert.NAV].goals[-1] == tuple(TARGETS["pick_approach"])
    skills[Expert.NAV].status = SkillStatus(done=True)
    _, expert = planner.act(OBS, info())
    assert planner.state == FsmState.PICK and expert == Expert.PICK and planner.wants_camera
    skills[Expert.PICK].status = SkillStatus(done=True)
    _, expert = planner.act(OBS, info(Stage.CARRYING, lifted=True, clamp=True))
    assert planner.state == FsmState.NAV_TO_SLOT and expert == Expert.NAV and not planner.wants_camera
    assert skills[Expert.NAV].goals[-1] == tuple(TARGETS["slot_approach"])
    skills[Expert.NAV].status = SkillStatus(done=True)
    _, expert = planner.act(OBS, info(Stage.CARRYING, lifted=True, clamp=True))
    assert planner.state == FsmState.PLACE and expert == Expert.PLACE
    skills[Expert.PLACE].status = SkillStatus(done=True)
    _, expert = planner.act(OBS, info(Stage.RELEASED, in_slot=True, success=True))
    assert planner.state == FsmState.DONE and expert is None
    assert not planner.log.retries


def test_pick_done_without_load_is_a_failed_pick():
    planner, skills = make()
    skills[Expert.NAV].status = SkillStatus(done=True)
    planner.act(OBS, info())
    skills[Expert.PICK].status = SkillStatus(done=True)  # says done, but nothing is lifted
    planner.act(OBS, info())
    assert planner.state == FsmState.BACKOFF and planner.active_expert == Expert.PICK
    finish_backoff(planner, info())
    assert planner.state == FsmState.PICK and planner.log.retries["pick"] == 1


def test_failed_pick_backs_off_and_re_approaches():
    planner, skills = make()
    skills[Expert.NAV].status = SkillStatus(done=True)
    planner.act(OBS, info())
    skills[Expert.PICK].status = SkillStatus(failed=True, reason="insertion_jammed")
    planner.act(OBS, info())
    assert planner.state == FsmState.BACKOFF
    finish_backoff(planner, info())
    assert planner.state == FsmState.PICK and len(skills[Expert.PICK].goals) == 2


def test_dropped_load_in_transport_returns_to_pick():
    planner, skills = make()
    planner.reset(info(Stage.CARRYING, lifted=True, clamp=True))
    assert planner.state == FsmState.NAV_TO_SLOT
    planner.act(OBS, info(Stage.UNLOADED))
    assert planner.state == FsmState.BACKOFF and planner.log.retries["dropped_load"] == 1
    finish_backoff(planner, info())
    assert planner.state == FsmState.PICK


def test_misaligned_placement_lifts_backs_off_and_retries():
    planner, skills = make()
    planner.reset(info(Stage.CARRYING, lifted=True, clamp=True))
    skills[Expert.NAV].status = SkillStatus(done=True)
    planner.act(OBS, info(Stage.CARRYING, lifted=True, clamp=True))
    assert planner.state == FsmState.PLACE
    skills[Expert.PLACE].status = SkillStatus(failed=True, reason="misaligned")
    planner.act(OBS, info(Stage.CARRYING, lifted=True, clamp=True))
    assert planner.state == FsmState.BACKOFF and planner.backoff.keep_load
    finish_backoff(planner, info(Stage.CARRYING, lifted=True, clamp=True))
    assert planner.state == FsmState.NAV_TO_SLOT and planner.log.retries["misaligned_placement"] == 1


def test_release_out_of_tolerance_picks_again():
    planner, skills = make()
    planner.reset(info(Stage.CARRYING, lifted=True, clamp=True))
    skills[Expert.NAV].status = SkillStatus(done=True)
    planner.act(OBS, info(Stage.CARRYING, lifted=True, clamp=True))
    skills[Expert.PLACE].status = SkillStatus(done=True)
    planner.act(OBS, info(Stage.RELEASED, in_slot=True, success=False))
    assert planner.state == FsmState.BACKOFF
    finish_backoff(planner, info(Stage.RELEASED, in_slot=True))
    assert planner.state == FsmState.PICK


def test_blocked_navigation_replans():
    planner, skills = make()
    skills[Expert.NAV].status = SkillStatus(failed=True, reason="nav_timeout")
    planner.act(OBS, info())
    finish_backoff(planner, info())
    assert planner.state == FsmState.NAV_TO_PICK and planner.log.retries["replan"] == 1


def test_retries_are_bounded():
    planner, skills = make()
    skills[Expert.NAV].status = SkillStatus(done=True)
    planner.act(OBS, info())
    for _ in range(10):
        if planner.state == FsmState.ABANDONED:
            break
        skills[Expert.PICK].status = SkillStatus(failed=True, reason="x")
        planner.act(OBS, info())
        if planner.state == FsmState.BACKOFF:
            finish_backoff(planner, info())
    assert planner.state == FsmState.ABANDONED
    assert sum(planner.log.retries.values()) == planner.cfg.max_retries + 1
    _, expert = planner.act(OBS, info())
    assert expert is None


def test_sequential_mode_moves_on_without_recovery():
    planner, skills = make("sequential")
    skills[Expert.NAV].status = SkillStatus(done=True)
    planner.act(OBS, info())
    skills[Expert.PICK].status = SkillStatus(failed=True, reason="insertion_jammed")
    planner.act(OBS, info())
    assert planner.state == FsmState.NAV_TO_SLOT  # no back-off, no retry
    skills[Expert.NAV].status = SkillStatus(done=True)
    planner.act(OBS, info())
    skills[Expert.PLACE].status = SkillStatus(failed=True, reason="no_load")
    _, expert = planner.act(OBS, info())
    assert planner.state == FsmState.ABANDONED and expert is None and not planner.log.retries


# -- the real skills in the real env ---------------------------------------------------------------


@pytest.fixture(scope="module")
def env():
    e = gym.make("hmer/ForkliftWarehouse-v0", camera=True)
    yield e
    e.close()


def run_skill(env, skill, seed, task, goal_key, max_steps=900):
    obs, inf = env.reset(seed=seed, options={"task": task})
    env.unwrapped.request_camera(task == "pick")
    skill.reset(tuple(inf["targets"][goal_key]) if goal_key else None)
    for _ in range(max_steps):
        a = skill.act(skill_obs(obs, inf))
        if skill.status.done or skill.status.failed:
            break
        obs, _, term, trunc, inf = env.step(a)
        if term or trunc:
            break
    return inf


@pytest.mark.parametrize("seed", [TUNING.start + i for i in range(3)])
def test_navigator_reaches_the_pick_approach_from_nav_resets(env, seed):
    nav = DemonstratorSkill(Expert.NAV, ENV_CFG)
    inf = run_skill(env, nav, seed, "nav", "pick_approach")
    assert nav.status.done, nav.status
    x, y, yaw = inf["privileged"]["base_pose"]
    gx, gy, gyaw = inf["targets"]["pick_approach"]
    assert math.hypot(x - gx, y - gy) < 0.25 and abs(math.remainder(yaw - gyaw, 2 * math.pi)) < math.radians(3)
    assert not inf["collision"]


@pytest.mark.parametrize("seed", [TUNING.start + i for i in range(3)])
def test_picker_lifts_the_load_from_pick_resets(env, seed):
    pick = DemonstratorSkill(Expert.PICK, ENV_CFG)
    inf = run_skill(env, pick, seed, "pick", None)
    assert pick.status.done, pick.status
    assert inf["stage"] == Stage.CARRYING.value and inf["predicates"]["lifted"] and inf["predicates"]["clamp"]


@pytest.mark.parametrize("seed", [TUNING.start + i for i in range(3)])
def test_placer_places_within_tolerance_from_place_resets(env, seed):
    place = DemonstratorSkill(Expert.PLACE, ENV_CFG)
    obs, inf = env.reset(seed=seed, options={"task": "place"})
    place.reset(None)
    for _ in range(900):
        a = place.act(skill_obs(obs, inf))
        obs, _, term, trunc, inf = env.step(a)
        if term or trunc or place.status.failed:
            break
    assert inf["is_success"], (place.status, inf["failure_reason"])


# -- recovery under injected faults --------------------------------------------------------------------


@pytest.fixture(scope="module")
def quiet_env():
    """The full task without moving obstacles: fault-injection tests isolate the recovery itself."""
    e = gym.make("hmer/ForkliftWarehouse-v0", camera=True, randomization=DomainRandomization(obstacles=(0, 0)))
    yield e
    e.close()


def run_with_fault(env, seed, fault):
    """Full-task episode under the FSM; ``fault(env, planner)`` is called every step."""
    planner = rule_based_planner(ENV_CFG, "rule-based-fsm")
    base = env.unwrapped

    def hook(obs, action, expert, inf):
        fault(base, planner)

    return run_episode(env, planner, seed, on_step=hook), planner


def test_pallet_displaced_during_pick_is_recovered(quiet_env):
    """Shift the pallet sideways once the picker has measured it and started to insert."""
    state = {"done": False}

    def displace(base, planner):
        target = planner.skills[Expert.PICK].record.get(OBS_TARGET)
        inserting = target is not None and target[-1] > 0.5 and target[0] > -1.1  # past the standoff, tines short of the pallet
        if not state["done"] and planner.state == FsmState.PICK and inserting:
            x, y, yaw = base.physics.pallet_pose2d()
            base.physics.set_pallet_pose2d((x + 0.15, y + 0.25, yaw + math.radians(8)))
            base.physics.forward()
            state["done"] = True

    result, planner = run_with_fault(quiet_env, TUNING.start + 11, displace)
    assert state["done"], "the fault was never injected"
    # The picker's perception notices the move and the picker aligns on the pallet where it now stands.
    assert result.success, (result.failure_reason, result.events)


def test_load_knocked_off_in_transport_is_recovered(quiet_env):
    """Knock the load off the forks halfway to the slot: put it on the floor ahead of the vehicle."""
    state = {"done": False}

    def knock_off(base, planner):
        if state["done"] or planner.state != FsmState.NAV_TO_SLOT or base.physics.sim_time() < 1.0:
            return
        x, y, yaw = base.physics.base_pose()
        if y < -2.5:  # wait until the vehicle is well on its way north
            return
        base.physics.release_clamp()
        ahead = 3.6
        base.physics.set_pallet_pose2d((x + ahead * math.cos(yaw), y + ahead * math.sin(yaw), yaw + math.radians(5)))
        base.physics.forward()
        state["done"] = True

    result, planner = run_with_fault(quiet_env, TUNING.start + 12, knock_off)
    assert state["done"], "the fault was never injected"
    assert result.retries.get("dropped_load", 0) >= 1, result.events
    assert result.success, (result.failure_reason, result.events)


def test_transport_subtask_starts_loaded_and_the_rule_based_navigator_delivers():
    """The transport sub-task hands the truck over at nav_to_slot with the load lifted and clamped."""
    from hmer_data.eval import subtasks

    subtasks._init("rule-based", None)
    try:
        obs, info = subtasks.start_subtask(subtasks._w["env"], "transport", TUNING.start, subtasks._w["handover"])
        assert obs is not None
        assert info["stage"] == Stage.CARRYING.value and info["predicates"]["clamp"]
        result = subtasks._episode(("transport", TUNING.start))
    finally:
        subtasks._w.pop("env").close()
    assert result["success"] and result["skill_status"] == "done" and result["steps"] > 0


def test_pick_and_place_subtasks_start_from_the_planners_hand_over_on_odd_seeds():
    """Odd seeds start where the rule-based planner hands over (it has just entered pick or place),
    even ones from the env's parametric reset, at rest; each episode says which start it had."""
    from hmer_data.eval import subtasks
    from hmer_data.keys import OBS_STATE, STATE_NAMES
    from hmer_data.planner.fsm import FsmState

    subtasks._init("rule-based", None)
    env, planner = subtasks._w["env"], subtasks._w["handover"]
    try:
        for task, stage in (("pick", Stage.UNLOADED), ("place", Stage.CARRYING)):
            for seed in (TUNING.start + 2, TUNING.start + 3):
                handover = subtasks.starts_at_handover(task, seed)
                assert handover == (seed % 2 == 1)
                obs, info = subtasks.start_subtask(env, task, seed, planner)
                assert obs is not None and info["stage"] == stage.value
                if handover:  # the planner's own state: after a drive, so later than a reset's first step
                    assert planner.state == FsmState(task) and info["cycle_time_s"] > 5.0
                else:
                    assert info["cycle_time_s"] < 1.0 and abs(float(obs[OBS_STATE][STATE_NAMES.index("v")])) < 1e-3
        result = subtasks._episode(("pick", TUNING.start + 3))
    finally:
        env.close()
        subtasks._w.clear()
    assert result["start"] == "handover" and result["success"], result
    summary = subtasks.summarise([result, {**result, "seed": TUNING.start + 2, "start": "reset", "success": False}])
    assert summary["pick"]["by_start"] == {"reset": {"episodes": 1, "success_rate": 0.0}, "handover": {"episodes": 1, "success_rate": 1.0}}


def test_a_place_subtask_episode_reports_its_set_downs_as_the_env_measured_them():
    """The rule-based placer's episode: a success has a set-down in the slot, within the env's
    tolerance, and the episode's releases are the env's own placement errors."""
    from hmer_data.eval import subtasks

    subtasks._init("rule-based", None)
    try:
        result = subtasks._episode(("place", TUNING.start + 1))
        env_releases = subtasks._w["env"].unwrapped.placement_errors
        tol_cm = 100 * subtasks._w["env"].unwrapped.task.tol.slot_pos_m
    finally:
        subtasks._w.pop("env").close()
    assert result["success"], result
    assert result["releases"] == env_releases and len(env_releases) >= 1
    cm, deg = result["releases"][-1]
    assert 0.0 <= cm <= tol_cm and deg >= 0.0


def test_subtasks_cli_writes_its_outputs_and_refuses_bad_input(tmp_path):
    """``python -m hmer_data.eval.subtasks`` in a subprocess: outputs beside the resolved config,
    a one-line error for a missing checkpoint folder and for an output folder already used."""
    import json
    import subprocess
    import sys

    cli = [sys.executable, "-m", "hmer_data.eval.subtasks"]
    out = tmp_path / "sub"
    args = ["--methods", "rule-based", "--tasks", "place", "--episodes", "2", "--split", "tuning", "--workers", "1", "--out", str(out)]
    done = subprocess.run([*cli, *args], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr[-2000:]
    doc = json.loads((out / "subtasks.json").read_text())
    summary = doc["summary"]["rule-based"]
    assert list(summary) == ["place"] and summary["place"]["episodes"] == 2
    assert sum(summary["place"]["outcomes"].values()) == 2
    episodes = doc["results"]["rule-based"]
    assert [(r["task"], r["seed"]) for r in episodes] == [("place", TUNING.start), ("place", TUNING.start + 1)]
    assert sum(r["success"] for r in episodes) == round(summary["place"]["success_rate"] * 2)
    config = json.loads((out / "config.json").read_text())
    assert config["config"]["tasks"] == ["place"] and config["seeds"] == [TUNING.start, TUNING.start + 1]
    assert "| place | rule-based |" in (out / "table.md").read_text()

    again = subprocess.run([*cli, *args], capture_output=True, text=True)
    assert again.returncode == 2 and "not empty" in again.stderr
    no_ckpt = subprocess.run([*cli, "--methods", "bc", "--out", str(tmp_path / "x")], capture_output=True, text=True)
    assert no_ckpt.returncode == 2 and "needs --checkpoints" in no_ckpt.stderr
    assert not (tmp_path / "x").exists()


from hmer_data.keys import OBS_CLEARANCE as OBS_CLEARANCE_KEY  # noqa: E402
from hmer_data.keys import OBS_NAV_GOAL as OBS_NAV_GOAL_KEY  # noqa: E402
from hmer_data.keys import OBS_OBSTACLES as OBS_OBSTACLES_KEY  # noqa: E402


def _nav_record(point_deg: float, mode: int, dist: float = 5.0, room: float = 3.0) -> dict[str, np.ndarray]:
    """A navigation record with the path point 1.4 m away at ``point_deg`` and the goal ``dist`` ahead."""
    from hmer_data.keys import (
        CLEARANCE_NAMES,
        GOAL_NAMES,
        LIDAR_BEAMS,
        NAV_MANOEUVRES,
        OBS_CLEARANCE,
        OBS_GOAL,
        OBS_LIDAR,
        OBS_LIDAR_DYNAMIC,
        OBS_NAV_GOAL,
        OBS_OBSTACLES,
        OBS_PATH,
        OBS_PREV_MANOEUVRE,
        OBS_STATE,
        OBSTACLE_NAMES,
        STATE_NAMES,
    )

    a = math.radians(point_deg)
    far = np.full(LIDAR_BEAMS, EnvConfig().lidar_max_range, dtype=np.float32)
    return {
        OBS_LIDAR: far,
        OBS_LIDAR_DYNAMIC: far.copy(),
        OBS_PATH: np.array([1.4 * math.cos(a), 1.4 * math.sin(a), 0, 0, 0, 0, 1.0], dtype=np.float32),
        OBS_NAV_GOAL: np.array([dist, 0.0, 0.0, 1.0], dtype=np.float32),
        OBS_CLEARANCE: np.full(len(CLEARANCE_NAMES), room, dtype=np.float32),
        OBS_GOAL: np.zeros(len(GOAL_NAMES), dtype=np.float32),
        OBS_STATE: np.zeros(len(STATE_NAMES), dtype=np.float32),
        OBS_PREV_MANOEUVRE: np.eye(len(NAV_MANOEUVRES), dtype=np.float32)[mode],
        OBS_OBSTACLES: np.full(len(OBSTACLE_NAMES), EnvConfig().lidar_max_range, dtype=np.float32),
    }


def test_the_navigators_turn_keeps_its_direction_while_the_point_is_behind():
    """Across 180 degrees the manoeuvre, and the yaw rate it commands, keep their sign: neighbouring
    records carry neighbouring labels (the old law flipped the turn with centimetres of motion)."""
    from hmer_data.planner import nav

    cfg = EnvConfig()
    for mode, sign in ((nav.TURN_LEFT, 1.0), (nav.TURN_RIGHT, -1.0)):
        for deg in (150.0, 179.0, -179.0, -150.0, -100.0 * sign):
            rec = _nav_record(deg, mode)
            assert nav.next_mode(mode, rec) == mode, (mode, deg)
            omega = float(nav.nav_decision(rec, cfg)[0][1])
            assert omega * sign > 0.5, (mode, deg, omega)
        # Ahead of abeam on the other side the turn does change direction, and near the point it drives.
        assert nav.next_mode(mode, _nav_record(-60.0 * sign, mode)) == (nav.TURN_RIGHT if sign > 0 else nav.TURN_LEFT)
        assert nav.next_mode(mode, _nav_record(10.0 * sign, mode)) == nav.DRIVE
    # Between the two thresholds the manoeuvre depends on the previous one (hysteresis), not on the angle alone.
    assert nav.next_mode(nav.DRIVE, _nav_record(25.0, nav.DRIVE)) == nav.DRIVE
    assert nav.next_mode(nav.TURN_LEFT, _nav_record(25.0, nav.TURN_LEFT)) == nav.TURN_LEFT
    # With too little room to turn it creeps, and keeps creeping until there is room to spare.
    tight = nav.next_mode(nav.DRIVE, _nav_record(90.0, nav.DRIVE, room=1.5))
    assert tight in (nav.CREEP_FORWARD, nav.CREEP_BACK)
    assert nav.next_mode(tight, _nav_record(90.0, tight, room=nav.NAV.turn_clearance + 0.05)) == tight
    assert nav.next_mode(tight, _nav_record(90.0, tight, room=3.0)) == nav.TURN_LEFT
    # At the goal the turn to the goal heading keeps its direction across 180 degrees too.
    for mode, sign in ((nav.ALIGN_LEFT, 1.0), (nav.ALIGN_RIGHT, -1.0)):
        for dyaw in (179.0, -179.0):
            rec = _nav_record(0.0, mode, dist=0.05)
            rec[OBS_NAV_GOAL_KEY][2:] = (math.sin(math.radians(dyaw)), math.cos(math.radians(dyaw)))
            assert nav.next_mode(mode, rec) == mode
            assert float(nav.nav_decision(rec, cfg)[0][1]) * sign > 0.5
    # A moving obstacle within the sweep radius stops the turn; one in the corridor ahead stops the
    # drive: each stop is the manoeuvre WAIT, standing still, never a drive law that happens to stop.
    rec = _nav_record(150.0, nav.TURN_LEFT)
    rec[OBS_OBSTACLES_KEY][1] = nav.NAV.sweep_radius - 0.1
    action, mode = nav.nav_decision(rec, cfg)
    assert mode == nav.WAIT and not action.any()
    rec = _nav_record(0.0, nav.DRIVE)
    assert nav.nav_decision(rec, cfg)[0][0] > 0.3
    rec[OBS_OBSTACLES_KEY][0] = nav.NAV.stop_margin - 0.1
    action, mode = nav.nav_decision(rec, cfg)
    assert mode == nav.WAIT and not action.any()


def test_the_navigators_obstacle_slowdown_caps_the_drive_speed_by_the_gap_ahead():
    """With ``obstacle_gain`` the drive's speed falls continuously as the gap ahead closes (and not
    at all without an obstacle); off (0), the gap changes nothing until the wait."""
    from dataclasses import replace

    from hmer_data.planner import nav

    cfg = EnvConfig()
    slow = replace(nav.NAV, obstacle_gain=0.6)
    free = float(nav.nav_law(nav.DRIVE, _nav_record(0.0, nav.DRIVE, dist=20.0), cfg, slow)[0])
    assert free == float(nav.nav_law(nav.DRIVE, _nav_record(0.0, nav.DRIVE, dist=20.0), cfg, nav.NAV)[0]) > 0.3
    speeds = []
    for gap in np.linspace(slow.stop_margin, 6.0, 40):
        rec = _nav_record(0.0, nav.DRIVE, dist=20.0)
        rec[OBS_OBSTACLES_KEY][0] = gap
        v_off = float(nav.nav_law(nav.DRIVE, rec, cfg, nav.NAV)[0])
        speeds.append(float(nav.nav_law(nav.DRIVE, rec, cfg, slow)[0]))
        assert v_off == free  # the default demonstrator: unchanged
        # the env action is normalised: its speed in m/s is at most the gain times the gap's excess
        assert speeds[-1] * cfg.v_max <= slow.obstacle_gain * (gap - slow.stop_margin) + 1e-5
    assert speeds[0] < 1e-6 and bool(np.all(np.diff(speeds) >= 0)) and speeds[-1] == free


def test_the_navigators_wait_lasts_while_the_obstacle_is_there_and_then_the_motion_is_chosen_afresh():
    """WAIT is decided from the gaps alone, whatever the previous manoeuvre; once the gap has opened,
    the previous WAIT counts as DRIVE (a wait keeps no memory of the motion it interrupted)."""
    from hmer_data.planner import nav

    cfg = EnvConfig()
    for deg, prev in ((0.0, nav.DRIVE), (0.0, nav.WAIT), (150.0, nav.TURN_LEFT), (150.0, nav.WAIT)):
        rec = _nav_record(deg, prev)
        rec[OBS_OBSTACLES_KEY][0] = nav.NAV.stop_margin - 0.1  # ahead, in the corridor
        rec[OBS_OBSTACLES_KEY][1] = nav.NAV.sweep_radius - 0.1  # and within the turn's sweep
        assert nav.next_mode(prev, rec, env_cfg=cfg) == nav.WAIT, (deg, prev)
    for deg, prev in ((0.0, nav.WAIT), (25.0, nav.WAIT), (150.0, nav.WAIT)):
        rec = _nav_record(deg, prev)  # the obstacle has gone
        assert nav.next_mode(prev, rec, env_cfg=cfg) == nav.next_mode(nav.DRIVE, _nav_record(deg, nav.DRIVE), env_cfg=cfg) != nav.WAIT
    # Between the turn thresholds the interrupted turn is not resumed: the motion is chosen afresh.
    assert nav.next_mode(nav.WAIT, _nav_record(25.0, nav.WAIT)) == nav.DRIVE
    # A wait has hysteresis: a gap a little wider than the one that stops a drive does not end it;
    # one wider by the release margin does (at rest, so the braking distance is nothing).
    for gap, after_drive, after_wait in (
        (nav.NAV.stop_margin - 0.05, nav.WAIT, nav.WAIT),
        (nav.NAV.stop_margin + 0.5 * nav.NAV.wait_release_m, nav.DRIVE, nav.WAIT),
        (nav.NAV.stop_margin + 1.5 * nav.NAV.wait_release_m, nav.DRIVE, nav.DRIVE),
    ):
        for prev, expected in ((nav.DRIVE, after_drive), (nav.WAIT, after_wait)):
            rec = _nav_record(0.0, prev)
            rec[OBS_OBSTACLES_KEY][0] = gap
            assert nav.next_mode(prev, rec, env_cfg=cfg) == expected, (gap, prev)
    # An obstacle behind stops a creep back only; at the goal, at rest, the alignment is done, not waiting.
    rec = _nav_record(90.0, nav.CREEP_BACK, room=1.5)
    rec[OBS_CLEARANCE_KEY][:] = (1.5, 1.0, 2.0)  # more room behind than ahead: it backs out
    assert nav.next_mode(nav.CREEP_BACK, rec) == nav.CREEP_BACK
    rec[OBS_OBSTACLES_KEY][2] = nav.REVERSE_LOOK_M - 0.1
    assert nav.next_mode(nav.CREEP_BACK, rec) == nav.WAIT
    rec = _nav_record(0.0, nav.ALIGN_LEFT, dist=0.0)
    rec[OBS_OBSTACLES_KEY][1] = nav.NAV.sweep_radius - 0.1
    assert nav.next_mode(nav.ALIGN_LEFT, rec) in nav.ALIGNS
    assert not nav.nav_decision(rec, cfg)[0].any()


def test_the_obstacle_gaps_are_measured_from_the_forks_the_axle_and_behind():
    """A moving obstacle straight ahead, abeam and behind: each gap where the navigator reads it."""
    from hmer_data.envs.layout import DRIVE_AXLE_X, LIDAR_POS
    from hmer_data.keys import LIDAR_BEAMS
    from hmer_data.planner import motion, nav

    cfg = EnvConfig()
    far = np.full(LIDAR_BEAMS, cfg.lidar_max_range, dtype=np.float32)
    assert (nav.obstacle_gaps(motion.lidar_points_body(far, cfg.lidar_max_range), cfg) == cfg.lidar_max_range).all()
    ahead = far.copy()
    ahead[0] = 4.0  # beam 0 points forward from the LiDAR
    gaps = nav.obstacle_gaps(motion.lidar_points_body(ahead, cfg.lidar_max_range), cfg)
    x = LIDAR_POS[0] + 4.0 - DRIVE_AXLE_X
    assert gaps[0] == pytest.approx(x - nav.NAV.front_extent, abs=1e-3)
    assert gaps[1] == pytest.approx(math.hypot(x, LIDAR_POS[1]), abs=1e-3)
    assert gaps[2] == cfg.lidar_max_range
    behind = far.copy()
    behind[180] = 2.0
    gaps = nav.obstacle_gaps(motion.lidar_points_body(behind, cfg.lidar_max_range), cfg)
    assert gaps[0] == cfg.lidar_max_range
    assert gaps[2] == pytest.approx(DRIVE_AXLE_X - (LIDAR_POS[0] - 2.0), abs=1e-3)


def _manoeuvre_frames(run, expert: Expert, keys: list[str]):
    import glob

    from hmer_data.collect.features import RECOVERY
    from hmer_data.dataset_io import read_record_table
    from hmer_data.keys import MANOEUVRE

    cols = [*keys, MANOEUVRE, RECOVERY, "episode_index"]
    features = json.loads((Path(run) / expert.value / "meta" / "info.json").read_text())["features"]
    tab = read_record_table(sorted(glob.glob(f"{run}/{expert.value}/data/*/*.parquet")), cols, features)
    data = {k: np.asarray(tab[k].to_pylist(), dtype=np.float32) for k in keys}
    return (
        data,
        np.asarray(tab[MANOEUVRE].to_pylist(), dtype=np.int64).reshape(-1),
        np.asarray(tab[RECOVERY].to_pylist(), dtype=bool),
        np.asarray(tab["episode_index"].to_pylist()),
    )


@pytest.mark.parametrize("expert", [Expert.NAV, Expert.PICK])
def test_the_recorded_manoeuvre_is_the_demonstrators_decision_and_the_next_frames_input(bc_run, expert):
    """Each frame's ``manoeuvre`` is ``next_mode`` of its record given the previous manoeuvre the record
    carries; that input is the frame before's manoeuvre (fed back), the first manoeuvre at an episode's
    start, and never the frame's own decision computed ahead of it."""
    from hmer_data.keys import NO_MANOEUVRE, OBS_PREV_MANOEUVRE
    from hmer_data.planner import nav, pick
    from hmer_data.records import RECORD_KEYS

    keys = [k for k in RECORD_KEYS[expert] if k != "observation.images.front"]
    data, man, recovery, episodes = _manoeuvre_frames(bc_run, expert, keys)
    prev = data[OBS_PREV_MANOEUVRE].argmax(axis=1)
    assert (data[OBS_PREV_MANOEUVRE].sum(axis=1) == 1.0).all()
    assert (man[recovery] == NO_MANOEUVRE).all() and (man[~recovery] >= 0).all()
    first, rule = (nav.DRIVE, nav.next_mode) if expert == Expert.NAV else (pick.SEARCH, lambda p, r: pick.next_mode(p, r, EnvConfig()))
    changes = 0
    for i in np.flatnonzero(~recovery):
        assert rule(int(prev[i]), {k: v[i] for k, v in data.items()}) == man[i], i
        if i == 0 or episodes[i] != episodes[i - 1]:
            assert prev[i] == first, i
        elif not recovery[i - 1]:
            assert prev[i] == man[i - 1], i
            changes += int(man[i] != man[i - 1])
    assert changes > 3  # the decisions do change: the input is not the label


def test_the_recorded_manoeuvres_cover_the_navigators_and_the_pickers_sequences(bc_run):
    from hmer_data.planner import nav, pick

    _, man, recovery, _ = _manoeuvre_frames(bc_run, Expert.NAV, [])
    seen = set(man[~recovery].tolist())
    assert nav.DRIVE in seen and seen & set(nav.ALIGNS) and seen & set(nav.TURNS), seen
    _, modes, recovery, episodes = _manoeuvre_frames(bc_run, Expert.PICK, [])
    # Every picking demonstration goes through the whole sequence, in order.
    for e in np.unique(episodes):
        m_e = modes[(episodes == e) & ~recovery]
        seq = [int(m) for j, m in enumerate(m_e) if j == 0 or m != m_e[j - 1]]
        assert {pick.INSERT, pick.SEAT, pick.LIFT} <= set(seq) and seq[-1] == pick.LIFT, seq
        assert seq.index(pick.INSERT) < seq.index(pick.SEAT) < seq.index(pick.LIFT), seq


def test_the_pickers_turn_onto_the_axis_ends_once_aligned_even_off_the_insertion_tolerance():
    """Aligned 3-5 cm off the axis a turn turns by nothing: the picker must leave it (to approach the
    axis again) instead of turning on the spot forever, which a learner that drifts there reached."""
    from hmer_data.envs.layout import DRIVE_AXLE_X
    from hmer_data.keys import OBS_PREV_MANOEUVRE, OBS_STATE, OBS_TARGET, PICK_MANOEUVRES, STATE_NAMES, TARGET_NAMES
    from hmer_data.planner import pick

    def rec(axle_lateral: float, dyaw_deg: float) -> dict[str, np.ndarray]:
        """The drive axle ``axle_lateral`` off the axis (turning on the spot keeps it there), ``dyaw_deg`` to turn."""
        dyaw = math.radians(dyaw_deg)
        t = np.zeros(len(TARGET_NAMES), np.float32)
        t[:5] = (-1.25, axle_lateral - DRIVE_AXLE_X * math.sin(dyaw), dyaw, 1.4, 1.0)
        return {
            OBS_TARGET: t,
            OBS_STATE: np.zeros(len(STATE_NAMES), np.float32),
            OBS_PREV_MANOEUVRE: np.eye(len(PICK_MANOEUVRES), dtype=np.float32)[pick.TURN],
        }

    cfg = EnvConfig()
    assert pick.next_mode(pick.TURN, rec(0.04, 5.0), cfg) == pick.TURN  # heading left to turn: within the wider band
    assert pick.next_mode(pick.TURN, rec(0.04, 0.2), cfg) == pick.APPROACH  # aligned off the tolerance: approach again
    assert pick.next_mode(pick.TURN, rec(0.01, 0.2), cfg) == pick.INSERT
    action, manoeuvre = pick.pick_decision(rec(0.04, 0.2), cfg)
    assert manoeuvre == pick.APPROACH and abs(float(action[0])) > 0.0  # it drives, it does not stand turning by nothing
