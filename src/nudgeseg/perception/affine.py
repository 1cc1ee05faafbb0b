"""Affine motion of image points, fitted to flow samples.

One type, :class:`AffineMotion`, for every affine motion the perception modules fit: the
rigid-part motion of a cluster (split and refinement, :mod:`~nudgeseg.perception.cluster`)
and a segment's motion in a nudge (:mod:`~nudgeseg.perception.masks`). Points are
``(u, v)`` pixels, flow ``(dx, dy)`` pixels, as everywhere in the package.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
from numpy.typing import NDArray

__all__ = ["MIN_SAMPLES", "AffineMotion"]

#: Fewest samples either fit accepts. Three points determine an affine map; twice that
#: leaves the fit some redundancy against a bad sample.
MIN_SAMPLES = 6

# Trimming of the least-squares fit: samples whose residual exceeds TRIM_FACTOR times
# the median residual (but at least TRIM_FLOOR_PX) are dropped for the second pass. The
# floor keeps the inliers of a near-perfect fit, whose median residual is ~0.
_TRIM_FACTOR = 2.5
_TRIM_FLOOR_PX = 0.5

# cv2.estimateAffine2D's RANSAC: iterations and confidence of its adaptive stop.
_RANSAC_MAX_ITERS = 500
_RANSAC_CONFIDENCE = 0.99


@dataclass(frozen=True, eq=False)
class AffineMotion:
    """An affine motion ``x -> x + flow(x)`` of image points ``x = (u, v)``.

    It is stored in the form its fit produced, so that predictions repeat the fit's own
    arithmetic (converting one form into the other changes the last bits, and the
    thresholds downstream see them):

    - :meth:`fit` (least squares): ``flow(x) = [x - origin, 1] @ flow_coef``, centred on
      the samples' mean for conditioning; ``point_matrix`` is None.
    - :meth:`fit_ransac` (``cv2.estimateAffine2D``): the moved point
      ``x' = point_matrix @ [x, 1]``; ``flow_coef`` is None and ``origin`` is 0.
    """

    point_matrix: NDArray[np.float64] | None = None  # (2, 3) x' = point_matrix @ [u, v, 1]
    flow_coef: NDArray[np.float64] | None = None  # (3, 2) flow = [x - origin, 1] @ flow_coef
    # (2,) (u0, v0) centring of flow_coef, pixels
    origin: NDArray[np.float64] = field(default_factory=lambda: np.zeros(2))

    @classmethod
    def fit(cls, points: NDArray[np.float64], flow: NDArray[np.float64]) -> AffineMotion:
        """Least-squares affine flow with one trimming pass.

        The rims of a segment carry flow smeared from its neighbours, which a plain
        least-squares fit would follow; one pass drops the samples far off the first fit.

        Parameters
        ----------
        points : (N, 2) float64 sample positions (u, v), pixels.
        flow : (N, 2) float64 flow (dx, dy) at the samples, pixels.
        """
        origin = points.mean(axis=0)
        x = np.column_stack([points - origin, np.ones(len(points))])
        model = np.linalg.lstsq(x, flow, rcond=None)[0]
        r = np.linalg.norm(x @ model - flow, axis=1)
        keep = r <= max(_TRIM_FACTOR * float(np.median(r)), _TRIM_FLOOR_PX)
        if np.count_nonzero(keep) >= MIN_SAMPLES:
            model = np.linalg.lstsq(x[keep], flow[keep], rcond=None)[0]
        return cls(flow_coef=np.asarray(model, np.float64), origin=origin)

    @classmethod
    def fit_ransac(
        cls, src: NDArray[np.float32], dst: NDArray[np.float32], *, threshold_px: float
    ) -> tuple[AffineMotion | None, NDArray[np.bool_]]:
        """RANSAC affine map of ``src`` onto ``dst`` (``cv2.estimateAffine2D``).

        Parameters
        ----------
        src : (N, 2) float32 points (u, v) in the first frame, pixels.
        dst : (N, 2) float32 the same points in the second frame (``src + flow``).
        threshold_px : RANSAC reprojection (inlier) threshold, pixels.

        Returns
        -------
        motion : the fit, or None with fewer than :data:`MIN_SAMPLES` points or no fit.
        inliers : (N,) bool, RANSAC's inliers (all False without a fit).
        """
        none = np.zeros(len(src), bool)
        if len(src) < MIN_SAMPLES:
            return None, none
        model, inliers = cv2.estimateAffine2D(
            src,
            dst,
            method=cv2.RANSAC,
            ransacReprojThreshold=threshold_px,
            maxIters=_RANSAC_MAX_ITERS,
            confidence=_RANSAC_CONFIDENCE,
        )
        if model is None or inliers is None or not np.all(np.isfinite(model)):
            return None, none
        return cls(point_matrix=np.asarray(model, np.float64)), inliers.ravel().astype(bool)

    def matrix(self) -> NDArray[np.float64]:
        """The (2, 3) point matrix ``x' = A @ [u, v, 1]`` (e.g. for ``cv2.warpAffine``)."""
        if self.point_matrix is not None:
            return self.point_matrix
        assert self.flow_coef is not None
        linear = self.flow_coef[:2].T + np.eye(2)
        return np.column_stack([linear, self.flow_coef[2] - self.flow_coef[:2].T @ self.origin])

    def flow_at(self, points: NDArray[np.floating]) -> NDArray[np.float64]:
        """Flow (dx, dy) predicted at ``points`` (N, 2) (u, v), (N, 2) float64 pixels."""
        if self.flow_coef is not None:
            x = np.column_stack([points - self.origin, np.ones(len(points))])
            return np.asarray(x @ self.flow_coef, np.float64)
        ph = np.column_stack([points, np.ones(len(points))])
        return np.asarray(ph @ self.matrix().T - points, np.float64)

    def gap_at(self, other: AffineMotion, points: NDArray[np.floating]) -> NDArray[np.float64]:
        """How far the two motions move each of ``points`` apart, (N,) float64 pixels."""
        if self.point_matrix is not None and other.point_matrix is not None:
            ph = np.column_stack([points, np.ones(len(points))])
            diff = ph @ (self.point_matrix - other.point_matrix).T
        else:
            diff = self.flow_at(points) - other.flow_at(points)
        return np.asarray(np.linalg.norm(diff, axis=1), np.float64)
