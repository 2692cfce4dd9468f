"""hmer-viz: an episode of a tiny collected run replayed into an .rrd file and read back with Rerun's reader."""

from __future__ import annotations

import os
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from hmer_data.collect.config import CollectConfig

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory) -> Path:
    from hmer_data.collect.run import collect

    out = tmp_path_factory.mktemp("viz") / "run"
    collect(CollectConfig(out=out, trajectories=1, workers=1, seed=0, shard_size=1, progress=False))
    return out


def _read(path: Path) -> tuple[set[str], dict[str, set[int]]]:
    """Entity paths of a recording and, per entity, the distinct values of its `frame` timeline."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        from rerun.recording import load_recording

        rec = load_recording(str(path))
    paths = set(rec.schema().entity_paths())
    frames: dict[str, set[int]] = {}
    for chunk in rec.chunks():
        if chunk.is_static or "frame" not in chunk.timeline_names:
            continue
        col = chunk.to_record_batch().column("frame")
        frames.setdefault(str(chunk.entity_path), set()).update(int(v) for v in col.cast("int64").to_pylist())
    return paths, frames


def _length(dataset: Path, episode: int) -> int:
    t = pq.read_table(next((dataset / "meta" / "episodes").glob("*/*.parquet")), columns=["episode_index", "length"])
    return dict(zip(t["episode_index"].to_pylist(), t["length"].to_pylist(), strict=True))[episode]


def test_full_episode_to_rrd(tiny_run, tmp_path):
    from hmer_data.viz.cli import main

    rrd = tmp_path / "full.rrd"
    assert main([str(tiny_run / "full"), "--episode=0", f"--save={rrd}"]) == 0
    paths, frames = _read(rrd)
    n = _length(tiny_run / "full", 0)
    for p in (
        "/world/static/wall_north",
        "/world/slots/bay_0",
        "/world/forklift",
        "/world/forklift/chassis",
        "/world/cargo",
        "/world/trajectory",
        "/world/lidar",
        "/plots/state/fork_height",
        "/plots/action/v",
        "/events",
    ):
        assert p in paths, p
    for p in ("/world/forklift", "/world/lidar", "/plots/state/fork_height", "/plots/action/clamp"):
        assert frames[p] == set(range(n)), p
    assert "/camera/front" not in paths  # full was collected without images
    assert len(frames["/events"]) >= 3  # nav -> pick -> nav -> place at least
    # the driven path: a growing strip every 10 frames and at the last one, not the whole path at every frame
    strips = _rows(rrd, "/world/trajectory", "LineStrips3D:strips")
    assert [f for f, _ in strips] == sorted({*range(9, n, 10), n - 1})
    assert [len(s[0]) for _, s in strips] == [f + 1 for f, _ in strips]


def test_pick_episode_to_rrd(tiny_run, tmp_path):
    from hmer_data.viz.replay import load_episode, replay

    ep = load_episode(tiny_run / "pick", 0)
    assert ep.pose_source == "full"  # poses joined from the sibling full dataset through full_index
    rrd = replay(tiny_run / "pick", 0, tmp_path / "pick.rrd")
    paths, frames = _read(rrd)
    for p in ("/camera/front", "/plots/state/fork_height", "/events", "/world/forklift", "/world/cargo"):
        assert p in paths, p
    assert len(frames["/plots/state/fork_height"]) == ep.length == _length(tiny_run / "pick", 0)
    rendered = int(np.count_nonzero(ep.columns["camera_rendered"]))
    assert 0 < len(frames["/camera/front"]) <= ep.length and rendered > 0
    assert "/world/lidar" not in paths  # the pick expert does not see the LiDAR
    # the manoeuvre of every frame that has one (not the planner's recovery motions), by name
    decided = int(np.count_nonzero(ep.columns["manoeuvre"] >= 0))
    assert 0 < decided == len(frames["/manoeuvre"]) == len(frames["/plots/manoeuvre/pick"])
    names = {t for _, v in _rows(rrd, "/manoeuvre", "TextLog:text") for t in v}
    assert {"pick: insert", "pick: seat", "pick: lift"} <= names, names


def _cli(*args: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "MUJOCO_GL": "egl", "HF_HUB_OFFLINE": "1", "PYTHONPATH": str(ROOT)}
    return subprocess.run([sys.executable, "-m", "hmer_data.viz.cli", *args], capture_output=True, text=True, env=env)


def test_bad_input_is_one_line_error(tiny_run, tmp_path):
    r = _cli(str(tiny_run / "pick"), "--episode=99", f"--save={tmp_path / 'x.rrd'}")
    assert r.returncode == 2
    assert r.stderr.strip().startswith("hmer-viz: error: episode 99 is not in") and len(r.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "x.rrd").exists()
    r = _cli(str(tmp_path / "missing"), f"--save={tmp_path / 'x.rrd'}")
    assert r.returncode == 2 and r.stderr.strip().startswith("hmer-viz: error:") and len(r.stderr.strip().splitlines()) == 1


def _rows(path: Path, entity: str, component: str) -> list[tuple[int, object]]:
    """(frame, value) of one component of one entity, in frame order."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        from rerun.recording import load_recording

        rec = load_recording(str(path))
    out = []
    for chunk in rec.chunks():
        if str(chunk.entity_path) != entity or "frame" not in chunk.timeline_names:
            continue
        rb = chunk.to_record_batch()
        if component in rb.schema.names:
            out += zip(rb.column("frame").cast("int64").to_pylist(), rb.column(component).to_pylist(), strict=True)
    return sorted(out, key=lambda r: r[0])


