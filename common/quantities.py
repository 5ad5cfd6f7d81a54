"""Command-line quantities: durations (``20ms``), bit rates (``2Mbit``), ``HOST:PORT``.

Every parser raises :class:`common.errors.ConfigError` (a ``ValueError`` too,
so argparse ``type=`` functions can use it) with a message naming the text.
Units follow tc(8): rates in bits per second with decimal prefixes
(``kbit`` = 1000 bit/s, ``Mbit``, ``Gbit``; ``bps`` is *bytes* per second as
in tc, and ``kbps``, ``Mbps`` likewise), durations in ``s``, ``ms``, ``us``.
"""

from __future__ import annotations

import argparse
import math
import re

from sgi.errors import ConfigError

_NUMBER = r"([0-9]*\.?[0-9]+(?:[eE][-+]?[0-9]+)?)"

_DURATION_UNITS = {
    "": 1.0,
    "s": 1.0,
    "sec": 1.0,
    "ms": 1e-3,
    "msec": 1e-3,
    "us": 1e-6,
    "usec": 1e-6,
}
_DURATION_RE = re.compile(r"^\s*" + _NUMBER + r"\s*([a-z]*)\s*$")

# Bits per second per unit; tc's "bps" family is bytes per second.
_RATE_UNITS = {
    "": 1.0,
    "bit": 1.0,
    "kbit": 1e3,
    "mbit": 1e6,
    "gbit": 1e9,
    "bps": 8.0,
    "kbps": 8e3,
    "mbps": 8e6,
    "gbps": 8e9,
}
_RATE_RE = re.compile(r"^\s*" + _NUMBER + r"\s*([a-zA-Z]*)\s*$")


def parse_duration(text: str) -> float:
    """Seconds in ``"20ms"``, ``"1.5s"``, ``"250us"`` or a bare number of seconds."""
    match = _DURATION_RE.match(str(text).lower())
    if match is None or match.group(2) not in _DURATION_UNITS:
        raise ConfigError(f"not a duration: {text!r} (examples: 20ms, 1.5s, 250us)")
    value = float(match.group(1)) * _DURATION_UNITS[match.group(2)]
    if not math.isfinite(value):
        raise ConfigError(f"duration {text!r} is not finite")
    return value


def parse_link_duration(text: str) -> float:
    """Seconds in a link's delay or jitter, which needs its unit: ``"20ms"``, ``"250us"``.

    A bare number other than 0 is refused: tc reads ``delay 20`` as 20
    microseconds, and :func:`parse_duration` as 20 seconds, so either reading
    would surprise.
    """
    match = _DURATION_RE.match(str(text).lower())
    if match is not None and match.group(2) == "" and float(match.group(1)) != 0.0:
        number = match.group(1)
        raise ConfigError(
            f"a link delay needs its unit: {text!r} is {number}us to tc, {number}s elsewhere "
            "(examples: 20ms, 250us, 0.1s)"
        )
    return parse_duration(text)


def parse_rate(text: str) -> float:
    """Bits per second in ``"2Mbit"``, ``"500kbit"``, ``"1Mbps"`` (bytes) or a bare number."""
    match = _RATE_RE.match(str(text))
    unit = match.group(2).lower() if match else None
    if match is None or unit not in _RATE_UNITS:
        raise ConfigError(f"not a bit rate: {text!r} (examples: 2Mbit, 500kbit, 1Mbps)")
    value = float(match.group(1)) * _RATE_UNITS[unit]
    if not (math.isfinite(value) and value > 0.0):
        raise ConfigError(f"bit rate {text!r} must be positive and finite")
    return value


def parse_host_port(text: str) -> tuple[str, int]:
    """``("127.0.0.1", 9000)`` from ``"127.0.0.1:9000"``; IPv6 as ``"[::1]:9000"``."""
    text = str(text).strip()
    if text.startswith("["):
        host, sep, port = text[1:].partition("]:")
    else:
        host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 <= int(port) <= 65535:
        raise ConfigError(f"not HOST:PORT: {text!r} (examples: 127.0.0.1:9000, [::1]:9000)")
    return host, int(port)


#: URL schemes of a Dask scheduler's address.
SCHEDULER_SCHEMES = ("tcp", "tls")


def parse_scheduler(text: str) -> str:
    """A Dask scheduler's ``tcp://HOST:PORT`` (or ``tls://``), as given; :class:`ConfigError`
    for anything else (the text shown escaped, so it cannot act on a terminal)."""
    scheme, sep, rest = str(text).partition("://")
    try:
        if not sep or scheme not in SCHEDULER_SCHEMES:
            raise ConfigError(scheme)
        parse_host_port(rest)
    except ConfigError:
        raise ConfigError(f"--scheduler {text!r}: expected tcp://HOST:PORT") from None
    return text


# --------------------------------------------------------------------------- argparse


def argument_type(parse, what: str):
    """An argparse ``type=`` that reports ``parse``'s own message (a ValueError's).

    ``what`` names the kind of value in argparse's usage errors.
    """

    def convert(text: str):
        try:
            return parse(text)
        except ValueError as exc:  # ConfigError is one too
            raise argparse.ArgumentTypeError(str(exc)) from None

    convert.__name__ = what
    return convert


def number_in(kind: type, low: float, high: float, noun: str = ""):
    """A parser of an ``int`` or ``float`` in ``[low, high]``, for :func:`argument_type`.

    ``noun`` (e.g. "a probability") goes into the message.
    """
    what = f" {noun}" if noun else ""

    def parse(text: str):
        value = kind(text)
        if not (low <= value <= high):
            raise ValueError(f"{text!r} is not{what} in [{low}, {high}]")
        return value

    return parse
