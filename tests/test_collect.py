"""hmer-collect: the four LeRobot datasets, their contracts, crash safety, resume and re-simulation.

One small reference run (2 trajectories, seeds 0-1, one seed per shard) is collected once per test
session (shared between xdist workers through a file lock) and checked from several sides.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from conftest import wait_for

from hmer_data.collect.config import (
    DEFAULT_SHARD_SIZE,
    CollectConfig,
    CollectError,
    ConfigError,
    PushConfig,
    RenderConfig,
    default_shard_size,
)
from hmer_data.collect.features import (
    DATASETS,
    EXPERT_INDEX,
    FULL_FRAME_INDEX,
    FULL_INDEX,
    IMAGE_RENDERED,
    LOW_DIM_OBS,
    NEXT_DONE,
    NEXT_EXPERT_REWARDS,
    NEXT_REWARD,
    NEXT_SUCCESS,
    OUTCOME_COMPLETED,
    OUTCOME_FAILED,
    OUTCOME_RECOVERY,
    PHASES,
    PRIV_BASE_POSE,
    RECOVERY,
    RESET_TASK,
    RESET_TASKS,
    SEED,
    SEGMENT_OUTCOME,
    TRAJECTORY_INDEX,
    TRAJECTORY_SUCCESS,
    features_for,
)
from hmer_data.collect.recorder import split_segments
from hmer_data.collect.shards import select
from hmer_data.keys import ACTION, EXPERTS, OBS_ENV_STATE, OBS_IMAGE_FRONT, OBS_STATE, Expert

ROOT = Path(__file__).resolve().parent.parent
PY = sys.executable
N_REF = 2
DEFAULT_COLUMNS = ("timestamp", "frame_index", "episode_index", "index", "task_index")


def _cfg(out: Path, **kw) -> CollectConfig:
    # nav_starts 0.5: seed 0 starts at the dock, seed 1 in the aisles (reset_task_of)
    base = {"trajectories": N_REF, "workers": 1, "seed": 0, "shard_size": 1, "progress": False, "nav_starts": 0.5}
    base.update(kw)
    return CollectConfig(out=out, **base)


def _collect(cfg: CollectConfig) -> dict:
    from hmer_data.collect.run import collect

    return collect(cfg)


def _env(**extra) -> dict:
    env = dict(os.environ)
    env.update({"MUJOCO_GL": "egl", "HF_HUB_OFFLINE": "1", "PYTHONPATH": str(ROOT)}, **extra)
    return env


@pytest.fixture(scope="session")
def reference_run(tmp_path_factory) -> Path:
    """A 2-trajectory run (W=1, shard size 2), made once per session and shared by all xdist workers."""
    from filelock import FileLock

    base = tmp_path_factory.getbasetemp()
    shared = base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base  # one per test session
    out = shared / "collect_reference"
    with FileLock(str(shared / "collect_reference.lock")):
        if not (out / "collect.json").exists() or json.loads((out / "collect.json").read_text())["status"] != "complete":
            import shutil

            shutil.rmtree(out, ignore_errors=True)
            # one shard, written after simulating; the runs compared with it use two, each written in
            # the writer thread while the next one is simulated: the same datasets
            _collect(_cfg(out, shard_size=2, overlap_writes="off"))
    return out


def _load(root: Path, name: str):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    return LeRobotDataset(f"local/{root.name}_{name}", root=root / name)


def _columns(ds, keys=None) -> dict[str, np.ndarray]:
    from hmer_data.dataset_io import read_columns

    keys = keys or [k for k, v in ds.meta.features.items() if v["dtype"] not in ("image", "video")]
    return read_columns(ds.root, keys)


def _data_tables(root: Path, name: str):
    import pyarrow.parquet as pq

    return pq.read_table(sorted((root / name / "data").glob("*/*.parquet")))


def _assert_same_datasets(a: Path, b: Path) -> None:
    import pyarrow.parquet as pq

    for name in DATASETS:
        ta, tb = _data_tables(a, name), _data_tables(b, name)
        assert ta.num_rows == tb.num_rows, name
        assert ta.equals(tb), f"{name}: data differs between {a} and {b}"
        ea = pq.read_table(sorted((a / name / "meta" / "episodes").glob("*/*.parquet")))
        eb = pq.read_table(sorted((b / name / "meta" / "episodes").glob("*/*.parquet")))
        assert ea.column_names == eb.column_names, name
        for c in ea.column_names:
            if c in ("data/chunk_index", "data/file_index"):
                continue  # one data file per shard: the grouping follows the shard size, the rows do not
            if c.startswith("stats/index/"):
                # LeRobot's merge shifts the per-episode stats of `index` (the global frame counter) by
                # each shard's offset: the same numbers up to rounding when the shards are cut
                # differently, and its quantile estimates up to a fraction of a frame.
                np.testing.assert_allclose(
                    np.array(ea[c].to_pylist()), np.array(eb[c].to_pylist()), rtol=1e-9, atol=1.0, err_msg=f"{name} {c}"
                )
            else:
                assert ea[c].equals(eb[c]), f"{name}: episode metadata {c} differs"
        ia, ib = (json.loads((r / name / "meta" / "info.json").read_text()) for r in (a, b))
        assert ia == ib, name
    sa, sb = (json.loads((r / "collect.json").read_text())["summary"] for r in (a, b))
    for k in ("seed_range", "kept_seeds", "successes", "failures", "datasets"):
        assert sa[k] == sb[k], k


# -- pure logic ------------------------------------------------------------------------------------------
def test_segments_and_outcomes():
    expert = np.array([0, 0, 1, 1, 1, 0, 0, 2, 2])
    recovery = np.array([0, 0, 0, 1, 0, 0, 1, 0, 0], dtype=bool)
    segs = split_segments(expert, recovery, success=True)
    assert [(s.start, s.stop, s.expert) for s in segs] == [(0, 2, "nav"), (2, 5, "pick"), (5, 7, "nav"), (7, 9, "place")]
    # pick retried inside its segment but ended doing its job; the second nav ended backing off.
    assert [s.outcome for s in segs] == [OUTCOME_COMPLETED, OUTCOME_COMPLETED, OUTCOME_RECOVERY, OUTCOME_COMPLETED]
    assert split_segments(expert, recovery, success=False)[-1].outcome == OUTCOME_FAILED


def test_selection_is_first_n_successes_in_seed_order():
    def o(seed, ok, steps=10):
        return {"seed": seed, "success": ok, "steps": steps}

    outcomes = {0: [o(0, True), o(1, False)], 1: [o(2, True), o(3, True)], 2: [o(4, True), o(5, True)]}
    sel = select(outcomes, trajectories=2, keep_failures=False)
    assert sel.done and sel.last_shard == 1 and sel.skipped == [2]
    assert [p.keep_seeds for p in sel.plans.values()] == [(0,), (2,)]
    assert sel.plans[1].trajectory_offset == 1 and sel.plans[1].frame_offset == 10
    assert len(sel.used) == 3 and sel.successes == 2
    kf = select(outcomes, trajectories=2, keep_failures=True)
    assert [p.keep_seeds for p in kf.plans.values()] == [(0, 1), (2,)] and kf.plans[1].frame_offset == 20
    # An unknown shard stops the plan: nothing after a gap is decided.
    gap = select({0: outcomes[0], 2: outcomes[2]}, trajectories=2, keep_failures=False)
    assert not gap.done and list(gap.plans) == [0]


def test_a_small_request_gets_small_shards():
    assert default_shard_size(4, 1) == 4
    assert default_shard_size(4, 2) == 2
    assert default_shard_size(5, 2) == 3
    assert default_shard_size(1, 8) == 1
    assert default_shard_size(10_000, 2) == DEFAULT_SHARD_SIZE
    cfg = CollectConfig(out=Path("run"), trajectories=4, workers=2)
    assert cfg.with_shard_size().resolved()["shard_size"] == 2
    assert cfg.with_shard_size(previous=7).shard_size == 7  # a resumed run's
    explicit = CollectConfig(out=Path("run"), trajectories=4, workers=2, shard_size=50)
    assert explicit.with_shard_size(previous=7).shard_size == 50


def test_resume_keeps_the_shard_size_of_the_run_it_continues(tmp_path):
    from hmer_data.collect.run import RUN_FILE, prepare_out

    out = tmp_path / "run"
    cfg, _ = prepare_out(_cfg(out, trajectories=6, shard_size=None))
    assert cfg.shard_size == 6
    recorded = json.loads((out / RUN_FILE).read_text())
    assert recorded["config"]["shard_size"] == recorded["fingerprint"]["shard_size"] == 6
    resumed, _ = prepare_out(_cfg(out, trajectories=2, workers=2, shard_size=None, resume=True))
    assert resumed.shard_size == 6


def test_a_resumed_run_counts_the_successes_it_already_holds(reference_run, tmp_path, capsys):
    import shutil

    out = tmp_path / reference_run.name
    shutil.copytree(reference_run, out)
    capsys.readouterr()
    s = _collect(_cfg(out, shard_size=2, overlap_writes="off", resume=True, progress=True))
    assert s["reused_shards"] == [0]  # nothing left to simulate
    lines = [ln for ln in capsys.readouterr().err.splitlines() if ln.startswith("hmer-collect")]
    assert lines and f"{N_REF}/{N_REF}" in lines[0], lines  # the bar starts at the reused successes, not at 0


def test_a_run_recorded_with_other_columns_is_not_resumed(tmp_path):
    """Shards with other features could not be merged into one dataset: the resume is refused up front."""
    from hmer_data.collect.run import RUN_FILE, prepare_out

    out = tmp_path / "run"
    prepare_out(_cfg(out, trajectories=2))
    doc = json.loads((out / RUN_FILE).read_text())
    assert doc["fingerprint"]["features"] == _cfg(out).features_hash()
    doc["fingerprint"]["features"] = "recorded-before"  # as a run from before a column was added
    (out / RUN_FILE).write_text(json.dumps(doc))
    with pytest.raises(ConfigError, match="features"):
        prepare_out(_cfg(out, trajectories=2, resume=True))
    assert _cfg(out, full_images=True).features_hash() != _cfg(out).features_hash()


def test_bad_config_values_are_refused(tmp_path):
    from hmer_data.collect.cli import main

    for args in (["--trajectories=0"], ["--workers=0"], ["--seed=1000000"], ["--shard-size=0"]):
        assert main([f"--out={tmp_path / 'x'}", *args, "--no-progress"]) == 2
    assert not (tmp_path / "x").exists()


def test_ray_missing_is_a_one_line_error(tmp_path, monkeypatch, capsys):
    import importlib.util

    from hmer_data.collect.cli import main

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "ray" else real(name, *a))
    assert main([f"--out={tmp_path / 'r'}", "--backend=ray", "--no-progress"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "ray" in err.lower() and "pip install" in err


# -- the reference run -------------------------------------------------------------------------------------
def test_existing_dir_without_resume_is_refused(reference_run, capsys):
    from hmer_data.collect.cli import main

    before = sorted(p.name for p in reference_run.iterdir())
    assert main([f"--out={reference_run}", "--trajectories=2", "--no-progress"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "--resume" in err
    assert sorted(p.name for p in reference_run.iterdir()) == before
    with pytest.raises(ConfigError):
        _collect(_cfg(reference_run, resume=True, seed=5))  # resume with other settings: refused too


def test_plain_lerobot_loads_all_four_offline(reference_run):
    """In a fresh interpreter with HF_HUB_OFFLINE=1 and nothing of hmer_data imported."""
    script = textwrap.dedent(
        f"""
        import json
        from lerobot.datasets.lerobot_dataset import LeRobotDataset
        out = {{}}
        for name in {list(DATASETS)!r}:
            ds = LeRobotDataset("local/{reference_run.name}_" + name, root={str(reference_run)!r} + "/" + name)
            item = ds[len(ds) - 1]
            out[name] = {{"fps": ds.fps, "episodes": ds.num_episodes, "frames": ds.num_frames,
                "features": {{k: [v["dtype"], list(v["shape"])] for k, v in ds.meta.features.items()}},
                "shapes": {{k: list(v.shape) for k, v in item.items() if hasattr(v, "shape")}}, "task": item["task"]}}
        print("RESULT" + json.dumps(out))
        """
    )
    env = _env()
    env.pop("PYTHONPATH")
    p = subprocess.run([PY, "-c", script], capture_output=True, text=True, env=env, cwd="/")
    assert p.returncode == 0, p.stderr[-3000:]
    res = json.loads(p.stdout.split("RESULT", 1)[1])
    summary = json.loads((reference_run / "collect.json").read_text())["summary"]
    for name in DATASETS:
        r = res[name]
        assert r["fps"] == 10
        declared = features_for(name)
        for k, ft in declared.items():
            assert r["features"][k] == [ft["dtype"], list(ft["shape"])], (name, k)
        assert set(r["features"]) - set(declared) == set(DEFAULT_COLUMNS)
        for k, ft in declared.items():
            if ft["dtype"] == "image":
                assert r["shapes"][k] == [3, 84, 84]  # LeRobot returns channel-first float images
            elif list(ft["shape"]) != [1]:
                assert r["shapes"][k] == list(ft["shape"]), (name, k)
        assert r["task"].startswith(name + ":")
        assert r["episodes"] == summary["datasets"][name]["episodes"] and r["frames"] == summary["datasets"][name]["frames"]
    assert res["full"]["episodes"] == N_REF


def test_lerobot_dataset_viz_writes_an_rrd_for_pick(reference_run, tmp_path):
    """LeRobot's own ``lerobot-dataset-viz`` CLI, offline, saves a Rerun recording of a pick episode."""
    viz = Path(PY).parent / "lerobot-dataset-viz"
    if not viz.exists():
        pytest.skip("lerobot-dataset-viz is not installed next to this interpreter")
    out = tmp_path / "rrd"
    args = [
        str(viz), f"--repo-id=local/{reference_run.name}_pick", f"--root={reference_run / 'pick'}", "--episode-index=0",
        "--save=1", f"--output-dir={out}", "--mode=local", "--num-workers=0",
    ]  # fmt: skip
    env = _env()
    env.pop("PYTHONPATH")
    p = subprocess.run(args, capture_output=True, text=True, env=env, cwd=tmp_path)
    assert p.returncode == 0, p.stderr[-3000:]
    files = sorted(out.glob("*.rrd"))
    assert len(files) == 1, (files, p.stderr[-2000:])
    assert files[0].stat().st_size > 1024
    try:
        from rerun.recording import load_recording
    except ImportError:  # rerun-sdk without a Python reader: the file's existence and size are checked
        return
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        rec = load_recording(files[0])
    entities = set(rec.schema().entity_paths())
    assert {"/action", "/state"} <= entities, entities


