"""Live preview of the refinements: a small HTTP/1.1 server with an MJPEG stream.

``GET /`` is a page showing ``<img src="/stream.mjpg">`` (set once the page has
loaded) and the status line;
``GET /stream.mjpg`` is ``multipart/x-mixed-replace`` JPEG that sends each
frame the moment it is published; ``GET /frame.jpg`` is the latest frame;
``GET /status`` is JSON (frames published, the latest frame's number and the
caller's ``info`` about it, viewers).  Standard library and Pillow only.

Nothing a browser does can grow the process: request heads are bounded
(:data:`MAX_REQUEST_HEAD`, 431 beyond), a client that sends no complete
request within ``request_timeout`` is dropped, connections and stream viewers
are capped (503 beyond), and a viewer holds at most the frame being written
plus the *latest* one waiting -- a slow or stalled browser skips frames
instead of queueing them, and one that takes more than ``send_timeout`` to
accept a frame is disconnected.

Usage::

    preview = PreviewServer("127.0.0.1", 8080)
    await preview.start()
    preview.publish(png_bytes_or_rgb_array, info={"layers": 2})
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
import json
from dataclasses import dataclass
from http import HTTPStatus
from typing import Any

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


@dataclass(frozen=True)
class _Frame:
    number: int
    jpeg: bytes
    size: tuple[int, int]
    part: bytes  # the multipart part as sent, shared by every viewer
    info: Any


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
img {{ display: block; max-width: 100%; background: #000; }}
</style></head>
<body><h1>{title}</h1>
<img id="preview" alt="live preview">
<pre id="status">waiting for the first refinement</pre>
<script>
// The stream never ends: started after the load event, it does not keep the page loading.
window.addEventListener("load", () => {{
  document.getElementById("preview").src = "/stream.mjpg";
}});
async function poll() {{
  try {{
    const status = await (await fetch("/status", {{cache: "no-store"}})).json();
    document.getElementById("status").textContent = JSON.stringify(status, null, 1);
  }} catch (error) {{}}
  setTimeout(poll, 500);
}}
poll();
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
        HTTP connections at once; more are answered 503 and closed.
    max_viewers : int
        MJPEG streams at once (counted within ``max_connections``).
    request_timeout : float
        Seconds a connection may take to send its request head.
    send_timeout : float
        Seconds a viewer may take to accept one frame before it is dropped.
    """

    def __init__(
        self,
        host: str = "127.0.0.1",
        port: int = 8080,
        *,
        title: str = "sgi-client live preview",
        quality: int = 85,
        max_connections: int = 64,
        max_viewers: int = 16,
        request_timeout: float = 10.0,
        send_timeout: float = 30.0,
    ) -> None:
        self.host, self.port = host, port
        self.title = title
        self.quality = quality
        self.max_connections = max_connections
        self.max_viewers = max_viewers
        self.request_timeout = request_timeout
        self.send_timeout = send_timeout
        self._server: asyncio.base_events.Server | None = None
        self._latest: _Frame | None = None
        self._frames = 0
        self._viewers: set[_Viewer] = set()
        self._writers: set[asyncio.StreamWriter] = set()
        self._handlers: set[asyncio.Task] = set()
        self.viewers_dropped = 0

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
        for writer in list(self._writers):
            writer.transport.abort()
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

    def publish_jpeg(self, jpeg: bytes, size: tuple[int, int], info: Any = None) -> int:
        """Show an already encoded JPEG of ``size = (width, height)``; returns its number."""
        self._frames += 1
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
            "viewers": len(self._viewers),
        }

    def buffered_bytes(self) -> int:
        """Bytes the kernel has not yet taken from the connections' write buffers."""
        return sum(w.transport.get_write_buffer_size() for w in self._writers)

    # ------------------------------------------------------------ HTTP

    async def _handle(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        task = asyncio.current_task()
        self._handlers.add(task)
        self._writers.add(writer)
        try:
            if len(self._writers) > self.max_connections:
                await self._respond(writer, HTTPStatus.SERVICE_UNAVAILABLE, b"busy\n")
                return
            request = await self._read_request(reader, writer)
            if request is not None:
                await self._route(*request, reader, writer)
        except (ConnectionError, TimeoutError, asyncio.IncompleteReadError):
            pass  # the browser went away or stalled: nothing to do but close
        finally:
            self._writers.discard(writer)
            writer.close()
            with contextlib.suppress(Exception):
                await asyncio.wait_for(writer.wait_closed(), 1.0)
            self._handlers.discard(task)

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
            await self._respond(writer, ok, self._latest.jpeg, "image/jpeg", head_only)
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
        """``(method, path)`` of a well-formed GET or HEAD, or None once answered with an error."""
        try:
            head = await asyncio.wait_for(reader.readuntil(b"\r\n\r\n"), self.request_timeout)
        except asyncio.LimitOverrunError:
            await self._respond(writer, HTTPStatus.REQUEST_HEADER_FIELDS_TOO_LARGE, b"too large\n")
            return None
        except (asyncio.IncompleteReadError, TimeoutError):
            return None
        lines = head.decode("latin-1").split("\r\n")
        parts = lines[0].split(" ")
        if len(parts) != 3 or not parts[2].startswith("HTTP/1.") or not parts[1].startswith("/"):
            await self._respond(writer, HTTPStatus.BAD_REQUEST, b"bad request\n")
            return None
        method, target, _ = parts
        for line in lines[1:]:
            name, _, value = line.partition(":")
            name, value = name.strip().lower(), value.strip()
            if (name == "content-length" and value not in ("", "0")) or name == "transfer-encoding":
                await self._respond(writer, HTTPStatus.REQUEST_ENTITY_TOO_LARGE, b"no bodies\n")
                return None
        if method not in ("GET", "HEAD"):
            await self._respond(writer, HTTPStatus.METHOD_NOT_ALLOWED, b"GET or HEAD\n")
            return None
        return method, target.split("?", 1)[0]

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
    ) -> None:
        head = (
            f"HTTP/1.1 {status.value} {status.phrase}\r\n"
            f"Content-Type: {content_type}\r\n"
            f"Content-Length: {len(body)}\r\n"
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
