"""How much of the host's parallel capacity the lock-step vector env gets, round by round.

``env_throughput.py`` measures one env and the vector env in separate windows, so on a shared host
their ratio also measures whatever the host did in between. This probe interleaves, round by round
(rotating the order), three ways to step the same carrying episode as ``env_throughput.py``:

- **one**: one env in this process (the speedup's denominator);
- **free**: ``num_envs`` independent processes, one env each, released together by a barrier and
  never waiting for each other: total steps / the slowest one's wall time. This is what the host
  gives ``num_envs`` CPU-bound processes at that moment, the ceiling of any vector env;
- **vec**: ``SharedMemoryVectorEnv`` of ``num_envs`` envs, lock-step (every vector step waits for
  the slowest env).

Per round it prints the three rates and the ratios free/one, vec/one and vec/free, and the share of
CPU time the hypervisor stole (``/proc/stat``; 0 where unavailable); then their medians and ranges.
vec/free separates the vector env's own cost (hand-offs, waiting for the slower env each step)
from the host's: a host that gives two processes only 1.5x cannot give a vector env 1.6x.

Run: ``MUJOCO_GL=egl .venv/bin/python benchmarks/vector_scaling.py [--rounds 10] [--out FILE.md] [--json FILE.json]``
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import datetime as _dt
import functools
import json
import multiprocessing as mp
import statistics
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import tyro

sys.path.insert(0, str(Path(__file__).resolve().parent))
from env_throughput import PLACE, TARGET_VEC_SPEEDUP, action_pattern, env_loop, make_place_env  # noqa: E402

from hmer_data.envs.vector import SharedMemoryVectorEnv, single_thread_children  # noqa: E402

WAYS = ("one", "free", "vec")


@dataclass
class Config:
    """Scaling probe settings (the drive pattern is ``env_throughput.py``'s)."""

    rounds: int = 10
    """Interleaved rounds; each times one, free and vec once (about 2.5 s a round with the defaults)."""
    steps: int = 400
    """Control steps per timing (per env)."""
    warmup: int = 60
    """Untimed steps before the first round, in every process."""
    num_envs: int = 2
    """Envs of the free-running and vector ways."""
    seed: int = 0
    """Round r resets env i with seed ``seed + r + i``."""
    speed: float = 0.1
    """|action[0]| of the drive pattern."""
    period: int = 10
    """Control steps forward, then as many backward."""
    out: Path | None = None
    """Also write the markdown report here."""
    json: Path | None = None
    """Also write every round here as JSON."""


def _run(env, seed: int, actions: np.ndarray) -> tuple[float, float]:
    """``env_throughput.env_loop`` (the same timed loop as its one-env row): (wall s, CPU s)."""
    steps_per_s, cpu_ms, *_ = env_loop(env, seed, actions)
    return len(actions) / steps_per_s, cpu_ms * len(actions) / 1e3


def _free_worker(index: int, conn, barrier, warm: np.ndarray, actions: np.ndarray) -> None:
    """One free-running process: on each (seed,) request, wait for the others, step, report (wall, CPU)."""
    env = make_place_env(False, "compact")
    _run(env, index, warm)
    conn.send("ready")
    while (msg := conn.recv()) is not None:
        barrier.wait()
        conn.send(_run(env, msg + index, actions))
    env.close()


class FreeRunning:
    """``n`` persistent processes that step their own env at the same time and never wait for each other."""

    def __init__(self, n: int, warm: np.ndarray, actions: np.ndarray):
        ctx = mp.get_context("spawn")
        self.barrier = ctx.Barrier(n)
        self.conns, self.procs = [], []
        with single_thread_children():
            for i in range(n):
                ours, theirs = ctx.Pipe()
                p = ctx.Process(target=_free_worker, args=(i, theirs, self.barrier, warm, actions), daemon=True)
                p.start()
                self.conns.append(ours)
                self.procs.append(p)
        for c in self.conns:
            if c.recv() != "ready":
                raise RuntimeError("a free-running worker failed to start")

    def run(self, seed: int, steps: int) -> tuple[float, float]:
        """(total steps/s over the slowest process's wall time, CPU ms per env step)."""
        for c in self.conns:
            c.send(seed)
        res = [c.recv() for c in self.conns]
        return len(res) * steps / max(w for w, _ in res), 1e3 * sum(c for _, c in res) / (len(res) * steps)

    def close(self) -> None:
        for c in self.conns:
            c.send(None)
        for p in self.procs:
            p.join(timeout=5)


def _steal_ticks() -> tuple[int, int]:
    """(steal, total) jiffies over all CPUs since boot; (0, 0) where /proc/stat is missing."""
    try:
        vals = [int(x) for x in Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:]]
    except (OSError, ValueError):
        return 0, 0
    return (vals[7] if len(vals) > 7 else 0), sum(vals[:8])


