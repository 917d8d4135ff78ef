"""Image files of the dataset readers (YCB-Video, BOP): colour, 16-bit depth, label and mask images.

A reader's FrameError names the file only (`000001-color.png ...`); a caller with image folders
(BOP's rgb/, depth/) puts the folder in front.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from workbench.core.errors import OutputError
from workbench.datasets.base import FrameError

DEPTH_PLAUSIBLE_M = (0.05, 20.0)  # an RGB-D camera's range; a median outside it is a scale problem


def read_image(path: Path, flags: int) -> np.ndarray:
    if not path.is_file():
        raise FrameError(f"{path.name} is missing")
    img = cv2.imread(str(path), flags)
    if img is None:
        raise FrameError(f"{path.name} is not a readable image (corrupt or truncated)")
    return img


def image_size(path: Path) -> tuple[int, int] | None:
    """(width, height) of a readable image, else None."""
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    return (img.shape[1], img.shape[0]) if img is not None else None


def read_color(path: Path, width: int, height: int) -> np.ndarray:
    """RGB uint8 (H, W, 3) of a colour PNG (or JPG) that must be width x height."""
    bgr = read_image(path, cv2.IMREAD_COLOR)
    if bgr.shape[:2] != (height, width):
        raise FrameError(f"{path.name} is {bgr.shape[1]}x{bgr.shape[0]}, expected {width}x{height} (the camera intrinsics' image size)")
    return np.ascontiguousarray(bgr[:, :, ::-1])


def read_depth(path: Path, width: int, height: int, factor: float) -> tuple[np.ndarray, list[str]]:
    """Depth in metres (float32, 0 = no reading) of a 16-bit depth PNG (depth units per metre:
    `factor`), and warnings.

    An 8-bit depth image (a common export mistake) would be off by a factor of ~256 and is refused;
    a plausible-looking file whose median depth lies outside DEPTH_PLAUSIBLE_M is read with a warning.
    """
    if not (np.isfinite(factor) and factor > 0):
        raise FrameError(f"{path.name}: depth factor {factor} is not a positive number (meta.mat 'factor_depth')")
    d = read_image(path, cv2.IMREAD_UNCHANGED)
    if d.ndim != 2 or d.shape != (height, width):
        raise FrameError(
            f"{path.name} is {d.shape[1]}x{d.shape[0]}{'' if d.ndim == 2 else f'x{d.shape[2]}'}, expected a {width}x{height} single-channel image"
        )
    if d.dtype != np.uint16:
        raise FrameError(
            f"{path.name} is {d.dtype} ({d.dtype.itemsize * 8}-bit), expected a 16-bit depth PNG (uint16 / factor_depth = metres): re-save it as 16-bit"
        )
    depth = d.astype(np.float32) / np.float32(factor)
    warnings = []
    valid = depth[depth > 0]
    if valid.size:
        med = float(np.median(valid))
        if not DEPTH_PLAUSIBLE_M[0] <= med <= DEPTH_PLAUSIBLE_M[1]:
            warnings.append(
                f"{path.name}: median depth {med:.3g} m is outside {DEPTH_PLAUSIBLE_M[0]}-{DEPTH_PLAUSIBLE_M[1]} m: check the depth scale (factor_depth {factor:g})"
            )
    return depth, warnings


def read_label(path: Path, width: int, height: int) -> np.ndarray | None:
    """A label image (pixel = class index) as stored; None where it is not width x height."""
    lab = read_image(path, cv2.IMREAD_UNCHANGED)
    return lab if lab.shape[:2] == (height, width) else None


def read_mask(path: Path, width: int, height: int) -> np.ndarray:
    """A binary mask image (any channel > 0) that must be width x height; errors name its folder."""
    try:
        m = read_image(path, cv2.IMREAD_UNCHANGED)
    except FrameError as exc:
        raise FrameError(f"{path.parent.name}/{exc}") from None
    if m.shape[:2] != (height, width):
        raise FrameError(f"{path.parent.name}/{path.name} is {m.shape[1]}x{m.shape[0]}, expected {width}x{height}")
    return (m if m.ndim == 2 else m.max(axis=2)) > 0


def write_image(path: Path, img: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), img):
        raise OutputError(f"{path}: cannot write image")
