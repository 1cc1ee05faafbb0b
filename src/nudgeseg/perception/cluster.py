"""Segment what a nudge moved by clustering optical flow (Sec. II-B, Eqs. 2-4).

Stages, each usable on its own:

1. :func:`compensate_camera_motion` removes the camera's own motion. The table is a
   plane, so between two frames its image moves by a homography; the residual flow is
   the motion of the objects relative to the table.
2. :func:`motion_mask` decides which pixels moved. Dense flow is smooth across motion
   boundaries, so a pushed object's flow bleeds onto a halo of static table around it;
   the two images themselves say where the boundary is (see the function).
3. :func:`cluster_flow` runs DBSCAN on the moving pixels with exactly the paper's three
   pairwise criteria, on a subsampled grid, and brings the labels back to full
   resolution.
4. :func:`refine_segments` moves each segment's edge onto the object's edge by letting
   the segment's rigid motion and the table's motion compete for the pixels near it.

:func:`segment_motion` chains them. Labels are uint16, 0 = background (static or
unclustered), 1..K = segments ordered by decreasing area; DBSCAN's -1 noise never leaves
this module.
"""

from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
import scipy.sparse as sp
import sklearn
from numpy.typing import NDArray
from sklearn.cluster import DBSCAN

from nudgeseg.perception.affine import MIN_SAMPLES, AffineMotion
from nudgeseg.perception.checks import (
    MIN_OBJECT_AREA_PX,
    check_flow,
    check_image,
    check_labels,
    check_mask,
)
from nudgeseg.perception.flow import flow_magnitude, warp_by_flow
from nudgeseg.perception.morphology import (
    disk,
    fill_holes,
    isin_labels,
    open_mask,
    segment_windows,
)

__all__ = [
    "ClusterConfig",
    "MotionSegmentation",
    "compensate_camera_motion",
    "homography_flow",
    "motion_mask",
    "neighbour_graph",
    "cluster_flow",
    "refine_segments",
    "segment_motion",
]


