"""``sgi-client``: request a model, refine it as its layers arrive, write renders and a summary.

The protocol is :class:`sgi.transport.session.client.ClientSession`; this module is its
asyncio adapter (an asyncio-dgram socket, the session's timer) plus the work
around it: every time another layer is complete the received units are
decoded (:func:`common.streaming.decode_units`) and handed to
:class:`client.refine.RefinementWriter` (render PNG, PLY and GLB, a
``progress.jsonl`` line), in a worker thread so the socket keeps being read;
the renders are drawn by a child process started before the request
(:mod:`client.render_worker`), so the renderer's memory and CPU are not the
event loop's.  A child that dies or hangs costs the renders only: the run
ends with its meshes and summary and exit status 1 (``render_error``).
At the deadline, or when the server closes the stream, whatever has arrived is
decoded with the missing slices concealed, and ``summary.json`` is written.

A dead server is noticed (ICMP errors on the connected socket are handed to
the session, which also watches for silence) and the model requested again,
keeping every unit already recovered.  The run always ends with a summary and
an exit status that tell the truth (:func:`exit_status`): a disk that refuses
the output ends the stream at once, and the summary goes to stderr if it
cannot be written either.
With ``--preview-port`` every render is also published to the live MJPEG
preview of :mod:`client.preview`.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import sys
import time

import asyncio_dgram

from sgi import __version__
from sgi.client.render_worker import peak_rss_mb
from sgi.errors import SGIError
from sgi.files import check_output_dir
from sgi.quantities import argument_type, number_in, parse_duration, parse_host_port
from sgi.render import DEFAULT_VIEW, parse_view, view_direction
from sgi.transport.wire import DEFAULT_MAX_DATAGRAM, MAX_UDP_PAYLOAD


def _deadline(text: str) -> float:
    value = parse_duration(text)
    if not 0.1 <= value <= 3600:
        raise ValueError(f"deadline {text} not within 0.1 s .. 1 h")
    return value


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="sgi-client",
        description=(
            "Request a model from sgi-server over UDP and refine it progressively: each layer "
            "is decoded as soon as the FEC blocks carrying it allow, and each refinement "
            "leaves refine-NN.png (offscreen render), refine-NN.ply and .glb and a line in "
            "progress.jsonl in --out. At the deadline (or when the server ends the stream) "
            "what arrived is decoded with lost slices concealed; summary.json has the "
            "totals, the time to the first preview and to the final quality."
        ),
    )
    p.add_argument("--version", action="version", version=f"sgi-client {__version__}")
    p.add_argument(
        "--server",
        required=True,
        type=argument_type(parse_host_port, "HOST:PORT"),
        help="the server, HOST:PORT",
    )
    p.add_argument("--model", required=True, help="model name (a file stem in its --models)")
    p.add_argument("--out", required=True, metavar="DIR", help="output directory")
    p.add_argument(
        "--deadline",
        type=argument_type(_deadline, "duration"),
        default=10.0,
        help="stop waiting this long after the request, e.g. 10s, 2500ms (default 10s)",
    )
    p.add_argument(
        "--preview-port",
        type=argument_type(number_in(int, 0, 65535), "port"),
        help="serve a live MJPEG preview of the refinements on this HTTP port",
    )
    p.add_argument("--preview-host", default="127.0.0.1", help="preview address (127.0.0.1)")
    p.add_argument(
        "--preview-linger",
        type=argument_type(parse_duration, "duration"),
        default=5.0,
        help="keep the preview up this long after the stream, or until a page has fetched "
        "the final frame (default 5s)",
    )
    p.add_argument(
        "--view",
        type=argument_type(parse_view, "view"),
        default=DEFAULT_VIEW,
        metavar="AZ,EL",
        help="camera azimuth,elevation of the renders in degrees, as sgi render's (default 30,20)",
    )
    p.add_argument(
        "--datagram",
        type=argument_type(number_in(int, 256, MAX_UDP_PAYLOAD), "datagram size"),
        default=DEFAULT_MAX_DATAGRAM,
        help=f"largest datagram to accept (default {DEFAULT_MAX_DATAGRAM})",
    )
    p.add_argument(
        "--no-repair",
        action="store_true",
        help="ask for a forward-only stream: each FEC block once, no repair rounds; what "
        "arrived is decoded and concealed when the server closes or at --deadline",
    )
    p.add_argument(
        "--no-render", action="store_true", help="write meshes and progress but no renders"
    )
    p.add_argument("--quiet", action="store_true", help="no progress lines on stderr")
    return p


#: Exit statuses: a final mesh written (and every render asked for); nothing
#: decoded, or the output could not be written, or renders are missing (the
#: render child died or hung: the meshes and summary are there, the summary's
#: ``render_error`` says why); the server refused the request or the input was bad.
EXIT_OK, EXIT_FAILED, EXIT_REFUSED = 0, 1, 2


async def run_session(session, sock, wake: asyncio.Event, on_event=None) -> None:
    """Drive a :class:`~sgi.transport.session.client.ClientSession` until it closes.

    Handles its timers, sends what it has to send, hands every event to
    ``on_event`` and sleeps until ``wake`` is set (by whoever feeds it the
    datagrams that arrive) or its next timer is due.
    """
    from sgi.transport.session.state import ClientState

    loop = asyncio.get_running_loop()
    while True:
        now = loop.time()
        timer = session.get_timer()
        if timer is not None and timer <= now:
            session.handle_timer(now)
        for data in session.datagrams_to_send(now):
            try:
                await sock.send(data)
            except ConnectionRefusedError:  # an ICMP error of an earlier datagram
                session.receive_unreachable(loop.time())
            except (OSError, asyncio_dgram.TransportClosed):
                pass  # retransmission timers cover it
        while (event := session.next_event()) is not None:
            if on_event is not None:
                on_event(event)
        if session.state is ClientState.CLOSED:
            return
        timer = session.get_timer()
        delay = 0.05 if timer is None else max(0.0, timer - loop.time())
        wake.clear()
        try:
            await asyncio.wait_for(wake.wait(), delay)
        except TimeoutError:
            pass


class StreamClient:
    """Run one :class:`ClientSession` over a socket and write its refinements."""

    def __init__(self, session, make_writer, preview=None, log=None):
        self.session, self.preview = session, preview
        # Made when the manifest arrives, so a refused request leaves no output behind.
        self.make_writer = make_writer
        self.writer = None
        self.log = log or (lambda text: None)
        self.error: str | None = None
        self.disk_error: str | None = None  # the output could not be written
        self.stream_closed = None  # the session's StreamClosed
        self._wake = asyncio.Event()
        self._refined_layers = 0
        self._refining: asyncio.Task | None = None
        self._refine_again = False
        self._warm: asyncio.Task | None = None
        # What the last decode of every unit received found: (units, slices
        # concealed, layers used, layers complete), so the summary need not
        # decode the whole model a second time (a 1024 x 1024 grid: 100 MB).
        self._decoded_all: tuple[int, int, int, int] | None = None
        #: Every byte of every datagram that arrived (manifest, data with parity, control).
        self.bytes_received = 0

    async def run(self, server: tuple[str, int]) -> dict:
        loop = asyncio.get_running_loop()
        # The decoder's imports while the request and the manifest travel (the
        # renderer is warmed in its own process, client.render_worker).
        self._warm = asyncio.create_task(asyncio.to_thread(_import_decoder))
        sock = await asyncio_dgram.connect(server)
        receiver = asyncio.create_task(self._receive(sock, loop))
        try:
            await self._loop(sock, loop)
        finally:
            receiver.cancel()
            sock.close()
        if self._refining is not None:
            await self._refining
        return await self._summarize()

    async def _receive(self, sock, loop) -> None:
        while True:
            try:
                data, _ = await sock.recv()
            except asyncio_dgram.TransportClosed:
                return
            except ConnectionRefusedError:
                # ICMP port unreachable: the server is not up yet (the request's
                # retransmissions go on), or it died (the session re-requests).
                self.session.receive_unreachable(loop.time())
                self._wake.set()
                continue
            except OSError:
                continue
            self.bytes_received += len(data)
            self.session.receive_datagram(data, None, loop.time())
            self._wake.set()

    async def _loop(self, sock, loop) -> None:
        await run_session(self.session, sock, self._wake, self._on_event)

    def _on_event(self, event) -> None:
        from sgi.transport.session.events import ServerError, StreamClosed, UnitsRecovered

        if isinstance(event, UnitsRecovered):
            if event.layers_complete > self._refined_layers:
                self._schedule_refine()
        elif isinstance(event, ServerError):
            self.error = event.message
        elif isinstance(event, StreamClosed):
            self.stream_closed = event

    def _schedule_refine(self) -> None:
        if self.disk_error is not None:
            return
        if self._refining is not None and not self._refining.done():
            self._refine_again = True
            return
        self._refining = asyncio.create_task(self._refine())

    async def _refine(self, final: bool = False) -> None:
        try:
            await self._refine_and_write(final)
        except OSError as exc:
            # A full or read-only disk: nothing more can be kept, so the stream
            # ends now rather than at the deadline.
            self.disk_error = f"cannot write the output: {exc.strerror or exc}" + (
                f": {exc.filename}" if exc.filename else ""
            )
            self.log(f"sgi-client: error: {self.disk_error}")
            from sgi.transport import wire

            self.session.close(
                wire.CloseReason.ERROR, "client cannot write", asyncio.get_running_loop().time()
            )
            self._wake.set()

    async def _refine_and_write(self, final: bool) -> None:
        if self._warm is not None:
            await self._warm
        while True:
            self._refine_again = False
            s = self.session
            units = dict(s.units)
            if not final:  # one layer more per refinement (issue 16)
                from sgi.client.refine import one_layer_more

                units, more = one_layer_more(s.manifest, units, self._refined_layers)
                self._refine_again = more
            t0 = time.perf_counter()
            from sgi.transport.streaming import decode_units

            partial = await asyncio.to_thread(decode_units, s.manifest, units)
            if len(units) == len(s.units):
                self._decoded_all = (
                    len(units),
                    partial.slices_concealed,
                    partial.layers_used,
                    partial.layers_complete,
                )
            if self.writer is None:
                self.writer = self.make_writer()
            better = partial.layers_complete > self._refined_layers
            final = final or partial.exact  # everything is here: nothing will refine it
            if partial.decoded is not None and (final or better):
                self._refined_layers = max(self._refined_layers, partial.layers_complete)
                counters = {**s.counters(), "slices_concealed": partial.slices_concealed}
                extra = {
                    "units_received": len(units),
                    "units_total": s.manifest.n_units,
                    "exact": partial.exact,
                }
                record, png = await asyncio.to_thread(
                    self.writer.write,
                    partial.decoded,
                    partial.layers_complete,
                    counters,
                    final,
                    time.perf_counter() - t0,
                    extra,
                )
                self.log(
                    f"refinement {record.index}: {record.layers_complete}/{record.layers_total}"
                    f" layers complete at {record.seconds:.2f} s"
                )
                if self.preview is not None and png is not None:
                    from sgi.client.preview import encode_jpeg

                    jpeg, size = await asyncio.to_thread(encode_jpeg, png)
                    info = {
                        "refinement": record.index,
                        "layers": record.layers_complete,
                        "seconds": round(record.seconds, 3),
                        "final": record.final,
                    }
                    self.preview.publish_jpeg(jpeg, size, info, self.writer.glb_path(record))
            # This refinement's mesh and picture go before the next one is decoded:
            # two at once were a 1024 x 1024 grid's peak twice over.
            partial = png = None
            if final or not self._refine_again:
                return

    async def _summarize(self) -> dict:
        s = self.session
        if s.manifest is not None and self.writer is None and self.disk_error is None:
            try:
                self.writer = self.make_writer()
            except OSError as exc:
                self.disk_error = f"cannot write the output: {exc.strerror or exc}"
        last = self.writer.refinements[-1] if self.writer and self.writer.refinements else None
        if s.manifest is not None and (last is None or not last.final) and not self.disk_error:
            # The final refinement: everything, exact or concealed, marked final.
            await self._refine(final=True)
        concealed = layers_used = layers_complete = 0
        if s.manifest is not None:
            if self._decoded_all is not None and self._decoded_all[0] == len(s.units):
                _, concealed, layers_used, layers_complete = self._decoded_all
            else:
                from sgi.transport.streaming import decode_units

                partial = decode_units(s.manifest, dict(s.units))
                concealed, layers_used = partial.slices_concealed, partial.layers_used
                layers_complete = partial.layers_complete
                partial = None
        closed = self.stream_closed
        totals = {
            "model": s.model,
            **s.counters(),
            "slices_concealed": concealed,
            "units_received": len(s.units),
            "units_total": 0 if s.manifest is None else s.manifest.n_units,
            # How each unit ended: arrived whole, recovered by FEC, concealed, missing.
            **s.unit_fates(layers_used),
            "repair": s.repair,
            "layers_complete": layers_complete,
            "layers_total": 0 if s.manifest is None else len(s.manifest.sent_layers),
            "complete": s.complete,
            "end": None if closed is None else closed.reason,
            "close_acknowledged": None if closed is None else closed.acknowledged,
            "deadline_reached": bool(s.close_reason.startswith("deadline")),
            "datagrams_dropped": s.dropped,
            "server_unreachable": s.unreachable,
            "resumes": s.resumes,
            "error": self.error,
            "disk_error": self.disk_error,
            **stream_bytes(s.manifest, self.bytes_received),
            # This process's alone; the render child's is render_worker_peak_rss_mb.
            "client_peak_rss_mb": round(peak_rss_mb(), 1),
        }
        refinements = self.writer.refinements if self.writer is not None else []
        totals["status"] = _status(totals, bool(refinements) and self.disk_error is None)
        if self.writer is None:
            return {**totals, "final_mesh": None}
        try:
            return self.writer.finish(totals)
        except OSError as exc:
            self.disk_error = self.disk_error or f"cannot write the summary: {exc.strerror or exc}"
            return {**totals, "disk_error": self.disk_error, "status": "error"}


def stream_bytes(manifest, received: int) -> dict:
    """What the stream cost (issue 14): every byte received, the layers' bytes, bits per
    vertex of the mesh the model was coded from (None where the manifest did not come)."""
    out = {"bytes_received": received, "layer_bytes": None, "bits_per_input_vertex": None}
    if manifest is None:
        return out
    from sgi.transport.streaming import SIDE_TILE

    out["layer_bytes"] = int(manifest.unit_sizes[manifest.unit_tiles != SIDE_TILE].sum())
    mesh = manifest.header.get("mesh")
    vertices = mesh.get("vertices") if isinstance(mesh, dict) else None
    if isinstance(vertices, int) and vertices > 0:
        out["bits_per_input_vertex"] = round(received * 8 / vertices, 3)
    return out


def _status(totals: dict, decoded: bool) -> str:
    """``"complete"``, ``"partial"`` (a concealed or lower-layer decode) or ``"error"``."""
    if not decoded or totals["error"] or totals["disk_error"]:
        return "error"
    return "complete" if totals["complete"] else "partial"


def exit_status(summary: dict, session) -> tuple[int, str | None]:
    """The exit status of a run and the one-line reason for a failed one."""
    if summary.get("error"):
        return EXIT_REFUSED, f"the server says: {summary['error']}"
    if summary.get("disk_error"):
        return EXIT_FAILED, summary["disk_error"]
    if session.manifest is None:
        why = session.close_reason or "the stream ended"
        return EXIT_FAILED, f"nothing decoded: no manifest arrived ({why})"
    if summary.get("final_mesh") is None:
        why = session.close_reason or "the stream ended"
        return EXIT_FAILED, f"nothing decoded: the stream stopped after the manifest ({why})"
    if summary.get("render_error"):
        missing = summary.get("renders_missing")
        return EXIT_FAILED, (
            f"{missing} of {summary.get('refinements')} refinements have no render: "
            f"{summary['render_error']} (the meshes and the summary are written)"
        )
    return EXIT_OK, None


def _import_decoder() -> None:
    import glymur  # noqa: F401  (imported by the first JPEG 2000 decode: 0.2-1.2 s cold)

    import sgi.transport.streaming  # noqa: F401  (the codec: ~0.5 s cold)


async def run(args) -> int:
    """The client's run; its render child (none with ``--no-render``) is reaped on every way out."""
    renderer = None
    t0 = time.monotonic()
    if not args.no_render:
        from sgi.client.refine import DEFAULT_RENDER_SIZE
        from sgi.client.render_worker import RenderWorker

        # The render child starts first, from this thread (the parent-death
        # signal follows the thread that forked) and before any other thread.
        renderer = RenderWorker(size=DEFAULT_RENDER_SIZE).start()
    try:
        return await _run(args, renderer, t0)
    finally:
        if renderer is not None:
            renderer.close()  # at most CLOSE_GRACE s, and only on the way out


