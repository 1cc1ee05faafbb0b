"""Recovering the flow of objects that moved farther than DIS follows (an addition).

DIS (Kroeger et al., 2016) searches coarse to fine: at the pyramid's coarsest level a
small object is a few pixels across, its patches are mostly the static table around it,
and a motion of more than about half a patch there is not found. A nudge that pushes a
rock 20-40 px in the image (Rocks' camera is 0.32 m from the table, and a rock slides
on after the tool stops), or rolls a can, then gets the table's zero flow or noise over
the object. Measured on the recorded nudges of tuning seeds (Rocks 0-9, one thread,
``ultrafast`` at level 0 on the loop's crops): DIS has 94 % of a moved object's interior
within 1 px of the true flow when the object moved less than 8 px, 57 % at 14-20 px and
21 % beyond 20 px. The same DIS started from the true motion of each object (fitted as
one affine map per object) reaches 79 % and 57 % there: the pyramid, not the matching
at the finest level, loses those motions.

So, where the forward-backward round trip fails over a solid area (the band of
occlusion beside an object moving by a few pixels is thinner than the opening that
tests for it), this module looks for the motion with features instead:

1. ORB keypoints (Rublee et al., 2011; OpenCV's) of the reference frame near the lost
   area and of the moving frame within ``search_px`` of it, matched with Lowe's ratio
   test;
2. the matches whose displacement disagrees with DIS's flow at their start by more than
   ``disagree_px`` are what DIS missed; RANSAC fits a similarity (OpenCV's
   ``estimateAffinePartial2D``) to them, then another to the remaining ones, up to
   ``max_models``, each with at least ``min_inliers`` inliers;
3. each model's region is the convex hull of its inliers grown by ``grow_px``; within
   it, the model replaces DIS's flow wherever it explains the image better (a smaller
   brightness residual, summed over a ``residual_window_px`` square);
4. DIS runs again, forward and backward, started from that flow (the backward call from
   the inverse motions at the places the regions moved to), and the forward-backward
   error of the new pair is the new rho.

It is not in the paper, whose flow is a network trained on the simulator's motions.
Where nothing is lost, or no model is found, the result is DIS's, bit for bit.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from nudgeseg.perception.flow import warp_by_flow
from nudgeseg.perception.morphology import bounding_box, disk, open_mask

__all__ = ["LargeMotionConfig", "initial_flows"]


@dataclass(frozen=True)
class LargeMotionConfig:
    """Knobs of the large-motion recovery (module docstring)."""

    lost_rho_px: float = 2.0  # round-trip error above which a pixel's flow is lost, px
    # A pixel's flow is also lost where the moving frame, warped back by it, differs from
    # the reference by more than this mean grey level over the residual window (None:
    # the round trip only). Both directions of DIS can agree on the table's zero motion
    # over an object that moved far; the image then does not match there.
    lost_residual: float | None = 30.0
    # Lost pixels count only as a solid area: an opening of this radius removes the
    # occlusion bands beside objects that moved less than about twice it.
    open_radius_px: int = 5
    min_lost_px: int = 300  # least solid lost area that starts a search, px
    near_px: int = 7  # reference keypoints are taken within this of the lost area, px
    search_px: int = 40  # moving-frame keypoints within this of it, px
    features: int = 2000  # ORB keypoints per frame, at most
    fast_threshold: int = 10  # ORB's FAST threshold (OpenCV's default: 20)
    ratio: float = 0.8  # Lowe's ratio test on the two best matches
    disagree_px: float = 3.0  # a match DIS missed: its displacement differs by more, px
    ransac_px: float = 2.0  # RANSAC inlier threshold of a model, px
    min_inliers: int = 6  # fewest inliers of a model
    max_models: int = 4  # most moving bodies recovered in one pair of frames
    grow_px: int = 10  # a model's region: its inliers' convex hull grown by this, px
    residual_window_px: int = 7  # brightness residuals are compared summed over this square

    def __post_init__(self) -> None:
        for name in (
            "open_radius_px",
            "min_lost_px",
            "near_px",
            "search_px",
            "grow_px",
        ):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        for name in ("features", "fast_threshold", "max_models", "residual_window_px"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.min_inliers < 3:
            raise ValueError(f"min_inliers must be >= 3, got {self.min_inliers}")
        if not 0.0 < self.ratio <= 1.0:
            raise ValueError(f"ratio must be in (0, 1], got {self.ratio}")
        for name in ("lost_rho_px", "disagree_px", "ransac_px"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be > 0, got {value}")


def initial_flows(
    reference: NDArray[np.uint8],
    moving: NDArray[np.uint8],
    forward: NDArray[np.float32],
    backward: NDArray[np.float32],
    rho: NDArray[np.float32],
    config: LargeMotionConfig = LargeMotionConfig(),
) -> tuple[NDArray[np.float32], NDArray[np.float32]] | None:
    """Forward and backward flows to start DIS from again, or None (nothing to recover).

    Parameters
    ----------
    reference, moving : (H, W) uint8 frames i and j.
    forward, backward : (H, W, 2) float32 DIS flows i -> j and j -> i.
    rho : (H, W) float32 their forward-backward error (unblurred), px.
    config : the knobs.

    Returns
    -------
    ``(forward_init, backward_init)``, (H, W, 2) float32 copies of ``forward`` and
    ``backward`` with the recovered motions written in, or None where no solid area is
    lost or no motion model is found.
    """
    c = config
    lost = (rho > c.lost_rho_px).view(np.uint8)
    if c.lost_residual is not None:
        window = c.residual_window_px**2
        lost = lost | (_residual(reference, moving, forward, c) > c.lost_residual * window).view(
            np.uint8
        )
    lost = open_mask(lost, c.open_radius_px)
    if int(np.count_nonzero(lost)) < c.min_lost_px:
        return None
    p0, p1 = _matches(reference, moving, lost, c)
    if len(p0) < c.min_inliers:
        return None
    h, w = reference.shape
    u = np.clip(np.rint(p0[:, 0]).astype(np.intp), 0, w - 1)
    v = np.clip(np.rint(p0[:, 1]).astype(np.intp), 0, h - 1)
    missed = np.hypot(*(forward[v, u] - (p1 - p0)).T) > c.disagree_px
    p0, p1 = p0[missed], p1[missed]
    fwd, bwd = forward.copy(), backward.copy()
    found = False
    for _ in range(c.max_models):
        if len(p0) < c.min_inliers:
            break
        model, inliers = cv2.estimateAffinePartial2D(
            p0, p1, method=cv2.RANSAC, ransacReprojThreshold=c.ransac_px
        )
        if model is None or inliers is None or not np.all(np.isfinite(model)):
            break
        keep = inliers.ravel().astype(bool)
        if int(np.count_nonzero(keep)) < c.min_inliers:
            break
        found |= _write_model(reference, moving, fwd, bwd, model, p0[keep], c)
        p0, p1 = p0[~keep], p1[~keep]
    return (fwd, bwd) if found else None


def _matches(
    reference: NDArray[np.uint8],
    moving: NDArray[np.uint8],
    lost: NDArray[np.uint8],
    c: LargeMotionConfig,
) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    """ORB matches (start points in ``reference``, end points in ``moving``), (N, 2)
    float32 each, that pass the ratio test."""
    none = np.zeros((0, 2), np.float32)
    near = cv2.dilate(lost, _square(c.near_px))
    around = cv2.dilate(lost, _square(c.search_px))
    # ORB builds its pyramid over the whole image whatever the mask: detect in the box
    # of the searched area only.
    box = bounding_box(around > 0)
    assert box is not None  # the caller found lost pixels
    orb = cv2.ORB.create(nfeatures=c.features, fastThreshold=c.fast_threshold)
    k0, d0 = orb.detectAndCompute(reference[box], near[box])
    k1, d1 = orb.detectAndCompute(moving[box], around[box])
    if d0 is None or d1 is None or len(k0) < 2 or len(k1) < 2:
        return none, none
    pairs = cv2.BFMatcher(cv2.NORM_HAMMING).knnMatch(d0, d1, k=2)
    good = [p[0] for p in pairs if len(p) == 2 and p[0].distance < c.ratio * p[1].distance]
    if not good:
        return none, none
    offset = np.array([box[1].start, box[0].start], np.float32)
    p0 = np.array([k0[m.queryIdx].pt for m in good], np.float32) + offset
    p1 = np.array([k1[m.trainIdx].pt for m in good], np.float32) + offset
    return p0, p1


def _write_model(
    reference: NDArray[np.uint8],
    moving: NDArray[np.uint8],
    fwd: NDArray[np.float32],
    bwd: NDArray[np.float32],
    model: NDArray[np.float64],
    inliers: NDArray[np.float32],
    c: LargeMotionConfig,
) -> bool:
    """Write ``model`` (a (2, 3) map of reference points to moving points) into ``fwd``
    where it explains the image better than ``fwd`` does, inside its inliers' grown hull,
    and its inverse into ``bwd`` where those pixels went; whether any pixel was taken."""
    h, w = reference.shape
    region = np.zeros((h, w), np.uint8)
    cv2.fillConvexPoly(region, cv2.convexHull(np.rint(inliers).astype(np.int32)), 1)
    if c.grow_px > 0:
        region = np.asarray(cv2.dilate(region, disk(c.grow_px)), np.uint8)
    candidate = fwd.copy()
    candidate[region.astype(bool)] = _affine_flow(model, region)
    better = region.astype(bool) & (
        _residual(reference, moving, candidate, c) < _residual(reference, moving, fwd, c)
    )
    if not better.any():
        return False
    fwd[better] = candidate[better]
    # The same pixels in the moving frame, and the inverse motion there.
    moved = cv2.warpAffine(better.view(np.uint8), model, (w, h), flags=cv2.INTER_NEAREST) > 0
    bwd[moved] = _affine_flow(np.asarray(cv2.invertAffineTransform(model), np.float64), moved)
    return True


def _residual(
    reference: NDArray[np.uint8],
    moving: NDArray[np.uint8],
    flow: NDArray[np.float32],
    c: LargeMotionConfig,
) -> NDArray[np.int32]:
    """The brightness residual |I_j(x + f(x)) - I_i(x)| summed over a square window (the
    image's edge replicated), in integers: exact, whatever the buffers' alignment."""
    warped = warp_by_flow(moving, flow)
    k = c.residual_window_px
    lo, hi = k // 2, k - k // 2 - 1
    r = cv2.copyMakeBorder(cv2.absdiff(warped, reference), lo, hi, lo, hi, cv2.BORDER_REPLICATE)
    s = cv2.integral(r)  # (h + k + 1, w + k + 1) int32 sums of r above and left
    return np.asarray(s[k:, k:] - s[:-k, k:] - s[k:, :-k] + s[:-k, :-k], np.int32)


def _affine_flow(
    model: NDArray[np.float64], mask: NDArray[np.bool_] | NDArray[np.uint8]
) -> NDArray[np.float32]:
    """The flow ``model @ [u, v, 1] - (u, v)`` of the (2, 3) point map at the pixels of
    ``mask``, in ``np.nonzero`` order, (N, 2) float32."""
    vs, us = np.nonzero(mask)
    pts = np.column_stack([us, vs]).astype(np.float64)
    return (pts @ model[:, :2].T + model[:, 2] - pts).astype(np.float32)


def _square(radius: int) -> NDArray[np.uint8]:
    return np.ones((2 * radius + 1, 2 * radius + 1), np.uint8)