@dataclass(frozen=True)
class ClusterConfig:
    """Settings of flow clustering (Sec. II-B). Pixel units are full-resolution pixels."""

    tau_d: float = 8.5  # τ_d, Eq. (2): points closer than this are neighbours, pixels
    tau_m: float = 1.0  # τ_M, Eq. (3): max flow-magnitude difference of neighbours, pixels
    # Addition (not in the paper; 0 = Eq. (3) as printed): neighbours may differ in flow
    # magnitude by τ_M + tau_m_rel * (the larger of their magnitudes). A rolling or
    # turning object's flow changes across it in proportion to its speed; a fixed τ_M
    # cuts a fast-moving one into pieces below the smallest object, and nothing of it
    # becomes a segment. Off by default: at 0.1 (tuning seeds 0-29, IoU) ycb-more rose
    # 0.403 -> 0.420 and YCB 0.671 -> 0.678, but Rocks fell 0.772 -> 0.754 and GrassMoss
    # 0.740 -> 0.730 (neighbours pushed at similar speeds joined).
    tau_m_rel: float = 0.0
    # Addition (not in the paper; None = off): the moving pixels that DBSCAN left in no
    # cluster of an object's size are clustered once more, by the same Eqs. (2)-(4) and
    # min_samples, on a lattice of this stride (see _cluster_moving). Clusters of the
    # first pass stay as they are; with second_pass_isolated, a second-pass cluster that
    # comes within 2 px of one of them is dropped (most often a rim or a face of the
    # object that cluster moved, which as a segment of its own would cut it in two).
    second_pass_grid_step: int | None = 2
    second_pass_isolated: bool = True
    tau_a: float = 0.35  # τ_A, Eq. (4): max circular flow-angle difference of neighbours, rad
    min_samples: int = 8  # DBSCAN core-point neighbourhood size, the point itself included
    grid_step: int = 4  # subsampling stride of the clustered grid, pixels
    min_motion_px: float = 1.0  # residual flow magnitude below which a pixel is static, pixels
    compensate_camera: bool = True  # remove the table-plane homography before clustering
    homography_step: int = 12  # stride of the flow correspondences fed to RANSAC, pixels
    ransac_threshold_px: float = 1.0  # RANSAC reprojection threshold for the homography, pixels
    min_inlier_fraction: float = 0.3  # below this, the homography is rejected (identity used)
    identity_tol_px: float = 0.05  # a homography moving no image corner further is the identity
    halo_removal: bool = True  # photometric tests that keep masks on the objects' edges
    # Radius r of the (2r + 1)-pixel square over which photometric errors are averaged,
    # pixels. Evidence is spread over the square (see _window_evidence), so it also sets
    # how far masks overreach an object's edge; side 5 px against 7 px (r = 2 against 3):
    # mean IoU 0.745 against 0.719 on the rocks (20 tuning scenes, DIS).
    patch_radius_px: int = 2
    photometric_ratio: float = 1.5  # evidence iff e_background > ratio * e_motion + margin
    photometric_margin: float = 3.0  # grey levels of slack for sensor and interpolation noise
    # A motion explains a pixel only if its error is also below inlier_factor times the
    # median error of the pixels it explains (its own noise level), see _window_evidence.
    inlier_factor: float = 2.0
    open_radius_px: int = 1  # disk opening the motion masks against isolated pixels (0 = off)
    fill_holes: bool = True  # fill holes of the motion masks (untextured object interiors)
    refine_band_px: int = 12  # how far refinement may move a segment's edge, pixels (0 = off)
    texture_floor: float = 4.0  # both errors below this = no photometric evidence, grey levels
    # Not in the paper, off by default: refinement fits a second affine motion to the
    # samples of a segment that its first motion misses, and a pixel of the segment stays
    # if either motion explains it (see _refine). A rock that tilts under the tool moves
    # a face a few pixels more or less than the rest; the first motion's 1 px inliers miss
    # it and refinement cuts it off. Tuning seeds, mean IoU without -> with: rocks 0-29
    # 0.732 -> 0.734 (DR75 68.1 -> 71.5 %), 30-69 0.737 -> 0.741; grassmoss 0-29 0.747 ->
    # 0.748, 30-69 0.763 -> 0.770; ycb 0-29 0.677 -> 0.692, 30-69 0.646 -> 0.656; but
    # ycb-attached 0-29 0.714 -> 0.698 (merged 7.9 -> 10.6 %), and on the evaluation
    # trials ycb and ycb-attached fell by 0.05 (docs/issue10.md, "A second motion in the edge
    # refinement"): within a segment the part the first motion misses is as often a
    # neighbour the cluster bled onto, which the second motion then keeps.
    refine_second_motion: bool = False
    # Splitting a cluster that holds several affine motions, see _split_by_affine.
    max_motions: int = 3  # most affine motions one cluster is split into (1 = off)
    affine_inlier_px: float = 1.0  # RANSAC inlier threshold of a cluster's affine motion, px
    split_fraction: float = 0.2  # a cluster with more outliers than this is split further
    split_gap_px: float = 2.0  # a further motion must differ from the others by this, px
    # Radius of the median filter that smooths the choice of motion per pixel, so that a
    # band of blended flow splits at its middle, pixels (0 = off).
    split_smooth_radius_px: int = 2
    # Not in the paper: each connected piece of a final segment becomes a segment of its
    # own (see _split_disconnected); False keeps a segment's pieces one segment.
    split_disconnected: bool = True

    def __post_init__(self) -> None:
        if not self.grid_step >= 1:
            raise ValueError(f"grid_step must be >= 1, got {self.grid_step}")
        if not self.tau_d > self.grid_step:
            raise ValueError(
                f"tau_d must exceed grid_step so grid points have neighbours, got "
                f"tau_d={self.tau_d}, grid_step={self.grid_step}"
            )
        for name in (
            "tau_m",
            "tau_m_rel",
            "tau_a",
            "min_motion_px",
            "photometric_margin",
            "texture_floor",
            "identity_tol_px",
        ):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        step = self.second_pass_grid_step
        if step is not None and not (step >= 1 and self.tau_d > step):
            raise ValueError(
                f"second_pass_grid_step must be None or >= 1 and below tau_d={self.tau_d}, "
                f"got {step}"
            )
        for name in ("min_samples", "homography_step"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        for name in (
            "open_radius_px",
            "refine_band_px",
            "patch_radius_px",
            "split_smooth_radius_px",
        ):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if not self.ransac_threshold_px > 0:
            raise ValueError(f"ransac_threshold_px must be > 0, got {self.ransac_threshold_px}")
        if not 0 <= self.min_inlier_fraction <= 1:
            raise ValueError(
                f"min_inlier_fraction must be in [0, 1], got {self.min_inlier_fraction}"
            )
        if not self.photometric_ratio >= 1:
            raise ValueError(f"photometric_ratio must be >= 1, got {self.photometric_ratio}")
        if not self.inlier_factor >= 1:
            raise ValueError(f"inlier_factor must be >= 1, got {self.inlier_factor}")


@dataclass(frozen=True)
class MotionSegmentation:
    """What one nudge moved, in the reference frame's pixels."""

    labels: NDArray[np.uint16]  # (H, W) 0 = background, 1..K segments by decreasing area
    moving: NDArray[np.bool_]  # (H, W) pixel-level motion mask that seeded the clustering
    residual_flow: NDArray[np.float32]  # (H, W, 2) flow minus the table homography's, pixels
    homography: NDArray[np.float64]  # (3, 3) table-plane homography reference -> moving


# --------------------------------------------------------------------------- camera motion


@functools.lru_cache(maxsize=4)
def _pixel_points(h: int, w: int) -> NDArray[np.float32]:
    """Read-only (H, W, 2) float32 array of pixel coordinates (u, v)."""
    xs, ys = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    pts = np.dstack([xs, ys])
    pts.setflags(write=False)
    return pts


def homography_flow(homography: NDArray[np.float64], shape: tuple[int, int]) -> NDArray[np.float32]:
    """Flow induced by a homography: ``H x - x`` for every pixel ``x``.

    Parameters
    ----------
    homography : (3, 3) mapping reference pixels (u, v, 1) to moving-frame pixels.
    shape : (H, W) of the flow to return.

    Returns
    -------
    (H, W, 2) float32 flow, pixels.
    """
    pts = _pixel_points(*shape)
    moved = cv2.perspectiveTransform(pts, np.asarray(homography, dtype=np.float64))
    return np.subtract(moved, pts, dtype=np.float32)


def _is_identity(homography: NDArray[np.float64], shape: tuple[int, int], tol: float) -> bool:
    """Whether ``homography`` moves every image corner by at most ``tol`` pixels."""
    h, w = shape
    corners = np.array([[[0, 0]], [[w - 1, 0]], [[0, h - 1]], [[w - 1, h - 1]]], np.float64)
    moved = cv2.perspectiveTransform(corners, homography)
    return bool(np.abs(moved - corners).max() <= tol)


# cv2.findHomography's RANSAC: iterations and confidence of its adaptive stop.
_HOMOGRAPHY_MAX_ITERS = 2000
_HOMOGRAPHY_CONFIDENCE = 0.995
# Fewest correspondences worth a homography fit (four determine one).
_HOMOGRAPHY_MIN_POINTS = 8


def _fit_table_homography(
    flow: NDArray[np.float32], valid: NDArray[np.bool_] | None, config: ClusterConfig
) -> NDArray[np.float64]:
    """RANSAC homography of the flow's dominant plane, or the identity (see
    :func:`compensate_camera_motion`)."""
    h, w = flow.shape[:2]
    step = config.homography_step
    off = step // 2
    ys, xs = np.mgrid[off:h:step, off:w:step]
    if valid is not None:
        keep = valid[ys, xs]
        ys, xs = ys[keep], xs[keep]
    else:
        ys, xs = ys.ravel(), xs.ravel()
    if len(xs) < _HOMOGRAPHY_MIN_POINTS:
        return np.eye(3)
    src = np.stack([xs, ys], axis=1).astype(np.float32)
    dst = src + flow[ys, xs]
    fitted, inliers = cv2.findHomography(
        src,
        dst,
        cv2.RANSAC,
        config.ransac_threshold_px,
        maxIters=_HOMOGRAPHY_MAX_ITERS,
        confidence=_HOMOGRAPHY_CONFIDENCE,
    )
    if fitted is None or inliers is None or not np.all(np.isfinite(fitted)):
        return np.eye(3)
    if inliers.mean() < config.min_inlier_fraction or abs(fitted[2, 2]) < 1e-12:
        return np.eye(3)
    return np.asarray(fitted / fitted[2, 2], dtype=np.float64)


def _compensate(
    flow: NDArray[np.float32], valid: NDArray[np.bool_] | None, config: ClusterConfig
) -> tuple[NDArray[np.float32], NDArray[np.float64]]:
    """:func:`compensate_camera_motion` without the checks; returns ``flow`` itself
    (no copy) when the homography is the identity."""
    homography = _fit_table_homography(flow, valid, config)
    if _is_identity(homography, flow.shape[:2], config.identity_tol_px):
        return flow, np.eye(3)
    return flow - homography_flow(homography, flow.shape[:2]), homography


def compensate_camera_motion(
    flow: NDArray[np.float32],
    *,
    valid: NDArray[np.bool_] | None = None,
    config: ClusterConfig = ClusterConfig(),
    step: int | None = None,
    ransac_threshold_px: float | None = None,
    min_inlier_fraction: float | None = None,
    identity_tol_px: float | None = None,
) -> tuple[NDArray[np.float32], NDArray[np.float64]]:
    """Subtract the table plane's homography from a flow field.

    The table is planar (Sec. I-A), so while the camera drifts the table's image moves by
    a homography ``H``. ``H`` is fitted by RANSAC (``cv2.findHomography``) to the
    correspondences ``x -> x + flow(x)`` on a grid of stride ``homography_step``; the table is the
    dominant plane in view, so its motion wins the consensus and moving objects are
    outliers. When the camera is still, the table's flow is zero and ``H`` is the
    identity up to noise; a fit that moves no image corner by more than
    ``identity_tol_px`` is snapped to the identity, so object-motion flow passes
    unchanged. If fewer than ``min_inlier_fraction`` of the correspondences are
    inliers, no plane dominates and the identity is used (nothing is subtracted).

    Parameters
    ----------
    flow : (H, W, 2) float32, (dx, dy) pixels, reference -> moving.
    valid : optional (H, W) bool; only these pixels are used for the fit.
    config : ``homography_step`` (grid stride of the correspondences, pixels),
        ``ransac_threshold_px``, ``min_inlier_fraction`` and ``identity_tol_px``; see
        :class:`ClusterConfig`.
    step, ransac_threshold_px, min_inlier_fraction, identity_tol_px : optional
        overrides of ``config.homography_step`` and the fields of the same names (the
        older way to call this function).

    Returns
    -------
    residual_flow : (H, W, 2) float32, ``flow - (H x - x)``, pixels.
    homography : (3, 3) float64 ``H`` mapping reference pixels (u, v, 1) to moving ones.
    """
    flow = check_flow("flow", flow)
    if valid is not None:
        valid = check_mask("valid", valid, flow.shape[:2])
    if step is not None and step < 1:
        raise ValueError(f"step must be >= 1, got {step}")
    overrides: dict[str, Any] = {
        "homography_step": step,
        "ransac_threshold_px": ransac_threshold_px,
        "min_inlier_fraction": min_inlier_fraction,
        "identity_tol_px": identity_tol_px,
    }
    given = {k: v for k, v in overrides.items() if v is not None}
    if given:
        config = dataclasses.replace(config, **given)
    residual, homography = _compensate(flow, valid, config)
    return (flow.copy() if residual is flow else residual), homography


# --------------------------------------------------------------------------- photometry


def _abs_error(warped: NDArray[np.uint8], reference: NDArray[np.uint8]) -> NDArray[np.uint8]:
    return np.asarray(cv2.absdiff(warped, reference), dtype=np.uint8)


def _box(err: NDArray[np.uint8], radius_px: int) -> NDArray[np.float32]:
    """Mean of ``err`` over the (2r + 1)-pixel square around each pixel, float32."""
    side = 2 * radius_px + 1
    out = cv2.boxFilter(err, cv2.CV_32F, (side, side), borderType=cv2.BORDER_REFLECT)
    return np.asarray(out, dtype=np.float32)


def _window_evidence(
    err_bg: NDArray[np.uint8],
    err_k: NDArray[np.uint8],
    e_bg: NDArray[np.float32],
    e_k: NDArray[np.float32],
    config: ClusterConfig,
) -> NDArray[np.bool_]:
    """Pixels with clear photometric evidence for a motion hypothesis over the table's.

    ``err_*`` are per-pixel absolute errors (grey levels) of the background and the
    motion hypothesis, ``e_*`` their box averages over ``patch_radius_px``. A window passes if
    ``e_bg > photometric_ratio * e_k + photometric_margin`` (the motion explains it much
    better) and ``e_k`` is below ``inlier_factor`` times the median ``e_k`` of passing
    windows: where both hypotheses are wrong (table that the object covers in frame j)
    the ratio test can pass by chance, but a right hypothesis also has a small error.

    A window centred near the object's edge straddles it and mixes both hypotheses'
    errors, so its test fails; a pixel is therefore accepted when *any* window containing
    it passes (a dilation of the window decisions by the window radius, as in
    shiftable-window stereo), unless its own error contradicts the hypothesis by more
    than the margin. That veto stops the dilation on the table just outside the edge.
    """
    passes = e_bg > config.photometric_ratio * e_k + config.photometric_margin
    sub = passes[::2, ::2]
    if sub.any():
        level = max(
            config.photometric_margin,
            config.inlier_factor * float(np.median(e_k[::2, ::2][sub])),
        )
        passes &= e_k < level
    accepted = passes.view(np.uint8)
    if config.patch_radius_px > 0:
        side = 2 * config.patch_radius_px + 1
        square = np.ones((side, side), np.uint8)
        accepted = np.asarray(cv2.dilate(accepted, square), dtype=np.uint8)
    margin = int(np.ceil(config.photometric_margin))
    veto = err_k > cv2.add(err_bg, np.full_like(err_bg, min(margin, 255)))
    return accepted.astype(bool) & ~veto


def _open_and_fill(mask: NDArray[np.uint8], config: ClusterConfig) -> NDArray[np.uint8]:
    """A 0/1 motion mask opened by ``open_radius_px`` and, with ``fill_holes``, filled."""
    mask = open_mask(mask, config.open_radius_px)
    return fill_holes(mask).view(np.uint8) if config.fill_holes else mask


def _target_inside(flow: NDArray[np.float32]) -> NDArray[np.bool_]:
    """Whether ``x + flow(x)`` lies inside the image, for every pixel."""
    h, w = flow.shape[:2]
    inside = np.ones((h, w), bool)
    # Pixels farther from the border than the largest displacement always land inside,
    # so only border strips of that width need the test.
    reach = int(np.ceil(float(np.abs(flow).max()))) + 1
    if 2 * reach >= min(h, w):
        pts = _pixel_points(h, w) + flow
        return _inside(pts, h, w)
    pts = _pixel_points(h, w)
    for sl in (
        np.s_[:reach, :],
        np.s_[h - reach :, :],
        np.s_[reach : h - reach, :reach],
        np.s_[reach : h - reach, w - reach :],
    ):
        inside[sl] = _inside(pts[sl] + flow[sl], h, w)
    return inside


def _inside(points: NDArray[np.float32], h: int, w: int) -> NDArray[np.bool_]:
    u, v = points[..., 0], points[..., 1]
    return (u >= 0) & (u <= w - 1) & (v >= 0) & (v <= h - 1)


def _magnitude_at_least(flow: NDArray[np.float32], threshold: float) -> NDArray[np.bool_]:
    return flow_magnitude(flow) >= threshold


def _background_error(
    ref: NDArray[np.uint8],
    mov: NDArray[np.uint8],
    background_flow: NDArray[np.float32] | None,
    patch_radius_px: int,
) -> tuple[NDArray[np.uint8], NDArray[np.float32]]:
    """Per-pixel and box-averaged error of the table's motion hypothesis."""
    warped = mov if background_flow is None else warp_by_flow(mov, background_flow)
    err = _abs_error(warped, ref)
    return err, _box(err, patch_radius_px)


def _motion_mask(
    ref: NDArray[np.uint8],
    mov: NDArray[np.uint8],
    flow: NDArray[np.float32],
    residual: NDArray[np.float32],
    background: tuple[NDArray[np.uint8], NDArray[np.float32]] | None,
    valid: NDArray[np.bool_] | None,
    config: ClusterConfig,
) -> NDArray[np.bool_]:
    moving = _magnitude_at_least(residual, config.min_motion_px)
    moving &= _target_inside(flow)
    if config.halo_removal and background is not None:
        err_bg, e_bg = background
        err_flow = _abs_error(warp_by_flow(mov, flow), ref)
        e_flow = _box(err_flow, config.patch_radius_px)
        evidence = _window_evidence(err_bg, err_flow, e_bg, e_flow, config)
        moving &= _open_and_fill(evidence.view(np.uint8), config).view(bool)
    if valid is not None:
        moving &= valid
    return moving


def motion_mask(
    reference_image: NDArray[np.uint8],
    moving_image: NDArray[np.uint8],
    flow: NDArray[np.float32],
    *,
    background_flow: NDArray[np.float32] | None = None,
    valid: NDArray[np.bool_] | None = None,
    config: ClusterConfig = ClusterConfig(),
) -> NDArray[np.bool_]:
    """Pixels of the reference frame that moved relative to the table.

    A pixel is moving if all hold:

    - its residual motion ``|| flow - background_flow ||`` is at least ``min_motion_px``;
    - ``x + flow(x)`` lies inside the moving image (otherwise nothing can be checked);
    - with ``halo_removal``: the flow explains the two images clearly better than the
      table's motion does. With per-pixel errors ``|I_j(x + f_bg(x)) - I_i(x)|``
      (``f_bg`` = the table's flow, zero for a still camera) and
      ``|I_j(x + f(x)) - I_i(x)|``, averaged over ``patch_radius_px`` windows, the test of
      :func:`_window_evidence` must pass.

    Why the photometric test removes the halo: on the table just outside a pushed object
    the dense flow is smeared towards the object's motion, but the table did not move,
    so the table hypothesis has noise-level error there and the test fails. Table that
    the object covers in frame j has no correspondence, so neither hypothesis explains
    it and the test fails too. On the textured object the table hypothesis is wrong and
    the flow right. Untextured object interiors (both errors at noise level) are
    recovered by filling the holes of the mask (``fill_holes``), which needs the object's
    textured rim to move. A small opening (``open_radius_px``) removes isolated pixels where
    texture repeats by chance. Where DIS smears the flow inside the object's rim, this
    mask is too small; :func:`refine_segments` recovers the rim.

    Parameters
    ----------
    reference_image : (H, W) uint8, frame i.
    moving_image : (H, W) uint8, frame j.
    flow : (H, W, 2) float32 flow i -> j, pixels.
    background_flow : optional (H, W, 2) float32 flow of the table (e.g. from
        :func:`homography_flow`); zero if omitted.
    valid : optional (H, W) bool of pixels allowed to be moving (e.g. rho below a bound).
    config : thresholds; see :class:`ClusterConfig`.

    Returns
    -------
    (H, W) bool mask in the reference frame.
    """
    ref = check_image("reference_image", reference_image)
    mov = check_image("moving_image", moving_image, ref.shape)
    flow = check_flow("flow", flow, ref.shape)
    if background_flow is not None:
        background_flow = check_flow("background_flow", background_flow, ref.shape)
        residual = flow - background_flow
    else:
        residual = flow
    if valid is not None:
        valid = check_mask("valid", valid, ref.shape)
    background = (
        _background_error(ref, mov, background_flow, config.patch_radius_px)
        if config.halo_removal
        else None
    )
    return _motion_mask(ref, mov, flow, residual, background, valid, config)


# --------------------------------------------------------------------------- clustering


def neighbour_graph(
    rows: NDArray[np.integer],
    cols: NDArray[np.integer],
    magnitude: NDArray[np.floating],
    angle: NDArray[np.floating],
    *,
    step: int,
    config: ClusterConfig = ClusterConfig(),
) -> sp.csr_matrix:
    """Sparse graph of the point pairs that satisfy Eqs. (2)-(4) together.

    Points lie on a lattice of stride ``step`` (pixel ``(step * col + o, step * row + o)``),
    so the radius graph of Eq. (2) is enumerated exactly by lattice offsets
    ``(dr, dc)`` with ``step * hypot(dr, dc) < tau_d`` instead of a KD-tree query
    (``radius_neighbors_graph`` gives the same edges, slower). Each candidate edge is
    kept only if ``|M_X - M_Y| < tau_m`` (Eq. 3) and ``min(|dA|, 2 pi - |dA|) <= tau_a``
    (Eq. 4). This is the conjunction of the three criteria, not a scaled Euclidean
    distance in ``[x, M, A]``.

    Parameters
    ----------
    rows, cols : (N,) lattice indices of the points; (row, col) pairs must be distinct.
    magnitude : (N,) flow magnitude M, pixels.
    angle : (N,) flow angle A = atan2(dy, dx), radians.
    step : lattice stride, pixels.
    config : the thresholds tau_d, tau_m, tau_a.

    Returns
    -------
    (N, N) symmetric CSR matrix of pixel distances. Entry (p, q), p != q, is stored iff
    p and q are neighbours and holds their distance in ``(0, tau_d)``; every diagonal
    entry (p, p) is stored as an explicit 0, since DBSCAN counts a point as its own
    neighbour. Each row is sorted by value, as scikit-learn wants precomputed graphs.
    """
    rows = np.asarray(rows, dtype=np.int64)
    cols = np.asarray(cols, dtype=np.int64)
    magnitude = np.asarray(magnitude, dtype=np.float64)
    angle = np.asarray(angle, dtype=np.float64)
    n = rows.size
    if not (cols.size == n and magnitude.size == n and angle.size == n):
        raise ValueError(
            "rows, cols, magnitude and angle must have the same length, got "
            f"{rows.size}, {cols.size}, {magnitude.size}, {angle.size}"
        )
    if n == 0:
        return sp.csr_matrix((0, 0), dtype=np.float64)
    r0, c0 = rows.min(), cols.min()
    gh, gw = int(rows.max() - r0 + 1), int(cols.max() - c0 + 1)
    index = np.full((gh, gw), -1, np.int64)
    index[rows - r0, cols - c0] = np.arange(n)
    if np.count_nonzero(index >= 0) != n:
        raise ValueError("rows and cols must not repeat a lattice point")

    src, dst, dist_all = _lattice_edges(index, magnitude, angle, step, config)
    order = np.lexsort((dist_all, src))
    indptr = np.zeros(n + 1, np.int64)
    np.cumsum(np.bincount(src, minlength=n), out=indptr[1:])
    return sp.csr_matrix((dist_all[order], dst[order], indptr), shape=(n, n))


def _lattice_edges(
    index: NDArray[np.int64],
    magnitude: NDArray[np.floating],
    angle: NDArray[np.floating],
    step: int,
    config: ClusterConfig,
) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.floating]]:
    """Both directions of every edge of :func:`neighbour_graph`, and the self-loops:
    (source, target, pixel distance), ``index`` the (gh, gw) lattice of point numbers
    (-1 = no point)."""
    gh, gw = index.shape
    n = int(np.count_nonzero(index >= 0))
    reach = int(np.ceil(config.tau_d / step))
    src_parts = [np.arange(n)]
    dst_parts = [np.arange(n)]
    dist_parts = [np.zeros(n)]
    for dr in range(0, reach + 1):
        for dc in range(-reach, reach + 1):
            # Half the offsets suffice: the other half are the same edges reversed.
            if (dr == 0 and dc <= 0) or dr >= gh or abs(dc) >= gw:
                continue
            dist = step * float(np.hypot(dr, dc))
            if not dist < config.tau_d:  # Eq. (2), strict
                continue
            a = index[: gh - dr, max(0, -dc) : gw - max(0, dc)]
            b = index[dr:, max(0, dc) : gw - max(0, -dc)]
            both = (a >= 0) & (b >= 0)
            pa, pb = a[both], b[both]
            ma, mb = magnitude[pa], magnitude[pb]
            dm = np.abs(ma - mb)
            tau_m = config.tau_m + config.tau_m_rel * np.maximum(ma, mb)
            da = np.abs(angle[pa] - angle[pb]) % (2 * np.pi)
            da = np.minimum(da, 2 * np.pi - da)
            ok = (dm < tau_m) & (da <= config.tau_a)  # Eqs. (3) and (4)
            src_parts += [pa[ok], pb[ok]]
            dst_parts += [pb[ok], pa[ok]]
            dist_parts += [np.full(2 * int(ok.sum()), dist)]
    return np.concatenate(src_parts), np.concatenate(dst_parts), np.concatenate(dist_parts)


