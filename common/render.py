"""Offscreen rendering of meshes to pixels (pyrender over OSMesa), for figures and checks.

One entry point, :func:`render_mesh`, used for the checkerboard figures of
``sgi param`` (the paper's Fig. 3e-f), ``sgi render`` and the client's
refinements; :func:`render_views` renders one scene from several directions
and :func:`render_turntable` the frames of a turntable around the up axis.
No window, no display: ``PYOPENGL_PLATFORM`` is set to ``osmesa`` before
pyrender is imported.

The camera looks at the model from a direction (:func:`view_direction` turns
an azimuth and an elevation into one; :data:`DEFAULT_VIEW` is a three-quarter
view of the bundled Spot's face) and is moved in or out until the model's
projection fills :data:`FILL` of the frame's narrower side: every vertex is
inside the view frustum, and the farthest out touches that margin.  A key
light above and to the side of the camera, a weaker fill light from the
camera and some ambient light shade it softly.
"""

from __future__ import annotations

import os

import numpy as np

#: (azimuth, elevation) in degrees of the default view: a three-quarter view
#: from the front and a little above of a model that faces -z, as Spot does.
DEFAULT_VIEW = (30.0, 20.0)
#: Degrees the three-quarter view turns from the model's front (:func:`front_view`).
THREE_QUARTER_TURN = 30.0
#: Angles (degrees, 0..180) of the vertical mirror planes :func:`front_azimuth` tries.
SYMMETRY_STEP = 2.0
#: Vertices :func:`front_azimuth` uses at most (evenly strided) for the mirror search.
SYMMETRY_SAMPLES = 2000
#: Share of the frame's narrower side the model's projection spans.
FILL = 0.9
#: Vertical field of view of the camera, radians.
YFOV = np.pi / 6


def view_direction(azimuth: float, elevation: float) -> np.ndarray:
    """``(3,) float64`` unit direction from the model's centre to the camera.

    Parameters
    ----------
    azimuth : degrees about the y axis (up), 0 looking at the model's -z side
        (the bundled Spot's face), 90 at its +x side.
    elevation : degrees above the xz plane, -90..90.
    """
    a, e = np.radians(azimuth), np.radians(elevation)
    return np.array([np.sin(a) * np.cos(e), np.sin(e), -np.cos(a) * np.cos(e)])


