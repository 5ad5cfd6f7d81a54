"""Checked msgpack maps: the one way bytes from a file or a peer become a ``dict``.

Every msgpack document this project reads (the ``.sgi`` header, the stream
manifest, datagram metadata) is a map whose fields are checked before use.
:func:`unpack_map` decodes one with bounded lengths and :func:`field` reads one
typed field; both raise the caller's error class with a one-line message, so a
malformed document is reported, never a traceback.
"""

from __future__ import annotations

from collections.abc import Mapping

import msgpack

from sgi.errors import SGIError


def unpack_map(data: bytes, error: type[SGIError], what: str, **limits) -> dict:
    """``data`` decoded as a msgpack map with string keys.

    ``limits`` go to :func:`msgpack.unpackb` (``max_bin_len``, ``max_str_len``,
    ...), bounding what a hostile document can make us allocate.  Raises
    ``error`` if the bytes are not msgpack or not a map.
    """
    try:
        value = msgpack.unpackb(data, raw=False, strict_map_key=True, **limits)
    except Exception as exc:  # msgpack raises several unrelated types on bad input
        raise error(f"{what} is not valid msgpack ({type(exc).__name__})") from None
    if not isinstance(value, dict):
        raise error(f"{what} must be a map, not {type(value).__name__}")
    return value


def pack_map(value: Mapping) -> bytes:
    """Inverse of :func:`unpack_map`: ``bytes`` stay binary, ``str`` stays text."""
    return msgpack.packb(dict(value), use_bin_type=True)


def field(record: Mapping, key: str, kind, where: str, error: type[SGIError]):
    """``record[key]`` checked to be of ``kind`` (a type or a tuple of types).

    A bool is not accepted where an int is asked for.  Raises ``error`` naming
    ``where`` and ``key`` when the key is missing or the value has another type.
    """
    if not isinstance(record, Mapping) or key not in record:
        raise error(f"{where} lacks {key!r}")
    value = record[key]
    kinds = kind if isinstance(kind, tuple) else (kind,)
    if isinstance(value, bool) and bool not in kinds:
        raise error(f"{where}[{key!r}] must be {_names(kinds)}, not bool")
    if not isinstance(value, kinds):
        raise error(f"{where}[{key!r}] must be {_names(kinds)}, not {type(value).__name__}")
    return value


def _names(kinds) -> str:
    return " or ".join("None" if k is type(None) else k.__name__ for k in kinds)
