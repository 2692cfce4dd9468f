"""``hmer-collect render``: add camera images to a run's ``full`` dataset by re-simulation.

Each episode of ``full`` is replayed with ``reset(seed)`` and its recorded actions; the fork camera
(or another camera, at another size) is rendered at every step and written, with every recorded
column, into a new dataset ``RUN/<name>``. The replay toggles the camera request exactly as the
planner did (``image_rendered`` of the next frame), and each re-simulated low-dimensional
observation is checked to equal the recorded one bit for bit.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path
from typing import Any

import numpy as np

from hmer_data.collect.cards import read_provenance, write_docs
from hmer_data.collect.config import CollectError, ConfigError, RenderConfig
from hmer_data.collect.features import (
    FPS,
    IMAGE_RENDERED,
    LOW_DIM_OBS,
    RESET_TASK,
    ROBOT_TYPE,
    SEED,
    TASK_STRINGS,
    full_features,
    reset_options,
)
from hmer_data.collect.upstream import fast_embed, linear_features
from hmer_data.dataset_io import read_columns
from hmer_data.keys import ACTION, OBS_IMAGE_FRONT


def episode_ranges(meta) -> list[tuple[int, int]]:
    """``[(first row, end row)]`` of every episode, from a ``LeRobotDatasetMetadata``."""
    eps = meta.episodes
    return [(int(a), int(b)) for a, b in zip(eps["dataset_from_index"], eps["dataset_to_index"], strict=True)]


def replay(
    env, seed: int, actions: np.ndarray, rendered: np.ndarray | None = None, on_frame=None, reset_task: str | int = "full"
) -> list[dict[str, np.ndarray]]:
    """Re-simulate one trajectory; returns the observation each recorded action was computed from.

    ``on_frame(t, obs)`` is called before step t (e.g. to render a camera). ``rendered`` mirrors the
    planner's camera requests (``image_rendered`` per frame). ``reset_task``: how it began (the
    ``reset_task`` column; runs recorded before that column all began at the dock).
    """
    base = env.unwrapped
    obs, _ = env.reset(seed=int(seed), options=reset_options(reset_task))
    seen = []
    for t in range(len(actions)):
        seen.append({k: obs[k].copy() for k in obs})
        if on_frame is not None:
            on_frame(t, obs)
        if rendered is not None:
            base.request_camera(bool(rendered[t + 1]) if t + 1 < len(actions) else False)
        obs, _, terminated, truncated, _ = env.step(np.asarray(actions[t], dtype=np.float32))
        if (terminated or truncated) and t + 1 < len(actions):
            raise CollectError(f"re-simulation of seed {seed} ended at step {t + 1} of {len(actions)}")
    return seen


def render(cfg: RenderConfig) -> Path:
    """Write RUN/NAME: ``full`` plus re-rendered images at every step. Returns the new folder."""
    cfg.validate()
    from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from hmer_data.collect.recorder import make_env
    from hmer_data.envs.sensors import FrontCamera

    src_root = cfg.run / "full"
    dst = cfg.run / cfg.name
    if not (src_root / "meta" / "info.json").exists():
        raise ConfigError(f"--run {cfg.run} holds no full dataset (missing {src_root / 'meta' / 'info.json'})")
    if dst.exists():
        raise ConfigError(f"{dst} already exists; choose another --name (nothing is overwritten)")
    prov = read_provenance(src_root)
    run_cfg = prov["config"]
    prefix = f"{run_cfg['namespace']}/{Path(run_cfg['out']).resolve().name}"
    # The metadata only: LeRobotDataset would copy all of full's data into the user's datasets cache
    # (1.3 GB for 1,000 trajectories); the columns are read straight from the parquet files below.
    with linear_features():
        src = LeRobotDatasetMetadata(f"{prefix}_full", root=src_root)
    feats = {k: v for k, v in src.features.items() if k not in ("timestamp", "frame_index", "episode_index", "index", "task_index")}
    keys = [k for k, v in feats.items() if v["dtype"] not in ("image", "video")]
    cols = read_columns(src_root, keys)
    ranges = episode_ranges(src)
    episodes = list(range(len(ranges))) if cfg.episodes is None else list(cfg.episodes)
    bad = [e for e in episodes if not 0 <= e < len(ranges)]
    if bad:
        raise ConfigError(f"--episodes {bad} out of range: full has {len(ranges)} episodes")

    shape = (cfg.height, cfg.width, 3)
    out_feats = full_features(images=True, video=cfg.video, image_shape=shape)
    if RESET_TASK not in feats:  # a run recorded before that column: keep its columns
        out_feats.pop(RESET_TASK)
    tmp = cfg.run / f".render-tmp-{cfg.name}-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    env = make_env(run_cfg.get("max_episode_steps"))
    camera = FrontCamera(env.unwrapped.physics, camera=cfg.camera, shape=shape)
    bar = None
    from hmer_data.progress import quiet_library_bars

    quiet_library_bars()  # every saved episode maps over its table: a bar each, in a log
    if cfg.progress:
        from hmer_data.progress import progress

        bar = progress(total=sum(ranges[e][1] - ranges[e][0] for e in episodes), unit="frame", desc="hmer-collect render")
    ds = LeRobotDataset.create(
        repo_id=f"{prefix}_{cfg.name}", fps=FPS, features=out_feats, root=tmp / "ds", robot_type=ROBOT_TYPE, use_videos=cfg.video
    )
    with fast_embed():  # LeRobot's row-by-row embed would cost more than the re-simulation
        try:
            for e in episodes:
                a, b = ranges[e]
                rows = {k: v[a:b] for k, v in cols.items()}
                images: list[np.ndarray] = []

                def grab(t: int, obs: dict, images: list[np.ndarray] = images) -> None:
                    images.append(camera.render().copy())

                start = int(rows[RESET_TASK][0]) if RESET_TASK in rows else "full"
                seen = replay(env, int(rows[SEED][0]), rows[ACTION], rows.get(IMAGE_RENDERED), on_frame=grab, reset_task=start)
                if cfg.check:
                    _check(seen, rows, e)
                for t in range(b - a):
                    frame: dict[str, Any] = {k: _cell(rows[k][t], out_feats[k]) for k in keys if k in out_feats}
                    frame[OBS_IMAGE_FRONT] = images[t]
                    frame["task"] = TASK_STRINGS["full"]
                    ds.add_frame(frame)
                ds.save_episode()
                if bar is not None:
                    bar.update(b - a)
        except BaseException:
            ds.finalize()
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        finally:
            camera.close()
            env.close()
            if bar is not None:
                bar.close()
        ds.finalize()
    from hmer_data.provenance import provenance

    rprov = provenance(
        {
            "dataset": cfg.name,
            "tool": "hmer-collect render",
            "render_config": dict(vars(cfg)),
            "rendered_from": {"dataset": str(src_root), "episodes": episodes, "checked_bit_exact": cfg.check},
            "config": run_cfg,
            "summary": prov.get("summary", {}),
        }
    )
    write_docs(tmp / "ds", "full_images", f"{prefix}_{cfg.name}", rprov)
    os.rename(tmp / "ds", dst)
    shutil.rmtree(tmp, ignore_errors=True)
    from hmer_data.collect.manifest import add_to_manifest

    add_to_manifest(cfg.run, dst)
    return dst


def _cell(value, ft: dict[str, Any]) -> np.ndarray:
    return np.asarray(value, dtype=ft["dtype"]).reshape(tuple(ft["shape"]))


def _check(seen: list[dict[str, np.ndarray]], rows: dict[str, np.ndarray], episode: int) -> None:
    for t, obs in enumerate(seen):
        for k in LOW_DIM_OBS:
            rec = rows[k][t]
            if obs[k].dtype != rec.dtype or not np.array_equal(obs[k], rec):
                raise CollectError(
                    f"re-simulation of episode {episode} (seed {int(rows[SEED][t])}) differs from the record at step {t} in {k}"
                )