def test_every_full_frame_is_in_exactly_one_phase_dataset(reference_run):
    full = _columns(_load(reference_run, "full"))
    hits = np.zeros(len(full["index"]), dtype=int)
    for name in PHASES:
        ph = _columns(_load(reference_run, name))
        np.add.at(hits, ph[FULL_INDEX], 1)
        rows = ph[FULL_INDEX]
        # The phase frame is the same step as the full frame it points to.
        assert np.array_equal(full["index"][rows], rows)
        assert np.array_equal(full["frame_index"][rows], ph[FULL_FRAME_INDEX])
        assert np.array_equal(full[TRAJECTORY_INDEX][rows], ph[TRAJECTORY_INDEX])
        assert np.array_equal(full["episode_index"][rows], ph[TRAJECTORY_INDEX])
        assert np.array_equal(full[ACTION][rows], ph[ACTION])
        assert np.array_equal(full[SEED][rows], ph[SEED])
        assert (full[EXPERT_INDEX][rows] == EXPERTS.index(name)).all() and (ph[EXPERT_INDEX] == EXPERTS.index(name)).all()
        # next.reward of a phase frame is that expert's reward of the step's result.
        assert np.array_equal(full[NEXT_EXPERT_REWARDS][rows, EXPERTS.index(name)], ph[NEXT_REWARD])
        for k in (OBS_STATE, *[k for k in LOW_DIM_OBS if k in ph and k != OBS_STATE]):
            assert np.array_equal(full[k][rows], ph[k]), (name, k)
    assert (hits == 1).all(), f"{(hits != 1).sum()} full frames not in exactly one phase dataset"


