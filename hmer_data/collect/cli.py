"""Command line of ``hmer-collect``: collect (default), ``render``, ``push`` and the run checks.

    hmer-collect --out=DIR --trajectories=N --workers=W --seed=S [--planner=fsm|sequential]
                 [--keep-failures] [--full-images] [--shard-size=K] [--resume] [--backend=local|ray]
    hmer-collect render --run=DIR [--name=full_images] [--height=84 --width=84] [--camera=fork_cam]
    hmer-collect push --run=DIR --namespace=USER [--datasets nav pick place full]
    hmer-collect env-state --run=DIR --out=DIR [--datasets nav pick place]
    hmer-collect verify --run=DIR [--resimulate=3] [--no-checksums]
    hmer-collect status --run=DIR
    hmer-collect manifest --run=DIR [--force]
    hmer-collect contract --run=DIR [--out=FILE.json]

Bad input gets a one-line error and exit status 2; a failed collection exits 1 and keeps its
committed shards for ``--resume``; ``verify`` exits 1 when any of its checks fails.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence

from hmer_data.collect.config import CollectConfig, CollectError, ConfigError, EnvStateConfig, PushConfig, RenderConfig
from hmer_data.command_line import first_line, parse, run_command, sub_command

PROG = "hmer-collect"


SUBCOMMANDS = {"contract": "hmer_data.planner.contract"}
"""``hmer-collect NAME ...`` served by another module's ``main`` (the others are served here)."""


def main(argv: Sequence[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    status = sub_command(args, SUBCOMMANDS)
    if status is not None:
        return status
    return run_command(
        PROG,
        args,
        _run,
        errors=(ConfigError,),
        failures=(CollectError,),
        interrupted="interrupted; committed shards are kept (rerun with --resume)",
    )


def _run(args: list[str]) -> int:  # noqa: C901 - one branch per sub-command
    if args and args[0] == "render":
        from hmer_data.collect.render import render

        print(f"{PROG}: wrote {render(parse(RenderConfig, args[1:], f'{PROG} render'))}")
    elif args and args[0] == "env-state":
        from hmer_data.collect.env_state import add_environment_state_run

        ecfg = parse(EnvStateConfig, args[1:], f"{PROG} env-state")
        print(f"{PROG}: wrote {', '.join(str(p) for p in add_environment_state_run(ecfg))}")
    elif args and args[0] == "verify":
        from hmer_data.collect.verify import VerifyConfig, verify

        checks = verify(parse(VerifyConfig, args[1:], f"{PROG} verify"), report=lambda c: print(c.line(), flush=True))
        failed = [c.name for c in checks if not c.ok]
        print(
            f"{PROG} verify: {len(checks) - len(failed)} of {len(checks)} checks passed"
            + (f"; failed: {', '.join(failed)}" if failed else "")
        )
        return 1 if failed else 0
    elif args and args[0] == "status":
        from hmer_data.collect.status import StatusConfig, status_lines

        for line in status_lines(parse(StatusConfig, args[1:], f"{PROG} status")):
            print(line)
    elif args and args[0] == "manifest":
        from hmer_data.collect.manifest import MANIFEST, write_manifest
        from hmer_data.collect.verify import ManifestConfig

        mcfg = parse(ManifestConfig, args[1:], f"{PROG} manifest")
        if (mcfg.run / MANIFEST).exists() and not mcfg.force:
            raise ConfigError(f"{mcfg.run / MANIFEST} exists; --force replaces it")
        if not mcfg.run.is_dir():
            raise ConfigError(f"--run {mcfg.run} is not a folder")
        print(f"{PROG}: wrote {write_manifest(mcfg.run)}")
    elif args and args[0] == "push":
        from hmer_data.collect.push import dry_run_folder, push

        pcfg = parse(PushConfig, args[1:], f"{PROG} push")
        try:
            pushed = push(pcfg)
        except ConfigError:
            raise
        except Exception as e:  # network, authentication or permission: the Hub's own message
            raise CollectError(f"push failed: {type(e).__name__}: {first_line(e)}") from e
        if pcfg.dry_run:  # nothing left the machine: say where the would-be upload is
            print(
                f"{PROG}: dry run, nothing uploaded: wrote what a push of {', '.join(pushed)} would upload "
                f"to {dry_run_folder(pcfg)}/ (upload.json lists it)"
            )
        else:
            print(f"{PROG}: pushed {', '.join(pushed)}")
    else:
        from hmer_data.collect.run import collect

        cfg = parse(CollectConfig, args[1:] if args and args[0] == "run" else args, PROG)
        s = collect(cfg)
        print(
            f"{PROG}: {s['trajectories_kept']} trajectories ({s['successes']} successes of {s['seeds_used']} seeds "
            f"[{s['seed_range'][0]}, {s['seed_range'][1]}), success rate {s['success_rate']:.1%}) in {cfg.out}/"
            "{nav,pick,place,full}"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
