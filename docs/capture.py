"""Make the pictures in docs/ from one real ``sgi demo`` run, watched by headless Chromium.

Run from a checkout, with chromium, chromedriver and selenium installed (as
``./scripts/test.sh`` installs them)::

    python docs/capture.py [--out out/docs-demo] [demo arguments...]

It starts ``sgi demo`` with a fixed preview port and a long linger, opens the
preview page in headless Chromium (WebGL in software, SwiftShader) while the
stream runs, waits until the page says the stream is complete, and writes

- ``docs/preview.png``: the page (MJPEG image, 3D view, packet timeline);
- ``docs/demo-terminal.txt``: what the demo printed, stdout and stderr;
- ``docs/contact.png``: the demo's contact sheet, in 256 colours (the run's own is in --out).

The page's fetch of the final still ends the client's linger, so the demo
ends by itself once the picture is taken.
"""

from __future__ import annotations

import argparse
import shutil
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

DOCS = Path(__file__).resolve().parent
WINDOW = (1280, 1000)


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def chromium():
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    options = webdriver.ChromeOptions()
    options.binary_location = shutil.which("chromium") or shutil.which("chromium-browser")
    options.page_load_strategy = "eager"  # the MJPEG stream never ends loading
    for argument in (
        "--headless=new",
        "--no-sandbox",
        "--disable-dev-shm-usage",
        f"--window-size={WINDOW[0]},{WINDOW[1]}",
        "--use-angle=swiftshader",
        "--enable-unsafe-swiftshader",
    ):
        options.add_argument(argument)
    return webdriver.Chrome(service=Service(shutil.which("chromedriver")), options=options)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="out/docs-demo", help="the demo's --out")
    args, demo_args = parser.parse_known_args(argv)
    port = free_port()
    command = [sys.executable, "-m", "sgi.tools.cli", "demo", "--out", args.out]
    command += ["--preview-port", str(port), "--preview-linger", "120s", *demo_args]
    demo = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    lines: list[str] = []

    def keep(stream, tag):
        for line in stream:
            lines.append(line)
            print(f"{tag}{line}", end="", file=sys.stderr)

    readers = [
        threading.Thread(target=keep, args=(demo.stdout, ""), daemon=True),
        threading.Thread(target=keep, args=(demo.stderr, ""), daemon=True),
    ]
    for reader in readers:
        reader.start()
    from selenium.webdriver.support.ui import WebDriverWait

    driver = chromium()
    try:
        url = f"http://127.0.0.1:{port}/"
        while not any("preview: " in line for line in lines):  # the server is encoding
            if demo.poll() is not None:
                raise SystemExit(f"the demo ended first (exit {demo.returncode})")
            time.sleep(0.2)
        deadline = time.monotonic() + 60
        while True:  # the client's preview starts after the demo prints its URL
            try:
                driver.get(url)
                break
            except Exception:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.2)
        state = driver.find_element("id", "state")
        WebDriverWait(driver, 300).until(lambda d: "stream complete" in state.text)
        legend = driver.find_element("id", "timeline-legend")
        WebDriverWait(driver, 30).until(lambda d: legend.text.startswith("packets in"))
        caption = driver.find_element("id", "view3d-state")
        WebDriverWait(driver, 30).until(lambda d: "3D view: refinement" in caption.text)
        time.sleep(1.0)  # the final still replaces the stream
        driver.save_screenshot(str(DOCS / "preview.png"))
    finally:
        driver.quit()
    code = demo.wait(timeout=300)
    for reader in readers:
        reader.join(10)
    shown = " ".join(command[3:])  # as typed: sgi demo ...
    (DOCS / "demo-terminal.txt").write_text(f"$ sgi {shown}\n{''.join(lines)}")
    from PIL import Image

    sheet = Image.open(Path(args.out) / "contact.png").convert("RGB")
    # A palette of 256 colours: the renders are grey shades on white, so it looks the same.
    sheet.quantize(256, dither=Image.Dither.NONE).save(DOCS / "contact.png", optimize=True)
    for name in ("preview.png", "demo-terminal.txt", "contact.png"):
        print(f"{DOCS / name}: {(DOCS / name).stat().st_size} bytes")
    return code


if __name__ == "__main__":
    sys.exit(main())
