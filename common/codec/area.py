"""An area-equalizing map of the periodic rectangle onto itself, after the conformal one.

The conformal map of :mod:`sgi.codec.param` gives a protrusion almost no
parameter area: its area ratio (surface area / parameter area) grows
exponentially along a limb, to e^43 times the mean on the shared scorpion.
A geometry image then spends almost no pixels on it.  :func:`equalize_area`
composes a map ``phi`` of the rectangle onto itself after the conformal
one, so that every pixel carries close to the same surface area.  The
domain, the cuts (rows 0 and h-1 of an image) and the periodic seam are
unchanged, so everything downstream of the parameterization is too.

How, and why this way
---------------------
Density.  Each face carries a mass, its surface area (or, with
``alpha < 1``, ``A3^alpha A2^(1 - alpha)`` with ``A2`` its conformal
parameter area, so that only part of the distortion is removed).  The mass
is spread over the face's parameter footprint by sampling the face at the
centroids of a regular subdivision fine enough for the grid, and each
sample is deposited on the four nearest cell centres (cloud in cell).  The
grid is square in the conformal metric: ``grid`` cells around, about
``grid * modulus`` along.

Flow.  The diffusion flow of Gastner, Seguy and More (PNAS 2018): the
density evolves as ``d rho / dt = laplacian(rho)``, which in the spectral
basis is a factor ``exp(-|k|^2 t)`` per mode, so ``rho(t)`` and its gradient
at any time are three inverse transforms away.  The velocity
``-grad(rho) / rho`` carries the initial density to ``rho(t)`` exactly (the
continuity equation), and ``rho(t)`` tends to the uniform density.  The
basis is Fourier in u (periodic) and cosine in v, so the flux through v = 0
and v = 1 is zero: the cuts stay on their rows.  Vertices are advected by
Heun's method with bilinear interpolation of the grid velocity, in steps
proportional to t (the flow of a concentrated mass is self-similar in log
t, so this is what keeps the step count small when the density spans many
orders of magnitude), from ``t0 = 2 h^2`` (a light initial smoothing) until
``rho(t)`` is uniform to :data:`FLOW_UNIFORMITY`.

Passes.  One grid cannot resolve a limb whose conformal image is 1e-10 wide:
all of it sits in one cell and moves with it.  One pass of the flow gives
that cell its share of the area, so the limb's inside, stretched by a factor
of about the grid size, is resolved by the next pass.  Passes repeat
(re-depositing the mass at the moved vertices) until the face-wise log area
ratio is within :data:`PASS_TOLERANCE` between its 1st and 99th
percentiles, or stops improving.

Bijectivity. Advection by a Lipschitz velocity field is a diffeomorphism,
but the mesh is piecewise linear: a face many cells wide next to a region
that expands (seen on koala's cap ring) folds when only its corners follow
the flow, at any time step. So after every pass every triangle's signed area
is checked, and a pass that flips one is redone at half the strength (it
removes half the remaining log area ratio; up to :data:`PASS_REFINEMENTS`
halvings); if even that folds, the passes stop at the last bijective map,
which is then what is left unequalized. Faces whose conformal image is
already degenerate (the layout rounds the tip of a long limb to a single
point, twice on the scorpion) cannot be unfolded by any flow; once the flow
has spread their neighbourhood out, their vertices are placed by a local
Tutte embedding (each the mean of its neighbours, the ring around them
fixed), grown ring by ring until no face is flipped. What still flips raises
:class:`ParameterizationError` with the count and where.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import scipy.fft as sfft
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from sgi.codec.param import Parameterization, signed_areas_2d
from sgi.errors import ParameterizationError

#: Cells around the rectangle (u) of the flow's grid; along v there are
#: about this times the modulus.
DEFAULT_GRID = 256

#: The flow stops when ``max |rho(t) / mean - 1|`` is below this.
FLOW_UNIFORMITY = 1e-3

#: Time step as a fraction of the current time (Heun's method).
STEP_FRACTION = 0.25

#: Halvings of a pass's strength tried when it flips a triangle.
PASS_REFINEMENTS = 3

#: Passes stop when the 1st..99th percentile of the face-wise log area ratio
#: (surface-area weighted) lies within +- this.
PASS_TOLERANCE = 0.5

#: Most passes of the flow.
MAX_PASSES = 12

#: Finest subdivision of one face when its mass is deposited (k^2 samples).
MAX_FACE_SAMPLES_SIDE = 32

#: Rings grown around a degenerate face before the local untangling gives up.
UNTANGLE_RINGS = 6


# --------------------------------------------------------------------------- #
# Measurement


def _surface_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    a, b, c = (vertices[faces[:, i]] for i in range(3))
    return 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)


def _weighted_percentiles(values: np.ndarray, weights: np.ndarray, q) -> np.ndarray:
    """Percentiles ``q`` (0..100) of ``values`` with ``weights`` (midpoint rule)."""
    order = np.argsort(values)
    v, w = values[order], weights[order]
    cum = (np.cumsum(w) - 0.5 * w) / w.sum()
    return np.interp(np.asarray(q, float) / 100.0, cum, v)


def log_area_ratio(face_uv: np.ndarray, surface_areas: np.ndarray) -> np.ndarray:
    """``(m,)`` log of (parameter area share / surface area share) per face.

    ``face_uv : (m, 3, 2)`` unwrapped corners, ``surface_areas : (m,)``.
    0 everywhere for an area-preserving map; negative where the surface gets
    too few pixels.  ``-inf`` for a face of zero parameter area.
    """
    a2 = np.abs(signed_areas_2d(face_uv))
    with np.errstate(divide="ignore"):
        return np.log(a2 / a2.sum()) - np.log(surface_areas / surface_areas.sum())


def area_distortion(param: Parameterization, vertices: np.ndarray) -> dict:
    """How far a parameterization is from preserving area, and whether it folds.

    ``vertices : (n, 3)`` the input vertices the parameterization was built
    from.  Returns the log area ratio (parameter share / surface share, see
    :func:`log_area_ratio`) at the 5th, 50th and 95th percentiles of the
    surface area, its min and max over faces of nonzero parameter area, the
    fraction of the surface area within ``[-1.5, 1.5]``, and the number of
    flipped triangles (signed area <= 0 in the unwrapped ``face_uv``).
    """
    F = param.cut.faces
    a3 = _surface_areas(vertices[param.cut.kept], F)
    ratio = log_area_ratio(param.face_uv, a3)
    finite = np.isfinite(ratio)
    p5, p50, p95 = _weighted_percentiles(ratio[finite], a3[finite], [5, 50, 95])
    within = a3[finite & (np.abs(ratio) <= 1.5)].sum() / a3.sum()
    return {
        "p5": float(p5),
        "p50": float(p50),
        "p95": float(p95),
        "min": float(ratio[finite].min()),
        "max": float(ratio[finite].max()),
        "area_within_1.5": float(within),
        "flipped_triangles": int((signed_areas_2d(param.face_uv) <= 0).sum()),
    }


# --------------------------------------------------------------------------- #
# The grid: deposit and velocity


@dataclasses.dataclass(frozen=True)
class _Grid:
    """Cell-centred grid over [0, 1) x [0, height], periodic in x."""

    nx: int
    ny: int
    height: float

    @property
    def hx(self) -> float:
        return 1.0 / self.nx

    @property
    def hy(self) -> float:
        return self.height / self.ny


def _subdivision_barycentrics(k: int) -> np.ndarray:
    """``(k^2, 3)`` barycentrics of the centroids of a triangle's k x k subdivision."""
    i, j = np.meshgrid(np.arange(k), np.arange(k), indexing="ij")
    up = (i + j) <= k - 1
    down = (i + j) <= k - 2
    a = np.concatenate([(i[up] + 1 / 3) / k, (i[down] + 2 / 3) / k])
    b = np.concatenate([(j[up] + 1 / 3) / k, (j[down] + 2 / 3) / k])
    return np.stack([1 - a - b, a, b], axis=1)


