"""The versioned ``.sgi`` file: a msgpack header and named binary sections.

Layout (big-endian)::

    offset  size  field
    0       8     magic  b"\\x89SGI\\r\\n\\x1a\\n" (a high byte and line endings,
                  as PNG's, so a text-mode transfer is caught at once)
    8       1     format version (1; 2 for grid-only files; 3 for compact ones)
    9       3     reserved, zero
    12      4     header length H
    16      4     CRC-32 of the header
    20      4     payload length P (the sections' lengths added up)
    24      H     header: a msgpack map; its "sections" entry lists
                  [name, length, CRC-32] for every section, in file order
    24 + H  P     the sections, back to back

The header's floats that float32 holds exactly (the layers' ranges and the
mesh's centre and scale are rounded so when they are made) are written as
msgpack float32, 4 bytes and a tag instead of 8 (standard msgpack: every
version's reader reads the same values, so the format version is unchanged).

The file must be exactly ``24 + H + P`` bytes.  Every length is checked
against the buffer before anything is read, the header and every section
carry a CRC-32, and every failure raises :class:`~common.errors.ContainerError`
with what was wrong, so a damaged file is refused, never decoded into
wrong geometry.  What the header and the sections *mean* (layers, ranges,
the parameterization) is :mod:`common.codec`'s business; this module only
frames and checks them.

Arrays go in sections as zlib-compressed little-endian bytes
(:func:`pack_array`); the reader says which dtype and shape it expects
(:func:`unpack_array`), so a section that decompresses to the wrong size is
an error, not a reshape failure.
"""

from __future__ import annotations

import os
import stat
import struct
import zlib
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from sgi import records
from sgi.errors import ContainerError

MAGIC = b"\x89SGI\r\n\x1a\n"
#: Bump when a reader of the previous version could not read the new files.
#: Full files are written as version 1, so a version-1 reader still reads them.
FORMAT_VERSION = 1
#: Version 2 allows files that a version-1 reader could not decode: grid-only
#: models (header ``"grid_only": true``) without the connectivity sections.
GRID_ONLY_VERSION = 2
#: Version 3: compact files (header ``"compact": true``): layer codestreams
#: without COM and with their main headers in one shared section, and the
#: original connectivity, where present, Draco-coded (header ``"side"``).
COMPACT_VERSION = 3
#: Versions this reader accepts.
SUPPORTED_VERSIONS = (1, 2, 3)
_PREFIX = struct.Struct(">8sB3sIII")
#: Refuse headers above this before unpacking them (a real one is a few kB).
MAX_HEADER_BYTES = 1 << 24
#: Decompressed array sections above this are refused (a 4096^2 x 3 uint16 layer fits).
MAX_ARRAY_BYTES = 1 << 28


@dataclass(frozen=True)
class Container:
    """A parsed ``.sgi`` file.

    Attributes
    ----------
    header : dict, msgpack-able metadata (str keys; the ``"sections"`` key is
        reserved for the section table this module writes).
    sections : dict of str to bytes, in file order.
    version : the format version it was read with.
    """

    header: dict
    sections: dict[str, bytes] = field(default_factory=dict)
    version: int = FORMAT_VERSION

    def __bytes__(self) -> bytes:
        if "sections" in self.header:
            raise ContainerError('the header key "sections" is reserved for the section table')
        table = []
        for name, body in self.sections.items():
            if not isinstance(name, str) or not isinstance(body, bytes | bytearray):
                raise ContainerError(f"section {name!r} must be named by a str and hold bytes")
            table.append([name, len(body), zlib.crc32(body)])
        try:
            header = records.pack_map_compact({**self.header, "sections": table})
        except (TypeError, ValueError, OverflowError) as exc:
            raise ContainerError(f"header cannot be written as msgpack: {exc}") from None
        payload = b"".join(bytes(b) for b in self.sections.values())
        prefix = _PREFIX.pack(
            MAGIC, self.version, b"\0\0\0", len(header), zlib.crc32(header), len(payload)
        )
        return prefix + header + payload

    @classmethod
    def parse(cls, data: bytes) -> Container:
        """Check and split an ``.sgi`` file; raises :class:`ContainerError` on any fault."""
        data = memoryview(bytes(data))
        version, header_len, header_crc, payload_len = check_prefix(data[: _PREFIX.size], len(data))
        header_bytes = bytes(data[_PREFIX.size : _PREFIX.size + header_len])
        if zlib.crc32(header_bytes) != header_crc:
            raise ContainerError("header CRC mismatch: the header is corrupt")
        header = records.unpack_map(header_bytes, ContainerError, "header")
        table = _section_table(header.pop("sections", None))
        if sum(length for _, length, _ in table) != payload_len:
            raise ContainerError(
                f"section lengths add up to {sum(t[1] for t in table)}, "
                f"the prefix says {payload_len}"
            )
        sections: dict[str, bytes] = {}
        offset = _PREFIX.size + header_len
        for name, length, crc in table:
            body = bytes(data[offset : offset + length])
            if zlib.crc32(body) != crc:
                raise ContainerError(f"section {name!r} CRC mismatch: the section is corrupt")
            sections[name] = body
            offset += length
        return cls(header, sections, version)

    def section(self, name: str) -> bytes:
        """The bytes of a section; :class:`ContainerError` if the file lacks it."""
        try:
            return self.sections[name]
        except KeyError:
            raise ContainerError(f"the file has no {name!r} section") from None


