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
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Literal

import cv2
import numpy as np
from numpy.typing import NDArray
from scipy import ndimage
from scipy.optimize import linear_sum_assignment

from nudgeseg.perception.checks import check_flow, check_labels, check_mask

__all__ = [
    "MaskConfig",
    "SegmentEvent",
    "Refinement",
    "SegmentHistory",
    "warp_labels",
    "warp_mask",
    "warp_flow",
    "overlap_matrix",
    "refine",
    "refine_hypothesis",
    "iou_matrix",
    "mean_iou",
    "relabel_sequential",
]

Action = Literal["created", "updated", "split", "kept"]


@dataclass(frozen=True)
class MaskConfig:
    """Knobs of mask propagation and refinement (Sec. II-B-2, Algorithm 1)."""

    tau_h: float = 0.5  # τ_H, match threshold on |A ∩ B| / min(|A|, |B|), in (0, 1)
    min_area_px: int = 150  # segments and split-off remainders smaller than this go, px
    open_radius_px: int = 3  # opening of remainders: slivers thinner than ~2r+1 px go
    close_radius_px: int = 1  # hole filling after forward splatting in warp_labels, px
    same_motion_px: float = 1.0  # a remainder moved with a cluster if their median flows
    same_motion_rel: float = 0.3  # differ by <= same_motion_px + same_motion_rel * |cluster's|

    def __post_init__(self) -> None:
        if not 0.0 < self.tau_h < 1.0:
            raise ValueError(f"tau_h must be in (0, 1), got {self.tau_h}")
        if self.min_area_px < 1:
            raise ValueError(f"min_area_px must be >= 1, got {self.min_area_px}")
        if self.open_radius_px < 0 or self.close_radius_px < 0:
            raise ValueError("open_radius_px and close_radius_px must be >= 0")
        if self.same_motion_px < 0 or self.same_motion_rel < 0:
            raise ValueError("same_motion_px and same_motion_rel must be >= 0")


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

    def origin(self, step: int, label: int) -> SegmentEvent | None:
        """The event that first created segment ``label`` of ``step`` (following parents).

        Follows the first parent back through earlier steps until an event with no
        parent, i.e. the nudge whose motion first revealed the segment.
        """
        by_step: dict[int, dict[int, SegmentEvent]] = {}
        for e in self.events:
            by_step.setdefault(e.step, {})[e.label] = e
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


def _splat_sources(flow: NDArray[np.float32], sources: NDArray[np.bool_]) -> NDArray[np.int64]:
    """Forward splatting ``p -> round(p + f(p))`` of the ``sources`` pixels.

    Returns, for every target pixel of the ``(H, W)`` grid, the flat index of the source
    pixel that landed there, or -1. Where several sources land on one pixel, the one
    with the largest flow magnitude (to 1/64 px; ties to the later pixel in raster
    order) wins: in a nudge it is the pushed object that moves most, and a pushed object
    slides over, not under, what it pushes against.
    """
    h, w = sources.shape
    n = h * w
    vs, us = np.nonzero(sources)
    f = flow[vs, us]
    tu = np.rint(us + f[:, 0]).astype(np.int64)
    tv = np.rint(vs + f[:, 1]).astype(np.int64)
    inside = (tu >= 0) & (tu < w) & (tv >= 0) & (tv < h)
    src = (vs * w + us)[inside].astype(np.int64)
    tgt = (tv * w + tu)[inside]
    mag = np.rint(64.0 * np.hypot(f[inside, 0], f[inside, 1])).astype(np.int64)
    # One integer key orders by magnitude, then source index; the unbuffered maximum
    # keeps the winner per target deterministically (plain fancy assignment with
    # repeated indices does not promise which write survives), and is ~30x faster than
    # sorting.
    best = np.full(n, -1, dtype=np.int64)
    np.maximum.at(best, tgt, mag * n + src)
    return np.where(best >= 0, best % n, -1)


def _disk(radius: int) -> NDArray[np.uint8]:
    size = (2 * radius + 1, 2 * radius + 1)
    return np.asarray(cv2.getStructuringElement(cv2.MORPH_ELLIPSE, size), dtype=np.uint8)


