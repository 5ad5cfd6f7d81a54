"""The client's renders, in a long-lived process of their own (issues 14 and 15).

The renderer's start alone (pyrender's import, trimesh, an OSMesa context)
left the client at 223 MB before any model arrived, and a 1024 x 1024
model's refinements took it to 389 MB; a render in the client's own process
also competed for the GIL with the event loop (datagram parsing,
Reed-Solomon decoding) while later layers arrived.  So the client starts
this module as a child when it starts (:class:`RenderWorker`), before its
request, and every refinement's render is a request to it:
``(vertices (k, 3) float32 unit cube, faces (f, 3) int32, size, view)`` in,
the PNG out (encoded in the child: the pipe then carries a seventh of the
RGB frame's bytes, and the zlib work is not the client's).  The child keeps
one renderer, its OSMesa context and compiled shaders from render to render
(:class:`Painter`): a render then costs a quarter to a half of a fresh one.

The protocol is one frame per message over the child's stdin and stdout::

    magic "SGRW" | header length (uint32 BE) | body length (uint32 BE) | header (JSON) | body

A request's header is ``{"size": [w, h], "view": [x, y, z], "vertices": k,
"faces": f}`` and its body the vertices' float32 then the faces' int32
bytes (little-endian, C order); a reply's header is ``{"ok": true,
"render_seconds", "png_seconds", "peak_rss_mb"}`` with the PNG as its body,
or ``{"ok": false, "error": "..."}``.  The child answers a first frame, with
no request, once its renderer is warm (a triangle drawn), and leaves when its
stdin closes.

It dies with the client: SIGKILL from the kernel when the client ends, even
by SIGKILL (:func:`sgi.parent_death.die_with_parent`), and it runs in a
process group of its own, so a Ctrl-C at the terminal reaches the client
alone, which then closes it.  A child that dies or does not answer within
the timeout is killed and reaped, and every render after it fails at once
with :class:`RenderWorkerError` saying why: the client goes on without
renders and its summary says so.
"""

from __future__ import annotations

import json
import os
import select
import signal
import struct
import subprocess
import sys
import threading
import time
from dataclasses import dataclass

import numpy as np

from sgi.errors import SGIError

MAGIC = b"SGRW"
FRAME_HEAD = struct.Struct(">4sII")
#: The largest header a frame may carry (a few numbers: far below this).
MAX_HEADER = 1 << 16
#: The largest body: vertices and faces of a render (the 256^2 subgrid is 2.4 MB).
MAX_BODY = 1 << 30
#: Seconds the child may take to import pyrender and draw its first triangle
#: (about 2 s on an idle machine; tens of seconds on a loaded one).
START_TIMEOUT = 120.0
#: Seconds one render may take, request and reply (a 132k-face subgrid: about
#: 0.2 s idle); then the child counts as hung and is killed.
RENDER_TIMEOUT = 30.0
#: zlib level of the renders' PNGs: the first preview is on disk after its PNG,
#: and level 6 took 0.52 s of a 640 x 480 render where level 1 took 0.18 s
#: (measured on the loaded 2-core machine, for a third more bytes).
PNG_LEVEL = 1
#: MiB the child may grow past its resident size once warm (about 221 MB)
#: before it replaces its kept renderer after a reply (:meth:`Painter.renew`):
#: a kept renderer grows by each render (issue 15: no process above 256 MB).
RENEW_GROWTH_MB = 8.0
#: Faces above which a request is drawn with a fresh renderer, the kept one
#: deleted first: a kept context and its last scene are about 12 MB that a
#: 132k-face render (256^2 samples of a 1024^2 grid, about 50 MB on its own)
#: would add to its peak.
KEEP_FACES_MAX = 65_536
#: Seconds :meth:`RenderWorker.close` waits for the child to leave after its stdin closed.
CLOSE_GRACE = 5.0


class RenderWorkerError(SGIError):
    """The render child could not start, died, hung or could not render a request."""


@dataclass(frozen=True)
class Frame:
    """One render's reply: the PNG and the child's own timings (seconds)."""

    png: bytes
    render_seconds: float
    png_seconds: float


# --------------------------------------------------------------------------- frames


def pack_frame(header: dict, body: bytes = b"") -> bytes:
    """One frame of the protocol: ``header`` (JSON-able) and ``body``."""
    head = json.dumps(header, separators=(",", ":")).encode()
    return FRAME_HEAD.pack(MAGIC, len(head), len(body)) + head + body