def test_phase_episodes_are_expert_segments(reference_run):
    for name in PHASES:
        ds = _load(reference_run, name)
        cols = _columns(ds)
        eps = ds.meta.episodes
        for a, b in zip(eps["dataset_from_index"], eps["dataset_to_index"], strict=True):
            fi = cols[FULL_INDEX][a:b]
            assert np.array_equal(np.diff(fi), np.ones(b - a - 1, dtype=np.int64)), "a segment is a run of consecutive steps"
            done = cols[NEXT_DONE][a:b]
            assert done[-1] and not done[:-1].any()
            outcome = cols[SEGMENT_OUTCOME][a:b]
            assert (outcome == outcome[0]).all()
            assert cols[NEXT_SUCCESS][a:b][-1] == (outcome[0] == OUTCOME_COMPLETED) and not cols[NEXT_SUCCESS][a : b - 1].any()
            assert cols[TRAJECTORY_SUCCESS][a:b].all()  # no failures kept by default
        assert set(ds.meta.features) >= {RECOVERY, SEGMENT_OUTCOME, TRAJECTORY_INDEX, SEED, EXPERT_INDEX, FULL_INDEX}
    assert OBS_IMAGE_FRONT in _load(reference_run, "pick").meta.features
    for name in ("nav", "place", "full"):
        assert OBS_IMAGE_FRONT not in _load(reference_run, name).meta.features
    pick = _columns(_load(reference_run, "pick"), [IMAGE_RENDERED])
    assert pick[IMAGE_RENDERED].mean() > 0.9  # the planner asks for the camera while picking


