"""Find the object pile and the first nudge from flow uncertainty (Sec. II-A, Eq. 1).

The camera is moved over the table; where the pile stands out of the table plane the
flow between the two views has occlusions, and rho (see :mod:`nudgeseg.perception.flow`)
is high. Thresholding and morphology on rho give blobs ``{O_k}`` that are subsets of the
pile; their convex hull ``C({O})`` is the pile hypothesis, and the blob with the highest
mean rho sets where and in which direction the first nudge goes.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import cv2
import numpy as np
from numpy.typing import NDArray

from nudgeseg.geometry import CameraIntrinsics, TablePlane, pixel_rays
from nudgeseg.perception.checks import check_flow, check_map
from nudgeseg.perception.cluster import ClusterConfig, compensate_camera_motion
from nudgeseg.perception.morphology import Box, disk, open_mask

__all__ = [
    "PileConfig",
    "PileEstimate",
    "PileNotFoundError",
    "find_pile",
    "rho_in_view",
    "rho_threshold",
    "raised_mask",
    "height_map",
]

#: sigma of a normal distribution per unit of its median absolute deviation.
_MAD_TO_SIGMA = 1.4826


class PileNotFoundError(ValueError):
    """No blob of high flow uncertainty survived thresholding and morphology."""


@dataclass(frozen=True)
class PileConfig:
    """Settings of the pile finder (Sec. II-A).

    The threshold on rho is robust to how much of the image the pile covers:
    ``max(min_rho, median(rho) + mad_factor * 1.4826 * MAD(rho))``, i.e. pixels that are
    outliers of the mostly-table rho distribution. A percentile rule would always
    declare its top fraction a pile, even when there is none; Otsu assumes two
    comparable modes, while occlusion boundaries are a thin tail.
    """

    mad_factor: float = 5.0  # k in median + k * sigma_MAD, sigma_MAD = 1.4826 MAD
    min_rho: float = 0.5  # absolute floor on the threshold, rho units (pixels for forward-backward)
    open_radius_px: int = 1  # radius of the disk opening that removes speckle, px (0 = off)
    close_radius_px: int = 7  # radius of the disk closing that joins boundary fragments, px
    min_blob_area: int = 100  # smallest blob O_k kept, pixels
    border_px: int = 4  # image border ignored, pixels (flow there leaves the view)
    # Where the first push is aimed from N_1: the centroid of all blobs' hull C({O})
    # ("pile") or the centroid of the chosen blob O_kappa ("blob"); both lie inside C({O}).
    direction_target: Literal["pile", "blob"] = "pile"
    # Not in the paper: rho of pixels whose flow leaves the other view (or comes within
    # view_margin_px of its border) is ignored, see rho_in_view; the camera's motion, not
    # the pile, makes them uncertain. The loop applies it before find_pile.
    ignore_out_of_view: bool = True
    view_margin_px: float = 16.0  # margin of rho_in_view, pixels (about one flow patch)

    def __post_init__(self) -> None:
        if not self.mad_factor >= 0:
            raise ValueError(f"mad_factor must be >= 0, got {self.mad_factor}")
        if not self.min_rho >= 0:
            raise ValueError(f"min_rho must be >= 0, got {self.min_rho}")
        if not self.view_margin_px >= 0:
            raise ValueError(f"view_margin_px must be >= 0, got {self.view_margin_px}")
        for name in ("open_radius_px", "close_radius_px", "border_px"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if self.min_blob_area < 1:
            raise ValueError(f"min_blob_area must be >= 1, got {self.min_blob_area}")
        if self.direction_target not in ("pile", "blob"):
            raise ValueError(
                f"direction_target must be 'pile' or 'blob', got {self.direction_target!r}"
            )


@dataclass(frozen=True)
class PileEstimate:
    """The pile hypothesis and the first nudge (Sec. II-A). Pixel coordinates are (u, v)."""

    blobs: NDArray[np.uint16]  # (H, W) labels of the blobs O_k, 0 = none, 1..K
    hull: NDArray[np.bool_]  # (H, W) mask of the convex hull C({O}) of all blobs
    hull_polygon: NDArray[np.float64]  # (M, 2) vertices (u, v) of C({O}), in order
    chosen_blob: int  # kappa = argmax_k E(rho(O_k)), a label in blobs
    first_point: NDArray[np.float64]  # (2,) N_1 (u, v), Eq. (1)
    first_direction: NDArray[np.float64]  # (2,) unit image direction of the first push
    threshold: float  # the rho threshold that was applied
    blob_mean_rho: NDArray[np.float64]  # (K,) E(rho(O_k)) for labels 1..K
    pile_centroid: NDArray[np.float64]  # (2,) centroid (u, v) of C({O})
    blob_centroid: NDArray[np.float64]  # (2,) centroid (u, v) of O_kappa
    chosen_hull_polygon: NDArray[np.float64]  # (M', 2) vertices (u, v) of C(O_kappa)


def rho_threshold(uncertainty: NDArray[np.float32], *, config: PileConfig = PileConfig()) -> float:
    """The rho threshold of :class:`PileConfig` for an uncertainty map.

    Parameters
    ----------
    uncertainty : (H, W) float32 rho (already restricted to the pixels to consider, or
        the whole map).

    Returns
    -------
    ``max(min_rho, median + mad_factor * 1.4826 * MAD)`` in rho's units.
    """
    values = np.asarray(uncertainty, dtype=np.float32).ravel()
    med = float(np.median(values))
    mad = float(np.median(np.abs(values - med)))
    return max(config.min_rho, med + config.mad_factor * _MAD_TO_SIGMA * mad)


def rho_in_view(
    flow: NDArray[np.float32],
    rho: NDArray[np.float32],
    *,
    margin_px: float = PileConfig.view_margin_px,
) -> NDArray[np.float32]:
    """ρ with the pixels whose flow leaves the other view set to zero.

    A pixel whose flow points out of the image, or to within ``margin_px`` (about one
    flow patch) of its border, has no reliable correspondence because the camera moved,
    not because the pile occludes it; its ρ says nothing about depth and would put a
    band of "pile" along the image border. Not in the paper (``ignore_out_of_view``).

    Parameters
    ----------
    flow : (H, W, 2) float32 flow of the camera motion, (dx, dy) pixels.
    rho : (H, W) float32 uncertainty of that flow.
    margin_px : pixels, >= 0.

    Returns
    -------
    (H, W) float32 ρ, zero where the flow leaves the view or the pixel lies within
    ``margin_px`` of the reference image's own border.
    """
    rho = check_map("rho", rho)
    flow = check_flow("flow", flow, rho.shape)
    h, w = rho.shape
    us = np.arange(w, dtype=np.float32)[None, :] + flow[..., 0]
    vs = np.arange(h, dtype=np.float32)[:, None] + flow[..., 1]
    inside = (us >= margin_px) & (us <= w - 1 - margin_px)
    inside &= (vs >= margin_px) & (vs <= h - 1 - margin_px)
    # The pixels near the reference image's own border have no full patch either.
    m = int(np.ceil(margin_px))
    inside[:m], inside[h - m :], inside[:, :m], inside[:, w - m :] = False, False, False, False
    return np.where(inside, rho, 0.0).astype(np.float32)


def _hull_of_mask(mask: NDArray[np.uint8]) -> NDArray[np.float64]:
    """(M, 2) float (u, v) vertices of the convex hull of a non-empty mask's pixels."""
    # The hull of the pixels equals the hull of their outer contours, which are far fewer.
    contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    points = np.concatenate([c.reshape(-1, 2) for c in contours], axis=0)
    return cv2.convexHull(points).reshape(-1, 2).astype(np.float64)


