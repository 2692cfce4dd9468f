"""Command line of ``hmer-viz``: replay one episode of an hmer-collect dataset in Rerun.

    hmer-viz RUN/full --episode=0 --save=episode0.rrd     # write a recording, open with `rerun episode0.rrd`
    hmer-viz RUN/pick --episode=3                          # stream to a spawned viewer (needs a display)
    hmer-viz RUN/full --episode=0 --save=e0.rrd --snapshot=e0.png   # and a still of one frame, drawn from e0.rrd
    hmer-viz snapshot e0.rrd e0.png [--frame=K]                    # a still of one frame of any recording

Bad input (no such dataset, no such episode, no viewer and no --save) gets a one-line error and
exit status 2.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated

import tyro

from hmer_data.command_line import parse, run_command, sub_command

PROG = "hmer-viz"


@dataclass
class VizConfig:
    """Replay one episode of a dataset written by hmer-collect (RUN/full, RUN/nav, RUN/pick or RUN/place) in Rerun.

    Logs the static warehouse, the forklift and cargo poses, the driven path, LiDAR returns in the
    world frame, the fork camera, state and action time series and the acting expert. Phase datasets
    take their poses from the run's full dataset (through full_index) when it is next to them.
    """

    dataset: Annotated[Path, tyro.conf.Positional]
    """Dataset folder (the one holding meta/info.json)."""
    episode: int = 0
    """Episode index within that dataset."""
    save: Path | None = None
    """Write the recording to this .rrd file instead of spawning a viewer."""
    snapshot: Path | None = None
    """Also draw one frame of the written recording as a PNG (matplotlib, from the .rrd's contents; needs --save)."""
    snapshot_frame: int | None = None
    """Frame drawn by --snapshot (default: the middle of the first pick span, else the middle of the episode)."""


SUBCOMMANDS = {"snapshot": "hmer_data.viz.snapshot"}
"""``hmer-viz NAME ...``: the module whose ``main`` serves each sub-command."""


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``hmer-viz``; returns the exit status."""
    from hmer_data.viz.replay import VizError

    args = list(sys.argv[1:] if argv is None else argv)
    status = sub_command(args, SUBCOMMANDS)
    if status is not None:
        return status
    return run_command(PROG, args, _run, errors=(VizError,))


def _run(args: list[str]) -> None:
    from hmer_data.viz.replay import VizError, replay

    cfg = parse(VizConfig, args, PROG)
    if cfg.snapshot is not None and cfg.save is None:
        raise VizError("--snapshot draws from the written recording: pass --save=FILE.rrd too")
    out = replay(cfg.dataset, cfg.episode, cfg.save)
    if out is not None:
        print(f"{PROG}: wrote {out}")
    if cfg.snapshot is not None and out is not None:
        from hmer_data.viz.snapshot import snapshot

        try:
            print(f"{PROG}: wrote {snapshot(out, cfg.snapshot, cfg.snapshot_frame)}")
        except ValueError as e:
            raise VizError(str(e)) from e


if __name__ == "__main__":
    sys.exit(main())
