"""How well a rendered object's colours agree with an image's: the appearance half of the check."""

from __future__ import annotations

import numpy as np


def masked_ncc(rendered: np.ndarray, image: np.ndarray, mask: np.ndarray, min_pixels: int = 30) -> float:
    """Normalised cross-correlation of two colour images over `mask`, per channel and averaged:
    each channel's gain and offset cancel, so a white balance, an exposure or a black level off
    the render's do not count, while the print's layout does. NaN where fewer than `min_pixels`
    pixels are in the mask or a channel is flat in both."""
    m = np.asarray(mask, bool)
    if m.sum() < min_pixels:
        return float("nan")
    a = np.asarray(rendered, np.float64)[m].reshape(-1, np.asarray(rendered).shape[-1] if np.ndim(rendered) == 3 else 1)
    b = np.asarray(image, np.float64)[m].reshape(a.shape)
    a = a - a.mean(axis=0)
    b = b - b.mean(axis=0)
    num = (a * b).sum(axis=0)
    den = np.sqrt((a * a).sum(axis=0) * (b * b).sum(axis=0))
    ok = den > 1e-9
    return float(np.mean(num[ok] / den[ok])) if ok.any() else float("nan")
