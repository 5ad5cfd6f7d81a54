"""client.glb: binary glTF 2.0 written without trimesh, read back by trimesh (issue 15)."""

from __future__ import annotations

import json
import struct

import numpy as np
import pytest
import trimesh

from sgi.client.glb import glb_bytes
from sgi.codec.geometry_image import grid_faces
from sgi.errors import SGIError


def _grid_mesh(h: int, w: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(7)
    vertices = rng.normal(size=(h * w + 2, 3)) * [3.0, 0.5, 100.0]
    return vertices, grid_faces(w, h)


def test_a_glb_reads_back_through_trimesh_to_the_same_arrays(tmp_path):
    vertices, faces = _grid_mesh(17, 12)
    path = tmp_path / "m.glb"
    path.write_bytes(glb_bytes(vertices, faces, chunk=50))  # several chunks, a ragged last one
    loaded = trimesh.load(path, force="mesh", process=False)
    np.testing.assert_array_equal(loaded.vertices, vertices.astype(np.float32))
    np.testing.assert_array_equal(loaded.faces, faces)


def test_the_layout_is_glb_2_with_aligned_json_and_bin_chunks():
    vertices, faces = _grid_mesh(5, 4)
    data = bytes(glb_bytes(vertices, faces))
    magic, version, total = struct.unpack_from("<4sII", data, 0)
    assert (magic, version, total) == (b"glTF", 2, len(data))
    json_length, json_type = struct.unpack_from("<I4s", data, 12)
    assert json_type == b"JSON" and json_length % 4 == 0
    doc = json.loads(data[20 : 20 + json_length])
    bin_at = 20 + json_length
    bin_length, bin_type = struct.unpack_from("<I4s", data, bin_at)
    assert bin_type == b"BIN\x00" and bin_at + 8 + bin_length == len(data)
    n, m = len(vertices), len(faces)
    assert bin_length == 12 * n + 12 * m == doc["buffers"][0]["byteLength"]
    position, indices = doc["accessors"]
    assert (position["count"], position["type"], position["componentType"]) == (n, "VEC3", 5126)
    assert (indices["count"], indices["type"], indices["componentType"]) == (3 * m, "SCALAR", 5125)
    stored = vertices.astype(np.float32)
    assert position["min"] == stored.min(axis=0).tolist()
    assert position["max"] == stored.max(axis=0).tolist()
    body = data[bin_at + 8 :]
    np.testing.assert_array_equal(np.frombuffer(body, "<f4", 3 * n).reshape(n, 3), stored)
    np.testing.assert_array_equal(np.frombuffer(body, "<u4", 3 * m, 12 * n).reshape(m, 3), faces)


@pytest.mark.parametrize(
    "vertices, faces, message",
    [
        (np.zeros((3, 2)), np.array([[0, 1, 2]]), "(n, 3)"),
        (np.zeros((3, 3)), np.array([[0, 1, 3]]), "outside 0..2"),
        (np.zeros((3, 3)), np.array([[0, -1, 2]]), "outside 0..2"),
        (np.zeros((0, 3)), np.zeros((0, 3), int), "at least one"),
    ],
)
def test_a_mesh_glb_cannot_hold_is_one_error(vertices, faces, message):
    with pytest.raises(SGIError, match=message.replace("(", r"\(").replace(")", r"\)")):
        glb_bytes(vertices, faces)
