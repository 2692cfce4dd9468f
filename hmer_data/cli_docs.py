"""The command-line reference (``docs/cli.md``), written from every command's own ``--help``.

    python -m hmer_data.cli_docs            # rewrite docs/cli.md
    python -m hmer_data.cli_docs --check    # exit 1 if docs/cli.md differs from the commands' --help

``COMMANDS`` lists every command line of the project with the config dataclass its ``main()`` hands
to ``tyro.cli``. ``parse_command`` parses one typed command line with that parser and returns the
config it would run with, without running anything (``tests/test_docs.py`` parses every command
in the docs that way, so an unknown flag or a wrong value in them fails a test).
"""

from __future__ import annotations

import contextlib
import importlib
import io
import os
import re
import shlex
import sys
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import tyro

HELP_COLUMNS = 100
"""Width of the rendered help (tyro wraps to ``COLUMNS``); fixed so that docs/cli.md does not depend on the terminal."""
DEFAULT_OUT = Path("docs/cli.md")
"""Relative to the repository root, where the command is run."""


@dataclass(frozen=True)
class Command:
    """One command line: what is typed, and the config dataclass its ``main()`` parses."""

    name: str
    """As typed, e.g. ``hmer-collect render`` or ``hmer-eval subtasks``."""
    module: str
    """The module holding the config dataclass."""
    config: str
    """The config dataclass's name."""
    main_module: str
    """The module whose ``main()`` parses it (a console script's target or the ``-m`` module)."""
    summary: str
    """One line for the reference's index."""


COMMANDS: tuple[Command, ...] = (
    Command("hmer-demo", "hmer_data.demo", "DemoConfig", "hmer_data.demo", "the end-to-end demo on a small default (`make demo`)"),
    Command(
        "hmer-collect",
        "hmer_data.collect.config",
        "CollectConfig",
        "hmer_data.collect.cli",
        "demonstrations by the rule-based demonstrator as LeRobot datasets",
    ),
    Command(
        "hmer-collect render",
        "hmer_data.collect.config",
        "RenderConfig",
        "hmer_data.collect.cli",
        "re-simulate a run's `full` dataset with the fork camera",
    ),
    Command(
        "hmer-collect env-state",
        "hmer_data.collect.config",
        "EnvStateConfig",
        "hmer_data.collect.cli",
        "add `observation.environment_state` to an older run's phase datasets",
    ),
    Command(
        "hmer-collect verify",
        "hmer_data.collect.verify",
        "VerifyConfig",
        "hmer_data.collect.cli",
        "check a run, or a copy of one, against its record: counts, stats, checksums, re-simulation",
    ),
    Command(
        "hmer-collect manifest",
        "hmer_data.collect.verify",
        "ManifestConfig",
        "hmer_data.collect.cli",
        "write a run's SHA256SUMS (runs collected before it was written)",
    ),
    Command("hmer-collect push", "hmer_data.collect.config", "PushConfig", "hmer_data.collect.cli", "upload a run's datasets to the Hub"),
    Command(
        "hmer-collect contract",
        "hmer_data.planner.contract",
        "ContractConfig",
        "hmer_data.planner.contract",
        "replay a run's phase datasets through `demonstrator_action`",
    ),
    Command("hmer-train-bc", "hmer_data.train.bc", "BCConfig", "hmer_data.train.cli", "behavioural cloning of one expert"),
    Command(
        "hmer-dagger",
        "hmer_data.dagger.loop",
        "DaggerConfig",
        "hmer_data.dagger.cli",
        "DAgger rounds: the learners act, the demonstrator labels, BC retrains",
    ),
    Command(
        "hmer-dagger curve",
        "hmer_data.dagger.curve",
        "CurveConfig",
        "hmer_data.dagger.curve",
        "every DAgger round of one or more runs on more seeds; a selection on tuning seeds",
    ),
    Command("hmer-finetune", "hmer_data.finetune.run", "FinetuneConfig", "hmer_data.finetune.cli", "PPO on the experts (HMER, HRL)"),
    Command(
        "hmer-finetune compare",
        "hmer_data.finetune.compare",
        "CompareConfig",
        "hmer_data.finetune.compare",
        "several hmer-finetune runs' curves on one figure",
    ),
    Command("hmer-eval", "hmer_data.eval.cli", "EvalConfig", "hmer_data.eval.cli", "methods on seeded scenarios: Table II"),
    Command(
        "hmer-eval subtasks",
        "hmer_data.eval.subtasks",
        "SubtaskConfig",
        "hmer_data.eval.subtasks",
        "each expert alone on its sub-task resets",
    ),
    Command(
        "hmer-eval pair",
        "hmer_data.eval.pair",
        "PairConfig",
        "hmer_data.eval.pair",
        "two evaluations of the same scenarios, paired (exact McNemar)",
    ),
    Command(
        "hmer-eval robustness",
        "hmer_data.eval.robustness",
        "RobustnessConfig",
        "hmer_data.eval.robustness",
        "methods across perturbation axes and levels, on the same scenarios",
    ),
    Command("hmer-viz", "hmer_data.viz.cli", "VizConfig", "hmer_data.viz.cli", "replay a dataset episode in Rerun"),
    Command(
        "hmer-viz snapshot",
        "hmer_data.viz.snapshot",
        "SnapshotConfig",
        "hmer_data.viz.snapshot",
        "draw one frame of a Rerun recording with matplotlib",
    ),
    Command("python -m hmer_data.cli_docs", "hmer_data.cli_docs", "CliDocsConfig", "hmer_data.cli_docs", "write or check this reference"),
)
BY_NAME = {c.name: c for c in COMMANDS}
SUBCOMMANDS = {
    "hmer-collect": ("render", "env-state", "verify", "manifest", "push", "contract"),
    "hmer-eval": ("subtasks", "pair", "robustness"),
    "hmer-dagger": ("curve",),
    "hmer-finetune": ("compare",),
    "hmer-viz": ("snapshot",),
}
"""First arguments that select another parser (each command's ``main``); ``hmer-collect run`` is the collection itself."""
MODULE_COMMANDS = {
    "python -m hmer_data.eval.subtasks": "hmer-eval subtasks",
    "python -m hmer_data.eval.pair": "hmer-eval pair",
    "python -m hmer_data.eval.robustness": "hmer-eval robustness",
    "python -m hmer_data.dagger.curve": "hmer-dagger curve",
    "python -m hmer_data.finetune.compare": "hmer-finetune compare",
    "python -m hmer_data.planner.contract": "hmer-collect contract",
    "python -m hmer_data.viz.snapshot": "hmer-viz snapshot",
}
"""The older ``python -m`` form of each sub-command, still served (the docs' recorded commands use it)."""


