"""Morphology on masks and label images, shared by the perception modules.

Masks are ``(H, W)`` bool or 0/1 uint8 arrays; label images are ``(H, W)`` uint16 with
0 = background. Structuring elements are given by their radius ``r`` in pixels (a disk
of side ``2 r + 1``), never by their side.
"""

from __future__ import annotations

import functools
from collections.abc import Iterable, Iterator
from typing import TypeVar

import cv2
import numpy as np
from numpy.typing import NDArray
from scipy import ndimage

__all__ = [
    "bounding_box",
    "disk",
    "fill_holes",
    "isin_labels",
    "holes",
    "near_segments",
    "nonzero_in_box",
    "open_mask",
    "segment_windows",
    "uncrop",
]

Box = tuple[slice, slice]
_T = TypeVar("_T", bound=np.generic)


@functools.lru_cache(maxsize=32)
def disk(radius_px: int) -> NDArray[np.uint8]:
    """Elliptic structuring element of side ``2 * radius_px + 1`` (a cross at radius 1).

    Parameters
    ----------
    radius_px : radius, pixels, >= 0 (0 gives the single pixel).

    Returns
    -------
    (2r + 1, 2r + 1) uint8 0/1 kernel, read-only (it is cached).
    """
    if radius_px < 0:
        raise ValueError(f"radius_px must be >= 0, got {radius_px}")
    side = 2 * int(radius_px) + 1
    kernel = np.asarray(cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (side, side)), np.uint8)
    kernel.setflags(write=False)
    return kernel


def open_mask(mask: NDArray[np.uint8], radius_px: int) -> NDArray[np.uint8]:
    """Morphological opening of a 0/1 uint8 mask with :func:`disk` (``radius_px``).

    Removes parts thinner than about ``2 * radius_px + 1`` pixels. Radius 0 returns
    ``mask`` itself.

    Returns
    -------
    (H, W) uint8 0/1 mask.
    """
    if radius_px <= 0:
        return mask
    return np.asarray(cv2.morphologyEx(mask, cv2.MORPH_OPEN, disk(radius_px)), dtype=np.uint8)


def _flood_outside(mask: NDArray[np.bool_] | NDArray[np.uint8]) -> NDArray[np.uint8]:
    """``mask`` (0/1) with the background connected to the border set to 2, (H, W) uint8."""
    h, w = mask.shape
    padded = np.zeros((h + 2, w + 2), np.uint8)
    padded[1:-1, 1:-1] = mask
    cv2.floodFill(padded, None, (0, 0), 2)
    return padded[1:-1, 1:-1]


def holes(mask: NDArray[np.bool_] | NDArray[np.uint8]) -> NDArray[np.bool_]:
    """The holes of a mask: background pixels not 4-connected to the array's border.

    Parameters
    ----------
    mask : (H, W) bool or 0/1 uint8.

    Returns
    -------
    (H, W) bool, True on the holes only.
    """
    return _flood_outside(mask) == 0


def fill_holes(mask: NDArray[np.bool_] | NDArray[np.uint8]) -> NDArray[np.bool_]:
    """``mask`` with its :func:`holes` filled, (H, W) bool."""
    return _flood_outside(mask) != 2


def bounding_box(mask: NDArray[np.bool_], *, margin_px: int = 0) -> Box | None:
    """Bounding box of the True pixels of ``mask``, grown by ``margin_px`` and clipped.

    Parameters
    ----------
    mask : (H, W) bool.
    margin_px : pixels added on every side, >= 0.

    Returns
    -------
    ``(rows, cols)`` slices within the (H, W) array, or None if ``mask`` is empty.
    """
    rows = np.flatnonzero(mask.any(axis=1))
    if rows.size == 0:
        return None
    cols = np.flatnonzero(mask.any(axis=0))
    h, w = mask.shape
    return (
        slice(max(int(rows[0]) - margin_px, 0), min(int(rows[-1]) + margin_px + 1, h)),
        slice(max(int(cols[0]) - margin_px, 0), min(int(cols[-1]) + margin_px + 1, w)),
    )


def isin_labels(labels: NDArray[np.integer], values: Iterable[int]) -> NDArray[np.bool_]:
    """``np.isin(labels, values)`` for a label image of non-negative integers, by a
    lookup table instead of a sort: the same mask."""
    lab = np.asarray(labels)
    top = int(lab.max(initial=0))
    lut = np.zeros(top + 1, bool)
    picked = np.asarray(
        values if isinstance(values, np.ndarray) else list(values), dtype=np.int64
    ).ravel()
    picked = picked[(picked >= 0) & (picked <= top)]
    lut[picked] = True
    return lut[lab]


def nonzero_in_box(mask: NDArray[np.bool_]) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
    """``np.nonzero(mask)`` of an (H, W) mask, the same arrays in the same order, found
    within the mask's bounding box: on a whole frame with a small mask, two cheap
    projections and a scan of the box instead of a scan of every pixel."""
    box = bounding_box(mask)
    if box is None:
        empty = np.zeros(0, np.intp)
        return empty, empty.copy()
    rows, cols = np.nonzero(mask[box])
    return rows + box[0].start, cols + box[1].start


def uncrop(crop: NDArray[_T], box: Box, shape: tuple[int, int]) -> NDArray[_T]:
    """The (H, W) (or (H, W, C)) array of ``shape`` holding ``crop`` at ``box``, zero
    elsewhere, of ``crop``'s dtype."""
    out = np.zeros((*shape, *crop.shape[2:]), crop.dtype)
    out[box] = crop
    return out


def segment_windows(
    labels: NDArray[np.uint16], pad_px: int = 0, area: Box | None = None
) -> Iterator[tuple[int, Box]]:
    """Each segment ``k`` of ``labels`` with its bounding box grown by ``pad_px``.

    Parameters
    ----------
    labels : (H, W) uint16, 0 = background.
    pad_px : pixels added on every side of each box; boxes are clipped to the image.
    area : optional box holding every segment; it only narrows the search.

    Yields
    ------
    ``(k, (rows, cols))`` for every label ``k`` present, in increasing ``k``. The boxes
    are found before the first is yielded, so callers may edit ``labels``.
    """
    h, w = labels.shape
    r, c = (area[0].start, area[1].start) if area is not None else (0, 0)
    boxes: list[Box | None] = ndimage.find_objects(  # type: ignore[assignment]
        labels[area] if area is not None else labels
    )
    for k, box in enumerate(boxes, start=1):
        if box is None:
            continue
        yield (
            k,
            (
                slice(max(box[0].start + r - pad_px, 0), min(box[0].stop + r + pad_px, h)),
                slice(max(box[1].start + c - pad_px, 0), min(box[1].stop + c + pad_px, w)),
            ),
        )


def near_segments(*label_images: NDArray[np.uint16], margin_px: int) -> NDArray[np.bool_]:
    """Pixels within ``margin_px`` of a segment of any of ``label_images``, (H, W) bool."""
    shape = label_images[0].shape
    union = np.zeros(shape, np.uint8)
    for lab in label_images:
        union |= (lab > 0).view(np.uint8)
    out = np.zeros(shape, bool)
    box = bounding_box(union > 0, margin_px=margin_px)
    if box is not None:
        out[box] = cv2.dilate(union[box], disk(margin_px)) > 0
    return out
