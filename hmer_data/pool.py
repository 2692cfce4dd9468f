"""One worker pool for every tool that runs episodes in parallel: spawned processes (``local``) or Ray actors (``ray``).

Two ways in, on the same two backends:

- ``map_jobs(init, init_args, fn, jobs, workers, backend)``: each worker runs ``init(*init_args)``
  once (its env and policies, kept in its module's state), then ``fn(job)`` for each job it is
  handed, one job at a time; the results come back as they finish, or in job order with
  ``ordered``. Evaluation, sub-task evaluation and DAgger rollouts run this way.
- ``ProcessPool`` and ``RayPool``: long-lived workers that serve messages (collection's shard
  workers, ``collect.backends``).

``init``, ``fn`` and the worker classes are module-level, so a spawned process or a Ray worker
imports them by name. With ``backend="ray"``, Ray joins the cluster at ``RAY_ADDRESS`` (``local``
starts a private instance; unset: a running local cluster, else a new one). Standard library only;
Ray is imported when a Ray pool starts.
"""

from __future__ import annotations

import contextlib
import importlib.util
import os
import pickle
import queue
import traceback
from collections.abc import Callable, Iterable, Iterator
from typing import Any

BACKENDS = ("local", "ray")

SINGLE_THREAD_ENV = {"LP_NUM_THREADS": "0", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}
"""Environment of a child process that should use one core: llvmpipe (the software renderer) and the
BLAS libraries otherwise start a thread per CPU in every process (``LP_NUM_THREADS=0``: llvmpipe
rasterizes in the calling thread, as ``hmer_data`` sets by default)."""

RAY_MISSING = "--backend=ray needs Ray, which is not installed: pip install 'hmer-data[ray]'"

Event = tuple[str, int, Any]


class WorkerError(RuntimeError):
    """A worker failed: its traceback, or how it died."""


def check_backend(backend: str) -> None:
    """Raise ``ValueError`` (a one-line message) for an unknown backend or a Ray that is not installed."""
    if backend not in BACKENDS:
        raise ValueError(f"--backend must be one of {', '.join(BACKENDS)}, got {backend!r}")
    if backend == "ray" and importlib.util.find_spec("ray") is None:
        raise ValueError(RAY_MISSING)


@contextlib.contextmanager
def single_thread_children(extra: dict[str, str] | None = None) -> Iterator[None]:
    """Set :data:`SINGLE_THREAD_ENV` (and ``extra``) while children are spawned; they inherit it."""
    env = {**SINGLE_THREAD_ENV, **(extra or {})}
    saved = {k: os.environ.get(k) for k in env}
    os.environ.update(env)
    try:
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


class ProcessPool:
    """``size`` spawned processes, each running ``target(w, *args, inbox, outbox)``: one inbox each, one shared outbox.

    ``child_env``: environment variables set while the children start (:func:`single_thread_children`);
    None: they inherit this process's environment as it is.
    """

    def __init__(self, target: Callable[..., None], args: tuple, size: int, child_env: dict[str, str] | None = None):
        import multiprocessing as mp

        ctx = mp.get_context("spawn")
        self.size = size
        self.outbox = ctx.Queue()
        self.inboxes = [ctx.Queue() for _ in range(size)]
        self.procs = []
        env = contextlib.nullcontext() if child_env is None else single_thread_children(child_env)
        with env:
            for w in range(size):
                p = ctx.Process(target=target, args=(w, *args, self.inboxes[w], self.outbox), daemon=True)
                p.start()
                self.procs.append(p)

    def send(self, w: int, msg: tuple) -> None:
        self.inboxes[w].put(msg)

    def recv(self, timeout: float) -> Event | None:
        """The next event, None after ``timeout`` s without one; ``("error", w, text)`` once a worker has died."""
        try:
            return self.outbox.get(timeout=timeout)
        except queue.Empty:
            for w, p in enumerate(self.procs):
                if not p.is_alive() and p.exitcode not in (0, None):
                    return ("error", w, f"worker {w} died (exit code {p.exitcode})")
            return None

    def close(self) -> None:
        for q in self.inboxes:
            q.put(("stop",))
        # The caller has what it needs: a worker still busy holds nothing that will be used.
        for p in self.procs:
            p.join(timeout=2)
            if p.is_alive():
                p.kill()
                p.join(timeout=5)


def start_ray(env_vars: dict[str, str]) -> bool:
    """Join (or start) the Ray cluster at ``RAY_ADDRESS``, its workers given ``env_vars``; True if this call started it."""
    try:
        import ray
    except ImportError:
        raise ImportError(RAY_MISSING) from None
    if ray.is_initialized():
        return False
    ray.init(address=os.environ.get("RAY_ADDRESS") or None, runtime_env={"env_vars": env_vars}, log_to_driver=False)
    return True