def measure(cfg: Config) -> list[dict]:
    actions = action_pattern(cfg.steps, cfg.speed, cfg.period)
    warm = action_pattern(cfg.warmup, cfg.speed, cfg.period)
    n = cfg.num_envs
    one = make_place_env(False, "compact")
    _run(one, cfg.seed, warm)
    free = FreeRunning(n, warm, actions)
    vec = SharedMemoryVectorEnv([functools.partial(make_place_env, False, "compact")] * n)
    batch = np.repeat(actions[:, None, :], n, axis=1)
    vec.reset(seed=cfg.seed, options=PLACE)
    for a in np.repeat(warm[:, None, :], n, axis=1):
        vec.step(a)
    rounds = []
    try:
        for r in range(cfg.rounds):
            seed = cfg.seed + r
            st0, tot0 = _steal_ticks()
            res: dict[str, float] = {}
            for k in range(len(WAYS)):
                way = WAYS[(r + k) % len(WAYS)]  # rotate the order: no way always runs first
                if way == "one":
                    wall, cpu = _run(one, seed, actions)
                    res["one"], res["one_wall_over_cpu"] = cfg.steps / wall, wall / cpu
                elif way == "free":
                    res["free"], res["free_cpu_ms"] = free.run(seed, cfg.steps)
                else:
                    vec.reset(seed=seed, options=PLACE)
                    t0 = time.perf_counter()
                    for a in batch:
                        vec.step(a)
                    res["vec"] = n * cfg.steps / (time.perf_counter() - t0)
            st1, tot1 = _steal_ticks()
            res["steal"] = (st1 - st0) / (tot1 - tot0) if tot1 > tot0 else 0.0
            res["order"] = [WAYS[(r + k) % len(WAYS)] for k in range(len(WAYS))]
            rounds.append(res)
            print(
                f"round {r}: one {res['one']:.0f}, free {res['free']:.0f} ({res['free'] / res['one']:.2f}x), "
                f"vec {res['vec']:.0f} ({res['vec'] / res['one']:.2f}x, {res['vec'] / res['free']:.2f} of free), steal {res['steal']:.1%}",
                file=sys.stderr,
            )
    finally:
        vec.close()
        free.close()
        one.close()
    return rounds


def _stat(xs: list[float], spec: str) -> str:
    return f"{format(statistics.median(xs), spec)} [{format(min(xs), spec)} - {format(max(xs), spec)}]"


def report(cfg: Config, rounds: list[dict], started: _dt.datetime, elapsed: float) -> str:
    n = cfg.num_envs
    free_x = [r["free"] / r["one"] for r in rounds]
    vec_x = [r["vec"] / r["one"] for r in rounds]
    share = [r["vec"] / r["free"] for r in rounds]
    load = "/".join(f"{x:.2f}" for x in os.getloadavg()) if hasattr(os, "getloadavg") else "-"
    lines = [
        f"# {n}-env scaling, interleaved rounds (carrying episode, task=place, no camera)",
        "",
        f"- date: {started.isoformat(timespec='seconds')}; elapsed {elapsed:.0f} s; {os.cpu_count()} CPUs; load avg at end {load}",
        f"- {cfg.rounds} rounds x {cfg.steps} control steps per env; order rotates each round",
        "",
        "| round | one env [steps/s] | free-running x{n} [steps/s] | vector env [steps/s] | free / one | vec / one | vec / free | steal |".replace(
            "{n}", str(n)
        ),
        "|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for i, r in enumerate(rounds):
        lines.append(
            f"| {i} | {r['one']:.0f} | {r['free']:.0f} | {r['vec']:.0f} | {r['free'] / r['one']:.2f}x "
            f"| {r['vec'] / r['one']:.2f}x | {r['vec'] / r['free']:.2f} | {r['steal']:.1%} |"
        )
    lines += [
        "",
        "| figure | median [min - max] over rounds |",
        "|---|---|",
        f"| one env, steps/s | {_stat([r['one'] for r in rounds], '.0f')} |",
        f"| {n} free-running processes / one env (the host's ceiling) | {_stat(free_x, '.2f')} |",
        f"| vector env / one env | {_stat(vec_x, '.2f')} |",
        f"| vector env / free-running (the vector env's own efficiency) | {_stat(share, '.2f')} |",
        f"| one env's wall / CPU time (1.00: it had its core) | {_stat([r['one_wall_over_cpu'] for r in rounds], '.2f')} |",
        "",
        f"Rounds with vec / one >= {TARGET_VEC_SPEEDUP}: {sum(x >= TARGET_VEC_SPEEDUP for x in vec_x)} of {len(rounds)}; "
        f"rounds in which even the free-running processes reached {TARGET_VEC_SPEEDUP}x: "
        f"{sum(x >= TARGET_VEC_SPEEDUP for x in free_x)} of {len(rounds)}.",
        "",
    ]
    return "\n".join(lines)


def main(cfg: Config) -> None:
    if cfg.rounds < 1 or cfg.steps < 1 or cfg.num_envs < 2:
        raise SystemExit("need --rounds >= 1, --steps >= 1 and --num-envs >= 2")
    started, t0 = _dt.datetime.now().astimezone(), time.perf_counter()
    rounds = measure(cfg)
    text = report(cfg, rounds, started, time.perf_counter() - t0)
    print(text)
    if cfg.out is not None:
        cfg.out.parent.mkdir(parents=True, exist_ok=True)
        cfg.out.write_text(text)
    if cfg.json is not None:
        cfg.json.parent.mkdir(parents=True, exist_ok=True)
        cfg.json.write_text(json.dumps({"config": {k: str(v) for k, v in asdict(cfg).items()}, "rounds": rounds}, indent=2))


if __name__ == "__main__":
    main(tyro.cli(Config))
