"""Checked msgpack maps: the one way bytes from a file or a peer become a ``dict``.

Every msgpack document this project reads (the ``.sgi`` header, the stream
manifest, datagram metadata) is a map whose fields are checked before use.
:func:`unpack_map` decodes one with bounded lengths and :func:`field` reads one
typed field; both raise the caller's error class with a one-line message, so a
malformed document is reported, never a traceback.
"""

from __future__ import annotations

import struct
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


_DOUBLE = msgpack.Packer(use_bin_type=True)
_FLOAT32 = struct.Struct(">f")
_SINGLE = msgpack.Packer(use_bin_type=True, use_single_float=True)


def _single_exact(x: float) -> bool:
    try:
        return _FLOAT32.unpack(_FLOAT32.pack(x))[0] == x
    except OverflowError:  # beyond float32's range
        return False


def pack_map_compact(value: Mapping) -> bytes:
    """:func:`pack_map` with every float that float32 holds exactly written as float32.

    Standard msgpack (5 bytes a float instead of 9), read by any msgpack
    reader, :func:`unpack_map` included, as the same float64 values: a header
    whose ranges were rounded to float32 when they were made costs half the
    bytes and decodes identically.  Other floats stay float64.
    """
    out = bytearray()

    def put(x) -> None:
        if isinstance(x, Mapping):
            out.extend(_DOUBLE.pack_map_header(len(x)))
            for k, v in x.items():
                put(k)
                put(v)
        elif isinstance(x, list | tuple):
            out.extend(_DOUBLE.pack_array_header(len(x)))
            for v in x:
                put(v)
        elif isinstance(x, float) and _single_exact(x):
            out.extend(_SINGLE.pack(x))
        else:
            out.extend(_DOUBLE.pack(x))

    put(dict(value))
    return bytes(out)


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