def parse_frame_head(data: bytes) -> tuple[int, int]:
    """``(header length, body length)`` of a frame's first :data:`FRAME_HEAD` bytes."""
    magic, head_len, body_len = FRAME_HEAD.unpack(data)
    if magic != MAGIC:
        raise RenderWorkerError(f"render worker protocol: bad magic {magic!r}")
    if head_len > MAX_HEADER or body_len > MAX_BODY:
        raise RenderWorkerError(
            f"render worker protocol: a frame of {head_len} + {body_len} bytes is too large"
        )
    return head_len, body_len


def pack_request(
    vertices: np.ndarray,
    faces: np.ndarray,
    size: tuple[int, int],
    view_direction: tuple[float, float, float],
) -> bytes:
    """A render request: ``vertices (k, 3)`` unit cube and ``faces (f, 3)``, ``size`` (w, h) px."""
    v = np.ascontiguousarray(vertices, dtype="<f4")
    f = np.ascontiguousarray(faces, dtype="<i4")
    if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3:
        raise ValueError(f"vertices {v.shape} and faces {f.shape}: both must be (n, 3)")
    header = {
        "size": [int(size[0]), int(size[1])],
        "view": [float(x) for x in view_direction],
        "vertices": len(v),
        "faces": len(f),
    }
    return pack_frame(header, v.tobytes() + f.tobytes())


def parse_request(header: dict, body: bytes) -> tuple[np.ndarray, np.ndarray, tuple, tuple]:
    """``(vertices (k, 3) float32, faces (f, 3) int32, size, view)`` of a request frame."""
    try:
        k, m = int(header["vertices"]), int(header["faces"])
        width, height = (int(x) for x in header["size"])
        view = tuple(float(x) for x in header["view"])
    except (KeyError, TypeError, ValueError) as exc:
        raise RenderWorkerError(f"render request: bad header {header!r}") from exc
    if k < 0 or m < 0 or len(body) != 12 * (k + m) or len(view) != 3:
        raise RenderWorkerError(f"render request: {len(body)} body bytes for {k} + {m} rows")
    if not (0 < width <= 8192 and 0 < height <= 8192):
        raise RenderWorkerError(f"render request: size {width} x {height}")
    vertices = np.frombuffer(body, "<f4", 3 * k).reshape(k, 3)
    faces = np.frombuffer(body, "<i4", 3 * m, offset=12 * k).reshape(m, 3)
    if m and (faces.min() < 0 or faces.max() >= k):
        raise RenderWorkerError(f"render request: a face index outside 0..{k - 1}")
    return vertices, faces, (width, height), view


# --------------------------------------------------------------------------- memory


def release_freed_memory() -> None:
    """Hand the C heap's free pages back to the system (glibc's ``malloc_trim``; else nothing).

    Arrays under glibc's mmap threshold (it grows to 32 MB after the first
    large free) come from the heap, and a freed render's or mesh file's pages
    stayed resident: the next refinement's decode then grew the process past
    them (issue 15).  Trimming after each refinement lets it reuse them.
    Used by both processes: the client after its mesh files, the child after
    each render.
    """
    global _libc
    if _libc is None:
        import ctypes
        import ctypes.util

        try:
            _libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
            _libc.malloc_trim.argtypes = [ctypes.c_size_t]
        except (OSError, AttributeError):
            _libc = False
    if _libc:
        _libc.malloc_trim(0)


_libc = None


def rss_mb() -> float:
    """This process's resident set size now, MiB (Linux ``/proc/self/statm``; else 0)."""
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
    except (OSError, ValueError, IndexError):
        return 0.0


def peak_rss_mb() -> float:
    """This process's peak resident set size so far, MiB (Linux reports KiB)."""
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


# --------------------------------------------------------------------------- the client's side


def _signal_name(returncode: int) -> str:
    if returncode < 0:
        try:
            return f"killed by {signal.Signals(-returncode).name}"
        except ValueError:
            return f"killed by signal {-returncode}"
    return f"exit status {returncode}"


