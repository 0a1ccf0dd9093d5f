"""The ``sirf`` command line: one sub-module per command.

Each module in :data:`COMMANDS` defines ``add_parser(subparsers)`` (returning its
``argparse`` parser) and ``run(args) -> int``. Options are validated when parsed
(``type=`` validators of :mod:`sirf_viewer.cli._validate`). Errors the user can fix
are raised as :class:`CliError` or as one of the engine's input errors (the
``ValueError`` subclasses it defines: ``MeshError``, ``DictionaryError``, ...) and
printed as one line on stderr, ``sirf CMD: error: <file or option>: <problem>``, with
exit status 2.
"""

from __future__ import annotations

import argparse
import importlib
import sys
import warnings
from typing import Sequence

COMMANDS = ("describe", "learn", "match", "eval", "sweep", "batch", "retrieve", "render")


class CliError(Exception):
    """A problem with the user's input: printed as one line, exit status 2."""


def build_parser() -> argparse.ArgumentParser:
    from ._validate import OneLineParser

    parser = OneLineParser(prog="sirf", description="Shift-Invariant Ring Feature (SI-RF) for 3D shapes")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=OneLineParser)
    sub.required = True
    for name in COMMANDS:   # a command module that fails to import is a bug: let it raise
        module = importlib.import_module(f"sirf_viewer.cli.{name}")
        module.add_parser(sub).set_defaults(_run=module.run)
    return parser


def _is_input_error(exc: BaseException) -> bool:
    """An error the engine raises about its input (its own ``ValueError`` classes)."""
    return isinstance(exc, ValueError) and type(exc).__module__.startswith("sirf_viewer.")


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:      # --help, or a bad option (one line already printed)
        return exc.code if isinstance(exc.code, int) else 2
    from sirf_viewer.engine.parallel import pool

    pool.use_processes_by_default()   # the console script's main module is import-safe

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("default")
            return int(args._run(args) or 0)
    except (CliError, FileNotFoundError) as exc:
        return _one_line(args.command, exc)
    except ValueError as exc:
        if not _is_input_error(exc):
            raise
        return _one_line(args.command, exc)
    except MemoryError:
        return _one_line(args.command, CliError("out of memory (the options ask for more than this machine "
                                                "has; see docs/reliability.md)"))
    except KeyboardInterrupt:
        print(f"sirf {args.command}: interrupted", file=sys.stderr)
        return 130


def _one_line(command: str, exc: BaseException) -> int:
    text = " ".join(str(exc).split()) or type(exc).__name__
    print(f"sirf {command}: error: {text}", file=sys.stderr)
    return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
