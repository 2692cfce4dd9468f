"""Physics invariants: stability, static collisions, lifting by contact, the clamp, the lift under load."""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest
from conftest import NOISE_OFF, REACH, act, insert_forks, step_ok, total_mujoco_warnings

from hmer_data.envs import EnvConfig
from hmer_data.envs import layout as L
from hmer_data.envs.geometry import quat_of_yaw, wrap_angle
from hmer_data.keys import ACTION_NAMES, Expert, FailureReason, Stage

pytestmark = pytest.mark.usefixtures("mujoco_log_in_tmp")

N_ACT = len(ACTION_NAMES)
STOP = act()


# -- 4. stability under random actions ------------------------------------------------------------
def test_random_episodes_are_stable(make_env):
    env = make_env(config=EnvConfig(max_episode_steps=150))
    u = env.unwrapped
    ph = u.physics
    rng = np.random.default_rng(2024)
    tasks = ("full", "pick", "place", "nav")
    steps = 0
    for ep in range(50):
        task = tasks[ep % len(tasks)]
        obs, info = env.reset(seed=1000 + ep, options={"task": task})
        assert all(np.isfinite(v).all() for v in obs.values())
        assert total_mujoco_warnings(ph.data) == 0
        while True:
            obs, _, term, trunc, info = env.step(rng.uniform(-1.0, 1.0, N_ACT))
            steps += 1
            for k, v in obs.items():
                assert np.isfinite(v).all(), f"episode {ep}: NaN/inf in {k}"
            assert u.observation_space.contains(obs), f"episode {ep}: observation outside its space"
            assert ph.is_finite()
            assert info["failure_reason"] != FailureReason.PHYSICS_UNSTABLE.value, f"episode {ep} ({task})"
            assert ph.new_warnings() == 0
            counts = {mujoco.mjtWarning(i).name: w.number for i, w in enumerate(ph.data.warning) if w.number}
            assert not counts, f"episode {ep} ({task}): MuJoCo warnings {counts}"
            if trunc:
                assert info["failure_reason"] == FailureReason.TIMEOUT.value
            if term or trunc:
                break
    assert steps > 50 * 50, steps


# -- 5. static collisions -------------------------------------------------------------------------
_BOXES = {b.name: b for b in L.V0_LAYOUT.static_boxes()}


def _pose_facing_north_below(box: L.Box, x: float, reach: float, gap: float = 0.5) -> L.Pose2D:
    """A base pose heading north, ``gap`` south of ``box``'s south face, measured from ``reach`` ahead of the base."""
    return (x, box.center[1] - box.half[1] - reach - gap, math.pi / 2)


def _teleport_with_load(ph, pose: L.Pose2D) -> None:
    """Move the forklift to ``pose`` and the carried pallet with it (same relative pose)."""
    bx, by, byaw = ph.base_pose()
    rel = ph.pallet_pos() - np.array([bx, by, 0.0])
    dyaw = wrap_angle(pose[2] - byaw)
    c, s = math.cos(dyaw), math.sin(dyaw)
    new_pos = np.array([pose[0] + c * rel[0] - s * rel[1], pose[1] + s * rel[0] + c * rel[1], ph.pallet_pos()[2]])
    new_quat = np.empty(4)
    mujoco.mju_mulQuat(new_quat, quat_of_yaw(dyaw), ph.pallet_quat().copy())
    ph.set_base_pose(pose)
    ph.set_pallet_pose(new_pos, new_quat)
    ph.forward()


