"""``hmer-train-bc``: behavioural cloning of one expert on an hmer-collect run.

    hmer-train-bc --dataset=RUN_DIR --expert={nav,pick,place,flat} --out=DIR [--epochs=50] [--lr=1e-3]

Bad input (a dataset lacking the expert's features, a non-empty --out) gets a one-line error and
exit status 2.
"""

from __future__ import annotations

import logging
import sys
from collections.abc import Sequence

PROG = "hmer-train-bc"


def main(argv: Sequence[str] | None = None) -> int:
    import tyro

    from hmer_data.dataset_io import DatasetError
    from hmer_data.train.bc import BCConfig, train

    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    args = list(sys.argv[1:] if argv is None else argv)
    try:
        cfg = tyro.cli(BCConfig, args=args, prog=PROG)
        s = train(cfg)
    except (DatasetError, FileNotFoundError, FileExistsError) as e:
        print(f"{PROG}: error: {(str(e).strip() or type(e).__name__).splitlines()[0]}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted; checkpoints saved so far are kept", file=sys.stderr)
        return 130
    b = s["deployed"]
    print(
        f"{PROG}: {s['expert']} on {s['train_frames']} train / {s['val_frames']} val frames, {s['epochs']} epochs in {s['train_s']:.0f} s; "
        f"deployed epoch {s['deployed_epoch']} ({s['deploy']}; lowest val_score at epoch {s['best_epoch']}): val action MSE {b.get('val_mse', float('nan')):.4f} "
        f"(constant predictor {b.get('val_mse_const', float('nan')):.4f}) -> {cfg.out}/deployed"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
