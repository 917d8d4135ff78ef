"""Images out of messages: raw and compressed colour and depth, the camera and its undistortion."""

from __future__ import annotations

import logging
import struct
from typing import Any

import numpy as np

from workbench.datasets.bag.reader import COLOR_ENCODINGS, COMPRESSED, DEPTH_ENCODINGS
from workbench.datasets.base import FrameError

log = logging.getLogger("workbench.bag")


# --- images ---------------------------------------------------------------------------------------

_RAW_LAYOUT = {
    "rgb8": (3, np.uint8),
    "bgr8": (3, np.uint8),
    "rgba8": (4, np.uint8),
    "bgra8": (4, np.uint8),
    "mono8": (1, np.uint8),
    "16uc1": (1, np.uint16),
    "mono16": (1, np.uint16),
    "32fc1": (1, np.float32),
}
COMPRESSED_DEPTH_HEADER = 12  # compressed_depth_image_transport's ConfigHeader: int32 format, float32 depthParam[2]


def _raw_pixels(msg: Any) -> np.ndarray:
    """An Image's pixels as (H, W, C) of its encoding's type, in this machine's byte order."""
    enc = str(msg.encoding).lower()
    if enc not in _RAW_LAYOUT:
        raise FrameError(f"image encoding {msg.encoding!r}: cannot read it")
    channels, dtype = _RAW_LAYOUT[enc]
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    data = np.asarray(msg.data, dtype=np.uint8).reshape(-1)
    row = w * channels * np.dtype(dtype).itemsize
    if h <= 0 or w <= 0 or step < row or data.size < step * h:
        raise FrameError(f"a {w}x{h} {msg.encoding} image whose data ({data.size} bytes, step {step}) does not hold it")
    rows = data[: step * h].reshape(h, step)[:, :row]
    px = np.ascontiguousarray(rows).view(np.dtype(dtype).newbyteorder(">" if msg.is_bigendian else "<")).reshape(h, w, channels)
    return px.astype(dtype, copy=False)


def _imdecode(data: Any, flags: int) -> np.ndarray:
    import cv2

    try:
        img = cv2.imdecode(np.frombuffer(bytes(data), dtype=np.uint8), flags)
    except Exception:
        img = None
    if img is None:
        raise FrameError("a compressed image that does not decode (corrupt or truncated)")
    return img


def compressed_size(msg: Any) -> tuple[int, int] | None:
    """(width, height) of a CompressedImage (colour or compressedDepth); None where it does not decode."""
    import cv2

    data = bytes(msg.data)
    if "compresseddepth" in str(msg.format).lower():
        data = data[COMPRESSED_DEPTH_HEADER:]
    try:
        img = _imdecode(data, cv2.IMREAD_UNCHANGED)
    except FrameError:
        return None
    return img.shape[1], img.shape[0]


def decode_color(msg: Any, msgtype: str) -> np.ndarray:
    """RGB uint8 (H, W, 3) of an Image (rgb8, bgr8, rgba8, bgra8, mono8) or a CompressedImage."""
    import cv2

    if msgtype == COMPRESSED:
        return np.ascontiguousarray(_imdecode(msg.data, cv2.IMREAD_COLOR)[:, :, ::-1])
    px = _raw_pixels(msg)
    enc = str(msg.encoding).lower()
    if enc == "mono8":
        return np.repeat(px, 3, axis=2)
    if enc not in COLOR_ENCODINGS:
        raise FrameError(f"image encoding {msg.encoding!r} is not a colour encoding")
    return np.array(px[:, :, 2::-1] if enc.startswith("bgr") else px[:, :, :3], order="C")  # a copy: the message's buffer is read-only


def decode_depth(msg: Any, msgtype: str) -> np.ndarray:
    """Depth in metres (float32 (H, W), 0 = no reading) of an Image (16UC1 / mono16 mm, 32FC1 m) or
    a CompressedImage (compressed_depth_image_transport's PNG: 16-bit mm, or 32FC1's quantised
    inverse depth A / (v - B); a plain 16-bit PNG is read as mm)."""
    import cv2

    if msgtype == COMPRESSED:
        fmt = str(msg.format).lower()
        enc = fmt.split(";")[0].strip()
        data = bytes(msg.data)
        if "compresseddepth" in fmt:
            if "rvl" in fmt:
                raise FrameError(f"depth format {msg.format!r}: RVL cannot be read (compressedDepth png can)")
            if len(data) <= COMPRESSED_DEPTH_HEADER:
                raise FrameError(f"a compressedDepth message of {len(data)} bytes: no room for its header and image")
            _, quant_a, quant_b = struct.unpack_from("<iff", data, 0)
            v = _imdecode(data[COMPRESSED_DEPTH_HEADER:], cv2.IMREAD_UNCHANGED)
        else:
            quant_a = quant_b = None
            v = _imdecode(data, cv2.IMREAD_UNCHANGED)
        if v.ndim != 2 or v.dtype != np.uint16:
            raise FrameError(
                f"depth format {msg.format!r}: its image is {v.dtype} with {1 if v.ndim == 2 else v.shape[2]} channels, not 16-bit single-channel"
            )
        if enc == "32fc1" and quant_a is not None:
            with np.errstate(divide="ignore", invalid="ignore"):
                d = np.where(v > 0, np.float32(quant_a) / (v.astype(np.float32) - np.float32(quant_b)), 0).astype(np.float32)
        else:
            d = v.astype(np.float32) * np.float32(1e-3)
    else:
        enc = str(msg.encoding).lower()
        if enc not in DEPTH_ENCODINGS:
            raise FrameError(f"image encoding {msg.encoding!r} is not a depth encoding (16UC1, mono16 or 32FC1)")
        px = _raw_pixels(msg)[:, :, 0]
        d = px.astype(np.float32) * np.float32(DEPTH_ENCODINGS[enc]) if enc != "32fc1" else px.astype(np.float32)
    return np.where(np.isfinite(d) & (d > 0), d, np.float32(0)).astype(np.float32, copy=False)
