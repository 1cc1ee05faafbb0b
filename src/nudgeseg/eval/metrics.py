"""Segmentation metrics on label images: the paper's IoU / DR / IoU_s and the UOIS measures.

Inputs are a predicted and a ground-truth label image of the same frame, ``(H, W)``
integer arrays (``uint16`` by the package convention), 0 = background, 1..K = segments
or objects. Label values need not be contiguous.

Which ground-truth objects are evaluated
----------------------------------------
A ground-truth object is *evaluated* iff it has at least ``min_visible_px`` visible
pixels in ``gt``. The default, :func:`default_min_visible_px`, is
``max(50, ceil(H * W / 5000))`` (50 px, or 0.02 % of the image when that is more:
96 px at 800 x 600). Objects below the threshold (almost fully occluded or out of view)
are *excluded*, and their pixels are *void*: they are left out of every count below
(segment areas, intersections, unions, boundary pixels), as void pixels are in
PASCAL VOC and DAVIS. A method is thus neither rewarded nor punished for what it does on
an object too small to be judged. A predicted segment is *evaluated* iff it has at least
one non-void pixel; ``segments`` counts those.

Paper metrics (Sec. III-B, "Evaluation Metrics" and "Observations")
-------------------------------------------------------------------
Predicted segments are matched one-to-one to evaluated objects by the Hungarian
algorithm maximising the sum of IoU (:func:`match_segments`); a pair with IoU 0 is no
match. The paper does not say how segments and objects are paired; a one-to-one
matching keeps one segment from being counted as the detection of two objects.

- ``IoU(g) = |D ∩ G| / |D ∪ G|`` with ``D`` the segment matched to object ``g``,
  and 0 when ``g`` is unmatched (Eq. in Sec. III-B).
- ``iou`` is the mean of ``IoU(g)`` over evaluated objects (Table II(a)).
- ``dr50`` / ``dr75``: DR = Num. Success / Num. Trials with Success := IoU >= tau,
  tau = 0.5 / 0.75. A "trial" is read as one evaluated ground-truth object, so DR is the
  fraction (in [0, 1], not %) of evaluated objects with ``IoU(g) >= tau`` (Table II(b, c)).
- ``iou_s``: "IoU for successfully detected objects", the mean of ``IoU(g)`` over
  objects with ``IoU(g) >= 0.5`` (Table II(d), "for DR_50"); NaN when none is found.

With no evaluated object these four are NaN (undefined rather than perfect).

UOIS metrics (Xie et al., "Unseen Object Instance Segmentation for Robotic
Environments", T-RO 2021; the OCID / OSD protocol)
----------------------------------------------------------------------------------
Separately from the IoU matching above, segments ``c`` and objects ``g`` are matched by
the Hungarian algorithm maximising the sum of the pairwise overlap F-measure
``F(c, g) = 2 |c ∩ g| / (|c| + |g|)``; pairs with ``F = 0`` are dropped. With ``M`` the
matched pairs, sums over ``c`` running over all evaluated segments and over ``g`` over all
evaluated objects:

- overlap precision ``P = sum_M |c ∩ g| / sum_c |c|``,
- overlap recall ``R = sum_M |c ∩ g| / sum_g |g|``,
- overlap F-measure ``2 P R / (P + R)`` (0 when ``P + R = 0``),
- boundary precision ``P_b = sum_M |b(c) ∩ dil(b(g))| / sum_c |b(c)|``,
- boundary recall ``R_b = sum_M |b(g) ∩ dil(b(c))| / sum_g |b(g)|``,
- boundary F-measure ``2 P_b R_b / (P_b + R_b)`` (0 when ``P_b + R_b = 0``),
- ``overlap_f75`` ("%75"): the fraction of evaluated objects whose matched segment has
  ``F(c, g) >= 0.75``.

``b(x)`` is the inner boundary of a mask: its pixels with a 4-neighbour outside it (the
inner half of the morphological gradient, one pixel thick; the image border is not a
boundary). ``b(c) ∩ dil(b(g))`` are the boundary pixels of ``c`` within Euclidean
distance ``boundary_tol_px`` of a boundary pixel of ``g`` (found with a distance
transform; for integer tolerances the same as UOIS's dilation by a disk). The default
tolerance, :func:`default_boundary_tol_px`, is UOIS's ``ceil(0.003 * hypot(H, W))``
(3 px at 640 x 480 and at 800 x 600).

Edge cases follow the UOIS code: no segment but some object gives P = 1, R = 0, F = 0
(also for the boundary measures) and ``overlap_f75 = 0``; segments but no object give
P = 0, R = 1, F = 0 and ``overlap_f75 = 0``; neither gives 1 for all seven. A ratio whose
denominator is zero otherwise (boundary pixels when every mask fills the image) is 1.

Where this module departs from the UOIS reference code, it says so: the UOIS code counts
"%75" with ``F > 0.75`` while its paper reports objects with F-measure ``>= 75 %``; this
module uses ``>=``. UOIS keeps Hungarian pairs with ``F = 0`` and adds their boundary
hits; this module drops them (they are not matches, and which of them the solver returns
is arbitrary). UOIS's ``seg2bmap`` boundaries mix inner and outer pixels; inner
boundaries are used here.

Passive baselines are scored, as in the paper, at their best time index
(:func:`best_over_time`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, fields
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray
from scipy import ndimage
from scipy.optimize import linear_sum_assignment

__all__ = [
    "Matching",
    "SegmentationScores",
    "best_over_time",
    "best_time_index",
    "default_boundary_tol_px",
    "default_min_visible_px",
    "match_segments",
    "score_segmentation",
    "unique_inverse",
]

DR_LOW = 0.5  # τ of DR_50, Sec. III-B
DR_HIGH = 0.75  # τ of DR_75, Sec. III-B
UOIS_F_THRESHOLD = 0.75  # overlap F-measure of the UOIS "%75" figure

# Labels up to this value are compacted with a lookup table (O(N)); larger ones with
# np.unique (O(N log N)), so that a stray huge label cannot allocate a huge table.
_LUT_MAX_LABEL = 1 << 20
# Exact Euclidean distances are square roots of integers; this absorbs float32 rounding
# without admitting the next larger distance.
_DIST_EPS = 1e-3


def default_min_visible_px(shape: tuple[int, int]) -> int:
    """Default visibility threshold: ``max(50, ceil(H * W / 5000))`` pixels.

    Parameters
    ----------
    shape : tuple of int
        ``(H, W)`` of the label images.

    Returns
    -------
    int
        Ground-truth objects with fewer visible pixels are left out of evaluation.
    """
    h, w = shape
    return max(50, -(-(h * w) // 5000))


def default_boundary_tol_px(shape: tuple[int, int]) -> float:
    """Default boundary tolerance of UOIS: ``ceil(0.003 * hypot(H, W))`` pixels.

    Parameters
    ----------
    shape : tuple of int
        ``(H, W)`` of the label images.

    Returns
    -------
    float
        Distance in pixels within which two boundary pixels match.
    """
    h, w = shape
    return float(math.ceil(0.003 * math.hypot(h, w)))


@dataclass(frozen=True, eq=False)  # eq=False: holds an array, compared by identity
class Matching:
    """One-to-one matching of predicted segments to evaluated ground-truth objects by IoU."""

    gt_labels: tuple[int, ...]  # evaluated ground-truth labels, ascending (G of them)
    excluded_gt_labels: tuple[int, ...]  # ground-truth labels below min_visible_px, ascending
    pred_labels: tuple[int, ...]  # evaluated predicted labels, ascending (P of them)
    iou_matrix: NDArray[np.float64]  # (P, G) IoU of pred_labels[i] with gt_labels[j]
    matched_pred: tuple[int, ...]  # per gt_labels entry, its matched predicted label; 0 = none
    per_object_iou: tuple[float, ...]  # per gt_labels entry, IoU with its match; 0 = none
    min_visible_px: int  # visibility threshold that was applied, pixels

    @property
    def pairs(self) -> tuple[tuple[int, int], ...]:
        """Matched ``(pred_label, gt_label)`` pairs, in ``gt_labels`` order."""
        return tuple((p, g) for p, g in zip(self.matched_pred, self.gt_labels, strict=True) if p)


@dataclass(frozen=True)
class SegmentationScores:
    """Scores of one predicted label image against its ground truth (module docstring)."""

    iou: float  # mean IoU over evaluated objects, 0 for unmatched ones; NaN if no object
    dr50: float  # fraction of evaluated objects with IoU >= 0.5 (DR_50); NaN if no object
    dr75: float  # fraction of evaluated objects with IoU >= 0.75 (DR_75); NaN if no object
    iou_s: float  # mean IoU of objects with IoU >= 0.5 (IoU_s); NaN if there are none
    objects: int  # number of evaluated ground-truth objects
    segments: int  # number of evaluated predicted segments (at least one non-void pixel)
    excluded_objects: int  # ground-truth objects left out by the visibility rule
    gt_labels: tuple[int, ...]  # evaluated ground-truth labels, ascending
    per_object_iou: tuple[float, ...]  # IoU of each gt_labels entry with its matched segment
    overlap_precision: float  # UOIS overlap precision
    overlap_recall: float  # UOIS overlap recall
    overlap_f: float  # UOIS overlap F-measure
    boundary_precision: float  # UOIS boundary precision
    boundary_recall: float  # UOIS boundary recall
    boundary_f: float  # UOIS boundary F-measure
    overlap_f75: float  # UOIS "%75": fraction of objects matched with overlap F >= 0.75

    def to_dict(self) -> dict[str, Any]:
        """JSON-friendly form: tuples become lists and NaN becomes ``None``."""
        out: dict[str, Any] = {}
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, tuple):
                out[f.name] = [_json_number(v) for v in value]
            else:
                out[f.name] = _json_number(value)
        return out


def match_segments(
    pred: NDArray[np.integer],
    gt: NDArray[np.integer],
    *,
    min_visible_px: int | None = None,
) -> Matching:
    """Match predicted segments one-to-one to ground-truth objects, maximising total IoU.

    Parameters
    ----------
    pred : (H, W) integer ndarray
        Predicted label image, 0 = background, 1..K = segments.
    gt : (H, W) integer ndarray
        Ground-truth label image of the same frame, same shape and dtype as ``pred``.
    min_visible_px : int, optional
        Ground-truth objects with fewer pixels are excluded and their pixels void (module
        docstring). ``None`` uses :func:`default_min_visible_px`; 0 evaluates every object.

    Returns
    -------
    Matching
        The evaluated labels, the ``(P, G)`` IoU matrix and the matching. Pairs with
        IoU 0 are unmatched.

    Raises
    ------
    ValueError
        On a non-2-D or empty array, a non-integer dtype, a negative label, a shape or
        dtype mismatch between ``pred`` and ``gt``, or a negative ``min_visible_px``.
    """
    table = _overlap_table(pred, gt, min_visible_px=min_visible_px)
    return _match_by_iou(table)


def score_segmentation(
    pred: NDArray[np.integer],
    gt: NDArray[np.integer],
    *,
    min_visible_px: int | None = None,
    boundary_tol_px: float | None = None,
) -> SegmentationScores:
    """Score a predicted label image against the ground truth of the same frame.

    Parameters
    ----------
    pred : (H, W) integer ndarray
        Predicted label image, 0 = background, 1..K = segments.
    gt : (H, W) integer ndarray
        Ground-truth label image, same shape and dtype as ``pred``.
    min_visible_px : int, optional
        Visibility threshold for ground-truth objects, pixels; ``None`` uses
        :func:`default_min_visible_px`.
    boundary_tol_px : float, optional
        Distance within which boundary pixels match, pixels; ``None`` uses
        :func:`default_boundary_tol_px`.

    Returns
    -------
    SegmentationScores
        The paper's IoU, DR_50, DR_75, IoU_s and the UOIS overlap and boundary measures,
        defined in the module docstring.

    Raises
    ------
    ValueError
        As :func:`match_segments`, or on a negative or non-finite ``boundary_tol_px``.
    """
    table = _overlap_table(pred, gt, min_visible_px=min_visible_px)
    if boundary_tol_px is None:
        tol = default_boundary_tol_px(table.gt_index.shape)
    else:
        tol = float(boundary_tol_px)
        if not (math.isfinite(tol) and tol >= 0.0):
            raise ValueError(f"boundary_tol_px must be finite and >= 0, got {boundary_tol_px}")
    matching = _match_by_iou(table)

    n_obj = len(table.gt_labels)
    ious = np.asarray(matching.per_object_iou, dtype=np.float64)
    if n_obj:
        iou = float(ious.mean())
        dr50 = float(np.mean(ious >= DR_LOW))
        dr75 = float(np.mean(ious >= DR_HIGH))
        found = ious[ious >= DR_LOW]
        iou_s = float(found.mean()) if found.size else math.nan
    else:
        iou = dr50 = dr75 = iou_s = math.nan

    uois = _uois_measures(table, tol=tol)
    return SegmentationScores(
        iou=iou,
        dr50=dr50,
        dr75=dr75,
        iou_s=iou_s,
        objects=n_obj,
        segments=len(table.pred_labels),
        excluded_objects=len(table.excluded_gt_labels),
        gt_labels=tuple(int(g) for g in table.gt_labels),
        per_object_iou=matching.per_object_iou,
        **uois,
    )


def best_time_index(scores: Sequence[SegmentationScores]) -> int:
    """Index of the best scores of a sequence: highest ``iou``, ties broken by ``dr75``.

    This is how passive baselines are scored in the paper (Sec. III-B): each frame after
    every nudge, and the initial one, is scored, and the trial keeps the best time index.
    All reported numbers then come from that one frame rather than each metric taking its
    own maximum over frames. NaN (a frame with no evaluated object) ranks below any number;
    among full ties the earliest index wins.

    Parameters
    ----------
    scores : sequence of SegmentationScores
        Scores of the frames of one trial, in time order.

    Returns
    -------
    int
        Index into ``scores``.

    Raises
    ------
    ValueError
        If ``scores`` is empty.
    """
    if len(scores) == 0:
        raise ValueError("scores must hold at least one SegmentationScores, got an empty sequence")

    def key(i: int) -> tuple[float, float]:
        s = scores[i]
        return (_nan_low(s.iou), _nan_low(s.dr75))

    return max(range(len(scores)), key=key)


def best_over_time(scores: Sequence[SegmentationScores]) -> SegmentationScores:
    """The best scores of a sequence of frames, as chosen by :func:`best_time_index`.

    Parameters
    ----------
    scores : sequence of SegmentationScores
        Scores of the frames of one trial, in time order.

    Returns
    -------
    SegmentationScores
        The element of ``scores`` with the highest ``iou`` (ties: highest ``dr75``, then
        earliest).

    Raises
    ------
    ValueError
        If ``scores`` is empty.
    """
    return scores[best_time_index(scores)]


# --------------------------------------------------------------------------- internals


@dataclass(frozen=True, eq=False)
class _OverlapTable:
    """Joint pixel counts of a prediction and a ground truth, void pixels left out."""

    gt_labels: NDArray[np.int64]  # (G,) evaluated ground-truth labels
    excluded_gt_labels: NDArray[np.int64]  # (E,) excluded ground-truth labels
    pred_labels: NDArray[np.int64]  # (P,) evaluated predicted labels
    inter: NDArray[np.int64]  # (P, G) |c ∩ g|
    pred_area: NDArray[np.int64]  # (P,) non-void pixels of each segment
    gt_area: NDArray[np.int64]  # (G,) pixels of each object
    pred_index: NDArray[np.intp]  # (H, W) 0 = background or not evaluated, i + 1 = segment i
    gt_index: NDArray[np.intp]  # (H, W) 0 = background, j + 1 = object j, G + 1 = void
    min_visible_px: int


def _json_number(value: Any) -> Any:
    if isinstance(value, float) and math.isnan(value):
        return None
    return value


def _nan_low(x: float) -> float:
    return -math.inf if math.isnan(x) else x


def _check_label_image(a: Any, name: str) -> NDArray[np.integer]:
    # nudgeseg.perception.checks.check_labels with its messages, but neither bounded to
    # uint16 nor cast: scores take any non-negative integer labels and report them as
    # given (gt_labels), and pred and gt must share a dtype.
    if not isinstance(a, np.ndarray):
        raise ValueError(f"{name} must be a (H, W) uint16 numpy array, got {type(a).__name__}")
    if a.ndim != 2 or a.size == 0:
        raise ValueError(f"{name} must be a non-empty 2-D (H, W) array, got shape {a.shape}")
    if not np.issubdtype(a.dtype, np.integer):
        raise ValueError(f"{name} must have an integer dtype (uint16), got {a.dtype}")
    if np.issubdtype(a.dtype, np.signedinteger):
        low = int(a.min())
        if low < 0:
            raise ValueError(
                f"{name} has negative labels (min {low}); 0 is background, 1..K segments"
            )
    return a


def unique_inverse(img: NDArray[np.integer]) -> tuple[NDArray[Any], NDArray[np.intp]]:
    """``np.unique(img, return_inverse=True)`` of a label image: the sorted labels present
    and, for every pixel, the index of its label among them (``img``'s shape). Labels
    ``0..2**20`` go through a lookup table in O(N) instead of a sort (the same values);
    negative or larger ones fall back to ``np.unique``."""
    a = np.asarray(img)
    if a.size and np.issubdtype(a.dtype, np.integer):
        low, top = int(a.min()), int(a.max())
        if low >= 0 and top <= _LUT_MAX_LABEL:
            present = np.bincount(a.ravel().astype(np.intp, copy=False), minlength=1) > 0
            values = np.flatnonzero(present)
            lut = np.zeros(top + 1, dtype=np.intp)
            lut[values] = np.arange(values.size)
            return values.astype(a.dtype), lut[a]
    values, inverse = np.unique(a, return_inverse=True)
    return values, inverse.reshape(a.shape).astype(np.intp)


def _compact(img: NDArray[np.integer]) -> tuple[NDArray[np.int64], NDArray[np.int64], Any]:
    """Nonzero labels ``(n,)``, their pixel counts ``(n,)`` and an ``(H, W)`` index image.

    The index image holds 0 for background and ``i + 1`` for ``labels[i]``.
    """
    top = int(img.max())
    if top <= _LUT_MAX_LABEL:
        counts_all = np.bincount(img.ravel().astype(np.intp, copy=False), minlength=1)
        labels = np.flatnonzero(counts_all)
        labels = labels[labels > 0]
        lut = np.zeros(top + 1, dtype=np.intp)
        lut[labels] = np.arange(1, labels.size + 1)
        return labels.astype(np.int64), counts_all[labels].astype(np.int64), lut[img]
    uniq, inverse, counts = np.unique(img, return_inverse=True, return_counts=True)
    index = inverse.reshape(img.shape).astype(np.intp)
    if uniq[0] == 0:
        return uniq[1:].astype(np.int64), counts[1:].astype(np.int64), index
    return uniq.astype(np.int64), counts.astype(np.int64), index + 1


def _overlap_table(pred: Any, gt: Any, *, min_visible_px: int | None) -> _OverlapTable:
    pred = _check_label_image(pred, "pred")
    gt = _check_label_image(gt, "gt")
    if pred.shape != gt.shape:
        raise ValueError(f"pred shape {pred.shape} does not match gt shape {gt.shape}")
    if pred.dtype != gt.dtype:
        raise ValueError(f"pred dtype {pred.dtype} does not match gt dtype {gt.dtype}")
    if min_visible_px is None:
        threshold = default_min_visible_px(gt.shape)
    else:
        threshold = int(min_visible_px)
        if threshold != min_visible_px or threshold < 0:
            raise ValueError(f"min_visible_px must be an integer >= 0, got {min_visible_px}")

    gt_all, gt_counts, gt_idx_all = _compact(gt)
    keep = gt_counts >= threshold
    n_gt = int(keep.sum())
    # Evaluated objects get 1..G and every excluded one the single void index G + 1.
    gt_map = np.full(gt_all.size + 1, n_gt + 1, dtype=np.intp)
    gt_map[0] = 0
    gt_map[1:][keep] = np.arange(1, n_gt + 1)
    gt_index = gt_map[gt_idx_all]

    pred_all, _, pred_index = _compact(pred)
    n_cols = n_gt + 2
    joint = np.bincount(
        (pred_index * n_cols + gt_index).ravel(), minlength=(pred_all.size + 1) * n_cols
    ).reshape(pred_all.size + 1, n_cols)
    non_void_area = joint[1:, : n_gt + 1].sum(axis=1)
    seen = non_void_area > 0
    if not seen.all():
        # Segments lying wholly on void pixels are not evaluated; renumber the rest.
        pred_map = np.zeros(pred_all.size + 1, dtype=np.intp)
        pred_map[1:][seen] = np.arange(1, int(seen.sum()) + 1)
        pred_index = pred_map[pred_index]

    return _OverlapTable(
        gt_labels=gt_all[keep],
        excluded_gt_labels=gt_all[~keep],
        pred_labels=pred_all[seen],
        inter=joint[1:, 1 : n_gt + 1][seen].astype(np.int64),
        pred_area=non_void_area[seen].astype(np.int64),
        gt_area=gt_counts[keep],
        pred_index=pred_index,
        gt_index=gt_index,
        min_visible_px=threshold,
    )


def _iou_matrix(t: _OverlapTable) -> NDArray[np.float64]:
    union = t.pred_area[:, None] + t.gt_area[None, :] - t.inter
    return t.inter / np.maximum(union, 1)


def _match_by_iou(t: _OverlapTable) -> Matching:
    iou = _iou_matrix(t)
    n_gt = t.gt_labels.size
    matched = np.zeros(n_gt, dtype=np.int64)
    per_object = np.zeros(n_gt, dtype=np.float64)
    if iou.size:
        rows, cols = linear_sum_assignment(iou, maximize=True)
        hit = iou[rows, cols] > 0.0
        matched[cols[hit]] = t.pred_labels[rows[hit]]
        per_object[cols[hit]] = iou[rows[hit], cols[hit]]
    return Matching(
        gt_labels=tuple(int(g) for g in t.gt_labels),
        excluded_gt_labels=tuple(int(g) for g in t.excluded_gt_labels),
        pred_labels=tuple(int(p) for p in t.pred_labels),
        iou_matrix=iou,
        matched_pred=tuple(int(p) for p in matched),
        per_object_iou=tuple(float(v) for v in per_object),
        min_visible_px=t.min_visible_px,
    )


def _inner_boundary(index: NDArray[np.intp]) -> NDArray[np.bool_]:
    """Pixels with a 4-neighbour of a different index; pixels beyond the image do not count."""
    b = np.zeros(index.shape, dtype=bool)
    d = index[:, 1:] != index[:, :-1]
    b[:, 1:] |= d
    b[:, :-1] |= d
    d = index[1:, :] != index[:-1, :]
    b[1:, :] |= d
    b[:-1, :] |= d
    return b


def _count_within(src: NDArray[np.bool_], dst: NDArray[np.bool_], tol: float) -> int:
    """Number of ``src`` pixels within Euclidean distance ``tol`` of a ``dst`` pixel."""
    if not src.any() or not dst.any():
        return 0
    # distanceTransform measures the distance to the nearest zero pixel.
    dist = cv2.distanceTransform((~dst).astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    return int(np.count_nonzero(dist[src] <= tol + _DIST_EPS))


def _ratio(num: float, den: float) -> float:
    return num / den if den > 0 else 1.0


def _f_measure(p: float, r: float) -> float:
    return 2.0 * p * r / (p + r) if p + r > 0 else 0.0


def _uois_measures(t: _OverlapTable, *, tol: float) -> dict[str, float]:
    n_pred, n_gt = t.pred_labels.size, t.gt_labels.size
    if n_pred == 0 or n_gt == 0:
        # UOIS edge cases: all misses, all false alarms, or correctly nothing.
        p, r = (1.0, 0.0) if n_gt else ((0.0, 1.0) if n_pred else (1.0, 1.0))
        f = 1.0 if n_pred == n_gt == 0 else 0.0
        return {
            "overlap_precision": p,
            "overlap_recall": r,
            "overlap_f": f,
            "boundary_precision": p,
            "boundary_recall": r,
            "boundary_f": f,
            "overlap_f75": f,
        }

    fmat = 2.0 * t.inter / (t.pred_area[:, None] + t.gt_area[None, :])
    rows, cols = linear_sum_assignment(fmat, maximize=True)
    hit = fmat[rows, cols] > 0.0
    rows, cols = rows[hit], cols[hit]

    tp = float(t.inter[rows, cols].sum())
    precision = tp / float(t.pred_area.sum())
    recall = tp / float(t.gt_area.sum())
    f75 = float(np.count_nonzero(fmat[rows, cols] >= UOIS_F_THRESHOLD)) / n_gt

    void = t.gt_index == n_gt + 1
    pred_b = _inner_boundary(t.pred_index) & (t.pred_index > 0) & ~void
    gt_b = _inner_boundary(t.gt_index) & (t.gt_index > 0) & ~void
    pred_b_total = float(np.count_nonzero(pred_b))
    gt_b_total = float(np.count_nonzero(gt_b))

    # Bounding boxes of each segment / object: both boundaries of a pair lie inside the
    # union of the two boxes, so distances computed on that crop are exact.
    pred_boxes = ndimage.find_objects(t.pred_index)
    gt_boxes = ndimage.find_objects(t.gt_index)
    b_prec_tp = 0
    b_rec_tp = 0
    for i, j in zip(rows.tolist(), cols.tolist(), strict=True):
        pb, gb = pred_boxes[i], gt_boxes[j]
        assert pb is not None and gb is not None  # both have pixels: they overlap
        crop = (
            slice(min(pb[0].start, gb[0].start), max(pb[0].stop, gb[0].stop)),
            slice(min(pb[1].start, gb[1].start), max(pb[1].stop, gb[1].stop)),
        )
        c_b = pred_b[crop] & (t.pred_index[crop] == i + 1)
        g_b = gt_b[crop] & (t.gt_index[crop] == j + 1)
        b_prec_tp += _count_within(c_b, g_b, tol)
        b_rec_tp += _count_within(g_b, c_b, tol)

    b_precision = _ratio(b_prec_tp, pred_b_total)
    b_recall = _ratio(b_rec_tp, gt_b_total)
    return {
        "overlap_precision": precision,
        "overlap_recall": recall,
        "overlap_f": _f_measure(precision, recall),
        "boundary_precision": b_precision,
        "boundary_recall": b_recall,
        "boundary_f": _f_measure(b_precision, b_recall),
        "overlap_f75": f75,
    }
