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

#: Fraction of the surface area removed by the cut at each end.  Chosen by
#: ``python -m bench.param --cut-study`` (lossless 16-bit GI at 256 x 256,
#: d_r / bbox diagonal, for cut areas 0, 0.001, 0.002, 0.005, 0.01, 0.02, 0.05):
#: spot 1.82e-3 .. 1.37e-3 (0.005), 1.17e-3 (0.01), 1.04e-3 (0.02), 1.31e-3 (0.05);
#: nefertiti 1.02e-3 .. 6.2e-4 (0.005), 4.8e-4 (0.01), 5.4e-4 (0.02), 4.6e-4 (0.05);
#: armadillo 0.049 .. 0.055 throughout (its limbs, not the cuts, dominate).
#: 0.01 is at or near the best on all three while the disks carry only
#: 2-4.5 % of the vertices outside the image (0.02 doubles that for little).
DEFAULT_CUT_AREA = 0.01
#: The cut area each map uses unless told (``--cut-area``).  The stretch map
#: spreads the ends' neighbourhoods itself, so its cuts can be tiny: then the
#: grid mesh's flat caps cover almost nothing (lossless GI-512 grid-mesh
#: point-to-surface RMS, cut area 0.01 -> 0.0005: spot 3.5e-3 -> 1.7e-4,
#: nefertiti 1.6e-3 -> 8.7e-5, koala 2.6e-3 -> 1.1e-4, at the same d_r).
CUT_AREA_BY_MAP = {"conformal": DEFAULT_CUT_AREA, "stretch": 0.0005, "isometric": 0.0005}
#: The map of the strip by default (``--param``): the conformal map spreads limbs
#: over almost no pixels; see :mod:`sgi.codec.param.stretch` and bench.param.
#: ``"isometric"`` is the stretch map, with the isometric phase where its
#: stretch is high (:data:`sgi.codec.param.rectangle.ISOMETRIC_ABOVE_STRETCH`).
DEFAULT_MAP = "isometric"
#: The cut axis by default (``--cut-axis``; ``"auto"``: chosen by measured stretch).
DEFAULT_CUT_AXIS = "auto"

#: An edge is flipped during the Ricci flow when ``cos a + cos b`` of its two
#: opposite angles is below minus this (0 would flip back and forth on
#: cocircular quads).
DELAUNAY_FLIP_TOL = 1e-12

#: JPEG 2000 rate control: a lossy codestream may miss its byte target by at
#: most this fraction (either way); issue 4 asks for 5 %.
JP2K_RATE_TOLERANCE = 0.05

#: Encodes the rate-control search may spend on one image before it gives up.
JP2K_MAX_RATE_ITERATIONS = 12

#: Wavelet resolution levels at most (fewer when a tile is smaller than 2**(n-1)).
JP2K_MAX_RESOLUTIONS = 6

#: A lossy decode may fall at most this many dB below the image of per-tile,
#: per-channel means (a few bytes a tile), or the encode counts as OpenJPEG's
#: rate-allocation collapse.  Measured (``bench.jp2k_tiles`` image, SOP/EPH
#: encodes): collapses at 7.2 and 4.1 dB below it with 32 and 64 pixel
#: tiles; honest encodes at 1.6-2.6 dB above it at the smallest budgets that
#: fit, and 0.06 dB above it on white noise.
JP2K_COLLAPSE_MARGIN_DB = 0.5

#: Rungs (log2 of the ratio, relative to the uniform one) of the encodes from
#: which :func:`sgi.codec.jp2k.encode_lossy` picks each tile's rate.
JP2K_TILE_LADDER = (-3.0, -2.0, -1.5, -1.0, -0.5, 0.0, 0.5, 1.0, 2.0)