def warp_labels(
    labels: NDArray[np.integer],
    flow: NDArray[np.floating],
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
    flow : (H, W, 2) float, ``(dx, dy)`` pixels from frame ``i`` to frame ``j``.
    close_radius_px : hole-filling radius, pixels; 0 disables it.

    Returns
    -------
    (H, W) uint16 labels in frame ``j`` (same label values).
    """
    labels = check_labels("labels", labels)
    flow = check_flow("flow", flow, shape=labels.shape)
    src = _splat_sources(flow, labels > 0)
    flat = labels.ravel()
    out = np.where(src >= 0, flat[np.maximum(src, 0)], 0).astype(np.uint16)
    h, w = labels.shape
    out = out.reshape(h, w)
    if close_radius_px > 0:
        # A disk (a cross at radius 1) rather than a square: a square also fills the
        # concave corner between two touching objects, and on the fake pile of the tests
        # that lowered the mean IoU (0.845 against 0.875 over 30 scenes). The price is
        # that a one-pixel gap in a segment's outermost row stays open.
        kernel = _disk(close_radius_px)
        pad = close_radius_px + 1
        boxes: list[tuple[slice, slice] | None] = ndimage.find_objects(out)  # type: ignore[assignment]
        for k, sl in enumerate(boxes, start=1):
            if sl is None:
                continue
            r0 = max(sl[0].start - pad, 0)
            r1 = min(sl[0].stop + pad, h)
            c0 = max(sl[1].start - pad, 0)
            c1 = min(sl[1].stop + pad, w)
            win = out[r0:r1, c0:c1]
            closed = cv2.morphologyEx((win == k).astype(np.uint8), cv2.MORPH_CLOSE, kernel)
            win[(closed > 0) & (win == 0)] = k
    return out


def warp_mask(
    mask: NDArray[np.bool_],
    flow: NDArray[np.floating],
    *,
    close_radius_px: int = MaskConfig.close_radius_px,
) -> NDArray[np.bool_]:
    """:func:`warp_labels` for a single boolean mask ``(H, W)``."""
    mask = check_mask("mask", mask)
    return warp_labels(mask.astype(np.uint16), flow, close_radius_px=close_radius_px) > 0


def warp_flow(
    flow: NDArray[np.floating],
) -> tuple[NDArray[np.float32], NDArray[np.bool_]]:
    """Move a flow field ``i -> j`` onto the pixel grid of frame ``j``.

    Each vector is splatted to where it points, so that statistics of the motion of a
    segment of ``Ĥ_j`` (which lives in frame ``j``) can be read at the segment's pixels.

    Parameters
    ----------
    flow : (H, W, 2) float, ``(dx, dy)`` pixels from frame ``i`` to frame ``j``.

    Returns
    -------
    flow_j : (H, W, 2) float32, the flow that arrived at each pixel of frame ``j``;
        zero where none did.
    valid : (H, W) bool, pixels some vector arrived at.
    """
    flow = check_flow("flow", flow)
    h, w = flow.shape[:2]
    src = _splat_sources(flow, np.ones((h, w), dtype=bool))
    valid = src >= 0
    out = np.zeros((h * w, 2), dtype=np.float32)
    out[valid] = flow.reshape(-1, 2)[src[valid]]
    return out.reshape(h, w, 2), valid.reshape(h, w)


# ---------------------------------------------------------------------- comparisons


def _areas(labels: NDArray[np.uint16]) -> dict[int, int]:
    ids, counts = np.unique(labels[labels > 0], return_counts=True)
    return {int(k): int(c) for k, c in zip(ids, counts, strict=True)}


def _intersections(a: NDArray[np.uint16], b: NDArray[np.uint16]) -> dict[tuple[int, int], int]:
    both = (a > 0) & (b > 0)
    codes = a[both].astype(np.int64) * 65536 + b[both].astype(np.int64)
    ids, counts = np.unique(codes, return_counts=True)
    return {(int(c // 65536), int(c % 65536)): int(n) for c, n in zip(ids, counts, strict=True)}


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
    area_a, area_b = _areas(a), _areas(b)
    la, lb = sorted(area_a), sorted(area_b)
    ia = {k: i for i, k in enumerate(la)}
    ib = {k: i for i, k in enumerate(lb)}
    out = np.zeros((len(la), len(lb)))
    for (ka, kb), n in _intersections(a, b).items():
        out[ia[ka], ib[kb]] = n / min(area_a[ka], area_b[kb])
    return out, la, lb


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
    area_a, area_b = _areas(a), _areas(b)
    la, lb = sorted(area_a), sorted(area_b)
    ia = {k: i for i, k in enumerate(la)}
    ib = {k: i for i, k in enumerate(lb)}
    out = np.zeros((len(la), len(lb)))
    for (ka, kb), n in _intersections(a, b).items():
        out[ia[ka], ib[kb]] = n / (area_a[ka] + area_b[kb] - n)
    return out, la, lb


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
    ids = np.unique(labels)
    lut = np.zeros(int(ids.max()) + 1, dtype=np.uint16)
    nz = ids[ids > 0]
    lut[nz] = np.arange(1, len(nz) + 1, dtype=np.uint16)
    return lut[labels]


# ------------------------------------------------------------------- Algorithm 1


def _pieces(mask: NDArray[np.bool_], *, min_area: int, open_radius: int) -> list[NDArray[np.bool_]]:
    """Connected components of ``mask`` after an opening, each of at least ``min_area``."""
    m = mask.astype(np.uint8)
    if open_radius > 0:
        m = np.asarray(cv2.morphologyEx(m, cv2.MORPH_OPEN, _disk(open_radius)), dtype=np.uint8)
    n, comp = cv2.connectedComponents(m, connectivity=8)
    out = []
    for i in range(1, n):
        piece = comp == i
        if np.count_nonzero(piece) >= min_area:
            out.append(piece)
    return out


def _median_flow(
    flow: NDArray[np.float32], valid: NDArray[np.bool_] | None, mask: NDArray[np.bool_]
) -> NDArray[np.float64] | None:
    """Median (dx, dy) of the valid flow vectors in ``mask``, or None if there are none."""
    sel = mask if valid is None else mask & valid
    if not sel.any():
        return None
    return np.median(flow[sel].astype(np.float64), axis=0)


def refine_hypothesis(
    propagated: NDArray[np.integer],
    new_clusters: NDArray[np.integer],
    *,
    config: MaskConfig = MaskConfig(),
    flow: NDArray[np.floating] | None = None,
    flow_valid: NDArray[np.bool_] | None = None,
    step: int = -1,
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
    cfg = config

    clus_area = {k: a for k, a in _areas(clus).items() if a >= cfg.min_area_px}
    prop_area = _areas(prop)
    inter = _intersections(clus, prop)
    claimed = np.isin(clus, list(clus_area)) if clus_area else np.zeros(prop.shape, bool)

    # Matches of the if-branch of Algorithm 1: overlap over the smaller mask > τ_H.
    matches: dict[int, list[int]] = {c: [] for c in clus_area}
    for (c, p), n in inter.items():
        if c in clus_area and n / min(clus_area[c], prop_area[p]) > cfg.tau_h:
            matches[c].append(p)

    # A piece is [mask, parent propagated label or 0, source cluster label].
    pieces: list[tuple[NDArray[np.bool_], int, int]] = []
    for c in sorted(clus_area):
        cmask = clus == c
        ps = sorted(matches[c])
        # Unmatched segments of which the cluster covers a solid part (min_area_px after
        # an opening, so a rim or a sliver does not count) keep that part: the cluster
        # moving them together is no evidence that they are one object.
        solid = [
            q
            for (cc, q), n in inter.items()
            if cc == c
            and q not in ps
            and n >= cfg.min_area_px
            and _pieces(
                cmask & (prop == q), min_area=cfg.min_area_px, open_radius=cfg.open_radius_px
            )
        ]
        owners = ps + sorted(solid) if ps else []
        if len(owners) <= 1:
            # One match: "update masks"; none: "create new H".
            pieces.append((cmask, ps[0] if ps else 0, c))
            continue
        # Several owners: divide the cluster among them, each pixel to the segment it lies
        # in, cluster pixels on no owner to the nearest one.
        seeds = np.where(np.isin(prop, owners), prop, 0)
        _, (iv, iu) = ndimage.distance_transform_edt(seeds == 0, return_indices=True)
        owner = seeds[iv, iu]
        for p in owners:
            part = cmask & (owner == p)
            if part.any():
                pieces.append((part, p, c))

    # Uncovered parts of matched segments, Ĥ \ H: those that moved with one of the
    # segment's clusters join it (H ∪ Ĥ); the rest is the old-only part of the symmetric
    # difference and is split off.
    matched_parents = {p for _, p, _ in pieces if p}
    extra: list[tuple[NDArray[np.bool_], int, Action]] = []
    for p in sorted(matched_parents):
        own = [q for q in pieces if q[1] == p]
        rest = (prop == p) & ~claimed
        if flow is not None:
            motions = [_median_flow(flow, flow_valid, q[0]) for q in own]
            n, comp, stats, _ = cv2.connectedComponentsWithStats(
                rest.astype(np.uint8), connectivity=8
            )
            for i in range(1, n):
                x, y, bw, bh = (int(v) for v in stats[i, :4])
                box = (slice(y, y + bh), slice(x, x + bw))
                part_box = comp[box] == i
                fv = None if flow_valid is None else flow_valid[box]
                m = _median_flow(flow[box], fv, part_box)
                if m is None:
                    continue
                part = np.zeros_like(rest)
                part[box] = part_box
                best, best_gap = -1, np.inf
                for qi, mq in enumerate(motions):
                    if mq is None:
                        continue
                    gap = float(np.linalg.norm(m - mq))
                    tol = cfg.same_motion_px + cfg.same_motion_rel * float(np.linalg.norm(mq))
                    if gap <= tol and gap < best_gap:
                        best, best_gap = qi, gap
                if best >= 0:
                    own[best][0][part] = True
                    rest &= ~part
        for piece in _pieces(rest, min_area=cfg.min_area_px, open_radius=cfg.open_radius_px):
            extra.append((piece, p, "split"))
    # Propagated segments no cluster matched: memory, minus what clusters now claim.
    for p in sorted(set(prop_area) - matched_parents):
        kept = (prop == p) & ~claimed
        if np.count_nonzero(kept) >= cfg.min_area_px:
            extra.append((kept, p, "kept"))

    # Identity: per parent, the largest cluster piece inherits it ("updated"); the other
    # cluster pieces of that parent are "split" off it.
    entries: list[tuple[NDArray[np.bool_], Action, int, int]] = []
    by_parent: dict[int, list[tuple[NDArray[np.bool_], int, int]]] = {}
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

    # Inherited segments first in their parent's order, so colours stay put across steps.
    rank = {"updated": 0, "kept": 0, "split": 1, "created": 2}
    entries.sort(key=lambda e: (rank[e[1]], e[2] if rank[e[1]] < 2 else 0))
    out = np.zeros(prop.shape, dtype=np.uint16)
    events: list[SegmentEvent] = []
    for mask, action, parent, cluster in entries:
        free = mask & (out == 0)
        area = int(np.count_nonzero(free))
        if area < cfg.min_area_px:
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
    return Refinement(labels=out, events=tuple(events))


def refine(
    propagated: NDArray[np.integer],
    new_clusters: NDArray[np.integer],
    *,
    config: MaskConfig = MaskConfig(),
    flow: NDArray[np.floating] | None = None,
    flow_valid: NDArray[np.bool_] | None = None,
) -> NDArray[np.uint16]:
    """Algorithm 1 without the bookkeeping: the refined hypothesis ``H_j``, (H, W) uint16.

    Parameters are those of :func:`refine_hypothesis`.
    """
    return refine_hypothesis(
        propagated, new_clusters, config=config, flow=flow, flow_valid=flow_valid
    ).labels
