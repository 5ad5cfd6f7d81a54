"""What the client leaves behind for every refinement of a model, and at the end.

A refinement is one decode of what has arrived so far (a layer newly
recovered, or the deadline reached with concealed slices).  For each one
:class:`RefinementWriter` writes, into the output directory,

- ``refine-NN.png``: an offscreen render (pyrender over OSMesa), drawn by the
  render child of :mod:`client.render_worker`;
- ``refine-NN.ply`` and ``refine-NN.glb``: the decoded mesh in the input's units;
- one line of ``progress.jsonl``: time since the request, layers complete,
  packets received / lost / recovered, slices concealed, the files written;

and, with :meth:`RefinementWriter.finish`, ``summary.json``: the totals, the
time to the first preview and the time to the final quality.

Every file is written to a temporary name and renamed, so a reader (a
browser, a sweep script) never sees half a PNG or half a JSON line.  The
work is blocking (a render is about 0.1-0.3 s a frame, waited for on a pipe
with the GIL released): call it through ``asyncio.to_thread`` from an event
loop.  A render child that dies or hangs costs the renders, not the run: the
meshes and progress lines go on, and the summary says how many renders are
missing and why.
"""

from __future__ import annotations

import json
import os
import threading
import time
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from sgi.client.glb import glb_bytes
from sgi.client.render_worker import RenderWorker, RenderWorkerError, release_freed_memory
from sgi.codec.geometry_image import grid_faces
from sgi.codec.mesh import Normalization, ply_bytes
from sgi.codec.model import DecodedModel
from sgi.files import write_atomic

#: Counters a refinement reports; the session supplies them (missing ones are 0).
COUNTERS = (
    "packets_received",
    "packets_lost",
    "packets_recovered",
    "slices_concealed",
)
DEFAULT_RENDER_SIZE = (640, 480)
#: The most image samples a render draws of a grid-only decode.  The full grid
#: of a 1024 x 1024 model (2M faces) took pyrender/OSMesa 584 MB more, a 512 x 512
#: one about 200 MB (trimesh's smooth normals; issue 15).  Spot fills 73,475 of a
#: 640 x 480 frame's pixels; against the full grid's picture its strided subgrids
#: (/tmp/clientmem/quality.py) keep the silhouette's IoU at 0.99977 (512^2),
#: 0.99789 (256^2, 132k faces) and 0.99023 (128^2), with 0.11 %, 0.59 % and 2.0 %
#: of those pixels more than 16 levels off.  256^2 is 1.8 faces a covered pixel.
RENDER_GRID_SAMPLES = 256 * 256
#: Rows a chunk when the vertices are carried to the input's units.
CHUNK_ROWS = 1 << 16


def render_grid(
    decoded: DecodedModel, max_samples: int = RENDER_GRID_SAMPLES
) -> tuple[np.ndarray, np.ndarray]:
    """The mesh a render draws of ``decoded``: ``(vertices (k, 3) unit cube, faces (f, 3))``.

    A grid-only decode of more than ``max_samples`` image samples is drawn as
    the closed grid mesh of a strided subgrid: every s-th row and column of
    the ``h x w`` image, s the least stride that leaves at most about
    ``max_samples``, plus the last row (where the mesh's cap closes) and the
    decode's own two cap centres.  Every other decode is drawn whole.
    """
    if not decoded.grid_only:
        return decoded.vertices, decoded.faces
    h, w = decoded.image.shape[:2]
    if h * w <= max_samples:
        return decoded.vertices, decoded.faces
    s = int(np.ceil(np.sqrt(h * w / max_samples)))
    rows = np.arange(0, h, s)
    if rows[-1] != h - 1:
        rows = np.append(rows, h - 1)
    cols = np.arange(0, w, s)  # the seam welds the last column to column 0
    hr, wc = len(rows), len(cols)
    vertices = np.empty((hr * wc + 2, 3))
    vertices[: hr * wc] = decoded.image[rows][:, cols].reshape(hr * wc, 3)
    vertices[hr * wc :] = decoded.vertices[h * w : h * w + 2]
    return vertices, grid_faces(wc, hr)


def input_units(normalization: Normalization, vertices: np.ndarray) -> np.ndarray:
    """``(n, 3) float32``: unit-cube ``vertices`` in the input's units, a chunk of rows at a time.

    The meshes store float32; carrying all of a 1024 x 1024 grid at once took
    a float64 copy and a temporary (48 MB) where this takes the result (12 MB).
    """
    out = np.empty((len(vertices), 3), np.float32)
    for a in range(0, len(vertices), CHUNK_ROWS):
        out[a : a + CHUNK_ROWS] = normalization.from_unit(vertices[a : a + CHUNK_ROWS])
    return out


