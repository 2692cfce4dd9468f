"""Perturbations beyond training (``envs.perturb``): each axis changes what it names and nothing else."""

from __future__ import annotations

import math
from dataclasses import asdict

import gymnasium as gym
import numpy as np
import pytest

import hmer_data.envs  # noqa: F401 - registers the env
from hmer_data.envs import ENV_ID
from hmer_data.envs.perturb import AXES, LEVELS, MODERATE, V0_RANGES, Perturbation, parse_levels, perturbation
from hmer_data.keys import OBS_GOAL, OBS_IMAGE_FRONT, OBS_LIDAR, OBS_POSE_ERROR, OBS_STATE, FailureReason


def _env(**levels):
    return gym.make(ENV_ID, camera=True, perturb=perturbation({k.replace("_", "-"): v for k, v in levels.items()})).unwrapped


def _rollout(env, seed, task, steps, action=(0.6, 0.3, 0.0, 0.0)):
    obs, info = env.reset(seed=seed, options={"task": task})
    out = [(obs, info)]
    for _ in range(steps):
        obs, _, term, trunc, info = env.step(np.array(action, np.float32))
        out.append((obs, info))
        if term or trunc:
            break
    return out


def test_levels_parse_combine_and_refuse_what_they_do_not_know():
    assert perturbation({}) == Perturbation() and not Perturbation().active
    assert perturbation({a: 0 for a in AXES}) == Perturbation()
    assert parse_levels(["lidar-noise=2", "latency=1"]) == {"lidar-noise": 2, "latency": 1}
    assert parse_levels([MODERATE]) == {a: 1 for a in AXES}
    both = perturbation({"lidar-noise": 3, "camera-blur": 1})
    assert both.changed() == {**AXES["lidar-noise"][1][2], **AXES["camera-blur"][1][0]}
    for bad, why in (["nope=1"], "unknown"), (["latency=4"], "level"), (["latency"], "AXIS=LEVEL"), (["latency=1", "latency=2"], "twice"):
        with pytest.raises(ValueError, match=why):
            parse_levels(bad)
    with pytest.raises(ValueError, match="twice"):
        parse_levels([MODERATE, "latency=2"])
    with pytest.raises(ValueError, match=">= 0"):
        Perturbation(lidar_noise_m=-0.1)
    # every axis has its three levels, each further from the v0 task than the one before
    v0 = {**asdict(Perturbation()), "floor_friction": V0_RANGES["floor_friction"][0], "cargo_kg": V0_RANGES["cargo_kg"][1]}
    for axis, (_, levels) in AXES.items():
        assert len(levels) == len(LEVELS), axis
        for k in levels[0]:
            dist = [abs(level[k] - v0[k]) for level in levels]
            assert 0 < dist[0] < dist[1] < dist[2], (axis, k)
    assert V0_RANGES["floor_friction"][0] > AXES["floor-friction"][1][0]["floor_friction"]


def test_a_perturbed_env_draws_the_v0_scenario_and_v0_noise_where_its_axes_do_not_reach():
    v0, blur = _env(), _env(camera_blur=3)
    for seed in (0, 5):
        for task in ("full", "pick"):
            a, b = _rollout(v0, seed, task, 5), _rollout(blur, seed, task, 5)
            assert v0.scenario.to_dict() == blur.scenario.to_dict()
            for (oa, ia), (ob, ib) in zip(a, b, strict=True):
                for k in (OBS_LIDAR, OBS_STATE, OBS_GOAL, OBS_POSE_ERROR):
                    np.testing.assert_array_equal(oa[k], ob[k])
                np.testing.assert_array_equal(ia["privileged"]["base_pose"], ib["privileged"]["base_pose"])
            if task == "pick":  # the camera is what the axis names: blurred, not the same
                assert not np.array_equal(a[0][0][OBS_IMAGE_FRONT], b[0][0][OBS_IMAGE_FRONT])
                assert b[0][0][OBS_IMAGE_FRONT].std() < a[0][0][OBS_IMAGE_FRONT].std()


