"""Synthetic test images shared by the flow tests: smooth random textures and shifts."""

from __future__ import annotations

import math

import cv2
import numpy as np


def softplus(x: float) -> float:
    """softplus, by hand."""
    return math.log(1.0 + math.exp(x))


def texture(
    seed: int | np.random.Generator, shape: tuple[int, int], sigma: float = 2.0
) -> np.ndarray:
    """A smooth random texture of ``shape``, stretched to 0..255 uint8."""
    rng = np.random.default_rng(seed)  # a Generator is used as it is
    t = cv2.GaussianBlur(rng.random(shape).astype(np.float32), (0, 0), sigma)
    t = (t - t.min()) / (t.max() - t.min())
    return (255 * t).astype(np.uint8)


def translated(img: np.ndarray, dx: float, dy: float) -> np.ndarray:
    """``img`` content moved by (dx, dy): out(x + d) = img(x)."""
    m = np.float32([[1, 0, dx], [0, 1, dy]])
    return cv2.warpAffine(
        img, m, img.shape[::-1], flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT
    )
