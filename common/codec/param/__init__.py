"""Parameterization of a closed genus-0 mesh to a periodic rectangle: conformal, then stretch.

The paper, section 3.2 and Figure 3: two cuts make the surface a topological
cylinder M'; discrete Ricci flow gives it a flat metric conformal to the
original one; the flat surface is laid out in the plane and mapped to a
rectangle that is periodic in one direction.

How each step is done, and why
------------------------------
Cuts.  Each cut removes a small geodesic disk around one end of the model
(:func:`cut_disks`).  The disk's interior vertices are not in the image; the
decoder carries them explicitly (:attr:`CutMesh.removed`), so every input
vertex is reconstructed.  A disk rather than a slit because then each cut
is one loop of ordinary boundary vertices with one target each (slits were
not tried).  The disk is grown until no edge of the remaining surface is a
chord of its boundary (such an edge would have to lie along the straight
cut).  The ends are the extremes of the principal axis (or a geodesically
farthest pair) unless the caller names them.

Metric.  Discrete conformal ("Yamabe") flow with vertex scaling,
``l_ij = exp((u_i + u_j) / 2) l0_ij`` (Luo 2004), solved by Newton's method on
the convex energy of Springborn, Schroeder and Pinkall (2008), whose gradient
is the curvature error and whose Hessian is the cotangent Laplacian of the
current metric (the Newton form of Jin, Kim, Luo and Gu 2008).  Vertex
scaling alone cannot reach the flat metric on nefertiti (its 177-degree
triangles break the triangle inequality on the way), so the flow keeps the
triangulation intrinsically Delaunay with Ptolemy flips (Gillespie,
Springborn and Crane 2021, the discrete conformal equivalence of Bobenko,
Pinkall and Springborn 2015): the curvature error is that of this intrinsic
triangulation, and the image of the *input* triangles is the straight-line
map through the flat vertex positions (its flips are counted, and are zero
on the shared meshes).  The target is
the *flat cylinder*: Gaussian curvature 0 at interior vertices and geodesic
curvature 0 at boundary vertices.  This is the uniform flat metric of the
paper pulled back by the log map: the paper's annulus with total geodesic
curvature 2 pi and -2 pi on its two circles is ``exp`` of this cylinder.
Solving for the cylinder directly has two advantages: the targets are fixed
numbers (constant geodesic curvature *per unit length* on a circle would make
the targets depend on u), and the layout is the rectangle itself, with
straight boundaries, so no curved image of a straight edge has to be
approximated.  :func:`canonical_annulus` gives the paper's annulus (Fig. 3c).
The paper's Moebius step (nested circles to concentric ones) has no place
here: this annulus is canonical by construction.

Note on the paper's last step: it writes ``psi(z) = |z| + i arg z``; the
conformal map from an annulus to a rectangle is ``log z = log|z| + i arg z``
(``|z|`` is not conformal).  We use ``log``.

Large meshes.  Above :data:`~sgi.codec.param.rectangle.COARSE_ABOVE_VERTICES`
vertices the flow and the stretch map run on a copy of the cut cylinder
decimated to about 30k vertices (a subset of its vertices, its loops and
topology kept) and the map is carried back by closest-point projection, three
mean-value sweeps and a fold repair; the isometric phase, where it runs,
runs on the full mesh.  Nefertiti subdivided to 140k: lossless GI-512 d_r
1.287e-4 on every vertex against 1.336e-4 carried, 32.6 s against 8.8 s CPU.

Layout.  Each face is placed in its own frame from its flat edge lengths;
the rigid motions between neighbouring faces are composed along a spanning
tree of the dual graph by pointer doubling (no Python loop over faces).  On
the flat cylinder the composed motions disagree across the tree's cut only
by one translation T, the period; rotating T onto the x axis gives the strip.

The package, one step per module: :mod:`~sgi.codec.param.cut` (the cuts),
:mod:`~sgi.codec.param.flow` (intrinsic triangulation and Ricci flow),
:mod:`~sgi.codec.param.layout` (faces in the plane),
:mod:`~sgi.codec.param.stretch` (the stretch-minimizing map of the strip),
:mod:`~sgi.codec.param.isometric` (its direction-aware, flip-free last phase),
:mod:`~sgi.codec.param.decimate` (a coarse copy of a large cut cylinder),
:mod:`~sgi.codec.param.coarse` (that copy's map carried to the full mesh),
:mod:`~sgi.codec.param.rectangle` (the strip, the annulus and
:func:`parameterize`, the whole pipeline) and
:mod:`~sgi.codec.param.quality` (the measures).  The names below are its
interface; import them from here, the modules are its implementation.
"""

from sgi.codec.param.cut import (
    CUT_AXES,
    CutMesh,
    boundary_loops,
    cut_disks,
    cut_ends,
    edge_table,
    face_areas,
)
from sgi.codec.param.flow import FlowResult, IntrinsicTriangulation, ricci_flow, triangle_angles
from sgi.codec.param.layout import layout_faces, signed_areas_2d
from sgi.codec.param.quality import quality, quasi_conformal_ratios
from sgi.codec.param.rectangle import (
    MAPS,
    Parameterization,
    canonical_annulus,
    parameterize,
    unwrap_faces,
)

__all__ = [
    "CUT_AXES",
    "MAPS",
    "CutMesh",
    "FlowResult",
    "IntrinsicTriangulation",
    "Parameterization",
    "boundary_loops",
    "canonical_annulus",
    "cut_disks",
    "cut_ends",
    "edge_table",
    "face_areas",
    "layout_faces",
    "parameterize",
    "quality",
    "quasi_conformal_ratios",
    "ricci_flow",
    "signed_areas_2d",
    "triangle_angles",
    "unwrap_faces",
]
