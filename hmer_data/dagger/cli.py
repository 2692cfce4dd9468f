"""``hmer-dagger``: rounds of rollouts by the learned experts, labelled by the demonstrator, and BC on the aggregate.

    hmer-dagger --dataset RUN --checkpoints BC_DIR --experts nav pick place --rounds 5 --episodes-per-round 20 --out DIR [--resume]

Bad input gets a one-line error and exit status 2 (see ``hmer_data.dagger.loop``).
"""

from __future__ import annotations

import logging
import sys
from collections.abc import Sequence

PROG = "hmer-dagger"


def main(argv: Sequence[str] | None = None) -> int:
    import tyro

    from hmer_data.dagger.loop import DaggerConfig, DaggerError, run_dagger
    from hmer_data.dataset_io import DatasetError

    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    logging.getLogger("lerobot.utils.import_utils").setLevel(logging.ERROR)
    args = list(sys.argv[1:] if argv is None else argv)
    try:
        cfg = tyro.cli(DaggerConfig, args=args, prog=PROG)
        rows = run_dagger(cfg)
    except (DaggerError, DatasetError, FileNotFoundError, FileExistsError) as e:
        print(f"{PROG}: error: {(str(e).strip() or type(e).__name__).splitlines()[0]}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted; finished rounds are kept (rerun with --resume)", file=sys.stderr)
        return 130
    last = max(r["round"] for r in rows)
    for r in rows:
        if r["round"] in (0, last):
            print(f"{PROG}: round {r['round']} {r['task']}: {r['success_rate']:.0%} of {r['episodes']} tuning episodes")
    print(f"{PROG}: curve in {cfg.out}/curve.csv and curve.png; experts of round k in {cfg.out}/round-k")
    import json

    chosen = json.loads((cfg.out / "selected" / "selected.json").read_text())["rounds"]
    picks = ", ".join(f"{e} round {chosen[e]['round']}" for e in cfg.experts)
    print(f"{PROG}: best tuning round per expert ({picks}) in {cfg.out}/selected")
    return 0


if __name__ == "__main__":
    sys.exit(main())
