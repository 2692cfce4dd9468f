"""A gymnasium vector env for millisecond steps: one process per core, lock-step via shared memory.

``ForkliftWarehouse-v0`` steps in ~1.1 ms on one core. Behind gymnasium's ``AsyncVectorEnv`` every
vector step pays a pickled pipe round trip per worker and, on a VM, the wake-up of a halted vCPU:
together as much as the step itself, so two envs ran *slower* than one (0.78x, ``BENCHMARKS.md``).
Threads do not help: MuJoCo releases the GIL inside ``mj_step``, but the Python rest of two steps
started at the same instant then fights over the GIL (1.9 ms per step instead of 1.1). This vector
env removes both costs:

- **Sub-environment 0 steps in the calling process**, overlapping the workers, so ``num_envs`` envs
  use ``num_envs`` processes, one per core, and nothing else needs a core during a step.
- **Actions, observations, rewards and flags travel through shared memory**; the info dict is
  pickled into a per-worker shared buffer (a pipe carries only what does not fit, and the rare
  commands: ``reset``, ``call``, ``get_attr``, ``set_attr``, ``close``).
- **Hand-offs spin for ``spin_s`` seconds before they block** on a semaphore, so a worker that
  finished its step is still awake when the next action arrives (the vCPU never halts between two
  steps), and a caller that takes long between steps (a policy update) does not keep the workers
  burning a core.

Spinning pays only while every process has its own core: the default ``spin_s`` is 0 when
``num_envs`` exceeds the CPUs this process may use. The API is gymnasium's ``VectorEnv``: batched
observations, ``_add_info`` infos, the three autoreset modes, ``reset_mask``, ``call``/``get_attr``/
``set_attr``. Sub-environment factories must pickle (module-level functions or ``functools.partial``
of them), as for ``AsyncVectorEnv(context="spawn")``::

    envs = SharedMemoryVectorEnv([functools.partial(gym.make, ENV_ID, info="compact")] * 2)
    obs, info = envs.reset(seed=0)
    obs, reward, terminated, truncated, info = envs.step(envs.action_space.sample())
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import os
import pickle
import time
from collections.abc import Callable, Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode
from gymnasium.vector.utils import batch_space, create_shared_memory, read_from_shared_memory

from hmer_data.pool import SINGLE_THREAD_ENV, single_thread_children

__all__ = ["SINGLE_THREAD_ENV", "SharedMemoryVectorEnv", "single_thread_children"]

# Control block: one int64 row per sub-environment. A request is one word, ``_REQ`` = number x
# ``_N_CMDS`` + command, so that a worker never reads a command and a number from two requests.
_REQ, _DONE, _STATUS, _INFO_LEN, _WORKER_SLEEPS, _CALLER_SLEEPS, _TERM, _TRUNC = range(8)
_CTL_WIDTH = 8
# Commands; every one but STEP carries its arguments over the pipe, tagged with the request's number.
_STEP, _RESET, _CALL, _GET_ATTR, _SET_ATTR, _CLOSE = range(6)
_N_CMDS = 8
# Status (``_STATUS``) of a finished command.
_OK, _OK_PIPE, _FAILED = range(3)  # _OK_PIPE: the result (or the step's info) follows on the pipe

_BLOCK_POLL_S = 0.005
"""While blocked, waiters re-check the flag this often: a wake-up lost between the flag and the
semaphore costs at most this, never a hang, and a dead peer is noticed within it."""


def _usable_cpus() -> int:
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


def _wait(ctl: np.ndarray, field: int, target: int, sleeps: int, sem: Any, spin_s: float, peer_alive: Callable[[], bool]) -> None:
    """Return once ``ctl[field] >= target``: spin for ``spin_s``, then block on ``sem``."""
    if ctl[field] >= target:
        return
    deadline = time.perf_counter() + spin_s
    while time.perf_counter() < deadline:
        if ctl[field] >= target:
            return
        # On a 2-vCPU VM a bare spin loop slowed an env stepping on the other vCPU by 10%, one that yields by 5%.
        os.sched_yield()
    ctl[sleeps] = 1
    try:
        while ctl[field] < target:
            sem.acquire(timeout=_BLOCK_POLL_S)
            if ctl[field] < target and not peer_alive():
                raise ConnectionError("the other side of a SharedMemoryVectorEnv hand-off has exited")
    finally:
        ctl[sleeps] = 0


def _post(ctl: np.ndarray, field: int, value: int, sleeps: int, sem: Any) -> None:
    """Set ``ctl[field] = value`` and wake the waiter if it went to sleep."""
    ctl[field] = value
    if ctl[sleeps]:
        sem.release()


class _Autoreset:
    """One sub-environment's step under an autoreset mode (the same code in the caller and the workers)."""

    def __init__(self, env: gym.Env, mode: AutoresetMode):
        self.env, self.mode, self.needs_reset = env, mode, False

    def reset(self, seed: int | None, options: dict[str, Any] | None) -> tuple[Any, dict]:
        self.needs_reset = False
        return self.env.reset(seed=seed, options=options)

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict]:
        if self.mode == AutoresetMode.NEXT_STEP and self.needs_reset:
            obs, info = self.env.reset()
            self.needs_reset = False
            return obs, 0.0, False, False, info
        obs, reward, terminated, truncated, info = self.env.step(action)
        done = bool(terminated or truncated)
        if self.mode == AutoresetMode.NEXT_STEP:
            self.needs_reset = done
        elif self.mode == AutoresetMode.SAME_STEP and done:
            final_obs, final_info = obs, info
            obs, info = self.env.reset()
            info = {**info, "final_obs": final_obs, "final_info": final_info}
        return obs, float(reward), bool(terminated), bool(truncated), info

    def call(self, name: str, args: tuple, kwargs: dict) -> Any:
        attr = self.env.get_wrapper_attr(name)
        return attr(*args, **kwargs) if callable(attr) else attr

    def get_attr(self, name: str) -> Any:
        return self.env.get_wrapper_attr(name)

    def set_attr(self, name: str, value: Any) -> None:
        self.env.set_wrapper_attr(name, value)


