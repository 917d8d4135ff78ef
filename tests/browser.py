"""Open a run's recording in Rerun's web viewer in headless Chromium and measure what it drew.

    .venv/bin/python tests/browser.py RUN_FOLDER OUT.png     # screenshot (the README's is made so)

The recording is served over HTTP (with CORS) to the web viewer that `rerun --serve-web` serves;
Chromium draws WebGL2 through SwiftShader (~30 s on 2 cores). `drawn()` counts pixels of the
colours the recording uses, per view of the default layout (`workbench.rrd.blueprint`).
Needs Debian's `chromium` and the `playwright` package (the `test` extra); never downloads a browser.
"""

from __future__ import annotations

import functools
import http.server
import shutil
import socket
import socketserver
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
FLAGS = ["--no-sandbox", "--disable-quic", "--no-first-run", "--disable-background-networking", "--disable-component-update",
         "--disable-sync", "--enable-unsafe-swiftshader", "--use-angle=swiftshader"]  # fmt: skip
VIEWPORT = (1600, 1000)
# Where the default layout puts its views, as fractions of the page (x0, y0, x1, y1).
REGIONS = {
    "3d": (0.0, 0.06, 0.59, 0.95),
    "image": (0.61, 0.06, 1.0, 0.30),
    "translation_error": (0.61, 0.32, 1.0, 0.43),
}


def available() -> str | None:
    """Why a browser check cannot run here, or None."""
    try:
        import playwright  # noqa: F401
    except ImportError:
        return "the playwright package is not installed (pip install -e '.[test]')"
    if not Path(CHROMIUM).exists():
        return "Debian's chromium is not installed (apt-get install chromium; scripts/install.sh does)"
    return None


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class _Cors(http.server.SimpleHTTPRequestHandler):
    def end_headers(self):
        self.send_header("Access-Control-Allow-Origin", "*")
        super().end_headers()

    def log_message(self, *args):
        pass


def screenshot(recording: Path, out: Path, wait_s: float = 35.0) -> list[str]:
    """Load `recording` in the web viewer, wait, save a PNG; returns the console lines."""
    from playwright.sync_api import sync_playwright

    recording = Path(recording).resolve()
    httpd = socketserver.TCPServer(("127.0.0.1", free_port()), functools.partial(_Cors, directory=str(recording.parent)))
    threading.Thread(target=httpd.serve_forever, daemon=True).start()
    web, grpc = free_port(), free_port()
    rerun = Path(sys.executable).parent / "rerun"
    srv = subprocess.Popen([str(rerun), "--serve-web", "--bind", "127.0.0.1", "--web-viewer-port", str(web), "--port", str(grpc)],
                           stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)  # fmt: skip
    console: list[str] = []
    try:
        url = f"http://127.0.0.1:{web}/?url=http%3A%2F%2F127.0.0.1%3A{httpd.server_address[1]}%2F{recording.name}"
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline:  # the viewer's web server takes a moment
            try:
                socket.create_connection(("127.0.0.1", web), timeout=1).close()
                break
            except OSError:
                time.sleep(0.3)
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=CHROMIUM, args=FLAGS)
            page = browser.new_page(viewport={"width": VIEWPORT[0], "height": VIEWPORT[1]})
            page.on("console", lambda m: console.append(m.text))
            page.goto(url)
            time.sleep(wait_s)
            page.screenshot(path=str(out))
            browser.close()
    finally:
        srv.terminate()
        srv.wait(10)
        httpd.shutdown()
    return console


def count_color(img: np.ndarray, region: str, rgb, tol: int = 40) -> int:
    h, w = img.shape[:2]
    x0, y0, x1, y1 = REGIONS[region]
    crop = img[int(y0 * h) : int(y1 * h), int(x0 * w) : int(x1 * w), :3].astype(int)
    return int((np.abs(crop - np.asarray(rgb)).sum(axis=2) < tol).sum())


def drawn(png: Path) -> dict[str, int]:
    """Pixels of the colours the default layout should show: the active branch (green) in the 3D
    and image views, the inactive branches (grey) in the image view, the back ends' error series."""
    import cv2

    from workbench.backend import color_of
    from workbench.rrd import ACTIVE, INACTIVE

    img = cv2.imread(str(png), cv2.IMREAD_COLOR)[:, :, ::-1]
    return {
        "3d_active": count_color(img, "3d", ACTIVE),
        "image_active": count_color(img, "image", ACTIVE),
        "image_inactive": count_color(img, "image", INACTIVE, tol=12),
        "translation_error_series": sum(count_color(img, "translation_error", color_of(b)) for b in ("max-mixture", "averaging", "random", "odometry")),
    }


if __name__ == "__main__":
    folder, out = Path(sys.argv[1]), Path(sys.argv[2])
    why = available()
    if why:
        sys.exit(f"cannot take a screenshot: {why}")
    lines = screenshot(folder / "recording.rrd", out)
    print(f"wrote {out}; drawn: {drawn(out)}; viewer crashed: {any('Rerun has crashed' in ln for ln in lines)}")