def _sample_faces(corners: np.ndarray, mass: np.ndarray, grid: _Grid):
    """Points ``(s, 2)`` and masses ``(s,)`` spreading each face's mass over it."""
    edges = corners - corners[:, [1, 2, 0]]
    size = np.maximum(
        np.max(np.abs(edges[..., 0]), axis=1) / grid.hx,
        np.max(np.abs(edges[..., 1]), axis=1) / grid.hy,
    )
    sides = np.clip(np.ceil(2 * size), 1, MAX_FACE_SAMPLES_SIDE).astype(np.int64)
    points, masses = [], []
    for k in np.unique(sides):  # one group per subdivision level, at most 32
        f = np.flatnonzero(sides == k)
        bary = _subdivision_barycentrics(int(k))
        points.append(np.einsum("sk,fkd->fsd", bary, corners[f]).reshape(-1, 2))
        masses.append(np.repeat(mass[f] / len(bary), len(bary)))
    return np.concatenate(points), np.concatenate(masses)


def _bilinear_weights(points: np.ndarray, grid: _Grid):
    """Cell-centre neighbours and weights of ``points``; rows -1 .. ny (ghosts)."""
    fx = points[:, 0] / grid.hx - 0.5
    fy = np.clip(points[:, 1], 0.0, grid.height) / grid.hy - 0.5
    i0 = np.floor(fx)
    j0 = np.floor(fy)
    wx, wy = fx - i0, fy - j0
    i0 = i0.astype(np.int64) % grid.nx
    i1 = (i0 + 1) % grid.nx
    j0 = j0.astype(np.int64)
    return i0, i1, j0, j0 + 1, wx, wy


