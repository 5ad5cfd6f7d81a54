"""Live preview of the refinements: a small HTTP/1.1 server with an MJPEG stream.

``GET /`` is a page showing ``<img src="/stream.mjpg">`` (set once the page has
loaded) and the status line;
``GET /stream.mjpg`` is ``multipart/x-mixed-replace`` JPEG that sends each
frame the moment it is published; ``GET /frame.jpg`` is the latest frame;
``GET /status`` is JSON (frames published, the latest frame's number and the
caller's ``info`` about it, the number of the frame whose mesh is served,
viewers, and whether the stream is complete).

The page also has a 3D view one can turn: ``GET /mesh.glb`` is the latest
refinement's mesh (the GLB the client writes, handed to
:meth:`~PreviewServer.publish_jpeg` with its frame; header ``X-Refinement``
says whose), drawn by three.js with its OrbitControls, both vendored with
their licence in ``static/`` (``GET /static/NAME`` serves only those files,
:data:`STATIC_FILES`; nothing is fetched from elsewhere, so the page works
offline).  The page loads the mesh again at each refinement and keeps the
camera the user has turned to; without WebGL it hides the 3D view and the
MJPEG image is the preview.
Below them, a timeline of the stream: ``GET /timeline`` is JSON of the
packets received, lost and recovered by FEC so far, sampled over time from
the counters the caller hands :meth:`~PreviewServer.watch` (the client's
``ClientSession.counters``) and kept in a :class:`PacketTimeline`, with the
time of each refinement published; ``static/timeline.js`` draws it on a
canvas.  The 3D view starts from the renders' view (``view``, azimuth and
elevation in degrees, as ``sgi-client --view``), framed as
:func:`sgi.render.fit_camera` frames them, so it matches the MJPEG image until
it is turned.
When the caller says the stream is :meth:`~PreviewServer.complete`, the page
says so, swaps the stream for the final still (``/frame.jpg?n=N``), which it
keeps showing after the server has gone, and stops polling;
:meth:`~PreviewServer.linger` keeps the server up until a page has fetched
that still, or for a time.  Requests are parsed by h11; Pillow encodes.

Nothing a browser does can grow the process, and no one can lock the others
out: request heads are bounded (:data:`MAX_REQUEST_HEAD`, 431 beyond); a
connection that sends no complete request head within ``request_timeout`` (in
all, however slowly it trickles) is dropped; an address holds at most
``max_per_address`` connections and all together at most ``max_connections``,
and when either is full the connection that has waited longest for its request
head is closed to make room (only when none is waiting is a newcomer refused,
503), so idle connections, however many and however often reopened, cannot
keep a request out; stream viewers are capped (503 beyond), and a viewer holds
at most the frame being written plus the *latest* one waiting -- a slow or
stalled browser skips frames instead of queueing them, and one that takes
more than ``send_timeout`` to accept a frame is disconnected.

Against DNS rebinding (a page of another site whose name is made to resolve
to this address), a request whose ``Host`` is not an IP literal, ``localhost``
(or a name under ``.localhost``), the bound host or one of ``allowed_hosts``
is refused with 421.

Usage::

    preview = PreviewServer("127.0.0.1", 8080, view=(30.0, 20.0))
    await preview.start()
    preview.watch(session.counters)  # on the event loop; sampled until complete()
    preview.publish(png_bytes_or_rgb_array, info={"layers": 2})
    preview.publish_jpeg(jpeg, (width, height), {"layers": 3}, mesh="out/refine-02.glb")
    preview.complete()
    await preview.linger(5.0)
    await preview.close()

:func:`encode_jpeg` does the image work and touches no event-loop state, so
a caller that wants it off the loop runs it in a thread and hands the result
to :meth:`PreviewServer.publish_jpeg`.
"""

from __future__ import annotations

import asyncio
import contextlib
import html
import io
import ipaddress
import json
import math
import os
import time
from collections import Counter, deque
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from http import HTTPStatus
from importlib import resources
from pathlib import Path
from typing import Any

import h11
import numpy as np
from PIL import Image

from sgi.errors import ConfigError
from sgi.render import DEFAULT_VIEW, FILL, YFOV, view_direction

