"""What every command's ``main`` shares: quiet logging, tyro parsing, sub-commands, our errors as one line.

    def main(argv=None) -> int:
        return run_command(PROG, argv, lambda args: report(run(parse(Config, args, PROG))), errors=(ConfigError,))

``run_command`` runs the body on the arguments; an error of ``errors`` (a user's mistake: bad input, a
missing file, an output folder in use) prints ``PROG: error: <its first line>`` on stderr and
exits 2, one of ``failures`` (the work itself failed) exits 1, Ctrl-C exits 130 with ``interrupted``.
``sub_command`` hands ``PROG NAME ...`` to the module that serves ``NAME``, importing only it.
Standard library and tyro only.
"""

from __future__ import annotations

import importlib
import logging
import sys
from collections.abc import Callable, Mapping, Sequence
from typing import Any

USER_ERRORS: tuple[type[BaseException], ...] = (ValueError, FileNotFoundError, FileExistsError)
"""What every command reports as a user's mistake (configs validate in ``__post_init__`` with ``ValueError``)."""


def first_line(e: BaseException) -> str:
    """The first line of an error's message (its type's name if it has none)."""
    return (str(e).strip() or type(e).__name__).splitlines()[0]


def parse[T](config: type[T], args: Sequence[str], prog: str) -> T:
    """``args`` parsed into ``config`` by tyro, its ``--help`` under the name ``prog``."""
    import tyro

    return tyro.cli(config, args=list(args), prog=prog)


def quiet_logging(level: int = logging.WARNING) -> None:
    """Our loggers at ``level``; LeRobot's import-time notice that torchcodec cannot load silenced.

    The datasets store images as PNG (or video decoded with pyav), so that notice is noise here.
    """
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s")
    logging.getLogger("lerobot.utils.import_utils").setLevel(logging.ERROR)


def run_command(
    prog: str,
    argv: Sequence[str] | None,
    body: Callable[[list[str]], Any],
    errors: tuple[type[BaseException], ...] = (),
    failures: tuple[type[BaseException], ...] = (),
    interrupted: str | None = None,
    log_level: int = logging.WARNING,
) -> int:
    """The exit status ``body(args)`` returns (0 if it returns anything but an int); ``args`` is ``argv``, or ``sys.argv[1:]``.

    ``errors`` (besides ``USER_ERRORS``) exit 2 and ``failures`` exit 1, each with one line on stderr;
    Ctrl-C exits 130 with ``interrupted`` (what is kept, how to continue) if given, else as Python does.
    """
    args = list(sys.argv[1:] if argv is None else argv)
    quiet_logging(log_level)
    try:
        status = body(args)
    except (*USER_ERRORS, *errors) as e:
        print(f"{prog}: error: {first_line(e)}", file=sys.stderr)
        return 2
    except failures as e:
        print(f"{prog}: error: {first_line(e)}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        if interrupted is None:
            raise
        print(f"{prog}: {interrupted}", file=sys.stderr)
        return 130
    return status if isinstance(status, int) and not isinstance(status, bool) else 0


def sub_command(args: Sequence[str], commands: Mapping[str, str]) -> int | None:
    """Run ``args[0]``'s sub-command, ``commands[name]`` the module whose ``main(argv)`` serves it; None if ``args[0]`` is none."""
    if not args or args[0] not in commands:
        return None
    main: Callable[[list[str]], Any] = importlib.import_module(commands[args[0]]).main
    return main(list(args[1:]))