def one_layer_more(manifest, units: Mapping[int, bytes], refined_layers: int) -> tuple[dict, bool]:
    """The units of the next refinement: one layer more than ``refined_layers``.

    Layers can arrive faster than a refinement is rendered (a 4 kB model is
    16 ms at 2 Mbit/s, a render about 0.4 s), and a refinement of everything
    that is there would show the first layer and then the model (issue 16:
    one refinement per layer).  When more than ``refined_layers + 1`` layers
    are complete, returns the side units and those layers' alone, and True
    (refine again after it); otherwise ``units`` as given, and False.
    ``manifest`` is a :class:`sgi.transport.streaming.Manifest`; ``units``
    maps unit ids to bytes.
    """
    from sgi.transport.streaming import layers_complete

    have = np.zeros(manifest.n_units, dtype=bool)
    have[[u for u in units if 0 <= u < manifest.n_units]] = True
    complete = layers_complete(manifest, have)
    if complete <= refined_layers + 1:
        return dict(units), False
    kept = set(manifest.side_units.tolist())
    for k in manifest.sent_layers[: refined_layers + 1]:
        kept.update(manifest.layer_units(k).tolist())
    return {u: d for u, d in units.items() if u in kept}, True


@dataclass(frozen=True)
class Refinement:
    """One line of ``progress.jsonl``.

    ``seconds`` counts from the request to the moment the files were on disk,
    ``preview_seconds`` to the moment the render was (so a render's cost is
    part of both, as it is for a person watching); without renders the two agree.
    The stages behind ``preview_seconds``: ``decode_seconds`` (the caller's),
    ``render_seconds`` (the render child's offscreen render, with the mesh's
    trip down the pipe and the PNG's back) and ``png_seconds`` (the PNG's
    encode in the child and its files on disk here); what is left of it is
    the time until the refinement's units were there, and its wait for the
    writer.  ``render_error`` says why a refinement that should have had a
    render has none (``png`` is then None).
    """

    index: int
    seconds: float
    layers_complete: int
    layers_total: int
    layers_used: int
    packets_received: int = 0
    packets_lost: int = 0
    packets_recovered: int = 0
    slices_concealed: int = 0
    final: bool = False
    preview_seconds: float | None = None
    png: str | None = None
    ply: str | None = None
    glb: str | None = None
    decode_seconds: float = 0.0
    render_seconds: float = 0.0
    png_seconds: float = 0.0
    render_error: str | None = None
    extra: dict = field(default_factory=dict)

    def to_json(self) -> dict:
        record = asdict(self)
        record.update(record.pop("extra"))
        return record