def _worker_main(index: int, env_fn: Callable[[], gym.Env], mode: AutoresetMode, conn: Any, shm: dict[str, Any], spin_s: float) -> None:
    """A worker process: build the env, report its spaces, then serve commands until CLOSE."""
    parent = os.getppid()
    sems = shm["worker_sems"][index], shm["caller_sems"][index]
    try:
        env = env_fn()
        conn.send((True, (env.observation_space, env.action_space, dict(env.metadata))))
    except BaseException as e:  # noqa: BLE001 -- reported to the caller, which raises it
        conn.send((False, e))
        return
    obs_space, n = env.observation_space, shm["num_envs"]
    runner = _Autoreset(env, mode)
    ctl = np.frombuffer(shm["ctl"], dtype=np.int64).reshape(n, _CTL_WIDTH)[index]
    actions = read_from_shared_memory(env.action_space, shm["actions"], n)
    obs_view = read_from_shared_memory(obs_space, shm["obs"], n)
    rewards = np.frombuffer(shm["rewards"], dtype=np.float64)
    info_buf = np.frombuffer(shm["info"], dtype=np.uint8).reshape(n, -1)[index]
    handlers = {_RESET: runner.reset, _CALL: runner.call, _GET_ATTR: runner.get_attr, _SET_ATTR: runner.set_attr, _CLOSE: env.close}
    seq = 0
    while True:
        try:
            _wait(ctl, _REQ, (seq + 1) * _N_CMDS, _WORKER_SLEEPS, sems[0], spin_s, lambda: os.getppid() == parent)
        except ConnectionError:  # the caller died without closing: nobody is left to serve
            env.close()
            return
        # The newest request: numbers that a Ctrl-C in the caller cut short are skipped.
        (seq, cmd), status, result = divmod(int(ctl[_REQ]), _N_CMDS), _OK, None
        try:
            if cmd == _STEP:
                action = _row(actions, index)
                obs, rewards[index], term, trunc, info = runner.step(action)
                ctl[_TERM], ctl[_TRUNC] = term, trunc
                _put(obs_view, index, obs)
                data = pickle.dumps(info, protocol=pickle.HIGHEST_PROTOCOL)
                if len(data) <= len(info_buf):
                    info_buf[: len(data)] = np.frombuffer(data, dtype=np.uint8)
                    ctl[_INFO_LEN] = len(data)
                else:
                    status, result = _OK_PIPE, info
            else:
                tag, args = conn.recv()
                while tag != seq:  # arguments of a request that was never posted
                    tag, args = conn.recv()
                result = handlers[cmd](*args)
                status = _OK_PIPE
        except BaseException as e:  # noqa: BLE001
            status, result = _FAILED, e
        payload = b""
        if status != _OK:  # pickled here, so that a result that does not pickle is reported, not fatal
            try:
                payload = pickle.dumps(result, protocol=pickle.HIGHEST_PROTOCOL)
            except Exception as e:  # noqa: BLE001
                status, payload = _FAILED, pickle.dumps(RuntimeError(f"its result does not pickle: {e!r}"))
        ctl[_STATUS] = status
        # Post before a pipe send: a result larger than the pipe's buffer would otherwise block
        # the worker until the caller reads, while the caller waits for the post.
        _post(ctl, _DONE, seq, _CALLER_SLEEPS, sems[1])
        if status != _OK:
            conn.send_bytes(seq.to_bytes(8, "little") + payload)  # tagged: see SharedMemoryVectorEnv._reply
        if cmd == _CLOSE:
            return