def _polygon_centroid(polygon: NDArray[np.float64]) -> NDArray[np.float64]:
    """Area centroid (u, v) of a simple polygon; the vertex mean if it is degenerate."""
    x, y = polygon[:, 0], polygon[:, 1]
    xn, yn = np.roll(x, -1), np.roll(y, -1)
    cross = x * yn - xn * y
    area = cross.sum() / 2.0
    if abs(area) < 1e-9:
        return polygon.mean(axis=0)
    return np.array([((x + xn) * cross).sum() / (6 * area), ((y + yn) * cross).sum() / (6 * area)])


def _blob_mask(rho: NDArray[np.float32], threshold: float, config: PileConfig) -> NDArray[np.uint8]:
    """0/1 uint8 mask of ``rho > threshold`` off the border, opened and closed."""
    h, w = rho.shape
    b = config.border_px
    mask = (rho > threshold).view(np.uint8)
    if b > 0:
        mask[:b], mask[h - b :], mask[:, :b], mask[:, w - b :] = 0, 0, 0, 0
    mask = open_mask(mask, config.open_radius_px)
    if config.close_radius_px > 0:
        closed = cv2.morphologyEx(mask, cv2.MORPH_CLOSE, disk(config.close_radius_px))
        mask = np.asarray(closed, np.uint8)
    return mask


