"""Binary glTF 2.0 (``.glb``) of a triangle mesh, written without trimesh (issue 15).

Sans-I/O: :func:`glb_bytes` returns the file's bytes; the caller writes them
(atomically, with :func:`sgi.files.write_atomic`).  The file holds one mesh of
one primitive (mode 4, triangles): a JSON chunk, then a BIN chunk with the
``float32`` positions (``VEC3``, with the ``min`` and ``max`` glTF requires
of ``POSITION``) and the ``uint32`` indices, three a face.  That is 12 bytes
a vertex and 12 a face, filled into one buffer a chunk of rows at a time;
trimesh's export of a 1024 x 1024 grid mesh took about 155 MB more than that
buffer (measured, /tmp/clientmem/breakdown.py).
"""

from __future__ import annotations

import json
import struct

import numpy as np

from sgi.errors import SGIError

MAGIC = b"glTF"
VERSION = 2
JSON_CHUNK = b"JSON"
BIN_CHUNK = b"BIN\x00"
FLOAT = 5126  # GL_FLOAT
UNSIGNED_INT = 5125  # GL_UNSIGNED_INT
ARRAY_BUFFER = 34962
ELEMENT_ARRAY_BUFFER = 34963
TRIANGLES = 4


def _padded(n: int) -> int:
    return (n + 3) & ~3


def glb_bytes(vertices: np.ndarray, faces: np.ndarray, chunk: int = 1 << 16) -> bytearray:
    """The ``.glb`` of ``vertices (n, 3)`` (stored as float32) and ``faces (m, 3)`` (uint32).

    Raises :class:`~sgi.errors.SGIError` for arrays of the wrong shape, an
    index outside ``0..n-1``, or a mesh glTF's uint32 indices cannot hold.
    """
    vertices, faces = np.asarray(vertices), np.asarray(faces)
    if vertices.ndim != 2 or vertices.shape[1] != 3 or faces.ndim != 2 or faces.shape[1] != 3:
        raise SGIError(
            f"a mesh is (n, 3) vertices and (m, 3) faces, not {vertices.shape} and {faces.shape}"
        )
    n, m = len(vertices), len(faces)
    if n == 0 or m == 0:
        raise SGIError("a glTF mesh needs at least one vertex and one face")
    if n > 2**32 - 1:
        raise SGIError(f"{n} vertices: more than glTF's uint32 indices hold")
    if faces.min() < 0 or faces.max() >= n:
        raise SGIError(f"a face index is outside 0..{n - 1}")
    positions_bytes, indices_bytes = 12 * n, 12 * m
    bin_length = positions_bytes + indices_bytes  # both multiples of 4
    lo = np.full(3, np.inf, np.float32)
    hi = np.full(3, -np.inf, np.float32)
    for a in range(0, n, chunk):
        part = vertices[a : a + chunk].astype(np.float32)
        lo, hi = np.minimum(lo, part.min(axis=0)), np.maximum(hi, part.max(axis=0))
    document = {
        "asset": {"version": "2.0", "generator": "sgi"},
        "scene": 0,
        "scenes": [{"nodes": [0]}],
        "nodes": [{"mesh": 0}],
        "meshes": [
            {"primitives": [{"attributes": {"POSITION": 0}, "indices": 1, "mode": TRIANGLES}]}
        ],
        "buffers": [{"byteLength": bin_length}],
        "bufferViews": [
            {"buffer": 0, "byteOffset": 0, "byteLength": positions_bytes, "target": ARRAY_BUFFER},
            {
                "buffer": 0,
                "byteOffset": positions_bytes,
                "byteLength": indices_bytes,
                "target": ELEMENT_ARRAY_BUFFER,
            },
        ],
        "accessors": [
            {
                "bufferView": 0,
                "componentType": FLOAT,
                "count": n,
                "type": "VEC3",
                "min": [float(x) for x in lo],
                "max": [float(x) for x in hi],
            },
            {"bufferView": 1, "componentType": UNSIGNED_INT, "count": 3 * m, "type": "SCALAR"},
        ],
    }
    text = json.dumps(document, separators=(",", ":")).encode()
    text += b" " * (_padded(len(text)) - len(text))
    total = 12 + 8 + len(text) + 8 + bin_length
    out = bytearray(total)
    struct.pack_into("<4sII", out, 0, MAGIC, VERSION, total)
    struct.pack_into("<I4s", out, 12, len(text), JSON_CHUNK)
    out[20 : 20 + len(text)] = text
    at = 20 + len(text)
    struct.pack_into("<I4s", out, at, bin_length, BIN_CHUNK)
    at += 8
    v = np.frombuffer(out, dtype="<f4", count=3 * n, offset=at).reshape(n, 3)
    f = np.frombuffer(out, dtype="<u4", count=3 * m, offset=at + positions_bytes).reshape(m, 3)
    for a in range(0, n, chunk):
        v[a : a + chunk] = vertices[a : a + chunk]
    for a in range(0, m, chunk):
        f[a : a + chunk] = faces[a : a + chunk]
    return out
