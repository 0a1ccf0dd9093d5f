"""argparse ``type=`` validators shared by the ``sirf`` commands.

Every option is checked when the command line is parsed, before any file is read: a bad
value ends the command with one line, ``sirf CMD: error: argument --opt: <problem>``, and
exit status 2 (see :class:`OneLineParser`). Each factory returns a callable for ``type=``.
"""

from __future__ import annotations

import argparse
import math
import re
from typing import Callable, NoReturn, Optional

#: the largest seed accepted (numpy's legacy generators take 32-bit seeds)
MAX_SEED = 2**32 - 1


class OneLineParser(argparse.ArgumentParser):
    """An ``ArgumentParser`` whose errors are one line on stderr (no usage block), exit 2."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message}\n")


def _integer(text: str) -> int:
    text = text.strip()
    if re.fullmatch(r"[+-]?\d+", text):
        return int(text)
    raise argparse.ArgumentTypeError(f"must be a whole number, got {text!r}")


def int_range(low: int, high: Optional[int] = None) -> Callable[[str], int]:
    """A whole number in ``low..high`` (``high`` None: no upper bound)."""

    def parse(text: str) -> int:
        value = _integer(text)
        if value < low or (high is not None and value > high):
            span = f"at least {low}" if high is None else f"in {low}..{high}"
            raise argparse.ArgumentTypeError(f"must be a whole number {span}, got {text!r}")
        return value

    parse.__name__ = "integer"
    return parse


def positive_int(text: str) -> int:
    """A whole number >= 1."""
    return int_range(1)(text)


def non_negative_int(text: str) -> int:
    """A whole number >= 0."""
    return int_range(0)(text)


def seed(text: str) -> int:
    """A seed: a whole number in 0..2**32-1."""
    return int_range(0, MAX_SEED)(text)


def float_range(
    low: float, high: float = math.inf, low_open: bool = False, high_open: bool = False
) -> Callable[[str], float]:
    """A finite number in the interval from ``low`` to ``high`` (open ends when asked)."""

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be a number, got {text!r}") from None
        if not math.isfinite(value):
            raise argparse.ArgumentTypeError(f"must be a finite number, got {text!r}")
        too_low = value <= low if low_open else value < low
        too_high = value >= high if high_open else value > high
        if too_low or too_high:
            raise argparse.ArgumentTypeError(f"must be {_interval(low, high, low_open, high_open)}, got {text!r}")
        return value

    parse.__name__ = "number"
    return parse


def _interval(low: float, high: float, low_open: bool, high_open: bool) -> str:
    if math.isinf(high):
        return f"{'>' if low_open else '>='} {low:g}"
    return f"in {'(' if low_open else '['}{low:g}, {high:g}{')' if high_open else ']'}"


def positive_float(text: str) -> float:
    """A finite number > 0."""
    return float_range(0.0, low_open=True)(text)


def non_negative_float(text: str) -> float:
    """A finite number >= 0."""
    return float_range(0.0)(text)


def radius_fraction(text: str) -> float:
    """An outer ring radius as a fraction of the geodesic diameter: in (0, 0.5]."""
    return float_range(0.0, 0.5, low_open=True)(text)


def comma_list(item: Callable[[str], float | int]) -> Callable[[str], list]:
    """A comma list of values, each checked by ``item``; at least one value."""

    def parse(text: str) -> list:
        parts = [t.strip() for t in text.split(",") if t.strip()]
        if not parts:
            raise argparse.ArgumentTypeError(f"must be a comma list of values, got {text!r}")
        values = []
        for part in parts:
            try:
                values.append(item(part))
            except argparse.ArgumentTypeError as exc:
                raise argparse.ArgumentTypeError(f"{part!r} in the list: {exc}") from None
        return values

    parse.__name__ = "list"
    return parse


_UNITS = {
    "": 1,
    "b": 1,
    "k": 10**3,
    "kb": 10**3,
    "m": 10**6,
    "mb": 10**6,
    "g": 10**9,
    "gb": 10**9,
    "t": 10**12,
    "tb": 10**12,
    "kib": 2**10,
    "mib": 2**20,
    "gib": 2**30,
    "tib": 2**40,
}


def memory_size(text: str) -> str:
    """A memory size like ``4GB``, ``512MiB`` or ``2e9`` (bytes), or ``auto``; returned as given.

    Dask parses it again; this only refuses what Dask would choke on, with one line.
    """
    if text.strip().lower() == "auto":
        return "auto"
    match = re.fullmatch(r"\s*([0-9]*\.?[0-9]+(?:[eE][+-]?[0-9]+)?)\s*([A-Za-z]*)\s*", text)
    if not match or match.group(2).lower() not in _UNITS:
        raise argparse.ArgumentTypeError(f"must be a memory size like 4GB, 512MiB or auto, got {text!r}")
    n_bytes = float(match.group(1)) * _UNITS[match.group(2).lower()]
    if not math.isfinite(n_bytes) or n_bytes < 1 or n_bytes > 2**60:
        raise argparse.ArgumentTypeError(f"must be a memory size between 1 byte and 1 EiB, got {text!r}")
    return text.strip()


SCHEDULER_SCHEMES = ("tcp", "tls", "ws", "wss")


def scheduler_address(text: str) -> str:
    """A Dask scheduler address ``tcp://HOST:PORT`` (or tls://, ws://, wss://)."""
    match = re.fullmatch(r"(\w+)://(\[[0-9a-fA-F:.]+\]|[A-Za-z0-9_.-]+):(\d+)/?", text.strip())
    if not match or match.group(1) not in SCHEDULER_SCHEMES:
        raise argparse.ArgumentTypeError(
            f"must look like tcp://HOST:PORT ({', '.join(SCHEDULER_SCHEMES)}), got {text!r}"
        )
    if not 1 <= int(match.group(3)) <= 65535:
        raise argparse.ArgumentTypeError(f"port {match.group(3)} is out of range 1..65535")
    return text.strip()


def check_reachable(address: str, timeout: float = 3.0) -> Optional[str]:
    """None when a TCP connection to the scheduler at ``address`` opens within ``timeout`` s,
    else the reason (one line)."""
    import socket

    match = re.fullmatch(r"\w+://\[?([^\]]+?)\]?:(\d+)/?", address)
    if not match:
        return "not an address"
    try:
        with socket.create_connection((match.group(1), int(match.group(2))), timeout=timeout):
            return None
    except OSError as exc:
        return exc.strerror or str(exc) or type(exc).__name__
