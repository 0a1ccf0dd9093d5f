"""The ``sirf`` command line: one sub-module per command.

Each module in :data:`COMMANDS` defines ``add_parser(subparsers)`` (returning its
``argparse`` parser) and ``run(args) -> int``. Errors the user can fix are
raised as :class:`CliError` (or the engine's ``MeshError`` / ``DictionaryError``)
and printed as one line on stderr with exit status 2.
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
    parser = argparse.ArgumentParser(prog="sirf", description="Shift-Invariant Ring Feature (SI-RF) for 3D shapes")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name in COMMANDS:   # a command module that fails to import is a bug: let it raise
        module = importlib.import_module(f"sirf_viewer.cli.{name}")
        module.add_parser(sub).set_defaults(_run=module.run)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    from sirf_viewer.engine.parallel import pool
    from sirf_viewer.engine.geometry.mesh import MeshError

    pool.use_processes_by_default()   # the console script's main module is import-safe

    from sirf_viewer.engine.coding.dictionary_file import DictionaryError

    user_errors: tuple[type[BaseException], ...] = (CliError, MeshError, FileNotFoundError, DictionaryError)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("default")
            return int(args._run(args) or 0)
    except user_errors as exc:
        print(f"sirf {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"sirf {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
