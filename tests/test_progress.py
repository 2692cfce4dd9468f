"""hmer_data.progress: tqdm's bar on a terminal, an occasional whole line in a log."""

from __future__ import annotations

import io

from tqdm import tqdm

import hmer_data.progress as progress_module
from hmer_data.progress import LOG_INTERVAL_S, progress


class _Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_a_log_gets_a_few_lines_for_thousands_of_updates():
    log = io.StringIO()
    bar = progress(5000, file=log, desc="collect", unit="traj")
    for i in range(5000):
        bar.update(1)
        bar.set_postfix({"success": f"{i}"}, refresh=True)  # forces a redraw each time, as hmer-collect does
    bar.close()
    text = log.getvalue()
    assert "\r" not in text
    lines = text.splitlines()
    assert 1 <= len(lines) <= 3, lines
    assert "5000/5000" in lines[-1] and text.endswith("\n")


def test_a_log_gets_one_line_per_interval(monkeypatch):
    now = [0.0]
    monkeypatch.setattr(progress_module, "monotonic", lambda: now[0])
    log = io.StringIO()
    bar = progress(30, file=log)
    for _ in range(30):
        now[0] += LOG_INTERVAL_S / 3
        bar.update(1)
        bar.set_postfix(refresh=True)
    bar.close()
    lines = log.getvalue().splitlines()
    # one at the start, one per interval (every third update), one on close
    assert len(lines) == 1 + 10 + 1, lines
    assert "30/30" in lines[-1]


def test_a_terminal_gets_the_bar_redrawn_in_place():
    term = _Terminal()
    bar = progress(3, file=term, mininterval=0)
    assert type(bar) is tqdm
    for _ in range(3):
        bar.update(1)
    bar.close()
    assert term.getvalue().count("\r") >= 3


def test_disabled_writes_nothing():
    log = io.StringIO()
    bar = progress(3, file=log, disable=True)
    bar.update(3)
    bar.set_postfix(refresh=True)
    bar.close()
    assert log.getvalue() == ""


def test_the_datasets_librarys_bars_are_off_in_a_log():
    """A LeRobot finalize or merge maps over its tables and loops over shards; with stderr a pipe, no bar is drawn."""
    import subprocess
    import sys

    code = (
        "import datasets\n"
        "from hmer_data.progress import quiet_library_bars\n"
        "quiet_library_bars()\n"
        "datasets.Dataset.from_dict({'x': list(range(2000))}).map(lambda r: r)\n"
        "import lerobot.datasets.aggregate as aggregate\n"
        "for _ in aggregate.tqdm.tqdm(range(3), desc='Copy data and videos'): pass\n"
        "print(datasets.is_progress_bar_enabled())\n"
    )
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert run.stdout.strip() == "False"
    assert "examples/s" not in run.stderr, run.stderr[-500:]
    assert "Copy data and videos" not in run.stderr, run.stderr[-500:]