#: Longest request line plus headers accepted, in bytes.
MAX_REQUEST_HEAD = 8192
#: Multipart boundary of the MJPEG stream (long, so no JPEG contains it).
BOUNDARY = b"sgi-preview-frame-5f0c27e9b1d4"
#: What follows each frame: the boundary, and the next part's header at once.
#: Chromium shows a part only once the next part's header is complete, so
#: sending it ahead (parts are delimited by the boundary, not by a length)
#: makes each frame appear the moment it is published.
PART_SEPARATOR = b"\r\n--" + BOUNDARY + b"\r\nContent-Type: image/jpeg\r\n\r\n"
#: Largest mesh the 3D view is sent, in bytes (a 512 x 512 geometry image's GLB is about 9 MB).
MAX_MESH_BYTES = 64 * 1024 * 1024
#: Samples a timeline keeps; beyond, every other older one is dropped (its shape stays).
MAX_TIMELINE_SAMPLES = 2048
#: Refinements a timeline keeps (the latest ones).
MAX_TIMELINE_REFINEMENTS = 512
#: Seconds between two samples of the watched counters.
TIMELINE_INTERVAL = 0.05
#: A sample of the counters may take 1/this of the time between samples, at most.
SAMPLING_SHARE_INVERSE = 20
#: The counters a timeline samples, as ``ClientSession.counters()`` names them.
TIMELINE_COUNTERS = ("packets_received", "packets_lost", "packets_recovered")
#: The files ``GET /static/NAME`` serves (package data of sgi.client), and their types.
STATIC_FILES = {
    "three.module.min.js": "text/javascript; charset=utf-8",
    "OrbitControls.js": "text/javascript; charset=utf-8",
    "viewer.js": "text/javascript; charset=utf-8",
    "timeline.js": "text/javascript; charset=utf-8",
    "LICENSE.three": "text/plain; charset=utf-8",
}


class PacketTimeline:
    """Packets received, lost and recovered over time, and when each refinement came.

    Sans I/O: the caller hands it counts and times (seconds since the
    request) and it keeps them, bounded.  A sample is kept only when a count
    changed, so an idle stream adds nothing; past :data:`MAX_TIMELINE_SAMPLES`
    every other older sample is dropped (the first and the latest stay, and
    the counts only ever step up, so the curve keeps its shape).

    Counts are cumulative: ``lost`` counts every packet missing from the
    sequence so far, ``recovered`` those of them whose block the FEC rebuilt
    whole anyway (``ClientSession.counters``'s meaning).
    """

    def __init__(
        self,
        max_samples: int = MAX_TIMELINE_SAMPLES,
        max_refinements: int = MAX_TIMELINE_REFINEMENTS,
    ) -> None:
        if max_samples < 2:
            raise ValueError(f"a timeline keeps at least 2 samples, not {max_samples}")
        self.max_samples = max_samples
        self.times: list[float] = []
        self.counts: list[tuple[int, int, int]] = []
        self.refinements: deque[dict[str, Any]] = deque(maxlen=max_refinements)
        self.latest = 0.0  # the latest time seen, sample or not
        self.end: float | None = None

    def sample(self, seconds: float, counters: Mapping[str, int]) -> bool:
        """Record ``counters`` (:data:`TIMELINE_COUNTERS`, missing ones 0) at ``seconds``.

        Returns whether a sample was kept (False when no count changed).
        """
        counts = tuple(int(counters.get(name, 0)) for name in TIMELINE_COUNTERS)
        seconds = max(float(seconds), self.latest)  # time never runs back
        self.latest = seconds
        if self.counts and counts == self.counts[-1]:
            return False
        self.times.append(seconds)
        self.counts.append(counts)
        if len(self.times) > self.max_samples:
            # Thin the older ones: keep the first, every other one, and the latest.
            keep = list(range(0, len(self.times) - 1, 2)) + [len(self.times) - 1]
            self.times = [self.times[i] for i in keep]
            self.counts = [self.counts[i] for i in keep]
        return True

    def refinement(self, seconds: float, frame: int, info: Any = None) -> None:
        """Refinement ``frame`` shown at ``seconds``; ``info`` may say ``layers`` and ``final``."""
        info = info if isinstance(info, Mapping) else {}
        layers = info.get("layers")
        self.refinements.append(
            {
                "frame": int(frame),
                "seconds": float(seconds),
                "layers": layers if isinstance(layers, int) else None,
                "final": bool(info.get("final", False)),
            }
        )
        self.latest = max(self.latest, float(seconds))

    def finish(self, seconds: float, counters: Mapping[str, int] | None = None) -> None:
        """The stream ended at ``seconds``, with these final ``counters`` if given."""
        if counters is not None:
            self.sample(seconds, counters)
        self.latest = max(self.latest, float(seconds))
        self.end = self.latest

    def to_json(self) -> dict[str, Any]:
        """``{"seconds", "end", "samples": {"seconds", "received", "lost", "recovered"},
        "refinements": [{"frame", "seconds", "layers", "final"}]}``."""
        received, lost, recovered = (
            (list(c) for c in zip(*self.counts, strict=True)) if (self.counts) else ([], [], [])
        )
        return {
            "seconds": round(self.latest, 4),
            "end": None if self.end is None else round(self.end, 4),
            "samples": {
                "seconds": [round(t, 4) for t in self.times],
                "received": received,
                "lost": lost,
                "recovered": recovered,
            },
            "refinements": [{**r, "seconds": round(r["seconds"], 4)} for r in self.refinements],
        }


