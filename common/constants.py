"""Tolerances in one place.

Lengths are relative to the mesh's bounding-box diagonal unless said otherwise.
"""

#: Two vertices closer than this (relative to the diagonal) are duplicates.
DUPLICATE_VERTEX_TOL = 1e-12

#: A face whose area is below this times diagonal**2 is degenerate.
DEGENERATE_AREA_TOL = 1e-14

#: Largest boundary loop (in edges) that ``--repair`` fills with a fan.
MAX_REPAIR_HOLE_EDGES = 32

#: Floor on twice the triangle area used in cotangents, relative to the
#: product of the two edge lengths, so a sliver gives a large finite weight
#: rather than inf or NaN.
COT_SINE_FLOOR = 1e-12

#: Ricci flow stops when every vertex's curvature error is at most this (radians).
RICCI_CURVATURE_TOL = 1e-8

#: Fraction of the surface area removed by the cut at each end (measured: see
#: the cut-size study in bench/param.py and common/param.py).
DEFAULT_CUT_AREA = 0.005

#: An edge is flipped during the Ricci flow when ``cos a + cos b`` of its two
#: opposite angles is below minus this (0 would flip back and forth on
#: cocircular quads).
DELAUNAY_FLIP_TOL = 1e-12
