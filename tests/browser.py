"""Open a run's recording in Rerun's web viewer in headless Chromium and measure what it drew.

    .venv/bin/python tests/browser.py RUN_FOLDER OUT.png     # screenshot (the README's is made so)

The recording is served over HTTP (with CORS) to the web viewer that `rerun --serve-web` serves;
Chromium draws WebGL2 through SwiftShader, as fast as the CPU allows, so `watch()` screenshots until
what is checked is drawn. `drawn()` counts pixels of the colours the recording uses, per view of the
default layout (`workbench.recording.blueprint`); `drawn_compare()` per run of the comparison layout
(`workbench.recording.comparison`).
Needs Debian's `chromium` and the `playwright` package (the `test` extra); never downloads a browser.
"""

from __future__ import annotations

import contextlib
import functools
import http.server
import os
import shutil
import signal
import socket
import socketserver
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
FLAGS = [
    "--no-sandbox",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--enable-unsafe-swiftshader",
    "--use-angle=swiftshader",
]
VIEWPORT = (1600, 1000)
# Where the default layout puts its views, as fractions of the page (x0, y0, x1, y1).
REGIONS = {
    "3d": (0.0, 0.06, 0.59, 0.80),
    "failures": (0.0, 0.84, 0.59, 0.97),  # the failures per frame, under the 3D view
    "image": (0.61, 0.06, 1.0, 0.30),
    "translation_error": (0.61, 0.32, 1.0, 0.43),
}
# What a correct recording draws at frame 0 (measured: ~800, ~340, ~260, ~1,600, ~2,700 pixels).
MIN_PIXELS = {"3d_active": 200, "image_active": 100, "image_inactive": 100, "translation_error_series": 500, "failures_series": 300}


def compare_regions(n: int) -> dict[str, tuple[float, float, float, float]]:
    """Where the comparison layout (workbench.recording.comparison.comparison_blueprint) puts its views
    for n runs side by side: each run's image (image_<i>) and 3D view (3d_<i>), and the first plot."""
    regions = {"translation_error": (0.01, 0.80, 0.33, 0.95)}
    for i in range(n):
        x0, x1 = i / n, (i + 1) / n
        regions[f"image_{i}"] = (x0 + 0.01, 0.07, x1 - 0.01, 0.34)
        regions[f"3d_{i}"] = (x0 + 0.01, 0.38, x1 - 0.01, 0.75)
    return regions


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


@dataclass
class Shot:
    """What the viewer showed when the wait ended: the last screenshot's pixel counts, where that
    screenshot and the console were saved, and how long it took."""

    counts: dict[str, int]
    png: Path
    console: list[str] = field(repr=False)
    console_log: Path
    waited_s: float
    met: bool  # `until` held (False: the limit ran out, or the viewer crashed)
    history: list[tuple[float, dict[str, int]]] = field(default_factory=list, repr=False)  # (seconds, counts) of every poll

    @property
    def crashed(self) -> bool:
        return any("Rerun has crashed" in ln for ln in self.console)

    def __str__(self) -> str:
        state = "condition held" if self.met else ("viewer crashed" if self.crashed else "limit reached")
        return f"{state} after {self.waited_s:.0f} s, {len(self.history)} screenshots; last {self.counts}; screenshot {self.png}; console {self.console_log}"


def at_least(minimum: dict[str, int]) -> Callable[[dict[str, int]], bool]:
    return lambda counts: all(counts[k] >= v for k, v in minimum.items())


