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