def test_nav_starts_pick_their_share_of_seeds_by_the_seed_alone():
    from hmer_data.collect.config import reset_task_of

    for share in (0.0, 0.1, 0.25, 0.5, 1.0):
        picked = [reset_task_of(s, share) == "nav" for s in range(1000)]
        for a in range(0, 900, 97):  # every window of consecutive seeds holds the share to within one
            assert abs(sum(picked[a : a + 100]) - 100 * share) <= 1, (share, a)
    assert all(reset_task_of(s, 1.0) == "nav" for s in range(50)) and not any(reset_task_of(s, 0.0) == "nav" for s in range(50))
    with pytest.raises(ConfigError, match="nav-starts"):
        _cfg(Path("x"), nav_starts=1.5).validate()


def test_resimulation_reproduces_recorded_observations_bit_for_bit(reference_run):
    from hmer_data.collect.recorder import make_env
    from hmer_data.collect.render import replay

    ds = _load(reference_run, "full")
    cols = _columns(ds)
    eps = ds.meta.episodes
    env = make_env()
    starts: list[str] = []
    try:
        for a, b in zip(eps["dataset_from_index"], eps["dataset_to_index"], strict=True):
            start = RESET_TASKS[int(cols[RESET_TASK][a])]
            starts.append(start)
            assert (cols[RESET_TASK][a:b] == cols[RESET_TASK][a]).all()
            x, y, _ = cols[PRIV_BASE_POSE][a]
            dock = env.unwrapped.layout.dock_pose
            near_dock = math.hypot(x - dock[0], y - dock[1]) <= math.sqrt(2) * env.unwrapped.cfg.randomization.start_xy_m + 1e-6
            assert near_dock == (start == "full"), (start, x, y)
            seen = replay(env, int(cols[SEED][a]), cols[ACTION][a:b], reset_task=start)  # no camera requests at all
            for k in LOW_DIM_OBS:
                got = np.stack([o[k] for o in seen])
                assert got.dtype == np.float32 == cols[k].dtype
                assert np.array_equal(got, cols[k][a:b]), k
    finally:
        env.close()
    assert sorted(starts) == ["full", "nav"]  # the dock start and the aisle start both re-simulate
    summary = json.loads((reference_run / "collect.json").read_text())["summary"]
    assert {k: v["kept"] for k, v in summary["reset_tasks"].items()} == {"full": 1, "nav": 1}


def test_provenance_and_cards(reference_run):
    from hmer_data.collect.cards import read_provenance

    for name in DATASETS:
        prov = read_provenance(reference_run / name)
        assert prov["env_id"] == "hmer/ForkliftWarehouse-v0" and prov["model_hash"] and prov["packages"]["lerobot"]
        assert prov["config"]["trajectories"] == N_REF and prov["config"]["planner_method"] == "rule-based-fsm"
        s = prov["summary"]
        assert s["seed_range"][0] == 0 and s["successes"] == N_REF and s["seeds_used"] == s["successes"] + s["failures"]
        card = (reference_run / name / "README.md").read_text()
        for needle in ("LeRobotDataset(", "success rate", "fork_height", "Seeds", f"local/{reference_run.name}_{name}"):
            assert needle in card, (name, needle)


