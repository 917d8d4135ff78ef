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
    "3d": (0.0, 0.06, 0.59, 0.59),
    "translation_error": (0.005, 0.63, 0.198, 0.965),  # the error plots side by side under the 3D view
    "rotation_error": (0.205, 0.63, 0.397, 0.965),
    "landmark_error": (0.405, 0.63, 0.597, 0.965),
    "image": (0.61, 0.06, 1.0, 0.30),
    "active": (0.61, 0.335, 1.0, 0.525),  # the active branch per object
    "failures": (0.61, 0.565, 1.0, 0.825),  # the failures per frame
}
PLOTS = ("translation_error", "rotation_error", "landmark_error", "active", "failures")
# What a correct recording draws at frame 0 (measured: ~800, ~340, ~260, ~1,600, ~2,700 pixels);
# the series' minimums are more than their legends' dots alone (~40 pixels each).
MIN_PIXELS = {"3d_active": 200, "image_active": 100, "image_inactive": 100, "translation_error_series": 500, "failures_series": 600}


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


def legend_names(img: np.ndarray, region, colors: dict[str, tuple[int, int, int]], tol: int = 40) -> set[str]:
    """The series of `colors` (name -> rgb) whose dot a plot's legend shows: a filled disc (5-12 px,
    what an opening with a 5 px disc leaves of it, which erases the 1.5-2 px lines) of its colour
    in the column of dots, one above the other, that names the most of them (data points of the
    same size elsewhere in the plot are in no such column)."""
    import cv2

    h, w = img.shape[:2]
    x0, y0, x1, y1 = REGIONS[region] if isinstance(region, str) else region
    crop = img[int(y0 * h) : int(y1 * h), int(x0 * w) : int(x1 * w), :3].astype(int)
    disc = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (5, 5))
    dots = []  # (name, x, y) of each disc
    for name, rgb in colors.items():
        mask = (np.abs(crop - np.asarray(rgb)).sum(axis=2) < tol).astype(np.uint8)
        n, _, stats, centres = cv2.connectedComponentsWithStats(cv2.morphologyEx(mask, cv2.MORPH_OPEN, disc))
        dots += [(name, *centres[i]) for i in range(1, n) if 5 <= stats[i][2] <= 12 and 5 <= stats[i][3] <= 12 and stats[i][4] >= 20]
    best: set[str] = set()
    for _, cx, _ in dots:
        run: list[tuple[float, str]] = []  # dots one legend row apart (~20-25 px) down this column
        for y, name in sorted((y, name) for name, x, y in dots if abs(x - cx) <= 2):
            run = [*run, (y, name)] if run and y - run[-1][0] <= 40 else [(y, name)]
            best = max(best, {n for _, n in run}, key=len)
    return best


def legend_colors(folder: Path) -> dict[str, dict[str, tuple[int, int, int]]]:
    """What each plot of a run's default layout draws, from its tables: plot (PLOTS) -> series name ->
    its colour: the back ends with a value of each error, the objects observed (their active
    branch), the failure kinds marked (workbench.analysis.failures.failure_marks)."""
    import polars as pl

    from workbench.analysis.failures import failure_marks, find_failures
    from workbench.backend import color_of
    from workbench.core.objects import object_color
    from workbench.recording import FAILURE_COLORS

    frames = pl.read_parquet(folder / "frames.parquet")
    out = {
        plot: {b: color_of(b) for b in sorted(frames.filter(pl.col(col).is_not_null())["backend"].unique())}
        for plot, col in (("translation_error", "camera_translation_m"), ("rotation_error", "camera_rotation_deg"), ("landmark_error", "landmark_m"))
    }
    objects = sorted(set(pl.read_parquet(folder / "hypotheses.parquet")["object"]))
    out["active"] = {o: object_color(o) for o in objects}
    out["failures"] = {k: FAILURE_COLORS[k] for k in failure_marks(find_failures(folder)).kinds}
    return out


def legends_missing(png: Path, colors: dict[str, dict[str, tuple[int, int, int]]]) -> dict[str, list[str]]:
    """Per plot, the series of `colors` (legend_colors) its legend does not show in the screenshot."""
    import cv2

    img = cv2.imread(str(png), cv2.IMREAD_COLOR)[:, :, ::-1]
    missing = {plot: sorted(set(names) - legend_names(img, plot, names)) for plot, names in colors.items()}
    return {plot: names for plot, names in missing.items() if names}


def watch_default(folder: Path, out: Path, log: Path | None = None, limit_s: float = 180.0) -> tuple[Shot, dict[str, dict]]:
    """A run's recording in the default layout, screenshotted until every view has drawn and every
    plot's legend names all its series (the legends draw a moment after the lines); the shot and
    legend_colors(folder). The shot's counts carry legend_missing: the entries still missing."""
    colors = legend_colors(folder)

    def measure(png: Path) -> dict[str, int]:
        return drawn(png) | {"legend_missing": sum(map(len, legends_missing(png, colors).values()))}

    least = at_least(MIN_PIXELS)
    shot = watch(folder / "recording.rrd", out, lambda c: least(c) and c["legend_missing"] == 0, limit_s=limit_s, log=log, measure=measure)
    return shot, colors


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

    shot, _ = watch_default(folder, out, log=Path(tempfile.gettempdir()) / f"{out.stem}.console.txt")  # not beside the README's image
    print(f"wrote {out}: {shot}")
    sys.exit(0 if shot.met else 1)