class RenderWorker:
    """The client's handle on its render child: start, render, close.

    Parameters
    ----------
    render_timeout : seconds one render may take before the child counts as hung.
    start_timeout : seconds the child may take to be ready.
    size : (width, height) of the renders to come, in pixels: the child warms
        its renderer up at that size (any size can be asked for later).

    :meth:`start` must be called from a thread that lives as long as the
    process (the main thread): the kernel's parent-death signal follows the
    thread that forked.  :meth:`render` may be called from any thread (one
    at a time; a lock serializes them).
    """

    def __init__(
        self,
        render_timeout: float = RENDER_TIMEOUT,
        start_timeout: float = START_TIMEOUT,
        size: tuple[int, int] = (640, 480),
    ):
        self.size = (int(size[0]), int(size[1]))
        self.render_timeout = float(render_timeout)
        self.start_timeout = float(start_timeout)
        self.proc: subprocess.Popen | None = None
        #: Why the child cannot render (None while it can): every later render raises it.
        self.error: str | None = None
        #: The child's peak RSS in MiB, as its last reply said (None before one came).
        self.peak_rss_mb: float | None = None
        #: Seconds from :meth:`start` until the child was ready (None until then).
        self.ready_seconds: float | None = None
        self._ready = False
        self._started = 0.0
        self._lock = threading.Lock()

    @property
    def pid(self) -> int | None:
        return None if self.proc is None else self.proc.pid

    def start(self) -> RenderWorker:
        """Start the child (it warms up on its own; :meth:`wait_ready` waits for it)."""
        from sgi.parent_death import die_with_parent

        self._started = time.monotonic()
        try:
            self.proc = subprocess.Popen(
                [sys.executable, "-m", "sgi.client.render_worker", *map(str, self.size)],
                stdin=subprocess.PIPE,
                stdout=subprocess.PIPE,
                stderr=None,  # the child's warnings and tracebacks go to the client's stderr
                process_group=0,  # a terminal's Ctrl-C is the client's to handle
                preexec_fn=die_with_parent(),
                env={**os.environ, "PYOPENGL_PLATFORM": "osmesa"},
            )
        except OSError as exc:
            self.error = f"cannot start the render worker: {exc.strerror or exc}"
            return self
        os.set_blocking(self.proc.stdin.fileno(), False)
        return self

    def wait_ready(self) -> None:
        """Block until the child's renderer is warm; RenderWorkerError if it cannot be."""
        with self._lock:
            self._wait_ready_locked()

    def _wait_ready_locked(self) -> None:
        if self.error is not None:
            raise RenderWorkerError(self.error)
        if self._ready:
            return
        if self.proc is None:
            raise RenderWorkerError("the render worker was not started")
        header, _ = self._exchange(b"", self._started + self.start_timeout, "to start")
        if not header.get("ok"):
            self._fail(f"the render worker cannot render: {header.get('error', '?')}")
        self._ready = True
        self.ready_seconds = time.monotonic() - self._started
        self.peak_rss_mb = header.get("peak_rss_mb", self.peak_rss_mb)

    def render(
        self,
        vertices: np.ndarray,
        faces: np.ndarray,
        size: tuple[int, int],
        view_direction: tuple[float, float, float] = (0.0, 0.0, 1.0),
    ) -> Frame:
        """The PNG of ``vertices (k, 3)`` unit cube and ``faces (f, 3)`` at ``size`` (w, h) px.

        Drawn as :func:`sgi.render.render_mesh` draws them (from the float32
        vertices).  Raises :class:`RenderWorkerError` when the child is gone,
        hangs past ``render_timeout`` (it is then killed) or refuses the mesh
        (it then stays up).
        """
        request = pack_request(vertices, faces, size, view_direction)
        with self._lock:
            self._wait_ready_locked()
            header, body = self._exchange(
                request, time.monotonic() + self.render_timeout, "to render"
            )
        if not header.get("ok"):
            raise RenderWorkerError(f"render failed: {header.get('error', '?')}")
        self.peak_rss_mb = header.get("peak_rss_mb", self.peak_rss_mb)
        return Frame(body, float(header["render_seconds"]), float(header["png_seconds"]))

    def close(self) -> None:
        """End the child (stdin closed, then SIGKILL after :data:`CLOSE_GRACE`) and reap it.

        A render in progress in another thread (a Ctrl-C mid-render) is not
        waited for: the child is killed, and that render fails at once.
        """
        proc = self.proc
        if proc is None:
            return
        if not self._lock.acquire(timeout=0.5):
            if proc.poll() is None:
                proc.kill()
            self._lock.acquire()
        try:
            if proc.returncode is None:
                try:
                    proc.stdin.close()
                except OSError:
                    pass
                try:
                    proc.wait(CLOSE_GRACE)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait()
            for pipe in (proc.stdin, proc.stdout):
                try:
                    pipe.close()
                except OSError:
                    pass
            if self.error is None:
                self.error = "the render worker was closed"
        finally:
            self._lock.release()

    def __enter__(self) -> RenderWorker:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- the pipe, with a deadline

    def _exchange(self, request: bytes, deadline: float, doing: str) -> tuple[dict, bytes]:
        """Send ``request`` (may be empty) and read one reply frame, both by ``deadline``."""
        try:
            self._send(request, deadline, doing)
            head_len, body_len = parse_frame_head(self._recv(FRAME_HEAD.size, deadline, doing))
            header = json.loads(self._recv(head_len, deadline, doing))
            body = self._recv(body_len, deadline, doing)
        except (RenderWorkerError, ValueError) as exc:
            self._fail(str(exc) if isinstance(exc, RenderWorkerError) else f"bad reply: {exc}")
        if not isinstance(header, dict):
            self._fail(f"render worker protocol: a reply header {header!r}")
        return header, body

    def _send(self, data: bytes, deadline: float, doing: str) -> None:
        fd, view = self.proc.stdin.fileno(), memoryview(data)
        while view:
            self._wait(fd, deadline, doing, write=True)
            try:
                sent = os.write(fd, view)
            except BlockingIOError:
                continue
            except (BrokenPipeError, OSError):
                self._fail(self._gone(doing))
            view = view[sent:]

    def _recv(self, n: int, deadline: float, doing: str) -> bytes:
        fd, chunks, left = self.proc.stdout.fileno(), [], n
        while left:
            self._wait(fd, deadline, doing, write=False)
            chunk = os.read(fd, min(left, 1 << 20))
            if not chunk:
                self._fail(self._gone(doing))
            chunks.append(chunk)
            left -= len(chunk)
        return b"".join(chunks)

    def _wait(self, fd: int, deadline: float, doing: str, write: bool) -> None:
        left = deadline - time.monotonic()
        if left > 0:
            r, w, _ = select.select([] if write else [fd], [fd] if write else [], [], left)
            if r or w:
                return
        limit = self.start_timeout if doing == "to start" else self.render_timeout
        self._fail(f"the render worker took more than {limit:g} s {doing}; killed")

    def _gone(self, doing: str) -> str:
        try:
            code = self.proc.wait(2.0)
        except subprocess.TimeoutExpired:
            return f"the render worker closed its pipe {doing}"
        return f"the render worker ended ({_signal_name(code)}) {doing}"

    def _fail(self, message: str):
        """Record ``message``, kill and reap the child, raise."""
        if self.error is None:
            self.error = message
        proc = self.proc
        if proc is not None and proc.returncode is None:
            proc.kill()
            proc.wait()
        raise RenderWorkerError(self.error)


