"""The live preview: HTTP by hand, the MJPEG stream, bounded memory, and a real browser."""

from __future__ import annotations

import asyncio
import contextlib
import html
import io
import json
import shutil
import socket
import threading

import numpy as np
import pytest
from PIL import Image

from sgi.client.preview import BOUNDARY, PART_SEPARATOR, PreviewServer, encode_jpeg

#: Sockets and subprocesses: never let one hang the suite.
pytestmark = pytest.mark.timeout(180)

RED = (200, 40, 40)
BLUE = (40, 60, 210)


def picture(color, size=(160, 120), stripe=True) -> np.ndarray:
    """``(h, w, 3) uint8`` of one colour, with a white stripe so it is not trivially flat."""
    pixels = np.empty((size[1], size[0], 3), np.uint8)
    pixels[:] = color
    if stripe:
        pixels[: size[1] // 8] = 255
    return pixels


def png(pixels: np.ndarray) -> bytes:
    out = io.BytesIO()
    Image.fromarray(pixels).save(out, format="PNG")
    return out.getvalue()


def mean_color(image: Image.Image, bottom_fraction=0.5) -> np.ndarray:
    """Mean RGB of the lower part of an image (below the stripe)."""
    pixels = np.asarray(image.convert("RGB"), float)
    return pixels[int(pixels.shape[0] * (1 - bottom_fraction)) :].reshape(-1, 3).mean(axis=0)


async def request(server, raw: bytes, read_all=True) -> tuple[int, dict, bytes]:
    host, port = server.address
    reader, writer = await asyncio.open_connection(host, port)
    writer.write(raw)
    await writer.drain()
    data = await reader.read() if read_all else b""
    writer.close()
    head, _, body = data.partition(b"\r\n\r\n")
    lines = head.decode("latin-1").split("\r\n")
    headers = dict(line.split(": ", 1) for line in lines[1:] if ": " in line)
    status = int(lines[0].split()[1]) if lines[0] else 0
    return status, headers, body


def get(path: str, method="GET", extra="", host="127.0.0.1") -> bytes:
    return f"{method} {path} HTTP/1.1\r\nHost: {host}\r\n{extra}\r\n".encode()


async def started(**kwargs) -> PreviewServer:
    server = PreviewServer("127.0.0.1", 0, **kwargs)
    await server.start()
    return server


async def read_part(reader) -> bytes:
    """The next JPEG of the MJPEG stream: everything up to the next boundary."""
    return (await reader.readuntil(PART_SEPARATOR))[: -len(PART_SEPARATOR)]


async def open_stream(server):
    """Connect to /stream.mjpg and read up to the first part's body."""
    host, port = server.address
    reader, writer = await asyncio.open_connection(host, port)
    writer.write(get("/stream.mjpg"))
    head = await reader.readuntil(b"\r\n\r\n")
    assert await reader.readuntil(b"\r\n\r\n") == PART_SEPARATOR[2:]
    return head, reader, writer


def test_jpeg_from_png_array_and_alpha_keeps_the_picture():
    pixels = picture(RED)
    for source in (
        pixels,
        png(pixels),
        np.dstack([pixels, np.full(pixels.shape[:2], 9, np.uint8)]),
    ):
        jpeg, size = encode_jpeg(source)
        decoded = Image.open(io.BytesIO(jpeg))
        assert decoded.format == "JPEG" and size == decoded.size == (160, 120)
        assert np.allclose(mean_color(decoded), RED, atol=4)
    with pytest.raises(TypeError):
        encode_jpeg(pixels.astype(float))
    with pytest.raises(TypeError):
        encode_jpeg("frame.png")


def test_page_status_still_frame_and_errors():
    async def scenario():
        server = await started(title="spot <preview>")
        try:
            results = {"page": await request(server, get("/"))}
            results["empty_status"] = await request(server, get("/status"))
            results["no_frame"] = await request(server, get("/frame.jpg"))
            server.publish(png(picture(RED)), info={"layers": 1})
            results["status"] = await request(server, get("/status?t=1"))
            results["frame"] = await request(server, get("/frame.jpg"))
            results["head"] = await request(server, get("/", "HEAD"))
            results["missing"] = await request(server, get("/nope"))
            results["post"] = await request(server, get("/", "POST"))
            results["body"] = await request(server, get("/", extra="Content-Length: 5\r\n"))
            results["garbage"] = await request(server, b"\x00\xffnonsense\r\n\r\n")
            results["huge"] = await request(server, b"GET / HTTP/1.1\r\nX: " + b"a" * 20000)
            return results
        finally:
            await server.close()

    r = asyncio.run(scenario())
    status, headers, body = r["page"]
    assert status == 200 and headers["Content-Type"].startswith("text/html")
    assert b'<img id="preview"' in body and b'.src = "/stream.mjpg"' in body
    assert b"spot &lt;preview&gt;" in body and int(headers["Content-Length"]) == len(body)
    # The 3D view is built from the package's own files only: the page works offline.
    assert b'<canvas id="view3d"' in body and b'"three": "/static/three.module.min.js"' in body
    assert b"http://" not in body and b"https://" not in body
    assert json.loads(r["empty_status"][2])["frame"] is None
    assert r["no_frame"][0] == 404
    status = json.loads(r["status"][2])
    assert status["frame"] == 1 and status["info"] == {"layers": 1}
    assert (status["width"], status["height"]) == (160, 120)
    assert r["frame"][0] == 200 and Image.open(io.BytesIO(r["frame"][2])).format == "JPEG"
    assert r["head"][0] == 200 and r["head"][2] == b"" and int(r["head"][1]["Content-Length"]) > 0
    assert r["missing"][0] == 404
    assert r["post"][0] == 405 and r["post"][1]["Allow"] == "GET, HEAD"
    assert r["body"][0] == 413
    assert r["garbage"][0] == 400
    assert r["huge"][0] == 431


def test_a_client_that_never_finishes_its_request_is_dropped():
    async def scenario():
        server = await started(request_timeout=0.1)
        try:
            host, port = server.address
            reader, writer = await asyncio.open_connection(host, port)
            writer.write(b"GET / HTTP/1.1\r\n")  # ... and nothing more
            data = await asyncio.wait_for(reader.read(), 10)
            writer.close()
            return data
        finally:
            await server.close()

    assert asyncio.run(scenario()) == b""


def test_stream_pushes_each_frame_without_waiting_for_the_next():
    async def scenario():
        server = await started()
        try:
            head, reader, writer = await open_stream(server)
            server.publish(picture(RED))
            # Read frame 1 completely before frame 2 exists: it was not held back.
            first = await asyncio.wait_for(read_part(reader), 10)
            viewers = server.status()["viewers"]
            server.publish(png(picture(BLUE)))
            second = await asyncio.wait_for(read_part(reader), 10)
            writer.close()
            return head, first, second, viewers
        finally:
            await server.close()

    head, first, second, viewers = asyncio.run(scenario())
    assert b"Content-Type: multipart/x-mixed-replace; boundary=" + BOUNDARY in head
    assert viewers == 1
    assert np.allclose(mean_color(Image.open(io.BytesIO(first))), RED, atol=4)
    assert np.allclose(mean_color(Image.open(io.BytesIO(second))), BLUE, atol=4)


def test_a_new_viewer_gets_the_latest_frame_at_once():
    async def scenario():
        server = await started()
        try:
            server.publish(picture(RED))
            server.publish(picture(BLUE))
            _, reader, writer = await open_stream(server)
            jpeg = await asyncio.wait_for(read_part(reader), 10)
            writer.close()
            return jpeg
        finally:
            await server.close()

    assert np.allclose(mean_color(Image.open(io.BytesIO(asyncio.run(scenario())))), BLUE, atol=4)


def test_a_stalled_viewer_holds_one_frame_then_is_dropped():
    noise = np.random.default_rng(0).integers(0, 256, (480, 640, 3), dtype=np.uint8)

    async def scenario():
        server = await started(send_timeout=0.5)
        try:
            host, port = server.address
            reader, writer = await asyncio.open_connection(host, port)
            # A small receive buffer, so the kernel soaks up little of what is not read.
            writer.transport.get_extra_info("socket").setsockopt(
                socket.SOL_SOCKET, socket.SO_RCVBUF, 4096
            )
            writer.write(get("/stream.mjpg"))  # and then never read
            while server.status()["viewers"] == 0:
                await asyncio.sleep(0.001)
            sizes, worst = [], 0
            for i in range(60):
                frame = noise.copy()
                frame[0, 0] = i
                server.publish(frame)
                sizes.append(len(server._latest.part))
                await asyncio.sleep(0.002)
                worst = max(worst, server.buffered_bytes())
            while server.status()["viewers"]:
                await asyncio.sleep(0.01)
            writer.close()
            return sizes, worst, server.viewers_dropped, server.buffered_bytes()
        finally:
            await server.close()

    sizes, worst, dropped, after = asyncio.run(scenario())
    print(f"published {sum(sizes)} bytes, at most {worst} buffered, frame {max(sizes)}")
    # 60 frames of ~ 0.9 MB were published; the stalled connection held about one.
    assert sum(sizes) > 40 * max(sizes) and worst <= 2 * max(sizes)
    assert dropped == 1 and after == 0


def test_viewers_and_connections_are_capped():
    async def scenario():
        server = await started(max_viewers=2)
        try:
            host, port = server.address
            streams = []
            for _ in range(2):
                streams.append((await open_stream(server))[2])
            third = await request(server, get("/stream.mjpg"))
            page = await request(server, get("/"))
            for writer in streams:
                writer.close()
            return third, page
        finally:
            await server.close()

    third, page = asyncio.run(scenario())
    assert third[0] == 503 and page[0] == 200


def test_port_in_use_is_a_clear_error():
    from sgi.errors import ConfigError

    async def scenario():
        first = await started()
        try:
            second = PreviewServer("127.0.0.1", first.address[1])
            with pytest.raises(ConfigError, match="cannot serve the preview on 127.0.0.1:"):
                await second.start()
        finally:
            await first.close()

    asyncio.run(scenario())


def test_idle_connections_from_one_address_cannot_lock_out_a_request():
    # Issue #15, item 7: 70 connections that never send a request, reopened as the
    # server drops them, made every other request get 503.  Now the one that has
    # waited longest for its request head makes room for a newcomer.
    async def scenario():
        server = await started(request_timeout=0.9)
        host, port = server.address
        idle: list[asyncio.StreamWriter] = []
        answers, held = [], []
        try:
            for _ in range(3):
                # The flood opens 70 more, from the probes' own address.
                for _ in range(70):
                    idle.append((await asyncio.open_connection(host, port))[1])
                held.append(sum(server.connections_by_address().values()))
                for _ in range(20):
                    answers.append((await request(server, get("/status")))[0])
                await asyncio.sleep(0.3)
            return answers, held
        finally:
            for writer in idle:
                writer.close()
            await server.close()

    answers, held = asyncio.run(scenario())
    assert answers == [200] * 60
    assert max(held) <= 16  # the default share of one address


def test_one_address_holds_at_most_its_share_of_connections():
    async def scenario():
        server = await started(max_per_address=4)
        host, port = server.address
        flood = []
        try:
            for _ in range(10):
                # Another loopback address: the limit is per address.
                reader, writer = await asyncio.open_connection(
                    host, port, local_addr=("127.0.0.2", 0)
                )
                flood.append((reader, writer))
            await asyncio.sleep(0.1)
            per_address = server.connections_by_address()
            answer = await request(server, get("/status"))
            return per_address, answer[0]
        finally:
            for _, writer in flood:
                writer.close()
            await server.close()

    per_address, status = asyncio.run(scenario())
    assert per_address.get("127.0.0.2") == 4
    assert status == 200


def test_a_foreign_host_header_is_refused_against_dns_rebinding():
    async def scenario():
        server = await started()
        port = server.address[1]
        try:
            hosts = [
                "evil.example",
                f"evil.example:{port}",
                f"127.0.0.1:{port}",
                f"localhost:{port}",
                "LOCALHOST",
                "preview.localhost",
                f"[::1]:{port}",
                "10.1.2.3",
            ]
            return {h: (await request(server, get("/status", host=h)))[0] for h in hosts}
        finally:
            await server.close()

    status = asyncio.run(scenario())
    assert status.pop("evil.example") == 421 and status.pop(next(iter(status))) == 421
    assert set(status.values()) == {200}


def test_a_request_with_bare_line_feeds_is_answered():
    async def scenario():
        server = await started(request_timeout=2.0)
        try:
            return await asyncio.wait_for(
                request(server, b"GET /status HTTP/1.1\nHost: 127.0.0.1\n\n"), 10
            )
        finally:
            await server.close()

    status, _, body = asyncio.run(scenario())
    assert status == 200 and json.loads(body)["frames"] == 0


def test_complete_is_shown_and_linger_ends_when_the_final_frame_is_fetched():
    async def scenario():
        server = await started()
        try:
            server.publish(picture(RED), info={"refinement": 1})
            before = json.loads((await request(server, get("/status")))[2])
            server.complete()
            after = json.loads((await request(server, get("/status")))[2])
            loop = asyncio.get_running_loop()
            t0 = loop.time()
            # No page fetches the final frame: linger waits its whole time.
            assert await server.linger(0.3) is False
            waited = loop.time() - t0
            lingering = asyncio.create_task(server.linger(60.0))
            await asyncio.sleep(0.05)
            assert not lingering.done()
            frame = await request(server, get(f"/frame.jpg?n={after['frame']}"))
            fetched = await asyncio.wait_for(lingering, 10)
            return before, after, waited, frame[0], fetched
        finally:
            await server.close()

    before, after, waited, frame_status, fetched = asyncio.run(scenario())
    assert before["complete"] is False and after["complete"] is True
    assert after["frame"] == 1 and waited >= 0.3
    assert frame_status == 200 and fetched is True


def glb_file(path, vertices, faces) -> bytes:
    """Write a GLB as the client does (sgi.codec.mesh.save_mesh); returns its bytes."""
    from sgi.codec.mesh import save_mesh

    save_mesh(path, np.asarray(vertices, float), np.asarray(faces, np.int64))
    return path.read_bytes()


TETRAHEDRON = (
    [[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]],
    [[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]],
)


def test_the_mesh_route_serves_the_latest_refinements_glb_and_nothing_else(tmp_path):
    from importlib import resources

    from sgi.client.preview import MAX_MESH_BYTES, STATIC_FILES
    from sgi.errors import ConfigError

    small = glb_file(tmp_path / "refine-01.glb", *TETRAHEDRON)
    vertices, faces = TETRAHEDRON
    large = glb_file(tmp_path / "refine-02.glb", np.asarray(vertices) * 2.0, faces)
    assert small != large
    jpeg, size = encode_jpeg(picture(RED))

    async def scenario():
        server = await started()
        try:
            r = {"none": await request(server, get("/mesh.glb"))}
            server.publish_jpeg(jpeg, size, {"refinement": 1}, tmp_path / "refine-01.glb")
            r["first"] = await request(server, get("/mesh.glb?n=1"))
            server.publish_jpeg(jpeg, size, {"refinement": 2}, str(tmp_path / "refine-02.glb"))
            server.publish_jpeg(jpeg, size, {"refinement": 3})  # a frame without a mesh
            r["latest"] = await request(server, get("/mesh.glb?n=1"))
            r["head"] = await request(server, get("/mesh.glb", "HEAD"))
            r["status"] = json.loads((await request(server, get("/status")))[2])
            for path in (
                "/mesh.glb/",
                "/mesh.glb/../preview.py",
                "/refine-02.glb",
                "/static/",
                "/static/preview.py",
                "/static/../preview.py",
                "/static/%2e%2e/preview.py",
                "/static//three.module.min.js",
                "/static/three.module.min.js/",
                "/client/static/viewer.js",
            ):
                r[path] = await request(server, get(path))
            r["post"] = await request(server, get("/mesh.glb", "POST"))
            r["static"] = {
                name: await request(server, get(f"/static/{name}")) for name in STATIC_FILES
            }
            with pytest.raises(ConfigError, match="too large for the preview"):
                server.publish_jpeg(jpeg, size, None, b"x" * (MAX_MESH_BYTES + 1))
            server.publish_jpeg(jpeg, size, None, tmp_path / "gone.glb")
            r["gone"] = await request(server, get("/mesh.glb"))
            server.publish_jpeg(jpeg, size, None, bytearray(small))
            r["bytes"] = await request(server, get("/mesh.glb"))
            return r
        finally:
            await server.close()

    r = asyncio.run(scenario())
    assert r["none"][0] == 404
    assert r["first"][0] == 200 and r["first"][2] == small
    assert r["first"][1]["X-Refinement"] == "1"
    assert r["first"][1]["Content-Type"] == "model/gltf-binary"
    # Whatever the query asks, it is the latest mesh given, with the frame it came with.
    status, headers, body = r["latest"]
    assert status == 200 and body == large and headers["X-Refinement"] == "2"
    assert int(headers["Content-Length"]) == len(large) and body[:4] == b"glTF"
    assert r["head"][0] == 200 and r["head"][2] == b""
    assert int(r["head"][1]["Content-Length"]) == len(large)
    assert r["status"]["frame"] == 3 and r["status"]["mesh"] == 2
    for path in (p for p in r if p.startswith("/")):
        assert r[path][0] == 404, path
    assert r["post"][0] == 405
    package = resources.files("sgi.client") / "static"
    for name, (status, headers, body) in r["static"].items():
        assert status == 200 and body == (package / name).read_bytes(), name
        assert headers["Content-Type"] == STATIC_FILES[name]
    assert b"three.js authors" in r["static"]["LICENSE.three"][2]
    assert r["gone"][0] == 404
    assert r["bytes"][0] == 200 and r["bytes"][2] == small


# ---------------------------------------------------------------- in a real browser

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
CHROMEDRIVER = shutil.which("chromedriver")


class BackgroundPreview:
    """A PreviewServer on its own event loop in a thread, for blocking browser calls."""

    def __init__(self, **kwargs):
        self.kwargs = kwargs

    def __enter__(self):
        self.loop = asyncio.new_event_loop()
        self.thread = threading.Thread(target=self.loop.run_forever, daemon=True)
        self.thread.start()
        self.server = PreviewServer("127.0.0.1", 0, **self.kwargs)
        self.call(self.server.start())
        return self

    def call(self, coroutine):
        return asyncio.run_coroutine_threadsafe(coroutine, self.loop).result(30)

    def publish(self, image, info=None):
        async def publish():
            return self.server.publish(image, info)

        return self.call(publish())

    def __exit__(self, *exc):
        self.call(self.server.close())
        self.loop.call_soon_threadsafe(self.loop.stop)
        self.thread.join(10)
        self.loop.close()


@contextlib.contextmanager
def chromium(*flags, window="800,600"):
    """A headless Chromium driven by Selenium, with ``flags`` added."""
    if CHROMIUM is None or CHROMEDRIVER is None:
        pytest.skip("chromium and chromedriver are not installed")
    webdriver = pytest.importorskip("selenium.webdriver")
    from selenium.webdriver.chrome.service import Service

    options = webdriver.ChromeOptions()
    options.binary_location = CHROMIUM
    options.page_load_strategy = "eager"  # do not wait on the endless stream either way
    for argument in (
        "--headless=new",
        "--no-sandbox",
        "--disable-dev-shm-usage",
        f"--window-size={window}",
        *flags,
    ):
        options.add_argument(argument)
    driver = webdriver.Chrome(service=Service(CHROMEDRIVER), options=options)
    try:
        yield driver
    finally:
        driver.quit()


@pytest.fixture
def browser():
    with chromium("--disable-gpu") as driver:
        yield driver


@pytest.fixture
def webgl_browser():
    """WebGL in software (SwiftShader), as on a machine without a GPU."""
    with chromium("--use-angle=swiftshader", "--enable-unsafe-swiftshader", window="1200,900") as d:
        yield d


@pytest.fixture
def browser_without_webgl():
    with chromium("--disable-gpu", "--disable-3d-apis") as driver:
        yield driver


def wait_for_color(driver, element, color, timeout=30.0):
    """Screenshot ``element`` until its lower half has ``color``; returns that mean colour."""
    from selenium.webdriver.support.ui import WebDriverWait

    seen = []

    def shows_it(_):
        with contextlib.suppress(Exception):
            shot = Image.open(io.BytesIO(element.screenshot_as_png))
            seen.append(mean_color(shot))
            return np.allclose(seen[-1], color, atol=12)
        return False

    try:
        WebDriverWait(driver, timeout, poll_frequency=0.05).until(shows_it)
    except Exception as exc:
        raise AssertionError(f"the page never showed {color}; last seen {seen[-1:]}") from exc
    return seen[-1]


@pytest.mark.timeout(120)
def test_headless_chromium_sees_the_second_refinement_replace_the_first(browser):
    with BackgroundPreview() as preview:
        browser.get(preview.server.url)
        image = browser.find_element("id", "preview")
        preview.publish(png(picture(RED)), info={"refinement": 1})
        first = wait_for_color(browser, image, RED)
        preview.publish(picture(BLUE), info={"refinement": 2})
        second = wait_for_color(browser, image, BLUE)
        width = browser.execute_script("return arguments[0].naturalWidth", image)
        from selenium.webdriver.support.ui import WebDriverWait

        WebDriverWait(browser, 30).until(
            lambda d: '"refinement": 2' in d.find_element("id", "status").text
        )
    assert np.abs(first - second).max() > 100  # the picture on the page changed
    assert width == 160


@pytest.mark.timeout(120)
def test_headless_chromium_is_told_the_stream_is_complete_and_keeps_the_final_frame(browser):
    from selenium.webdriver.support.ui import WebDriverWait

    with BackgroundPreview() as preview:
        browser.get(preview.server.url)
        image = browser.find_element("id", "preview")
        preview.publish(png(picture(RED)), info={"refinement": 1, "layers": 3})
        wait_for_color(browser, image, RED)

        async def finish():
            preview.server.complete()
            return await preview.server.linger(30.0)

        # The client's linger ends as soon as the page has fetched the final still.
        assert preview.call(finish()) is True
        WebDriverWait(browser, 30).until(
            lambda d: "stream complete" in d.find_element("id", "state").text
        )
    # The server is gone; the page still shows the final frame and says it is final.
    state = browser.find_element("id", "state").text
    assert state.startswith("stream complete: refinement 1, 3 layers") and "(final)" in state
    assert "/frame.jpg?n=1" in image.get_attribute("src")
    wait_for_color(browser, image, RED, timeout=5)


BACKGROUND_3D = np.array([51, 51, 51])  # the 3D view's clear colour, #333333


def canvas_pixels(element) -> np.ndarray:
    """``(h, w, 3) int`` screenshot of a page element."""
    return np.asarray(Image.open(io.BytesIO(element.screenshot_as_png)).convert("RGB"), int)


def drawn_fraction(pixels: np.ndarray) -> float:
    """Share of pixels that are not the 3D view's background."""
    return float((np.abs(pixels - BACKGROUND_3D).max(axis=2) > 24).mean())


def spot_glb(path) -> bytes:
    """The bundled Spot as the client writes a refinement's GLB."""
    from importlib import resources

    import trimesh

    with resources.as_file(resources.files("sgi.data") / "spot.ply") as ply:
        mesh = trimesh.load(ply, process=False)
    return glb_file(path, mesh.vertices, mesh.faces)


@pytest.mark.timeout(120)
def test_headless_chromium_draws_the_mesh_in_3d_and_a_drag_turns_it(webgl_browser, tmp_path):
    from selenium.webdriver.common.action_chains import ActionChains
    from selenium.webdriver.support.ui import WebDriverWait

    driver = webgl_browser
    spot_glb(tmp_path / "refine-01.glb")
    vertices, faces = TETRAHEDRON
    glb_file(tmp_path / "refine-02.glb", np.asarray(vertices, float) * 0.3, faces)
    jpeg, size = encode_jpeg(picture(RED))
    with BackgroundPreview() as preview:

        async def publish(number):
            info = {"refinement": number}
            path = tmp_path / f"refine-{number:02d}.glb"
            return preview.server.publish_jpeg(jpeg, size, info, path)

        driver.get(preview.server.url)
        canvas = driver.find_element("id", "view3d")
        caption = driver.find_element("id", "view3d-state")
        assert preview.call(publish(1)) == 1
        WebDriverWait(driver, 30).until(lambda d: "3D view: refinement 1" in caption.text)
        before = canvas_pixels(canvas)
        ActionChains(driver).move_to_element(canvas).click_and_hold().move_by_offset(
            150, 40
        ).release().perform()
        WebDriverWait(driver, 10).until(
            lambda d: np.abs(canvas_pixels(canvas) - before).max(axis=2).mean() > 0
        )
        turned = canvas_pixels(canvas)
        assert preview.call(publish(2)) == 2
        WebDriverWait(driver, 30).until(lambda d: "3D view: refinement 2" in caption.text)
        second = canvas_pixels(canvas)
        assert driver.find_element("id", "preview").is_displayed()  # the MJPEG image beside it
    changed = (np.abs(turned - before).max(axis=2) > 24).mean()
    print(f"drawn {drawn_fraction(before):.3f}, turned {drawn_fraction(turned):.3f}, ", end="")
    print(f"changed {changed:.3f}, second {drawn_fraction(second):.3f}")
    # Spot is drawn, filling much of the view but not all of it.
    assert 0.1 < drawn_fraction(before) < 0.9, drawn_fraction(before)
    # The drag turned the model: a good part of the picture changed, and it is still drawn.
    assert changed > 0.05, changed
    assert 0.1 < drawn_fraction(turned) < 0.9
    # The next refinement replaced the mesh in the same view: a small tetrahedron now.
    assert 0 < drawn_fraction(second) < drawn_fraction(turned) / 2


@pytest.mark.timeout(120)
def test_without_webgl_the_page_keeps_the_mjpeg_image(browser_without_webgl, tmp_path):
    from selenium.webdriver.support.ui import WebDriverWait

    driver = browser_without_webgl
    glb_file(tmp_path / "refine-01.glb", *TETRAHEDRON)
    jpeg, size = encode_jpeg(picture(RED))
    with BackgroundPreview() as preview:

        async def publish():
            return preview.server.publish_jpeg(
                jpeg, size, {"refinement": 1}, tmp_path / "refine-01.glb"
            )

        driver.get(preview.server.url)
        caption = driver.find_element("id", "view3d-state")
        WebDriverWait(driver, 30).until(lambda d: "no WebGL" in caption.text)
        preview.call(publish())
        wait_for_color(driver, driver.find_element("id", "preview"), RED)
        assert not driver.find_element("id", "view3d").is_displayed()
        assert driver.execute_script("return window.sgiViewer === undefined")


@pytest.mark.slow
@pytest.mark.timeout(180)
def test_headless_chromium_watches_a_running_sgi_client_through_a_lossy_proxy(
    webgl_browser, tmp_path
):
    """The real thing: sgi-server streams Spot through a 5 % lossy sgi-netem to sgi-client,
    whose preview Chromium watches: each refinement is shown, the timeline's counts are the
    client's own, and the 3D view, started from the client's --view, keeps the final mesh."""
    import signal
    import subprocess
    import sys

    from conftest import SPOT
    from selenium.webdriver.support.ui import WebDriverWait

    from sgi.render import view_direction

    driver = webgl_browser
    view = (60.0, 25.0)
    models = tmp_path / "models"
    models.mkdir()
    shutil.copy(SPOT, models / "spot.ply")
    server = subprocess.Popen(
        [sys.executable, "-m", "sgi.server.cli", "--models", str(models), "--port", "0"]
        # sgi demo's model and blocks (each layer in blocks of its own), at a quarter of its
        # rate: on a busy machine a refinement's decode and render outlast a layer at 200 kbit/s.
        + ["--cache-dir", str(tmp_path / "cache"), "--res", "64", "64", "128", "--bpp", "12"]
        + ["--tile-size", "32", "--split", "0.25", "0.25", "0.5", "--rate", "50kbit"]
        + ["--block-packets", "8"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    netem = client = None
    try:
        line = server.stdout.readline()
        assert line, server.stderr.read()
        address = json.loads(line)["listening"]
        netem = subprocess.Popen(
            [sys.executable, "-m", "sgi.netem.cli", "--listen", "127.0.0.1:0"]
            + ["--upstream", address, "--loss", "0.05", "--burst", "2", "--seed", "6"],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        line = netem.stdout.readline()
        assert line, netem.stderr.read()
        proxy = json.loads(line)["listen"]
        out = tmp_path / "out"
        client = subprocess.Popen(
            [sys.executable, "-m", "sgi.client.cli", "--server", proxy, "--model", "spot"]
            + ["--out", str(out), "--deadline", "60s", "--preview-port", "0"]
            + ["--preview-linger", "60s", "--view", "60,25"]
            # The demo's datagrams (tools/studies/demo.py DEMO_DATAGRAM): the grid-only
            # stream in 1200-byte datagrams is too few packets for 5 % loss to show.
            + ["--datagram", "400"],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        lines = []
        while not any(text.startswith("preview on ") for text in lines):
            lines.append(client.stderr.readline())
            assert lines[-1], "".join(lines)
        url = lines[-1].split()[-1]
        driver.get(url)
        # Every state line and 3D caption the page shows, as it shows it.
        driver.execute_script(
            "window.seen = {};"
            "for (const id of ['view3d-state', 'state']) {"
            "  const element = document.getElementById(id);"
            "  window.seen[id] = [element.textContent];"
            "  new MutationObserver(() => window.seen[id].push(element.textContent))"
            "  .observe(element, {childList: true, characterData: true, subtree: true});"
            "}"
        )
        # The client's linger ends when the page has fetched the final still.
        stdout, stderr = client.communicate(timeout=120)
        assert client.returncode == 0, "".join(lines) + stderr
        summary = json.loads(stdout)
        final = summary["refinements"]
        state = driver.find_element("id", "state")
        WebDriverWait(driver, 30).until(lambda d: "stream complete" in state.text)
        legend = driver.find_element("id", "timeline-legend")
        WebDriverWait(driver, 30).until(lambda d: legend.text.startswith("packets in"))
        drawn = driver.execute_script("return window.sgiTimelineDrawn")
        colors = driver.execute_script("return window.sgiTimeline.COLORS")
        timeline = canvas_pixels(driver.find_element("id", "timeline"))
        canvas = driver.find_element("id", "view3d")
        drawn_3d = drawn_fraction(canvas_pixels(canvas))
        where = driver.execute_script("return window.sgiViewer.view()")
        seen = driver.execute_script("return window.seen")
    finally:
        for process in (client, netem, server):
            if process is not None and process.poll() is None:
                process.send_signal(signal.SIGINT)
                process.communicate(timeout=30)
    progress = [json.loads(x) for x in (out / "progress.jsonl").read_text().splitlines()]
    print(f"{final} refinements; seen {seen}; timeline {drawn}; 3D drawn {drawn_3d:.3f}")
    assert final >= 2 and summary["complete"] and len(progress) == final
    # Each refinement was on the page, in order, with its layers.
    states = [text for text in seen["state"] if "refinement" in text]
    for record in progress:
        layers = record["layers_complete"]
        shown = f"refinement {record['index']}, {layers} layer{'s' if layers > 1 else ''}"
        assert any(shown in text for text in states), (shown, states)
    # The timeline drew the client's own final counts and a mark per refinement.
    counts = (summary["packets_received"], summary["packets_lost"], summary["packets_recovered"])
    assert (drawn["received"], drawn["lost"], drawn["recovered"]) == counts
    assert summary["packets_lost"] > 0  # the proxy's loss is on the page
    assert drawn["refinements"] == final and drawn["complete"] is True
    assert drawn["marks"] == sorted(drawn["marks"])
    assert color_share(timeline, colors["received"], 30) > 0.0005
    assert color_share(timeline, colors["lost"], 30) > 0.0001  # a short line, few packets
    # The server has gone; the page keeps the final refinement in 3D, drawn from --view.
    assert f"3D view: refinement {final} " in seen["view3d-state"][-1]
    assert f"refinement {final}" in state.text and "(final)" in state.text
    assert 0.1 < drawn_3d < 0.9
    assert np.allclose(where["direction"], view_direction(*view), atol=1e-6)


# ---------------------------------------------------------------- the packet timeline


def test_the_timeline_keeps_changes_only_and_thins_old_samples_keeping_the_curve():
    from sgi.client.preview import PacketTimeline

    timeline = PacketTimeline(max_samples=8)
    counts = {"packets_received": 0, "packets_lost": 0, "packets_recovered": 0}
    assert timeline.sample(0.0, counts) is True
    assert timeline.sample(0.1, counts) is False  # nothing changed: nothing kept
    truth = []
    for k in range(1, 40):
        counts = {"packets_received": 3 * k, "packets_lost": k // 4, "packets_recovered": k // 8}
        assert timeline.sample(0.1 * k, counts) is True
        truth.append((0.1 * k, (3 * k, k // 4, k // 8)))
    assert timeline.sample(1.0, counts) is False  # a time in the past is taken as now
    assert timeline.latest == pytest.approx(3.9)
    assert 2 <= len(timeline.times) <= 8
    # The first sample and the latest stay; what is kept is what was given, in order.
    assert timeline.times[0] == 0.0 and timeline.counts[-1] == (117, 9, 4)
    assert timeline.times == sorted(timeline.times)
    given = dict(truth)
    for t, c in zip(timeline.times[1:], timeline.counts[1:], strict=True):
        assert given[t] == c
    timeline.refinement(1.25, 1, {"layers": 1, "final": False, "seconds": 1.25})
    timeline.refinement(4.5, 2, {"layers": "3"})  # a layer count that is not a number: none
    timeline.finish(5.0, {"packets_received": 120, "packets_lost": 9, "packets_recovered": 4})
    data = json.loads(json.dumps(timeline.to_json()))
    assert data["end"] == 5.0 and data["seconds"] == 5.0
    assert data["samples"]["received"][-1] == 120 and data["samples"]["seconds"][-1] == 5.0
    assert len(data["samples"]["seconds"]) == len(data["samples"]["lost"]) <= 8
    assert data["refinements"] == [
        {"frame": 1, "seconds": 1.25, "layers": 1, "final": False},
        {"frame": 2, "seconds": 4.5, "layers": None, "final": False},
    ]
    with pytest.raises(ValueError):
        PacketTimeline(max_samples=1)


def test_the_preview_samples_the_watched_counters_until_complete():
    counts = {"packets_received": 0, "packets_lost": 0, "packets_recovered": 0}

    async def scenario():
        server = await started(view=(120.0, -10.0))
        try:
            empty = json.loads((await request(server, get("/timeline")))[2])
            server.watch(lambda: dict(counts), interval=0.01)
            for k in range(1, 6):
                counts["packets_received"] = 10 * k
                counts["packets_lost"] = k // 2
                await asyncio.sleep(0.05)
            server.publish(picture(RED), info={"refinement": 1, "layers": 2, "seconds": 0.2})
            server.publish(picture(BLUE))  # no time given: the time it was published
            counts.update(packets_received=77, packets_lost=5, packets_recovered=2)
            server.complete()
            counts["packets_received"] = 1000  # after the end: never sampled
            await asyncio.sleep(0.05)
            timeline = json.loads((await request(server, get("/timeline")))[2])
            status = json.loads((await request(server, get("/status")))[2])
            page = (await request(server, get("/")))[2]
            return empty, timeline, status, page
        finally:
            await server.close()

    empty, timeline, status, page = asyncio.run(scenario())
    assert empty["samples"]["seconds"] == [] and empty["refinements"] == []
    assert empty["complete"] is False and empty["end"] is None
    samples = timeline["samples"]
    assert timeline["complete"] is True and timeline["end"] == samples["seconds"][-1]
    assert (samples["received"][-1], samples["lost"][-1], samples["recovered"][-1]) == (77, 5, 2)
    # Every count stepped through on the way was sampled, in order.
    assert samples["received"] == sorted(samples["received"])
    assert {10, 20, 30, 40, 50} <= set(samples["received"])
    first, second = timeline["refinements"]
    assert first == {"frame": 1, "seconds": 0.2, "layers": 2, "final": False}
    assert second["frame"] == 2 and 0.2 < second["seconds"] <= timeline["end"]
    # The page frames the 3D view from the view it was given, as the renders do.
    from sgi.render import view_direction

    assert status["view"] == [120.0, -10.0]
    camera = json.loads(html.unescape(page.split(b'data-camera="')[1].split(b'"')[0].decode()))
    assert np.allclose(camera["direction"], view_direction(120.0, -10.0), atol=1e-6)
    assert camera["fill"] == 0.9 and camera["yfov_degrees"] == pytest.approx(30.0)
    assert b'<canvas id="timeline"' in page and b'src="/static/timeline.js"' in page


def color_share(pixels: np.ndarray, color: str, tolerance: int = 40) -> float:
    """Share of ``(h, w, 3)`` pixels within ``tolerance`` of a ``#rrggbb`` colour."""
    rgb = np.array([int(color[k : k + 2], 16) for k in (1, 3, 5)])
    return float((np.abs(pixels - rgb).max(axis=2) <= tolerance).mean())


def render_silhouette(vertices, faces, view, size=(480, 360)) -> np.ndarray:
    """``(h, w) bool``: where sgi.render draws the mesh (black on its white background)."""
    from sgi.render import render_mesh, view_direction

    black = np.zeros((len(vertices), 3), np.uint8)
    pixels = render_mesh(
        vertices, faces, size, vertex_colors=black, view_direction=view_direction(*view)
    )
    return pixels.astype(int).sum(axis=2) < 600


@pytest.mark.timeout(120)
def test_headless_chromium_draws_the_timeline_and_frames_the_3d_view_as_the_renders(
    webgl_browser, tmp_path
):
    """The timeline shows the counts watched and a mark per refinement; the 3D view starts
    where the renders look from (a view that is not the default), framed as they are."""
    import trimesh
    from selenium.webdriver.support.ui import WebDriverWait

    from sgi.render import view_direction

    driver = webgl_browser
    view = (-70.0, 35.0)
    spot_glb(tmp_path / "refine-01.glb")
    mesh = trimesh.load(tmp_path / "refine-01.glb", force="mesh", process=False)
    jpeg, size = encode_jpeg(picture(RED))
    counts = {"packets_received": 0, "packets_lost": 0, "packets_recovered": 0}
    with BackgroundPreview(view=view) as preview:

        async def watch():
            preview.server.watch(lambda: dict(counts), interval=0.02)

        async def publish(number):
            info = {"refinement": number, "layers": number}  # marked when published
            return preview.server.publish_jpeg(jpeg, size, info, tmp_path / "refine-01.glb")

        async def complete():
            preview.server.complete()

        driver.get(preview.server.url)
        preview.call(watch())
        for k in range(1, 31):
            counts["packets_received"] = 2 * k
            counts["packets_lost"] = k // 6
            counts["packets_recovered"] = k // 15
            if k in (10, 20):
                preview.call(publish(k // 10))
            threading.Event().wait(0.02)
        preview.call(publish(3))
        preview.call(complete())
        legend = driver.find_element("id", "timeline-legend")
        WebDriverWait(driver, 30).until(lambda d: legend.text.startswith("packets in"))
        drawn = driver.execute_script("return window.sgiTimelineDrawn")
        colors = driver.execute_script("return window.sgiTimeline.COLORS")
        timeline = canvas_pixels(driver.find_element("id", "timeline"))
        caption = driver.find_element("id", "view3d-state")
        WebDriverWait(driver, 30).until(lambda d: "3D view: refinement 3" in caption.text)
        where = driver.execute_script("return window.sgiViewer.view()")
        view3d = canvas_pixels(driver.find_element("id", "view3d"))
    print(f"drawn {drawn}; legend {legend.text!r}")
    assert (drawn["received"], drawn["lost"], drawn["recovered"]) == (60, 5, 2)
    assert drawn["refinements"] == 3 and drawn["complete"] is True
    assert "60 received" in legend.text and "5 lost" in legend.text and "2 of them" in legend.text
    marks = drawn["marks"]
    assert marks == sorted(marks) and marks[0] < marks[1] < marks[2]
    # Each series is on the canvas in its colour.
    for name in ("received", "lost", "recovered", "refinement"):
        assert color_share(timeline, colors[name], 30) > 0.0005, name
    # The 3D view looks from the renders' direction, and frames Spot as sgi.render does.
    assert np.allclose(where["direction"], view_direction(*view), atol=1e-6)
    drawn_3d = np.abs(view3d - BACKGROUND_3D).max(axis=2) > 24
    rendered = render_silhouette(np.asarray(mesh.vertices), np.asarray(mesh.faces), view)
    overlap = (drawn_3d & rendered).sum() / (drawn_3d | rendered).sum()
    print(
        f"3D view {drawn_3d.mean():.3f} of the canvas, render {rendered.mean():.3f}, "
        f"IoU {overlap:.3f}"
    )
    assert overlap > 0.9, overlap
