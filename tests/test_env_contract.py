"""The env's API contract: gymnasium compliance, determinism, reward bookkeeping, randomisation, handover."""

from __future__ import annotations

import math
import warnings
from dataclasses import replace

import numpy as np
import pytest
from conftest import ALL_NOISE_OFF, NOISE_OFF, act, insert_forks, obs_equal, obs_max_abs_diff, step_ok
from gymnasium.utils.env_checker import check_env

from hmer_data.envs import EnvConfig
from hmer_data.envs import layout as L
from hmer_data.keys import ACTION_NAMES, EXPERTS, OBS_IMAGE_FRONT, OBS_LIDAR, OBS_STATE, STATE_NAMES, Expert, FailureReason, index

pytestmark = pytest.mark.usefixtures("mujoco_log_in_tmp")

TERMS = {
    Expert.NAV.value: {"progress", "time", "smoothness", "collision"},
    Expert.PICK.value: {"position", "orientation", "lift", "collision"},
    Expert.PLACE.value: {"precision", "success", "collision"},
}
SUBTASK_CYCLE = ("full", "pick", "place", "nav")


def _rollout(env, seed: int, n_steps: int, action_seed: int):
    """Seeded reset, then ``n_steps`` seeded random actions, resetting (cycling sub-tasks) when an episode ends."""
    rng = np.random.default_rng(action_seed)
    obs, info = env.reset(seed=seed, options={"task": SUBTASK_CYCLE[0]})
    out = [(obs, info["rewards"], False, False)]
    k = 0
    for _ in range(n_steps):
        obs, _, term, trunc, info = env.step(rng.uniform(-1.0, 1.0, len(ACTION_NAMES)).astype(np.float32))
        out.append((obs, info["rewards"], term, trunc))
        if term or trunc:
            k += 1
            obs, info = env.reset(options={"task": SUBTASK_CYCLE[k % len(SUBTASK_CYCLE)]})
            out.append((obs, info["rewards"], False, False))
    return out


# -- 1. gymnasium env checker ---------------------------------------------------------------------
@pytest.mark.parametrize("camera", [False, True], ids=["no_camera", "camera"])
def test_gymnasium_env_checker(make_env, camera):
    render_mode = "rgb_array" if camera else None
    env = make_env(camera=camera, render_mode=render_mode)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped, skip_render_check=not camera)
    # The unbounded state/goal/pose-error boxes are deliberate; any other checker warning is a defect.
    other = [str(w.message) for w in caught if "infinity" not in str(w.message)]
    assert not other, other


# -- 2. determinism -------------------------------------------------------------------------------
def test_same_seed_same_trajectory(make_env):
    """Two envs, same seed and actions -> bit-identical observations (camera frames included) and rewards."""
    runs = [_rollout(make_env(camera=True), seed=7, n_steps=200, action_seed=11) for _ in range(2)]
    assert len(runs[0]) == len(runs[1])
    rendered = 0
    for t, ((oa, ra, ta, ua), (ob, rb, tb, ub)) in enumerate(zip(*runs, strict=True)):
        assert obs_equal(oa, ob), f"step {t}: {obs_max_abs_diff(oa, ob)}"
        assert ra == rb, f"step {t}: {ra} != {rb}"
        assert (ta, ua) == (tb, ub), f"step {t}"
        rendered += int(oa[OBS_IMAGE_FRONT].any())
    assert rendered > 0, "no camera frame was rendered, so images were not compared"


def test_different_seeds_different_scenes(make_env):
    env = make_env(**NOISE_OFF)
    scenes = []
    for seed in (0, 1):
        obs, info = env.reset(seed=seed)
        sc = env.unwrapped.scenario
        scenes.append((sc.cargo_pose, sc.start_pose, [o.to_dict() for o in sc.obstacles], obs[OBS_LIDAR].copy()))
    (c0, s0, o0, l0), (c1, s1, o1, l1) = scenes
    assert c0 != c1, "cargo pose did not change with the seed"
    assert s0 != s1, "start pose did not change with the seed"
    assert o0 != o1, "obstacle layout did not change with the seed"
    assert not np.array_equal(l0, l1), "initial lidar scan did not change with the seed"


# -- 3. reward bookkeeping ------------------------------------------------------------------------
@pytest.mark.parametrize("shaping", ["reciprocal", "potential"])
def test_expert_reward_is_sum_of_terms(make_env, shaping):
    cfg = EnvConfig()
    # Short episodes so that the 300 steps span several sub-task resets.
    env = make_env(config=replace(cfg, max_episode_steps=60, rewards=replace(cfg.rewards, place_shaping=shaping)))
    rng = np.random.default_rng(3)
    env.reset(seed=5)
    k, checked = 0, 0
    for _ in range(300):
        _, _, term, trunc, info = env.step(rng.uniform(-1.0, 1.0, len(ACTION_NAMES)))
        assert set(info["rewards"]) == set(EXPERTS) == set(info["reward_terms"])
        for e in EXPERTS:
            terms = info["reward_terms"][e]
            assert set(terms) == TERMS[e], (e, set(terms))
            assert all(math.isfinite(v) for v in terms.values()), (e, terms)
            assert info["rewards"][e] == pytest.approx(sum(terms.values()), rel=0.0, abs=1e-12), (e, terms, info["rewards"][e])
        checked += 1
        if term or trunc:
            k += 1
            env.reset(options={"task": SUBTASK_CYCLE[k % len(SUBTASK_CYCLE)]})
    assert checked == 300
    assert k >= len(SUBTASK_CYCLE), f"only {k} resets: not every sub-task reset was exercised"