def test_localisation_axes_move_the_localised_pose_and_the_goal_but_not_the_vehicle():
    v0 = _env()
    for axis in ("localisation-noise", "localisation-drift"):
        env = _env(**{axis.replace("-", "_"): 3})
        a, b = _rollout(v0, 2, "full", 60), _rollout(env, 2, "full", 60)
        errs = []
        for (oa, ia), (ob, ib) in zip(a, b, strict=True):
            np.testing.assert_array_equal(ia["privileged"]["base_pose"], ib["privileged"]["base_pose"])
            np.testing.assert_array_equal(ia["localisation"]["base_pose"], ia["privileged"]["base_pose"])  # v0: the true pose
            errs.append(math.dist(ib["localisation"]["base_pose"][:2], ib["privileged"]["base_pose"][:2]))
            np.testing.assert_array_equal(oa[OBS_LIDAR], ob[OBS_LIDAR])
        assert min(errs[1:]) > 0 and not np.array_equal(a[-1][0][OBS_GOAL], b[-1][0][OBS_GOAL]), axis
        if axis == "localisation-drift":  # a random walk: its error grows, on average, with time
            assert np.mean(errs[40:]) > np.mean(errs[1:10])


def test_sensor_axes_perturb_their_sensor():
    v0 = _env()
    lidar = _rollout(_env(lidar_noise=3), 1, "nav", 3)
    base = _rollout(v0, 1, "nav", 3)
    assert np.std(lidar[-1][0][OBS_LIDAR] - base[-1][0][OBS_LIDAR]) > 0.1
    drop = _rollout(_env(lidar_dropout=3), 1, "nav", 3)[-1][0][OBS_LIDAR]
    assert (drop == v0.cfg.lidar_max_range).mean() > (base[-1][0][OBS_LIDAR] == v0.cfg.lidar_max_range).mean() + 0.2
    place_v0, place = _rollout(v0, 4, "place", 3), _rollout(_env(pose_noise=3), 4, "place", 3)
    assert place[-1][0][OBS_POSE_ERROR][6] == 1.0
    assert np.abs(place[-1][0][OBS_POSE_ERROR][:6] - place_v0[-1][0][OBS_POSE_ERROR][:6]).max() > 0.02
    dark = _rollout(_env(camera_darkness=3), 0, "pick", 0)[0][0][OBS_IMAGE_FRONT]
    bright = _rollout(v0, 0, "pick", 0)[0][0][OBS_IMAGE_FRONT]
    assert dark.mean() < 0.5 * bright.mean()


def test_scenario_axes_go_beyond_the_randomisation_ranges():
    v0 = _env()
    v0.reset(seed=3)
    sc0 = v0.scenario
    env = _env(floor_friction=3, load_mass=3, obstacles=3, obstacle_speed=2, pallet_offset=3)
    env.reset(seed=3)
    sc, p = env.scenario, env.cfg.perturb
    dr = v0.cfg.randomization
    assert sc.floor_friction == p.floor_friction < dr.floor_friction[0] and sc.cargo_kg == p.cargo_kg > dr.cargo_kg[1]
    assert len(sc.obstacles) == len(sc0.obstacles) + p.extra_obstacles
    assert [o.speed for o in sc.obstacles[: len(sc0.obstacles)]] == pytest.approx([2.0 * o.speed for o in sc0.obstacles])
    assert sc.obstacles[: len(sc0.obstacles)] != sc0.obstacles
    cx, cy = v0.layout.pick_zone_center
    r0, r = math.dist(sc0.cargo_pose[:2], (cx, cy)), math.dist(sc.cargo_pose[:2], (cx, cy))
    assert r == pytest.approx(r0 + p.cargo_offset_m)
    assert abs(sc.cargo_pose[2]) == pytest.approx(abs(sc0.cargo_pose[2]) + math.radians(p.cargo_offset_deg))
    # the extra obstacles are in the world: the scan sees more of them than the v0 scene holds
    assert len(env.physics.mocap_obstacles) == len(v0.physics.mocap_obstacles) + p.extra_obstacles


def test_latency_delays_every_command_by_its_steps():
    k = AXES["latency"][1][2]["latency_steps"]
    env = _env(latency=3)
    traj = _rollout(env, 0, "nav", k + 5, action=(1.0, 0.0, 0.0, 0.0))
    v = [o[OBS_STATE][0] for o, _ in traj]
    assert max(abs(x) for x in v[: k + 1]) < 0.02 and v[k + 4] > 0.1  # still until the first command arrives


