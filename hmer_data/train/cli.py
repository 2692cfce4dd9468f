"""``hmer-train-bc``: behavioural cloning of one expert on an hmer-collect run.

    hmer-train-bc --dataset=RUN_DIR --expert={nav,pick,place,flat} --out=DIR [--epochs=50] [--lr=1e-3]

Bad input (a dataset lacking the expert's features, a non-empty --out) gets a one-line error and
exit status 2.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence

from hmer_data.command_line import parse, run_command

PROG = "hmer-train-bc"


def main(argv: Sequence[str] | None = None) -> int:
    from hmer_data.dataset_io import DatasetError

    return run_command(PROG, argv, _run, errors=(DatasetError,), interrupted="interrupted; checkpoints saved so far are kept")


def _run(args: list[str]) -> int:
    from hmer_data.train.bc import BCConfig, train

    cfg = parse(BCConfig, args, PROG)
    s = train(cfg)
    b = s["deployed"]
    print(
        f"{PROG}: {s['expert']} on {s['train_frames']} train / {s['val_frames']} val frames, {s['epochs']} epochs in {s['train_s']:.0f} s; "
        f"deployed epoch {s['deployed_epoch']} ({s['deploy']}; lowest val_score at epoch {s['best_epoch']}): val action MSE {b.get('val_mse', float('nan')):.4f} "
        f"(constant predictor {b.get('val_mse_const', float('nan')):.4f}) -> {cfg.out}/deployed"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