try:  # scikit-learn's DBSCAN expansion itself (Cython), see _dbscan_on_graph
    from sklearn.cluster._dbscan_inner import dbscan_inner as _sklearn_dbscan_inner
except ImportError:  # pragma: no cover - a scikit-learn that moved it: the public path
    _sklearn_dbscan_inner = None


def _dbscan_on_graph(graph: sp.csr_matrix, config: ClusterConfig) -> NDArray[np.intp]:
    """DBSCAN labels (-1 = noise) of the points of a :func:`neighbour_graph`.

    ``DBSCAN(metric="precomputed").fit`` on a sparse graph copies it, stores its
    diagonal, sorts each row by distance, asks ``NearestNeighbors`` for the entries
    within ``eps`` and counts them, then runs its expansion (``dbscan_inner``) on the
    core flags and the neighbourhoods. A :func:`neighbour_graph` already is what those
    steps make: every diagonal entry stored, rows sorted by distance, every entry below
    ``tau_d`` = ``eps``. So the neighbourhoods are its rows and the counts its row
    lengths, and scikit-learn's own expansion gives the same labels at about half the
    time of ``fit`` (a third of the step's clustering on a few hundred points).
    ``tests/perception/test_cluster.py`` checks the two against each other; the public
    path is used if scikit-learn no longer has the function where this looks for it.
    """
    n = graph.shape[0]
    if n == 0:
        return np.zeros(0, np.intp)
    if _sklearn_dbscan_inner is not None:
        # One view of the graph's indices per row (np.split makes the same views
        # several times slower, through two swapaxes a row).
        indices, bounds = graph.indices.astype(np.intp), graph.indptr.tolist()
        neighborhoods = np.empty(n, dtype=object)
        for i in range(n):
            neighborhoods[i] = indices[bounds[i] : bounds[i + 1]]
        core = np.asarray(np.diff(graph.indptr) >= config.min_samples, dtype=np.uint8)
        labels = np.full(n, -1, dtype=np.intp)
        _sklearn_dbscan_inner(core, neighborhoods, labels)
        return labels
    return _dbscan_fit(graph, config)