def encode_jpeg(image: Any, quality: int = 85) -> tuple[bytes, tuple[int, int]]:
    """JPEG bytes and ``(width, height)`` of a PNG/JPEG file's bytes, an array or a PIL image.

    Parameters
    ----------
    image : bytes, (h, w, 3) or (h, w, 4) or (h, w) uint8 array, or PIL.Image.Image
        Encoded image bytes (any format Pillow reads), or pixels.  Alpha is dropped.
    quality : int
        JPEG quality, 1..95.
    """
    if isinstance(image, bytes | bytearray | memoryview):
        picture = Image.open(io.BytesIO(bytes(image)))
    elif isinstance(image, np.ndarray):
        if image.dtype != np.uint8 or image.ndim not in (2, 3):
            raise TypeError(f"pixels must be (h, w[, 3|4]) uint8, got {image.dtype} {image.shape}")
        if image.ndim == 3 and image.shape[2] not in (3, 4):
            raise TypeError(f"pixels must have 3 or 4 channels, got shape {image.shape}")
        picture = Image.fromarray(image)
    elif isinstance(image, Image.Image):
        picture = image
    else:
        raise TypeError(f"cannot show a {type(image).__name__} (PNG bytes or RGB pixels)")
    if picture.mode != "RGB":
        picture = picture.convert("RGB")
    out = io.BytesIO()
    picture.save(out, format="JPEG", quality=quality)
    return out.getvalue(), picture.size


def _static_file(name: str) -> bytes:
    """The bytes of one of :data:`STATIC_FILES`."""
    return (resources.files("sgi.client") / "static" / name).read_bytes()


def _read_mesh(path: Path) -> bytes | None:
    """A GLB file's bytes, or None if it is missing or larger than :data:`MAX_MESH_BYTES`."""
    try:
        with open(path, "rb") as f:
            if os.fstat(f.fileno()).st_size > MAX_MESH_BYTES:
                return None
            data = f.read(MAX_MESH_BYTES + 1)
    except OSError:
        return None
    return data if len(data) <= MAX_MESH_BYTES else None


class _Mesh:
    """The latest mesh: whose frame it came with, and its GLB (read from the file once)."""

    def __init__(self, number: int, source: bytes | Path) -> None:
        self.number = number
        self.path = None if isinstance(source, bytes) else source
        self.glb: bytes | None = source if isinstance(source, bytes) else None


@dataclass(frozen=True)
class _Frame:
    number: int
    jpeg: bytes
    size: tuple[int, int]
    part: bytes  # the multipart part as sent, shared by every viewer
    info: Any


class _Connection:
    """One HTTP connection: where from, and whether its request head is still awaited."""

    def __init__(self, writer: asyncio.StreamWriter, address: str) -> None:
        self.writer, self.address = writer, address
        self.waiting = True


class _Viewer:
    """One MJPEG connection: the latest frame it has not been sent yet, and a wake-up."""

    def __init__(self) -> None:
        self.waiting: _Frame | None = None
        self.ready = asyncio.Event()
        self.closed = False

    def offer(self, frame: _Frame) -> None:
        self.waiting = frame  # replaces, never queues: a slow viewer skips frames
        self.ready.set()

    def close(self) -> None:
        self.closed = True
        self.ready.set()


