"""The final masks snapped to the image's edges by a random walker (not in the paper).

A segment is built from motion clusters, and motion is seen where the flow can resolve
it: a few pixels in from an object's rim the flow blurs across the motion boundary, so
a segment misses part of its object's rim and bleeds over a neighbour's or the table's.
Classified with the simulator's ground truth, the final segments of YCB tuning seeds
0-29 whose IoU with their object lay in [0.5, 0.75) missed a median 4 px of the object
along their edge (75 % of the missed pixels within 9 px).

The image shows where the object ends: its outline is an intensity edge. So
:func:`snap_to_edges` keeps each segment's core (its pixels deeper than ``core_px``
inside it) and the table far from every segment (farther than ``reach_px``) as seeds,
and lets scikit-image's random walker (Grady 2006) decide the band in between: a pixel
there goes to the seed that a random walk reaches first, where steps across strong
intensity edges are unlikely. The band is narrow, so the walker moves a segment's rim
onto the nearest edge and cannot grow it over a textured object it never saw.

A segment thinner than ``2 core_px`` keeps its innermost pixels as its seed, so no
segment is lost.

This runs once, on the final hypothesis, after the completion of its untextured parts
(complete.py). The hypotheses of the steps, and so propagation, convergence and
verification, are untouched. In the loop, tuning seeds 0-29 (``tune_nudgeseg.py``, the
same nudges with and without it), mean IoU / DR75:

- YCB: 0.654 / 60.3 % -> 0.671 / 64.5 %;
- Rocks: 0.743 / 71.7 % -> 0.772 / 77.1 %;
- GrassMoss: 0.717 / 68.3 % -> 0.740 / 73.6 %;
- ycb-more: 0.393 / 28.5 % -> 0.403 / 35.0 % (DR50 46.7 -> 45.7 %).

The band widths were chosen offline on the final hypotheses of YCB seeds 0-29
(``core_px`` 2-8 and ``reach_px`` 6-16 tried; 5 and 6 were best, and within 0.005 IoU of
the best on Rocks seeds 0-19). ``beta`` is scikit-image's default (300 gave the same).
Applying the snap twice moves no rim further onto its edge (YCB 0.671 -> 0.670).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage
from skimage.segmentation import random_walker

from nudgeseg.perception.checks import check_image, check_labels
from nudgeseg.perception.morphology import bounding_box

__all__ = ["EdgeSnapConfig", "segment_cores", "snap_to_edges"]


@dataclass(frozen=True)
class EdgeSnapConfig:
    """Knobs of :func:`snap_to_edges` (an addition beyond the paper)."""

    enabled: bool = True  # False: the final hypothesis keeps its edges, as in the paper
    # Pixels more than this deep inside a segment (city-block distance to the nearest
    # pixel of another label or of the background) keep its label, pixels.
    core_px: int = 5
    # Unlabelled pixels farther than this from every segment stay background; those
    # nearer are decided by the walker, pixels.
    reach_px: float = 6.0
    beta: float = 130.0  # random-walker edge penalty (scikit-image's default)
    # The walker works on the segments' bounding box grown by reach_px + this margin
    # (its intensity scale is the box's), pixels.
    box_margin_px: int = 10

    def __post_init__(self) -> None:
        if self.core_px < 0:
            raise ValueError(f"core_px must be >= 0, got {self.core_px}")
        if not self.reach_px >= 0:
            raise ValueError(f"reach_px must be >= 0, got {self.reach_px}")
        if not self.beta > 0:
            raise ValueError(f"beta must be > 0, got {self.beta}")
        if self.box_margin_px < 0:
            raise ValueError(f"box_margin_px must be >= 0, got {self.box_margin_px}")


def segment_cores(labels: NDArray[np.integer], core_px: int) -> NDArray[np.bool_]:
    """The pixels more than ``core_px`` deep inside their segment.

    Depth is the city-block distance to the nearest pixel of another label, of the
    background or beyond the array's edge (the same as eroding each segment ``core_px``
    times by the 4-neighbour cross). A segment with no such pixel keeps its deepest
    ones, so every segment has a core.

    Parameters
    ----------
    labels : (H, W) integer label image, 0 = background.
    core_px : depth, pixels, >= 0.

    Returns
    -------
    (H, W) bool, False on the background.
    """
    lab = np.asarray(labels)
    if core_px < 0:
        raise ValueError(f"core_px must be >= 0, got {core_px}")
    padded = np.pad(lab, 1)
    edge = np.zeros(padded.shape, bool)
    for axis in (0, 1):
        step = np.diff(padded, axis=axis) != 0
        lo = [slice(None), slice(None)]
        hi = [slice(None), slice(None)]
        lo[axis], hi[axis] = slice(None, -1), slice(1, None)
        edge[tuple(lo)] |= step
        edge[tuple(hi)] |= step
    edge &= padded > 0
    # Distance to the segment's own edge pixels + 1 = distance to the nearest pixel of
    # another label (any 4-path out of a segment leaves through one of its edge pixels).
    depth = ndimage.distance_transform_cdt(~edge, metric="taxicab")[1:-1, 1:-1] + 1
    depth[lab == 0] = 0
    ids = np.unique(lab[lab > 0])
    if ids.size == 0:
        return np.zeros(lab.shape, bool)
    deepest = np.zeros(int(ids.max()) + 1, np.int64)
    deepest[ids] = ndimage.maximum(depth, lab, ids).astype(np.int64)
    need = np.minimum(core_px + 1, deepest)
    return (lab > 0) & (depth >= need[lab])


def snap_to_edges(
    image: NDArray[np.uint8],
    labels: NDArray[np.integer],
    *,
    config: EdgeSnapConfig = EdgeSnapConfig(),
) -> NDArray[np.uint16]:
    """Move each segment's rim onto the nearest intensity edge (random walker).

    Parameters
    ----------
    image : (H, W) uint8, the frame ``labels`` lives in.
    labels : (H, W) uint16 hypothesis, 0 = background.
    config : see :class:`EdgeSnapConfig`.

    Returns
    -------
    (H, W) uint16: a segment's core (:func:`segment_cores`) keeps its label and an
    unlabelled pixel farther than ``reach_px`` from every segment stays 0; every other
    pixel takes the label (or the background) whose seeds a random walk on the image
    reaches first (``skimage.segmentation.random_walker``, exact solve). ``labels``
    unchanged (a copy) when the snap is off or there is no segment.
    """
    img = check_image("image", image)
    lab = check_labels("labels", labels, shape=img.shape)
    out = lab.copy()
    if not config.enabled or not lab.any():
        return out
    reach = int(np.ceil(config.reach_px))
    box = bounding_box(lab > 0, margin_px=reach + config.box_margin_px)
    assert box is not None  # lab has a segment
    win = lab[box]
    ids, dense = np.unique(win, return_inverse=True)  # ids[0] == 0: the background
    dense = dense.reshape(win.shape).astype(np.int32)
    background = len(ids)  # the walker's label for the table far from the segments
    seeds = np.where(segment_cores(dense, config.core_px), dense, 0)
    seeds[ndimage.distance_transform_edt(dense == 0) > config.reach_px] = background
    if (seeds != 0).all():
        return out
    with warnings.catch_warnings():
        # The exact solve's probabilities stay in [0, 1] up to rounding; skimage warns
        # about any excursion, which cannot change the label it picks.
        warnings.simplefilter("ignore", UserWarning)
        walked = random_walker(
            img[box].astype(np.float64) / 255.0, seeds, beta=config.beta, mode="bf"
        )
    walked = np.asarray(walked)
    # Pixels the walker can reach from no seed (walked <= 0) keep their labels.
    decided = (seeds == 0) & (walked > 0)
    result = np.where(walked == background, 0, walked)
    out[box][decided] = ids[result[decided]]
    return out
