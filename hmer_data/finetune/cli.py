"""``hmer-finetune``: PPO fine-tuning of the experts (``hmer_data.finetune.run``).

Bad input (missing checkpoints, a non-empty --out, experts that never act in --tasks) gets a
one-line error and exit status 2.
"""

from __future__ import annotations

import logging
import sys
from collections.abc import Sequence

PROG = "hmer-finetune"


def main(argv: Sequence[str] | None = None) -> int:
    import tyro

    from hmer_data.finetune.run import FinetuneConfig, FinetuneError, finetune

    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    args = list(sys.argv[1:] if argv is None else argv)
    try:
        cfg = tyro.cli(FinetuneConfig, args=args, prog=PROG)
        s = finetune(cfg)
    except (FinetuneError, FileNotFoundError, FileExistsError) as e:
        print(f"{PROG}: error: {(str(e).strip() or type(e).__name__).splitlines()[0]}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted; --resume continues from the last evaluation", file=sys.stderr)
        return 130
    last = s["evals"][-1] if s["evals"] else {}
    shown = ", ".join(
        f"{k} {100 * v:.0f}%"
        for k, v in last.items()
        if k not in ("step", "update") and not k.endswith(("_collision", "_return", "_placement_cm"))
    )
    print(
        f"{PROG}: {s['steps']} environment steps, {s['updates']} updates in {s['train_s']:.0f} s; last evaluation (tuning seeds): {shown} -> {s['out']}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
