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
import os
import signal
import sys
import threading
import warnings
from typing import Sequence

COMMANDS = ("describe", "learn", "match", "eval", "sweep", "batch", "retrieve", "render")


class CliError(Exception):
    """A problem with the user's input: printed as one line, exit status 2."""


class Terminated(KeyboardInterrupt):
    """SIGTERM, handled like Ctrl-C (SIGINT): one line on stderr, exit status 143 (130 for SIGINT)."""


def _raise_terminated(signum, frame) -> None:
    raise Terminated()


def build_parser() -> argparse.ArgumentParser:
    from ._validate import OneLineParser

    parser = OneLineParser(prog="sirf", description="Shift-Invariant Ring Feature (SI-RF) for 3D shapes")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=OneLineParser)
    sub.required = True
    for name in COMMANDS:  # a command module that fails to import is a bug: let it raise
        module = importlib.import_module(f"sirf_viewer.cli.{name}")
        module.add_parser(sub).set_defaults(_run=module.run)
    return parser


def _is_input_error(exc: BaseException) -> bool:
    """An error the engine raises about its input (its own ``ValueError`` classes)."""
    return isinstance(exc, ValueError) and type(exc).__module__.startswith("sirf_viewer.")


def main(argv: Sequence[str] | None = None) -> int:
    """Run one ``sirf`` command; returns its exit status.

    SIGTERM is handled like SIGINT (one line, exit status 143 and 130; the commands' temporary
    files go with the exception that unwinds them). As the console script (``argv`` None) an
    interrupted command then exits at once, killing its worker processes, instead of waiting
    for threads that finish work nobody wants.
    """
    in_main_thread = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGTERM, _raise_terminated) if in_main_thread else None
    try:
        status = _main(argv)
    except KeyboardInterrupt as exc:  # outside the command's own handling (imports, parsing)
        status = _interrupted(sys.argv[1] if argv is None and len(sys.argv) > 1 else "", type(exc), argv)
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
    return status


def _interrupted(command: str, exc_type: type, argv: Sequence[str] | None) -> int:
    """Print the interrupt line; exit at once as the console script, else return the status."""
    terminated = issubclass(exc_type, Terminated)
    status = 143 if terminated else 130
    print(f"sirf {command}: {'terminated' if terminated else 'interrupted'}", file=sys.stderr, flush=True)
    if argv is None:
        from sirf_viewer.engine.parallel import pool

        _silence_stderr()  # threads still running may warn while they die: the line above is the last
        pool.kill_pool()
        _release_process_resources()
        sys.stdout.flush()
        os._exit(status)
    return status


def _silence_stderr() -> None:
    try:
        sys.stderr.flush()
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, 2)
    except OSError:
        pass


def _release_process_resources() -> None:
    """What a normal exit would do for multiprocessing (join the killed workers, release their
    semaphores), so the resource tracker has nothing to warn about."""
    import multiprocessing.util

    try:
        multiprocessing.util._exit_function()
    except Exception:  # noqa: BLE001 - best effort on the way out
        pass


def _main(argv: Sequence[str] | None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # --help, or a bad option (one line already printed)
        return exc.code if isinstance(exc.code, int) else 2
    from sirf_viewer.engine.parallel import pool
    from sirf_viewer.engine.parallel.threads import limit_malloc_arenas

    pool.use_processes_by_default()  # the console script's main module is import-safe
    limit_malloc_arenas()  # before any thread: memory freed in one thread's arena stays there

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
        return _one_line(
            args.command,
            CliError("out of memory (the options ask for more than this machine has; see docs/reliability.md)"),
        )
    except KeyboardInterrupt as exc:
        return _interrupted(args.command, type(exc), argv)


def _one_line(command: str, exc: BaseException) -> int:
    text = " ".join(str(exc).split()) or type(exc).__name__
    print(f"sirf {command}: error: {text}", file=sys.stderr)
    return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
