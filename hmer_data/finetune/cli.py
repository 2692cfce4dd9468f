"""``hmer-finetune``: PPO fine-tuning of the experts (``hmer_data.finetune.run``).

    hmer-finetune --checkpoints BC_DIR --out DIR [--experts nav pick place] [--tasks ...]
    hmer-finetune compare --runs FT_A FT_B --labels A B --out curves.png    # several runs' curves on one figure

Bad input (missing checkpoints, a non-empty --out, experts that never act in --tasks) gets a
one-line error and exit status 2.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence

from hmer_data.command_line import parse, run_command, sub_command

PROG = "hmer-finetune"


SUBCOMMANDS = {"compare": "hmer_data.finetune.compare"}
"""``hmer-finetune NAME ...``: the module whose ``main`` serves each sub-command."""


def main(argv: Sequence[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    status = sub_command(args, SUBCOMMANDS)
    if status is not None:
        return status
    from hmer_data.finetune.run import FinetuneError

    return run_command(PROG, args, _run, errors=(FinetuneError,), interrupted="interrupted; --resume continues from the last evaluation")


def _run(args: list[str]) -> int:
    from hmer_data.finetune.run import FinetuneConfig, finetune

    cfg = parse(FinetuneConfig, args, PROG)
    s = finetune(cfg)
    last = s["evals"][-1] if s["evals"] else {}
    shown = ", ".join(
        f"{k} {100 * v:.0f}%"
        for k, v in last.items()
        if k not in ("step", "update") and not k.endswith(("_collision", "_return", "_placement_cm", "_cycle_time_s"))
    )
    print(
        f"{PROG}: {s['steps']} environment steps, {s['updates']} updates in {s['train_s']:.0f} s; last evaluation (tuning seeds): {shown} -> {s['out']}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
