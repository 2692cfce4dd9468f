"""Progress bars that redraw in place on a terminal and write an occasional line into a log."""

from __future__ import annotations

import sys
from time import monotonic
from typing import IO, Any

from tqdm import tqdm

LOG_INTERVAL_S = 30.0


class _LogLines(tqdm):
    """tqdm that writes its status as whole lines, at most one per ``mininterval`` seconds, and a last one on close.

    tqdm redraws with a carriage return at every refresh (``set_postfix`` forces one on every
    call), which in a file or pipe piles up thousands of overwritten updates on one line.
    """

    _last_line = float("-inf")

    def display(self, msg: str | None = None, pos: int | None = None) -> bool:
        if msg == "":  # tqdm clearing its line on close: a log has nothing to clear
            return False
        now = monotonic()
        if now - self._last_line >= self.mininterval:
            self._write_line(msg)
        return True

    def _write_line(self, msg: str | None = None) -> None:
        self._last_line = monotonic()
        self.fp.write((self.__str__() if msg is None else msg) + "\n")
        self.fp.flush()

    def close(self) -> None:
        if not getattr(self, "disable", True):
            # the overall rate rather than the smoothed one in the last line, as tqdm's own close does
            self._ema_dt = lambda: None
            self._write_line()
        self.leave = False  # the last line is written: tqdm's close must not write another
        super().close()


def _is_terminal(stream: IO[str]) -> bool:
    try:
        return stream.isatty()
    except (AttributeError, ValueError):  # no isatty, or a closed stream
        return False


def progress(total: float | None = None, *, file: IO[str] | None = None, **kwargs: Any) -> tqdm:
    """A tqdm bar over ``total`` (tqdm's keyword arguments pass through), writing to ``file`` (stderr).

    On a terminal it is tqdm's usual bar; otherwise it writes a line every ``LOG_INTERVAL_S``
    seconds (``mininterval`` overrides that) and one when closed.
    """
    stream = sys.stderr if file is None else file
    if _is_terminal(stream):
        kwargs.setdefault("dynamic_ncols", True)
        return tqdm(total=total, file=stream, **kwargs)
    kwargs.setdefault("mininterval", LOG_INTERVAL_S)
    kwargs.setdefault("ascii", True)  # a log may be read with another encoding than it was written in
    return _LogLines(total=total, file=stream, **kwargs)


def quiet_library_bars() -> None:
    """Turn off the ``datasets`` library's bars, and LeRobot's merge's own, unless stderr is a terminal.

    ``datasets`` draws one on every map pass (each LeRobot finalize and merge), and LeRobot's
    ``aggregate_datasets`` one per pass over the shards ("Copy data and videos"): in a log,
    hundreds of lines that say nothing. LeRobot has no switch for its bars, so its merge module is
    given a tqdm that is disabled.
    """
    if _is_terminal(sys.stderr):
        return
    import functools
    import types

    import lerobot.datasets.aggregate as aggregate

    import datasets

    datasets.disable_progress_bars()
    # LeRobot's SuppressProgressBars turns them back on as it exits, whatever they were before.
    import lerobot.utils.utils as lerobot_utils

    lerobot_utils.SuppressProgressBars.__exit__ = lambda self, *exc: None
    aggregate.tqdm = types.SimpleNamespace(tqdm=functools.partial(tqdm, disable=True))  # it calls tqdm.tqdm(...)