def _first_point(
    chosen_hull: NDArray[np.float64], blob_centroid: NDArray[np.float64]
) -> NDArray[np.float64]:
    """Eq. (1): N_1 = argmax_x || C(O_kappa)_x - centroid(O_kappa) ||, (2,) (u, v).

    The maximum of a convex function over a convex polygon is attained at a vertex.
    """
    dist = np.linalg.norm(chosen_hull - blob_centroid, axis=1)
    return chosen_hull[int(np.argmax(dist))].copy()


def _blob_components(
    mask: NDArray[np.uint8], min_area: int
) -> tuple[NDArray[np.int32], NDArray[np.int32], NDArray[np.intp]]:
    """8-connected components of ``mask`` (int32 image), their ``cv2`` stats, and the
    component numbers of at least ``min_area`` pixels."""
    _, components, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    comp = np.asarray(components, dtype=np.int32)
    keep = np.flatnonzero(stats[1:, cv2.CC_STAT_AREA] >= min_area) + 1
    return comp, np.asarray(stats, np.int32), keep


def _blob_roi(
    comp: NDArray[np.int32], stats: NDArray[np.int32], component: int
) -> tuple[tuple[slice, slice], NDArray[np.bool_]]:
    """Bounding box of a component and its mask within the box."""
    x, y, bw, bh = stats[component, :4]
    roi = np.s_[y : y + bh, x : x + bw]
    return roi, comp[roi] == component


def _push_direction(
    first_point: NDArray[np.float64],
    targets: list[NDArray[np.float64]],
    us: NDArray[np.float64],
    vs: NDArray[np.float64],
) -> NDArray[np.float64]:
    """Unit vector from ``first_point`` to the first of ``targets`` it does not coincide
    with, else the major axis of the blob's pixels ``(us, vs)``."""
    for target in targets:
        d = target - first_point
        if np.linalg.norm(d) > 1e-6:
            return np.asarray(d / np.linalg.norm(d), np.float64)
    # Degenerate: a blob whose farthest hull vertex is its centroid has no extent.
    cov = np.cov(np.stack([us, vs])) if us.size > 1 else np.eye(2)
    return np.asarray(np.linalg.eigh(cov)[1][:, -1], np.float64)


def _blob_mean_rho(
    rho: NDArray[np.float32],
    comp: NDArray[np.int32],
    stats: NDArray[np.int32],
    keep: NDArray[np.intp],
) -> NDArray[np.float64]:
    """E(rho(O_k)) of every kept blob, each over its bounding box only, (K,)."""
    mean_rho = np.empty(keep.size)
    for k, component in enumerate(keep):
        roi, sel = _blob_roi(comp, stats, int(component))
        mean_rho[k] = float(rho[roi][sel].mean())
    return mean_rho