@pytest.fixture(scope="module")
def live_eval(tmp_path_factory) -> tuple[Path, Path]:
    """hmer-eval --rerun on one tuning scenario, asked for 2 workers (--rerun runs the episodes in-process)."""
    from hmer_data.eval import cli

    tmp = tmp_path_factory.mktemp("live")
    rrd, out = tmp / "eval.rrd", tmp / "eval"
    argv = ["hmer-eval", "--split", "tuning", "--episodes", "1", "--workers", "2", "--out", str(out), "--rerun", str(rrd), "--no-progress"]
    mp = pytest.MonkeyPatch()
    mp.setattr(sys, "argv", argv)
    try:
        cli.main()
    finally:
        mp.undo()
    return rrd, out


def test_eval_rerun_logs_the_live_episode(live_eval):
    import json

    rrd, out = live_eval
    (episode,) = [json.loads(line) for line in (out / "episodes_rule-based-fsm.jsonl").read_text().splitlines()]
    steps, prefix = episode["steps"], f"/rule-based-fsm/seed_{episode['seed']}"
    paths, frames = _read(rrd)
    for p in (
        "/world/static/wall_north",
        "/world/slots/bay_0",
        "/world/forklift",
        "/world/forklift/chassis",
        "/world/cargo",
        "/world/trajectory",
        "/world/planned_path",
        "/world/lidar",
        "/camera/front",
        "/plots/state/fork_height",
        "/plots/action/v",
        "/events",
    ):
        assert prefix + p in paths, p
    assert not any(p.startswith("/world") for p in paths)  # everything under the episode's prefix
    assert prefix + "/world/localisation" not in paths  # unperturbed, the localisation is where the forklift is
    for p in ("/world/forklift", "/world/lidar", "/plots/state/fork_height", "/plots/action/clamp"):
        assert frames[prefix + p] == set(range(steps)), p
    assert 0 < len(frames[prefix + "/camera/front"]) < steps  # rendered while picking only
    plans = _rows(rrd, prefix + "/world/planned_path", "LineStrips3D:strips")
    assert 2 <= len(plans) <= 10  # to the pick zone, to the slot (and any re-plans), not every frame
    assert plans[0][0] == 0 and all(len(s[0]) >= 2 for _, s in plans)
    traj = _rows(rrd, prefix + "/world/trajectory", "LineStrips3D:strips")
    assert len(traj) == -(-steps // 10) and len(traj[-1][1][0]) == steps
    texts = [t for _, v in _rows(rrd, prefix + "/events", "TextLog:text") for t in v]
    for expert in ("nav", "pick", "place"):
        assert f"expert {expert}" in texts
    manoeuvres = {t for _, v in _rows(rrd, prefix + "/manoeuvre", "TextLog:text") for t in v}
    assert {"nav: drive", "pick: insert", "pick: lift"} <= manoeuvres, manoeuvres
    assert not any(t.startswith("place") for t in manoeuvres)  # the placer has none
    assert texts[-1].startswith("episode ends: success" if episode["success"] else "episode ends:")


def test_snapshot_draws_a_frame_of_the_recording(live_eval, tmp_path):
    from PIL import Image

    from hmer_data.viz.snapshot import Recording, default_frame, snapshot

    rrd, _ = live_eval
    rec = Recording(rrd)
    (prefix,) = rec.prefixes()
    assert prefix.startswith("/rule-based-fsm/seed_") and rec.fps == pytest.approx(10.0)
    frame = default_frame(rec, prefix)
    assert rec.value(f"{prefix}/camera/front", "Image:buffer", frame) is not None  # the middle of the pick span
    assert rec.value(f"{prefix}/world/planned_path", "LineStrips3D:strips", frame) is None  # cleared once nav hands over
    assert rec.value(f"{prefix}/world/planned_path", "LineStrips3D:strips", 0) is not None
    png = snapshot(rrd, tmp_path / "snap.png")
    with Image.open(png) as im:
        assert im.format == "PNG" and im.width > 1000 and im.height > 600
    with pytest.raises(ValueError, match="no episode under"):
        snapshot(rrd, tmp_path / "x.png", prefix="nope/seed_0")


def test_a_perturbed_live_episode_draws_where_the_forklift_is_believed_to_be(tmp_path):
    import json

    from hmer_data.eval.cli import EvalConfig, run

    rrd = tmp_path / "drift.rrd"
    cfg = EvalConfig(split="tuning", episodes=1, workers=1, out=tmp_path / "e", rerun=rrd, progress=False, perturb=["localisation-drift=1"])
    run(cfg)
    (episode,) = [json.loads(x) for x in (tmp_path / "e" / "episodes_rule-based-fsm.jsonl").read_text().splitlines()]
    prefix = f"/rule-based-fsm/seed_{episode['seed']}"
    paths, frames = _read(rrd)
    assert frames[prefix + "/world/localisation"] == set(range(episode["steps"]))
    errors = [v[0] for _, v in _rows(rrd, prefix + "/plots/localisation_error_m", "Scalars:scalars")]
    assert len(errors) == episode["steps"] and max(errors) > 0  # the drift shows, frame by frame
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        from rerun.recording import load_recording

        rec = load_recording(str(rrd))
    header = [
        str(t)
        for c in rec.chunks()
        if str(c.entity_path) == prefix + "/events" and c.is_static
        for t in c.to_record_batch().column("TextLog:text").to_pylist()
    ]
    assert any("perturbed: loc_drift_m 0.02" in t for t in header), header