def test_reward_terms_follow_their_definitions(make_env):
    """Time, smoothness, collision and success terms follow the formulas in the env docstring."""
    env = make_env(config=EnvConfig(max_episode_steps=60))
    rw = env.unwrapped.cfg.rewards
    rng = np.random.default_rng(4)
    env.reset(seed=9, options={"task": "nav"})
    prev = np.zeros(len(ACTION_NAMES))
    k = 0
    for _ in range(300):
        a = rng.uniform(-1.0, 1.0, len(ACTION_NAMES))
        _, _, term, trunc, info = env.step(a)
        nav, pick, place = (info["reward_terms"][e.value] for e in (Expert.NAV, Expert.PICK, Expert.PLACE))
        assert nav["time"] == rw.nav_time
        da = a[:2] - prev[:2]
        assert nav["smoothness"] == pytest.approx(rw.nav_smoothness * float(da @ da), rel=1e-12, abs=1e-15)
        expected_collision = rw.collision if info["collision"] else 0.0
        assert nav["collision"] == pick["collision"] == place["collision"] == expected_collision
        assert place["success"] == (rw.place_success if info["is_success"] else 0.0)
        prev = a
        if term or trunc:
            k += 1
            env.reset(options={"task": SUBTASK_CYCLE[k % len(SUBTASK_CYCLE)]})
            prev = np.zeros(len(ACTION_NAMES))  # a reset starts a fresh tracker
    assert k >= len(SUBTASK_CYCLE), f"only {k} resets"
    # (The collision term on a real collision step is checked in test_env_physics.test_driving_into_rack_terminates.)


def test_the_pickers_potential_shaping_is_the_change_in_its_error_terms(make_env):
    """pick_shaping="potential": each pose term is gamma Phi(s') - Phi(s), Phi the "error" term of the same step."""
    cfg = EnvConfig(max_episode_steps=80)
    envs = [make_env(config=replace(cfg, rewards=replace(cfg.rewards, pick_shaping=k))) for k in ("error", "potential")]
    gamma = cfg.rewards.gamma
    rng = np.random.default_rng(6)
    for e in envs:
        e.reset(seed=11, options={"task": "pick"})
    before = None  # the error terms of the previous step (none after a reset)
    for _ in range(80):
        a = rng.uniform(-1.0, 1.0, len(ACTION_NAMES))
        (_, _, term, trunc, i_err), (_, _, _, _, i_pot) = (e.step(a) for e in envs)
        err, pot = i_err["reward_terms"]["pick"], i_pot["reward_terms"]["pick"]
        for k in ("position", "orientation"):
            want = 0.0 if before is None else gamma * err[k] - before[k]
            assert pot[k] == pytest.approx(want, rel=1e-9, abs=1e-12), (k, pot[k], want)
        assert pot["lift"] == err["lift"] and pot["collision"] == err["collision"]
        before = err
        if term or trunc:
            break
    assert before is not None and err["position"] < 0  # the load was away from the seat: the terms were not all zero


@pytest.mark.parametrize("task", SUBTASK_CYCLE)
def test_resets_start_collision_free(make_env, task):
    """Every reset starts in a legal situation: no contact with the static world, no overlap with an obstacle."""
    env = make_env()
    bad = []
    for seed in range(30):
        _, info = env.reset(seed=seed, options={"task": task})
        if info["collision"] or info["failure_reason"] != FailureReason.NONE.value:
            p = info["predicates"]
            pose = [round(float(v), 2) for v in info["privileged"]["base_pose"]]
            bad.append((seed, pose, p["collision_static"], p["collision_obstacle"]))
    assert not bad, f"{len(bad)}/30 '{task}' resets start in collision (seed, base pose, static, obstacle): {bad}"


# -- 11. domain randomisation ---------------------------------------------------------------------
def test_domain_randomisation_of_mass_and_friction(make_env):
    env = make_env()
    ph = env.unwrapped.physics
    dr = EnvConfig().randomization
    masses, frictions = [], []
    for seed in range(6):
        env.reset(seed=seed)
        sc = env.unwrapped.scenario
        mass = float(ph.model.body_mass[ph.body_pallet])
        mu = float(ph.model.geom_friction[ph.geom_floor, 0])
        assert dr.cargo_kg[0] <= mass - L.PALLET_OWN_MASS <= dr.cargo_kg[1], mass
        assert dr.floor_friction[0] <= mu <= dr.floor_friction[1], mu
        assert mass == pytest.approx(L.PALLET_OWN_MASS + sc.cargo_kg)
        assert mu == pytest.approx(sc.floor_friction)
        masses.append(mass)
        frictions.append(mu)
    assert len(set(masses)) == len(masses), masses
    assert len(set(frictions)) == len(frictions), frictions


