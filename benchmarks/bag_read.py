"""Reading a robot recording (workbench.datasets.bag) against reading the same frames from PNG files.

    nice .venv/bin/python benchmarks/bag_read.py [--frames 1000] [--runs 3] [--dir /tmp/bag-bench]

1,000 frames of 640x480 colour + depth (50 rendered views of the built-in scene, cycled, stamped at
30 Hz), written once as: colour / 16-bit depth PNG files (YCB-Video's layout, read with the
functions the YCB-Video reader uses), an MCAP ROS 2 bag of raw images (rgb8 + 32FC1), an MCAP bag of
PNG-compressed ones (colour PNG + "16UC1; compressedDepth png", the PNG files' codecs), and a ROS 1
bag of raw images. Each is read whole (the bag: opened, which reads it once for its stamps, then
iterated) `--runs` times, from the page cache; the median is reported as ms per frame, total and
beyond decoding. "Decoding" is the images' codec and pixel conversion alone (the bag: the time inside
decode_color / decode_depth during the run; PNG: cv2.imdecode + the depth scale of the files' bytes
already in memory; raw images: the copy to RGB and float32 metres); everything else (file reads, the bag's container, deserialization, pairing,
the reader's two passes) is "beyond decoding". Target: <= 15 ms per frame beyond decoding.
"""

from __future__ import annotations

import argparse
import json
import shutil
import statistics
import sys
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.backends import machine  # noqa: E402

VIEWS = 50
TARGET_MS = 15.0


def frames(n: int):
    """n frames cycling VIEWS rendered views of the built-in scene, 30 Hz stamps."""
    import dataclasses

    from workbench.datasets.synthetic import SyntheticConfig, SyntheticDataset

    ds = SyntheticDataset(SyntheticConfig(frames=VIEWS))
    views = list(ds)
    return ds, (dataclasses.replace(views[k % VIEWS], index=k, image_id=k, timestamp=k / 30.0) for k in range(n))


def write_all(folder: Path, n: int) -> dict[str, Path]:
    from workbench.datasets.bag_writer import write_bag

    folder.mkdir(parents=True, exist_ok=True)
    out = {"png": folder / "png", "mcap-raw": folder / "raw", "mcap-png": folder / "compressed", "rosbag1-raw": folder / "raw.bag"}
    if not out["png"].is_dir():
        ds, fs = frames(n)
        out["png"].mkdir()
        for f in fs:
            cv2.imwrite(str(out["png"] / f"{f.index:06d}-color.png"), f.rgb[:, :, ::-1])
            cv2.imwrite(str(out["png"] / f"{f.index:06d}-depth.png"), np.clip(np.rint(f.depth * 1000), 0, 65535).astype(np.uint16))
    for key, fmt, kw in (
        ("mcap-raw", "mcap", {}),
        ("mcap-png", "mcap", {"color": "png", "depth": "16UC1; compressedDepth png"}),
        ("rosbag1-raw", "rosbag1", {}),
    ):
        if not out[key].exists():
            ds, fs = frames(n)
            write_bag(out[key], fs, ds.intrinsics, fmt, groundtruth=False, boxes=False, **kw)
    return out


def read_png(folder: Path) -> tuple[int, float]:
    from workbench.datasets.images import read_color, read_depth

    t0, n = time.perf_counter(), 0
    for p in sorted(folder.glob("*-color.png")):
        read_color(p, 640, 480)
        read_depth(p.with_name(p.name.replace("color", "depth")), 640, 480, 1000.0)
        n += 1
    return n, time.perf_counter() - t0


def decode_png(folder: Path) -> float:
    """Seconds per frame to decode the PNG files' bytes (already in memory) as read_color / read_depth do."""
    colour = [p.read_bytes() for p in sorted(folder.glob("*-color.png"))]
    depth = [p.read_bytes() for p in sorted(folder.glob("*-depth.png"))]
    t0 = time.perf_counter()
    for c, d in zip(colour, depth):
        np.ascontiguousarray(cv2.imdecode(np.frombuffer(c, np.uint8), cv2.IMREAD_COLOR)[:, :, ::-1])
        cv2.imdecode(np.frombuffer(d, np.uint8), cv2.IMREAD_UNCHANGED).astype(np.float32) / np.float32(1000.0)
    return (time.perf_counter() - t0) / len(colour)


def read_bag(path: Path) -> tuple[int, float, float, float]:
    """(frames, seconds in all, seconds of the first read (opening), seconds in decode_color / decode_depth)."""
    from workbench.datasets import bag

    spent = [0.0]

    def timed(fn):
        def call(*a):
            t = time.perf_counter()
            try:
                return fn(*a)
            finally:
                spent[0] += time.perf_counter() - t

        return call

    plain = bag.decode_color, bag.decode_depth
    bag.decode_color, bag.decode_depth = timed(plain[0]), timed(plain[1])  # the reader looks them up per frame
    try:
        t0 = time.perf_counter()
        ds = bag.BagDataset(path)
        t1 = time.perf_counter()
        n = sum(1 for f in ds if f.rgb is not None)
        return n, time.perf_counter() - t0, t1 - t0, spent[0]
    finally:
        bag.decode_color, bag.decode_depth = plain


def main() -> None:
    import logging

    logging.disable(logging.WARNING)
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=1000)
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--dir", type=Path, default=Path("/tmp/workbench-bag-bench"))
    ap.add_argument("--keep", action="store_true", help="keep the written files (default: removed at the end)")
    args = ap.parse_args()
    print(f"machine: {machine()}")
    t0 = time.perf_counter()
    paths = write_all(args.dir, args.frames)
    print(f"written in {time.perf_counter() - t0:.0f} s: " + ", ".join(f"{k} {_size(p) / 1e9:.2f} GB" for k, p in paths.items()))
    report = {}
    for key, path in paths.items():
        totals, opens, decodes = [], [], []
        for _ in range(args.runs):
            if key == "png":
                n, total = read_png(path)
                opened, decoded = 0.0, decode_png(path) * n
            else:
                n, total, opened, decoded = read_bag(path)
            assert n == args.frames, (key, n)
            totals.append(total / n)
            opens.append(opened / n)
            decodes.append(decoded / n)
        total_ms, open_ms, decode_ms = (1e3 * statistics.median(v) for v in (totals, opens, decodes))
        report[key] = {
            "ms_per_frame": total_ms,
            "first_read_ms_per_frame": open_ms,
            "decode_ms_per_frame": decode_ms,
            "beyond_decoding_ms_per_frame": total_ms - decode_ms,
            "runs_ms_per_frame": [1e3 * t for t in totals],
        }
        verdict = "" if key == "png" else ("  (target <= 15: met)" if total_ms - decode_ms <= TARGET_MS else "  (target <= 15: MISSED)")
        print(
            f"{key:<12} {total_ms:7.2f} ms/frame  (decoding {decode_ms:6.2f}, beyond decoding {total_ms - decode_ms:6.2f}; the bag's first read {open_ms:5.2f}){verdict}"
        )
    print(json.dumps(report, indent=1))
    if not args.keep:
        shutil.rmtree(args.dir, ignore_errors=True)


def _size(p: Path) -> int:
    return p.stat().st_size if p.is_file() else sum(f.stat().st_size for f in p.rglob("*") if f.is_file())


if __name__ == "__main__":
    main()
