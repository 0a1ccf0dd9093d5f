"""Helpers shared by CLI commands: output checks made before any computation, atomic outputs.

An output is checked when the command starts (:func:`check_output_file`,
:func:`check_output_folder`): it must not be an input, nor a directory where a file is
wanted, nor under a file, and its folder must accept a new file (a probe is created and
removed). Outputs are then written atomically (:func:`atomic_path`, :func:`atomic_folder`):
nothing partial is left at the target and no temporary file survives a failure. A write
that fails (no space, a file-size limit: EFBIG, permissions) becomes a :class:`CliError`
naming the output.
"""

from __future__ import annotations

import contextlib
import errno
import os
import shutil
import tempfile
from typing import Iterable, Iterator, Optional

from . import CliError


def current_umask() -> int:
    """The process's file-mode creation mask, read without changing it.

    Linux reports it in ``/proc/self/status`` (kernel >= 4.7). Elsewhere it is read by setting
    and restoring it once, which another thread could observe; that is done at most once per
    process (the mask is cached), at the first atomic write.
    """
    global _UMASK
    try:
        with open("/proc/self/status", encoding="ascii") as status:
            for line in status:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    if _UMASK is None:
        _UMASK = os.umask(0o022)
        os.umask(_UMASK)
    return _UMASK


_UMASK: Optional[int] = None


def _same_file(a: str, b: str) -> bool:
    try:
        return os.path.samefile(a, b)
    except OSError:
        return os.path.realpath(a) == os.path.realpath(b)


def _existing_parent(path: str) -> str:
    """The nearest ancestor of ``path`` that exists; CliError when it is not a folder."""
    parent = os.path.dirname(os.path.abspath(path))
    while not os.path.exists(parent):
        parent = os.path.dirname(parent)
    if not os.path.isdir(parent):
        raise CliError(f"{path}: cannot write here: {parent} is a file, not a folder")
    return parent


def _probe(folder: str, path: str) -> None:
    """Create and remove a file in ``folder`` (an existing folder); CliError when it fails."""
    try:
        fd, probe = tempfile.mkstemp(prefix=".tmp-probe-", dir=folder)
    except OSError as exc:
        raise CliError(f"{path}: cannot write in {folder} ({exc.strerror or exc})") from None
    os.close(fd)
    os.remove(probe)


def check_output_file(path: str, suffixes: Iterable[str] = (), inputs: Iterable[Optional[str]] = ()) -> None:
    """Refuse an output file that cannot be written, before anything is computed.

    Parameters
    ----------
    path : str
        The output file.
    suffixes : iterable of str
        Accepted suffixes (lower case, with the dot); empty: any.
    inputs : iterable of str or None
        Input files of the command; the output must be none of them.
    """
    path = os.fspath(path)
    suffixes = tuple(suffixes)
    if suffixes and not path.lower().endswith(suffixes):
        raise CliError(f"{path}: the output must be a {' or '.join(suffixes)} file")
    for source in inputs:
        if source and os.path.exists(source) and os.path.exists(path) and _same_file(source, path):
            raise CliError(f"{path}: the output is the input {source}; choose another output file")
    if os.path.isdir(path):
        raise CliError(f"{path}: is a folder; give a file name")
    if os.path.exists(path) and not os.access(path, os.W_OK):
        raise CliError(f"{path}: the file exists and is read-only")
    _probe(_existing_parent(path), path)


def check_output_folder(path: str, inputs: Iterable[Optional[str]] = ()) -> None:
    """Refuse an output folder that cannot be written, or that is an input file or folder."""
    path = os.fspath(path)
    for source in inputs:
        if source and os.path.exists(source) and os.path.exists(path) and _same_file(source, path):
            raise CliError(f"{path}: the output folder is the input {source}; choose another folder")
    if os.path.exists(path) and not os.path.isdir(path):
        raise CliError(f"{path}: is a file, not a folder")
    _probe(path if os.path.isdir(path) else _existing_parent(path), path)


#: errors of writing (not of a bug or a missing input) that become one line naming the output
WRITE_ERRNOS = {
    errno.EFBIG,
    errno.ENOSPC,
    errno.EDQUOT,
    errno.EROFS,
    errno.EACCES,
    errno.EPERM,
    errno.EIO,
    errno.ENOTDIR,
    errno.EISDIR,
    errno.ENAMETOOLONG,
}


def _write_error(path: str, exc: OSError) -> CliError:
    reason = exc.strerror or str(exc)
    if exc.errno == errno.EFBIG:
        reason = "file too large (the file-size limit, ulimit -f, was reached)"
    return CliError(f"{path}: cannot write the output ({reason})")


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[str]:
    """Yield a temporary path beside ``path``; rename it onto ``path`` only on success.

    Nothing partial is ever left at ``path``: on an exception the temporary file is removed.
    The temporary name keeps the suffix of ``path`` (numpy and matplotlib look at it).
    An ``OSError`` while writing (disk full, file-size limit, ...) becomes a :class:`CliError`.
    """
    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path))
    suffix = os.path.splitext(path)[1]
    try:
        os.makedirs(folder, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=suffix, dir=folder)
    except OSError as exc:
        raise _write_error(path, exc) from None
    os.close(fd)
    try:
        try:
            yield tmp
            os.chmod(tmp, 0o666 & ~current_umask())  # mkstemp makes 0600 files; outputs get the usual mode
            os.replace(tmp, path)
        except OSError as exc:
            if exc.errno not in WRITE_ERRNOS:
                raise
            raise _write_error(path, exc) from None
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


@contextlib.contextmanager
def atomic_folder(path: str | os.PathLike) -> Iterator[str]:
    """Yield a temporary folder beside ``path``; its files appear in ``path`` only on success.

    A new ``path`` is the temporary folder renamed (one atomic step). An existing folder
    keeps its other files: each report file is moved into it with an atomic rename. On any
    failure the temporary folder is removed and ``path`` is as it was.
    """
    path = os.path.abspath(os.fspath(path))
    parent = os.path.dirname(path)
    try:
        os.makedirs(parent, exist_ok=True)
        tmp = tempfile.mkdtemp(prefix=f".tmp-{os.path.basename(path)}-", dir=parent)
    except OSError as exc:
        raise _write_error(path, exc) from None
    try:
        try:
            yield tmp
            if not os.path.isdir(path):
                os.chmod(tmp, 0o777 & ~current_umask())
                os.rename(tmp, path)
            else:
                for name in sorted(os.listdir(tmp)):
                    os.replace(os.path.join(tmp, name), os.path.join(path, name))
        except OSError as exc:
            if exc.errno not in WRITE_ERRNOS:
                raise
            raise _write_error(path, exc) from None
    finally:
        if os.path.isdir(tmp):
            shutil.rmtree(tmp, ignore_errors=True)
