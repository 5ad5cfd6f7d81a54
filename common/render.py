"""Offscreen rendering of meshes to pixels (pyrender over OSMesa), for figures and checks.

One entry point, :func:`render_mesh`, used for the checkerboard figures of
``sgi param`` (the paper's Fig. 3e-f) and by later issues for decoded models.
No window, no display: ``PYOPENGL_PLATFORM`` is set to ``osmesa`` before
pyrender is imported.
"""

from __future__ import annotations

import os

import numpy as np


def _pyrender():
    os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")
    if not hasattr(np, "infty"):
        # pyrender 0.1.45 uses the name numpy 2 removed; setattr, because a
        # plain assignment is what ruff's NPY201 fix rewrites into a no-op.
        setattr(np, "infty", np.inf)  # noqa: B010
    import pyrender

    return pyrender


def checkerboard_texture(size: int = 64, squares: int = 2) -> np.ndarray:
    """``(size, size, 3) uint8``: a squares x squares checker, light and dark."""
    cell = size // squares
    i, j = np.meshgrid(np.arange(size) // cell, np.arange(size) // cell, indexing="ij")
    light = np.array([235, 235, 235], np.uint8)
    dark = np.array([200, 40, 40], np.uint8)
    return np.where(((i + j) % 2 == 0)[..., None], light, dark)


def render_mesh(
    vertices: np.ndarray,
    faces: np.ndarray,
    size: tuple[int, int] = (800, 800),
    corner_uv: np.ndarray | None = None,
    texture: np.ndarray | None = None,
    vertex_colors: np.ndarray | None = None,
    extra: list[tuple[np.ndarray, np.ndarray, tuple]] | None = None,
    view_direction: tuple[float, float, float] = (0.0, 0.0, 1.0),
    up: tuple[float, float, float] = (0.0, 1.0, 0.0),
) -> np.ndarray:
    """Render a triangle mesh offscreen; returns ``(height, width, 3) uint8``.

    Parameters
    ----------
    vertices : (n, 3) float64, faces : (m, 3) int64.
    size : (width, height) in pixels.
    corner_uv : (m, 3, 2), texture coordinates per face corner (they may
        leave [0, 1]: the texture repeats), used with ``texture``.
    texture : (th, tw, 3) uint8.
    vertex_colors : (n, 3) uint8 or floats in [0, 1].
    extra : more meshes to draw in a flat colour: ``(V, F, rgb)`` tuples.
    view_direction : direction from the model's centre to the camera.
    """
    pyrender = _pyrender()
    import trimesh

    V = np.asarray(vertices, float)
    F = np.asarray(faces, np.int64)
    scene = pyrender.Scene(bg_color=[1.0, 1.0, 1.0, 1.0], ambient_light=[0.35, 0.35, 0.35])
    if corner_uv is not None and texture is not None:
        # One vertex per corner so each face keeps its own (unwrapped) uv;
        # the smooth normals of the shared vertices keep the shading smooth.
        from sgi.codec.geometry_image import vertex_normals

        normals = vertex_normals(V, F)
        tm = trimesh.Trimesh(V[F].reshape(-1, 3), np.arange(F.size).reshape(-1, 3), process=False)
        from PIL import Image

        tm.visual = trimesh.visual.TextureVisuals(
            uv=corner_uv.reshape(-1, 2), image=Image.fromarray(texture)
        )
        mesh = pyrender.Mesh.from_trimesh(tm, smooth=False)
        prim = mesh.primitives[0]
        prim.normals = normals[F].reshape(-1, 3).astype(np.float32)
        sampler = prim.material.baseColorTexture.sampler
        sampler.wrapS = sampler.wrapT = 10497  # GL_REPEAT
    else:
        tm = trimesh.Trimesh(V, F, process=False)
        if vertex_colors is not None:
            tm.visual.vertex_colors = vertex_colors
        mesh = pyrender.Mesh.from_trimesh(tm, smooth=True)
    scene.add(mesh)
    for ev, ef, rgb in extra or []:
        material = pyrender.MetallicRoughnessMaterial(baseColorFactor=[*rgb, 1.0])
        scene.add(
            pyrender.Mesh.from_trimesh(
                trimesh.Trimesh(ev, ef, process=False), material=material, smooth=False
            )
        )

    lo, hi = V.min(axis=0), V.max(axis=0)
    centre = (lo + hi) / 2
    radius = float(np.linalg.norm(hi - lo)) / 2
    yfov = np.pi / 5
    back = np.asarray(view_direction, float)
    back /= np.linalg.norm(back)
    eye = centre + back * radius / np.sin(yfov / 2) * 0.9
    pose = _look_at(eye, centre, np.asarray(up, float))
    width, height = size
    scene.add(pyrender.PerspectiveCamera(yfov=yfov, aspectRatio=width / height), pose=pose)
    scene.add(pyrender.DirectionalLight(color=np.ones(3), intensity=3.0), pose=pose)
    renderer = pyrender.OffscreenRenderer(width, height)
    try:
        color, _ = renderer.render(scene)
    finally:
        renderer.delete()
    return np.asarray(color[..., :3], np.uint8)


def _look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray) -> np.ndarray:
    """Camera-to-world pose for an OpenGL camera looking from eye to target."""
    z = eye - target
    z /= np.linalg.norm(z)
    x = np.cross(up, z)
    if np.linalg.norm(x) < 1e-8:
        x = np.cross(np.array([1.0, 0.0, 0.0]), z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    pose = np.eye(4)
    pose[:3, 0], pose[:3, 1], pose[:3, 2], pose[:3, 3] = x, y, z, eye
    return pose
