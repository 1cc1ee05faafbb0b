"""Completion of the final masks over the untextured parts of their objects (not in the
paper).

Motion segmentation sees an object move only where it has texture: on a uniform face
(the dark lid of a can, the white side of a box, a face in shadow) the flow and the
photometric tests have nothing to work on, so these pixels stay out of every cluster,
and a segment that Algorithm 1 built from clusters misses them for good. Classified with
the simulator's ground truth, the final segments of YCB tuning seeds 0-29 that matched
their object with an IoU in [0.5, 0.75) missed 19 % of its pixels unlabelled, mostly
within 10 px of the segment.

The table the objects lie on is textured (the method needs that anyway: the active step
and the table homography track it). So an untextured region right next to a segment is
not table: it is a part of an object that the motion could not show, most often of the
segment it touches. :func:`complete_untextured` gives each such region's pixels within
``reach_px`` of a segment to the nearest segment. "Untextured" is measured against the
table itself: a pixel's texture energy (the mean Sobel gradient magnitude over a
window) must be below ``table_fraction`` of a low percentile of the table's, so on a
uniform table nothing is completed (the completion switches itself off rather than
grow masks over the table).

This runs once, on the hypothesis the loop ends with; the hypotheses of the steps, and
so propagation, convergence and verification, are the paper's. Tuning seeds 0-29 of YCB
(final hypotheses of the default method, completed offline): mean IoU 0.645 -> 0.653,
DR75 58.0 -> 60.3 %; rocks unchanged (0.769); ycb-more 0.389 -> 0.396 (seeds 0-19).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray
from scipy import ndimage

from nudgeseg.perception.checks import check_image, check_labels, check_mask
from nudgeseg.perception.morphology import bounding_box, disk

__all__ = ["CompletionConfig", "texture_energy", "untextured_level", "complete_untextured"]


@dataclass(frozen=True)
class CompletionConfig:
    """Knobs of :func:`complete_untextured` (an addition beyond the paper)."""

    enabled: bool = True  # False: the final hypothesis is the loop's, as in the paper
    reach_px: float = 10.0  # untextured pixels at most this far from a segment join it, px
    texture_radius_px: int = 3  # radius of the window of the texture energy, pixels
    # A pixel is untextured below table_fraction x the table_percentile-th percentile
    # of the table's texture energy, and never above max_texture (grey levels / pixel).
    table_percentile: float = 5.0
    table_fraction: float = 0.6
    max_texture: float = 60.0
    min_table_px: int = 1000  # fewer table pixels than this: no level, no completion
    # Untextured regions smaller than this are chance dips of the texture, not object
    # parts, and stay as they are, pixels.
    min_region_px: int = 50

    def __post_init__(self) -> None:
        if not self.reach_px >= 0:
            raise ValueError(f"reach_px must be >= 0, got {self.reach_px}")
        if self.texture_radius_px < 0:
            raise ValueError(f"texture_radius_px must be >= 0, got {self.texture_radius_px}")
        if not 0.0 <= self.table_percentile <= 100.0:
            raise ValueError(f"table_percentile must be in [0, 100], got {self.table_percentile}")
        if not self.table_fraction > 0:
            raise ValueError(f"table_fraction must be > 0, got {self.table_fraction}")
        if not self.max_texture >= 0:
            raise ValueError(f"max_texture must be >= 0, got {self.max_texture}")
        if self.min_table_px < 1:
            raise ValueError(f"min_table_px must be >= 1, got {self.min_table_px}")
        if self.min_region_px < 1:
            raise ValueError(f"min_region_px must be >= 1, got {self.min_region_px}")


def texture_energy(image: NDArray[np.uint8], *, radius_px: int = 3) -> NDArray[np.float32]:
    """Mean Sobel gradient magnitude over the ``(2r + 1)``-pixel square around each pixel.

    Parameters
    ----------
    image : (H, W) uint8 grey levels.
    radius_px : window radius r, pixels (0: the pixel's own gradient).

    Returns
    -------
    (H, W) float32, grey levels per pixel (3x3 Sobel, so a step edge of height d gives
    about 4 d at the edge).
    """
    img = check_image("image", image)
    if radius_px < 0:
        raise ValueError(f"radius_px must be >= 0, got {radius_px}")
    gx = cv2.Sobel(img, cv2.CV_32F, 1, 0)
    gy = cv2.Sobel(img, cv2.CV_32F, 0, 1)
    # numpy, not cv2.magnitude, whose last bit moves with the buffers' addresses
    # (flow.flow_magnitude).
    mag = np.sqrt(gx * gx + gy * gy)
    if radius_px == 0:
        return np.asarray(mag, np.float32)
    side = 2 * radius_px + 1
    return np.asarray(cv2.blur(mag, (side, side), borderType=cv2.BORDER_REFLECT), np.float32)


def untextured_level(
    energy: NDArray[np.float32], table: NDArray[np.bool_], *, config: CompletionConfig
) -> float | None:
    """The texture energy below which a pixel counts as untextured, or None where the
    table mask holds too few pixels to tell."""
    values = energy[table]
    if values.size < config.min_table_px:
        return None
    level = config.table_fraction * float(np.percentile(values, config.table_percentile))
    return min(level, config.max_texture)


def complete_untextured(
    image: NDArray[np.uint8],
    labels: NDArray[np.integer],
    table: NDArray[np.bool_],
    *,
    config: CompletionConfig = CompletionConfig(),
) -> NDArray[np.uint16]:
    """Give the untextured unlabelled pixels next to the segments to the nearest one.

    Parameters
    ----------
    image : (H, W) uint8, the frame ``labels`` lives in.
    labels : (H, W) uint16 hypothesis, 0 = background.
    table : (H, W) bool, pixels known to be table (e.g. outside the pile), from which
        the untextured level is measured (:func:`untextured_level`).
    config : see :class:`CompletionConfig`.

    Returns
    -------
    (H, W) uint16: ``labels`` where a label is set; an unlabelled pixel takes the label
    of its nearest segment if it is at most ``reach_px`` from that segment and in (or
    within ``texture_radius_px`` of) a connected untextured region of at least
    ``min_region_px`` that comes within ``texture_radius_px + 1`` of a segment. ``labels`` unchanged
    (a copy) when the completion is off or the table gives no level.
    """
    img = check_image("image", image)
    lab = check_labels("labels", labels, shape=img.shape)
    table = check_mask("table", table, shape=img.shape)
    out = lab.copy()
    if not config.enabled or not lab.any():
        return out
    reach = int(np.ceil(config.reach_px))
    box = bounding_box(lab > 0, margin_px=reach + config.texture_radius_px + 1)
    assert box is not None  # lab has a segment
    level = untextured_level(
        texture_energy(img, radius_px=config.texture_radius_px),
        table,
        config=config,
    )
    if level is None or level <= 0:
        return out
    win = lab[box]
    energy = texture_energy(img[box], radius_px=config.texture_radius_px)
    low = (energy < level) & (win == 0)
    if not low.any():
        return out
    dist, (iv, iu) = ndimage.distance_transform_edt(win == 0, return_indices=True)
    # The window spreads a texture over r pixels: an untextured region's own rim of
    # width r reads as textured where it borders a segment's print or the table. So a
    # region touches a segment if it comes within r + 1 px of it, and it is grown back
    # by r over unlabelled pixels (which closes the slit to the segment). Regions
    # smaller than min_region_px are chance dips of the texture, not object parts.
    r = config.texture_radius_px
    n, comp, stats, _ = cv2.connectedComponentsWithStats(low.view(np.uint8), connectivity=8)
    touching = np.zeros(n, bool)
    touching[comp[low & (dist <= r + 1.5)]] = True
    touching &= stats[:, cv2.CC_STAT_AREA] >= config.min_region_px
    touching[0] = False
    region = touching[comp]
    if r > 0 and region.any():
        region = cv2.dilate(region.view(np.uint8), disk(r)).view(bool)
    grow = region & (win == 0) & (dist <= config.reach_px)
    out[box][grow] = win[iv[grow], iu[grow]]
    return out