def _dbscan_fit(graph: sp.csr_matrix, config: ClusterConfig) -> NDArray[np.intp]:
    """:func:`_dbscan_on_graph` through scikit-learn's public ``DBSCAN.fit``."""
    # With a sparse precomputed matrix, DBSCAN counts exactly the stored entries whose
    # value is <= eps as neighbours, explicit zeros included. All stored distances are
    # < tau_d, so eps = tau_d admits every edge that passed Eqs. (2)-(4) and no other;
    # absent pairs are never neighbours however close they are.
    db = DBSCAN(eps=config.tau_d, min_samples=config.min_samples, metric="precomputed")
    # The graph's distances are finite by construction and the parameters were checked
    # by ClusterConfig, so scikit-learn's own checks are skipped: they were a quarter of
    # a call on the few hundred points of a step (same labels, ~1 ms less a call).
    with sklearn.config_context(assume_finite=True, skip_parameter_validation=True):
        return np.asarray(db.fit(graph).labels_)


def _relabel_by_area(labels: NDArray[np.uint16], min_area: int) -> NDArray[np.uint16]:
    """Drop labels smaller than ``min_area`` and renumber the rest 1..K by decreasing area."""
    top = int(labels.max())
    if top == 0:
        return labels
    counts = cv2.calcHist([labels], [0], None, [top + 1], [0, top + 1]).ravel().astype(np.int64)
    counts[0] = 0
    order = np.argsort(-counts, kind="stable")
    order = order[counts[order] >= max(min_area, 1)]
    lut = np.zeros(top + 1, np.uint16)
    lut[order] = np.arange(1, order.size + 1, dtype=np.uint16)
    if np.array_equal(lut, np.arange(top + 1)):
        return labels
    return np.take(lut, labels)


