"""A headless Rerun native viewer for tests (rerun.experimental.ViewerClient): Mesa's Vulkan software
driver (lavapipe) renders it on a machine without a GPU or display; the GL path panics here."""

from __future__ import annotations

import contextlib
import glob
import os
import sys
import time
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


def shown_time(state):
    """(timeline, time) of the active recording, None while no recording is active or it is loading."""
    rec = next((r for r in state.recordings if r.store_id == state.active_recording), None)
    return None if rec is None or state.loading else (rec.current_timeline, rec.current_time)


def wait_for(client, condition, limit_s: float = 180.0, every_s: float = 0.3):
    """Poll `client.get_state()` until `condition(state)` holds or `limit_s` runs out; the last state."""
    t0 = time.monotonic()
    while True:
        state = client.get_state()
        if condition(state) or time.monotonic() - t0 > limit_s:
            return state
        time.sleep(every_s)


def screenshot(rrd: Path, frame: int, out: Path, width: int = 1600, limit_s: float = 180.0) -> None:
    """The recording's default layout at `frame`, saved as a PNG `width` pixels wide: taken once the
    viewer shows the frame and two screenshots in a row are the same (the 3D view has settled)."""
    import cv2
    import numpy as np

    with headless_viewer() as (client, _):
        client.open(str(Path(rrd).resolve()))
        wait_for(client, lambda s: shown_time(s) is not None, limit_s)
        client.set_time("frame", sequence=int(frame), play_state="paused")
        state = wait_for(client, lambda s: shown_time(s) == ("frame", int(frame)), limit_s)
        if shown_time(state) != ("frame", int(frame)):
            raise RuntimeError(f"the viewer did not reach frame {frame} in {limit_s:.0f} s: {state}")
        t0, last, png = time.monotonic(), None, client.take_screenshot()
        while png != last and time.monotonic() - t0 < limit_s:
            last, png = png, client.take_screenshot()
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
