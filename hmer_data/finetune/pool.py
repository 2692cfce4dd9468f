"""The rollout actors of a run: actor 0 in the learner's process, each other one in a process of its own.

:class:`ActorPool` builds one actor per factory and calls a method on all of them at once: the
request goes to every worker process over its pipe, actor 0 runs its call here meanwhile (the
learner's core would otherwise idle while the workers step), and the results come back in actor
order. The workers are spawned (a fork would copy the learner's threads and its EGL and torch
state) with one thread each (``envs.vector.SINGLE_THREAD_ENV``), and ignore Ctrl-C: the learner
alone answers it, and closes them.

An actor is any object; what a pool calls on it is its methods (``call``) and, per actor,
``call_each``. Factories and arguments must pickle (module-level classes, ``functools.partial``).
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import signal
from collections.abc import Callable, Sequence
from typing import Any

from hmer_data.envs.vector import single_thread_children

_CLOSE = "close"
_CLOSE_WAIT_S = 30.0
"""How long ``close`` waits for a worker to finish its call and close its actor before it is stopped."""


class ActorPoolError(RuntimeError):
    """An actor raised, or its process exited (the message names the actor and the call)."""


def _serve(factory: Callable[[], Any], conn: Any) -> None:
    """A worker process: build the actor, then run the calls that arrive until ``close``."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        actor = factory()
    except BaseException as e:  # noqa: BLE001 -- reported to the learner, which raises it
        _reply(conn, False, e)
        return
    _reply(conn, True, None)
    while True:
        try:
            name, args = conn.recv()
        except EOFError:  # the learner is gone without closing the pool
            actor.close()
            return
        try:
            ok, result = True, getattr(actor, name)(*args)
        except BaseException as e:  # noqa: BLE001
            ok, result = False, e
        _reply(conn, ok, result)
        if name == _CLOSE:
            return


def _reply(conn: Any, ok: bool, result: Any) -> None:
    try:
        conn.send((ok, result))
    except Exception as e:  # noqa: BLE001 -- a result or an error that does not pickle is reported, not fatal
        conn.send((False, RuntimeError(f"its {'result' if ok else 'error'} does not pickle: {e!r} ({result!r})")))


class ActorPool:
    """One actor per factory: ``factories[0]()`` here, the others each in a spawned worker process."""

    def __init__(self, factories: Sequence[Callable[[], Any]]):
        if not factories:
            raise ValueError("an actor pool needs at least one actor")
        self._procs: list[Any] = []
        self._conns: list[Any] = []
        self._local = factories[0]()
        ctx = mp.get_context("spawn")
        try:
            with single_thread_children():
                for i, factory in enumerate(factories[1:], start=1):
                    ours, theirs = ctx.Pipe()
                    p = ctx.Process(target=_serve, args=(factory, theirs), name=f"rollout-actor-{i}", daemon=True)
                    p.start()
                    theirs.close()  # the worker holds the only other end: its exit reads as EOF here
                    self._procs.append(p)
                    self._conns.append(ours)
            self._results(range(1, len(factories)), "building the actor")
        except BaseException:
            self._stop()
            self._local.close()
            raise
        self.closed = False

    def __len__(self) -> int:
        return 1 + len(self._procs)

    def call(self, name: str, *args: Any) -> list[Any]:
        """``actor.name(*args)`` of every actor, run at once; the results in actor order."""
        return self.call_each(name, [args] * len(self))

    def call_each(self, name: str, args: Sequence[tuple]) -> list[Any]:
        """``actor.name(*args[i])`` of actor ``i``, every actor at once; the results in actor order.

        When an actor raises, every other actor's call is still waited for, then the first error
        is raised (:class:`ActorPoolError`, its cause the actor's own error).
        """
        if self.closed:
            raise RuntimeError("the actor pool is closed")
        if len(args) != len(self):
            raise ValueError(f"{len(args)} argument tuples for {len(self)} actors")
        for conn, a in zip(self._conns, args[1:], strict=True):
            conn.send((name, tuple(a)))
        try:
            first = getattr(self._local, name)(*args[0])
        except BaseException:
            with contextlib.suppress(ActorPoolError):  # their replies must not be left for the next call
                self._results(range(1, len(self)), f"{name}()")
            raise
        return [first, *self._results(range(1, len(self)), f"{name}()")]

    def _results(self, actors: Sequence[int] | range, what: str) -> list[Any]:
        out, failures = [], []
        for i in actors:
            try:
                ok, result = self._conns[i - 1].recv()
            except EOFError:
                proc = self._procs[i - 1]
                proc.join(timeout=1.0)
                failures.append(ActorPoolError(f"rollout actor {i}'s process exited (exit code {proc.exitcode}) during {what}"))
                continue
            if not ok:
                err = ActorPoolError(f"rollout actor {i} raised during {what}: {result!r}")
                err.__cause__ = result
                failures.append(err)
            out.append(result)
        if failures:
            raise failures[0]
        return out

    def close(self) -> None:
        """Close every actor and stop the workers (a worker still in a call finishes it first)."""
        if self.closed:
            return
        self.closed = True
        try:
            for conn in self._conns:
                with contextlib.suppress(OSError):
                    conn.send((_CLOSE, ()))
            for conn in self._conns:
                with contextlib.suppress(OSError, EOFError):
                    # Replies to a call a Ctrl-C cut short come first; the last one answers close.
                    while conn.poll(_CLOSE_WAIT_S):
                        conn.recv()
            self._local.close()
        finally:
            self._stop()

    def _stop(self) -> None:
        for p in self._procs:
            p.join(timeout=5.0)
            if p.is_alive():
                p.terminate()
                p.join(timeout=5.0)
        for c in self._conns:
            c.close()
        self._procs, self._conns = [], []

    def __enter__(self) -> ActorPool:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