@pytest.mark.parametrize("case", ["rack_block", "rack_post", "carried_load_into_rack"])
def test_driving_into_rack_terminates(make_env, case):
    env = make_env()
    u = env.unwrapped
    ph, rw = u.physics, u.cfg.rewards
    lay = u.layout
    if case == "rack_block":
        block = _BOXES["rack_block_east"]
        x = block.center[0] + block.half[0] - 0.5  # clear of the obstacle lane ending at x = 4
        target, pose, task = block.name, _pose_facing_north_below(block, x, REACH), "nav"
    elif case == "rack_post":
        post = next(b for b in _BOXES.values() if b.name.startswith("rack_post") and b.center[1] < lay.slot_center_y)
        target, pose, task = post.name, _pose_facing_north_below(post, post.center[0], L.CHASSIS_X[1]), "nav"
    else:
        target, pose, task = "rack_back_panel", lay.slot_approach(3), "place"
    env.reset(seed=0, options={"task": task})
    if task == "place":
        _teleport_with_load(ph, pose)
    else:
        ph.set_base_pose(pose)
        ph.forward()
    p = u.task.predicates()
    assert not p.collision, f"precondition: the start pose is collision-free ({p})"
    assert p.lifted == (task == "place")

    target_id = mujoco.mj_name2id(ph.model, mujoco.mjtObj.mjOBJ_GEOM, target)
    mover = ph.is_vehicle_geom | (ph.is_pallet_geom if task == "place" else False)
    for _ in range(80):
        _, _, term, trunc, info = env.step(act(v=0.5))
        if term or trunc:
            break
    assert term, f"driving into {target} never terminated (stopped at {ph.base_pose()})"
    assert info["collision"] and info["predicates"]["collision_static"]
    assert info["failure_reason"] == FailureReason.COLLISION_STATIC.value
    g1, g2 = ph.contact_pairs()
    touching = ((g1 == target_id) & mover[g2]) | ((g2 == target_id) & mover[g1])
    assert touching.any(), f"the terminating contact is not with {target}"
    for e in Expert:
        assert info["reward_terms"][e.value]["collision"] == rw.collision


# -- 8-10. lifting by contact, the clamp, the lift under load -------------------------------------
def _lift(env, steps: int) -> dict:
    for _ in range(steps):
        step_ok(env, act(h_dot=1.0))
    for _ in range(10):
        _, info = step_ok(env, STOP)
    return info


@pytest.mark.parametrize("seed", [0, 1])
def test_unclamped_load_lifts_and_stays_on_tines(make_env, seed):
    env = make_env(**NOISE_OFF)
    u = env.unwrapped
    ph = u.physics
    insert_forks(env, seed)
    z0 = float(ph.pallet_pos()[2])
    info = _lift(env, 7)
    assert ph.pallet_pos()[2] - z0 >= 0.10, f"pallet rose only {100 * (ph.pallet_pos()[2] - z0):.1f} cm"
    assert info["predicates"]["lifted"] and info["stage"] == Stage.CARRYING.value
    rel0 = ph.pallet_in_carriage()[0].copy()
    drift = 0.0

    def check(info):
        nonlocal drift
        assert info["predicates"]["lifted"], f"load no longer lifted at base pose {ph.base_pose()}"
        assert not info["predicates"]["clamp"]
        drift = max(drift, float(np.linalg.norm(ph.pallet_in_carriage()[0] - rel0)))

    start = ph.base_pose()
    for _ in range(100):  # 2 m straight
        if math.dist(ph.base_pose()[:2], start[:2]) >= 2.0:
            break
        check(step_ok(env, act(v=0.25))[1])
    assert math.dist(ph.base_pose()[:2], start[:2]) >= 2.0
    turned, prev = 0.0, ph.base_pose()[2]
    for _ in range(100):  # 90 degrees in place
        if turned >= math.pi / 2:
            break
        check(step_ok(env, act(omega=0.5))[1])
        turned += wrap_angle(ph.base_pose()[2] - prev)
        prev = ph.base_pose()[2]
    assert turned >= math.pi / 2
    for _ in range(10):
        check(step_ok(env, STOP)[1])
    assert drift < 0.03, f"pallet moved {100 * drift:.1f} cm on the tines"
    assert ph.pallet_pos()[2] - z0 >= 0.10