def _first_nudge(
    roi: tuple[slice, slice],
    chosen: NDArray[np.bool_],
    pile_centroid: NDArray[np.float64],
    config: PileConfig,
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """N_1 (Eq. (1)) on the chosen blob ``O_kappa`` (``chosen``, a mask of its ``roi``)
    and the first push direction; also the blob's centroid and hull, (u, v) pixels."""
    origin = np.array([roi[1].start, roi[0].start], np.float64)
    vs, us = np.nonzero(chosen)
    us = us + origin[0]
    vs = vs + origin[1]
    blob_centroid = np.array([us.mean(), vs.mean()])
    chosen_hull = _hull_of_mask(chosen.view(np.uint8)) + origin
    first_point = _first_point(chosen_hull, blob_centroid)
    targets = [pile_centroid, blob_centroid]
    if config.direction_target == "blob":
        targets.reverse()
    direction = _push_direction(first_point, targets, us, vs)
    return first_point, direction, blob_centroid, chosen_hull


def find_pile(
    uncertainty: NDArray[np.float32], *, config: PileConfig = PileConfig()
) -> PileEstimate:
    """Blobs of high rho, their convex hull, and the first nudge point and direction.

    Steps (Sec. II-A): threshold rho (rule in :class:`PileConfig`), open and close, keep
    connected blobs ``O_k`` of at least ``min_blob_area`` pixels; ``C({O})`` is the convex
    hull of all blobs; ``kappa = argmax_k E(rho(O_k))``; ``N_1`` by Eq. (1).

    On Eq. (1) versus the text: the text calls N_1 "the closest point to the centroid",
    Eq. (1) takes the point of the hull ``C(O_kappa)`` *farthest* from the centroid of
    ``O_kappa``. We implement Eq. (1). The tool has to be put down outside the objects
    and push into them; the farthest hull vertex is an extreme point of the blob, on its
    outside, while the closest point of the blob to its centroid would be inside the
    blob, i.e. on top of an object. The first push direction is the unit vector from
    N_1 towards the centroid of ``C({O})`` (``direction_target="pile"``) or of
    ``O_kappa`` (``"blob"``); since N_1 lies in the convex ``C({O})``, the ray points into
    the pile either way. If N_1 coincides with the chosen target, the other target is
    used, and if both coincide the push goes along the blob's major axis.

    Parameters
    ----------
    uncertainty : (H, W) real rho map, larger = less certain; finite.
    config : thresholds and morphology.

    Returns
    -------
    :class:`PileEstimate`, all coordinates (u, v) pixels.

    Raises
    ------
    ValueError
        If ``uncertainty`` is not a finite 2-D array.
    PileNotFoundError
        If no blob survives (no part of the image is an outlier of rho).
    """
    rho = check_map("uncertainty", uncertainty)
    h, w = rho.shape
    b = config.border_px
    if 2 * b >= h or 2 * b >= w:
        raise ValueError(f"uncertainty of shape {rho.shape} is too small for border_px={b}")

    # A quarter of the pixels estimate the median and MAD as well as all of them do,
    # at a quarter of the cost of the partial sorts.
    threshold = rho_threshold(rho[b : h - b : 2, b : w - b : 2], config=config)
    mask = _blob_mask(rho, threshold, config)
    comp, stats, keep = _blob_components(mask, config.min_blob_area)
    if keep.size == 0:
        raise PileNotFoundError(
            f"no blob of rho > {threshold:.3g} with area >= {config.min_blob_area} px "
            f"(rho median {float(np.median(rho)):.3g}, max {float(rho.max()):.3g}); "
            "move the camera further, or lower PileConfig.mad_factor / min_rho"
        )
    remap = np.zeros(len(stats), np.uint16)
    remap[keep] = np.arange(1, keep.size + 1, dtype=np.uint16)
    blobs = np.take(remap, comp)

    mean_rho = _blob_mean_rho(rho, comp, stats, keep)
    kappa = int(np.argmax(mean_rho)) + 1

    hull_polygon = _hull_of_mask((blobs > 0).view(np.uint8))
    hull = np.zeros((h, w), np.uint8)
    cv2.fillConvexPoly(hull, np.round(hull_polygon).astype(np.int32), 1)
    pile_centroid = _polygon_centroid(hull_polygon)
    roi, chosen = _blob_roi(comp, stats, int(keep[kappa - 1]))
    first_point, direction, blob_centroid, chosen_hull = _first_nudge(
        roi, chosen, pile_centroid, config
    )
    return PileEstimate(
        blobs=blobs,
        hull=hull.astype(bool),
        hull_polygon=hull_polygon,
        chosen_blob=kappa,
        first_point=first_point,
        first_direction=np.asarray(direction, dtype=np.float64),
        threshold=float(threshold),
        blob_mean_rho=mean_rho.astype(np.float64),
        pile_centroid=pile_centroid,
        blob_centroid=blob_centroid,
        chosen_hull_polygon=chosen_hull,
    )


def raised_mask(
    flow: NDArray[np.float32],
    rho: NDArray[np.float32],
    *,
    min_parallax_px: float,
    max_rho: float,
    homography_config: ClusterConfig | None = None,
    close_radius_px: int = 5,
    open_radius_px: int = 3,
) -> NDArray[np.bool_]:
    """Pixels that stand out of the table plane in the camera move's flow (an addition).

    The table is a plane, so between the two views of the active step its image moves
    by a homography; a point above the table moves differently by its parallax. The
    homography is fitted by RANSAC to the flow where ``rho <= max_rho``
    (:func:`~nudgeseg.perception.cluster.compensate_camera_motion`), and a pixel is
    raised where its flow is trusted and leaves that homography by at least
    ``min_parallax_px``. On tuning seeds 0-5 of ycb with a 9.4 cm move the object
    pixels of the pile had a median parallax of 6-13 px, the table's 0.1-0.4 px.
    A closing joins the rims, an opening removes speckle.

    Parameters
    ----------
    flow : (H, W, 2) float32 flow of the camera move, (dx, dy) pixels.
    rho : (H, W) float32 its uncertainty.
    min_parallax_px, max_rho : the thresholds above, pixels and rho units.
    homography_config : the fit's RANSAC settings (``ClusterConfig``'s).

    Returns
    -------
    (H, W) bool.
    """
    flow = check_flow("flow", flow)
    rho = check_map("rho", rho, shape=flow.shape[:2])
    trusted = rho <= max_rho
    residual, _ = compensate_camera_motion(
        flow, valid=trusted, config=homography_config or ClusterConfig()
    )
    raised = (np.hypot(residual[..., 0], residual[..., 1]) >= min_parallax_px) & trusted
    out = raised.view(np.uint8)
    if close_radius_px > 0:
        out = np.asarray(cv2.morphologyEx(out, cv2.MORPH_CLOSE, disk(close_radius_px)))
    return open_mask(out, open_radius_px) > 0


def height_map(
    flow: NDArray[np.float32],
    trusted: NDArray[np.bool_],
    intrinsics: CameraIntrinsics,
    pose_ref: NDArray[np.float64],
    pose_other: NDArray[np.float64],
    table: TablePlane | None = None,
    *,
    box: Box | None = None,
    min_baseline_m: float = 1e-3,
) -> NDArray[np.float32]:
    """Height above the table of what each pixel sees, from the camera move (an addition).

    The active step moves the camera by a known translation, so its flow is a stereo
    pair: the ray through a reference pixel ``x`` (pose ``pose_ref``) and the ray through
    ``x + flow(x)`` in the other view (``pose_other``) meet, up to the flow's error, at
    the surface point ``x`` sees. Each pair of rays is triangulated by their closest
    points (midpoint method) and the point's height is its distance above ``table``.
    With the 9.4 cm move of YCB at 0.75 m a pixel of flow error is about 1 cm of height;
    the loop uses medians over windows. Not in the paper, which pushes at one height:
    this is what lets a push start on top of a box and move what stands on it
    (``NudgeSegConfig.support``).

    Parameters
    ----------
    flow : (H, W, 2) float32 flow reference -> other view, (dx, dy) pixels.
    trusted : (H, W) bool, pixels whose flow is trusted (e.g. rho below a bound).
    intrinsics : the camera's intrinsics (both views).
    pose_ref, pose_other : (4, 4) camera-to-world poses of the two views.
    table : the table plane in world coordinates (None: ``TablePlane()``, z = 0).
    box : optional window of the reference image; only its pixels are triangulated.
    min_baseline_m : below this camera translation there is no parallax to use: all NaN.

    Returns
    -------
    (H, W) float32 metres above the table, NaN where the flow is not trusted, outside
    ``box``, or where the rays are (nearly) parallel or meet behind a camera.
    """
    flow = check_flow("flow", flow)
    h, w = flow.shape[:2]
    if trusted.shape != (h, w):
        raise ValueError(f"trusted has shape {trusted.shape}, the flow {(h, w)}")
    pose_ref = np.asarray(pose_ref, dtype=np.float64)
    pose_other = np.asarray(pose_other, dtype=np.float64)
    out = np.full((h, w), np.nan, np.float32)
    if np.linalg.norm(pose_ref[:3, 3] - pose_other[:3, 3]) < min_baseline_m:
        return out
    box = box if box is not None else (slice(0, h), slice(0, w))
    sel = np.zeros((h, w), bool)
    sel[box] = trusted[box]
    vs, us = np.nonzero(sel)
    if vs.size == 0:
        return out
    x_ref = np.column_stack([us, vs]).astype(np.float64)
    x_other = x_ref + flow[vs, us].astype(np.float64)
    o1, d1 = pixel_rays(x_ref, intrinsics, pose_ref)
    o0, d0 = pixel_rays(x_other, intrinsics, pose_other)
    w0 = o1 - o0
    b = np.einsum("ij,ij->i", d1, d0)
    dd = d1 @ w0
    ee = d0 @ w0
    denom = 1.0 - b * b
    ok = denom > 1e-12
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (b * ee - dd) / denom  # along the reference ray
        t = (ee - b * dd) / denom  # along the other ray
    ok &= (s > 0) & (t > 0)
    mid = 0.5 * ((o1 + s[:, None] * d1) + (o0 + t[:, None] * d0))
    table = table if table is not None else TablePlane()
    n = np.asarray(table.normal, dtype=np.float64)
    n = n / np.linalg.norm(n)
    height = mid @ n - table.offset / float(np.linalg.norm(table.normal))
    out[vs[ok], us[ok]] = height[ok].astype(np.float32)
    return out