_PAGE = """<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>{title}</title>
<style>
body {{ font: 14px sans-serif; margin: 1em; background: #222; color: #ddd; }}
#views {{ display: flex; flex-wrap: wrap; gap: 1em; align-items: flex-start; }}
img {{ display: block; max-width: 100%; background: #000; }}
figure {{ margin: 0; }}
#view3d {{ display: block; width: 480px; height: 360px; background: #333; cursor: grab; }}
#timeline {{ display: block; width: 960px; max-width: 100%; height: 220px; background: #2a2a2a; }}
#state {{ font-size: 18px; margin: 0.5em 0; }}
.key {{ display: inline-block; width: 0.8em; height: 0.8em; margin: 0 0.3em 0 0.8em; }}
</style>
<script type="importmap">{{"imports": {{"three": "/static/three.module.min.js"}}}}</script>
<script src="/static/timeline.js"></script>
</head>
<body><h1>{title}</h1>
<p id="state">waiting for the first refinement</p>
<div id="views">
<img id="preview" alt="live preview">
<figure><canvas id="view3d" width="480" height="360" data-camera="{camera}"></canvas>
<figcaption id="view3d-state">3D view: waiting for a mesh</figcaption></figure>
</div>
<figure><canvas id="timeline" width="960" height="220"></canvas>
<figcaption id="timeline-legend">packets: none yet</figcaption></figure>
<pre id="status"></pre>
<script>
// The stream never ends: started after the load event, it does not keep the page loading.
window.addEventListener("load", () => {{
  document.getElementById("preview").src = "/stream.mjpg";
}});
// The 3D view (static/viewer.js) sets window.sgiViewer once it has a WebGL context.
// loadMesh(n) asks for refinement n's mesh; the latest one asked for is shown.
let meshWanted = 0;
let meshShown = 0;
let meshLoading = false;
async function loadMesh(number) {{
  if (typeof number === "number") meshWanted = Math.max(meshWanted, number);
  if (!window.sgiViewer || meshLoading) return;
  meshLoading = true;
  const caption = document.getElementById("view3d-state");
  try {{
    while (meshWanted > meshShown) {{
      const wanted = meshWanted;
      const answer = await fetch("/mesh.glb?n=" + wanted, {{cache: "no-store"}});
      if (!answer.ok) throw new Error("HTTP " + answer.status);
      const buffer = await answer.arrayBuffer();
      window.sgiViewer.show(buffer);
      meshShown = Math.max(wanted, Number(answer.headers.get("X-Refinement")) || 0);
      caption.textContent = "3D view: refinement " + meshShown +
        " (drag to turn, wheel to zoom, right-drag to pan)";
    }}
  }} catch (error) {{
    caption.textContent = "3D view: cannot show the mesh (" + error.message + ")";
  }}
  meshLoading = false;
}}
function describe(status) {{
  const info = status.info || {{}};
  const layers = info.layers === undefined ? "" :
    ", " + info.layers + (info.layers === 1 ? " layer" : " layers");
  const step = status.frame === null ? "" : "refinement " + status.frame + layers +
    (info.seconds === undefined ? "" : " at " + info.seconds + " s");
  if (status.complete) {{
    return status.frame === null ? "stream ended: nothing decoded"
                                 : "stream complete: " + step + " (final)";
  }}
  return status.frame === null ? "waiting for the first refinement" : "streaming: " + step;
}}
// The timeline (static/timeline.js): what it drew last is window.sgiTimelineDrawn.
async function updateTimeline() {{
  const timeline = await (await fetch("/timeline", {{cache: "no-store"}})).json();
  if (window.sgiTimeline) {{
    const drawn = window.sgiTimeline.draw(document.getElementById("timeline"), timeline);
    document.getElementById("timeline-legend").innerHTML = window.sgiTimeline.legend(drawn);
    window.sgiTimelineDrawn = drawn;
  }}
}}
async function poll() {{
  let complete = false;
  try {{
    const status = await (await fetch("/status", {{cache: "no-store"}})).json();
    document.getElementById("state").textContent = describe(status);
    document.getElementById("status").textContent = JSON.stringify(status, null, 1);
    complete = status.complete;
    // After the status: once it says complete, this timeline holds the final counts.
    await updateTimeline();
    // The mesh first: fetching the final still may end the server's linger.
    await loadMesh(status.mesh);
    if (complete && status.frame !== null) {{
      // A still of the final frame stays on the page when the server has gone.
      document.getElementById("preview").src = "/frame.jpg?n=" + status.frame;
    }}
  }} catch (error) {{}}
  if (!complete) setTimeout(poll, 250);
}}
poll();
</script>
<script type="module">
import {{ startViewer }} from "/static/viewer.js";
const canvas = document.getElementById("view3d");
const viewer = startViewer(canvas, JSON.parse(canvas.dataset.camera));
if (viewer === null) {{
  // No WebGL: the MJPEG image above is the preview.
  canvas.style.display = "none";
  document.getElementById("view3d-state").textContent = "3D view: this browser has no WebGL";
}} else {{
  window.sgiViewer = viewer;
  loadMesh();  // whatever the polls asked for before the viewer was ready
}}
</script></body></html>
"""


