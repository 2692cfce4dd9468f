"""``hmer-dagger``: rounds of rollouts by the learned experts, labelled by the demonstrator, and BC on the aggregate.

    hmer-dagger --dataset RUN --checkpoints BC_DIR --experts nav pick place --rounds 5 --episodes-per-round 20 --out DIR [--resume]
    hmer-dagger curve --runs DAGGER_DIR --episodes 100 --out DIR    # every round of finished runs on more seeds

Bad input gets a one-line error and exit status 2 (see ``hmer_data.dagger.loop``).
"""

from __future__ import annotations

import sys
from collections.abc import Sequence

from hmer_data.command_line import parse, run_command, sub_command

PROG = "hmer-dagger"


SUBCOMMANDS = {"curve": "hmer_data.dagger.curve"}
"""``hmer-dagger NAME ...``: the module whose ``main`` serves each sub-command."""


def main(argv: Sequence[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    status = sub_command(args, SUBCOMMANDS)
    if status is not None:
        return status
    from hmer_data.dagger.loop import DaggerError
    from hmer_data.dataset_io import DatasetError

    return run_command(
        PROG,
        args,
        _run,
        errors=(DaggerError, DatasetError),
        interrupted="interrupted; finished rounds are kept (rerun with --resume)",
    )


def _run(args: list[str]) -> int:
    import json

    from hmer_data.dagger.loop import DaggerConfig, run_dagger

    cfg = parse(DaggerConfig, args, PROG)
    rows = run_dagger(cfg)
    last = max(r["round"] for r in rows)
    for r in rows:
        if r["round"] in (0, last):
            print(f"{PROG}: round {r['round']} {r['task']}: {r['success_rate']:.0%} of {r['episodes']} tuning episodes")
    print(f"{PROG}: curve in {cfg.out}/curve.csv and curve.png; experts of round k in {cfg.out}/round-k")
    chosen = json.loads((cfg.out / "selected" / "selected.json").read_text())["rounds"]
    picks = ", ".join(f"{e} round {chosen[e]['round']}" for e in cfg.experts)
    print(f"{PROG}: best tuning round per expert ({picks}) in {cfg.out}/selected")
    return 0


if __name__ == "__main__":
    sys.exit(main())