def _cluster_moving(
    flow: NDArray[np.float32], moving: NDArray[np.bool_], config: ClusterConfig, min_area: int
) -> NDArray[np.uint16]:
    """Cluster the ``moving`` pixels of ``flow`` on the grid and label them at full res.

    With ``second_pass_grid_step`` (an addition), the moving pixels that the first pass
    left in no cluster of ``min_area`` are clustered again on a lattice of that stride
    (2 px against 4), by the same Eqs. (2)-(4) and ``min_samples``, and its clusters of
    ``min_area`` join the first pass's, which stay as they are. The finer lattice helps
    where the coarse one cannot link a moving object:

    - a thin object (a marker, a screwdriver's shaft) is two or three lattice columns
      wide at stride 4, and with part of it not moving its samples have fewer than
      ``min_samples`` neighbours within ``tau_d``: all noise. At stride 2 they have four
      times as many;
    - a rolling or turning object's flow changes across it in proportion to its speed;
      neighbours 2 px apart differ by half as much as neighbours 4 px apart, so a flow
      gradient twice as steep still satisfies Eq. (3)'s fixed ``tau_m``.

    The first pass's clusters, and so whatever it separated, are unchanged; only motion
    it could not group gets a second chance. With ``second_pass_isolated`` (the default)
    only second-pass clusters that come no nearer than 2 px to a first-pass cluster are
    kept: next to one, the leftover is mostly a rim or a face of the object that cluster
    moved, and a segment of its own there cuts the object in two.

    Measured (tuning seeds; ``benchmarks/score_segmenter.py`` on the recorded nudges of
    the default method, each moved object's best-matching cluster, mean IoU without /
    with): ycb-more 0.344 / 0.373, GrassMoss 0.543 / 0.555, Rocks 0.483 / 0.485, YCB
    0.540 / 0.546. Whole runs, paired (mean IoU without / with): ycb-more seeds 0-49
    0.458 / 0.477, YCB 0-89 0.654 / 0.662, Rocks 0-19 0.710 / 0.726, GrassMoss 0-19
    0.737 / 0.734; keeping the clusters next to first-pass ones too: YCB 0-89 0.646,
    ycb-more 20-49 0.498 against 0.507 (they cut objects: "partly" 13 -> 18 % on YCB).
    """
    labels = _cluster_pass(flow, moving, config, min_area)
    step = config.second_pass_grid_step
    if step is None:
        return labels
    left = _linkable_parts(moving & (labels == 0), config.tau_d, min_area)
    if left is None:
        return labels
    more = _cluster_pass(flow, left, dataclasses.replace(config, grid_step=step), min_area)
    if more.any() and config.second_pass_isolated and labels.any():
        near = cv2.dilate((labels > 0).view(np.uint8), np.ones((5, 5), np.uint8)).view(bool)
        more[isin_labels(more, more[near])] = 0
    if not more.any():
        return labels
    top = int(labels.max())
    combined = np.where(more > 0, more.astype(np.uint32) + top, labels).astype(np.uint16)
    return _relabel_by_area(combined, min_area)