class CommandError(ValueError):
    """A command line the project's parsers reject (or one that is not the project's)."""


def config_class(command: Command) -> type:
    return getattr(importlib.import_module(command.module), command.config)


@contextlib.contextmanager
def _columns(n: int) -> Iterator[None]:
    old = os.environ.get("COLUMNS")
    os.environ["COLUMNS"] = str(n)
    try:
        yield
    finally:
        if old is None:
            del os.environ["COLUMNS"]
        else:
            os.environ["COLUMNS"] = old


_ANSI = re.compile(r"\x1b\[[0-9;]*[A-Za-z]")


def help_text(command: Command) -> str:
    """The command's ``--help`` as its parser prints it, at ``HELP_COLUMNS`` wide, trailing blanks removed."""
    out = io.StringIO()
    with _columns(HELP_COLUMNS), contextlib.redirect_stdout(out), contextlib.suppress(SystemExit):
        tyro.cli(config_class(command), args=["--help"], prog=command.name)
    lines = [_ANSI.sub("", line).rstrip() for line in out.getvalue().splitlines()]
    return "\n".join(lines).strip("\n") + "\n"


def _anchor(name: str) -> str:
    return re.sub(r"[^a-z0-9_ -]", "", name.lower()).replace(" ", "-")


MARKER = "<!-- Generated below this line from each command's --help by `python -m hmer_data.cli_docs`: edit only above it. -->"
"""Separates the hand-written part of docs/cli.md (kept as it is) from the generated part."""