def test_load_sensor_reads_randomised_mass(make_env):
    """With a seated, clamped load held still, ``load_kg`` is the pallet's (randomised) mass."""
    env = make_env()
    ph = env.unwrapped.physics
    i_load = index(STATE_NAMES, "load_kg")
    readings = []
    for seed in range(3):
        env.reset(seed=seed, options={"task": "place"})
        for _ in range(10):
            obs, *_ = env.step(np.zeros(len(ACTION_NAMES)))
        mass = float(ph.model.body_mass[ph.body_pallet])
        assert obs[OBS_STATE][i_load] == pytest.approx(mass, rel=0.02), (obs[OBS_STATE][i_load], mass)
        readings.append(float(obs[OBS_STATE][i_load]))
    assert len(set(readings)) == len(readings), readings


# -- 12. handover states --------------------------------------------------------------------------
_PRE_HOLD = [[0.2, 0.1, 0.0, 0.0]] * 4 + [[0.0, 0.0, 0.0, 0.0]] * 2
_PRE_RELATCH = _PRE_HOLD + [[0.0, 0.0, 0.0, -1.0]] + [[0.0, 0.0, 0.0, 0.0]] * 3 + [[0.0, 0.0, 0.0, 1.0]] + [[0.1, 0.0, 0.0, 0.0]] * 3


@pytest.mark.parametrize(
    ("overrides", "pre_actions"),
    [({}, _PRE_HOLD), (ALL_NOISE_OFF, _PRE_HOLD), (ALL_NOISE_OFF, _PRE_RELATCH)],
    ids=["default_noise", "noise_off", "noise_off_clamp_relatched"],
)
def test_handover_state_restores_exactly(make_env, overrides, pre_actions):
    env = make_env(**overrides)
    u = env.unwrapped
    env.reset(seed=21, options={"task": "place"})
    released = False
    for a in pre_actions:
        _, _, term, trunc, _ = env.step(a)
        assert not (term or trunc)
        released |= not u.physics.clamp_engaged()
    assert u.physics.clamp_engaged(), "precondition: the load is clamped when the state is saved"
    assert released == (pre_actions is _PRE_RELATCH)
    saved = u.get_handover_state()

    actions = np.random.default_rng(8).uniform(-1.0, 1.0, (30, len(ACTION_NAMES)))
    actions[:, 0] *= 0.3  # stay clear of the racks
    actions[:, 3] = np.clip(actions[:, 3], -0.4, 0.4)  # keep the clamp as it is

    def replay():
        out = []
        for a in actions:
            obs, _, term, trunc, info = env.step(a)
            out.append((obs, info["rewards"], u.physics.get_state()))
            if term or trunc:
                break
        return out

    first = replay()
    env.reset(options={"state": saved})
    second = replay()
    assert len(first) == len(second)
    for t, ((oa, ra, sa), (ob, rb, sb)) in enumerate(zip(first, second, strict=True)):
        same_state, same_obs = np.array_equal(sa, sb), obs_equal(oa, ob)
        assert same_state, f"step {t}: physics state differs by up to {np.max(np.abs(sa - sb)):.3g}"
        assert same_obs, f"step {t}: observations differ {obs_max_abs_diff(oa, ob)}"
        assert ra == rb, f"step {t}: {ra} != {rb}"


def test_clamped_pick_handover_restores_in_fresh_env(make_env):
    """A state saved mid-pick (load clamped and lifted) resumes identically in another env instance.

    This is how handover states are used: saved by one worker, restored by another as a sub-task reset.
    """
    source, target = make_env(**ALL_NOISE_OFF), make_env(**ALL_NOISE_OFF)
    insert_forks(source, seed=0)
    step_ok(source, act(clamp=1.0))
    for _ in range(5):
        _, info = step_ok(source, act(h_dot=1.0))
    assert info["predicates"]["clamp"] and info["predicates"]["lifted"], "precondition: a clamped, lifted load"
    saved = source.unwrapped.get_handover_state()
    target.reset(options={"state": saved})
    assert np.array_equal(target.unwrapped.physics.get_state(), source.unwrapped.physics.get_state())

    for t, a in enumerate([act()] * 5 + [act(v=0.2)] * 10 + [act(omega=0.3)] * 5):
        oa, _, ta, ua, ia = source.step(a)
        ob, _, tb, ub, ib = target.step(a)
        ends = (ta, ua, ia["failure_reason"]), (tb, ub, ib["failure_reason"])
        assert ends[0] == ends[1], f"step {t}: (terminated, truncated, failure) source {ends[0]} vs restored {ends[1]}"
        same_state = np.array_equal(source.unwrapped.physics.get_state(), target.unwrapped.physics.get_state())
        dp = np.linalg.norm(source.unwrapped.physics.pallet_pos() - target.unwrapped.physics.pallet_pos())
        assert same_state, f"step {t}: physics diverged, pallet {dp:.3g} m apart"
        assert obs_equal(oa, ob), f"step {t}: {obs_max_abs_diff(oa, ob)}"
        if ta or ua:
            break