def _linkable_parts(
    mask: NDArray[np.bool_], tau_d: float, min_area: int
) -> NDArray[np.bool_] | None:
    """``mask`` less its parts that cannot hold a cluster of ``min_area`` pixels; None if
    nothing is left.

    DBSCAN links two samples only if they are closer than ``tau_d``, and a cluster's
    pixels lie within a lattice step of its samples, so every cluster lies in one
    connected part of ``mask`` grown by ``tau_d / 2``. A part holding fewer than
    ``min_area`` pixels of ``mask`` cannot give a cluster that :func:`_relabel_by_area`
    keeps; dropping it first gives the same clusters and spares the second pass the
    scattered leftovers of the first.
    """
    if np.count_nonzero(mask) < min_area:
        return None
    grown = cv2.dilate(mask.view(np.uint8), disk(int(np.ceil(tau_d / 2))))
    n, parts = cv2.connectedComponents(grown, connectivity=8)
    counts = np.bincount(parts[mask], minlength=n)
    keep = counts >= min_area
    keep[0] = False
    if not keep.any():
        return None
    return mask & keep[parts]


def _cluster_pass(
    flow: NDArray[np.float32], moving: NDArray[np.bool_], config: ClusterConfig, min_area: int
) -> NDArray[np.uint16]:
    """One DBSCAN pass over the ``moving`` pixels on the grid, labels at full res."""
    h, w = moving.shape
    s = config.grid_step
    off = s // 2
    grid_moving = moving[off::s, off::s]
    gh, gw = grid_moving.shape
    rows, cols = np.nonzero(grid_moving)
    if rows.size == 0:
        return np.zeros((h, w), np.uint16)
    f = flow[off + s * rows, off + s * cols].astype(np.float64)
    magnitude = np.hypot(f[:, 0], f[:, 1])
    angle = np.arctan2(f[:, 1], f[:, 0])
    graph = neighbour_graph(rows, cols, magnitude, angle, step=s, config=config)
    point_labels = _dbscan_on_graph(graph, config)
    if point_labels.max(initial=-1) + 1 > np.iinfo(np.uint16).max:
        raise ValueError(f"{point_labels.max() + 1} clusters do not fit uint16 labels")

    grid = np.zeros((gh, gw), np.uint16)
    grid[rows, cols] = (point_labels + 1).astype(np.uint16)  # noise (-1) becomes 0
    # Each grid point stands for the s x s block that contains it. Blocks at a
    # segment's rim whose own sample was noise or static borrow a neighbouring block's
    # label; the product with the full-resolution mask keeps labels on moving pixels.
    grown = cv2.dilate(grid, np.ones((3, 3), np.uint8))
    grid = np.where(grid > 0, grid, grown)
    full = np.asarray(
        cv2.resize(grid, (gw * s, gh * s), interpolation=cv2.INTER_NEAREST), dtype=np.uint16
    )
    if full.shape != (h, w):
        pad = ((0, max(0, h - full.shape[0])), (0, max(0, w - full.shape[1])))
        full = np.pad(full, pad, mode="edge")[:h, :w]
    full = full * moving
    return _relabel_by_area(full, min_area)


def cluster_flow(
    flow: NDArray[np.float32],
    *,
    valid: NDArray[np.bool_] | None = None,
    config: ClusterConfig = ClusterConfig(),
    min_area_px: int = MIN_OBJECT_AREA_PX,
) -> NDArray[np.uint16]:
    """Segment a flow field into rigidly moving parts with DBSCAN (Sec. II-B).

    Pixels whose (camera-compensated, if ``config.compensate_camera``) flow magnitude is
    below ``min_motion_px``, or outside ``valid``, are static and never become segments.
    The remaining pixels are sampled every ``grid_step`` pixels; each sample is a point
    ``[x, M, A]`` and two points are neighbours iff Eqs. (2)-(4) all hold (see
    :func:`neighbour_graph`). DBSCAN (``sklearn.cluster.DBSCAN``, precomputed sparse
    graph) gives clusters; its noise points are dropped. Labels are brought back to full
    resolution on the moving pixels, segments smaller than ``min_area_px`` are
    dropped, and the rest are numbered 1..K by decreasing area. This function sees no
    images, so no halo removal happens here; use :func:`segment_motion` for that.

    Parameters
    ----------
    flow : (H, W, 2) float32, (dx, dy) pixels, reference -> moving.
    valid : optional (H, W) bool of pixels that may be clustered.
    config : thresholds; see :class:`ClusterConfig`.

    Returns
    -------
    (H, W) uint16 labels in the reference frame, 0 = background.
    """
    flow = check_flow("flow", flow)
    if valid is not None:
        valid = check_mask("valid", valid, flow.shape[:2])
    if config.compensate_camera:
        flow, _ = _compensate(flow, valid, config)
    moving = _magnitude_at_least(flow, config.min_motion_px)
    if valid is not None:
        moving &= valid
    return _cluster_moving(flow, moving, config, min_area_px)


def _split_disconnected(labels: NDArray[np.uint16], min_area: int) -> NDArray[np.uint16]:
    """One segment per connected piece of each label; pieces below ``min_area`` go.

    Not in the paper (``split_disconnected``). DBSCAN links grid points through the flow
    smeared over the table between two objects that moved alike; once the motion mask
    and the refinement have removed that table, the cluster falls into pieces, one per
    object, which must not stay one segment.
    """
    out = np.zeros_like(labels)
    nxt = 1
    for k, box in segment_windows(labels):
        n, comp, stats, _ = cv2.connectedComponentsWithStats(
            (labels[box] == k).view(np.uint8), connectivity=8
        )
        for i in range(1, n):
            if stats[i, cv2.CC_STAT_AREA] >= min_area:
                out[box][comp == i] = nxt
                nxt += 1
    return _relabel_by_area(out, min_area)


# --------------------------------------------------------------------------- affine split

#: A further motion of a cluster must hold at least this many times ``min_area_px``
#: of grid samples' pixels: a band of blended flow along an edge is not a part.
_SOLID_PART_FACTOR = 2


def _grid_samples(
    flow: NDArray[np.float32], seg: NDArray[np.bool_], box: tuple[slice, slice], step: int
) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    """(N, 2) float32 points (u, v) of ``seg`` (in window ``box``) on the clustering's
    lattice, and the same points moved by ``flow``."""
    off = step // 2
    r0, c0 = box[0].start, box[1].start
    g0 = (off - r0) % step
    g1 = (off - c0) % step
    vs, us = np.nonzero(seg[g0::step, g1::step])
    vs, us = vs * step + g0 + r0, us * step + g1 + c0
    src = np.column_stack([us, vs]).astype(np.float32)
    return src, src + flow[vs, us]


def _cluster_motions(
    src: NDArray[np.float32], dst: NDArray[np.float32], config: ClusterConfig, min_area: int
) -> list[AffineMotion]:
    """Up to ``max_motions`` affine motions of a cluster's samples, found one by one by
    RANSAC on the samples that the motions so far leave unexplained."""
    s2 = config.grid_step**2
    motions: list[AffineMotion] = []
    free = np.ones(len(src), bool)
    while len(motions) < config.max_motions:
        motion, inl = AffineMotion.fit_ransac(
            src[free], dst[free], threshold_px=config.affine_inlier_px
        )
        if motion is None:
            break
        if motions:
            # A further motion must be a solid part of the cluster (not a band of
            # blended flow along an edge) and must differ from the motions found.
            sel = src[free][inl]
            gap = min(float(np.median(motion.gap_at(m, sel))) for m in motions)
            solid = _SOLID_PART_FACTOR * min_area
            if inl.sum() * s2 < solid or gap < config.split_gap_px:
                break
        motions.append(motion)
        idx = np.flatnonzero(free)
        free[idx[inl]] = False
        if free.sum() * s2 < min_area or free.mean() <= config.split_fraction:
            break
    return motions


