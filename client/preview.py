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

    preview = PreviewServer("127.0.0.1", 8080)
    await preview.start()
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
import os
from collections import Counter
from collections.abc import Iterable
from dataclasses import dataclass
from http import HTTPStatus
from importlib import resources
from pathlib import Path
from typing import Any

import h11
import numpy as np
from PIL import Image

from sgi.errors import ConfigError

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
#: The files ``GET /static/NAME`` serves (package data of sgi.client), and their types.
STATIC_FILES = {
    "three.module.min.js": "text/javascript; charset=utf-8",
    "OrbitControls.js": "text/javascript; charset=utf-8",
    "viewer.js": "text/javascript; charset=utf-8",
    "LICENSE.three": "text/plain; charset=utf-8",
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
#view3d {{ display: block; width: 480px; height: 360px; background: #333; cursor: grab; }}
#state {{ font-size: 18px; margin: 0.5em 0; }}
</style>
<script type="importmap">{{"imports": {{"three": "/static/three.module.min.js"}}}}</script>
</head>
<body><h1>{title}</h1>
<div id="views">
<img id="preview" alt="live preview">
<figure><canvas id="view3d" width="480" height="360"></canvas>
<figcaption id="view3d-state">3D view: waiting for a mesh</figcaption></figure>
</div>
<p id="state">waiting for the first refinement</p>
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
  const step = status.frame === null ? "" : "refinement " + status.frame +
    (info.layers === undefined ? "" : ", " + info.layers + " layers") +
    (info.seconds === undefined ? "" : " at " + info.seconds + " s");
  if (status.complete) {{
    return status.frame === null ? "stream ended: nothing decoded"
                                 : "stream complete: " + step + " (final)";
  }}
  return status.frame === null ? "waiting for the first refinement" : "streaming: " + step;
}}
async function poll() {{
  let complete = false;
  try {{
    const status = await (await fetch("/status", {{cache: "no-store"}})).json();
    document.getElementById("state").textContent = describe(status);
    document.getElementById("status").textContent = JSON.stringify(status, null, 1);
    complete = status.complete;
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
const viewer = startViewer(canvas);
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
        """Say the stream has ended: the latest frame is the final one (pages say so)."""
        self._complete = True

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
            page = _PAGE.format(title=html.escape(self.title)).encode()
            await self._respond(writer, ok, page, "text/html; charset=utf-8", head_only)
        elif path == "/status":
            body = json.dumps(self.status(), default=str).encode()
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