class RayPool:
    """``size`` Ray actors of ``cls(*args)``, one CPU each; results arrive as their calls finish (per actor in call order)."""

    def __init__(self, cls: type, args: tuple, size: int, env_vars: dict[str, str] | None = None):
        self.started_ray = start_ray(env_vars if env_vars is not None else {**SINGLE_THREAD_ENV, "MUJOCO_GL": "egl"})
        import ray

        self.ray = ray
        actor = ray.remote(num_cpus=1)(cls)
        self.size = size
        self.actors = [actor.remote(*args) for _ in range(size)]
        self.pending: dict[Any, tuple[str, int]] = {}

    def call(self, w: int, method: str, *args: Any, tag: str) -> None:
        """Call ``method(*args)`` on worker ``w``; its result comes back as ``(tag, w, result)``."""
        self.pending[getattr(self.actors[w], method).remote(*args)] = (tag, w)

    def tell(self, w: int, method: str, *args: Any) -> None:
        """Call ``method(*args)`` on worker ``w`` without waiting for it."""
        getattr(self.actors[w], method).remote(*args)

    def recv(self, timeout: float) -> Event | None:
        """The next finished call, None after ``timeout`` s or with none pending; a failed call is ``("error", w, exception)``."""
        if not self.pending:
            return None
        ready, _ = self.ray.wait(list(self.pending), num_returns=1, timeout=timeout)
        if not ready:
            return None
        ref = ready[0]
        tag, w = self.pending.pop(ref)
        try:
            return (tag, w, self.ray.get(ref))
        except Exception as e:
            return ("error", w, e)

    def close(self) -> None:
        for a in self.actors:
            self.ray.kill(a)
        if self.started_ray:
            self.ray.shutdown()


# -- map_jobs ------------------------------------------------------------------------------------------
class _JobWorker:
    """A Ray actor of ``map_jobs``: ``init(*init_args)`` once, then one job per call."""

    def __init__(self, init: Callable[..., None], init_args: tuple):
        init(*init_args)

    def run(self, fn: Callable[[Any], Any], i: int, job: Any) -> tuple[int, Any]:
        return i, fn(job)


def _serve_jobs(w: int, init: Callable[..., None], init_args: tuple, fn: Callable[[Any], Any], inbox, outbox) -> None:
    """A spawned process of ``map_jobs``: ``init``, then ``(i, job)`` messages until ``stop`` (or an orphaned wait)."""
    import multiprocessing as mp

    parent = mp.parent_process()
    try:
        init(*init_args)
        while True:
            try:
                msg = inbox.get(timeout=1.0)
            except queue.Empty:
                if parent is not None and not parent.is_alive():
                    return
                continue
            if msg[0] == "stop":
                return
            _, i, job = msg
            outbox.put(("result", w, (i, fn(job))))
    except BaseException as e:
        outbox.put(("error", w, _portable(e, traceback.format_exc())))


def _portable(e: BaseException, text: str) -> tuple[BaseException | None, str]:
    """``(e, its traceback)``, ``e`` None if it does not pickle: the caller raises ``e`` as it was raised."""
    try:
        pickle.loads(pickle.dumps(e))
    except Exception:
        return None, text
    return e, text


def map_jobs(
    init: Callable[..., None],
    init_args: tuple,
    fn: Callable[[Any], Any],
    jobs: Iterable[Any],
    workers: int,
    backend: str = "local",
    ordered: bool = False,
    teardown: Callable[[], None] | None = None,
) -> Iterator[Any]:
    """``fn(job)`` for every job, over ``workers`` workers each set up by ``init(*init_args)``.

    ``local`` with one worker runs everything in this process (then ``teardown()``); otherwise each
    worker is a spawned process (``local``) or a Ray actor (``ray``), handed one job at a time.
    Results are yielded as they finish, or in job order with ``ordered``. A job's exception is
    raised here as it was raised in the worker; a worker that dies raises ``WorkerError``.
    """
    check_backend(backend)
    jobs = list(jobs)
    if backend == "local" and workers <= 1:
        init(*init_args)
        try:
            for job in jobs:
                yield fn(job)
        finally:
            if teardown is not None:
                teardown()
        return
    if not jobs:
        return
    size = min(workers, len(jobs))
    if backend == "ray":
        ray_pool = RayPool(_JobWorker, (init, init_args), size)

        def hand(w: int, i: int) -> None:
            ray_pool.call(w, "run", fn, i, jobs[i], tag="result")

        pool: ProcessPool | RayPool = ray_pool
    else:
        process_pool = ProcessPool(_serve_jobs, (init, init_args, fn), size)

        def hand(w: int, i: int) -> None:
            process_pool.send(w, ("job", i, jobs[i]))

        pool = process_pool
    try:
        yield from _dispatch(pool, hand, len(jobs), size, ordered)
    finally:
        pool.close()


def _dispatch(pool: ProcessPool | RayPool, hand: Callable[[int, int], None], n: int, size: int, ordered: bool) -> Iterator[Any]:
    """Hand jobs ``0..n-1`` to the pool's workers, the next one to whichever finishes; yield the results."""
    handed = 0
    for w in range(size):
        hand(w, handed)
        handed += 1
    done: dict[int, Any] = {}
    received = emitted = 0
    while received < n:
        ev = pool.recv(timeout=1.0)
        if ev is None:
            continue
        kind, w, data = ev
        if kind == "error":
            _raise(data)
        received += 1
        if handed < n:
            hand(w, handed)
            handed += 1
        i, result = data
        if not ordered:
            yield result
            continue
        done[i] = result
        while emitted in done:
            yield done.pop(emitted)
            emitted += 1


def _raise(error: Any) -> None:
    """Raise a worker's error: a Ray task's exception, a process's ``(exception, traceback)``, or how a process died."""
    if isinstance(error, BaseException):
        raise error
    if isinstance(error, tuple):
        e, text = error
        if e is None:
            raise WorkerError(text)
        raise e from WorkerError(text)
    raise WorkerError(error)