def _best_motion(
    flow: NDArray[np.float32],
    seg: NDArray[np.bool_],
    box: tuple[slice, slice],
    motions: list[AffineMotion],
    smooth_radius_px: int,
) -> NDArray[np.uint8]:
    """Per pixel of ``seg`` (window ``box``), 1 + the index of the motion that explains
    its flow best, median-filtered; 0 off ``seg``."""
    r0, c0 = box[0].start, box[1].start
    ys, xs = np.nonzero(seg)
    pts = np.column_stack([xs + c0, ys + r0])
    f = flow[ys + r0, xs + c0].astype(np.float64)
    res = np.stack([np.linalg.norm(m.flow_at(pts) - f, axis=1) for m in motions])
    choice = np.zeros(seg.shape, np.uint8)
    choice[ys, xs] = np.argmin(res, axis=0).astype(np.uint8) + 1
    if smooth_radius_px > 0:
        choice = np.asarray(cv2.medianBlur(choice, 2 * smooth_radius_px + 1), np.uint8)
    return choice * seg


def _split_by_affine(
    flow: NDArray[np.float32], labels: NDArray[np.uint16], config: ClusterConfig, min_area: int
) -> NDArray[np.uint16]:
    """Split clusters whose flow is several affine motions into one segment per motion.

    DBSCAN links neighbours whose flows differ by less than τ_M and τ_A, so across the
    edge between two objects that moved differently, where a dense flow blends the two
    motions smoothly, it chains them into one cluster. Each cluster is therefore
    tested for a single affine motion (RANSAC on the grid samples, inliers within
    ``affine_inlier_px``); if more than ``split_fraction`` of the samples are outliers,
    a second motion is fitted to them, and so on up to ``max_motions``. Every pixel of
    the cluster then goes to the motion that explains its flow best (smoothed by a
    median filter of radius ``split_smooth_radius_px``, so that the blended band splits
    at its middle), and each resulting part of at least ``min_area_px`` becomes a
    cluster of its own. A single body whose flow is not affine (a rock rolling over)
    may be cut too; the loop merges such parts again when their motions agree where
    they meet (:func:`nudgeseg.perception.masks.merge_by_motion`).
    """
    out = np.zeros_like(labels)
    nxt = 1
    for k, box in segment_windows(labels):
        seg = labels[box] == k
        samples = _grid_samples(flow, seg, box, config.grid_step)
        motions = _cluster_motions(*samples, config, min_area)
        if len(motions) <= 1:
            out[box][seg] = nxt
            nxt += 1
            continue
        choice = _best_motion(flow, seg, box, motions, config.split_smooth_radius_px)
        for m in range(1, len(motions) + 1):
            n, comp = cv2.connectedComponents((choice == m).view(np.uint8), connectivity=8)
            for i in range(1, n):
                part = comp == i
                if np.count_nonzero(part) >= min_area:
                    out[box][part] = nxt
                    nxt += 1
    return _relabel_by_area(out, min_area)


# --------------------------------------------------------------------------- refinement


def _segment_samples(
    flow: NDArray[np.float32], seg: NDArray[np.bool_], origin: tuple[int, int], step: int
) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    """The points ``(u, v)`` of a segment that its motion is fitted to, and their flow.

    Every ``step``-th pixel of ``seg`` (a window whose top-left pixel is ``origin``,
    (row, col)), or all of them where that gives too few samples; both (N, 2) float32.
    """
    ys, xs = np.nonzero(seg[::step, ::step])
    if ys.size >= MIN_SAMPLES:
        ys, xs = ys * step, xs * step
    else:
        ys, xs = np.nonzero(seg)
    ys = ys + origin[0]
    xs = xs + origin[1]
    return np.stack([xs, ys], axis=1).astype(np.float32), flow[ys, xs]


#: The second motion of a segment needs this many times MIN_SAMPLES samples that the
#: first motion leaves out: a few stray samples on the rim are no face of the body.
_SECOND_MOTION_FACTOR = 3


def _second_motion(
    src: NDArray[np.float32],
    flow: NDArray[np.float32],
    first: AffineMotion,
    config: ClusterConfig,
) -> AffineMotion | None:
    """RANSAC affine motion of the samples ``src`` (flow ``flow``) whose flow the
    ``first`` motion misses by more than ``affine_inlier_px``; None if too few."""
    miss = np.linalg.norm(first.flow_at(src.astype(np.float64)) - flow, axis=1)
    out = miss > config.affine_inlier_px
    if np.count_nonzero(out) < _SECOND_MOTION_FACTOR * MIN_SAMPLES:
        return None
    motion, _ = AffineMotion.fit_ransac(
        src[out], src[out] + flow[out], threshold_px=config.affine_inlier_px
    )
    return motion


def _warp_error(
    ref: NDArray[np.uint8],
    mov: NDArray[np.uint8],
    motion: AffineMotion,
    roi: tuple[slice, slice],
) -> tuple[NDArray[np.uint8], NDArray[np.bool_]]:
    """Per-pixel error ``|I_j(A x) - I_i(x)|`` of a motion on the window ``roi``, and
    where ``A x`` lies inside frame j."""
    h, w = ref.shape
    y0, x0 = roi[0].start, roi[1].start
    rh, rw = roi[0].stop - y0, roi[1].stop - x0
    # warpAffine with WARP_INVERSE_MAP samples I_j at A_k x for ROI pixel x, so the
    # ROI origin is folded into the translation.
    model = motion.matrix()
    roi_model = model.copy()
    roi_model[:, 2] += model[:, :2] @ np.array([x0, y0], np.float64)
    warped = cv2.warpAffine(
        mov,
        roi_model,
        (rw, rh),
        flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
        borderMode=cv2.BORDER_REPLICATE,
    )
    gx = np.arange(rw, dtype=np.float64)[None, :]
    gy = np.arange(rh, dtype=np.float64)[:, None]
    tx = roi_model[0, 0] * gx + roi_model[0, 1] * gy + roi_model[0, 2]
    ty = roi_model[1, 0] * gx + roi_model[1, 1] * gy + roi_model[1, 2]
    inside = (tx >= 0) & (tx <= w - 1) & (ty >= 0) & (ty <= h - 1)
    return _abs_error(np.asarray(warped, dtype=np.uint8), ref[roi]), inside