class RefinementWriter:
    """Writes the renders, meshes and progress lines of one client run.

    Parameters
    ----------
    out_dir : path
        Created if missing.  Files of an earlier run there are overwritten
        refinement by refinement; ``progress.jsonl`` is started afresh.
    started : float
        ``time.monotonic()`` of the request; every ``seconds`` counts from it.
    render_size : (width, height), or None to skip the renders.
    meshes : write the PLY and GLB of every refinement (the final one always).
    view_direction : camera direction, as in :func:`common.render.render_mesh`.
    startup_seconds : what the client spent before the request (the renderer's
        start), reported in the summary.
    renderer : the :class:`~client.render_worker.RenderWorker` that draws the
        renders (the client's, started before its request).  Without one, a
        writer with a ``render_size`` starts its own and closes it in
        :meth:`finish` (or :meth:`close`).
    """

    def __init__(
        self,
        out_dir: str | os.PathLike,
        started: float | None = None,
        render_size: tuple[int, int] | None = DEFAULT_RENDER_SIZE,
        meshes: bool = True,
        view_direction: tuple[float, float, float] = (0.0, 0.0, 1.0),
        startup_seconds: float = 0.0,
        renderer: RenderWorker | None = None,
    ):
        self.out_dir = Path(out_dir)
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self.started = time.monotonic() if started is None else started
        self.render_size = render_size
        self.meshes = meshes
        self.view_direction = view_direction
        self.startup_seconds = float(startup_seconds)
        self.refinements: list[Refinement] = []
        #: The first render failure's message (None while every render came), and
        #: how many refinements have no render because of one.
        self.render_error: str | None = None
        self.renders_missing = 0
        self.progress_path = self.out_dir / "progress.jsonl"
        self.progress_path.write_text("")
        self._owns_renderer = renderer is None and render_size is not None
        self.renderer = RenderWorker(size=render_size).start() if self._owns_renderer else renderer
        # Refinements may come from worker threads; one writes at a time.
        self._lock = threading.Lock()

    def write(
        self,
        decoded: DecodedModel,
        layers_complete: int,
        counters: Mapping[str, int] | None = None,
        final: bool = False,
        decode_seconds: float = 0.0,
        extra: Mapping | None = None,
    ) -> tuple[Refinement, bytes | None]:
        """Write one refinement; returns its record and the PNG bytes (None without a render).

        Parameters
        ----------
        decoded : the decode of what has arrived (unit-cube vertices plus normalization).
        layers_complete : layers fully recovered by the FEC so far.
        counters : the session's ``packets_received``, ``packets_lost``,
            ``packets_recovered`` and ``slices_concealed``.
        final : the last refinement of the run (its meshes are always written).
        extra : more fields for the progress line (plain JSON values).

        A render that fails (:class:`~client.render_worker.RenderWorkerError`)
        leaves the refinement without a PNG and its reason in the record's
        ``render_error``; the meshes and the progress line are written all the same.
        """
        counters = dict(counters or {})
        unknown = set(counters) - set(COUNTERS)
        if unknown:
            raise ValueError(f"unknown counters {sorted(unknown)}; known: {COUNTERS}")
        with self._lock:
            index = len(self.refinements) + 1
            stem = f"refine-{index:02d}"
            names: dict[str, str | None] = {"png": None, "ply": None, "glb": None}
            png = render_error = None
            render_seconds = png_seconds = 0.0
            preview_seconds = None
            if self.render_size is not None:
                t0 = time.perf_counter()
                drawn, drawn_faces = render_grid(decoded)
                try:
                    frame = self.renderer.render(
                        drawn, drawn_faces, self.render_size, self.view_direction
                    )
                except RenderWorkerError as exc:
                    frame, render_error = None, str(exc)
                    self.render_error = self.render_error or render_error
                    self.renders_missing += 1
                drawn = drawn_faces = None
                t1 = time.perf_counter()
                if frame is not None:
                    render_seconds = t1 - t0 - frame.png_seconds
                    png = frame.png
                    names["png"] = f"{stem}.png"
                    write_atomic(self.out_dir / names["png"], png)
                    write_atomic(self.out_dir / "latest.png", png)
                    preview_seconds = time.monotonic() - self.started
                    png_seconds = frame.png_seconds + time.perf_counter() - t1
            if self.meshes or final:
                # One float32 copy in the input's units serves both files; each
                # file's buffer is freed before the next is filled (issue 15).
                vertices = input_units(decoded.normalization, decoded.vertices)
                for suffix, to_bytes in (("ply", ply_bytes), ("glb", glb_bytes)):
                    names[suffix] = f"{stem}.{suffix}"
                    write_atomic(self.out_dir / names[suffix], to_bytes(vertices, decoded.faces))
                vertices = None
                release_freed_memory()
            seconds = time.monotonic() - self.started
            record = Refinement(
                index=index,
                seconds=seconds,
                preview_seconds=seconds if preview_seconds is None else preview_seconds,
                layers_complete=int(layers_complete),
                layers_total=len(decoded.header["layers"]),
                layers_used=int(decoded.layers_used),
                final=bool(final),
                decode_seconds=float(decode_seconds),
                render_seconds=render_seconds,
                png_seconds=png_seconds,
                render_error=render_error,
                extra=dict(extra or {}),
                **{k: int(v) for k, v in counters.items()},
                **names,
            )
            with open(self.progress_path, "a") as f:
                f.write(json.dumps(record.to_json()) + "\n")
            self.refinements.append(record)
            return record, png

    def glb_path(self, record: Refinement) -> Path | None:
        """Where ``record``'s GLB is (None if none was written), e.g. for the live preview."""
        return None if record.glb is None else self.out_dir / record.glb

    def close(self) -> None:
        """End the render child if this writer started it (else nothing); idempotent."""
        if self._owns_renderer and self.renderer is not None:
            self.renderer.close()

    def finish(self, totals: Mapping) -> dict:
        """Write ``summary.json`` and return it.

        ``totals`` are the session's end figures (packets, bytes, layers,
        whether the deadline cut the run short, ...).  The summary adds the
        time to the first preview (the first refinement's render on disk) and
        to the final quality (the last refinement's files on disk), both in
        seconds from the request, and ``startup_seconds``; with renders, the
        first render failure (``render_error``, None if none), how many
        refinements have no render (``renders_missing``) and the render
        child's peak RSS in MiB (``render_worker_peak_rss_mb``).
        """
        with self._lock:
            first = self.refinements[0] if self.refinements else None
            last = self.refinements[-1] if self.refinements else None
            summary = {
                **dict(totals),
                "refinements": len(self.refinements),
                "startup_seconds": self.startup_seconds,
                "time_to_first_preview": None if first is None else first.preview_seconds,
                "time_to_final_quality": None if last is None else last.seconds,
                "final_layers_used": None if last is None else last.layers_used,
                "final_mesh": None if last is None else last.ply,
            }
            if self.render_size is not None:
                summary["render_error"] = self.render_error
                summary["renders_missing"] = self.renders_missing
                summary["render_worker_peak_rss_mb"] = self.renderer.peak_rss_mb
            self.close()
            write_atomic(
                self.out_dir / "summary.json", (json.dumps(summary, indent=2) + "\n").encode()
            )
            return summary