def test_render_adds_images_by_resimulation(reference_run, tmp_path, monkeypatch):
    import shutil

    import pyarrow as pa

    import datasets
    from hmer_data.collect.render import render

    user_cache = tmp_path / "user-datasets-cache"
    monkeypatch.setattr(datasets.config, "HF_DATASETS_CACHE", user_cache)

    run = tmp_path / reference_run.name
    run.mkdir()
    for name in ("full", "pick"):
        shutil.copytree(reference_run / name, run / name)
    shutil.copy(reference_run / "collect.json", run / "collect.json")
    out = render(RenderConfig(run=run, episodes=(0,), progress=False))
    # render reads full's rows from its parquet files: no copy of them lands in the user's cache
    for f in user_cache.rglob("*.arrow") if user_cache.exists() else ():
        with pa.memory_map(str(f)) as src:
            assert ACTION not in pa.ipc.open_stream(src).schema.names, f"{f} holds a copy of full's data"
    ds = _load(run, "full_images")
    assert ds.num_episodes == 1 and ds.meta.features[OBS_IMAGE_FRONT]["dtype"] == "image"
    full = _columns(_load(run, "full"))
    cols = _columns(ds)
    n = len(cols["index"])
    for k in (*LOW_DIM_OBS, ACTION, SEED):
        assert np.array_equal(cols[k], full[k][:n])
    # Where the planner had the camera on, the re-rendered image is the one the pick expert saw.
    pick = _load(run, "pick")
    pc = _columns(pick, [FULL_INDEX, IMAGE_RENDERED, TRAJECTORY_INDEX])
    rows = np.flatnonzero(pc[IMAGE_RENDERED] & (pc[TRAJECTORY_INDEX] == 0))[:5]
    assert len(rows)
    for r in rows:
        a = pick[int(r)][OBS_IMAGE_FRONT]
        b = ds[int(pc[FULL_INDEX][r])][OBS_IMAGE_FRONT]
        assert a.shape == b.shape and bool((a == b).all())
    with pytest.raises(ConfigError):
        render(RenderConfig(run=run, progress=False))  # never overwrites full_images
    assert out == run / "full_images"


def test_push_stops_at_the_network_boundary(reference_run, monkeypatch):
    """push_to_hub is reached and fails offline (no token, no network here): nothing else is in the way."""
    import huggingface_hub.constants as hc

    from hmer_data.collect.push import push

    monkeypatch.setattr(hc, "HF_HUB_OFFLINE", True)
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    calls = []
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    real = LeRobotDataset.push_to_hub

    def spy(self, *a, **kw):
        calls.append((self.repo_id, kw))
        return real(self, *a, **kw)

    monkeypatch.setattr(LeRobotDataset, "push_to_hub", spy)
    with pytest.raises(Exception) as err:
        push(PushConfig(run=reference_run, namespace="someone", datasets=("nav",)))
    assert calls and calls[0][0] == f"someone/{reference_run.name}_nav" and "LeRobotDataset(" in calls[0][1]["dataset_description"]
    assert "offline" in f"{type(err.value).__name__} {err.value}".lower() or "connect" in str(err.value).lower()


def test_keep_failures_marks_and_counts_them(tmp_path):
    # A 700-step limit: seed 3 (about 940 steps) times out, seed 4 (about 590) succeeds.
    out = tmp_path / "kf"
    s = _collect(_cfg(out, trajectories=1, seed=3, shard_size=2, keep_failures=True, max_episode_steps=700))
    assert s["successes"] == 1 and s["failures"] == 1 and s["failures_kept"] == 1 and s["kept_seeds"] == [3, 4]
    assert s["failed_seeds"][0]["failure_reason"] == "timeout"
    full = _columns(_load(out, "full"), [TRAJECTORY_INDEX, SEED, TRAJECTORY_SUCCESS, "episode_index"])
    assert not full[TRAJECTORY_SUCCESS][full[SEED] == 3].any() and full[TRAJECTORY_SUCCESS][full[SEED] == 4].all()
    hits = np.zeros(len(full[SEED]), dtype=int)
    failed_outcomes = []
    for name in PHASES:
        ph = _columns(_load(out, name), [FULL_INDEX, SEED, SEGMENT_OUTCOME])
        np.add.at(hits, ph[FULL_INDEX], 1)
        failed_outcomes += list(ph[SEGMENT_OUTCOME][ph[SEED] == 3])
    assert (hits == 1).all() and OUTCOME_FAILED in failed_outcomes
    from hmer_data.collect.cards import read_provenance

    assert read_provenance(out / "full")["summary"]["failures"] == 1


def test_full_images_records_the_camera_at_every_step(tmp_path):
    """--full-images at the recorder and writer level (a short, truncated trajectory)."""
    from hmer_data.collect.recorder import TrajectoryRecorder, make_env
    from hmer_data.collect.writer import write_trajectories

    env = make_env(max_episode_steps=120)
    try:
        traj = TrajectoryRecorder(env, full_images=True).record(4)
    finally:
        env.close()
    assert not traj.success and traj.full_images.shape == (traj.steps, 84, 84, 3) and traj.full_images.max() > 0
    counts = write_trajectories(tmp_path / "w", "local/w", [traj], trajectory_offset=0, frame_offset=0, video=False)
    assert counts["full"] == {"episodes": 1, "frames": traj.steps}
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    full = LeRobotDataset("local/w_full", root=tmp_path / "w" / "full")
    assert full.meta.features[OBS_IMAGE_FRONT]["dtype"] == "image"
    img = full[traj.steps - 1][OBS_IMAGE_FRONT]
    assert np.array_equal((img.numpy().transpose(1, 2, 0) * 255).round().astype(np.uint8), traj.full_images[-1])


def test_too_few_successes_is_an_error(tmp_path):
    with pytest.raises(CollectError, match="only 0 of 1"):
        _collect(_cfg(tmp_path / "few", trajectories=1, max_seeds=1, max_episode_steps=20))


