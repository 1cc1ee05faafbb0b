"""Segment propagation and mask refinement (Sec. II-B-2, Algorithm 1).

After nudge ``i`` the hypothesis ``H_i`` is propagated to the frame ``j`` taken after the
nudge by warping it with the flow ``i -> j`` (``Ĥ_j``, :func:`warp_labels`), and merged
with the motion clusters of that nudge (:func:`refine`). :func:`mean_iou` compares two
hypotheses; the loop's termination test (Sec. II-C) is built on it.

How we read Algorithm 1
-----------------------
The algorithm, as printed, tests ``ᵏH_j ∩ ᵏĤ_j > τ_H`` and then either "updates" the
masks (``ᵏĤ_j → ᵏ⁺¹H_j`` and ``ᵏH_j → max(ᵏĤ_j, ᵏH_j) − (ᵏĤ_j ∩ ᵏH_j)``) or "creates a
new H"; the text adds that the updated masks come from ``ᵏH_j ∪ ᵏĤ_j``. For binary
masks ``max(A, B) = A ∪ B``, so ``max(A, B) − (A ∩ B)`` is the symmetric difference. We
read ``ᵏH_j`` as a new motion cluster of nudge ``j`` and ``ᵏĤ_j`` as a propagated
segment, and give every line a physical meaning:

``if ᵏH_j ∩ ᵏĤ_j > τ_H``
    A cluster *matches* a propagated segment when their overlap, measured as
    ``|A ∩ B| / min(|A|, |B|)``, exceeds ``τ_H``. The overlap is taken relative to the
    *smaller* mask because the case Algorithm 1 exists for is an under-segmented
    propagated segment (two objects) of which one object moved: the cluster then lies
    inside the segment, intersection-over-smaller is ~1 while the IoU is only ~0.5.
``ᵏĤ_j → ᵏ⁺¹H_j`` ("update masks", with the text's ``H ∪ Ĥ``)
    The matching cluster is the segment's new mask, united with the part of the old
    segment that moved *with* it. Whether a part of the old segment moved with the
    cluster is decided from the flow: its median flow differs from the cluster's by at
    most ``same_motion_px + same_motion_rel * |cluster's median flow|``. That keeps
    the holes and ragged rims that the clustering leaves on an object (its flow is the
    object's, but the clustering dropped it as noise) in the segment, so the mask does
    not fray from one nudge to the next. If several clusters match one segment, each
    becomes its own segment; the largest keeps the segment's identity, the others are
    *split* off it.
``ᵏH_j → max(ᵏĤ_j, ᵏH_j) − (ᵏĤ_j ∩ ᵏH_j)``
    Of the symmetric difference, the part of the cluster outside the old segment is
    already in the cluster; the part of the old segment that the cluster did not cover
    and that did *not* move with it, is what the nudge showed to be a different object.
    It becomes a separate segment (this is how a later nudge splits an under-segmented
    pair), after a morphological opening and only as connected pieces of at least
    ``min_area_px``, so slivers do not turn into segments. Without a flow, every
    uncovered part counts as not having moved with the cluster.
``else ᵏĤ_j → ᵏ⁺¹H_j`` ("create new H")
    A cluster that matches no propagated segment is a new segment.

Two cases the algorithm does not spell out:

- A propagated segment that no cluster matches is *kept* (its object did not move, and
  the hypothesis has memory), except for the pixels a cluster now claims: current
  motion evidence outranks the warped past.
- A matching cluster never merges segments that are already separate. If it matches
  several propagated segments, or matches one and also covers a solid part (at least
  ``min_area_px`` after the opening) of another, it is divided between those segments:
  each pixel goes to the segment it lies in, pixels on no segment to the nearest one.
  The rest of a segment that lost a part this way is then treated like the uncovered
  part of a matched segment (kept with it if it moved with it, split off if not). Two
  objects in contact are routinely pushed together, so a common motion is weak evidence
  that they are one object, whereas a past *different* motion is strong evidence that
  they are two. The price is that an over-segmentation is never merged again.

Two of these readings go beyond the algorithm as printed, and each has a switch in
:class:`MaskConfig` (default on) that restores the printed version:

- ``moved_with=False``: no part of a matched segment is kept with its cluster for having
  moved with it; the whole uncovered part of the segment (the old-only part of the
  symmetric difference) is split off, as if no flow were given.
- ``divide_clusters=False``: a cluster is never divided. If it matches one or more
  segments it "updates" the one it shares the most pixels with (largest
  ``|ᵏH_j ∩ ᵏĤ_j|``, ties to the lower label), i.e. that segment's new mask is the
  whole cluster; every other segment the cluster overlaps keeps what the cluster does not
  claim, as an unmatched segment does. Several clusters matching one segment still each
  become a segment (the largest updates it, the others are split off).
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Literal

import cv2
import numpy as np
from numpy.typing import NDArray
from scipy import ndimage
from scipy.optimize import linear_sum_assignment

from nudgeseg.perception.affine import MIN_SAMPLES, AffineMotion
from nudgeseg.perception.checks import (
    MIN_OBJECT_AREA_PX,
    check_flow,
    check_image,
    check_labels,
    check_mask,
)
from nudgeseg.perception.morphology import (
    Box,
    bounding_box,
    disk,
    holes,
    isin_labels,
    open_mask,
    segment_windows,
)

__all__ = [
    "MaskConfig",
    "SegmentEvent",
    "Refinement",
    "SegmentHistory",
    "ForwardMap",
    "forward_map",
    "warp_labels",
    "warp_mask",
    "warp_values",
    "warp_flow",
    "overlap_matrix",
    "refine",
    "refine_hypothesis",
    "iou_matrix",
    "mean_iou",
    "labels_present",
    "relabel_sequential",
    "MotionEvidence",
    "join_convex",
    "rim_contact",
    "solidity",
    "merge_by_motion",
    "regularize",
]

Action = Literal["created", "updated", "split", "kept"]
#: A cluster's part in Algorithm 1: (mask, propagated label it updates or 0, cluster label).
_Piece = tuple[NDArray[np.bool_], int, int]


@dataclass(frozen=True)
class MaskConfig:
    """Knobs of mask propagation and refinement (Sec. II-B-2, Algorithm 1)."""

    tau_h: float = 0.5  # τ_H, match threshold on |A ∩ B| / min(|A|, |B|), in (0, 1)
    open_radius_px: int = 3  # opening of remainders: slivers thinner than ~2r+1 px go
    close_radius_px: int = 1  # hole filling after forward splatting in warp_labels, px
    same_motion_px: float = 1.0  # a remainder moved with a cluster if their median flows
    same_motion_rel: float = 0.3  # differ by <= same_motion_px + same_motion_rel * |cluster's|
    # Evidence-based merging of segments, :func:`merge_by_motion` (not in the paper).
    merge: bool = True  # merge adjacent segments that moved together and never apart
    # Only a pair with a segment whose boundary this nudge drew (created or split) may
    # merge: two established segments pushed together are more often two objects.
    merge_new_only: bool = False
    motion_erode_px: int = 4  # segment interiors (eroded this much) carry the motion, px
    min_motion_samples: int = 25  # interior flow samples (stride 2) for a reliable motion
    moved_px: float = 1.0  # a segment moved in a nudge if its median motion is >= this, px
    static_px: float = 0.5  # and it stayed if its median motion is <= this, px
    same_gap_px: float = 0.75  # motion gap across the shared edge at most this -> one body, px
    distinct_gap_px: float = 1.5  # gap above distinct_gap_px + distinct_gap_rel * |motion|
    distinct_gap_rel: float = 0.15  # -> the two moved apart (never merged again)
    # Weighed evidence (not in the paper, beyond the merge addition): a gap above the
    # tolerance vetoes a merge for good only if it exceeds it by distinct_strong_factor;
    # a smaller excess, and "moved" against the assumed "stayed" of a segment born
    # later, are weak evidence of two bodies, which one-body nudges (gap <= same_gap_px)
    # outvote. False: every gap above the tolerance and every differing state vetoes.
    weigh_evidence: bool = True
    distinct_strong_factor: float = 2.0
    # Weak evidence of two bodies that one "moved" against an "assumed stayed" gives, in
    # one-body nudges: 0.5 lets one nudge that showed one body outvote it.
    assumed_apart_weight: float = 0.5
    adjacency_px: int = 3  # segments closer than this are neighbours, px
    # Addition (None = off): the gap across a shared edge is measured with affine models
    # fitted to each segment's interior within this many pixels of the edge, not to the
    # whole interior. A rolling can or a turning box does not move as one affine flow in
    # the image, so a model of the whole part misses at the cut by more than the
    # one-body bound even when the two parts are one rigid body; near the cut the flow
    # is close to affine. Falls back to the whole interior with too few samples there.
    # Tried at 12 px on tuning seeds 0-59: IoU +0.019 (YCB), -0.009 (YCB-attached),
    # +0.008 (GrassMoss), -0.011 (Rocks), all inside +-0.03 (docs/issue10.md).
    seam_band_px: int | None = None
    # Shape regularisation of every refined segment, :func:`regularize` (not in the paper).
    regularize: bool = True  # False: regularize() returns its input (as in the paper)
    fill_holes: bool = True  # fill the holes of a segment that no other segment occupies
    smooth_radius_px: int = 2  # opening that removes spurs and speckle from a segment, px
    # Additions to Algorithm 1 (not in the paper; see the module docstring).
    # Uncovered parts of a matched segment that moved with its cluster (affine test) stay
    # with it; False: every uncovered part is split off, as printed.
    moved_with: bool = True
    # A cluster matching several segments (or covering a solid part of another) is
    # divided among them; False: it updates the one it overlaps most, as printed.
    divide_clusters: bool = True
    # Addition (None = off): in the final hypothesis, two touching segments whose union
    # is at least this convex (solidity: area over the convex hull's area plus half its
    # perimeter, the hull of pixel centres being half a pixel short all round), and at
    # least as convex as either part, are joined unless the nudges kept them apart
    # (strong evidence, or weak evidence of join_max_apart nudges or more; see
    # join_convex). A can cut into its lid and its label, or a box into two faces, is
    # a convex whole; two objects side by side rarely are. 0.85 on tuning seeds 30-89
    # (the same trajectories, so exact pairs): IoU +0.005 YCB, +0.005 YCB-attached,
    # +0.001 GrassMoss, +0.002 Rocks, +0.006 ycb-more (docs/issue10.md).
    join_solidity: float | None = 0.85
    join_max_apart: float = 1.0
    # Also joined (None = off): a touching pair with that same lack of evidence whose
    # smaller segment has at least this share of its rim within adjacency_px of the
    # other, however convex the union. A face or a sliver that the clustering cut off
    # an object lies along it (the union's solidity then often falls below the bound:
    # the sliver is ragged); two objects side by side touch along one side. YCB tuning
    # seeds 0-39, the touching final pairs no nudge showed apart: of 54 pairs of one
    # object 15 had a share >= 0.4, of 22 pairs of two objects none (at most 0.39).
    # The pair must also have moved in one nudge at least once, and its union's
    # solidity be at least join_contact_solidity (GrassMoss and YCB-attached seeds
    # 0-59 had 7 pairs of two objects with a share >= 0.4; these two tests leave 2).
    join_contact: float | None = None
    join_contact_solidity: float = 0.8
    # Also joined (None = off): a touching pair with that same lack of evidence whose
    # shared boundary is no image edge: the median gradient of the final frame (Sobel of
    # the image blurred by a Gaussian of JOIN_EDGE_SIGMA_PX, grey levels a pixel) over
    # its contact pixels is below join_edge_grad and below join_edge_ratio times the
    # weaker of the two segments' own rims, and the two were seen moving in the same
    # nudge at least join_edge_together times. Dense flow fails on an object's
    # untextured parts, and the clustering cuts the object there; two objects meet at
    # an occluding edge, which the image shows (two objects of one grey that never
    # moved together are what the last test keeps apart). YCB tuning seeds 0-59, the
    # final hypothesis' touching pairs that no nudge kept apart: of 77 pairs of one
    # object 30 had a boundary under 3 grey levels a pixel and 0.7 of the weaker rim, of
    # 29 pairs of two objects 2 (GrassMoss seeds 0-59, all textured: 1 and 0). The same
    # trajectories, so exact pairs: IoU YCB +0.009 (seeds 0-59) and +0.003 (60-99),
    # YCB-attached +0.003, ycb-more 0.000, GrassMoss 0.000, Rocks -0.002 (one trial: two
    # rocks with a faint crevice between them) on seeds 60-99 (docs/issue10.md).
    join_edge_grad: float | None = 3.0
    join_edge_ratio: float = 0.7
    join_edge_together: int = 1

    def __post_init__(self) -> None:
        if not 0.0 < self.tau_h < 1.0:
            raise ValueError(f"tau_h must be in (0, 1), got {self.tau_h}")
        if self.open_radius_px < 0 or self.close_radius_px < 0:
            raise ValueError("open_radius_px and close_radius_px must be >= 0")
        if self.same_motion_px < 0 or self.same_motion_rel < 0:
            raise ValueError("same_motion_px and same_motion_rel must be >= 0")
        if not self.assumed_apart_weight >= 0.0:
            raise ValueError(f"assumed_apart_weight must be >= 0, got {self.assumed_apart_weight}")
        if self.join_solidity is not None and not 0.0 < self.join_solidity <= 1.0:
            raise ValueError(f"join_solidity must be in (0, 1] or None, got {self.join_solidity}")
        if self.join_edge_grad is not None and not self.join_edge_grad > 0.0:
            raise ValueError(f"join_edge_grad must be > 0 or None, got {self.join_edge_grad}")
        if not self.join_edge_ratio > 0.0:
            raise ValueError(f"join_edge_ratio must be > 0, got {self.join_edge_ratio}")
        if self.join_edge_together < 0:
            raise ValueError(f"join_edge_together must be >= 0, got {self.join_edge_together}")
        if self.join_contact is not None and not 0.0 < self.join_contact <= 1.0:
            raise ValueError(f"join_contact must be in (0, 1] or None, got {self.join_contact}")
        if not 0.0 <= self.join_contact_solidity <= 1.0:
            raise ValueError(
                f"join_contact_solidity must be in [0, 1], got {self.join_contact_solidity}"
            )
        if self.seam_band_px is not None and self.seam_band_px < 1:
            raise ValueError(f"seam_band_px must be >= 1 or None, got {self.seam_band_px}")
        if not self.distinct_strong_factor > 1.0:
            raise ValueError(
                f"distinct_strong_factor must be > 1, got {self.distinct_strong_factor}"
            )


@dataclass(frozen=True)
class SegmentEvent:
    """What happened to one segment of a refined hypothesis."""

    label: int  # label in the refined hypothesis H_j
    action: Action  # created (new H), updated (cluster replaced it), split (off a parent), kept
    parents: tuple[int, ...]  # labels in the propagated hypothesis Ĥ_j it descends from
    cluster: int  # label of the motion cluster it came from, 0 if none
    area: int  # pixels in H_j
    step: int = -1  # loop step that produced it, -1 outside the loop


@dataclass(frozen=True)
class Refinement:
    """Output of :func:`refine_hypothesis`: the hypothesis and one event per segment."""

    labels: NDArray[np.uint16]  # (H, W) refined hypothesis H_j, 1..K sequential
    events: tuple[SegmentEvent, ...]  # one per label 1..K, in label order


@dataclass
class SegmentHistory:
    """Which step created, updated, split or kept each segment, step after step."""

    events: list[SegmentEvent] = field(default_factory=list)

    def add(self, events: Iterable[SegmentEvent]) -> None:
        """Append the events of one step."""
        self.events.extend(events)

    def at(self, step: int) -> list[SegmentEvent]:
        """Events of ``step``, in label order."""
        return [e for e in self.events if e.step == step]

    def _by_step(self) -> dict[int, dict[int, SegmentEvent]]:
        """The events by step, then by label."""
        by_step: dict[int, dict[int, SegmentEvent]] = {}
        for e in self.events:
            by_step.setdefault(e.step, {})[e.label] = e
        return by_step

    def merged(self) -> set[int]:
        """The segments of the latest step with a merge among their ancestors: an event
        with more than one parent (merging by motion joined segments into it), in that
        step or, through the parents, in any earlier one."""
        by_step = self._by_step()
        merged: dict[int, bool] = {}
        for step in sorted(by_step):
            before = merged
            merged = {
                label: len(e.parents) > 1 or any(before.get(p, False) for p in e.parents)
                for label, e in by_step[step].items()
            }
        return {k for k, v in merged.items() if v}

    def origin(self, step: int, label: int) -> SegmentEvent | None:
        """The event that first created segment ``label`` of ``step`` (following parents).

        Follows the first parent back through earlier steps until an event with no
        parent, i.e. the nudge whose motion first revealed the segment.
        """
        by_step = self._by_step()
        steps = sorted(s for s in by_step if s <= step)
        current = by_step.get(step, {}).get(label)
        if current is None:
            return None
        idx = steps.index(step)
        while current.parents and idx > 0:
            idx -= 1
            prev = by_step[steps[idx]].get(current.parents[0])
            if prev is None:
                break
            current = prev
        return current


# --------------------------------------------------------------------------- warping


@dataclass(frozen=True)
class ForwardMap:
    """Where forward splatting by one flow sends every pixel of its grid.

    A step warps many masks and label images by the same flow (the hypothesis, the
    clusters, the pile, the belief's masks, the convergence window); the rounding and
    the collision keys are computed here once, and every warp only looks them up.
    Build it with :func:`forward_map`; :func:`warp_labels` and :func:`warp_mask` take
    it wherever they take a flow.
    """

    shape: tuple[int, int]  # (H, W) of the grid
    target: NDArray[np.int64]  # (H * W,) flat index of round(p + f(p)), -1 off the grid
    # (H * W,) collision key of each source: |f(p)| to 1/64 px, times H * W, plus p.
    key: NDArray[np.int64]


def forward_map(flow: NDArray[np.floating]) -> ForwardMap:
    """The :class:`ForwardMap` of an (H, W, 2) flow, ``(dx, dy)`` pixels."""
    flow = check_flow("flow", flow)
    return _forward_map(flow)


def _forward_map(
    flow: NDArray[np.floating], sources: NDArray[np.bool_] | None = None
) -> ForwardMap:
    """:func:`forward_map` without the checks; with ``sources`` only their pixels are
    mapped (the others get target -1), at a cost that follows their number."""
    h, w = flow.shape[:2]
    n = h * w
    f = np.asarray(flow, dtype=np.float32)
    if sources is None:
        fx, fy = np.ascontiguousarray(f[..., 0]), np.ascontiguousarray(f[..., 1])
        tu = np.rint(fx + np.arange(w, dtype=np.float32)).astype(np.int64).ravel()
        tv = np.rint(fy + np.arange(h, dtype=np.float32)[:, None]).astype(np.int64).ravel()
        idx = np.arange(n, dtype=np.int64)
    else:
        idx = np.flatnonzero(sources)
        g = f.reshape(n, 2)[idx]
        fx, fy = np.ascontiguousarray(g[:, 0]), np.ascontiguousarray(g[:, 1])
        vi, ui = np.divmod(idx, w)
        tu = np.rint(fx + ui.astype(np.float32)).astype(np.int64)
        tv = np.rint(fy + vi.astype(np.float32)).astype(np.int64)
    inside = (tu >= 0) & (tu < w) & (tv >= 0) & (tv < h)
    target = np.where(inside, tv * w + tu, -1)
    # numpy, not cv2.magnitude, whose last bit moves with the buffers' addresses
    # (flow.flow_magnitude): the collision keys must not depend on the process's history.
    magnitude = np.sqrt(fx * fx + fy * fy).ravel()
    key = np.rint(64.0 * magnitude).astype(np.int64) * n + idx
    if sources is None:
        return ForwardMap((h, w), target, key)
    full_target, full_key = np.full(n, -1, np.int64), np.zeros(n, np.int64)
    full_target[idx], full_key[idx] = target, key
    return ForwardMap((h, w), full_target, full_key)


def _as_map(flow: NDArray[np.floating] | ForwardMap, sources: NDArray[np.bool_]) -> ForwardMap:
    """``flow`` as a :class:`ForwardMap` on the grid of ``sources`` (checked); a bare flow
    is mapped at the ``sources`` pixels only, so a one-off warp costs what they do."""
    shape = tuple(sources.shape)
    if isinstance(flow, ForwardMap):
        if flow.shape != shape:
            raise ValueError(f"forward map has shape {flow.shape}, the mask {shape}")
        return flow
    return _forward_map(check_flow("flow", flow, shape=shape), sources)


def _splat_sources(
    fmap: ForwardMap, sources: NDArray[np.bool_]
) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """Forward splatting ``p -> round(p + f(p))`` of the ``sources`` pixels.

    Returns the flat indices ``(targets, winners)`` of every target pixel of the
    ``(H, W)`` grid that some source landed on, and of the source pixel that won it.
    Where several sources land on one pixel, the one with the largest flow magnitude
    (to 1/64 px; ties to the later pixel in raster order) wins: in a nudge it is the
    pushed object that moves most, and a pushed object slides over, not under, what it
    pushes against.
    """
    idx = np.flatnonzero(sources)
    tgt = fmap.target[idx]
    inside = tgt >= 0
    idx, tgt = idx[inside], tgt[inside]
    if idx.size == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    n = fmap.target.size
    # One integer key orders by magnitude, then source index; the unbuffered maximum
    # keeps the winner per target deterministically (plain fancy assignment with
    # repeated indices does not promise which write survives), and is ~30x faster than
    # sorting.
    best = np.full(n, -1, dtype=np.int64)
    np.maximum.at(best, tgt, fmap.key[idx])
    hit = np.flatnonzero(best >= 0)
    return hit, best[hit] % n


def warp_labels(
    labels: NDArray[np.integer],
    flow: NDArray[np.floating] | ForwardMap,
    *,
    close_radius_px: int = MaskConfig.close_radius_px,
) -> NDArray[np.uint16]:
    """Propagate a label image from frame ``i`` to frame ``j`` with the flow ``i -> j``.

    Forward splatting: every labelled pixel ``p`` moves to ``round(p + f(p))``
    (collisions go to the larger motion). Inverse warping would need the flow
    ``j -> i``, which the loop does not compute. Splatting leaves one-pixel holes where
    the flow stretches or is noisy; each label is closed morphologically with a disk
    of ``close_radius_px``, and the closing may only fill pixels no label reached, so
    segments never grow into each other. Pixels that leave the image are dropped.

    Parameters
    ----------
    labels : (H, W) uint16 hypothesis in frame ``i``, 0 = background.
    flow : (H, W, 2) float, ``(dx, dy)`` pixels from frame ``i`` to frame ``j``, or its
        :class:`ForwardMap`.
    close_radius_px : hole-filling radius, pixels; 0 disables it.

    Returns
    -------
    (H, W) uint16 labels in frame ``j`` (same label values).
    """
    labels = check_labels("labels", labels)
    return _warp_labels(labels, _as_map(flow, labels > 0), close_radius_px)


def _warp_labels(
    labels: NDArray[np.uint16], fmap: ForwardMap, close_radius_px: int
) -> NDArray[np.uint16]:
    """:func:`warp_labels` without the input checks."""
    tgt, src = _splat_sources(fmap, labels > 0)
    h, w = labels.shape
    out = np.zeros((h, w), np.uint16)
    out.ravel()[tgt] = labels.ravel()[src]
    _close_each(out, close_radius_px)
    return out


def _close_each(out: NDArray[np.uint16], close_radius_px: int) -> None:
    """Close each label of ``out`` in place with a disk, filling only unlabelled pixels."""
    area = bounding_box(out > 0, margin_px=close_radius_px + 1)
    if close_radius_px > 0 and area is not None:
        # A disk (a cross at radius 1) rather than a square: a square also fills the
        # concave corner between two touching objects, and on the fake pile of the tests
        # that lowered the mean IoU (0.845 against 0.875 over 30 scenes). The price is
        # that a one-pixel gap in a segment's outermost row stays open.
        kernel = disk(close_radius_px)
        for k, box in segment_windows(out, close_radius_px + 1, area):
            _close_label(out[box], k, kernel)


def _close_label(win: NDArray[np.integer], k: int, kernel: NDArray[np.uint8]) -> None:
    """Close label ``k`` of the window ``win`` in place, filling only unlabelled pixels."""
    closed = cv2.morphologyEx((win == k).astype(np.uint8), cv2.MORPH_CLOSE, kernel)
    win[(closed > 0) & (win == 0)] = k


def warp_mask(
    mask: NDArray[np.bool_],
    flow: NDArray[np.floating] | ForwardMap,
    *,
    close_radius_px: int = MaskConfig.close_radius_px,
) -> NDArray[np.bool_]:
    """:func:`warp_labels` for a single boolean mask ``(H, W)`` (no collisions to
    settle: a pixel is in the warped mask if any pixel of the mask lands on it)."""
    mask = check_mask("mask", mask)
    fmap = _as_map(flow, mask)
    tgt = fmap.target[np.flatnonzero(mask)]
    out = np.zeros(mask.shape, np.uint8)
    out.ravel()[tgt[tgt >= 0]] = 1
    # _close_each for the one label: its window is the mask's box grown by the radius
    # (no need to look for the segments' boxes).
    area = bounding_box(out > 0, margin_px=close_radius_px + 1)
    if close_radius_px > 0 and area is not None:
        _close_label(out[area], 1, disk(close_radius_px))
    return out > 0


def warp_values(
    values: NDArray[np.floating],
    flow: NDArray[np.floating] | ForwardMap,
    *,
    fill_radius_px: int = 1,
) -> NDArray[np.float32]:
    """Carry a per-pixel quantity (a height map) from frame ``i`` to frame ``j``.

    The forward splatting of :func:`warp_labels` (collisions go to the larger motion),
    for the finite values of ``values``; pixels no finite value reached are NaN, except
    that each NaN pixel within ``fill_radius_px`` of reached pixels takes the largest of
    them (the one-pixel holes a stretching flow leaves, like the labels' closing).

    Parameters
    ----------
    values : (H, W) float, NaN where unknown.
    flow : (H, W, 2) flow ``i -> j``, pixels, or its :class:`ForwardMap`.
    fill_radius_px : hole-filling radius, pixels; 0 disables it.

    Returns
    -------
    (H, W) float32 in frame ``j``.
    """
    vals = np.asarray(values, dtype=np.float32)
    if vals.ndim != 2:
        raise ValueError(f"values must be an (H, W) array, got shape {vals.shape}")
    known = np.isfinite(vals)
    fmap = _as_map(flow, known)
    tgt, src = _splat_sources(fmap, known)
    out = np.full(vals.shape, np.nan, np.float32)
    out.ravel()[tgt] = vals.ravel()[src]
    if fill_radius_px > 0 and tgt.size:
        low = np.float32(np.nanmin(out)) - np.float32(1.0)
        grown = cv2.dilate(np.where(np.isfinite(out), out, low), disk(fill_radius_px))
        hole = ~np.isfinite(out) & (grown > low)
        out[hole] = grown[hole]
    return out


def warp_flow(
    flow: NDArray[np.floating],
    *,
    sources: NDArray[np.bool_] | None = None,
) -> tuple[NDArray[np.float32], NDArray[np.bool_]]:
    """Move a flow field ``i -> j`` onto the pixel grid of frame ``j``.

    Each vector is splatted to where it points, so that statistics of the motion of a
    segment of ``Ĥ_j`` (which lives in frame ``j``) can be read at the segment's pixels.

    Parameters
    ----------
    flow : (H, W, 2) float, ``(dx, dy)`` pixels from frame ``i`` to frame ``j``.
    sources : optional (H, W) bool, the vectors to move (e.g. those near the segments,
        or those that passed a reliability test); all if omitted.

    Returns
    -------
    flow_j : (H, W, 2) float32, the flow that arrived at each pixel of frame ``j``;
        zero where none did.
    valid : (H, W) bool, pixels some vector arrived at.
    """
    flow = check_flow("flow", flow)
    h, w = flow.shape[:2]
    if sources is None:
        sources = np.ones((h, w), dtype=bool)
    else:
        sources = check_mask("sources", sources, shape=(h, w))
    tgt, src = _splat_sources(_forward_map(flow, sources), sources)
    out = np.zeros((h * w, 2), dtype=np.float32)
    out[tgt] = flow.reshape(-1, 2)[src]
    valid = np.zeros(h * w, dtype=bool)
    valid[tgt] = True
    return out.reshape(h, w, 2), valid.reshape(h, w)


# ---------------------------------------------------------------------- comparisons


# Label images are uint16: their values are counted with bincount (one pass) rather than
# np.unique (a sort); the results are the same, in the same increasing order.


def labels_present(labels: NDArray[np.uint16]) -> NDArray[np.intp]:
    """The label values of ``labels`` (0 included if present), increasing."""
    return np.flatnonzero(np.bincount(labels.ravel(), minlength=1))


def _areas(labels: NDArray[np.uint16]) -> dict[int, int]:
    counts = np.bincount(labels.ravel(), minlength=1)
    ids = np.flatnonzero(counts[1:]) + 1
    return {int(k): int(counts[k]) for k in ids}


def _intersections(a: NDArray[np.uint16], b: NDArray[np.uint16]) -> dict[tuple[int, int], int]:
    both = (a > 0) & (b > 0)
    if not both.any():
        return {}
    aa, bb = a[both].astype(np.int64), b[both].astype(np.int64)
    width = int(bb.max()) + 1
    counts = np.bincount(aa * width + bb)
    codes = np.flatnonzero(counts)
    return {(int(c // width), int(c % width)): int(counts[c]) for c in codes}


def _pair_matrix(
    a: NDArray[np.uint16], b: NDArray[np.uint16], score: Callable[[int, int, int], float]
) -> tuple[NDArray[np.float64], list[int], list[int]]:
    """``score(|A ∩ B|, |A|, |B|)`` of every segment of ``a`` with every one of ``b``
    (0 where they do not intersect), and the label values of the rows and columns."""
    area_a, area_b = _areas(a), _areas(b)
    la, lb = sorted(area_a), sorted(area_b)
    ia = {k: i for i, k in enumerate(la)}
    ib = {k: i for i, k in enumerate(lb)}
    out = np.zeros((len(la), len(lb)))
    for (ka, kb), n in _intersections(a, b).items():
        out[ia[ka], ib[kb]] = score(n, area_a[ka], area_b[kb])
    return out, la, lb


def overlap_matrix(
    a: NDArray[np.integer], b: NDArray[np.integer]
) -> tuple[NDArray[np.float64], list[int], list[int]]:
    """Overlap ``|A ∩ B| / min(|A|, |B|)`` of every segment of ``a`` with every one of ``b``.

    Returns
    -------
    overlap : (Ka, Kb) float64 in [0, 1].
    labels_a, labels_b : the label values of the rows and columns.
    """
    a = check_labels("a", a)
    b = check_labels("b", b, shape=a.shape)
    return _pair_matrix(a, b, lambda n, area_a, area_b: n / min(area_a, area_b))


def iou_matrix(
    a: NDArray[np.integer], b: NDArray[np.integer]
) -> tuple[NDArray[np.float64], list[int], list[int]]:
    """IoU of every segment of ``a`` with every segment of ``b`` (Eq. (7)).

    Returns
    -------
    iou : (Ka, Kb) float64 in [0, 1].
    labels_a, labels_b : the label values of the rows and columns.
    """
    a = check_labels("labels_a", a)
    b = check_labels("labels_b", b, shape=a.shape)
    return _pair_matrix(a, b, lambda n, area_a, area_b: n / (area_a + area_b - n))


def mean_iou(labels_a: NDArray[np.integer], labels_b: NDArray[np.integer]) -> float:
    """Mean IoU of two hypotheses under the best one-to-one matching of their segments.

    Segments are matched by the Hungarian algorithm on the IoU matrix; the sum of the
    matched IoUs is divided by ``max(K_a, K_b)``, so a segment left unmatched in either
    hypothesis counts as IoU 0. Identical hypotheses give 1, disjoint ones 0, and two
    empty hypotheses 1 (they agree). Symmetric in its arguments.

    Parameters
    ----------
    labels_a, labels_b : (H, W) uint16 label images of the same shape, 0 = background.

    Returns
    -------
    Mean IoU in [0, 1].
    """
    iou, la, lb = iou_matrix(labels_a, labels_b)
    if not la and not lb:
        return 1.0
    if not la or not lb:
        return 0.0
    rows, cols = linear_sum_assignment(-iou)
    return float(iou[rows, cols].sum() / max(len(la), len(lb)))


def relabel_sequential(labels: NDArray[np.integer]) -> NDArray[np.uint16]:
    """Map the label values present to 1..K, keeping their order; 0 stays 0."""
    labels = check_labels("labels", labels)
    ids = labels_present(labels)
    lut = np.zeros(int(ids.max()) + 1, dtype=np.uint16)
    nz = ids[ids > 0]
    lut[nz] = np.arange(1, len(nz) + 1, dtype=np.uint16)
    return lut[labels]


# ------------------------------------------------------------------- Algorithm 1


def _pieces(mask: NDArray[np.bool_], *, min_area: int, open_radius: int) -> list[NDArray[np.bool_]]:
    """Connected components of ``mask`` after an opening, each of at least ``min_area``."""
    m = open_mask(mask.astype(np.uint8), open_radius)
    n, comp = cv2.connectedComponents(m, connectivity=8)
    out = []
    for i in range(1, n):
        piece = comp == i
        if np.count_nonzero(piece) >= min_area:
            out.append(piece)
    return out


def _piece_motion(
    mask: NDArray[np.bool_], flow: NDArray[np.floating], valid: NDArray[np.bool_] | None
) -> _SegmentMotion | None:
    """Affine motion of the valid flow in ``mask`` (every second pixel), or None."""
    box = bounding_box(mask)
    if box is None:
        return None
    sel = mask[box].copy() if valid is None else mask[box] & valid[box]
    return _sampled_motion(sel, box, flow, MIN_SAMPLES)


def refine_hypothesis(
    propagated: NDArray[np.integer],
    new_clusters: NDArray[np.integer],
    *,
    config: MaskConfig = MaskConfig(),
    flow: NDArray[np.floating] | None = None,
    flow_valid: NDArray[np.bool_] | None = None,
    step: int = -1,
    min_area_px: int = MIN_OBJECT_AREA_PX,
) -> Refinement:
    """Algorithm 1: merge the propagated hypothesis ``Ĥ_j`` with the clusters of nudge ``j``.

    See the module docstring for how each line of Algorithm 1 is read.

    Parameters
    ----------
    propagated : (H, W) uint16 ``Ĥ_j``, the previous hypothesis warped to frame ``j``.
    new_clusters : (H, W) uint16 motion clusters of nudge ``j`` in frame ``j``.
    config : refinement knobs.
    flow : optional (H, W, 2) float, the motion of nudge ``j`` (relative to the table) on
        the grid of frame ``j``, pixels; decides which uncovered parts of a matched
        segment moved with its cluster. Without it, none did.
    flow_valid : optional (H, W) bool, where ``flow`` is defined.
    step : step index written into the events.
    min_area_px : segments and split-off remainders smaller than this go, pixels.

    Returns
    -------
    :class:`Refinement` with labels 1..K (segments inheriting a propagated label first,
    in that label's order, then split-off ones, then new ones) and one
    :class:`SegmentEvent` per label.
    """
    prop = check_labels("propagated", propagated)
    clus = check_labels("new_clusters", new_clusters, shape=prop.shape)
    if flow is not None:
        flow = check_flow("flow", flow, shape=prop.shape)
    if flow_valid is not None:
        flow_valid = check_mask("flow_valid", flow_valid, shape=prop.shape)
    if min_area_px < 1:
        raise ValueError(f"min_area_px must be >= 1, got {min_area_px}")
    # Everything happens where the segments and clusters are: work on their bounding
    # box (all the mask operations below cost the area they run on).
    out = np.zeros(prop.shape, dtype=np.uint16)
    box = bounding_box((prop > 0) | (clus > 0), margin_px=config.open_radius_px + 2)
    if box is None:
        return Refinement(labels=out, events=())
    labels, events = _refine_in_box(
        prop[box],
        clus[box],
        config,
        None if flow is None else flow[box],
        None if flow_valid is None else flow_valid[box],
        step,
        min_area_px,
    )
    out[box] = labels
    return Refinement(labels=out, events=events)


def _refine_in_box(
    prop: NDArray[np.uint16],
    clus: NDArray[np.uint16],
    cfg: MaskConfig,
    flow: NDArray[np.floating] | None,
    flow_valid: NDArray[np.bool_] | None,
    step: int,
    min_area: int,
) -> tuple[NDArray[np.uint16], tuple[SegmentEvent, ...]]:
    """Algorithm 1 proper, on a crop that holds every segment and cluster."""
    clus_area = {k: a for k, a in _areas(clus).items() if a >= min_area}
    prop_area = _areas(prop)
    inter = _intersections(clus, prop)
    claimed = isin_labels(clus, clus_area) if clus_area else np.zeros(prop.shape, bool)

    # Matches of the if-branch of Algorithm 1: overlap over the smaller mask > τ_H.
    matches: dict[int, list[int]] = {c: [] for c in clus_area}
    for (c, p), n in inter.items():
        if c in clus_area and n / min(clus_area[c], prop_area[p]) > cfg.tau_h:
            matches[c].append(p)
    pieces: list[_Piece] = []
    for c in sorted(clus_area):
        pieces += _cluster_pieces(c, clus == c, sorted(matches[c]), prop, inter, cfg, min_area)
    if not cfg.moved_with:
        flow = None
    extra = _uncovered(prop, pieces, claimed, sorted(prop_area), cfg, min_area, flow, flow_valid)
    return _paint(_entries(pieces, extra), prop.shape, min_area, step)


def _cluster_pieces(
    c: int,
    cmask: NDArray[np.bool_],
    ps: list[int],
    prop: NDArray[np.uint16],
    inter: dict[tuple[int, int], int],
    cfg: MaskConfig,
    min_area: int,
) -> list[_Piece]:
    """The pieces of cluster ``c`` (mask ``cmask``) and the segments they update, given
    the segments ``ps`` it matches: one piece, or one per owner if it is divided."""
    if not ps:
        return [(cmask, 0, c)]  # "create new H"
    if not cfg.divide_clusters:
        # As printed: the cluster updates the segment it shares the most pixels with.
        return [(cmask, max(ps, key=lambda p: (inter[(c, p)], -p)), c)]
    # Unmatched segments of which the cluster covers a solid part (min_area_px after
    # an opening, so a rim or a sliver does not count) keep that part: the cluster
    # moving them together is no evidence that they are one object.
    solid = [
        q
        for (cc, q), n in inter.items()
        if cc == c
        and q not in ps
        and n >= min_area
        and _pieces(cmask & (prop == q), min_area=min_area, open_radius=cfg.open_radius_px)
    ]
    owners = ps + sorted(solid)
    if len(owners) <= 1:
        return [(cmask, ps[0], c)]  # "update masks"
    # Several owners: divide the cluster among them, each pixel to the segment it lies
    # in, cluster pixels on no owner to the nearest one.
    seeds = np.where(isin_labels(prop, owners), prop, 0)
    _, (iv, iu) = ndimage.distance_transform_edt(seeds == 0, return_indices=True)
    owner = seeds[iv, iu]
    out = []
    for p in owners:
        part = cmask & (owner == p)
        if part.any():
            out.append((part, p, c))
    return out


def _uncovered(
    prop: NDArray[np.uint16],
    pieces: list[_Piece],
    claimed: NDArray[np.bool_],
    segments: list[int],
    cfg: MaskConfig,
    min_area: int,
    flow: NDArray[np.floating] | None,
    flow_valid: NDArray[np.bool_] | None,
) -> list[tuple[NDArray[np.bool_], int, Action]]:
    """Uncovered parts of matched segments, Ĥ \\ H: those that moved with one of the
    segment's clusters join its piece in place (H ∪ Ĥ), and so do those whose flow is too
    unreliable to tell (no evidence against the segment's memory); the rest is the
    old-only part of the symmetric difference and is split off. Segments no cluster
    matched are kept, minus what clusters now claim. Without ``flow``, no part moved
    with a cluster."""
    matched_parents = {p for _, p, _ in pieces if p}
    extra: list[tuple[NDArray[np.bool_], int, Action]] = []
    for p in sorted(matched_parents):
        rest = (prop == p) & ~claimed
        if flow is not None:
            own = [q[0] for q in pieces if q[1] == p]
            _join_moved_with(rest, own, flow, flow_valid, cfg)
        for piece in _pieces(rest, min_area=min_area, open_radius=cfg.open_radius_px):
            extra.append((piece, p, "split"))
    # Propagated segments no cluster matched: memory, minus what clusters now claim.
    for p in segments:
        if p in matched_parents:
            continue
        kept = (prop == p) & ~claimed
        if np.count_nonzero(kept) >= min_area:
            extra.append((kept, p, "kept"))
    return extra


def _join_moved_with(
    rest: NDArray[np.bool_],
    own: list[NDArray[np.bool_]],
    flow: NDArray[np.floating],
    flow_valid: NDArray[np.bool_] | None,
    cfg: MaskConfig,
) -> None:
    """Move each connected part of ``rest`` that moved with one of the masks ``own`` (or
    whose flow is unreliable: to the largest) from ``rest`` into that mask, in place."""
    motions = [_piece_motion(m, flow, flow_valid) for m in own]
    main = int(np.argmax([np.count_nonzero(m) for m in own]))
    n, comp, stats, _ = cv2.connectedComponentsWithStats(rest.astype(np.uint8), connectivity=8)
    if n <= 1:
        return
    # The motions are fitted before any part moves, so the parts are independent: the
    # many that hold too few flow samples to tell (most are slivers) go to the largest
    # mask in one pass over the label image, the others one by one on their own box.
    samples = comp if flow_valid is None else comp[flow_valid]
    counts = np.bincount(samples.ravel(), minlength=n)
    few = counts < cfg.min_motion_samples
    few[0] = False
    if few.any():
        joined = few[comp]
        own[main] |= joined
        rest &= ~joined
    for i in np.flatnonzero(~few[1:]) + 1:
        x, y, bw, bh = (int(v) for v in stats[i, :4])
        box = (slice(y, y + bh), slice(x, x + bw))
        part_box = comp[box] == i
        sel = part_box if flow_valid is None else part_box & flow_valid[box]
        vs, us = np.nonzero(sel)
        pts = np.column_stack([us + x, vs + y]).astype(np.float64)
        f = flow[box][vs, us].astype(np.float64)
        best = _moved_with(motions, pts, f, cfg)
        if best >= 0:
            own[best][box] |= part_box
            rest[box] &= ~part_box


def _moved_with(
    motions: list[_SegmentMotion | None],
    pts: NDArray[np.float64],
    f: NDArray[np.float64],
    cfg: MaskConfig,
) -> int:
    """Index of the motion that predicts the flow ``f`` at ``pts`` best within the
    ``same_motion_*`` tolerance, or -1."""
    best, best_gap = -1, np.inf
    for qi, mq in enumerate(motions):
        if mq is None:
            continue
        # The cluster's own (affine) motion, carried to the part: a part of a rotating
        # object moves differently from the cluster's median but as its motion predicts.
        gap = float(np.median(np.linalg.norm(mq.motion.flow_at(pts) - f, axis=1)))
        tol = cfg.same_motion_px + cfg.same_motion_rel * mq.speed
        if gap <= tol and gap < best_gap:
            best, best_gap = qi, gap
    return best


def _entries(
    pieces: list[_Piece], extra: list[tuple[NDArray[np.bool_], int, Action]]
) -> list[tuple[NDArray[np.bool_], Action, int, int]]:
    """``(mask, action, parent, cluster)`` of every segment-to-be, in label order.

    Per parent, the largest cluster piece inherits it ("updated"); the other cluster
    pieces of that parent are "split" off it. Inherited segments come first in their
    parent's order, so colours stay put across steps.
    """
    entries: list[tuple[NDArray[np.bool_], Action, int, int]] = []
    by_parent: dict[int, list[_Piece]] = {}
    for q in pieces:
        by_parent.setdefault(q[1], []).append(q)
    for p, qs in by_parent.items():
        if p == 0:
            entries.extend((m, "created", 0, c) for m, _, c in qs)
            continue
        qs = sorted(qs, key=lambda q: -int(q[0].sum()))
        entries.append((qs[0][0], "updated", p, qs[0][2]))
        entries.extend((m, "split", p, c) for m, _, c in qs[1:])
    entries.extend((m, a, p, 0) for m, p, a in extra)
    rank = {"updated": 0, "kept": 0, "split": 1, "created": 2}
    entries.sort(key=lambda e: (rank[e[1]], e[2] if rank[e[1]] < 2 else 0))
    return entries


def _paint(
    entries: list[tuple[NDArray[np.bool_], Action, int, int]],
    shape: tuple[int, ...],
    min_area: int,
    step: int,
) -> tuple[NDArray[np.uint16], tuple[SegmentEvent, ...]]:
    """Labels 1..K of the entries in order, each on the pixels no earlier one took,
    entries left with less than ``min_area`` dropped; and their events."""
    out = np.zeros(shape, dtype=np.uint16)
    events: list[SegmentEvent] = []
    for mask, action, parent, cluster in entries:
        free = mask & (out == 0)
        area = int(np.count_nonzero(free))
        if area < min_area:
            continue
        label = len(events) + 1
        out[free] = label
        events.append(
            SegmentEvent(
                label=label,
                action=action,
                parents=(parent,) if parent else (),
                cluster=cluster,
                area=area,
                step=step,
            )
        )
    return out, tuple(events)


def refine(
    propagated: NDArray[np.integer],
    new_clusters: NDArray[np.integer],
    *,
    config: MaskConfig = MaskConfig(),
    flow: NDArray[np.floating] | None = None,
    flow_valid: NDArray[np.bool_] | None = None,
    min_area_px: int = MIN_OBJECT_AREA_PX,
) -> NDArray[np.uint16]:
    """Algorithm 1 without the bookkeeping: the refined hypothesis ``H_j``, (H, W) uint16.

    Parameters are those of :func:`refine_hypothesis`.
    """
    return refine_hypothesis(
        propagated,
        new_clusters,
        config=config,
        flow=flow,
        flow_valid=flow_valid,
        min_area_px=min_area_px,
    ).labels


# ------------------------------------------------------- merging by motion evidence


@dataclass
class MotionEvidence:
    """What the nudges so far showed about how the segments of a hypothesis moved.

    Kept across nudges by the loop and carried from one hypothesis to the next through
    the parents of each :class:`SegmentEvent`. Two kinds of evidence:

    - ``distinct``: pairs of neighbouring segments whose motions differed across their
      shared boundary in some nudge (see :func:`merge_by_motion`);
    - ``history``: per segment, whether it moved (1), stayed (0) or is unknown (-1) in
      each nudge so far. A segment that stayed while its neighbour moved was seen apart
      from it even if they were not neighbours then, or if one of them was no segment
      yet: a new segment comes from pixels that no earlier nudge had moved (they would
      have been clustered), so its history is "stayed" up to its birth. That is an
      assumption, not an observation (a weakly textured part of a pushed object moves
      unseen and becomes a segment later), so it is recorded as ``ASSUMED_STAYED`` (2).

    With weighed evidence (``MaskConfig.weigh_evidence``) two further tallies per pair:
    ``apart``, the weak evidence of two bodies (gaps a little above the tolerance,
    "moved" against "assumed stayed"), and ``same``, the nudges that showed one body.
    ``distinct`` then holds only the strong evidence.
    """

    distinct: set[tuple[int, int]] = field(default_factory=set)  # (a, b) labels, a < b
    history: dict[int, tuple[int, ...]] = field(default_factory=dict)  # label -> states
    n_nudges: int = 0  # nudges recorded in every history
    apart: dict[tuple[int, int], float] = field(default_factory=dict)  # weak, summed
    same: dict[tuple[int, int], int] = field(default_factory=dict)  # one-body nudges

    def is_distinct(self, a: int, b: int) -> bool:
        """Whether segments ``a`` and ``b`` were ever seen to move differently (any
        evidence, weak or strong; an assumed "stayed" counts as "stayed")."""
        key = (min(a, b), max(a, b))
        if key in self.distinct or self.apart.get(key, 0.0) > 0.0:
            return True
        ha, hb = self.history.get(a), self.history.get(b)
        if ha is None or hb is None:
            return False
        return any(
            x >= 0 and y >= 0 and _observed(x) != _observed(y) for x, y in zip(ha, hb, strict=True)
        )

    def blocks_merge(self, a: int, b: int, *, assumed_weight: float) -> bool:
        """Weighed evidence: whether ``a`` and ``b`` must stay apart. Strong evidence
        (``distinct``, or one observed to move while the other was observed to stay)
        always does; weak evidence does unless one-body nudges outnumber it. Each "moved"
        against an "assumed stayed" adds ``assumed_weight`` to the weak evidence."""
        key = (min(a, b), max(a, b))
        if key in self.distinct:
            return True
        weak = self.apart.get(key, 0.0)
        ha, hb = self.history.get(a), self.history.get(b)
        if ha is not None and hb is not None:
            for x, y in zip(ha, hb, strict=True):
                if {x, y} == {0, 1}:
                    return True
                if {x, y} == {1, ASSUMED_STAYED}:
                    weak += assumed_weight
        return weak > 0.0 and weak >= self.same.get(key, 0)

    def carried(self, events: Iterable[SegmentEvent]) -> MotionEvidence:
        """The evidence for a new hypothesis whose segments descend from ours by ``events``.

        Two new segments moved apart if any of their parents did. A segment inherits its
        parents' history (where they disagree, unknown); one without parents has
        stayed in every nudge so far.
        """
        evs = list(events)
        out: set[tuple[int, int]] = set()
        apart: dict[tuple[int, int], float] = {}
        same: dict[tuple[int, int], int] = {}
        for i, ea in enumerate(evs):
            for eb in evs[i + 1 :]:
                key = (min(ea.label, eb.label), max(ea.label, eb.label))
                pairs = [(min(p, q), max(p, q)) for p in ea.parents for q in eb.parents if p != q]
                if any(pq in self.distinct for pq in pairs):
                    out.add(key)
                w = sum(self.apart.get(pq, 0.0) for pq in pairs)
                n = sum(self.same.get(pq, 0) for pq in pairs)
                if w > 0.0:
                    apart[key] = w
                if n > 0:
                    same[key] = n
        history = {
            e.label: _combine([self.history.get(p, (-1,) * self.n_nudges) for p in e.parents])
            if e.parents
            else (ASSUMED_STAYED,) * self.n_nudges
            for e in evs
        }
        return MotionEvidence(out, history, self.n_nudges, apart, same)


#: The history state of a segment before its birth: assumed, not seen, to have stayed.
ASSUMED_STAYED = 2


def _observed(state: int) -> int:
    """``state`` with an assumed "stayed" read as "stayed" (the unweighed evidence)."""
    return 0 if state == ASSUMED_STAYED else state


def _combine(histories: list[tuple[int, ...]]) -> tuple[int, ...]:
    """Per nudge: the state all known entries agree on (an observed "stayed" over an
    assumed one), else unknown (-1)."""
    out = []
    for states in zip(*histories, strict=True):
        known = {x for x in states if x >= 0}
        if 0 in known:
            known.discard(ASSUMED_STAYED)
        out.append(known.pop() if len(known) == 1 else -1)
    return tuple(out)


@dataclass(frozen=True)
class _SegmentMotion:
    """The affine motion of one segment's flow samples, and how fast they moved."""

    motion: AffineMotion  # least-squares fit to the samples
    speed: float  # median flow magnitude of the samples, pixels


def _sampled_motion(
    sel: NDArray[np.bool_], box: tuple[slice, slice], flow: NDArray[np.floating], min_samples: int
) -> _SegmentMotion | None:
    """The motion of the flow at every second pixel of ``sel`` (a fresh (h, w) bool array
    over the window ``box``, which this overwrites), or None with fewer than
    ``min_samples`` of them."""
    # Every second pixel: neighbouring flow vectors are nearly identical anyway.
    sel[1::2, :] = False
    sel[:, 1::2] = False
    vs, us = np.nonzero(sel)
    if vs.size < min_samples:
        return None
    f = np.asarray(flow[box][vs, us], dtype=np.float64)
    pts = np.column_stack([us + box[1].start, vs + box[0].start]).astype(np.float64)
    return _SegmentMotion(AffineMotion.fit(pts, f), float(np.median(np.hypot(f[:, 0], f[:, 1]))))


def _segment_motions(
    labels: NDArray[np.uint16],
    flow: NDArray[np.float32],
    valid: NDArray[np.bool_] | None,
    cfg: MaskConfig,
) -> dict[int, _SegmentMotion]:
    """Affine motion of every segment's interior with enough flow samples."""
    out: dict[int, _SegmentMotion] = {}
    kernel = disk(cfg.motion_erode_px) if cfg.motion_erode_px > 0 else None
    for k, box in segment_windows(labels):
        seg = (labels[box] == k).astype(np.uint8)
        if kernel is not None:
            seg = np.asarray(cv2.erode(seg, kernel, borderType=cv2.BORDER_CONSTANT, borderValue=0))
        inner = seg > 0
        if valid is not None:
            inner &= valid[box]
        m = _sampled_motion(inner, box, flow, cfg.min_motion_samples)
        if m is not None:
            out[k] = m
    return out


def _seam_motion(
    labels: NDArray[np.uint16],
    flow: NDArray[np.floating],
    valid: NDArray[np.bool_] | None,
    cfg: MaskConfig,
    k: int,
    touch: NDArray[np.float64],
) -> _SegmentMotion | None:
    """The affine motion of segment ``k``'s interior (eroded by ``motion_erode_px``)
    within ``seam_band_px`` of the contact pixels ``touch`` ((N, 2) (u, v)), or None
    with fewer than ``min_motion_samples`` samples there."""
    assert cfg.seam_band_px is not None
    h, w = labels.shape
    pad = cfg.seam_band_px + cfg.motion_erode_px + 2
    u0, v0 = np.floor(touch.min(axis=0)).astype(int) - pad
    u1, v1 = np.ceil(touch.max(axis=0)).astype(int) + pad + 1
    box = (slice(max(v0, 0), min(v1, h)), slice(max(u0, 0), min(u1, w)))
    r0, c0 = box[0].start, box[1].start
    seeds = np.ones((box[0].stop - r0, box[1].stop - c0), np.uint8)
    seeds[touch[:, 1].astype(int) - r0, touch[:, 0].astype(int) - c0] = 0
    near = cv2.distanceTransform(seeds, cv2.DIST_L2, 3) <= cfg.seam_band_px
    seg = (labels[box] == k).astype(np.uint8)
    if cfg.motion_erode_px > 0:
        seg = np.asarray(
            cv2.erode(seg, disk(cfg.motion_erode_px), borderType=cv2.BORDER_CONSTANT, borderValue=0)
        )
    sel = (seg > 0) & near
    if valid is not None:
        sel &= valid[box]
    return _sampled_motion(sel, box, flow, cfg.min_motion_samples)


def _contacts(
    labels: NDArray[np.uint16], reach_px: int
) -> dict[tuple[int, int], NDArray[np.float64]]:
    """Where neighbouring segments touch: for each pair (a < b), the (u, v) pixels of
    either segment within ``reach_px`` of the other, (N, 2) float64."""
    kernel = disk(max(reach_px, 1))
    found: dict[tuple[int, int], list[NDArray[np.float64]]] = {}
    for k, box in segment_windows(labels, reach_px):
        r0, c0 = box[0].start, box[1].start
        win = labels[box]
        grown = cv2.dilate((win == k).astype(np.uint8), kernel) > 0
        near = np.where(grown & (win != k), win, 0)
        vs, us = np.nonzero(near)
        if vs.size == 0:
            continue
        owners = near[vs, us]
        for q in np.unique(owners):
            sel = owners == q
            pts = np.column_stack([us[sel] + c0, vs[sel] + r0]).astype(np.float64)
            key = (min(k, int(q)), max(k, int(q)))
            found.setdefault(key, []).append(pts)
    return {key: np.concatenate(v) for key, v in found.items()}


def touching_pairs(labels: NDArray[np.uint16], *, reach_px: int) -> set[tuple[int, int]]:
    """The pairs ``(a, b)``, ``a < b``, of segments that come within ``reach_px``."""
    return set(_contacts(check_labels("labels", labels), reach_px))


def merge_by_motion(
    refinement: Refinement,
    flow: NDArray[np.floating],
    *,
    flow_valid: NDArray[np.bool_] | None = None,
    evidence: MotionEvidence | None = None,
    config: MaskConfig = MaskConfig(),
) -> tuple[Refinement, MotionEvidence]:
    """Merge neighbouring segments that moved as one body and were never seen apart.

    Not in the paper, which never merges. DBSCAN cuts one object into several clusters
    wherever its flow varies faster than τ_M, τ_A allow between neighbours (rotation,
    flow noise), and Algorithm 1 turns every such cluster into a segment of its own; a
    segment once cut stays cut. Accumulated motion evidence separates the two cases:

    - every segment's motion in this nudge is an affine flow fitted to its interior
      (eroded by ``motion_erode_px``, since dense flow is smeared across edges);
    - for neighbouring segments ``a`` and ``b`` (closer than ``adjacency_px``), the
      *gap* is the median difference of the two models' flows at the pixels where the
      segments touch. A rigid body cut in two has no motion discontinuity at the cut
      (gap ~ noise); two bodies that moved differently do. (A single affine model
      fitted to both is no test: its linear part bridges two translations with a
      gradient and fits both to about a pixel.) Each model is extrapolated only from
      its interior to its own edge;
    - a gap above ``distinct_gap_px + distinct_gap_rel * |motion|`` (the tolerance)
      records the pair as having moved apart (in ``evidence``, kept for good: a past
      difference in motion is strong evidence of two objects);
    - a gap of at most ``same_gap_px`` with both segments moving (``moved_px``) is
      evidence of one body, and the pair is merged unless it was ever seen apart.

    With ``weigh_evidence`` (the default; not in the paper) not every difference is
    strong. On YCB tuning scenes 14 of the 43 objects that ended only partly segmented
    were cut into two or more segments that never merged, mostly for one of two weak
    reasons: a single nudge whose gap was a little above the tolerance (a rolling can, a
    tilting box: image motion that is not quite affine), or a segment born later whose
    "stayed" before its birth is an assumption (a weakly textured part of a pushed
    object moves unseen). So only a gap above ``distinct_strong_factor`` times the
    tolerance, and an observed "moved" against an observed "stayed", veto for good; a
    gap between the tolerance and that bound adds its excess (0 to 1) to the pair's weak
    evidence of two bodies, a "moved" against an "assumed stayed" adds
    ``assumed_apart_weight``, and the pair merges once its nudges of one-body evidence
    outnumber its weak evidence.

    Two objects pushed exactly together merge; the next nudge that moves them apart
    splits them again through Algorithm 1. Two segments that did not move give no
    evidence either way and are left alone.

    Parameters
    ----------
    refinement : the output of :func:`refine_hypothesis` for this nudge.
    flow : (H, W, 2) motion of this nudge (table motion removed) on the hypothesis'
        grid, pixels.
    flow_valid : optional (H, W) bool, where ``flow`` is defined.
    evidence : the evidence of the previous hypothesis (the parents of the events);
        None for none.
    config : the thresholds above.

    Returns
    -------
    The merged :class:`Refinement` (labels renumbered 1..K in the order of the first
    member of each group; a merged segment's event lists all its members' parents) and
    the evidence for its labels.
    """
    labels = check_labels("refinement.labels", refinement.labels)
    flow = check_flow("flow", flow, shape=labels.shape)
    if flow_valid is not None:
        flow_valid = check_mask("flow_valid", flow_valid, shape=labels.shape)
    ev = (evidence or MotionEvidence()).carried(refinement.events)
    if not config.merge:
        return refinement, ev
    motions = _segment_motions(labels, flow, flow_valid, config)
    _record_nudge(ev, refinement.events, motions, config)
    seam = None
    if config.seam_band_px is not None:
        seam = functools.partial(_seam_motion, labels, flow, flow_valid, config)
    candidates = _merge_candidates(labels, motions, ev, refinement.events, config, seam)
    w = config.assumed_apart_weight
    blocks = (
        (lambda a, b: ev.blocks_merge(a, b, assumed_weight=w))
        if config.weigh_evidence
        else ev.is_distinct
    )
    members = _merge_groups(refinement.events, candidates, blocks)
    if len(members) == len(refinement.events):
        return refinement, ev
    return _merged(refinement, labels, members, ev)


def _record_nudge(
    ev: MotionEvidence,
    events: tuple[SegmentEvent, ...],
    motions: dict[int, _SegmentMotion],
    cfg: MaskConfig,
) -> None:
    """Append this nudge's entry to every history in ``ev``: moved, stayed, or unknown in
    between (and where the segment's interior has too little reliable flow)."""
    for e in events:
        m = motions.get(e.label)
        state = -1
        if m is not None and m.speed >= cfg.moved_px:
            state = 1
        elif m is not None and m.speed <= cfg.static_px:
            state = 0
        ev.history[e.label] = ev.history.get(e.label, (-1,) * ev.n_nudges) + (state,)
    ev.n_nudges += 1


def _merge_candidates(
    labels: NDArray[np.uint16],
    motions: dict[int, _SegmentMotion],
    ev: MotionEvidence,
    events: tuple[SegmentEvent, ...],
    cfg: MaskConfig,
    seam: Callable[[int, NDArray[np.float64]], _SegmentMotion | None] | None = None,
) -> list[tuple[float, int, int]]:
    """``(gap, a, b)`` of the neighbouring pairs that moved as one body in this nudge;
    pairs that moved apart are added to ``ev.distinct``. ``seam(k, touch)``, if given,
    is segment ``k``'s motion near the contact pixels ``touch`` (``seam_band_px``)."""
    candidates: list[tuple[float, int, int]] = []
    actions = {e.label: e.action for e in events}

    def fresh(k: int) -> bool:
        return actions.get(k) in ("created", "split")

    for (a, b), touch in sorted(_contacts(labels, cfg.adjacency_px).items()):
        ma, mb = motions.get(a), motions.get(b)
        if ma is None or mb is None or max(ma.speed, mb.speed) < cfg.moved_px:
            continue
        # The motion discontinuity across the shared boundary: a rigid body cut in two
        # has none (both models agree where the parts meet); two bodies that moved
        # differently do. Each model is extrapolated only from its interior to its own
        # edge, so this is robust to the smeared flow at the edge itself.
        fa, fb = ma.motion, mb.motion
        if seam is not None:
            sa, sb = seam(a, touch), seam(b, touch)
            fa = sa.motion if sa is not None else fa
            fb = sb.motion if sb is not None else fb
        gap = float(np.median(fa.gap_at(fb, touch)))
        tol = cfg.distinct_gap_px + cfg.distinct_gap_rel * max(ma.speed, mb.speed)
        strong = cfg.distinct_strong_factor * tol if cfg.weigh_evidence else tol
        if gap > strong:
            ev.distinct.add((a, b))
        elif gap > tol:
            # Weak evidence of two bodies, 0 at the tolerance to 1 at the strong bound.
            ev.apart[(a, b)] = ev.apart.get((a, b), 0.0) + (gap - tol) / (strong - tol)
        elif gap <= cfg.same_gap_px and min(ma.speed, mb.speed) >= cfg.moved_px:
            if cfg.weigh_evidence:
                ev.same[(a, b)] = ev.same.get((a, b), 0) + 1
            if not cfg.merge_new_only or fresh(a) or fresh(b):
                candidates.append((gap, a, b))
    return candidates


def _merge_groups(
    events: tuple[SegmentEvent, ...],
    candidates: list[tuple[float, int, int]],
    blocks: Callable[[int, int], bool],
) -> dict[int, set[int]]:
    """Union-find over the candidates, best first, never joining groups with a pair that
    ``blocks`` keeps apart; returns the groups by their smallest label."""
    parent = {e.label: e.label for e in events}

    def root(x: int) -> int:
        while parent[x] != x:
            parent[x] = parent[parent[x]]
            x = parent[x]
        return x

    members: dict[int, set[int]] = {k: {k} for k in parent}
    for _, a, b in sorted(candidates):
        ra, rb = root(a), root(b)
        if ra == rb or blocks(a, b):
            continue
        if any(blocks(p, q) for p in members[ra] for q in members[rb]):
            continue
        keep, gone = min(ra, rb), max(ra, rb)
        parent[gone] = keep
        members[keep] |= members.pop(gone)
    return members


def _merged(
    refinement: Refinement,
    labels: NDArray[np.uint16],
    members: dict[int, set[int]],
    ev: MotionEvidence,
) -> tuple[Refinement, MotionEvidence]:
    """The refinement with each group of ``members`` one segment, and its evidence."""
    by_label = {e.label: e for e in refinement.events}
    lut = np.zeros(int(labels.max()) + 1, np.uint16)
    events: list[SegmentEvent] = []
    new_of: dict[int, int] = {}
    for new, r in enumerate(sorted(members), start=1):
        group = sorted(members[r])
        for k in group:
            lut[k] = new
            new_of[k] = new
        largest = max(group, key=lambda k: by_label[k].area)
        e = by_label[largest]
        parents = tuple(sorted({p for k in group for p in by_label[k].parents}))
        events.append(
            dataclasses.replace(
                e,
                label=new,
                parents=parents,
                area=sum(by_label[k].area for k in group),
            )
        )

    def renamed(key: tuple[int, int]) -> tuple[int, int] | None:
        a, b = new_of[key[0]], new_of[key[1]]
        return None if a == b else (min(a, b), max(a, b))

    apart: dict[tuple[int, int], float] = {}
    same: dict[tuple[int, int], int] = {}
    for key, w in ev.apart.items():
        if (nk := renamed(key)) is not None:
            apart[nk] = apart.get(nk, 0.0) + w
    for key, n in ev.same.items():
        if (nk := renamed(key)) is not None:
            same[nk] = same.get(nk, 0) + n
    merged = MotionEvidence(
        {(min(new_of[a], new_of[b]), max(new_of[a], new_of[b])) for a, b in ev.distinct},
        {
            new: _combine([ev.history[k] for k in sorted(members[r])])
            for new, r in enumerate(sorted(members), start=1)
        },
        ev.n_nudges,
        apart,
        same,
    )
    return Refinement(labels=lut[labels], events=tuple(events)), merged


# --------------------------------------------------------------- shape regularisation


def solidity(mask: NDArray[np.bool_]) -> float:
    """Area of ``mask`` over the area of its convex hull plus half the hull's perimeter
    (the hull through pixel centres misses half a pixel all round), 0 for an empty mask."""
    vs, us = np.nonzero(mask)
    if vs.size == 0:
        return 0.0
    hull = cv2.convexHull(np.column_stack([us, vs]).astype(np.int32))
    return float(vs.size / max(cv2.contourArea(hull) + 0.5 * cv2.arcLength(hull, True), 1.0))


def _rim(mask: NDArray[np.bool_]) -> NDArray[np.bool_]:
    """The pixels of ``mask`` with a neighbour outside it, of 8. Outside the array counts
    as outside the mask: a mask cut by the array's edge (the callers pass a bounding box)
    has its rim there too."""
    inner = cv2.erode(
        mask.view(np.uint8),
        np.ones((3, 3), np.uint8),
        borderType=cv2.BORDER_CONSTANT,
        borderValue=0,
    )
    return mask & (inner == 0)


def rim_contact(a: NDArray[np.bool_], b: NDArray[np.bool_], *, reach_px: int) -> float:
    """The share of the smaller mask's rim (:func:`_rim`) that lies within ``reach_px``
    of the other mask; 0 for an empty mask."""
    small, big = (a, b) if np.count_nonzero(a) <= np.count_nonzero(b) else (b, a)
    rim = _rim(small)
    size = 2 * reach_px + 1
    near = cv2.dilate(big.view(np.uint8), np.ones((size, size), np.uint8)) > 0
    return float(np.count_nonzero(rim & near)) / max(float(np.count_nonzero(rim)), 1.0)


#: Gaussian blur before the gradient of the ``join_edge_grad`` test, pixels.
JOIN_EDGE_SIGMA_PX = 1.0


def image_gradient(image: NDArray[np.uint8]) -> NDArray[np.float32]:
    """Gradient magnitude of ``image`` ((H, W) uint8) blurred by a Gaussian of
    :data:`JOIN_EDGE_SIGMA_PX`, grey levels a pixel (3 x 3 Sobel, divided by its 8)."""
    img = check_image("image", image).astype(np.float32)
    blurred = cv2.GaussianBlur(img, (0, 0), JOIN_EDGE_SIGMA_PX)
    gx = cv2.Sobel(blurred, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(blurred, cv2.CV_32F, 0, 1, ksize=3)
    return np.asarray(np.hypot(gx, gy) / np.float32(8.0), dtype=np.float32)


def _rim_gradient(mask: NDArray[np.bool_], grad: NDArray[np.float32]) -> float:
    """Median of ``grad`` over the rim of ``mask`` (:func:`_rim`)."""
    return float(np.median(grad[_rim(mask)]))


def join_convex(
    labels: NDArray[np.uint16],
    evidence: MotionEvidence,
    *,
    config: MaskConfig = MaskConfig(),
    image: NDArray[np.uint8] | None = None,
) -> NDArray[np.uint16]:
    """Join touching segments whose union is convex, unless the nudges kept them apart
    (an addition, for the final hypothesis; ``config.join_solidity`` None: ``labels``).

    Merging by motion (:func:`merge_by_motion`) joins two parts of one body only in a
    nudge whose gap across their cut is within ``same_gap_px``. A rolling can or a
    turning box seldom gives one: its lid and label, or two faces, stay two segments
    with no evidence either way, or weak evidence only. Their union is convex, where
    two objects side by side make a notch. So, best pair first, two touching segments
    (within ``adjacency_px``) are joined when the union's :func:`solidity` is at least
    ``join_solidity`` and at least either part's, the pair has no strong evidence of two
    bodies (``evidence.distinct`` or one observed to move while the other stayed) and
    less than ``join_max_apart`` of weak evidence; until no pair qualifies. With
    ``join_contact``, such a pair is also joined when the smaller segment lies along the
    other for at least that share of its rim (:func:`rim_contact`): a face or sliver
    cut off an object, whose ragged edge keeps the union's solidity under the bound.
    With ``join_edge_grad`` and the frame ``image`` the labels live in, such a pair is
    also joined when their shared boundary is no image edge (the median gradient of
    :func:`image_gradient` over the contact pixels below ``join_edge_grad`` and below
    ``join_edge_ratio`` times the weaker rim's) and they moved in the same nudge at
    least ``join_edge_together`` times: flow, and so the clustering, fails inside an
    object's untextured parts, while two objects meet at an edge. Labels are
    those of ``evidence`` (the loop's hypothesis); the result is renumbered 1..K.
    """
    labels = check_labels("labels", labels)
    th = config.join_solidity
    if th is None:
        return labels
    grad = None
    if config.join_edge_grad is not None and image is not None:
        grad = image_gradient(image)
        if grad.shape != labels.shape:
            raise ValueError(f"image has shape {grad.shape}, the labels {labels.shape}")
    out = labels.copy()
    groups = _JoinGroups(out, evidence, config)
    while True:
        best: tuple[float, int, int] | None = None
        for (a, b), touch in sorted(_contacts(out, config.adjacency_px).items()):
            if groups.blocked(a, b):
                continue
            box = bounding_box((out == a) | (out == b))
            assert box is not None
            win = out[box]
            sa, sb = solidity(win == a), solidity(win == b)
            su = solidity((win == a) | (win == b))
            ok = su >= th and su >= max(sa, sb)
            if not ok and config.join_contact is not None:
                ok = (
                    su >= config.join_contact_solidity
                    and groups.together(a, b) >= 1
                    and rim_contact(win == a, win == b, reach_px=config.adjacency_px)
                    >= config.join_contact
                )
            if not ok and grad is not None:
                ok = groups.together(a, b) >= config.join_edge_together and _no_edge(
                    grad, box, win == a, win == b, touch, config
                )
            if ok and (best is None or su > best[0]):
                best = (su, a, b)
        if best is None:
            return relabel_sequential(out)
        _, a, b = best
        out[out == b] = a
        groups.join(a, b)


class _JoinGroups:
    """The segments :func:`join_convex` has joined so far, each a group of the loop's
    labels, and what the evidence says of two groups."""

    def __init__(self, labels: NDArray[np.uint16], evidence: MotionEvidence, config: MaskConfig):
        self.members = {int(k): {int(k)} for k in labels_present(labels) if k > 0}
        self.evidence, self.config = evidence, config

    def join(self, a: int, b: int) -> None:
        """Group ``b`` becomes part of group ``a``."""
        self.members[a] |= self.members.pop(b)

    def blocked(self, a: int, b: int) -> bool:
        """Whether some member pair has strong evidence of two bodies or at least
        ``join_max_apart`` of weak evidence."""
        ev = self.evidence
        for p in self.members[a]:
            for q in self.members[b]:
                key = (min(p, q), max(p, q))
                if key in ev.distinct or ev.apart.get(key, 0.0) >= self.config.join_max_apart:
                    return True
                hp, hq = ev.history.get(p, ()), ev.history.get(q, ())
                if any({x, y} == {0, 1} for x, y in zip(hp, hq, strict=False)):
                    return True
        return False

    def together(self, a: int, b: int) -> int:
        """The nudges in which a member of ``a`` and a member of ``b`` both moved."""
        n = self.evidence.n_nudges
        moved = []
        for group in (self.members[a], self.members[b]):
            m = np.zeros(n, bool)
            for p in group:
                h = np.asarray(self.evidence.history.get(p, ()), dtype=np.int64)[:n]
                m[: h.size] |= h == 1
            moved.append(m)
        return int(np.count_nonzero(moved[0] & moved[1]))


def _no_edge(
    grad: NDArray[np.float32],
    box: Box,
    a: NDArray[np.bool_],
    b: NDArray[np.bool_],
    touch: NDArray[np.float64],
    config: MaskConfig,
) -> bool:
    """Whether the boundary of two segments is no image edge (``join_edge_grad``):
    ``grad`` is :func:`image_gradient` of the whole frame, ``a`` and ``b`` the segments'
    masks in its window ``box``, ``touch`` their (u, v) contact pixels in the frame."""
    assert config.join_edge_grad is not None
    shared = float(np.median(grad[touch[:, 1].astype(np.intp), touch[:, 0].astype(np.intp)]))
    if shared >= config.join_edge_grad:
        return False
    rim = min(_rim_gradient(a, grad[box]), _rim_gradient(b, grad[box]))
    return shared < config.join_edge_ratio * rim


def regularize(
    refinement: Refinement,
    *,
    config: MaskConfig = MaskConfig(),
    min_area_px: int = MIN_OBJECT_AREA_PX,
) -> Refinement:
    """Fill each segment's holes and open it, so that masks do not fray over nudges.

    Motion clusters are decided pixel by pixel, by flow and by photometric tests that
    texture defeats here and there, so their rims are ragged and their interiors
    speckled with holes; forward splatting adds more holes each time a segment is
    propagated. The objects are solid, so (not in the paper) every segment's holes are
    filled where no other segment is (``fill_holes``) and the segment is opened with a
    disk of ``smooth_radius_px``; pieces below ``min_area_px`` go, and so does a
    segment left with less than that.

    Parameters
    ----------
    refinement : a refined hypothesis and its events.
    config : regularize, fill_holes and smooth_radius_px.
    min_area_px : pieces and segments smaller than this go, pixels.

    Returns
    -------
    The regularised :class:`Refinement`, labels renumbered 1..K in the same order.
    """
    labels = check_labels("refinement.labels", refinement.labels)
    active = config.fill_holes or config.smooth_radius_px > 0
    if not config.regularize or not active or not labels.any():
        return refinement
    # One pixel beyond the opening's reach, so that the window's border is background.
    pad = max(config.smooth_radius_px, 1) + 1
    out = np.zeros_like(labels)
    for k, box in segment_windows(labels, pad):
        win = labels[box]
        seg = win == k
        if config.fill_holes:
            seg = seg | (holes(seg) & (win == 0))
        if config.smooth_radius_px > 0:
            seg = open_mask(seg.view(np.uint8), config.smooth_radius_px) > 0
        n, comp, stats, _ = cv2.connectedComponentsWithStats(seg.view(np.uint8), connectivity=8)
        big = np.flatnonzero(stats[:, cv2.CC_STAT_AREA] >= min_area_px)
        seg = isin_labels(comp, big[big > 0])
        target = out[box]
        target[seg & (target == 0)] = k
    areas = np.bincount(out.ravel(), minlength=int(labels.max()) + 1)
    lut = np.zeros(areas.size, np.uint16)
    events: list[SegmentEvent] = []
    for e in refinement.events:
        if areas[e.label] < min_area_px:
            continue
        lut[e.label] = len(events) + 1
        events.append(dataclasses.replace(e, label=len(events) + 1, area=int(areas[e.label])))
    return Refinement(labels=lut[out], events=tuple(events))
