"""Pictures: flow colours, label colours, overlays with nudge arrows, contact sheets."""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray


def flow_to_color(
    flow: NDArray[np.floating], *, max_magnitude: float | None = None
) -> NDArray[np.uint8]:
    """Colour-code flow ``(H, W, 2)``: hue is direction, saturation is magnitude (RGB)."""
    f = np.nan_to_num(np.asarray(flow, dtype=np.float32))
    mag, ang = cv2.cartToPolar(f[..., 0], f[..., 1])
    top = float(max_magnitude) if max_magnitude else max(float(np.percentile(mag, 99)), 1e-6)
    hsv = np.zeros((*f.shape[:2], 3), dtype=np.uint8)
    hsv[..., 0] = (ang * (90.0 / np.pi)).astype(np.uint8)
    hsv[..., 1] = np.clip(mag / top * 255.0, 0, 255).astype(np.uint8)
    hsv[..., 2] = 255
    return np.asarray(cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB), dtype=np.uint8)


def label_palette(n: int) -> NDArray[np.uint8]:
    """``(n + 1, 3)`` distinct RGB colours; entry 0 (background) is black."""
    rng = np.random.default_rng(12345)
    hues = (np.arange(n) * 0.61803398875) % 1.0
    hsv = np.stack([hues * 179, rng.uniform(170, 255, n), rng.uniform(190, 255, n)], axis=1).astype(
        np.uint8
    )
    rgb = cv2.cvtColor(hsv[None], cv2.COLOR_HSV2RGB)[0]
    return np.concatenate([np.zeros((1, 3), np.uint8), rgb])


def labels_to_color(labels: NDArray[np.integer]) -> NDArray[np.uint8]:
    """Colour a label image ``(H, W)``; 0 stays black."""
    lab = np.asarray(labels)
    if not np.issubdtype(lab.dtype, np.unsignedinteger):
        lab = lab.astype(np.int64)
    return np.take(label_palette(int(lab.max(initial=0))), lab, axis=0)


def to_rgb(image: NDArray[np.uint8]) -> NDArray[np.uint8]:
    """Grey ``(H, W)`` or RGB ``(H, W, 3)`` uint8 to RGB."""
    if image.ndim == 2:
        return np.asarray(cv2.cvtColor(image, cv2.COLOR_GRAY2RGB), dtype=np.uint8)
    return image.copy()


def overlay(
    image: NDArray[np.uint8],
    labels: NDArray[np.integer] | None = None,
    *,
    alpha: float = 0.45,
    arrow: tuple[ArrayLike, ArrayLike] | None = None,
    arrow_length_px: float = 60.0,
    text: str | None = None,
    regions: NDArray[np.bool_] | None = None,
    marks: Sequence[tuple[float, float]] = (),
) -> NDArray[np.uint8]:
    """Frame with coloured segments, their outlines, an optional nudge arrow (point,
    direction) and a caption; ``regions`` (e.g. the unexplored pile) are outlined in
    yellow and each of ``marks`` (u, v) gets a white ring (e.g. confirmed segments)."""
    out8 = to_rgb(image)
    if labels is not None and labels.max(initial=0) > 0:
        col = labels_to_color(labels)
        fg = labels > 0
        blended = cv2.addWeighted(out8, 1.0 - alpha, col, alpha, 0.0)
        edges = cv2.morphologyEx(labels.astype(np.uint16), cv2.MORPH_GRADIENT, np.ones((3, 3))) > 0
        # Segments blended, their outlines in full colour; copyTo with a mask is ~10x
        # faster than np.where on (H, W, 3) here.
        cv2.copyTo(blended, fg.view(np.uint8), out8)
        cv2.copyTo(col, (edges & fg).view(np.uint8), out8)
    if regions is not None and regions.any():
        ring = cv2.morphologyEx(regions.astype(np.uint8), cv2.MORPH_GRADIENT, np.ones((3, 3)))
        out8[ring > 0] = (255, 220, 0)
    for u, v in marks:
        centre = (int(round(u)), int(round(v)))
        cv2.circle(out8, centre, 6, (0, 0, 0), 3, cv2.LINE_AA)
        cv2.circle(out8, centre, 6, (255, 255, 255), 2, cv2.LINE_AA)
    if arrow is not None:
        p = np.asarray(arrow[0], dtype=np.float64)
        d = np.asarray(arrow[1], dtype=np.float64)
        d = d / max(float(np.linalg.norm(d)), 1e-9)
        a, b = p, p + arrow_length_px * d
        cv2.circle(out8, tuple(int(round(v)) for v in a), 7, (0, 255, 0), 2, cv2.LINE_AA)
        cv2.arrowedLine(
            out8,
            tuple(int(round(v)) for v in a),
            tuple(int(round(v)) for v in b),
            (255, 40, 40),
            3,
            cv2.LINE_AA,
            tipLength=0.3,
        )
    if text:
        cv2.putText(out8, text, (10, 28), cv2.FONT_HERSHEY_SIMPLEX, 0.8, (0, 0, 0), 4, cv2.LINE_AA)
        cv2.putText(
            out8, text, (10, 28), cv2.FONT_HERSHEY_SIMPLEX, 0.8, (255, 255, 255), 2, cv2.LINE_AA
        )
    return out8


def colormap(
    values: NDArray[np.floating], *, valid: NDArray[np.bool_] | None = None
) -> NDArray[np.uint8]:
    """Map a scalar image (depth, uncertainty) to RGB with the 'inferno' map; invalid
    and non-finite pixels are black."""
    v = np.asarray(values, dtype=np.float64)
    ok = np.isfinite(v) if valid is None else (valid & np.isfinite(v))
    if not np.any(ok):
        return np.zeros((*v.shape, 3), np.uint8)
    lo, hi = np.percentile(v[ok], [1, 99])
    u8 = np.clip((v - lo) / max(hi - lo, 1e-9) * 255, 0, 255)
    u8 = np.where(ok, u8, 0).astype(np.uint8)
    bgr = cv2.applyColorMap(u8, cv2.COLORMAP_INFERNO)
    rgb = np.asarray(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), dtype=np.uint8)
    rgb[~ok] = 0
    return rgb


def contact_sheet(
    panels: Sequence[NDArray[np.uint8]],
    titles: Sequence[str],
    *,
    columns: int = 3,
    width: int = 400,
) -> NDArray[np.uint8]:
    """Tile RGB/grey panels (resized to ``width``) with titles into one RGB image."""
    tiles = []
    for img, title in zip(panels, titles, strict=True):
        rgb = to_rgb(img)
        h = int(round(rgb.shape[0] * width / rgb.shape[1]))
        t = cv2.resize(rgb, (width, h), interpolation=cv2.INTER_AREA)
        bar = np.full((26, width, 3), 255, np.uint8)
        cv2.putText(bar, title, (6, 19), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (0, 0, 0), 1, cv2.LINE_AA)
        tiles.append(np.concatenate([bar, t]))
    th = max(t.shape[0] for t in tiles)
    tiles = [np.pad(t, ((0, th - t.shape[0]), (0, 0), (0, 0)), constant_values=255) for t in tiles]
    while len(tiles) % columns:
        tiles.append(np.full_like(tiles[0], 255))
    rows = [np.concatenate(tiles[i : i + columns], axis=1) for i in range(0, len(tiles), columns)]
    return np.concatenate(rows, axis=0)