async def _run(args, renderer, t0: float) -> int:
    from sgi.client.refine import DEFAULT_RENDER_SIZE, RefinementWriter
    from sgi.client.render_worker import RenderWorkerError
    from sgi.transport.session.client import ClientSession

    log = (lambda t: None) if args.quiet else (lambda t: print(t, file=sys.stderr, flush=True))
    loop = asyncio.get_running_loop()
    preview = None
    if args.preview_port is not None:
        from sgi.client.preview import PreviewServer

        preview = PreviewServer(args.preview_host, args.preview_port, view=args.view)
        await preview.start()
        log(f"preview on http://{args.preview_host}:{preview.address[1]}/")
    # The renderer's start (its child's pyrender import and first OSMesa context:
    # about 2 s, ten renders' worth) is paid before the request, as a viewer has
    # its renderer up before it asks for a model; summary.json says how long.
    # So is the decoder's import (the codec, glymur, OpenJPEG: ~0.5 s cold): a
    # 4 kB base layer arrives in 20 ms at 2 Mbit/s, and the first preview waited
    # for the import instead (issue 14).
    await asyncio.to_thread(_import_decoder)
    if renderer is not None:
        try:
            await asyncio.to_thread(renderer.wait_ready)
        except RenderWorkerError as exc:  # the run goes on without renders; the summary says so
            log(f"sgi-client: error: {exc}")
    startup = time.monotonic() - t0
    started = loop.time()
    request_time = time.monotonic()

    def make_writer():
        return RefinementWriter(
            args.out,
            started=request_time,
            render_size=None if args.no_render else DEFAULT_RENDER_SIZE,
            startup_seconds=startup,
            view_direction=tuple(view_direction(*args.view)),
            renderer=renderer,
        )

    session = ClientSession(
        args.model,
        started,
        max_datagram=args.datagram,
        deadline=args.deadline,
        repair=not args.no_repair,
    )
    if preview is not None:
        preview.watch(session.counters, origin=request_time)  # the page's packet timeline
    client = StreamClient(session, make_writer, preview, log)
    try:
        summary = await client.run(args.server)
        if preview is not None:
            preview.complete()
            await preview.linger(args.preview_linger)
    finally:
        if preview is not None:
            await preview.close()
    line = json.dumps(summary)
    try:
        print(line, flush=True)
    except OSError:  # stdout on the full disk too: the summary goes to stderr
        print(line, file=sys.stderr, flush=True)
    status, reason = exit_status(summary, session)
    if reason is not None:
        print(f"sgi-client: error: {reason}", file=sys.stderr)
    return status


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        check_output_dir(args.out)
        return asyncio.run(run(args))
    except SGIError as exc:
        print(f"sgi-client: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