def render_reference(head: str = "# Command-line reference\n\n") -> str:
    """docs/cli.md: ``head`` (the hand-written part), ``MARKER``, an index, then each command's ``--help``."""
    parts = [head.rstrip("\n"), "", MARKER, "", "## Options of every command", ""]
    parts += ["| command | what it does |", "|---|---|"]
    parts += [f"| [`{c.name}`](#{_anchor(c.name)}) | {c.summary} |" for c in COMMANDS]
    for c in COMMANDS:
        parts += ["", f"### {c.name}", "", "```text", help_text(c).rstrip("\n"), "```"]
    return "\n".join(parts) + "\n"


def hand_written_part(text: str) -> str:
    """What comes before ``MARKER`` in an existing docs/cli.md (the default head if there is no marker)."""
    return text.split(MARKER, 1)[0] if MARKER in text else "# Command-line reference\n\n"


def _resolve(argv: Sequence[str]) -> tuple[Command, list[str]]:
    """Which command ``argv`` (as typed, program first) runs, and the arguments its parser gets."""
    if not argv:
        raise CommandError("empty command")
    prog = Path(argv[0]).name
    rest = list(argv[1:])
    if re.fullmatch(r"python(3(\.\d+)?)?", prog):
        if len(rest) < 2 or rest[0] != "-m":
            raise CommandError(f"not a project command: {shlex.join(argv)}")
        prog, rest = f"python -m {rest[1]}", rest[2:]
        prog = MODULE_COMMANDS.get(prog, prog)
    if prog in SUBCOMMANDS:
        if rest and rest[0] in SUBCOMMANDS[prog]:
            prog, rest = f"{prog} {rest[0]}", rest[1:]
        elif prog == "hmer-collect" and rest and rest[0] == "run":
            rest = rest[1:]
    if prog not in BY_NAME:
        raise CommandError(f"not a project command: {prog}")
    return BY_NAME[prog], rest


@contextlib.contextmanager
def _checkpoints_anywhere() -> Iterator[None]:
    """Let a config name checkpoint folders that do not exist here.

    Configs look their checkpoints up in ``__post_init__`` with ``policies.learned.policy_dir`` (imported
    at call time); a command in the docs names folders of the machine it ran on.
    """
    from unittest import mock

    with mock.patch("hmer_data.policies.learned.policy_dir", lambda checkpoints, kind: Path(checkpoints)):
        yield


def parse_command(argv: Sequence[str], require_checkpoints: bool = False) -> tuple[Command, Any]:
    """Parse a typed command line (program first) as its ``main()`` would, and return the config, running nothing.

    Raises ``CommandError`` with the parser's message for an unknown command, an unknown flag, a
    missing required argument, a value of the wrong type, or a value the config itself rejects.
    The checkpoint folders a command names need not exist unless ``require_checkpoints``.
    """
    command, args = _resolve(argv)
    if "-h" in args or "--help" in args:
        raise CommandError(f"{command.name}: --help runs nothing to parse")
    err = io.StringIO()
    files = contextlib.nullcontext() if require_checkpoints else _checkpoints_anywhere()
    try:
        with files, contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
            cfg = tyro.cli(config_class(command), args=args, prog=command.name)
    except SystemExit as e:
        msg = " ".join(re.sub(r"-{4,}", " ", _ANSI.sub("", err.getvalue())).split())
        raise CommandError(f"{shlex.join(argv)}: {msg or f'exit {e.code}'}") from None
    except (ValueError, TypeError) as e:  # the config's own validation (__post_init__)
        raise CommandError(f"{shlex.join(argv)}: {e}") from None
    return command, cfg


@dataclass
class CliDocsConfig:
    """Write the generated part of docs/cli.md from every command's --help (the part above its marker is kept), or check it."""

    out: Path = DEFAULT_OUT
    """The reference to write (or check)."""
    check: bool = False
    """Write nothing; exit 1 if the file differs from what would be written."""


def main(argv: Sequence[str] | None = None) -> int:
    cfg = tyro.cli(CliDocsConfig, args=list(sys.argv[1:] if argv is None else argv), prog="python -m hmer_data.cli_docs")
    current = cfg.out.read_text() if cfg.out.exists() else ""
    text = render_reference(hand_written_part(current))
    if cfg.check:
        if current != text:
            print(f"{cfg.out} is out of date: run python -m hmer_data.cli_docs", file=sys.stderr)
            return 1
        print(f"{cfg.out} is up to date")
        return 0
    cfg.out.write_text(text)
    print(f"wrote {cfg.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