# --------------------------------------------------------------------------- the child


def _read_exact(stream, n: int) -> bytes | None:
    """``n`` bytes of ``stream``, or None at its end (before or inside them)."""
    buf = bytearray(n)
    view, got = memoryview(buf), 0
    while got < n:
        k = stream.readinto(view[got:])
        if not k:
            return None
        got += k
    return bytes(buf)


class Painter:
    """The child's renderer: one pyrender ``OffscreenRenderer`` kept from render to render.

    A kept renderer keeps its OSMesa context and compiled shaders: a 640 x
    480 render of Spot took 0.03 s where a fresh renderer's (what
    :func:`sgi.render.render_mesh` makes by default) took 0.13 s, with the
    same pixels.  But a kept context grows: about 3 MB a render of an 8k-face
    mesh, 10-30 MB of a 132k-face one (llvmpipe's; deleting the renderer gives
    it all back).  So :meth:`renew` replaces it, between requests, once the
    process has grown by :data:`RENEW_GROWTH_MB` since it was warm; a request
    of another size replaces it too, and one of more than
    :data:`KEEP_FACES_MAX` faces is drawn by a fresh renderer.
    """

    def __init__(self, size: tuple[int, int]):
        self.size = tuple(size)
        self.renderer = None
        #: Renderers made after the first (each one a fresh context's cost).
        self.renewals = 0
        #: Resident MiB after the first warm-up (None before it).
        self.warm_rss_mb: float | None = None

    def paint(self, vertices, faces, size, view) -> tuple[bytes, float, float]:
        """``(PNG, render seconds, PNG seconds)`` of the mesh, as ``render_mesh`` draws it."""
        from sgi.codec.png import encode_png
        from sgi.render import render_mesh

        t0 = time.perf_counter()
        if len(faces) > KEEP_FACES_MAX:
            self._drop()
            rgb = render_mesh(vertices, faces, size=size, view_direction=view)
        else:
            if tuple(size) != self.size or self.renderer is None:
                self._make(size)
            rgb = render_mesh(
                vertices, faces, size=size, view_direction=view, renderer=self.renderer
            )
        t1 = time.perf_counter()
        png = encode_png(np.asarray(rgb, np.uint8), level=PNG_LEVEL)
        return png, t1 - t0, time.perf_counter() - t1

    def warm(self) -> None:
        """Make the renderer and draw a triangle with it (the shaders compiled)."""
        triangle = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]], np.float32)
        self.paint(triangle, np.array([[0, 1, 2]], np.int32), self.size, (0.0, 0.0, 1.0))
        if self.warm_rss_mb is None:
            self.warm_rss_mb = rss_mb()

    def renew(self) -> bool:
        """A warm new renderer if there is none or the process grew past the bound; whether made."""
        grown = rss_mb() > (self.warm_rss_mb or 0.0) + RENEW_GROWTH_MB
        if self.renderer is not None and not grown:
            return False
        self._drop()
        self.warm()
        self.renewals += 1
        return True

    def _drop(self) -> None:
        if self.renderer is not None:
            self.renderer.delete()
            self.renderer = None
            release_freed_memory()

    def _make(self, size) -> None:
        from sgi.render import pyrender_module

        self._drop()
        self.size = tuple(size)
        self.renderer = pyrender_module().OffscreenRenderer(*self.size)