def test_a_perturbed_handover_state_resumes_exactly():
    env = _env(localisation_drift=2, lidar_noise=1, latency=2, camera_noise=1)
    env.reset(seed=7, options={"task": "pick"})
    for _ in range(5):
        env.step(np.array([0.2, 0.1, 0.0, 0.0], np.float32))
    state = env.get_handover_state()
    cont = [env.step(np.array([0.3, -0.1, 0.1, 0.0], np.float32))[0] for _ in range(4)]
    other = _env(localisation_drift=2, lidar_noise=1, latency=2, camera_noise=1)
    other.reset(options={"state": state})
    again = [other.step(np.array([0.3, -0.1, 0.1, 0.0], np.float32))[0] for _ in range(4)]
    for a, b in zip(cont, again, strict=True):
        for key in a:
            np.testing.assert_array_equal(a[key], b[key])
    with pytest.raises(ValueError, match="same perturbation"):
        _env().reset(options={"state": state})


@pytest.mark.parametrize("axis", list(AXES))
@pytest.mark.parametrize("task", ["full", "pick", "place"])
def test_every_axis_at_its_highest_level_runs_without_error_or_nan(axis, task):
    env = _env(**{axis.replace("-", "_"): LEVELS[-1]})
    rng = np.random.default_rng(0)
    obs, info = env.reset(seed=11, options={"task": task})
    for _ in range(40):
        obs, _, term, trunc, info = env.step(rng.uniform(-1, 1, 4).astype(np.float32))
        assert env.observation_space.contains(obs), axis
        assert all(np.isfinite(v).all() for v in obs.values())
        assert np.isfinite(info["localisation"]["base_pose"]).all()
        if term or trunc:
            assert info["failure_reason"] != FailureReason.PHYSICS_UNSTABLE.value
            break


def test_hmer_eval_runs_every_method_in_the_perturbed_world_and_records_it(tmp_path):
    import json

    from hmer_data.eval.cli import EvalConfig, run

    def ev(out, perturb):
        cfg = EvalConfig(method=["rule-based-fsm"], episodes=2, split="tuning", workers=1, progress=False, out=out, perturb=perturb)
        run(cfg)
        return [json.loads(line) for line in (out / "episodes_rule-based-fsm.jsonl").read_text().splitlines()]

    plain, late = ev(tmp_path / "v0", []), ev(tmp_path / "late", ["latency=3"])
    assert [e["seed"] for e in plain] == [e["seed"] for e in late]
    assert [e["steps"] for e in plain] != [e["steps"] for e in late]  # the same scenarios, another world
    doc = json.loads((tmp_path / "late" / "metrics.json").read_text())
    assert doc["perturbation"] == {"levels": {"latency": 3}, "settings": AXES["latency"][1][2]}
    assert json.loads((tmp_path / "late" / "config.json").read_text())["perturbation"] == doc["perturbation"]
    assert json.loads((tmp_path / "v0" / "metrics.json").read_text())["perturbation"] == {"levels": {}, "settings": {}}
    assert (tmp_path / "late" / "table.md").read_text().startswith("Perturbed (latency=3)")
    assert sum(doc["failures_by_reason_and_phase"].values()) == doc["episodes"] - doc["successes"]
    assert (tmp_path / "late" / "cycle_time_cdf.png").stat().st_size > 0
    with pytest.raises(ValueError, match="unknown perturbation axis"):
        EvalConfig(perturb=["gravity=1"])


def test_a_robustness_sweep_pairs_each_cell_with_v0_and_resumes_its_unfinished_cells(tmp_path):
    import json

    from hmer_data.eval.robustness import RobustnessConfig, sweep

    def cfg(**kw):
        kw = {"method": ["rule-based-fsm"], "axes": ["latency"], "levels": [3], "moderate": False, "episodes": 2, **kw}
        return RobustnessConfig(split="tuning", workers=1, progress=False, out=tmp_path / "r", **kw)

    s = sweep(cfg())
    v0 = [json.loads(x) for x in (tmp_path / "r/cells/v0/episodes_rule-based-fsm.jsonl").read_text().splitlines()]
    late = [json.loads(x) for x in (tmp_path / "r/cells/latency-3/episodes_rule-based-fsm.jsonl").read_text().splitlines()]
    assert [e["seed"] for e in v0] == [e["seed"] for e in late]
    cell = s["cells"]["latency=3"]["methods"]["rule-based-fsm"]
    rate = lambda eps: sum(e["success"] for e in eps) / len(eps)  # noqa: E731
    assert cell["success_rate"] == rate(late) and cell["drop_from_v0"] == pytest.approx(rate(v0) - rate(late))
    assert s["axes"]["latency"]["mean_drop"]["rule-based-fsm"] == pytest.approx(cell["drop_from_v0"])
    assert (tmp_path / "r/robustness.png").stat().st_size > 0 and "latency=3" in (tmp_path / "r/robustness.md").read_text()
    with pytest.raises(FileExistsError):
        sweep(cfg())  # a finished sweep is not overwritten unless asked
    kept = (tmp_path / "r/cells/v0/metrics.json").stat().st_mtime_ns
    (tmp_path / "r/cells/latency-3/metrics.json").unlink()  # as if interrupted inside that cell
    again = sweep(cfg(resume=True))
    assert (tmp_path / "r/cells/v0/metrics.json").stat().st_mtime_ns == kept and (tmp_path / "r/cells/latency-3/metrics.json").is_file()
    assert again["cells"] == s["cells"]
    with pytest.raises(ValueError, match="episodes"):
        sweep(cfg(resume=True, episodes=3))  # its finished cells hold 2 scenarios each
    with pytest.raises(ValueError, match="unknown axes"):
        cfg(axes=["gravity"])


