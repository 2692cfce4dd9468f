"""Command line of ``hmer-collect``: collect (default), ``render`` and ``push``.

    hmer-collect --out=DIR --trajectories=N --workers=W --seed=S [--planner=fsm|sequential]
                 [--keep-failures] [--full-images] [--shard-size=K] [--resume] [--backend=local|ray]
    hmer-collect render --run=DIR [--name=full_images] [--height=84 --width=84] [--camera=fork_cam]
    hmer-collect push --run=DIR --namespace=USER [--datasets nav pick place full]
    hmer-collect env-state --run=DIR --out=DIR [--datasets nav pick place]
    hmer-collect verify --run=DIR [--resimulate=3] [--no-checksums]
    hmer-collect manifest --run=DIR [--force]

Bad input gets a one-line error and exit status 2; a failed collection exits 1 and keeps its
committed shards for ``--resume``; ``verify`` exits 1 when any of its checks fails.
"""

from __future__ import annotations

import logging
import sys
from collections.abc import Sequence

from hmer_data.collect.config import CollectConfig, CollectError, ConfigError, EnvStateConfig, PushConfig, RenderConfig

PROG = "hmer-collect"


def _first_line(e: BaseException) -> str:
    text = str(e).strip() or type(e).__name__
    return text.splitlines()[0]


def main(argv: Sequence[str] | None = None) -> int:
    import tyro

    args = list(sys.argv[1:] if argv is None else argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    # LeRobot warns at import that torchcodec cannot load; these datasets store images as PNG (or
    # video decoded with pyav), so the warning is noise here.
    logging.getLogger("lerobot.utils.import_utils").setLevel(logging.ERROR)
    try:
        if args and args[0] == "render":
            from hmer_data.collect.render import render

            rcfg = tyro.cli(RenderConfig, args=args[1:], prog=f"{PROG} render")
            print(f"{PROG}: wrote {render(rcfg)}")
        elif args and args[0] == "env-state":
            from hmer_data.collect.env_state import add_environment_state_run

            ecfg = tyro.cli(EnvStateConfig, args=args[1:], prog=f"{PROG} env-state")
            print(f"{PROG}: wrote {', '.join(str(p) for p in add_environment_state_run(ecfg))}")
        elif args and args[0] == "verify":
            from hmer_data.collect.verify import VerifyConfig, verify

            vcfg = tyro.cli(VerifyConfig, args=args[1:], prog=f"{PROG} verify")
            checks = verify(vcfg, report=lambda c: print(c.line(), flush=True))
            failed = [c.name for c in checks if not c.ok]
            print(f"{PROG} verify: {len(checks) - len(failed)} of {len(checks)} checks passed" + (f"; failed: {', '.join(failed)}" if failed else ""))
            return 1 if failed else 0
        elif args and args[0] == "manifest":
            from hmer_data.collect.manifest import MANIFEST, write_manifest
            from hmer_data.collect.verify import ManifestConfig

            mcfg = tyro.cli(ManifestConfig, args=args[1:], prog=f"{PROG} manifest")
            if (mcfg.run / MANIFEST).exists() and not mcfg.force:
                raise ConfigError(f"{mcfg.run / MANIFEST} exists; --force replaces it")
            if not mcfg.run.is_dir():
                raise ConfigError(f"--run {mcfg.run} is not a folder")
            print(f"{PROG}: wrote {write_manifest(mcfg.run)}")
        elif args and args[0] == "push":
            from hmer_data.collect.push import push

            pcfg = tyro.cli(PushConfig, args=args[1:], prog=f"{PROG} push")
            try:
                pushed = push(pcfg)
            except ConfigError:
                raise
            except Exception as e:  # network, authentication or permission: the Hub's own message
                raise CollectError(f"push failed: {type(e).__name__}: {_first_line(e)}") from e
            print(f"{PROG}: pushed {', '.join(pushed)}")
        else:
            from hmer_data.collect.run import collect

            cfg = tyro.cli(CollectConfig, args=args[1:] if args and args[0] == "run" else args, prog=PROG)
            s = collect(cfg)
            print(
                f"{PROG}: {s['trajectories_kept']} trajectories ({s['successes']} successes of {s['seeds_used']} seeds "
                f"[{s['seed_range'][0]}, {s['seed_range'][1]}), success rate {s['success_rate']:.1%}) in {cfg.out}/"
                "{nav,pick,place,full}"
            )
    except ConfigError as e:
        print(f"{PROG}: error: {_first_line(e)}", file=sys.stderr)
        return 2
    except CollectError as e:
        print(f"{PROG}: error: {_first_line(e)}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted; committed shards are kept (rerun with --resume)", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