def deposit(points: np.ndarray, mass: np.ndarray, grid: _Grid) -> np.ndarray:
    """``(ny, nx)`` density (mass per unit area) from point masses, cloud in cell.

    Mass that would fall on a ghost row beyond v = 0 or v = height is
    reflected into the edge row (the no-flux boundary).
    """
    i0, i1, j0, j1, wx, wy = _bilinear_weights(points, grid)
    j0 = np.clip(j0, 0, grid.ny - 1)
    j1 = np.clip(j1, 0, grid.ny - 1)
    idx = np.concatenate(
        [j0 * grid.nx + i0, j0 * grid.nx + i1, j1 * grid.nx + i0, j1 * grid.nx + i1]
    )
    w = np.concatenate([(1 - wx) * (1 - wy), wx * (1 - wy), (1 - wx) * wy, wx * wy]) * np.tile(
        mass, 4
    )
    cells = np.bincount(idx, weights=w, minlength=grid.nx * grid.ny)
    return cells.reshape(grid.ny, grid.nx) / (grid.hx * grid.hy)


def _grid(cells: int, height: float) -> _Grid:
    rows = sfft.next_fast_len(int(np.clip(round(cells * height), 8, 4 * cells)), real=True)
    return _Grid(int(cells), rows, height)


class _DiffusionFlow:
    """The density ``rho(t)`` of the heat equation on the grid, and its velocity field."""

    def __init__(self, density: np.ndarray, grid: _Grid):
        self.grid = grid
        self.mean = float(density.mean())
        self.coeffs = sfft.dct(sfft.rfft(density, axis=1), type=2, axis=0)
        kx = 2 * np.pi * np.arange(grid.nx // 2 + 1)
        ky = np.pi * np.arange(grid.ny) / grid.height
        self.k2 = ky[:, None] ** 2 + kx[None, :] ** 2
        self.ikx = 1j * kx
        if grid.nx % 2 == 0:
            self.ikx[-1] = 0.0  # the Nyquist mode has no derivative on the grid
        self.ky = ky

    def fields(self, t: float) -> tuple[np.ndarray, float]:
        """Velocity ``(ny + 2, nx, 2)`` with ghost rows, and ``max |rho / mean - 1|``."""
        g = self.grid
        c = self.coeffs * np.exp(-self.k2 * t)
        rho = sfft.irfft(sfft.idct(c, type=2, axis=0), n=g.nx, axis=1)
        drho_x = sfft.irfft(sfft.idct(c * self.ikx, type=2, axis=0), n=g.nx, axis=1)
        sine = np.zeros_like(c)
        sine[:-1] = c[1:] * self.ky[1:, None]
        drho_y = -sfft.irfft(sfft.dst(sine, type=3, axis=0), n=g.nx, axis=1) / (2 * g.ny)
        # Spectral ringing of a concentrated mass can dip below zero far from
        # it; a floor keeps the velocity finite there (it is tiny anyway).
        rho = np.maximum(rho, 1e-9 * self.mean)
        vel = np.empty((g.ny + 2, g.nx, 2))
        vel[1:-1, :, 0] = -drho_x / rho
        vel[1:-1, :, 1] = -drho_y / rho
        # Ghost rows: u velocity even, v velocity odd about the boundaries,
        # so the interpolated v velocity is exactly 0 on v = 0 and v = height.
        vel[0, :, 0], vel[-1, :, 0] = vel[1, :, 0], vel[-2, :, 0]
        vel[0, :, 1], vel[-1, :, 1] = -vel[1, :, 1], -vel[-2, :, 1]
        return vel, float(np.max(np.abs(rho / self.mean - 1.0)))


def _interpolate(vel: np.ndarray, points: np.ndarray, grid: _Grid) -> np.ndarray:
    i0, i1, j0, j1, wx, wy = _bilinear_weights(points, grid)
    j0, j1 = j0 + 1, j1 + 1  # ghost row offset
    wx, wy = wx[:, None], wy[:, None]
    return (
        vel[j0, i0] * (1 - wx) * (1 - wy)
        + vel[j0, i1] * wx * (1 - wy)
        + vel[j1, i0] * (1 - wx) * wy
        + vel[j1, i1] * wx * wy
    )


def _advect(
    flow: _DiffusionFlow, points: np.ndarray, on_cut: np.ndarray, step_fraction: float
) -> tuple[np.ndarray, int]:
    """Displacement ``(n, 2)`` of ``points`` by the flow from ``t0`` until uniform."""
    g = flow.grid
    t = 2.0 * min(g.hx, g.hy) ** 2
    p = points.copy()
    vel, residual = flow.fields(t)
    steps = 0
    # The slowest mode decays as exp(-k_min^2 t): a bound on the time needed.
    k_min2 = min((2 * np.pi) ** 2, (np.pi / g.height) ** 2)
    t_end = np.log(max(residual, 1.0) / FLOW_UNIFORMITY + 1.0) / k_min2 * 4 + t
    while residual > FLOW_UNIFORMITY and t < t_end:
        dt = step_fraction * t
        v1 = _interpolate(vel, p, g)
        v1[on_cut, 1] = 0.0
        predicted = p + dt * v1
        predicted[:, 1] = np.clip(predicted[:, 1], 0.0, g.height)
        vel, residual = flow.fields(t + dt)
        v2 = _interpolate(vel, predicted, g)
        v2[on_cut, 1] = 0.0
        p += 0.5 * dt * (v1 + v2)
        p[:, 1] = np.clip(p[:, 1], 0.0, g.height)
        t += dt
        steps += 1
    return p - points, steps


# --------------------------------------------------------------------------- #
# Untangling degenerate faces


def _untangle(
    points: np.ndarray,
    faces: np.ndarray,
    shifts: np.ndarray,
    bad: np.ndarray,
    on_cut: np.ndarray,
) -> np.ndarray:
    """Place the vertices around flipped faces by a local Tutte embedding.

    ``points : (n, 2)`` vertex positions, ``shifts : (m, 3)`` each corner's
    offset in whole periods, ``bad : (m,) bool``.  The region starts as the
    faces' vertices plus one ring and grows a ring at a time; its outer
    ring stays fixed.  Returns the new points (unchanged if nothing helps).
    """
    n = len(points)
    corner = faces.ravel()
    vf = sp.csr_matrix(
        (np.ones(corner.size), (corner, np.repeat(np.arange(len(faces)), 3))), (n, len(faces))
    )
    adjacency = (vf @ vf.T).tocsr()
    adjacency.setdiag(0)
    adjacency.eliminate_zeros()
    adjacency.data[:] = 1.0
    region = np.zeros(n, bool)
    region[faces[bad].ravel()] = True
    for _ in range(UNTANGLE_RINGS):
        region |= (adjacency @ region.astype(float)) > 0
        inner = region & ~on_cut
        # Interior of the region: vertices all of whose neighbours are in it.
        outside = adjacency @ (~region).astype(float)
        free = np.flatnonzero(inner & (outside == 0))
        if len(free) == 0:
            continue
        # Unwrap the region's u about its first free vertex.
        ref = points[free[0], 0]
        local = points.copy()
        local[:, 0] -= np.round(local[:, 0] - ref)
        index = -np.ones(n, np.int64)
        index[free] = np.arange(len(free))
        sub = adjacency[free]
        degree = np.asarray(sub.sum(axis=1)).ravel()
        coo = sub.tocoo()
        cols = free[coo.row], coo.col
        in_free = index[cols[1]] >= 0
        lap = sp.csr_matrix(
            (-coo.data[in_free], (coo.row[in_free], index[cols[1][in_free]])),
            (len(free), len(free)),
        ) + sp.diags(degree)
        rhs = np.zeros((len(free), 2))
        fixed = ~in_free
        np.add.at(rhs, coo.row[fixed], local[cols[1][fixed]])
        trial = points.copy()
        solved = spla.spsolve(lap.tocsc(), rhs)
        trial[free] = solved.reshape(len(free), 2)
        trial[free, 0] += points[free, 0] - local[free, 0]  # back to the vertices' own period
        corners = trial[faces] + np.stack([shifts, np.zeros_like(shifts)], axis=-1)
        if not (signed_areas_2d(corners) <= 0).any():
            return trial
    return points


# --------------------------------------------------------------------------- #
# The map


def equalize_area(
    param: Parameterization,
    vertices: np.ndarray,
    alpha: float = 1.0,
    grid: int = DEFAULT_GRID,
    max_passes: int = MAX_PASSES,
    tolerance: float = PASS_TOLERANCE,
) -> Parameterization:
    """Compose an area-equalizing map of the rectangle after ``param``.

    Parameters
    ----------
    param : the conformal parameterization (any map of the cut surface onto
        the periodic rectangle with orientation-preserving faces).
    vertices : (n, 3) float64, the input vertices it was built from.
    alpha : in (0, 1]; the map equalizes ``rho^alpha`` where ``rho`` is the
        area ratio of ``param``, so the log area ratio of the result is about
        ``(1 - alpha)`` times that of ``param``.
    grid : cells of the flow's grid around the rectangle (along it, about
        ``grid * param.modulus``).
    max_passes, tolerance : the passes stop after ``max_passes`` or when the
        1st..99th percentiles of the log area ratio are within
        ``+- tolerance``.

    Returns a new :class:`Parameterization` with the same cut, faces and
    modulus, moved ``vertex_uv (n_cut, 2)`` and ``face_uv (m_cut, 3, 2)``,
    and ``seconds`` increased by the time of this map.  Raises
    :class:`ParameterizationError` if a triangle stays flipped.
    """
    if not 0.0 < alpha <= 1.0:
        raise ParameterizationError(f"alpha must be in (0, 1], not {alpha!r}")
    if not 8 <= grid <= 4096:
        raise ParameterizationError(f"grid must be between 8 and 4096 cells, not {grid!r}")
    start = time.perf_counter()
    faces = param.cut.faces
    height = float(param.modulus)
    # Work in the conformal metric: x = u, y = v * modulus.
    scale = np.array([1.0, height])
    points = param.vertex_uv * scale
    shifts = np.round(param.face_uv[..., 0] - param.vertex_uv[faces, 0])
    shift2 = np.stack([shifts, np.zeros_like(shifts)], axis=-1)
    on_cut = np.zeros(len(points), bool)
    on_cut[np.concatenate(param.cut.loops)] = True

    a3 = _surface_areas(vertices[param.cut.kept], faces)
    a2 = np.abs(signed_areas_2d(param.face_uv * scale))
    with np.errstate(divide="ignore"):
        target = np.exp(alpha * np.log(a3 / a3.sum()) + (1 - alpha) * np.log(a2 / a2.sum()))
    target = np.where(np.isfinite(target), target, 0.0)
    target /= target.sum()

    def spread(p: np.ndarray) -> tuple[float, float]:
        ratio = log_area_ratio(p[faces] + shift2, target)
        ok = np.isfinite(ratio)
        lo, hi = _weighted_percentiles(ratio[ok], a3[ok], [1, 99])
        return float(lo), float(hi)

    g = _grid(grid, height)
    flipped_before = signed_areas_2d(points[faces] + shift2) <= 0
    lo, hi = spread(points)
    history = [(lo, hi)]
    strength = 1.0
    for _ in range(max_passes):
        if max(-lo, hi) <= tolerance:
            break
        corners = points[faces] + shift2
        current = np.maximum(np.abs(signed_areas_2d(corners)), 1e-300)
        for _ in range(PASS_REFINEMENTS + 1):
            # Equalize target^s current^(1 - s): the pass removes the fraction
            # s of the log area ratio; a smaller s is a milder map.
            mass = np.exp(
                strength * np.log(np.maximum(target, 1e-300))
                + (1 - strength) * np.log(current / current.sum())
            )
            mass = np.where(target > 0, mass, 0.0)
            flow = _DiffusionFlow(deposit(*_sample_faces(corners, mass / mass.sum(), g), g), g)
            moved, _ = _advect(flow, points, on_cut, STEP_FRACTION)
            trial = points + moved
            flips = (signed_areas_2d(trial[faces] + shift2) <= 0) & ~flipped_before
            if not flips.any():
                break
            strength /= 2
        else:
            break  # even a mild pass folds a face: keep the last bijective map
        new_lo, new_hi = spread(trial)
        if max(-new_lo, new_hi) >= 0.95 * max(-lo, hi) and strength == 1.0:
            break
        points, lo, hi = trial, new_lo, new_hi
        history.append((lo, hi))
        strength = min(1.0, 2 * strength)

    still = signed_areas_2d(points[faces] + shift2) <= 0
    if still.any():
        points = _untangle(points, faces, shifts, still, on_cut)
        still = signed_areas_2d(points[faces] + shift2) <= 0
        if still.any():
            _raise_flips(points, faces, shift2, still, height, "the area-equalized map")
    vertex_uv = points / scale
    vertex_uv[:, 0] %= 1.0
    vertex_uv[on_cut, 1] = np.round(vertex_uv[on_cut, 1])
    face_uv = points[faces] / scale + shift2
    face_uv[..., 0] -= np.floor(face_uv[:, :1, 0])
    return dataclasses.replace(
        param,
        vertex_uv=vertex_uv,
        face_uv=face_uv,
        seconds=param.seconds + time.perf_counter() - start,
    )


def _raise_flips(points, faces, shift2, flips, height, what) -> None:
    where = np.flatnonzero(flips)
    v = (points[faces[where]] + shift2[where])[..., 1] / height
    raise ParameterizationError(
        f"{what} flips {len(where)} triangle(s): faces {where[:8].tolist()}"
        f"{' ...' if len(where) > 8 else ''}, v in [{v.min():.4f}, {v.max():.4f}]"
    )