def test_an_interrupted_hmer_eval_resumes_with_the_episodes_it_finished(tmp_path):
    import json

    from hmer_data.eval.cli import EvalConfig, run

    def cfg(**kw):
        kw = {"episodes": 3, **kw}
        return EvalConfig(method=["rule-based-fsm"], split="tuning", workers=1, progress=False, out=tmp_path / "e", **kw)

    run(cfg())
    final = tmp_path / "e" / "episodes_rule-based-fsm.jsonl"
    whole = [json.loads(x) for x in final.read_text().splitlines()]
    assert not (tmp_path / "e" / "episodes_rule-based-fsm.jsonl.partial").exists()
    # As if stopped in the third episode: two finished, a line cut short, no final file or metrics.
    kept = [{**whole[0], "steps": -1}, whole[1]]  # marked: a kept episode is not run again
    partial = tmp_path / "e" / "episodes_rule-based-fsm.jsonl.partial"
    partial.write_text("".join(json.dumps(r) + "\n" for r in kept) + json.dumps(whole[2])[:25])
    final.unlink()
    (tmp_path / "e" / "metrics.json").unlink()
    with pytest.raises(FileExistsError):
        run(cfg())
    with pytest.raises(ValueError, match="episodes"):
        run(cfg(resume=True, episodes=4))
    run(cfg(resume=True))
    again = [json.loads(x) for x in final.read_text().splitlines()]
    assert again == [kept[0], *whole[1:]] and not partial.exists()
    assert json.loads((tmp_path / "e" / "metrics.json").read_text())["episodes"] == 3


def test_sub_tasks_run_in_the_perturbed_world_and_record_it(tmp_path):
    import json

    from hmer_data.eval.subtasks import SubtaskConfig, evaluate_subtasks

    def sub(out, perturb):
        cfg = SubtaskConfig(methods=("rule-based",), tasks=("place",), episodes=2, split="tuning", workers=1, out=out, perturb=perturb)
        return evaluate_subtasks(cfg)

    plain, noisy = sub(tmp_path / "v0", ()), sub(tmp_path / "noisy", ("pose-noise=3",))
    assert [e["seed"] for e in plain["results"]["rule-based"]] == [e["seed"] for e in noisy["results"]["rule-based"]]
    assert [e["return"] for e in plain["results"]["rule-based"]] != [e["return"] for e in noisy["results"]["rule-based"]]
    assert noisy["perturb"] == ["pose-noise=3"] and plain["perturb"] == []
    assert json.loads((tmp_path / "noisy" / "subtasks.json").read_text())["perturb"] == ["pose-noise=3"]
    assert "perturbed: pose-noise=3" in (tmp_path / "noisy" / "table.md").read_text()
    with pytest.raises(ValueError, match="unknown perturbation axis"):
        SubtaskConfig(methods=("rule-based",), perturb=("gravity=1",))


def test_more_obstacles_keep_each_seeds_own_scenario_even_where_they_crowd_the_start():
    v0, crowded = _env(), _env(obstacles=3)
    for seed in range(25):
        for task in ("full", "nav"):
            v0.reset(seed=seed, options={"task": task})
            crowded.reset(seed=seed, options={"task": task})
            a, b = v0.scenario, crowded.scenario
            n = len(a.obstacles)
            assert (a.start_pose, a.cargo_pose, a.bay, a.cargo_kg, a.floor_friction) == (
                b.start_pose,
                b.cargo_pose,
                b.bay,
                b.cargo_kg,
                b.floor_friction,
            )
            assert b.obstacles[:n] == a.obstacles and len(b.obstacles) == n + crowded.cfg.perturb.extra_obstacles
