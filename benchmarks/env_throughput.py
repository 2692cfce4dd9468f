"""Control-step throughput of ``hmer/ForkliftWarehouse-v0`` on a carrying episode.

Every row starts from ``reset(seed=s, options={"task": "place"})`` (a seated, lifted, clamped load
near the slot approach pose) and drives a fixed benign action pattern: alternate small forward and
backward moves (``v = +-speed`` for ``period`` control steps each, no turn, no lift, clamp held),
which keeps the load carried and collision-free for the measured window. Rows:

1. physics floor, no camera: ``mj_step(model, data, substeps)`` + one 360-beam ``mj_multiRay``
   (``Lidar.scan(yaw, True, None)``) per control step, on the env's own model/data at the same state;
2. one env, no camera: the ``env.step`` loop;
3. physics floor with camera: row 1 + one 84x84 ``FrontCamera.render()``;
4. one env with ``camera=True, camera_always=True``;
5. ``SharedMemoryVectorEnv`` (``hmer_data.envs.vector``) with ``num_envs`` envs, no camera: total
   steps/s over all envs (env 0 in this process, the others in spawned workers);
6. the same with the camera;
7. and 8. gymnasium's ``AsyncVectorEnv`` (spawn) with ``num_envs`` workers, without and with the
   camera, for comparison.

The rows without the camera (1, 2, 5, 7) are interleaved repeat by repeat, in an order that
rotates each repeat, and so are the rows with it (3, 4, 6, 8), so that background load on a shared
machine hits every row of a ratio alike; each row's figure is the median over ``repeats``.

Run: ``MUJOCO_GL=egl .venv/bin/python benchmarks/env_throughput.py [--out FILE.md] [--json FILE.json]``
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import cProfile
import datetime as _dt
import functools
import json
import platform
import pstats
import statistics
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Literal

import gymnasium as gym
import mujoco
import numpy as np
import tyro

import hmer_data.envs  # noqa: F401  (registers the env id)
from hmer_data.envs import ENV_ID, EnvConfig
from hmer_data.envs.vector import SharedMemoryVectorEnv, single_thread_children

PLACE = {"task": "place"}
RowName = Literal["floor", "env", "floor_cam", "env_cam", "vec", "vec_cam", "async", "async_cam"]
ROWS: tuple[RowName, ...] = ("floor", "env", "floor_cam", "env_cam", "vec", "vec_cam", "async", "async_cam")
FLOOR_OF = {"env": "floor", "env_cam": "floor_cam"}
SINGLE_OF = {"vec": "env", "vec_cam": "env_cam", "async": "env", "async_cam": "env_cam"}
VECTOR_ROWS = {"vec": (False, False), "vec_cam": (True, False), "async": (False, True), "async_cam": (True, True)}
"""row -> (camera, gymnasium's AsyncVectorEnv instead of SharedMemoryVectorEnv)"""
PAPER_STEPS_PER_HOUR = 2.5e5  # interaction steps per hour, on 32 Gazebo instances
PAPER_INSTANCES = 32
TARGET_ENV_OVER_FLOOR = 0.8
TARGET_STEPS_PER_S = 400.0
TARGET_VEC_SPEEDUP = 1.6


@dataclass
class Config:
    """Benchmark settings."""

    steps: int = 400
    """Control steps per timed repeat (per env for the vector rows)."""
    repeats: int = 3
    """Timed repeats per row; the table reports the median (5 is steadier on a busy machine, ~1.6x the run time)."""
    warmup: int = 60
    """Untimed control steps before the first repeat of each row (renderer creation, caches)."""
    seed: int = 0
    """Repeat r resets with seed ``seed + r`` (vector sub-env i with ``seed + r + i``)."""
    num_envs: int = 2
    """Workers of the vector-env rows."""
    vec_info: str = "compact"
    """EnvConfig.info of the vector-env workers: "compact" is how a vector env is meant to be run
    (the planner reads the full info inside each worker); "full" ships every field to the parent."""
    speed: float = 0.1
    """|action[0]| of the benign drive pattern (fraction of v_max)."""
    period: int = 10
    """Control steps forward, then as many backward, and so on."""
    rows: tuple[RowName, ...] = ROWS
    """Which rows to run (subset of floor, env, floor_cam, env_cam, vec, vec_cam, async, async_cam)."""
    render_threads: int | None = 0
    """LP_NUM_THREADS for llvmpipe in this process: 0 (hmer_data's default) rasterizes in the calling
    thread, a single-core figure; None leaves the environment alone."""
    profile: Literal["auto", "always", "never"] = "auto"
    """cProfile the one-env step loop: 'auto' does it when a target is missed."""
    profile_steps: int = 400
    """Control steps under the profiler."""
    profile_top: int = 18
    """Functions listed in each profile table."""
    out: Path | None = None
    """Also write the markdown report here."""
    json: Path | None = None
    """Also write the raw results (every repeat) here as JSON."""


@dataclass
class RowResult:
    name: str
    label: str
    steps_per_s: list[float] = field(default_factory=list)
    """One figure per repeat (total over all envs for the vector rows)."""
    cpu_ms_per_step: list[float] = field(default_factory=list)
    """CPU time per control step, one figure per repeat (all processes: parent + workers for the vector rows)."""
    carrying_frac: float = 1.0
    """Fraction of timed (env) steps whose info['stage'] was 'carrying'; for floors: of repeats ending carrying."""
    resets: int = 0
    """Episodes that ended (and were reset) inside the timed windows."""
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def median(self) -> float:
        return statistics.median(self.steps_per_s) if self.steps_per_s else float("nan")

    @property
    def cpu_median(self) -> float:
        vals = [v for v in self.cpu_ms_per_step if v == v]
        return statistics.median(vals) if vals else float("nan")


# -- action pattern ---------------------------------------------------------------------------------
def action_pattern(n: int, speed: float, period: int) -> np.ndarray:
    """(n, 4) actions: v alternates +speed / -speed every ``period`` steps; omega = h_dot = 0; clamp held."""
    a = np.zeros((n, 4), dtype=np.float32)
    a[:, 0] = np.where((np.arange(n) // period) % 2 == 0, speed, -speed)
    a[:, 3] = 1.0
    return a


def ctrl_of(env_u, actions: np.ndarray) -> np.ndarray:
    """The ``data.ctrl`` vectors that ``env.step`` would write for ``actions``."""
    ph, cfg = env_u.physics, env_u.cfg
    saved = ph.data.ctrl.copy()
    out = np.empty((len(actions), ph.model.nu))
    for i, a in enumerate(actions):
        ph.set_controls(a[0] * cfg.v_max, a[1] * cfg.omega_max, a[2] * cfg.h_dot_max)
        out[i] = ph.data.ctrl
    ph.data.ctrl[:] = saved
    return out


# -- single-process loops ---------------------------------------------------------------------------
def is_carrying_ok(env_u) -> bool:
    p = env_u.task.predicates()
    return env_u.task.stage_of(p).value == "carrying" and not p.collision


def floor_loop(env, seed: int, ctrls: np.ndarray, camera: bool) -> tuple[float, float, bool, float, float]:
    """Time mj_step + multiRay (+ render) from the state ``reset(seed, place)`` leaves.

    Returns (steps/s, CPU ms/step, carrying at the end, mean ms in mj_step, mean ms in the lidar scan).
    """
    env.reset(seed=seed, options=PLACE)
    u = env.unwrapped
    ph, lidar, cam = u.physics, u.lidar, u.camera
    m, d, nsub = ph.model, ph.data, u.cfg.substeps
    clock = time.perf_counter
    t_step = t_ray = 0.0
    c0 = time.process_time()
    t0 = clock()
    for c in ctrls:
        d.ctrl[:] = c
        a = clock()
        mujoco.mj_step(m, d, nsub)
        b = clock()
        lidar.scan(ph.base_pose()[2], True, None)
        t_ray += clock() - b
        t_step += b - a
        if camera:
            cam.render()
    elapsed, cpu = clock() - t0, time.process_time() - c0
    n = len(ctrls)
    ok = is_carrying_ok(u) and ph.new_warnings() == 0 and ph.is_finite()
    return n / elapsed, 1e3 * cpu / n, ok, 1e3 * t_step / n, 1e3 * t_ray / n


def _step_timer_s(d) -> float:
    """MuJoCo's own accumulated mj_step time (mjTIMER_STEP) [s]."""
    return float(d.timer[int(mujoco.mjtTimer.mjTIMER_STEP)].duration)


def env_loop(env, seed: int, actions: np.ndarray) -> tuple[float, float, int, int, float]:
    """Time ``env.step``; resets (inside the window) if an episode ends.

    Returns (steps/s, CPU ms/step, carrying steps, resets, ms/step spent inside mj_step by MuJoCo's timer).
    """
    env.reset(seed=seed, options=PLACE)
    d = env.unwrapped.physics.data
    carrying = resets = 0
    s0 = _step_timer_s(d)
    c0 = time.process_time()
    t0 = time.perf_counter()
    for a in actions:
        _, _, term, trunc, info = env.step(a)
        carrying += info["stage"] == "carrying"
        if term or trunc:
            resets += 1
            env.reset(seed=seed + 10_000 + resets, options=PLACE)
    elapsed, cpu = time.perf_counter() - t0, time.process_time() - c0
    n = len(actions)
    in_step = (_step_timer_s(env.unwrapped.physics.data) - s0) if resets == 0 else float("nan")  # a reset resets the timers
    return n / elapsed, 1e3 * cpu / n, carrying, resets, 1e3 * in_step / n


class PairRows:
    """Rows floor/env (or floor_cam/env_cam) on one env instance, one timed repeat per :meth:`once`."""

    def __init__(self, cfg: Config, camera: bool, actions: np.ndarray, warm: np.ndarray, want: tuple[bool, bool]):
        kw = {"camera": True, "camera_always": True} if camera else {}
        self.cfg, self.camera, self.actions = cfg, camera, actions
        self.env = env = gym.make(ENV_ID, **kw)
        u = env.unwrapped
        suffix = ", 84x84 camera every step" if camera else ", no camera"
        self.floor = RowResult(
            "floor_cam" if camera else "floor",
            f"physics floor (mj_step x{u.cfg.substeps} + 360-ray multiRay{' + render' if camera else ''})",
        )
        self.one = RowResult("env_cam" if camera else "env", f"one env{suffix}")
        self.ctrls = ctrl_of(u, actions)
        if want[0]:
            floor_loop(env, cfg.seed, ctrl_of(u, warm), camera)
        if want[1]:
            env_loop(env, cfg.seed, warm)
        self.floor_ok, self.t_step, self.t_ray, self.t_in, self.carry, self.n_env = 0, [], [], [], 0, 0

    def once(self, which: str, r: int) -> None:
        """One timed repeat of row ``which`` (floor or env)."""
        seed = self.cfg.seed + r
        if which == self.floor.name:
            sps, cpu, ok, ts, tr = floor_loop(self.env, seed, self.ctrls, self.camera)
            self.floor.steps_per_s.append(sps)
            self.floor.cpu_ms_per_step.append(cpu)
            self.floor_ok += ok
            self.t_step.append(ts)
            self.t_ray.append(tr)
        else:
            sps, cpu, c, resets, ms_in = env_loop(self.env, seed, self.actions)
            self.t_in.append(ms_in)
            self.one.steps_per_s.append(sps)
            self.one.cpu_ms_per_step.append(cpu)
            self.carry += c
            self.n_env += len(self.actions)
            self.one.resets += resets

    def results(self) -> dict[str, RowResult]:
        out = {}
        if self.floor.steps_per_s:
            self.floor.carrying_frac = self.floor_ok / len(self.floor.steps_per_s)
            self.floor.extra = {"ms_mj_step": statistics.median(self.t_step), "ms_lidar_scan": statistics.median(self.t_ray)}
            out[self.floor.name] = self.floor
        if self.one.steps_per_s:
            self.one.carrying_frac = self.carry / max(self.n_env, 1)
            vals = [v for v in self.t_in if v == v]
            self.one.extra = {"ms_mj_step": statistics.median(vals) if vals else float("nan")}
            out[self.one.name] = self.one
        return out

    def close(self) -> None:
        self.env.close()


# -- vector env -------------------------------------------------------------------------------------
class PlaceResets(gym.Wrapper):
    """Resets to the place sub-task when no options are given (gymnasium's autoreset passes none)."""

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        return self.env.reset(seed=seed, options=dict(PLACE) if options is None else options)


def make_place_env(camera: bool, info: str = "full") -> gym.Env:
    """Worker-side factory (module level so that it pickles for ``spawn``)."""
    kw = {"camera": True, "camera_always": True} if camera else {}
    return PlaceResets(gym.make(ENV_ID, info=info, **kw))


def _proc_cpu_s(pid: int) -> float:
    """utime + stime of a process from /proc (Linux; NaN elsewhere), 1/CLK_TCK resolution."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return float("nan")


def _workers_cpu_s(envs) -> float:
    pids = envs.worker_pids if isinstance(envs, SharedMemoryVectorEnv) else [p.pid for p in envs.processes]
    return sum(_proc_cpu_s(pid) for pid in pids)


class VectorRow:
    """One vector-env row (SharedMemoryVectorEnv or AsyncVectorEnv), one timed repeat per :meth:`once`."""

    def __init__(self, cfg: Config, name: str, actions: np.ndarray, warm: np.ndarray):
        n, (camera, use_async) = cfg.num_envs, VECTOR_ROWS[name]
        kind = "AsyncVectorEnv (spawn" if use_async else "SharedMemoryVectorEnv (env 0 here"
        label = f"{n}-env {kind}, {cfg.vec_info} info){', camera every step' if camera else ', no camera'}"
        self.cfg, self.n, self.row = cfg, n, RowResult(name, label)
        t_start = time.perf_counter()
        fns = [functools.partial(make_place_env, camera, cfg.vec_info)] * n
        if use_async:
            with single_thread_children():
                self.envs = gym.vector.AsyncVectorEnv(fns, context="spawn")
        else:
            self.envs = SharedMemoryVectorEnv(fns)
        try:
            self.envs.reset(seed=cfg.seed, options=PLACE)
            self.row.extra["startup_s"] = time.perf_counter() - t_start
            self.row.extra["autoreset_mode"] = str(self.envs.metadata.get("autoreset_mode"))
            for a in warm:
                self.envs.step(np.tile(a, (n, 1)))
        except BaseException:
            self.envs.close()
            raise
        self.batch = np.repeat(actions[:, None, :], n, axis=1)
        self.carry = self.total = self.autoreset_steps = 0

    def once(self, name: str, r: int) -> None:
        """One timed repeat (``name`` is this row's, for the same call as :meth:`PairRows.once`)."""
        envs, n, row = self.envs, self.n, self.row
        envs.reset(seed=self.cfg.seed + r, options=PLACE)
        prev_done = np.zeros(n, dtype=bool)
        w0, c0 = _workers_cpu_s(envs), time.process_time()
        t0 = time.perf_counter()
        for a in self.batch:
            _, _, term, trunc, info = envs.step(a)
            self.autoreset_steps += int(prev_done.sum())  # NEXT_STEP: this step only reset those envs
            self.carry += int(np.sum(info["stage"] == "carrying"))
            prev_done = term | trunc
            row.resets += int(prev_done.sum())
        row.steps_per_s.append(len(self.batch) * n / (time.perf_counter() - t0))
        parent_cpu, workers_cpu = time.process_time() - c0, _workers_cpu_s(envs) - w0
        row.cpu_ms_per_step.append(1e3 * (parent_cpu + workers_cpu) / (len(self.batch) * n))
        row.extra.setdefault("parent_cpu_ms_per_step", []).append(1e3 * parent_cpu / (len(self.batch) * n))
        self.total += len(self.batch) * n

    def results(self) -> dict[str, RowResult]:
        self.row.carrying_frac = self.carry / max(self.total, 1)
        self.row.extra["autoreset_steps_counted"] = self.autoreset_steps
        return {self.row.name: self.row}

    def close(self) -> None:
        self.envs.close()


def run_group(cfg: Config, camera: bool, actions: np.ndarray, warm: np.ndarray, t0: float) -> dict[str, RowResult]:
    """Every requested row without (or with) the camera, interleaved repeat by repeat in rotating order."""
    floor, one = ("floor_cam", "env_cam") if camera else ("floor", "env")
    names = [k for k in ROWS if k in cfg.rows and (k in (floor, one) or (k in VECTOR_ROWS and VECTOR_ROWS[k][0] == camera))]
    if not names:
        return {}
    runners: dict[str, Any] = {}  # row -> its runner (floor and env share one)
    owned: list[Any] = []  # each runner once, to collect and close
    try:
        if floor in names or one in names:
            owned.append(PairRows(cfg, camera, actions, warm, (floor in names, one in names)))
            runners.update({k: owned[-1] for k in (floor, one) if k in names})
        for k in names:
            if k in VECTOR_ROWS:
                owned.append(VectorRow(cfg, k, actions, warm))
                runners[k] = owned[-1]
        for r in range(cfg.repeats):
            for k in names[r % len(names) :] + names[: r % len(names)]:  # no row always runs first
                runners[k].once(k, r)
        out: dict[str, RowResult] = {}
        for runner in owned:
            out.update(runner.results())
    finally:
        for runner in owned:
            runner.close()
    print(f"[{time.perf_counter() - t0:5.1f} s] {', '.join(names)} done", file=sys.stderr)
    return out


# -- profiling --------------------------------------------------------------------------------------
def _fname(key: tuple[str, int, str]) -> str:
    file, line, func = key
    if file == "~":
        return func
    parts = Path(file).parts
    short = "/".join(parts[parts.index("hmer_data") :]) if "hmer_data" in parts else Path(file).name
    return f"{short}:{line}({func})"


TIMERS = (
    "POS_KINEMATICS",
    "POS_INERTIA",
    "COL_BROAD",
    "COL_NARROW",
    "POS_MAKE",
    "POS_PROJECT",
    "VELOCITY",
    "ACTUATION",
    "CONSTRAINT",
    "ADVANCE",
)


def _timer_snapshot(d) -> dict[str, float]:
    return {k: float(d.timer[int(getattr(mujoco.mjtTimer, f"mjTIMER_{k}"))].duration) for k in (*TIMERS, "STEP")}


def profile_env(cfg: Config, actions: np.ndarray) -> dict[str, Any]:
    """cProfile of the one-env, no-camera step loop; times are per control step (profiler overhead included).

    Also reads MuJoCo's own stage timers over the same loop (C side, unaffected by the profiler).
    """
    env = gym.make(ENV_ID)
    env_loop(env, cfg.seed, actions[: cfg.warmup])
    env.reset(seed=cfg.seed, options=PLACE)
    d = env.unwrapped.physics.data
    before = _timer_snapshot(d)
    prof = cProfile.Profile()
    prof.enable()
    for a in actions:
        _, _, term, trunc, _ = env.step(a)
        if term or trunc:
            env.reset(seed=cfg.seed + 1, options=PLACE)
    prof.disable()
    after = _timer_snapshot(d)
    comps = component_costs(env)
    ncon, nefc = int(d.ncon), int(d.nefc)
    env.close()
    n = len(actions)
    st = pstats.Stats(prof)
    stats = st.stats  # type: ignore[attr-defined]
    total = sum(v[2] for v in stats.values())
    builtin = {"mj_step": 0.0, "mj_multiRay": 0.0}
    for key, (_, _, tt, _, _) in stats.items():
        for b in builtin:
            if key[0] == "~" and b in key[2]:
                builtin[b] += tt
    tot_rows = sorted(((v[2], v[1], k) for k, v in stats.items()), reverse=True)[: cfg.profile_top]
    cum_rows = sorted(((v[3], v[1], k) for k, v in stats.items() if "hmer_data" in k[0]), reverse=True)[: cfg.profile_top]
    return {
        "steps": n,
        "us_per_step_total": 1e6 * total / n,
        "us_per_step_mj_step": 1e6 * builtin["mj_step"] / n,
        "us_per_step_multiray": 1e6 * builtin["mj_multiRay"] / n,
        "us_per_step_other": 1e6 * (total - builtin["mj_step"] - builtin["mj_multiRay"]) / n,
        "by_tottime": [{"function": _fname(k), "calls_per_step": c / n, "us_per_step": 1e6 * t / n} for t, c, k in tot_rows],
        "hmer_by_cumtime": [{"function": _fname(k), "calls_per_step": c / n, "us_per_step": 1e6 * t / n} for t, c, k in cum_rows],
        "mujoco_timers_us_per_control_step": {k: 1e6 * (after[k] - before[k]) / n for k in after},
        "ncon": ncon,
        "nefc": nefc,
        "components_us": comps,
    }


def component_costs(env, number: int = 200, repeat: int = 5) -> dict[str, float]:
    """Best-of-``repeat`` cost [us/call] of each piece of ``env.step`` outside mj_step, timed alone (no profiler)."""
    from hmer_data.keys import FailureReason

    u = env.unwrapped
    ph, task, lidar = u.physics, u.task, u.lidar
    a = np.array([0.1, 0.0, 0.0, 1.0], dtype=np.float32)
    p = task.predicates()
    stage = task.stage_of(p)
    terms = task.reward_terms(p, stage, a, False)
    yaw = ph.base_pose()[2]
    calls = {
        "action clip/asarray": lambda: np.clip(np.asarray(a, dtype=np.float64).reshape(4), -1.0, 1.0),
        "physics.set_controls": lambda: ph.set_controls(0.2, 0.0, 0.0),
        "obstacles.advance": lambda: u.obstacles.advance(0.0, task.footprint_gap),
        "physics.new_warnings": ph.new_warnings,
        "physics.is_finite": ph.is_finite,
        "task.predicates": task.predicates,
        "task.stage_of": lambda: task.stage_of(p),
        "task.failure_reason": lambda: task.failure_reason(p, False),
        "task.reward_terms": lambda: task.reward_terms(p, stage, a, False),
        "env._observation (incl. lidar)": lambda: u._observation(p, stage),
        "  lidar.scan with noise (incl. multiRay)": lambda: lidar.scan(yaw, True, u.np_random),
        "  lidar.scan, no noise (= floor's ray cost)": lambda: lidar.scan(yaw, True, None),
        "env._info": lambda: u._info(p, stage, terms, False, FailureReason.NONE, None),
    }
    out = {}
    for name, fn in calls.items():
        best = float("inf")
        for _ in range(repeat):
            t0 = time.perf_counter()
            for _ in range(number):
                fn()
            best = min(best, (time.perf_counter() - t0) / number)
        out[name] = 1e6 * best
    return out


# -- report -----------------------------------------------------------------------------------------
def _loadavg() -> tuple[float, float, float] | None:
    try:
        return os.getloadavg()
    except OSError:
        return None


def _load(load: tuple[float, float, float] | None) -> str:
    return "/".join(f"{x:.2f}" for x in load) if load else "-"


def machine_info() -> dict[str, Any]:
    cpu = platform.processor() or ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    load = _loadavg()
    return {
        "date": _dt.datetime.now().astimezone().isoformat(timespec="seconds"),
        "platform": platform.platform(),
        "python": sys.version.split()[0],
        "cpu_count": os.cpu_count(),
        "cpu_affinity": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
        "cpu_model": cpu,
        "loadavg_at_start": load,
        "mujoco": mujoco.__version__,
        "gymnasium": gym.__version__,
        "numpy": np.__version__,
        "MUJOCO_GL": os.environ.get("MUJOCO_GL"),
        "LP_NUM_THREADS": os.environ.get("LP_NUM_THREADS"),
    }


def _fmt(x: float | None, spec: str) -> str:
    return "-" if x is None or x != x else format(x, spec)


def profile_lines(prof: dict[str, Any], med: dict[str, float]) -> list[str]:
    lines = [
        "",
        f"## Profile: one env, no camera, {prof['steps']} steps under cProfile (per control step; profiler overhead inflates Python parts)",
        "",
        f"total {prof['us_per_step_total']:.0f} us/step = mj_step {prof['us_per_step_mj_step']:.0f} "
        f"+ mj_multiRay {prof['us_per_step_multiray']:.0f} + everything else {prof['us_per_step_other']:.0f} "
        f"({prof['us_per_step_other'] / prof['us_per_step_total']:.0%} of the total).",
    ]
    if "env" in med and "floor" in med:
        lines.append(
            f"Without the profiler (timed rows above): env {1e6 / med['env']:.0f} us/step - floor {1e6 / med['floor']:.0f} us/step "
            f"= {1e6 / med['env'] - 1e6 / med['floor']:.0f} us/step outside mj_step + multiRay."
        )
    comps = prof["components_us"]
    top = {k: v for k, v in comps.items() if not k.startswith(" ")}
    outside = sum(top.values()) - comps["  lidar.scan, no noise (= floor's ray cost)"]
    lines += [
        "",
        "Pieces of env.step outside mj_step, each timed alone at a carrying state (best of 5 x 200 calls, no profiler):",
        "",
        "| piece | us/call (1 call/step) |",
        "|---|---:|",
    ]
    lines += [f"| {k.strip()}{' (inside env._observation)' if k.startswith(' ') else ''} | {v:.1f} |" for k, v in comps.items()]
    lines.append(f"| **sum of top-level pieces minus the floor's own scan** | **{outside:.0f}** |")
    t = prof["mujoco_timers_us_per_control_step"]
    parts = ", ".join(f"{k.lower()} {t[k]:.0f}" for k in TIMERS)
    lines += [
        "",
        f"Inside mj_step (MuJoCo stage timers, us per control step of 100 substeps; ncon={prof['ncon']}, nefc={prof['nefc']}): "
        f"step {t['STEP']:.0f} = {parts}.",
    ]
    for key, title, col in (
        ("by_tottime", "Top functions by own time", "own us/step"),
        ("hmer_by_cumtime", "hmer_data functions by cumulative time", "cum us/step"),
    ):
        lines += ["", f"{title}:", "", f"| function | calls/step | {col} |", "|---|---:|---:|"]
        lines += [f"| `{e['function']}` | {e['calls_per_step']:.1f} | {e['us_per_step']:.1f} |" for e in prof[key]]
    return lines


def detail_lines(cfg: Config, info: dict[str, Any], rows: dict[str, RowResult]) -> list[str]:
    lines: list[str] = []
    if "floor" in rows:
        ex = rows["floor"].extra
        lines.append(
            f"Floor split (median over repeats): mj_step {ex['ms_mj_step']:.2f} ms, "
            f"lidar scan {ex['ms_lidar_scan']:.2f} ms per control step."
        )
    if "env" in rows:
        ms_in, ms_env = rows["env"].extra["ms_mj_step"], 1e3 / rows["env"].median
        lines.append(
            f"Inside one env (row 2), MuJoCo's own mjTIMER_STEP: mj_step {ms_in:.2f} ms/step, so {ms_env - ms_in:.2f} ms/step "
            "of env.step is spent outside mj_step (lidar included)."
        )
        wall_over_cpu = (1e3 / rows["env"].median) / rows["env"].cpu_median
        lines.append(
            f"Contention check, row 2: wall / CPU time = {wall_over_cpu:.2f} (1.00: the process had its core to itself; "
            "above 1: other processes took it; CPU time still rises when a busy sibling shares caches)."
        )
    for v in VECTOR_ROWS:
        if v in rows:
            ex = rows[v].extra
            lines.append(
                f"{v}: worker startup {ex['startup_s']:.1f} s (spawn, untimed); "
                f"autoreset steps inside timed windows: {ex['autoreset_steps_counted']}; "
                f"parent CPU {statistics.median(ex['parent_cpu_ms_per_step']):.2f} ms per env step."
            )
            one = SINGLE_OF[v]
            if one in rows:
                k = min(cfg.num_envs, info["cpu_affinity"] or info["cpu_count"] or 1)
                ceil = k * rows[one].cpu_median / rows[v].cpu_median
                lines.append(
                    f"{v}: CPU-bound ceiling on {k} otherwise idle cores = {k} x {rows[one].cpu_median:.2f} / {rows[v].cpu_median:.2f} "
                    f"CPU ms/step = {ceil:.2f}x one env (a projection, not a measurement)."
                )
    return lines


def build_report(
    cfg: Config, info: dict[str, Any], rows: dict[str, RowResult], prof: dict[str, Any] | None, elapsed: float
) -> tuple[str, dict]:
    med = {k: r.median for k, r in rows.items()}

    def ratio(a: str, b: str) -> float | None:
        return med[a] / med[b] if a in med and b in med else None

    lines = [
        "# hmer/ForkliftWarehouse-v0 control-step throughput (carrying episode, task=place)",
        "",
        f"- date: {info['date']}; elapsed {elapsed:.0f} s",
        f"- machine: {info['platform']}, {info['cpu_count']} CPUs ({info['cpu_affinity']} usable), {info['cpu_model']}, "
        f"load avg at start {_load(info['loadavg_at_start'])}, at end {_load(_loadavg())} (other work shares these cores)",
        f"- mujoco {info['mujoco']}, gymnasium {info['gymnasium']}, numpy {info['numpy']}, python {info['python']}, "
        f"MUJOCO_GL={info['MUJOCO_GL']}, LP_NUM_THREADS={info['LP_NUM_THREADS']}",
        f"- {cfg.repeats} repeats x {cfg.steps} control steps per row (per env for vector rows), {cfg.warmup} warm-up steps; "
        f"median shown, min-max in brackets. 1 control step = {EnvConfig().substeps} physics substeps at 1 kHz.",
        f"- action: v = +-{cfg.speed} (x v_max) alternating every {cfg.period} steps, omega = h_dot = 0, clamp held.",
        "",
        "| # | row | steps/s (median) | [min - max] | ms/step | CPU ms/step "
        "| vs floor | vs floor, CPU | vector speedup | carrying | resets |",
        "|---|-----|-----------------:|-------------|--------:|------------:|---------:|--------------:|---------------:|---------:|-------:|",
    ]
    for i, name in enumerate(ROWS, 1):
        if name not in rows:
            continue
        r = rows[name]
        vs = ratio(name, FLOOR_OF[name]) if name in FLOOR_OF else None
        vs_cpu = rows[FLOOR_OF[name]].cpu_median / r.cpu_median if FLOOR_OF.get(name) in rows else None
        sp = ratio(name, SINGLE_OF[name]) if name in SINGLE_OF else None
        lines.append(
            f"| {i} | {r.label} | {_fmt(r.median, '.0f')} | [{_fmt(min(r.steps_per_s), '.0f')} - {_fmt(max(r.steps_per_s), '.0f')}] "
            f"| {_fmt(1e3 / r.median, '.2f')} | {_fmt(r.cpu_median, '.2f')} | {_fmt(vs, '.2f')} | {_fmt(vs_cpu, '.2f')} "
            f"| {_fmt(sp, '.2f')}{'x' if sp is not None else ''} | {r.carrying_frac:.0%} | {r.resets} |"
        )
    lines += [
        "",
        "Notes: 'vs floor' = rows 2/1 and 4/3 on wall-clock steps/s; 'vs floor, CPU' = the same on CPU time per step "
        "(robust to other processes taking the core); 'CPU ms/step' sums this process and, for vector rows, the workers "
        "(/proc, 10 ms ticks) per env step. 'vector speedup' = rows 5/2, 6/4, 7/2, 8/4 (total steps/s over all envs). "
        "For floor rows 'carrying' is the share of repeats still carrying, collision- and warning-free at the end of the window; "
        "for env rows it is the share of timed steps with info['stage'] == 'carrying'. Vector envs autoreset in "
        "NEXT_STEP mode through a wrapper whose reset defaults to task=place; reset steps, if any, are counted as steps.",
    ]
    lines += detail_lines(cfg, info, rows)

    paper = PAPER_STEPS_PER_HOUR / 3600.0
    lines += ["", "## Against the paper", ""]
    lines.append(
        f"Paper: {PAPER_STEPS_PER_HOUR:.1e} interaction steps/hour on {PAPER_INSTANCES} Gazebo instances = {paper:.1f} steps/s total "
        f"({paper / PAPER_INSTANCES:.2f} steps/s per instance)."
    )
    for name, what in (
        ("env", "one env, no camera, one core"),
        ("env_cam", "one env, camera every step, one core"),
        ("vec", f"{cfg.num_envs}-env SharedMemoryVectorEnv, no camera"),
    ):
        if name in med:
            lines.append(
                f"- {what}: {med[name]:.0f} steps/s = {med[name] / paper:.1f}x the paper's 32-instance total, "
                f"{med[name] / (paper / PAPER_INSTANCES):.0f}x one Gazebo instance."
            )

    targets = []
    if (x := ratio("env", "floor")) is not None:
        targets.append((f"env step >= {TARGET_ENV_OVER_FLOOR} x physics floor (no camera)", f"{x:.2f}", x >= TARGET_ENV_OVER_FLOOR))
    if "env" in med:
        targets.append(
            (
                f">= {TARGET_STEPS_PER_S:.0f} control steps/s, one env, one core, carrying",
                f"{med['env']:.0f}",
                med["env"] >= TARGET_STEPS_PER_S,
            )
        )
    if (x := ratio("vec", "env")) is not None:
        targets.append((f"{cfg.num_envs}-env vector env >= {TARGET_VEC_SPEEDUP}x one env", f"{x:.2f}x", x >= TARGET_VEC_SPEEDUP))
    lines += ["", "## Acceptance targets", "", "| target | measured | status |", "|---|---:|---|"]
    lines += [f"| {t} | {m} | {'PASS' if ok else 'MISS'} |" for t, m, ok in targets]

    if prof is not None:
        lines += profile_lines(prof, med)

    data = {
        "config": {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(cfg).items()},
        "machine": info,
        "elapsed_s": elapsed,
        "rows": {k: {**asdict(r), "median_steps_per_s": r.median} for k, r in rows.items()},
        "paper_steps_per_s_total": paper,
        "targets": [{"target": t, "measured": m, "pass": ok} for t, m, ok in targets],
        "profile": prof,
    }
    return "\n".join(lines) + "\n", data


def main(cfg: Config) -> None:
    unknown = set(cfg.rows) - set(ROWS)
    if unknown:
        raise SystemExit(f"unknown rows {sorted(unknown)}; choose from {ROWS}")
    if cfg.render_threads is not None:
        os.environ["LP_NUM_THREADS"] = str(cfg.render_threads)  # before the first EGL context
    info = machine_info()
    t0 = time.perf_counter()
    actions = action_pattern(cfg.steps, cfg.speed, cfg.period)
    warm = action_pattern(cfg.warmup, cfg.speed, cfg.period)
    rows: dict[str, RowResult] = {}
    for camera in (False, True):
        rows.update(run_group(cfg, camera, actions, warm, t0))
    rows = {k: rows[k] for k in ROWS if k in rows}

    missed = (
        ("env" in rows and rows["env"].median < TARGET_STEPS_PER_S)
        or ("env" in rows and "floor" in rows and rows["env"].median < TARGET_ENV_OVER_FLOOR * rows["floor"].median)
        or ("vec" in rows and "env" in rows and rows["vec"].median < TARGET_VEC_SPEEDUP * rows["env"].median)
    )
    prof = None
    if cfg.profile == "always" or (cfg.profile == "auto" and missed):
        prof = profile_env(cfg, action_pattern(cfg.profile_steps, cfg.speed, cfg.period))
        print(f"[{time.perf_counter() - t0:5.1f} s] profile done", file=sys.stderr)

    report, data = build_report(cfg, info, rows, prof, time.perf_counter() - t0)
    if cfg.out is not None:
        cfg.out.parent.mkdir(parents=True, exist_ok=True)
        cfg.out.write_text(report)
    if cfg.json is not None:
        cfg.json.parent.mkdir(parents=True, exist_ok=True)
        cfg.json.write_text(json.dumps(data, indent=2, default=str))
    print(report)


if __name__ == "__main__":
    main(tyro.cli(Config))