def watch(
    recording: Path,
    out: Path,
    until: Callable[[dict[str, int]], bool],
    limit_s: float = 180.0,
    every_s: float = 2.0,
    log: Path | None = None,
    measure: Callable[[Path], dict[str, int]] | None = None,
) -> Shot:
    """Load `recording` in the web viewer and screenshot it every `every_s` until `until(measure(png))`
    holds or `limit_s` runs out (SwiftShader's speed follows the CPU's: wait for the pixels, not a
    fixed time). measure: the pixel counts of a screenshot (default `drawn`, the default layout's).
    The last screenshot stays at `out`, the console at `log` (default: beside it, `.console.txt`)."""
    from playwright.sync_api import sync_playwright

    recording, out = Path(recording).resolve(), Path(out)
    log = Path(log) if log else out.with_suffix(".console.txt")
    httpd = socketserver.TCPServer(("127.0.0.1", free_port()), functools.partial(_Cors, directory=str(recording.parent)))
    threading.Thread(target=httpd.serve_forever, daemon=True).start()
    web, grpc = free_port(), free_port()
    rerun = Path(sys.executable).parent / "rerun"
    srv = subprocess.Popen(
        [str(rerun), "--serve-web", "--bind", "127.0.0.1", "--web-viewer-port", str(web), "--port", str(grpc)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    console: list[str] = []
    history: list[tuple[float, dict[str, int]]] = []
    counts: dict[str, int] = {}
    met, seen = False, 0
    try:
        url = f"http://127.0.0.1:{web}/?url=http%3A%2F%2F127.0.0.1%3A{httpd.server_address[1]}%2F{recording.name}"
        t0 = time.monotonic()
        while True:  # the viewer's web server takes a moment
            try:
                socket.create_connection(("127.0.0.1", web), timeout=1).close()
                break
            except OSError:
                if srv.poll() is not None or time.monotonic() - t0 > limit_s:
                    raise RuntimeError(f"rerun --serve-web did not listen on port {web} (exit code {srv.poll()})") from None
                time.sleep(0.3)
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=CHROMIUM, args=FLAGS)
            page = browser.new_page(viewport={"width": VIEWPORT[0], "height": VIEWPORT[1]})
            page.set_default_timeout(limit_s * 1000)  # playwright's 30 s: a slow CPU loads the wasm (or paints a screenshot) slower
            page.on("console", lambda m: console.append(m.text))
            t0 = time.monotonic()
            page.goto(url)
            while True:
                page.screenshot(path=str(out))
                counts = (measure or drawn)(out)
                history.append((time.monotonic() - t0, counts))
                met = until(counts)
                if met or history[-1][0] >= limit_s or any("Rerun has crashed" in ln for ln in console[seen:]):
                    break
                seen = len(console)
                page.wait_for_timeout(every_s * 1000)  # the page keeps drawing meanwhile
            browser.close()
    finally:  # the venv's `rerun` is a Python wrapper: end its group, or the server it starts outlives it
        with contextlib.suppress(ProcessLookupError):
            os.killpg(srv.pid, signal.SIGTERM)
        srv.wait(10)
        httpd.shutdown()
        httpd.server_close()
        log.write_text("\n".join(console) + "\n")
    return Shot(counts, out, console, log, history[-1][0] if history else 0.0, met, history)


def count_color(img: np.ndarray, region, rgb, tol: int = 40) -> int:
    """Pixels within `tol` (L1) of rgb in a region: a name in REGIONS or (x0, y0, x1, y1) fractions."""
    h, w = img.shape[:2]
    x0, y0, x1, y1 = REGIONS[region] if isinstance(region, str) else region
    crop = img[int(y0 * h) : int(y1 * h), int(x0 * w) : int(x1 * w), :3].astype(int)
    return int((np.abs(crop - np.asarray(rgb)).sum(axis=2) < tol).sum())


def drawn(png: Path) -> dict[str, int]:
    """Pixels of the colours the default layout should show: the active branch (green) in the 3D
    and image views, the inactive branches (grey) in the image view, the back ends' error series,
    the failure kinds' series under the 3D view."""
    import cv2

    from workbench.backend import color_of
    from workbench.recording import ACTIVE, FAILURE_COLORS, INACTIVE

    img = cv2.imread(str(png), cv2.IMREAD_COLOR)[:, :, ::-1]
    return {
        "failures_series": sum(count_color(img, "failures", c, tol=30) for c in FAILURE_COLORS.values()),
        "3d_active": count_color(img, "3d", ACTIVE),
        "image_active": count_color(img, "image", ACTIVE),
        "image_inactive": count_color(img, "image", INACTIVE, tol=12),
        "translation_error_series": sum(
            count_color(img, "translation_error", color_of(b)) for b in ("max-mixture", "averaging", "random", "odometry")
        ),
    }


def drawn_compare(png: Path, run_colors: list) -> dict[str, int]:
    """Pixels the comparison layout should show, per run i (in layout order): the active branch
    (green) in its 3D and image views, the inactive ones (grey) in its image view, its error series
    (its colour) in the first plot."""
    import cv2

    from workbench.recording import ACTIVE, INACTIVE

    img = cv2.imread(str(png), cv2.IMREAD_COLOR)[:, :, ::-1]
    regions = compare_regions(len(run_colors))
    counts = {}
    for i, color in enumerate(run_colors):
        counts[f"3d_active_{i}"] = count_color(img, regions[f"3d_{i}"], ACTIVE)
        counts[f"image_active_{i}"] = count_color(img, regions[f"image_{i}"], ACTIVE)
        counts[f"image_inactive_{i}"] = count_color(img, regions[f"image_{i}"], INACTIVE, tol=12)
        counts[f"series_{i}"] = count_color(img, regions["translation_error"], color)
    return counts


if __name__ == "__main__":
    folder, out = Path(sys.argv[1]), Path(sys.argv[2])
    why = available()
    if why:
        sys.exit(f"cannot take a screenshot: {why}")
    import tempfile

    shot = watch(
        folder / "recording.rrd", out, at_least(MIN_PIXELS), log=Path(tempfile.gettempdir()) / f"{out.stem}.console.txt"
    )  # not beside the README's image
    print(f"wrote {out}: {shot}")
    sys.exit(0 if shot.met else 1)