def test_linear_features_builds_the_same_features(reference_run):
    """The merge's linear ``datasets.Features.__init__`` gives the original's features and flags."""
    import copy

    import pyarrow.parquet as pq

    from datasets import Features, Image, List, Value
    from hmer_data.collect.upstream import linear_features

    files = [next((reference_run / n / sub).glob("*/*.parquet")) for n in DATASETS for sub in ("meta/episodes", "data")]
    schemas = [pq.read_schema(f) for f in files]
    old_style = {"a": [Value("float32")], "b": {"c": [[Value("int64")]]}, "img": Image()}  # datasets < 4 lists

    def build() -> list:
        out = [Features.from_arrow_schema(s) for s in schemas] + [Features(old_style)]
        return out + [copy.deepcopy(f) for f in out]

    original = Features.__init__
    want = build()
    with linear_features():
        got = build()
    assert Features.__init__ is original
    for w, g in zip(want, got, strict=True):
        assert dict(g) == dict(w)
        assert g._column_requires_decoding == w._column_requires_decoding
    assert got[len(schemas)]["b"] == {"c": List(List(Value("int64")))}
    assert sum(any(f._column_requires_decoding.values()) for f in want) >= 2  # pick's images and `img`: not all False


# -- parallel, crash and resume (subprocesses) -------------------------------------------------------------
def test_two_workers_and_smaller_shards_give_the_same_datasets(reference_run, tmp_path, monkeypatch):
    import datasets

    user_cache = tmp_path / "user-datasets-cache"
    monkeypatch.setattr(datasets.config, "HF_DATASETS_CACHE", user_cache)
    out = tmp_path / reference_run.name  # same folder name: same repo ids in the metadata
    s = _collect(_cfg(out, workers=2, shard_size=1))  # two spawned workers, one seed each
    # merging the image dataset goes through Dataset.from_parquet; its copies must not stay behind
    assert not user_cache.exists() or not any(user_cache.rglob("*.arrow"))
    assert not (out / ".merge-tmp").exists()
    assert s["shards"] == [{"index": 0, "name": "shard-00000", "seeds": [0, 1]}, {"index": 1, "name": "shard-00001", "seeds": [1, 2]}]
    # each shard says how its worker spent its time on it; the run sums them
    times = [json.loads((out / "shards" / sh["name"] / "shard.json").read_text())["time"] for sh in s["shards"]]
    assert all(t["simulate_s"] > 0 and t["write_s"] > 0 for t in times)
    assert s["shard_time_s"]["timed_shards"] == 2 and s["shard_time_s"]["untimed_shards"] == 0
    assert s["shard_time_s"]["simulate"] == pytest.approx(sum(t["simulate_s"] for t in times), abs=0.1)
    _assert_same_datasets(out, reference_run)


def test_kill_9_then_resume_equals_an_uninterrupted_run(reference_run, tmp_path):
    out = tmp_path / reference_run.name
    args = [PY, "-m", "hmer_data.collect.cli", f"--out={out}", f"--trajectories={N_REF}", "--shard-size=1", "--seed=0", "--nav-starts=0.5", "--no-progress"]
    proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=_env(), cwd=tmp_path, start_new_session=True)
    first = out / "shards" / "shard-00000" / "shard.json"
    wait_for(first.exists, proc, "the first shard was committed")
    os.killpg(proc.pid, signal.SIGKILL)  # the whole process tree, as a crash would
    proc.wait()
    assert not (out / "full").exists() and not (out / "shards" / "shard-00001").exists()
    p = subprocess.run([*args, "--resume"], capture_output=True, text=True, env=_env(), cwd=tmp_path)
    assert p.returncode == 0, p.stderr[-3000:]
    assert "Map:" not in p.stderr and "Generating train split" not in p.stderr  # a log, not a terminal: our lines only
    summary = json.loads((out / "collect.json").read_text())["summary"]
    assert summary["reused_shards"] == [0]  # only the uncommitted shard was collected again
    _assert_same_datasets(out, reference_run)


def test_ray_backend_local_instance(reference_run, tmp_path):
    pytest.importorskip("ray")
    out = tmp_path / reference_run.name
    p = subprocess.run(
        [PY, "-m", "hmer_data.collect.cli", f"--out={out}", f"--trajectories={N_REF}", "--workers=2", "--shard-size=1", "--nav-starts=0.5", "--backend=ray", "--no-progress"],
        capture_output=True, text=True, env=_env(RAY_ADDRESS="local"), cwd=tmp_path,
    )  # fmt: skip
    assert p.returncode == 0, p.stderr[-3000:]
    _assert_same_datasets(out, reference_run)


def _verify(run: Path, *extra: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [PY, "-m", "hmer_data.collect.cli", "verify", f"--run={run}", *extra], capture_output=True, text=True, env=_env(), cwd=run.parent
    )