def _refine(
    ref: NDArray[np.uint8],
    mov: NDArray[np.uint8],
    flow: NDArray[np.float32],
    labels: NDArray[np.uint16],
    background: tuple[NDArray[np.uint8], NDArray[np.float32]],
    config: ClusterConfig,
    min_area: int,
) -> NDArray[np.uint16]:
    """:func:`refine_segments` without the checks, given the table's errors."""
    h, w = ref.shape
    err_bg, e_bg = background
    reach_kernel = disk(config.refine_band_px)
    best_err = np.full((h, w), np.inf, np.float32)
    best_lab = np.zeros((h, w), np.uint16)
    for k, roi in segment_windows(labels, config.refine_band_px):
        seg = labels[roi] == k
        origin = (roi[0].start, roi[1].start)
        src, f = _segment_samples(flow, seg, origin, config.grid_step)
        # RANSAC, because the segment's rim carries flow smeared from its surroundings.
        motion, _ = AffineMotion.fit_ransac(src, src + f, threshold_px=config.affine_inlier_px)
        if motion is None:
            # Too small to fit a motion: keep clustering's verdict.
            better = seg & (best_err[roi] > 0)
            best_err[roi][better] = 0.0
            best_lab[roi][better] = k
            continue
        err_k, inside = _warp_error(ref, mov, motion, roi)
        e_k = _box(err_k, config.patch_radius_px)
        eb = e_bg[roi]
        evidence = _window_evidence(err_bg[roi], err_k, eb, e_k, config)
        second = _second_motion(src, f, motion, config) if config.refine_second_motion else None
        if second is not None:
            # Only on the segment's own pixels: outside them the part the first motion
            # leaves out is as often a neighbour that the cluster bled onto.
            err_2, inside_2 = _warp_error(ref, mov, second, roi)
            e_2 = _box(err_2, config.patch_radius_px)
            also = _window_evidence(err_bg[roi], err_2, eb, e_2, config) & inside_2 & seg
            evidence |= also
            inside |= also
            e_k = np.where(also & (e_2 < e_k), e_2, e_k)
        untextured = seg & (np.maximum(eb, e_k) < config.texture_floor)
        reach = cv2.dilate(seg.view(np.uint8), reach_kernel).view(bool)
        cand = _open_and_fill((reach & inside & (evidence | untextured)).view(np.uint8), config)
        n, comp = cv2.connectedComponents(cand, connectivity=8)
        touching = np.zeros(n, bool)
        touching[comp[seg & (cand > 0)]] = True
        touching[0] = False
        region = touching[comp]
        better = region & (e_k < best_err[roi])
        best_err[roi][better] = e_k[better]
        best_lab[roi][better] = k
    return _relabel_by_area(best_lab, min_area)


def refine_segments(
    reference_image: NDArray[np.uint8],
    moving_image: NDArray[np.uint8],
    flow: NDArray[np.float32],
    labels: NDArray[np.uint16],
    *,
    background_flow: NDArray[np.float32] | None = None,
    config: ClusterConfig = ClusterConfig(),
    min_area_px: int = MIN_OBJECT_AREA_PX,
) -> NDArray[np.uint16]:
    """Move each segment's edge onto the object's edge by motion competition.

    Dense flow is smooth across motion boundaries: inside an object's rim it is pulled
    towards the table's motion, outside towards the object's. The paper clusters rigid
    parts (Sec. II-B), so each segment ``k`` gets one affine motion ``A_k``, fitted by
    RANSAC to its flow (robust to the smeared rim). Within ``refine_band_px`` of the
    segment, a pixel belongs to ``k`` iff ``A_k`` explains the two images clearly better
    than the table's motion (the test of :func:`motion_mask`, with ``A_k`` in place of
    the per-pixel flow), or, where neither error exceeds ``texture_floor`` (no texture,
    no evidence either way), iff clustering put it in ``k``. Holes are filled, pieces not
    touching the original segment dropped, and a pixel claimed by several segments goes
    to the one with the lowest error. Table that the object covers in frame j is
    explained by neither motion and falls out.

    Parameters
    ----------
    reference_image, moving_image : (H, W) uint8 frames i and j.
    flow : (H, W, 2) float32 flow i -> j (total, not camera-compensated), pixels.
    labels : (H, W) uint16 segments to refine, 0 = background.
    background_flow : optional (H, W, 2) float32 flow of the table; zero if omitted.
    config : thresholds; see :class:`ClusterConfig`.

    Returns
    -------
    (H, W) uint16 refined labels, segments below ``min_area_px`` dropped,
    renumbered 1..K by decreasing area.
    """
    ref = check_image("reference_image", reference_image)
    mov = check_image("moving_image", moving_image, ref.shape)
    flow = check_flow("flow", flow, ref.shape)
    labels = check_labels("labels", labels, ref.shape)
    if background_flow is not None:
        background_flow = check_flow("background_flow", background_flow, ref.shape)
    background = _background_error(ref, mov, background_flow, config.patch_radius_px)
    return _refine(ref, mov, flow, labels, background, config, min_area_px)


# --------------------------------------------------------------------------- pipeline


def segment_motion(
    reference_image: NDArray[np.uint8],
    moving_image: NDArray[np.uint8],
    flow: NDArray[np.float32],
    *,
    valid: NDArray[np.bool_] | None = None,
    homography: NDArray[np.float64] | None = None,
    config: ClusterConfig = ClusterConfig(),
    min_area_px: int = MIN_OBJECT_AREA_PX,
) -> MotionSegmentation:
    """Camera compensation, motion mask, clustering and refinement (Sec. II-B).

    The motion mask is :func:`motion_mask`'s photometric one with
    ``config.halo_removal``, a plain flow-magnitude mask without. Clusters holding
    several affine motions are split (``max_motions``, see :func:`_split_by_affine`),
    all are refined by :func:`refine_segments` unless ``refine_band_px`` is 0, and with
    ``split_disconnected`` each connected piece of a segment becomes a segment.

    Parameters
    ----------
    reference_image : (H, W) uint8, frame i (before the nudge).
    moving_image : (H, W) uint8, frame j (after the nudge).
    flow : (H, W, 2) float32 flow i -> j, pixels.
    valid : optional (H, W) bool of pixels that may be moving.
    homography : optional (3, 3) table-plane homography reference -> moving, used instead
        of fitting one (e.g. fitted on the whole frame when this is a crop of it).
    config : see :class:`ClusterConfig`.

    Returns
    -------
    :class:`MotionSegmentation` in the reference frame.
    """
    ref = check_image("reference_image", reference_image)
    mov = check_image("moving_image", moving_image, ref.shape)
    flow = check_flow("flow", flow, ref.shape)
    if valid is not None:
        valid = check_mask("valid", valid, ref.shape)
    if homography is not None:
        homography = np.asarray(homography, dtype=np.float64)
        if homography.shape != (3, 3) or not np.all(np.isfinite(homography)):
            raise ValueError(f"homography must be a finite (3, 3) array, got {homography!r}")
        if _is_identity(homography, ref.shape, config.identity_tol_px):
            residual, homography = flow, np.eye(3)
        else:
            residual = flow - homography_flow(homography, ref.shape)
    elif config.compensate_camera:
        residual, homography = _compensate(flow, valid, config)
    else:
        residual, homography = flow, np.eye(3)
    background_flow = None if residual is flow else flow - residual
    background = (
        _background_error(ref, mov, background_flow, config.patch_radius_px)
        if config.halo_removal or config.refine_band_px > 0
        else None
    )
    moving = _motion_mask(ref, mov, flow, residual, background, valid, config)
    labels = _cluster_moving(residual, moving, config, min_area_px)
    if config.max_motions > 1 and labels.any():
        labels = _split_by_affine(residual, labels, config, min_area_px)
    if background is not None and config.refine_band_px > 0 and labels.any():
        labels = _refine(ref, mov, flow, labels, background, config, min_area_px)
    if config.split_disconnected and labels.any():
        labels = _split_disconnected(labels, min_area_px)
    return MotionSegmentation(
        labels=labels, moving=moving, residual_flow=residual, homography=homography
    )
