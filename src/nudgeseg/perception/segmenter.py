"""Motion segmentation as a replaceable part of the loop (Sec. II-B).

:class:`MotionSegmenter` is what the loop asks "what did this nudge move?": two frames
and their flow in, a :class:`~nudgeseg.perception.cluster.MotionSegmentation` out. The
default, :class:`DBSCANSegmenter`, is the paper's DBSCAN on Eqs. (2)-(4) with our
additions (camera-motion compensation, halo removal, affine splitting, edge
refinement; each a switch of :class:`~nudgeseg.perception.cluster.ClusterConfig`).

The loop hands a segmenter the crop of the frames, of the flow and of ``valid``
around the pile and the segments (``NudgeSegConfig.roi_margin_px``; the whole frame
with the ``roi`` addition off): a nudge moves the objects of the pile and nothing else.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray

from nudgeseg.perception.checks import MIN_OBJECT_AREA_PX
from nudgeseg.perception.cluster import (
    ClusterConfig,
    MotionSegmentation,
    compensate_camera_motion,
    segment_motion,
)
from nudgeseg.perception.morphology import Box

__all__ = ["MotionSegmenter", "DBSCANSegmenter"]


@runtime_checkable
class MotionSegmenter(Protocol):
    """Anything that segments what moved between two frames."""

    name: str

    def segment(
        self,
        before: NDArray[np.uint8],
        after: NDArray[np.uint8],
        flow: NDArray[np.float32],
        *,
        valid: NDArray[np.bool_] | None = None,
        roi: Box | None = None,
    ) -> MotionSegmentation:
        """Motion clusters of ``before`` -> ``after``, in the ``before`` frame's pixels.

        Parameters
        ----------
        before, after : (H, W) uint8 frames i and j (from the loop: their crop).
        flow : (H, W, 2) float32 flow i -> j, pixels.
        valid : optional (H, W) bool; pixels outside it must not be clustered.
        roi : optional crop of these arrays outside which nothing moved; a segmenter
            may ignore it (the loop, which crops the inputs itself, passes none).

        Returns
        -------
        :class:`MotionSegmentation` of the (H, W) input.
        """
        ...


class DBSCANSegmenter:
    """The paper's flow clustering (:func:`~nudgeseg.perception.cluster.segment_motion`).

    The table-plane homography (``compensate_camera``) is fitted by RANSAC on a sparse
    grid of the input's flow (every ``homography_step`` pixels). From the loop the input
    is the crop around the pile, whose margin of table (``roi_margin_px``) and the
    objects that did not move outvote the few that a nudge moves. Given whole frames
    and a ``roi``, it fits the homography on the whole frame and clusters the crop.
    """

    name = "dbscan"

    def __init__(
        self, config: ClusterConfig | None = None, *, min_area_px: int = MIN_OBJECT_AREA_PX
    ) -> None:
        self.config = config if config is not None else ClusterConfig()
        self.min_area_px = min_area_px  # clusters smaller than this (an object) go

    def segment(
        self,
        before: NDArray[np.uint8],
        after: NDArray[np.uint8],
        flow: NDArray[np.float32],
        *,
        valid: NDArray[np.bool_] | None = None,
        roi: Box | None = None,
    ) -> MotionSegmentation:
        """See :meth:`MotionSegmenter.segment`."""
        cc = self.config
        if roi is None:
            return segment_motion(
                before, after, flow, valid=valid, config=cc, min_area_px=self.min_area_px
            )
        shift = np.eye(3)
        shift[:2, 2] = (roi[1].start, roi[0].start)
        crop_homography = None
        if cc.compensate_camera:
            _, full = compensate_camera_motion(flow, valid=valid, config=cc)
            # The crop's homography: T^-1 H T, T the crop's offset.
            crop_homography = np.linalg.inv(shift) @ full @ shift
        crop = segment_motion(
            before[roi],
            after[roi],
            flow[roi],
            valid=None if valid is None else valid[roi],
            homography=crop_homography,
            config=cc,
            min_area_px=self.min_area_px,
        )
        return _uncrop(crop, roi, before.shape, shift)


def _uncrop(
    crop: MotionSegmentation, roi: Box, shape: tuple[int, ...], shift: NDArray[np.float64]
) -> MotionSegmentation:
    """A crop's segmentation in the whole frame; nothing moved outside the crop."""
    h, w = shape[:2]
    labels = np.zeros((h, w), np.uint16)
    labels[roi] = crop.labels
    moving = np.zeros((h, w), bool)
    moving[roi] = crop.moving
    residual = np.zeros((h, w, 2), np.float32)
    residual[roi] = crop.residual_flow
    # The crop's homography in full-frame pixels: T H T^-1.
    homography = shift @ crop.homography @ np.linalg.inv(shift)
    return MotionSegmentation(labels, moving, residual, homography)