def check_prefix(prefix: bytes, file_size: int) -> tuple[int, int, int, int]:
    """``(version, header length, header CRC, payload length)`` of a file's first bytes.

    ``prefix`` holds at least the first 24 bytes of a file of ``file_size``
    bytes (fewer only when the file is shorter); every field is checked, and
    the lengths against ``file_size``, so a reader learns that a file is
    truncated or padded before it reads the rest.
    """
    if file_size < _PREFIX.size or len(prefix) < _PREFIX.size:
        raise ContainerError(
            f"file is {file_size} bytes, shorter than the {_PREFIX.size}-byte prefix"
        )
    magic, version, reserved, header_len, header_crc, payload_len = _PREFIX.unpack_from(prefix)
    if magic != MAGIC:
        raise ContainerError("not an .sgi file (bad magic)")
    if version not in SUPPORTED_VERSIONS:
        raise ContainerError(
            f".sgi format version {version} is not supported "
            f"(this reader: {', '.join(map(str, SUPPORTED_VERSIONS))})"
        )
    if reserved != b"\0\0\0":
        raise ContainerError("reserved prefix bytes are not zero")
    if header_len > MAX_HEADER_BYTES:
        raise ContainerError(f"header length {header_len} exceeds {MAX_HEADER_BYTES}")
    expected = _PREFIX.size + header_len + payload_len
    if file_size != expected:
        kind = "truncated" if file_size < expected else "has trailing bytes"
        raise ContainerError(
            f"file {kind}: {file_size} bytes, the prefix says {expected} "
            f"({header_len} header + {payload_len} payload)"
        )
    return version, header_len, header_crc, payload_len


def _section_table(table) -> list[tuple[str, int, int]]:
    if not isinstance(table, list):
        raise ContainerError("header has no section table")
    out, seen = [], set()
    for entry in table:
        if (
            not isinstance(entry, list)
            or len(entry) != 3
            or not isinstance(entry[0], str)
            or not all(isinstance(x, int) and not isinstance(x, bool) for x in entry[1:])
            or entry[1] < 0
            or not 0 <= entry[2] < 1 << 32
        ):
            raise ContainerError(f"bad section table entry {entry!r:.80}")
        if entry[0] in seen:
            raise ContainerError(f"section {entry[0]!r} appears twice")
        seen.add(entry[0])
        out.append((entry[0], entry[1], entry[2]))
    return out


def read_container(path: str | os.PathLike) -> Container:
    """Read and check an ``.sgi`` file; unreadable files raise :class:`ContainerError` too.

    The prefix is read and its lengths checked against the file's size
    first: a file with 200 MB of trailing junk is refused after 24 bytes
    (it was read whole before, at 276 MB of RSS).  Only regular files are
    read (a FIFO would block, a directory is not a model).
    """
    try:
        # The kind from stat before any open: opening a FIFO blocks until a writer comes.
        mode = os.stat(path).st_mode
        if not stat.S_ISREG(mode):
            raise ContainerError(f"{path}: {_file_kind(mode)}, not an .sgi file")
        with open(path, "rb") as f:
            info = os.fstat(f.fileno())
            try:
                check_prefix(f.read(_PREFIX.size), info.st_size)
            except ContainerError as exc:
                raise ContainerError(f"{path}: {exc}") from None
            f.seek(0)
            data = f.read(info.st_size + 1)
    except OSError as exc:
        raise ContainerError(f"{path}: cannot read: {exc.strerror or exc}") from None
    try:
        return Container.parse(data)
    except ContainerError as exc:
        raise ContainerError(f"{path}: {exc}") from None


def _file_kind(mode: int) -> str:
    for test, name in (
        (stat.S_ISDIR, "a directory"),
        (stat.S_ISFIFO, "a FIFO"),
        (stat.S_ISSOCK, "a socket"),
        (stat.S_ISCHR, "a character device"),
        (stat.S_ISBLK, "a block device"),
    ):
        if test(mode):
            return name
    return "not a regular file"


# --------------------------------------------------------------------------- #
# Arrays in sections


def pack_array(array: np.ndarray, dtype: str) -> bytes:
    """``array`` as zlib-compressed little-endian ``dtype`` bytes (e.g. ``"<u2"``)."""
    return zlib.compress(np.ascontiguousarray(array, dtype=np.dtype(dtype)).tobytes(), 9)


def unpack_array(data: bytes, dtype: str, shape: tuple[int, ...], name: str) -> np.ndarray:
    """Inverse of :func:`pack_array` for an expected ``dtype`` and ``shape``.

    Raises :class:`ContainerError` when the section does not decompress or
    holds a different number of bytes than the shape needs.
    """
    dt = np.dtype(dtype)
    if any(int(s) < 0 for s in shape):
        raise ContainerError(f"section {name!r}: negative shape {shape}")
    need = int(np.prod(shape, dtype=np.int64)) * dt.itemsize
    if need > MAX_ARRAY_BYTES:
        raise ContainerError(f"section {name!r}: {need} bytes exceeds {MAX_ARRAY_BYTES}")
    try:
        inflater = zlib.decompressobj()
        raw = inflater.decompress(data, need + 1)
        complete = inflater.eof and not inflater.unconsumed_tail and not inflater.unused_data
    except zlib.error as exc:
        raise ContainerError(f"section {name!r} does not decompress: {exc}") from None
    if len(raw) != need or not complete:
        held = f"more than {need}" if len(raw) > need else str(len(raw))
        raise ContainerError(
            f"section {name!r} holds {held} bytes, expected {need} for {dtype} {tuple(shape)}"
        )
    return np.frombuffer(raw, dtype=dt).reshape(shape).astype(dt.newbyteorder("="))


def header_get(header: Mapping, key: str, kind, where: str = "header"):
    """``header[key]`` checked to be of ``kind`` (a type or tuple); else :class:`ContainerError`.

    :func:`sgi.records.field` with the container's error: bools are not
    accepted where ints are asked for.
    """
    return records.field(header, key, kind, where, ContainerError)