def _map(fn: Callable[..., Any], batched: Any, *others: Any) -> Any:
    """``fn`` over the arrays of a batched structure (and the matching parts of ``others``).

    The batched structures are the numpy views that ``read_from_shared_memory`` returns: dicts and
    tuples of arrays with a leading env axis. gymnasium's generic readers and writers re-wrap the
    buffer on every call, which costs more than the copy itself on a millisecond step.
    """
    if isinstance(batched, dict):
        return {k: _map(fn, v, *(o[k] for o in others)) for k, v in batched.items()}
    if isinstance(batched, tuple):
        return tuple(_map(fn, *parts) for parts in zip(batched, *others, strict=True))
    return fn(batched, *others)


def _put(batched: Any, index: int, value: Any) -> None:
    """Write one sub-environment's ``value`` into row ``index`` of ``batched``."""
    _map(lambda b, v: b.__setitem__(index, v), batched, value)


def _row(batched: Any, index: int) -> Any:
    """A copy of row ``index`` of ``batched``."""
    return _map(lambda b: np.array(b[index]), batched)


class SharedMemoryVectorEnv(gym.vector.VectorEnv):
    """``num_envs`` copies of an env in lock-step: env 0 here, each other one in a spawned process.

    Args:
        env_fns: one factory per sub-environment; ``env_fns[0]`` runs here, the rest in workers
            (so they must pickle).
        copy: return copies of the batched observations (otherwise views that the next step overwrites).
        autoreset_mode: gymnasium's autoreset mode (``NEXT_STEP`` by default, as in gymnasium 1.x).
        spin_s: how long a hand-off busy-waits before it blocks [s]; ``None``: 2 ms if every process
            has a core of its own (``num_envs`` <= usable CPUs), else 0.
        info_bytes: shared buffer per worker for the pickled info dict of a step; a larger info goes
            over the pipe (slower, still correct).
        worker_env: environment variables for the worker processes (default :data:`SINGLE_THREAD_ENV`).
    """

    def __init__(
        self,
        env_fns: Sequence[Callable[[], gym.Env]],
        copy: bool = True,
        autoreset_mode: str | AutoresetMode = AutoresetMode.NEXT_STEP,
        spin_s: float | None = None,
        info_bytes: int = 1 << 16,
        worker_env: dict[str, str] | None = None,
    ) -> None:
        super().__init__()
        if len(env_fns) == 0:
            raise ValueError("SharedMemoryVectorEnv needs at least one env factory")
        if spin_s is not None and spin_s < 0:
            raise ValueError(f"spin_s must be >= 0, got {spin_s}")
        self.num_envs = n = len(env_fns)
        self.copy = copy
        self.autoreset_mode = AutoresetMode(autoreset_mode)
        self.spin_s = (0.002 if n <= _usable_cpus() else 0.0) if spin_s is None else float(spin_s)
        self._procs: list[Any] = []
        self._conns: list[Any] = []
        self._local = _Autoreset(env_fns[0](), self.autoreset_mode)
        env0 = self._local.env
        self.single_observation_space, self.single_action_space = env0.observation_space, env0.action_space
        self.observation_space = batch_space(self.single_observation_space, n)
        self.action_space = batch_space(self.single_action_space, n)
        self.metadata = {**env0.metadata, "autoreset_mode": self.autoreset_mode}
        self.render_mode = env0.render_mode

        ctx = mp.get_context("spawn")
        self._shm = {
            "num_envs": n,
            "obs": create_shared_memory(self.single_observation_space, n, ctx),
            "actions": create_shared_memory(self.single_action_space, n, ctx),
            "rewards": ctx.RawArray("d", n),
            "ctl": ctx.RawArray("q", n * _CTL_WIDTH),
            "info": ctx.RawArray("B", n * info_bytes),
            "worker_sems": [ctx.Semaphore(0) for _ in range(n)],
            "caller_sems": [ctx.Semaphore(0) for _ in range(n)],
        }
        self._ctl = np.frombuffer(self._shm["ctl"], dtype=np.int64).reshape(n, _CTL_WIDTH)
        self._rewards = np.frombuffer(self._shm["rewards"], dtype=np.float64)
        self._info = np.frombuffer(self._shm["info"], dtype=np.uint8).reshape(n, -1)
        self._obs = read_from_shared_memory(self.single_observation_space, self._shm["obs"], n)
        self._actions = read_from_shared_memory(self.single_action_space, self._shm["actions"], n)
        self._seq = [0] * n
        try:
            with single_thread_children(worker_env):
                for i in range(1, n):
                    ours, theirs = ctx.Pipe()
                    p = ctx.Process(
                        target=_worker_main,
                        args=(i, env_fns[i], self.autoreset_mode, theirs, self._shm, self.spin_s),
                        name=f"SharedMemoryVectorEnv-{i}",
                        daemon=True,
                    )
                    p.start()
                    theirs.close()
                    self._procs.append(p)
                    self._conns.append(ours)
            for i, (conn, proc) in enumerate(zip(self._conns, self._procs, strict=True), start=1):
                try:
                    ok, result = conn.recv()
                except EOFError:
                    proc.join(timeout=1.0)
                    raise RuntimeError(
                        f"sub-environment {i}'s worker exited (exit code {proc.exitcode}) before building its env; "
                        "its error is on stderr (a script that builds the vector env at import time needs "
                        "an `if __name__ == '__main__':` guard: the workers are spawned and import it)"
                    ) from None
                if not ok:
                    raise RuntimeError(f"sub-environment {i} failed to build: {result!r}") from result
                if result[0] != self.single_observation_space or result[1] != self.single_action_space:
                    raise RuntimeError(f"sub-environment {i} has other observation or action spaces than sub-environment 0")
        except BaseException:
            self._kill()
            self._local.env.close()
            raise

    @property
    def worker_pids(self) -> tuple[int, ...]:
        """Process ids of the workers that run sub-environments 1..num_envs-1."""
        return tuple(p.pid for p in self._procs)

    # -- hand-offs ----------------------------------------------------------------------------------
    def _request(self, i: int, cmd: int, args: tuple | None = None) -> None:
        """Start command ``cmd`` on worker ``i`` (``i >= 1``).

        The number is taken first, so that one a Ctrl-C interrupts here is never used again.
        """
        self._seq[i] += 1
        seq = self._seq[i]
        if args is not None:
            self._conns[i - 1].send((seq, args))
        _post(self._ctl[i], _REQ, seq * _N_CMDS + cmd, _WORKER_SLEEPS, self._shm["worker_sems"][i])

    def _finish(self, indices: Sequence[int], what: str) -> dict[int, tuple[int, Any]]:
        """Wait for the current command of every worker in ``indices``.

        Returns ``{i: (status, result from the pipe or None)}``. Every worker is drained before the
        first failure is raised, so that no reply is left behind for the next command.
        """
        out: dict[int, tuple[int, Any]] = {}
        failures: list[RuntimeError] = []
        for i in indices:
            proc = self._procs[i - 1]
            try:
                _wait(self._ctl[i], _DONE, self._seq[i], _CALLER_SLEEPS, self._shm["caller_sems"][i], self.spin_s, proc.is_alive)
            except ConnectionError:
                failures.append(RuntimeError(f"sub-environment {i}'s worker exited (exit code {proc.exitcode}) during {what}"))
                continue
            status = int(self._ctl[i, _STATUS])
            result = self._reply(i) if status != _OK else None
            if status == _FAILED:
                err = RuntimeError(f"sub-environment {i} raised during {what}: {result!r}")
                err.__cause__ = result
                failures.append(err)
            out[i] = status, result
        if failures:
            raise failures[0]
        return out

    def _reply(self, i: int) -> Any:
        """Worker ``i``'s pipe reply to its current command.

        Every reply carries the number of the command it answers. Replies to earlier commands,
        left in the pipe when a wait for them was interrupted (Ctrl-C), are dropped here, so that
        no answer is taken for the next command's.
        """
        conn = self._conns[i - 1]
        while True:
            data = conn.recv_bytes()
            if int.from_bytes(data[:8], "little") == self._seq[i]:
                return pickle.loads(data[8:])

    def _overlapped(self, indices: Sequence[int], what: str, local: Callable[[], Any]) -> tuple[Any, dict[int, tuple[int, Any]]]:
        """Run ``local()`` (sub-environment 0) while the workers in ``indices`` run their command.

        Returns its result and :meth:`_finish`'s. When ``local()`` raises, the workers are still
        waited for before the error goes on: the tags of :meth:`_reply` keep late pipe replies
        apart, but a worker still stepping could read the next command's actions from shared
        memory, or write its observation after the next command's.
        """
        try:
            first = local()
        except BaseException:
            with contextlib.suppress(RuntimeError):
                self._finish(indices, what)
            raise
        return first, self._finish(indices, what)

    def _check_open(self) -> None:
        if self.closed:
            raise RuntimeError("SharedMemoryVectorEnv is closed")

    # -- VectorEnv API ------------------------------------------------------------------------------
    def step(self, actions: Any) -> tuple[Any, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        """Step every sub-environment with its row of ``actions``; autoreset as ``autoreset_mode`` says."""
        self._check_open()
        _map(lambda b, v: np.copyto(b, v, casting="same_kind"), self._actions, actions)
        for i in range(1, self.num_envs):
            self._request(i, _STEP)

        def step0() -> dict[str, Any]:
            obs0, reward0, term0, trunc0, info0 = self._local.step(_row(self._actions, 0))
            _put(self._obs, 0, obs0)
            self._rewards[0], self._ctl[0, _TERM], self._ctl[0, _TRUNC] = reward0, term0, trunc0
            return self._add_info({}, info0, 0)

        infos, replies = self._overlapped(range(1, self.num_envs), "step", step0)
        for i, (status, piped) in replies.items():
            info = pickle.loads(self._info[i, : self._ctl[i, _INFO_LEN]].tobytes()) if status == _OK else piped
            infos = self._add_info(infos, info, i)
        return (
            self._observations(),
            self._rewards.copy(),
            self._ctl[:, _TERM].astype(bool),
            self._ctl[:, _TRUNC].astype(bool),
            infos,
        )

    def reset(self, *, seed: int | Sequence[int | None] | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict[str, Any]]:
        """Reset every sub-environment (or those in ``options["reset_mask"]``); seeds as ``SyncVectorEnv``."""
        self._check_open()
        if seed is None:
            seeds: list[int | None] = [None] * self.num_envs
        elif isinstance(seed, int | np.integer):
            seeds = [int(seed) + i for i in range(self.num_envs)]
        else:
            seeds = list(seed)
        if len(seeds) != self.num_envs:
            raise ValueError(f"got {len(seeds)} seeds for num_envs={self.num_envs}")
        options = dict(options) if options is not None else None
        mask = np.ones(self.num_envs, dtype=bool)
        if options is not None and "reset_mask" in options:
            mask = np.asarray(options.pop("reset_mask"))
            if mask.shape != (self.num_envs,) or mask.dtype != np.bool_ or not mask.any():
                raise ValueError(f"options['reset_mask'] must be a bool array of shape ({self.num_envs},) with a True")
        idx = [int(i) for i in np.flatnonzero(mask)]
        for i in idx[1:] if idx[0] == 0 else idx:
            self._request(i, _RESET, (seeds[i], options))
        first, replies = self._overlapped(
            [i for i in idx if i], "reset", lambda: self._local.reset(seeds[0], options) if idx[0] == 0 else None
        )
        results = {i: r for i, (_, r) in replies.items()}
        if idx[0] == 0:
            results[0] = first
        infos: dict[str, Any] = {}
        for i in idx:
            obs, info = results[i]
            _put(self._obs, i, obs)
            self._ctl[i, _TERM] = self._ctl[i, _TRUNC] = 0
            infos = self._add_info(infos, info, i)
        return self._observations(), infos

    def _observations(self) -> Any:
        return _map(np.copy, self._obs) if self.copy else self._obs

    def _all(self, cmd: int, per_env: Sequence[tuple], local: Callable[..., Any], what: str) -> tuple[Any, ...]:
        self._check_open()
        for i in range(1, self.num_envs):
            self._request(i, cmd, per_env[i])
        first, rest = self._overlapped(range(1, self.num_envs), what, lambda: local(*per_env[0]))
        return (first, *(rest[i][1] for i in range(1, self.num_envs)))

    def call(self, name: str, *args: Any, **kwargs: Any) -> tuple[Any, ...]:
        """Call ``name`` (or read it, if not callable) on every sub-environment."""
        return self._all(_CALL, [(name, args, kwargs)] * self.num_envs, self._local.call, f"call({name!r})")

    def get_attr(self, name: str) -> tuple[Any, ...]:
        """``name`` of every sub-environment (read, never called)."""
        return self._all(_GET_ATTR, [(name,)] * self.num_envs, self._local.get_attr, f"get_attr({name!r})")

    def set_attr(self, name: str, values: list[Any] | tuple[Any, ...] | Any) -> None:
        """Set ``name`` on every sub-environment (one value for all, or one per env)."""
        if not isinstance(values, list | tuple):
            values = [values] * self.num_envs
        if len(values) != self.num_envs:
            raise ValueError(f"got {len(values)} values for num_envs={self.num_envs}")
        self._all(_SET_ATTR, [(name, v) for v in values], self._local.set_attr, f"set_attr({name!r})")

    def render(self) -> tuple[Any, ...] | None:
        """Every sub-environment's ``render()``."""
        return self.call("render")

    def close_extras(self, **kwargs: Any) -> None:
        """Close every sub-environment and stop the workers."""
        try:
            alive = [i for i, p in enumerate(self._procs, start=1) if p.is_alive()]
            for i in alive:
                self._request(i, _CLOSE, ())
            with contextlib.suppress(RuntimeError):  # a worker that failed to close is stopped below
                self._finish(alive, "close")
            self._local.env.close()
        finally:
            self._kill(grace_s=5.0)

    def _kill(self, grace_s: float = 0.0) -> None:
        for p in self._procs:
            p.join(timeout=grace_s)
            if p.is_alive():
                p.terminate()
                p.join(timeout=5)
        for c in self._conns:
            c.close()
        self._procs, self._conns = [], []