class PreviewServer:
    """Serve the latest render as a page and an MJPEG stream.

    Parameters
    ----------
    host, port : str, int
        Where to listen; port 0 picks a free port (see :attr:`address`).
    title : str
        Page title.
    quality : int
        JPEG quality of :meth:`publish`.
    max_connections : int
        HTTP connections at once (see the module's docstring for who makes room).
    max_per_address : int
        HTTP connections one client address may hold at once.
    max_viewers : int
        MJPEG streams at once (counted within ``max_connections``).
    request_timeout : float
        Seconds a connection may take to send its whole request head.
    send_timeout : float
        Seconds a viewer may take to accept one frame before it is dropped.
    allowed_hosts : names, besides IP literals, ``localhost`` and ``host``,
        that the ``Host`` header may give (e.g. the name a proxy serves it under).
    view : (azimuth, elevation) in degrees the 3D view starts from (the
        renders' view, :func:`sgi.render.view_direction`).
    """

    def __init__(
        self,
        host: str = "127.0.0.1",
        port: int = 8080,
        *,
        title: str = "sgi-client live preview",
        quality: int = 85,
        max_connections: int = 64,
        max_per_address: int = 16,
        max_viewers: int = 16,
        request_timeout: float = 5.0,
        send_timeout: float = 30.0,
        allowed_hosts: Iterable[str] = (),
        view: tuple[float, float] = DEFAULT_VIEW,
    ) -> None:
        self.host, self.port = host, port
        self.title = title
        self.quality = quality
        self.max_connections = max_connections
        self.max_per_address = max_per_address
        self.max_viewers = max_viewers
        self.allowed_hosts = {h.lower() for h in allowed_hosts} | {host.lower()}
        self.request_timeout = request_timeout
        self.send_timeout = send_timeout
        self.view = (float(view[0]), float(view[1]))
        direction = view_direction(*self.view)
        if not np.all(np.isfinite(direction)):
            raise ConfigError(f"the preview's view must be finite degrees, not {view}")
        self._direction = [round(float(c), 6) for c in direction]
        self.timeline = PacketTimeline()
        self._origin = time.monotonic()
        self._counters: Callable[[], Mapping[str, int]] | None = None
        self._sampler: asyncio.Task | None = None
        self._server: asyncio.base_events.Server | None = None
        self._latest: _Frame | None = None
        self._mesh: _Mesh | None = None
        self._static: dict[str, bytes] = {}
        self._frames = 0
        self._viewers: set[_Viewer] = set()
        # Insertion-ordered, so the first waiting one has waited longest.
        self._connections: dict[_Connection, None] = {}
        self._handlers: set[asyncio.Task] = set()
        self._complete = False
        self._final_fetched = asyncio.Event()
        self.viewers_dropped = 0
        self.connections_evicted = 0

    # ------------------------------------------------------------ lifecycle

    async def start(self) -> None:
        """Listen; ConfigError if the address cannot be bound."""
        try:
            self._server = await asyncio.start_server(
                self._handle, self.host, self.port, limit=MAX_REQUEST_HEAD
            )
        except OSError as exc:
            raise ConfigError(
                f"cannot serve the preview on {self.host}:{self.port}: {exc.strerror}"
            ) from None

    @property
    def address(self) -> tuple[str, int]:
        """The bound ``(host, port)``."""
        return self._server.sockets[0].getsockname()[:2]

    @property
    def url(self) -> str:
        host, port = self.address
        return f"http://{host}:{port}/"

    async def close(self) -> None:
        """Stop listening and close every connection."""
        self._stop_sampling()
        if self._server is not None:
            self._server.close()
        for viewer in list(self._viewers):
            viewer.close()
        for connection in list(self._connections):
            connection.writer.transport.abort()
        # Aborted connections end their handlers; cancelling them instead would
        # have asyncio's stream callback log each CancelledError as an error.
        if self._handlers:
            _, stuck = await asyncio.wait(set(self._handlers), timeout=5.0)
            for task in stuck:
                task.cancel()
            await asyncio.gather(*stuck, return_exceptions=True)
        if self._server is not None:
            await self._server.wait_closed()
            self._server = None

    # ------------------------------------------------------------ frames

    def publish(self, image: Any, info: Any = None) -> int:
        """Show ``image`` (PNG bytes or RGB pixels, see :func:`encode_jpeg`); returns its number.

        Call it on the event loop's thread (it wakes the viewers); the JPEG
        encode takes a few milliseconds for a 512 x 512 render.  ``info`` is
        any JSON-ready value, shown by ``/status`` with the frame.
        """
        jpeg, size = encode_jpeg(image, self.quality)
        return self.publish_jpeg(jpeg, size, info)

    def complete(self) -> None:
        """Say the stream has ended: the latest frame is the final one (pages say so).

        The watched counters, if any, are sampled a last time and no more.
        """
        self._stop_sampling()
        counters = self._counters() if self._counters is not None else None
        self.timeline.finish(self._seconds(), counters)
        self._complete = True

    def watch(
        self,
        counters: Callable[[], Mapping[str, int]],
        interval: float = TIMELINE_INTERVAL,
        origin: float | None = None,
    ) -> None:
        """Sample ``counters()`` every ``interval`` seconds into :attr:`timeline`, until complete.

        Call it on the event loop's thread.  ``counters`` returns the
        :data:`TIMELINE_COUNTERS` (``ClientSession.counters`` does); it is
        called on the loop, so it must be quick.  ``origin`` is the
        ``time.monotonic()`` the timeline counts from (default now: the
        request's time, if called when it is made).
        """
        if not interval > 0:
            raise ValueError(f"the sampling interval must be positive, not {interval}")
        self._stop_sampling()
        self._origin = time.monotonic() if origin is None else origin
        self._counters = counters
        self.timeline.sample(self._seconds(), counters())
        self._sampler = asyncio.get_running_loop().create_task(self._sample_every(interval))

    async def _sample_every(self, interval: float) -> None:
        wait = interval
        while True:
            await asyncio.sleep(wait)
            started = time.perf_counter()
            self.timeline.sample(self._seconds(), self._counters())
            # Counters that are slow to count (a session of thousands of blocks) are
            # sampled less often, so sampling takes at most 1/20 of the event loop.
            wait = max(interval, SAMPLING_SHARE_INVERSE * (time.perf_counter() - started))

    def _stop_sampling(self) -> None:
        if self._sampler is not None:
            self._sampler.cancel()
            self._sampler = None

    def _seconds(self) -> float:
        """Seconds since the timeline's origin."""
        return time.monotonic() - self._origin

    async def linger(self, seconds: float) -> bool:
        """Wait until a page has fetched the final still, or ``seconds``; whether one did.

        Call it after :meth:`complete`, before :meth:`close`, so that a page
        open during the stream ends up showing the final state.
        """
        try:
            await asyncio.wait_for(self._final_fetched.wait(), seconds)
        except TimeoutError:
            return False
        return True

    def publish_jpeg(
        self,
        jpeg: bytes,
        size: tuple[int, int],
        info: Any = None,
        mesh: bytes | str | os.PathLike | None = None,
    ) -> int:
        """Show an already encoded JPEG of ``size = (width, height)``; returns its number.

        ``mesh`` is this refinement's GLB, as bytes or the path of a file that
        stays in place (read off the event loop when a page first asks for it);
        the 3D view shows the latest one given.  ConfigError if bytes are
        longer than :data:`MAX_MESH_BYTES`.
        """
        if isinstance(mesh, bytes | bytearray | memoryview):
            mesh = bytes(mesh)
            if len(mesh) > MAX_MESH_BYTES:
                raise ConfigError(
                    f"a mesh of {len(mesh)} bytes is too large for the preview "
                    f"(at most {MAX_MESH_BYTES})"
                )
        elif mesh is not None:
            mesh = Path(mesh)
        self._frames += 1
        if mesh is not None:
            self._mesh = _Mesh(self._frames, mesh)
        self._latest = _Frame(self._frames, jpeg, tuple(size), jpeg + PART_SEPARATOR, info)
        # The caller's own time of the refinement (the client's, since its request) if it
        # gives one, so the page's marks agree with what it says; else the time now.
        seconds = info.get("seconds") if isinstance(info, Mapping) else None
        if not (isinstance(seconds, int | float) and math.isfinite(seconds) and seconds >= 0):
            seconds = self._seconds()
        self.timeline.refinement(seconds, self._frames, info)
        for viewer in self._viewers:
            viewer.offer(self._latest)
        return self._frames

    def status(self) -> dict[str, Any]:
        latest = self._latest
        return {
            "title": self.title,
            "frames": self._frames,
            "frame": None if latest is None else latest.number,
            "width": None if latest is None else latest.size[0],
            "height": None if latest is None else latest.size[1],
            "info": None if latest is None else latest.info,
            "mesh": None if self._mesh is None else self._mesh.number,
            "viewers": len(self._viewers),
            "complete": self._complete,
            "view": list(self.view),
        }

    def _camera(self) -> dict[str, Any]:
        """How the 3D view frames the first mesh: as :func:`sgi.render.fit_camera` does."""
        return {
            "direction": self._direction,
            "up": [0.0, 1.0, 0.0],
            "yfov_degrees": round(math.degrees(YFOV), 6),
            "fill": FILL,
        }

    def buffered_bytes(self) -> int:
        """Bytes the kernel has not yet taken from the connections' write buffers."""
        return sum(c.writer.transport.get_write_buffer_size() for c in self._connections)

    def connections_by_address(self) -> dict[str, int]:
        """Open connections per client address."""
        return dict(Counter(c.address for c in self._connections))

    def host_allowed(self, host: str | None) -> bool:
        """Whether a ``Host`` header names this server (None: an HTTP/1.0 request without one)."""
        if host is None:
            return True
        name = host.strip().lower()
        if name.startswith("["):  # [IPv6]:port
            name = name[1 : name.find("]")] if "]" in name else ""
        elif name.count(":") == 1:
            name = name.partition(":")[0]
        try:
            ipaddress.ip_address(name)
            return True  # a literal address: no name to rebind
        except ValueError:
            pass
        return name == "localhost" or name.endswith(".localhost") or name in self.allowed_hosts

    # ------------------------------------------------------------ HTTP

    async def _handle(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        task = asyncio.current_task()
        self._handlers.add(task)
        peer = writer.get_extra_info("peername")
        connection = _Connection(writer, str(peer[0]) if peer else "")
        try:
            if not self._admit(connection):
                await self._respond(writer, HTTPStatus.SERVICE_UNAVAILABLE, b"busy\n")
                return
            request = await self._read_request(reader, writer)
            connection.waiting = False
            if request is not None:
                await self._route(*request, reader, writer)
        except (ConnectionError, TimeoutError, asyncio.IncompleteReadError):
            pass  # the browser went away or stalled: nothing to do but close
        finally:
            self._connections.pop(connection, None)
            writer.close()
            with contextlib.suppress(Exception):
                await asyncio.wait_for(writer.wait_closed(), 1.0)
            self._handlers.discard(task)

    def _admit(self, connection: _Connection) -> bool:
        """Make room for ``connection`` if its address or the server is full; whether it fits."""
        same = [c for c in self._connections if c.address == connection.address]
        if len(same) >= self.max_per_address and not self._evict_oldest_waiting(same):
            return False
        if len(self._connections) >= self.max_connections and not self._evict_oldest_waiting(
            list(self._connections)
        ):
            return False
        self._connections[connection] = None
        return True

    def _evict_oldest_waiting(self, candidates: list[_Connection]) -> bool:
        for candidate in candidates:
            if candidate.waiting:
                del self._connections[candidate]
                candidate.writer.transport.abort()  # its handler sees EOF and ends
                self.connections_evicted += 1
                return True
        return False

    async def _route(self, method: str, path: str, reader, writer) -> None:
        head_only = method == "HEAD"
        ok = HTTPStatus.OK
        if path in ("/", "/index.html"):
            page = _PAGE.format(
                title=html.escape(self.title),
                camera=html.escape(json.dumps(self._camera())),
            ).encode()
            await self._respond(writer, ok, page, "text/html; charset=utf-8", head_only)
        elif path == "/status":
            body = json.dumps(self.status(), default=str).encode()
            await self._respond(writer, ok, body, "application/json", head_only)
        elif path == "/timeline":
            timeline = {**self.timeline.to_json(), "complete": self._complete}
            body = json.dumps(timeline).encode()
            await self._respond(writer, ok, body, "application/json", head_only)
        elif path == "/frame.jpg" and self._latest is not None:
            latest, complete = self._latest, self._complete
            await self._respond(writer, ok, latest.jpeg, "image/jpeg", head_only)
            if complete and not head_only and latest is self._latest:
                self._final_fetched.set()
        elif path == "/mesh.glb" and self._mesh is not None:
            mesh = self._mesh
            if mesh.glb is None:
                glb = await asyncio.to_thread(_read_mesh, mesh.path)
                if glb is None:
                    await self._respond(writer, HTTPStatus.NOT_FOUND, b"mesh unreadable\n")
                    return
                mesh.glb = glb  # read once, whoever asks next
            await self._respond(
                writer,
                ok,
                mesh.glb,
                "model/gltf-binary",
                head_only,
                {"X-Refinement": str(mesh.number)},
            )
        elif path.startswith("/static/") and path[len("/static/") :] in STATIC_FILES:
            name = path[len("/static/") :]
            if name not in self._static:
                self._static[name] = await asyncio.to_thread(_static_file, name)
            await self._respond(writer, ok, self._static[name], STATIC_FILES[name], head_only)
        elif path == "/stream.mjpg" and len(self._viewers) >= self.max_viewers:
            await self._respond(writer, HTTPStatus.SERVICE_UNAVAILABLE, b"too many viewers\n")
        elif path == "/stream.mjpg":
            if head_only:
                await self._respond(writer, ok, b"", self._stream_type(), head_only)
            else:
                await self._stream(reader, writer)
        else:
            await self._respond(writer, HTTPStatus.NOT_FOUND, b"not found\n")

    async def _read_request(self, reader, writer) -> tuple[str, str] | None:
        """``(method, path)`` of a well-formed GET or HEAD, or None once answered or dropped."""
        parser = h11.Connection(h11.SERVER, max_incomplete_event_size=MAX_REQUEST_HEAD)
        loop = asyncio.get_running_loop()
        deadline = loop.time() + self.request_timeout
        while True:
            try:
                event = parser.next_event()
            except h11.RemoteProtocolError as exc:
                status = HTTPStatus(exc.error_status_hint)
                message = b"too large\n" if status == 431 else b"bad request\n"
                await self._respond(writer, status, message)
                return None
            if event is not h11.NEED_DATA:
                break
            remaining = deadline - loop.time()
            if remaining <= 0:
                return None
            try:
                data = await asyncio.wait_for(reader.read(4096), remaining)
            except TimeoutError:
                return None
            if not data:
                return None
            parser.receive_data(data)
        if not isinstance(event, h11.Request):
            return None
        headers = {name.decode("latin-1"): value for name, value in event.headers}
        if not event.target.startswith(b"/"):
            await self._respond(writer, HTTPStatus.BAD_REQUEST, b"bad request\n")
            return None
        if not self.host_allowed(
            None if "host" not in headers else headers["host"].decode("latin-1")
        ):
            await self._respond(writer, HTTPStatus.MISDIRECTED_REQUEST, b"unknown host\n")
            return None
        if headers.get("content-length", b"0") not in (b"", b"0") or "transfer-encoding" in headers:
            await self._respond(writer, HTTPStatus.REQUEST_ENTITY_TOO_LARGE, b"no bodies\n")
            return None
        method = event.method.decode("ascii", "replace")
        if method not in ("GET", "HEAD"):
            await self._respond(writer, HTTPStatus.METHOD_NOT_ALLOWED, b"GET or HEAD\n")
            return None
        return method, event.target.split(b"?", 1)[0].decode("latin-1")

    @staticmethod
    def _stream_type() -> str:
        return "multipart/x-mixed-replace; boundary=" + BOUNDARY.decode()

    async def _respond(
        self,
        writer: asyncio.StreamWriter,
        status: HTTPStatus,
        body: bytes,
        content_type: str = "text/plain; charset=utf-8",
        head_only: bool = False,
        headers: dict[str, str] | None = None,
    ) -> None:
        extra = "".join(f"{name}: {value}\r\n" for name, value in (headers or {}).items())
        head = (
            f"HTTP/1.1 {status.value} {status.phrase}\r\n"
            f"Content-Type: {content_type}\r\n"
            f"Content-Length: {len(body)}\r\n"
            f"{extra}"
            "Cache-Control: no-store\r\n"
            "X-Content-Type-Options: nosniff\r\n"
            "Connection: close\r\n\r\n"
        ).encode()
        if status == HTTPStatus.METHOD_NOT_ALLOWED:
            head = head[:-2] + b"Allow: GET, HEAD\r\n\r\n"
        writer.write(head if head_only else head + body)
        await asyncio.wait_for(writer.drain(), self.send_timeout)

    async def _stream(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        viewer = _Viewer()
        self._viewers.add(viewer)

        async def watch_for_close() -> None:
            # Whatever the browser sends now is read and dropped; EOF ends the stream.
            with contextlib.suppress(ConnectionError):
                while await reader.read(4096):
                    pass
            viewer.close()

        watcher = asyncio.create_task(watch_for_close())
        try:
            writer.write(
                b"HTTP/1.1 200 OK\r\n"
                b"Content-Type: " + self._stream_type().encode() + b"\r\n"
                b"Cache-Control: no-store\r\n"
                b"X-Content-Type-Options: nosniff\r\n"
                b"Connection: close\r\n\r\n" + PART_SEPARATOR[2:]
            )
            if self._latest is not None:
                viewer.offer(self._latest)
            while True:
                await viewer.ready.wait()
                viewer.ready.clear()
                if viewer.closed:
                    return
                frame, viewer.waiting = viewer.waiting, None
                writer.write(frame.part)
                try:
                    await asyncio.wait_for(writer.drain(), self.send_timeout)
                except TimeoutError:
                    # A close would wait to flush what the browser is not reading.
                    self.viewers_dropped += 1
                    writer.transport.abort()
                    return
        finally:
            self._viewers.discard(viewer)
            watcher.cancel()