def test_verify_passes_on_a_copy_of_a_run_and_names_the_damaged_file(reference_run, tmp_path):
    import shutil

    copy = tmp_path / "copy"
    shutil.copytree(reference_run, copy, ignore=shutil.ignore_patterns("shards"))  # what another lab receives
    p = _verify(copy, "--resimulate=2")
    assert p.returncode == 0, p.stdout + p.stderr
    lines = p.stdout.splitlines()
    names = [ln.split()[1].rstrip(":") for ln in lines if ln.startswith(("ok", "FAIL"))]
    assert names == ["record", "checksums", "counts", "stats", "images", "partition", "resimulation"]
    assert all(ln.startswith("ok") for ln in lines[:-1])

    target = sorted((copy / "nav" / "data").glob("*/*.parquet"))[0]
    blob = bytearray(target.read_bytes())
    blob[len(blob) // 2] ^= 0xFF  # one flipped byte
    target.write_bytes(bytes(blob))
    p = _verify(copy, "--resimulate=0")
    assert p.returncode == 1
    assert f"FAIL checksums: {target.relative_to(copy)} differs from SHA256SUMS" in p.stdout

    picks = sorted((copy / "pick" / "data").glob("*/*.parquet"))[0]
    picks.unlink()
    p = _verify(copy, "--resimulate=0")
    assert p.returncode == 1 and f"{picks.relative_to(copy)} is listed but missing" in p.stdout


def test_status_reports_what_the_run_record_and_its_shards_hold(reference_run, tmp_path):
    from hmer_data.collect.status import StatusConfig, status_lines

    summary = json.loads((reference_run / "collect.json").read_text())["summary"]
    lines = status_lines(StatusConfig(reference_run))
    text = "\n".join(lines)
    assert lines[0].startswith(f"run: {reference_run} (complete; target {N_REF:,} trajectories")
    assert f"trajectories: {summary['successes']:,} successes of {summary['seeds_used']:,} seeds" in text
    for name, c in summary["datasets"].items():
        assert f"{name} {c['episodes']:,} episodes / {c['frames']:,} frames" in text
    assert "worker time:" in text and text.endswith("left: none to collect")
    # a run in progress towards more: the record says so, and what is left is counted from the shards
    part = tmp_path / "part"
    shutil.copytree(reference_run, part, ignore=shutil.ignore_patterns("nav", "pick", "place", "full"))
    record = json.loads((part / "collect.json").read_text())
    config = {**record["config"], "trajectories": 5}
    (part / "collect.json").write_text(json.dumps({"status": "running", "config": config, "fingerprint": record["fingerprint"]}))
    text = "\n".join(status_lines(StatusConfig(part)))
    assert f"shards: {len(summary['shards'])} committed" in text and f"left: {5 - summary['successes']:,} trajectories" in text
    with pytest.raises(ConfigError, match="not a hmer-collect run folder"):
        status_lines(StatusConfig(tmp_path))


def test_verify_checks_the_data_itself_without_checksums(reference_run, tmp_path):
    import shutil

    copy = tmp_path / "copy"
    shutil.copytree(reference_run, copy, ignore=shutil.ignore_patterns("shards"))
    stats_file = copy / "place" / "meta" / "stats.json"
    stats = json.loads(stats_file.read_text())
    stats[ACTION]["max"][0] += 0.01  # a statistic that no longer describes the data
    stats_file.write_text(json.dumps(stats))
    # a damaged image: the PNG's bytes change but the parquet file still reads
    import pyarrow as pa
    import pyarrow.parquet as pq

    f = sorted((copy / "pick" / "data").glob("*/*.parquet"))[0]
    table = pq.read_table(f)
    col = table[OBS_IMAGE_FRONT].combine_chunks()
    blobs = col.field("bytes").to_pylist()
    blobs[3] = blobs[3][:-20] + bytes(20)
    fixed = pa.StructArray.from_arrays([pa.array(blobs, pa.binary()), col.field("path")], fields=list(col.type))
    pq.write_table(table.set_column(table.schema.get_field_index(OBS_IMAGE_FRONT), OBS_IMAGE_FRONT, fixed), f)
    p = _verify(copy, "--no-checksums", "--resimulate=0")
    assert p.returncode == 1
    assert "FAIL stats: place/meta/stats.json: action max differs from the data" in p.stdout
    assert f"FAIL images: {f.relative_to(copy)}: {OBS_IMAGE_FRONT} of 1 frames damaged" in p.stdout
    assert "ok   partition" in p.stdout and "ok   counts" in p.stdout


def test_verify_refuses_a_folder_that_is_not_a_run(tmp_path):
    p = _verify(tmp_path)
    assert p.returncode == 2 and "holds no dataset folders" in p.stderr


def test_push_dry_run_writes_what_a_push_uploads_and_loads_back(reference_run, tmp_path, monkeypatch):
    import huggingface_hub.constants as hc
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.datasets.utils import create_lerobot_dataset_card

    import datasets
    from hmer_data.collect.cards import CITATION_BIBTEX
    from hmer_data.collect.push import push, upload_files

    out = tmp_path / "hub"
    names = ("nav", "pick", "place", "full")
    # The user's cache, this test's own: the run's shared one changes under the other test workers.
    cache = tmp_path / "user-datasets-cache"
    cache.mkdir()
    monkeypatch.setattr(datasets.config, "HF_DATASETS_CACHE", cache)
    assert push(PushConfig(run=reference_run, namespace="someone", dry_run=True, out=out)) == [f"someone/{reference_run.name}_{n}" for n in names]
    # Loading back copied every parquet file into a cache of its own, removed afterwards: the user's is as it was.
    assert list(cache.rglob("*")) == []
    assert sorted(p.name for p in out.iterdir()) == sorted(["upload.json", *(f"{reference_run.name}_{n}" for n in names)])
    doc = json.loads((out / "upload.json").read_text())
    for n, repo in zip(names, doc["repos"], strict=True):
        folder = out / f"{reference_run.name}_{n}"
        assert [f["path"] for f in repo["files"]] == upload_files(reference_run / n)  # the same files, README replaced by the card
        assert repo["problems"] == [] and repo["total_bytes"] == sum((folder / f["path"]).stat().st_size for f in repo["files"])
        ds = LeRobotDataset(repo["repo_id"], root=folder, video_backend="pyav")
        assert (ds.num_episodes, ds.num_frames) == (repo["episodes"], repo["frames"]) == (
            json.loads((reference_run / n / "meta" / "info.json").read_text())["total_episodes"],
            json.loads((reference_run / n / "meta" / "info.json").read_text())["total_frames"],
        )
        card = (folder / "README.md").read_text()
        assert CITATION_BIBTEX in card and "## Contents" in card and "license: apache-2.0" in card
    assert "| 0 | `drive` |" in (out / f"{reference_run.name}_nav" / "README.md").read_text()  # the manoeuvre classes, counted

    # The card a real push writes is the dry run's, byte for byte.
    monkeypatch.setattr(hc, "HF_HUB_OFFLINE", True)
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    seen = {}

    def capture(self, tags=None, license=None, private=None, **card_kwargs):
        seen["card"] = create_lerobot_dataset_card(tags=tags, dataset_info=self.meta.info, license=license, repo_id=self.repo_id, **card_kwargs)

    monkeypatch.setattr(LeRobotDataset, "push_to_hub", capture)
    push(PushConfig(run=reference_run, namespace="someone", datasets=("nav",)))
    assert str(seen["card"]) == (out / f"{reference_run.name}_nav" / "README.md").read_text()
    with pytest.raises(ConfigError, match="nothing is overwritten"):
        push(PushConfig(run=reference_run, namespace="someone", dry_run=True, out=out))


def test_the_command_line_says_a_dry_run_uploaded_nothing(reference_run, tmp_path, capsys):
    from hmer_data.collect.cli import main

    out = tmp_path / "hub"
    assert main(["push", f"--run={reference_run}", "--namespace=someone", "--datasets", "place", "--dry-run", f"--out={out}"]) == 0
    said = capsys.readouterr().out
    assert "dry run, nothing uploaded" in said and f"to {out}/" in said and "pushed" not in said
    assert (out / "upload.json").is_file()


def test_a_reused_shard_with_a_failure_matches_its_re_simulation():
    from hmer_data.collect.run import same_outcomes

    failed = {"seed": 102, "success": False, "cycle_time_s": float("nan"), "retries": {"replan": 1}}
    assert same_outcomes([failed], [dict(failed)])  # NaN cycle times: the same outcome
    assert not same_outcomes([failed], [{**failed, "retries": {}}])


def test_phase_datasets_store_each_record_field_once_and_readers_cut_it_back(reference_run):
    import pyarrow.parquet as pq

    from hmer_data.dataset_io import packed_keys, read_record_table
    from hmer_data.records import ENV_STATE_KEYS, RECORD_KEYS, environment_state

    for expert in PHASES:
        root = reference_run / expert
        feats = json.loads((root / "meta" / "info.json").read_text())["features"]
        files = sorted((root / "data").glob("*/*.parquet"))
        stored = set(pq.read_schema(files[0]).names)
        assert not stored & set(ENV_STATE_KEYS[Expert(expert)])  # no field in its own column as well
        assert set(packed_keys(feats)) == set(ENV_STATE_KEYS[Expert(expert)])
        keys = [k for k in RECORD_KEYS[Expert(expert)] if k != OBS_IMAGE_FRONT]
        table = read_record_table(files, keys, feats)
        rows = {k: np.asarray(table[k].to_pylist(), np.float32) for k in keys}
        env = np.asarray(pq.read_table(files, columns=[OBS_ENV_STATE])[OBS_ENV_STATE].to_pylist(), np.float32)
        for t in (0, len(env) // 2, len(env) - 1):  # the concatenation of the cut fields is the stored vector, bit for bit
            assert np.array_equal(environment_state(Expert(expert), {k: rows[k][t] for k in keys}), env[t])


def test_the_cards_contents_count_the_frames_no_expert_decided(tmp_path):
    """A recovery frame's manoeuvre is NO_MANOEUVRE (-1): counted on its own line, not as a class."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    from hmer_data.collect.cards import data_figures
    from hmer_data.keys import MANOEUVRE, NO_MANOEUVRE

    root = tmp_path / "nav"
    (root / "data" / "chunk-000").mkdir(parents=True)
    (root / "meta").mkdir()
    names = ["drive", "wait"]
    scalar = {"dtype": "int64", "shape": [1], "names": None}
    feats = {TRAJECTORY_INDEX: scalar, RECOVERY: {**scalar, "dtype": "bool"}, RESET_TASK: scalar, MANOEUVRE: {**scalar, "names": names}}
    (root / "meta" / "info.json").write_text(json.dumps({"features": feats, "total_frames": 5, "total_episodes": 2}))
    table = {TRAJECTORY_INDEX: [0, 0, 0, 1, 1], RECOVERY: [False, True, False, False, False], RESET_TASK: [0, 0, 0, 1, 1], MANOEUVRE: [0, NO_MANOEUVRE, 1, 1, 1]}
    pq.write_table(pa.table(table), root / "data" / "chunk-000" / "file-000.parquet")
    text = data_figures(root, "nav")
    assert "| 0 | `drive` | 1 | 20.0% |" in text and "| 1 | `wait` | 3 | 60.0% |" in text
    assert f"| {NO_MANOEUVRE} | none (the planner's recovery motion) | 1 | 20.0% |" in text
    assert "full 1, nav 1" in text and "2 episodes, 5 frames" in text