def _face_normals_areas(V: np.ndarray, F: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    cross = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    double_area = np.linalg.norm(cross, axis=1)
    return cross / np.maximum(double_area, 1e-300)[:, None], double_area / 2


def mirror_plane_angle(vertices: np.ndarray) -> float:
    """Degrees (0..180) of the vertical plane the model is most nearly mirror-symmetric about.

    The plane holds the up axis (y) and the bounding box's centre; its normal
    is ``(cos t, 0, sin t)``.  For each t in steps of :data:`SYMMETRY_STEP`
    the vertices (at most :data:`SYMMETRY_SAMPLES`) are reflected across it
    and the mean distance of a reflected vertex to its nearest vertex is
    measured: the least wins.  ``vertices`` (n, 3) float64.
    """
    from scipy.spatial import cKDTree

    V = np.asarray(vertices, float)
    V = V[:: max(1, len(V) // SYMMETRY_SAMPLES)]
    P = V - (V.min(axis=0) + V.max(axis=0)) / 2
    tree = cKDTree(P)
    best = None
    for t in np.arange(0.0, 180.0, SYMMETRY_STEP):
        normal = np.array([np.cos(np.radians(t)), 0.0, np.sin(np.radians(t))])
        reflected = P - 2.0 * np.outer(P @ normal, normal)
        miss = float(tree.query(reflected)[0].mean())
        if best is None or miss < best[0]:
            best = (miss, float(t))
    return best[1]


def surface_detail(vertices: np.ndarray, faces: np.ndarray, direction: np.ndarray) -> float:
    """How much surface detail faces ``direction``: the normal variation seen from there.

    Each vertex's variation is ``1 - |sum of its faces' area-weighted
    normals| / (sum of their areas)`` (0 where the surface is flat, larger at
    creases, eyes, fingers); a face's is the mean of its corners'.  The
    result is their mean over the faces, each weighted by its area times
    ``max(0, n . direction)`` (how much of it a camera there sees), a number
    in [0, 1] without units.  ``direction`` (3,) unit.
    """
    V = np.asarray(vertices, float)
    F = np.asarray(faces, np.int64)
    n, area = _face_normals_areas(V, F)
    summed = np.zeros_like(V)
    np.add.at(summed, F.ravel(), np.repeat(n * area[:, None], 3, axis=0))
    weight = np.zeros(len(V))
    np.add.at(weight, F.ravel(), np.repeat(area, 3))
    variation = 1.0 - np.linalg.norm(summed, axis=1) / np.maximum(weight, 1e-300)
    seen = area * np.clip(n @ np.asarray(direction, float), 0.0, None)
    return float((seen * variation[F].mean(axis=1)).sum() / max(seen.sum(), 1e-300))


def front_azimuth(vertices: np.ndarray, faces: np.ndarray) -> float:
    """Azimuth in degrees (as :func:`view_direction`) of the model's front, found from its shape.

    A figure's front lies in its mirror plane (:func:`mirror_plane_angle`: a
    face, a bust, an animal are nearly symmetric left to right), at one of
    the plane's two horizontal ends; of the two, the front is the end whose
    visible surface has more detail (:func:`surface_detail`: a face against
    the back of a head, claws against a tail's root).  Measured on the six
    shared meshes (y up): the mirror plane is x = const for all six (hand:
    weakly), and the rule picks -z for Spot (detail 0.0170 against 0.0160)
    and +z for the koala, scorpion, armadillo and Nefertiti (0.034 / 0.021,
    0.057 / 0.052, 0.028 / 0.017, 0.0104 / 0.0070): each one's face; the
    hand's palm and back tie (0.0055 / 0.0054).
    """
    t = np.radians(mirror_plane_angle(vertices))
    along = np.array([-np.sin(t), 0.0, np.cos(t)])  # horizontal, in the mirror plane
    ends = [along, -along]
    details = [surface_detail(vertices, faces, d) for d in ends]
    x, _, z = ends[int(np.argmax(details))]
    # view_direction(a, 0) = (sin a, 0, -cos a)
    return float(np.degrees(np.arctan2(x, -z)) % 360.0)


def front_view(vertices: np.ndarray, faces: np.ndarray) -> tuple[float, float]:
    """``(azimuth, elevation)`` degrees: a three-quarter view of the model's front, from above.

    :func:`front_azimuth` turned by :data:`THREE_QUARTER_TURN`, at the
    elevation of :data:`DEFAULT_VIEW` (for Spot it is :data:`DEFAULT_VIEW`).
    """
    return (front_azimuth(vertices, faces) + THREE_QUARTER_TURN) % 360.0, DEFAULT_VIEW[1]


def parse_view(text: str) -> tuple[float, float]:
    """``"AZIMUTH,ELEVATION"`` in degrees (e.g. ``30,20``) as two floats; ValueError if not."""
    parts = text.split(",")
    if len(parts) != 2:
        raise ValueError(f"a view is AZIMUTH,ELEVATION in degrees, e.g. 30,20, not {text!r}")
    try:
        azimuth, elevation = (float(p) for p in parts)
    except ValueError:
        raise ValueError(f"a view is two numbers of degrees, e.g. 30,20, not {text!r}") from None
    if not (np.isfinite(azimuth) and -90.0 <= elevation <= 90.0):
        raise ValueError(f"the elevation of a view is within -90..90 degrees, not {text!r}")
    return azimuth, elevation


def fit_camera(
    vertices: np.ndarray,
    direction: np.ndarray,
    up: np.ndarray,
    aspect: float,
    yfov: float = YFOV,
    fill: float = FILL,
) -> np.ndarray:
    """``(4, 4)`` camera-to-world pose that frames ``vertices`` seen from ``direction``.

    Parameters
    ----------
    vertices : (n, 3) float64.
    direction : (3,), from the model towards the camera (any length but 0).
    up : (3,), the world's up.
    aspect : width / height of the frame.
    yfov : vertical field of view, radians.
    fill : the share of the narrower half-extent of the frame the farthest
        projected vertex reaches.

    The camera is aimed at the centre of the model's extent across the view,
    then set back along ``direction`` to the least distance at which every
    vertex projects within ``fill`` of the frame: for a vertex at lateral
    offsets (a, b) and depth c towards the camera, that is
    ``c + max(|a| / tan_x, |b| / tan_y)`` with ``tan_y = fill tan(yfov / 2)``
    and ``tan_x = aspect tan_y``.
    """
    V = np.asarray(vertices, float)
    pose = _look_at(np.asarray(direction, float), np.zeros(3), np.asarray(up, float))
    x, y, z = pose[:3, 0], pose[:3, 1], pose[:3, 2]
    a, b, c = V @ x, V @ y, V @ z
    centre = x * (a.min() + a.max()) / 2 + y * (b.min() + b.max()) / 2
    a -= (a.min() + a.max()) / 2
    b -= (b.min() + b.max()) / 2
    tan_y = fill * np.tan(yfov / 2)
    tan_x = tan_y * aspect
    distance = float(np.max(c + np.maximum(np.abs(a) / tan_x, np.abs(b) / tan_y)))
    pose[:3, 3] = centre + z * distance
    return pose


def _pyrender():
    os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")
    if not hasattr(np, "infty"):
        # pyrender 0.1.45 uses the name numpy 2 removed; setattr, because a
        # plain assignment is what ruff's NPY201 fix rewrites into a no-op.
        setattr(np, "infty", np.inf)  # noqa: B010
    import pyrender

    return pyrender


def pyrender_module():
    """The ``pyrender`` module, imported for OSMesa (for a caller that keeps a renderer)."""
    return _pyrender()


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
    frame: np.ndarray | None = None,
    renderer=None,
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
    view_direction : direction from the model's centre to the camera
        (:func:`view_direction` makes one from an azimuth and an elevation);
        the camera frames the model as :func:`fit_camera` says.
    up : the world's up, kept upright in the picture.
    frame : (k, 3) float64, the points the camera frames instead of
        ``vertices`` (the same camera and lights for two meshes: frame both
        on one of them).
    renderer : a ``pyrender.OffscreenRenderer`` of ``size`` to draw with, kept
        afterwards (a long-lived process's: its context and compiled shaders
        made a 640 x 480 render of Spot 0.03 s instead of 0.13 s, the same
        pixels); None makes one and deletes it.
    """
    (pixels,) = render_views(
        vertices,
        faces,
        [view_direction],
        size=size,
        corner_uv=corner_uv,
        texture=texture,
        vertex_colors=vertex_colors,
        extra=extra,
        up=up,
        frame=frame,
        renderer=renderer,
    )
    return pixels


def render_views(
    vertices: np.ndarray,
    faces: np.ndarray,
    directions,
    size: tuple[int, int] = (800, 800),
    corner_uv: np.ndarray | None = None,
    texture: np.ndarray | None = None,
    vertex_colors: np.ndarray | None = None,
    extra: list[tuple[np.ndarray, np.ndarray, tuple]] | None = None,
    up: tuple[float, float, float] = (0.0, 1.0, 0.0),
    frame: np.ndarray | None = None,
    renderer=None,
) -> list[np.ndarray]:
    """One scene seen from several directions: a ``(height, width, 3) uint8`` picture each.

    ``directions`` : (k, 3), each as :func:`render_mesh`'s ``view_direction``;
    the other parameters as there.  The scene and the renderer are built
    once; for each direction the camera is framed by :func:`fit_camera` and
    the lights follow it, so picture i is what :func:`render_mesh` gives for
    ``directions[i]``.
    """
    pyrender = _pyrender()
    scene = _scene(pyrender, vertices, faces, corner_uv, texture, vertex_colors, extra)
    width, height = size
    framed = np.asarray(vertices if frame is None else frame, float)
    camera = scene.add(pyrender.PerspectiveCamera(yfov=YFOV, aspectRatio=width / height))
    key = scene.add(pyrender.DirectionalLight(color=np.ones(3), intensity=2.6))
    fill = scene.add(pyrender.DirectionalLight(color=np.ones(3), intensity=1.0))
    kept = renderer is not None
    if not kept:
        renderer = pyrender.OffscreenRenderer(width, height)
    pictures = []
    try:
        for direction in directions:
            pose = fit_camera(
                framed, np.asarray(direction, float), np.asarray(up, float), width / height
            )
            # Key light from above and to the side of the camera, fill from the camera.
            x, y, z = pose[:3, 0], pose[:3, 1], pose[:3, 2]
            scene.set_pose(camera, pose)
            scene.set_pose(key, _look_at(z + 0.8 * y - 0.6 * x, np.zeros(3), y))
            scene.set_pose(fill, pose)
            color, _ = renderer.render(scene)
            pictures.append(np.array(color[..., :3], np.uint8))
    finally:
        if not kept:
            renderer.delete()
    return pictures


def _smooth_mesh(pyrender, V: np.ndarray, F: np.ndarray):
    """``pyrender.Mesh.from_trimesh(Trimesh(V, F), smooth=True)``'s mesh, without the Trimesh.

    The same angle-weighted vertex normals (trimesh's own functions) and
    pyrender's default material, from float32 arrays: a Trimesh of the
    client's 132k-face renders kept 30 MB of caches (triangles, face normals,
    a sparse incidence) through the render (issue 15).  Measured on that
    mesh at 640 x 480: no pixel more than one level off.
    """
    from trimesh.geometry import weighted_vertex_normals
    from trimesh.triangles import angles

    positions = np.asarray(V, np.float32)
    indices = np.asarray(F, np.uint32)
    corners = positions[indices]
    face_normals = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    face_normals /= np.maximum(np.linalg.norm(face_normals, axis=1), 1e-30)[:, None]
    normals = weighted_vertex_normals(len(positions), indices, face_normals, angles(corners))
    corners = face_normals = None
    material = pyrender.MetallicRoughnessMaterial(
        alphaMode="BLEND",
        baseColorFactor=[0.3, 0.3, 0.3, 1.0],
        metallicFactor=0.2,
        roughnessFactor=0.8,
    )
    primitive = pyrender.Primitive(
        positions=positions, normals=normals.astype(np.float32), indices=indices, material=material
    )
    return pyrender.Mesh([primitive])


def _scene(pyrender, vertices, faces, corner_uv, texture, vertex_colors, extra):
    """The pyrender scene of the mesh (and ``extra``) on white, with ambient light only."""
    import trimesh

    V = np.asarray(vertices, float)
    F = np.asarray(faces, np.int64)
    scene = pyrender.Scene(bg_color=[1.0, 1.0, 1.0, 1.0], ambient_light=[0.3, 0.3, 0.3])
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
    elif vertex_colors is None:
        mesh = _smooth_mesh(pyrender, V, F)
    else:
        tm = trimesh.Trimesh(V, F, process=False)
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
    return scene


def turntable_azimuths(count: int, start: float = DEFAULT_VIEW[0]) -> np.ndarray:
    """``(count,) float64`` degrees: ``start + 360 k / count`` for k = 0..count-1."""
    return start + 360.0 * np.arange(count) / count


def turntable_frame(
    vertices: np.ndarray, count: int, up: tuple[float, float, float] = (0.0, 1.0, 0.0)
) -> np.ndarray:
    """``(count h, 3) float64``: what a turntable's camera frames, the same from each of its views.

    The model's convex hull (its h vertices; all of ``vertices`` (n, 3) if it
    has none) turned about the axis along ``up`` through the centre of the
    bounding box by 360 k / count degrees, for every k.  The set is the same
    after a turn of one step, so framed on it (:func:`fit_camera`) the camera
    keeps its distance and aim as it goes round and the model turns in place
    without zooming; and since a frustum is convex, the hull's vertices in
    it put the whole model in it in every view, the widest view filling
    :data:`FILL` of the frame.
    """
    from scipy.spatial import ConvexHull, QhullError

    V = np.asarray(vertices, float)
    try:
        V = V[ConvexHull(V).vertices]
    except (QhullError, ValueError):
        pass  # flat or too few points: frame them all
    axis = np.asarray(up, float) / np.linalg.norm(up)
    centre = (V.min(axis=0) + V.max(axis=0)) / 2
    local = V - centre
    along = np.outer(local @ axis, axis)
    across = local - along
    turned = []
    for angle in 2 * np.pi * np.arange(count) / count:
        # Rodrigues' rotation about the axis: the part along it stays.
        turned.append(
            centre + along + np.cos(angle) * across + np.sin(angle) * np.cross(axis, across)
        )
    return np.concatenate(turned)


def render_turntable(
    vertices: np.ndarray,
    faces: np.ndarray,
    count: int,
    size: tuple[int, int] = (800, 800),
    start: float = DEFAULT_VIEW[0],
    elevation: float = DEFAULT_VIEW[1],
) -> list[np.ndarray]:
    """``count`` pictures ``(height, width, 3) uint8`` of the model turning about the y axis (up).

    Picture k looks from azimuth ``start + 360 k / count`` and ``elevation``
    (degrees, as :func:`view_direction`), framed on :func:`turntable_frame`:
    it is ``render_mesh(vertices, faces, size, view_direction=view_direction(
    azimuth_k, elevation), frame=turntable_frame(vertices, count))``.
    """
    if count < 1:
        raise ValueError(f"a turntable has at least 1 frame, not {count}")
    directions = [view_direction(a, elevation) for a in turntable_azimuths(count, start)]
    frame = turntable_frame(vertices, count)
    return render_views(vertices, faces, directions, size=size, frame=frame)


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
