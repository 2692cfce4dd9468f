"""Shared fixtures for the env test suite."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # headless rendering; must be set before mujoco is imported

import faulthandler
import json
import math
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import hmer_data.envs  # noqa: F401  (registers the env id)
from hmer_data.envs import ENV_ID
from hmer_data.envs import layout as L
from hmer_data.keys import ACTION_NAMES

N_TRAJ = 4  # trajectories of the shared small run (bc_run)

NOISE_OFF = {"lidar_noise_std": 0.0, "lidar_dropout": 0.0}
"""Env overrides that make the LiDAR exact."""

ALL_NOISE_OFF = {**NOISE_OFF, "pose_noise_m": 0.0, "pose_noise_rad": 0.0}
"""Env overrides that remove every source of observation noise."""


# -- hangs: caught, never a speed check ---------------------------------------------------------------
HANG_S = float(os.environ.get("HMER_TEST_HANG_S", 3600))
"""When one test (its setup, call and teardown together) counts as hung: the whole process is
stopped with every thread's traceback. Not a measure of speed: the longest test item,
hmer-collect --backend=ray, takes 81 s on a quiet machine and ran past 600 s on a busy two-core
one; an hour is some forty times the quiet time, so only a test that stopped making progress gets
there. No test carries a limit of its own."""

_hang_out: list = []  # the real stderr, kept before capture redirects it: where a hang is reported


_datasets_cache_made_here: list[str] = []


def _datasets_cache_of_the_run() -> None:
    """Point the ``datasets`` cache at a folder of the run's own, removed when the run ends.

    LeRobotDataset copies every parquet file it loads into the ``datasets`` cache (by default
    ~/.cache/huggingface/datasets) and never removes the copies: runs of the suite left gigabytes
    there, one copy for every temporary dataset. The first process makes the folder; xdist's
    workers and the CLIs the tests start inherit it through the environment.
    """
    if "HMER_TEST_DATASETS_CACHE" not in os.environ:
        os.environ["HMER_TEST_DATASETS_CACHE"] = tempfile.mkdtemp(prefix="hmer-test-datasets-cache-")
        _datasets_cache_made_here.append(os.environ["HMER_TEST_DATASETS_CACHE"])
    os.environ["HF_DATASETS_CACHE"] = os.environ["HMER_TEST_DATASETS_CACHE"]
    if "datasets" in sys.modules:  # it read the variable when it was imported
        sys.modules["datasets"].config.HF_DATASETS_CACHE = Path(os.environ["HF_DATASETS_CACHE"])


def pytest_unconfigure(config) -> None:
    for folder in _datasets_cache_made_here:
        shutil.rmtree(folder, ignore_errors=True)


def pytest_configure(config) -> None:
    _datasets_cache_of_the_run()
    try:
        fd = sys.stderr.fileno()
    except (AttributeError, ValueError):  # xdist's worker replaces sys.stderr with an object without a descriptor
        fd = sys.__stderr__.fileno()
    _hang_out.append(os.fdopen(os.dup(fd), "w"))


def _hung(nodeid: str) -> None:
    out = _hang_out[0]
    out.write(f"\n{nodeid} ran past HMER_TEST_HANG_S={HANG_S:.0f} s: hung; the tracebacks of every thread follow\n")
    out.flush()
    faulthandler.dump_traceback(out, all_threads=True)
    out.flush()
    os._exit(1)


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item, nextitem):
    watchdog = threading.Timer(HANG_S, _hung, args=(item.nodeid,))
    watchdog.daemon = True
    watchdog.start()
    try:
        yield
    finally:
        watchdog.cancel()


def wait_for(done: Callable[[], bool], proc: subprocess.Popen, what: str, poll_s: float = 0.05) -> None:
    """Poll ``done()`` until it holds while ``proc`` runs; fail if ``proc`` exits first (a hang is ``HANG_S``'s)."""
    while not done():
        if proc.poll() is not None:
            err = proc.stderr.read().decode()[-3000:] if proc.stderr else ""
            pytest.fail(f"the process exited ({proc.returncode}) before {what}\n{err}")
        time.sleep(poll_s)


@pytest.fixture
def mujoco_log_in_tmp(tmp_path, monkeypatch):
    """Run in a temporary directory: MuJoCo appends its warnings to ./MUJOCO_LOG.TXT."""
    monkeypatch.chdir(tmp_path)


@pytest.fixture
def make_env():
    """``make_env(**overrides)`` -> a ``gym.make`` env, closed at teardown."""
    envs: list[gym.Env] = []

    def _make(**overrides):
        env = gym.make(ENV_ID, **overrides)
        envs.append(env)
        return env

    yield _make
    for env in envs:
        env.close()


def total_mujoco_warnings(data) -> int:
    """Sum of MuJoCo's own warning counters (independent of ForkliftPhysics.new_warnings)."""
    return int(sum(w.number for w in data.warning))


def obs_equal(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> bool:
    """Exact equality of two observation dicts (same keys, same dtypes, same values)."""
    return a.keys() == b.keys() and all(a[k].dtype == b[k].dtype and np.array_equal(a[k], b[k]) for k in a)


def obs_max_abs_diff(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> dict[str, float]:
    """Per-key largest absolute difference (for failure messages)."""
    return {k: float(np.max(np.abs(a[k].astype(np.float64) - b[k].astype(np.float64)))) for k in a}


# -- scripted manoeuvres shared by the physics and contract tests ------------------------------------
REACH = L.CARRIAGE_X + L.BACKREST_FACE_X + L.TINE_LENGTH
"""How far the tine tips reach ahead of the base origin [m]."""


def act(v: float = 0.0, omega: float = 0.0, h_dot: float = 0.0, clamp: float = 0.0) -> np.ndarray:
    """An action vector by name (normalised units)."""
    a = np.zeros(len(ACTION_NAMES))
    for name, value in (("v", v), ("omega", omega), ("h_dot", h_dot), ("clamp", clamp)):
        a[ACTION_NAMES.index(name)] = value
    return a


def step_ok(env, a):
    """``env.step`` that fails the test if the episode ends."""
    obs, _, term, trunc, info = env.step(a)
    assert not (term or trunc), f"episode ended unexpectedly: {info['failure_reason']}"
    return obs, info


def square_up_pallet(env, gap: float = 0.3) -> None:
    """Put the pallet squarely in front of the tines, its entry face ``gap`` beyond the tine tips."""
    ph = env.unwrapped.physics
    x, y, yaw = ph.base_pose()
    d = REACH + L.PALLET_HALF[0] + gap
    ph.set_pallet_pose2d((x + d * math.cos(yaw), y + d * math.sin(yaw), yaw))
    ph.forward()


def insert_forks(env, seed: int) -> dict:
    """Pick reset, pallet squared up, drive in slowly until seated, then stop (clamp never touched)."""
    u = env.unwrapped
    env.reset(seed=seed, options={"task": "pick"})
    square_up_pallet(env)
    assert u.task.insertion()[0] < 0.0
    for _ in range(100):
        if u.task.insertion()[0] >= u.cfg.tolerances.seated_depth:
            break
        step_ok(env, act(v=0.15))
    for _ in range(10):
        _, info = step_ok(env, act())
    p = info["predicates"]
    assert p["load_seated"] and p["load_on_floor"] and not p["lifted"] and not p["clamp"], p
    return info


@pytest.fixture(scope="session")
def bc_run(tmp_path_factory) -> Path:
    """A 4-trajectory run with images in full, made once per session (shared by xdist workers)."""
    from filelock import FileLock

    from hmer_data.collect.config import CollectConfig
    from hmer_data.collect.run import collect

    base = tmp_path_factory.getbasetemp()
    shared = base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base
    out = shared / "bc_run"
    with FileLock(str(shared / "bc_run.lock")):
        if not (out / "collect.json").exists() or json.loads((out / "collect.json").read_text())["status"] != "complete":
            import shutil

            shutil.rmtree(out, ignore_errors=True)
            collect(CollectConfig(out=out, trajectories=N_TRAJ, workers=1, seed=100, shard_size=2, full_images=True, progress=False))
    return out


@pytest.fixture(scope="session")
def trained(bc_run, tmp_path_factory) -> Path:
    """BC checkpoints of nav, pick, place and flat on the small run (a few epochs, one thread)."""
    from filelock import FileLock

    from hmer_data.policies import POLICY_KINDS
    from hmer_data.train.bc import BCConfig, train

    base = tmp_path_factory.getbasetemp()
    shared = base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base
    out = shared / "bc_checkpoints"
    epochs = {"nav": 4, "pick": 10, "place": 100, "flat": 1}
    batch = {"nav": 256, "pick": 256, "place": 64, "flat": 256}
    with FileLock(str(shared / "bc_checkpoints.lock")):
        for kind in POLICY_KINDS:
            if not (out / kind / "summary.json").exists():
                train(
                    BCConfig(
                        dataset=bc_run,
                        expert=kind,
                        out=out / kind,
                        epochs=epochs[kind],
                        batch_size=batch[kind],
                        threads=1,
                        progress=False,
                        force=True,
                    )
                )
    return out