def test_resting_pallet_stands_on_its_four_feet(make_env):
    """The floor meets the pallet only where the pallet asks for it (its feet, deck and bale), so a
    pallet at rest has four sphere-plane contacts and none under its stringers; turned over, it
    still lands on the floor."""
    env = make_env(**NOISE_OFF)
    ph = env.unwrapped.physics
    m = ph.model
    env.reset(seed=2, options={"task": "pick"})
    z0 = float(ph.pallet_pos()[2])
    for _ in range(5):
        step_ok(env, STOP)
    g1, g2 = ph.contact_pairs()
    other = [int(b if a == ph.geom_floor else a) for a, b in zip(g1, g2, strict=True) if ph.geom_floor in (a, b)]
    with_floor = {mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g) for g in other}
    assert with_floor == {f"foot_{i}" for i in range(4)}, f"floor contacts: {sorted(with_floor)}"
    assert len(g1) == 4
    assert abs(float(ph.pallet_pos()[2]) - z0) < 1e-3, "the pallet sank into the floor"
    # Upside down, half a metre up: it falls onto its bale and stays above the floor.
    pos = ph.pallet_pos().copy()
    ph.set_pallet_pose(np.array([pos[0], pos[1], 0.5 + 2 * L.BALE_HALF[2] + L.PALLET_DECK_Z[1]]), np.array([0.0, 1.0, 0.0, 0.0]))
    ph.forward()
    ph.step(2000)  # two seconds of physics alone (the env would end the episode: cargo tipped)
    assert ph.is_finite()
    lowest = min(float(ph.data.geom_xpos[g][2]) for g in ph.pallet_geoms)
    assert lowest > 0.0, f"a pallet geom's centre is {lowest:.3f} m, below the floor"
    _, g2 = ph.contact_pairs()
    assert len(g2) > 0


@pytest.mark.parametrize("lifted", [False, True], ids=["on_floor", "lifted"])
def test_clamp_engagement_does_not_move_load(make_env, lifted):
    env = make_env(**NOISE_OFF)
    ph = env.unwrapped.physics
    insert_forks(env, seed=3)
    if lifted:
        assert _lift(env, 5)["predicates"]["lifted"]
    before = ph.pallet_pos().copy()
    _, info = step_ok(env, act(clamp=1.0))
    assert ph.clamp_engaged() and info["predicates"]["clamp"]
    for _ in range(10):  # one second
        step_ok(env, STOP)
    moved = float(np.linalg.norm(ph.pallet_pos() - before))
    assert moved <= 0.005, f"clamp engagement moved the pallet {1000 * moved:.1f} mm"


def test_clamp_latches_only_when_seated_and_opens(make_env):
    env = make_env(**NOISE_OFF)
    ph = env.unwrapped.physics
    env.reset(seed=4, options={"task": "pick"})  # pallet metres away
    _, info = step_ok(env, act(clamp=1.0))
    assert not info["predicates"]["load_seated"]
    assert not ph.clamp_engaged(), "the clamp latched on a load that is not seated"
    env.reset(seed=4, options={"task": "place"})
    assert ph.clamp_engaged()
    step_ok(env, act(clamp=-0.4))  # inside the hysteresis band: keeps its state
    assert ph.clamp_engaged()
    step_ok(env, act(clamp=-1.0))
    assert not ph.clamp_engaged()


def test_lift_holds_heavy_load(make_env):
    env = make_env(**NOISE_OFF)
    ph = env.unwrapped.physics
    env.reset(seed=5, options={"task": "place"})
    ph.set_cargo_mass(600.0)
    h0 = ph.fork_height()
    for _ in range(10):
        step_ok(env, act(h_dot=1.0))
    assert ph.lift_setpoint() > h0 + 0.2
    errors = []
    for _ in range(40):  # hold for 4 s
        _, info = step_ok(env, STOP)
        errors.append(abs(ph.fork_height() - ph.lift_setpoint()))
    assert info["predicates"]["lifted"]
    worst = max(errors[10:])
    assert worst < 0.01, f"fork {1000 * worst:.1f} mm off its setpoint {ph.lift_setpoint():.3f} m under 625 kg"
