"""A headless Rerun native viewer for tests (rerun.experimental.ViewerClient): Mesa's Vulkan software
driver (lavapipe) renders it on a machine without a GPU or display; the GL path panics here."""

from __future__ import annotations

import contextlib
import glob
import os
import sys
from pathlib import Path

from browser import free_port  # tests/ is on the path: pytest puts it there, and it is this script's folder


def available() -> str | None:
    """None when a headless viewer can run here, else why not."""
    if not glob.glob("/usr/share/vulkan/icd.d/lvp_icd*.json"):
        return "Mesa's Vulkan driver is not installed (apt-get install mesa-vulkan-drivers libvulkan1; scripts/install.sh does)"
    if not (Path(sys.executable).parent / "rerun").exists():
        return "the venv has no rerun executable"
    return None


@contextlib.contextmanager
def headless_viewer():
    """Yields (client, url) of a fresh headless viewer; quits it afterwards."""
    from rerun.experimental import ViewerClient

    old = os.environ.get("WGPU_BACKEND")
    os.environ["WGPU_BACKEND"] = "vulkan"
    port = free_port()
    try:
        client = ViewerClient.spawn(headless=True, port=port, executable_path=str(Path(sys.executable).parent / "rerun"), hide_welcome_screen=True)
    finally:
        if old is None:
            os.environ.pop("WGPU_BACKEND", None)
        else:
            os.environ["WGPU_BACKEND"] = old
    try:
        yield client, f"rerun+http://127.0.0.1:{port}/proxy"
    finally:
        with contextlib.suppress(Exception):
            client.quit()


def screenshot(rrd: Path, frame: int, out: Path, width: int = 1600) -> None:
    """The recording's default layout at `frame`, saved as a PNG `width` pixels wide."""
    import time

    import cv2

    with headless_viewer() as (client, _):
        client.open(str(Path(rrd).resolve()))
        client.set_time("frame", sequence=int(frame), play_state="paused")
        time.sleep(3)  # a few frames of painting: the 3D view settles
        png = client.take_screenshot()
    import numpy as np

    img = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
    if img.shape[1] > width:
        img = cv2.resize(img, (width, round(img.shape[0] * width / img.shape[1])), interpolation=cv2.INTER_AREA)
    cv2.imwrite(str(out), img, [cv2.IMWRITE_PNG_COMPRESSION, 9])


if __name__ == "__main__":
    import argparse

    ap = argparse.ArgumentParser(description="screenshots of a run's recording in a headless Rerun viewer, at the given frames")
    ap.add_argument("run", type=Path)
    ap.add_argument("out", type=Path, help="folder for frame-<N>.png")
    ap.add_argument("--frames", type=int, nargs="+", default=[0])
    a = ap.parse_args()
    if available() is not None:
        sys.exit(f"error: {available()}")
    a.out.mkdir(parents=True, exist_ok=True)
    for f in a.frames:
        screenshot(a.run / "recording.rrd", f, a.out / f"frame-{f}.png")
        print(a.out / f"frame-{f}.png")