def serve(requests, replies, warm_size: tuple[int, int] = (640, 480)) -> int:
    """The child's loop: warm up, answer ready, then render every request until EOF.

    ``requests`` is a binary stream with ``readinto``; ``replies`` a binary
    file object.  The warm-up draws a triangle with the kept renderer of
    ``warm_size`` (the client's renders' size), so the first real render
    finds its context and shaders made; after each reply the renderer is
    renewed if the process has grown (:meth:`Painter.renew`).  Returns the
    exit status (0 at EOF, 1 on a broken frame or a renderer that cannot start).
    """
    painter = Painter(warm_size)
    try:
        painter.warm()
        ready = {"ok": True, "peak_rss_mb": peak_rss_mb()}
    except Exception as exc:  # reported to the client, which goes on without renders
        ready = {"ok": False, "error": f"{type(exc).__name__}: {exc}"}
    replies.write(pack_frame(ready))
    replies.flush()
    if not ready["ok"]:
        return 1
    while True:
        head = _read_exact(requests, FRAME_HEAD.size)
        if head is None:
            return 0
        try:
            head_len, body_len = parse_frame_head(head)
            header = json.loads(_read_exact(requests, head_len) or b"null")
            body = _read_exact(requests, body_len) if body_len else b""
            if body is None or not isinstance(header, dict):
                raise RenderWorkerError("render request: a truncated frame")
        except (RenderWorkerError, ValueError) as exc:
            print(f"sgi render worker: {exc}", file=sys.stderr)
            return 1
        try:
            vertices, faces, size, view = parse_request(header, body)
            png, render_seconds, png_seconds = painter.paint(vertices, faces, size, view)
            reply = {"ok": True, "render_seconds": render_seconds, "png_seconds": png_seconds}
        except Exception as exc:  # one bad mesh: say so, stay up for the next
            png, reply = b"", {"ok": False, "error": f"{type(exc).__name__}: {exc}"}
        vertices = faces = body = None
        release_freed_memory()
        reply["peak_rss_mb"] = peak_rss_mb()
        replies.write(pack_frame(reply, png))
        replies.flush()
        png = None
        try:  # while the client decodes its next layer
            painter.renew()
        except Exception as exc:  # the next request makes one, or reports why it cannot
            print(f"sgi render worker: cannot renew the renderer: {exc}", file=sys.stderr)
            painter.renderer = None


def main(argv: list[str] | None = None) -> int:
    """``python -m sgi.client.render_worker [WIDTH HEIGHT]``: the child, warmed up at that size."""
    args = sys.argv[1:] if argv is None else argv
    warm_size = (int(args[0]), int(args[1])) if len(args) == 2 else (640, 480)
    # The frames go to the real stdout; anything a library prints goes to stderr.
    replies = os.fdopen(os.dup(1), "wb")
    os.dup2(2, 1)
    sys.stdout = sys.stderr
    return serve(sys.stdin.buffer, replies, warm_size)


if __name__ == "__main__":
    sys.exit(main())