#: Default side of the square JPEG 2000 tiles (GOM slices).  Chosen by
#: ``python -m bench.jp2k_tiles`` (spot, 256 x 256, rate per tile): bytes for
#: the PSNR the untiled image reaches at 0.2 / 0.4 / 0.8 bpp are 1.36 / 1.26 /
#: 1.18 x with 128-pixel tiles, 2.64 / 2.12 / 1.76 x with 64 and 7.0 / 5.0 /
#: 3.7 x with 32 (which cannot fit 0.2 bpp at all).  128 keeps the cost near a
#: quarter while a 256 x 256 layer still has 4 slices and a 512 x 512 one 16.
JP2K_DEFAULT_TILE_SIZE = 128

#: Tile side for ``.sgi`` files and the rate-distortion study, where nothing
#: is lost in transit (0: each layer is one tile).  Measured on the real layer
#: images by ``python -m bench.layer_tiles`` (spot; bytes for the untiled
#: image's PSNR at 0.2 / 0.4 / 0.8 bpp): 128-pixel tiles cost 1.61 / 1.57 /
#: 1.37 x on a 256 x 256 GI, 2.10 / 1.72 / 1.42 x on a 512 x 512 GI, 1.29 /
#: 1.21 / 1.17 x on SGI 128/128/256's top layer and 1.40 / 1.26 / 1.19 x on
#: SGI 256/512's; 256-pixel tiles 1.37 / 1.24 / 1.14 x on the 512 GI.  End
#: to end that is GI-512's d_H at 0.1 bpp 2.65 x (128 tiles) and 1.47 x (256)
#: the untiled one's.  Streaming keeps JP2K_DEFAULT_TILE_SIZE (128): the GOM
#: slices that loss conceals need several tiles per layer, and 256 would make
#: every 256 x 256 layer a single slice.
FILE_TILE_SIZE = 0

#: The one default budget of every command that encodes (``sgi encode``,
#: ``sgi-server``, ``sgi sweep``, ``sgi demo``): bits per pixel of the
#: highest-resolution layer (``--bpp``; what it counts, the whole file or the
#: layers, is each command's ``--budget-scope``).  Chosen by encoding the
#: shared meshes with the server's defaults (64/64/128 layers, 32-pixel tiles,
#: the layers' budget, --objective normal --progressive) at 2, 4 and 12 bpp
#: and measuring each refinement's point-to-surface RMS to the original
#: (``sgi eval --upto-layer 1, 2, 3``; 1e-3 of the unit cube).  At 2 bpp the
#: third refinement is within 6 % of the second on every mesh measured (Spot
#: 3.81 -> 3.64, scorpion 7.88 -> 7.83), a step no one sees; at 4 the
#: scorpion's still is (4.83 -> 4.75; armadillo 3.30 -> 2.77); at 12 each
#: step is at least twice as close as the one before on all six (Spot 7.64 ->
#: 1.67 -> 0.57, koala 6.10 -> 1.60 -> 0.55, scorpion 12.8 -> 4.55 -> 2.16,
#: hand 13.1 -> 1.66 -> 0.37, armadillo 7.68 -> 2.89 -> 1.17, Nefertiti 10.3
#: -> 1.04 -> 0.41).
#: At 12 bpp Spot's stream is 24.6 kB of layers, about 90 of the demo's
#: 400-byte datagrams, enough for 5 % loss to show (``sgi demo``, seed 6:
#: 4.9 % measured), so the demo needs no budget of its own.
DEFAULT_BPP = 12.0
#: The most bytes a stream's base layer (layer 1's codestream) gets: the first
#: preview waits for all of it (issue 14: <= 4 KB, about 16 ms at 2 Mbit/s).
#: At :data:`DEFAULT_BPP` the split search gave Spot's layer 1 a quarter of the
#: 24.6 kB (6.1 kB) and every shared mesh 6.1-6.2 kB; ``sgi-server`` passes this
#: cap to its encodes (``sgi encode --base-bytes``), which clips layer 1's share.
DEFAULT_BASE_BYTES = 4096
