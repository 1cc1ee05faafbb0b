"""Verification and termination (Sec. II-C).

The paper: "If the mean IoU between H_i and H_{i+n} have not changed more than a
threshold, we invoke the verification step. In this step, we nudge each segment
independently in a direction towards its geometric center to 'see' if the object splits
further. This is performed once nudge for every cluster and if any segment splits into
more than one, we go back to [interactive segmentation] for those clusters, if not, we
terminate."

This module holds everything of that section, for the loop
(:mod:`nudgeseg.perception.loop`) to call:

- :class:`ConvergenceWindow`: the test "``H_{i+n}`` agrees with ``H_i``" (as printed);
- :func:`verification_nudge`: a push of one segment towards its geometric centre (as
  printed; where the tool starts is our choice, see the function);
- :func:`unexplained_regions` (addition, ``explore_unexplained``): the parts of the
  pile that no segment explains, verified like segments before them;
- :func:`verification_incomplete`: what counts as "the segment split". As printed: the
  verified segment got more than one descendant. Additions: a push that revealed an
  object no segment held (``resume_on_new_segment``) or lost its flow over an object's
  worth of the pile (``resume_on_lost_flow``, see :func:`lost_area`) also sends the
  loop back to nudging.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from nudgeseg.perception.checks import check_labels, check_mask
from nudgeseg.perception.masks import ForwardMap, SegmentEvent, mean_iou, warp_labels
from nudgeseg.perception.morphology import Box, disk, near_segments, nonzero_in_box, open_mask

__all__ = [
    "TerminationConfig",
    "ConvergenceWindow",
    "verification_nudge",
    "push_across",
    "unexplained_regions",
    "lost_area",
    "verification_incomplete",
]


@dataclass(frozen=True)
class TerminationConfig:
    """Knobs of verification and termination (Sec. II-C)."""

    n_compare: int = 2  # n of Sec. II-C: H_{i+n} is compared with H_i
    # Convergence when 1 - meanIoU(H_i warped to i+n, H_{i+n}) <= tau_converge. Masks
    # that follow rock rims pixel by pixel differ by ~0.2 between nudges even when no
    # segment changed, so a tighter bound is rarely met and verification (which explores
    # what no segment explains) would never run within the nudge budget.
    tau_converge: float = 0.3
    # Addition (not in the paper): the parts of the pile that no segment covers are
    # verified like segments, first (see unexplained_regions); False verifies segments
    # only, as printed.
    explore_unexplained: bool = True
    unexplained_gap_px: int = 6  # segments are grown this much before they are removed, px
    unexplained_open_radius_px: int = 7  # opening that removes slivers between them, px
    # Smallest unexplained region worth a nudge, px (the loop's smallest segment,
    # NudgeSegConfig.min_object_area_px, was 800 too until it was halved; this stayed
    # at 800, which is what that change was measured with). At 1500 px the thin
    # and small objects of ycb-more (a clamp of 1100 px, a screwdriver of 1600 px seen
    # partly) were never pushed; at 800, tuning seeds 0-29 (IoU): ycb-more 0.403 ->
    # 0.432 (never moved in the pile 9.4 -> 4.2 % of the objects), Rocks 0.772 ->
    # 0.795, GrassMoss 0.740 -> 0.755, YCB 0.671 -> 0.676, for +0.9 nudges on
    # GrassMoss and +1.3 on ycb-more.
    unexplained_min_area_px: int = 800
    # A verification push that touched nothing tested nothing: it is tried again from
    # another side, up to this many pushes per region (1 = no retry).
    unexplained_attempts: int = 2
    # Addition: a verification push that revealed an object no segment held (a
    # "created" segment) sends the loop back to nudging, like a split.
    resume_on_new_segment: bool = True
    # Addition: so does a push that lost its flow over an object's worth of the pile
    # away from the segments (a topple; see lost_area): the hypothesis is untested.
    resume_on_lost_flow: bool = True
    # Occlusion at a moving object's rim also fails the flow's round trip, in a band
    # about as wide as the motion next to the object's segment. Lost flow counts only
    # this far from the segments and as a solid area (an opening of half this radius).
    lost_margin_px: int = 10
    # Addition: with the loop's belief (belief.py), verification pushes only the
    # segments not yet confirmed (a nudge moved them as one body since they were
    # revealed: the test verification makes) and the parts of the pile that no nudge
    # moved, each until it moved or was tried belief.max_region_attempts times. False
    # verifies every segment once and each unexplained region up to
    # unexplained_attempts pushes.
    use_belief: bool = True
    # With use_belief: confirmed segments get no verification push of their own.
    skip_confirmed: bool = True
    # Addition (with use_belief): a verification push after which its segment is still
    # not confirmed (no cluster moved it, or its mask changed) tested nothing: the
    # segment is pushed again, up to this many pushes in all. The next push is longer
    # after contact without motion (the belief's retry factor) and comes from another
    # side after a push that touched nothing. 1: one push per segment, as printed.
    verify_attempts: int = 1
    # Addition (with skip_confirmed): a confirmed segment with a merge among its
    # ancestors (merging by motion joined two segments into it) is verified all the
    # same. Merging trusts one nudge in which two neighbours moved as one body; look-alike
    # neighbours pushed together do, and then move as one again, which confirms the
    # merged segment. Verification's push from its far rim through its centre is the
    # paper's test of it. Tuning seeds (IoU, off -> on): grassmoss 0-29 0.747 -> 0.767,
    # 30-59 0.749 -> 0.776 (+0.8 nudges); rocks, ycb and ycb-attached within +-0.005.
    verify_merged: bool = True
    # Addition (None = off, as printed: the paper pushes towards the centre from where
    # it does not say): a verification push comes from the side least aligned with the
    # earlier pushes that met its segment (those whose path crosses it within this many
    # pixels of the tool's start, plus the policy's boundary offset). A stack, or a box
    # with another leaning on it, moves as one body whenever its base is pushed, so a
    # second push from the side that revealed the segment repeats that test instead of
    # making a new one. Tried at 30 px on tuning seeds 0-59: IoU +0.012 (YCB), -0.008
    # (YCB-attached), -0.003 (GrassMoss), +0.016 (Rocks), +0.009 (ycb-more), all
    # inside +-0.022 (docs/issue10.md).
    verify_new_side_px: float | None = None

    def __post_init__(self) -> None:
        if self.n_compare < 1:
            raise ValueError(f"n_compare must be >= 1, got {self.n_compare}")
        if not 0.0 <= self.tau_converge < 1.0:
            raise ValueError(f"tau_converge must be in [0, 1), got {self.tau_converge}")
        if self.verify_attempts < 1:
            raise ValueError(f"verify_attempts must be >= 1, got {self.verify_attempts}")
        if self.unexplained_attempts < 1:
            raise ValueError(f"unexplained_attempts must be >= 1, got {self.unexplained_attempts}")
        for name in (
            "unexplained_gap_px",
            "unexplained_open_radius_px",
            "unexplained_min_area_px",
            "lost_margin_px",
        ):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if self.verify_new_side_px is not None and not self.verify_new_side_px >= 0:
            raise ValueError(
                f"verify_new_side_px must be >= 0 or None, got {self.verify_new_side_px}"
            )


class ConvergenceWindow:
    """The last ``n + 1`` hypotheses, each carried along to the latest frame.

    :meth:`push` adds ``H_{i+n}`` and returns ``1 - meanIoU(H_i, H_{i+n})`` (NaN until
    ``n + 1`` hypotheses are in), ``H_i`` warped forward by every nudge since, so that
    both live in the same pixel grid. Segments smaller than ``min_area_px`` in either
    hypothesis are left out of that comparison (1: none is).
    """

    def __init__(self, n: int, *, min_area_px: int = 1) -> None:
        if n < 1:
            raise ValueError(f"n must be >= 1, got {n}")
        if min_area_px < 1:
            raise ValueError(f"min_area_px must be >= 1, got {min_area_px}")
        self.n = n
        self.min_area_px = min_area_px
        self.hypotheses: list[NDArray[np.uint16]] = []

    def carry(
        self,
        flow: NDArray[np.float32] | ForwardMap,
        *,
        close_radius_px: int = 1,
        box: Box | None = None,
        warped: tuple[NDArray[np.uint16], NDArray[np.uint16]] | None = None,
    ) -> None:
        """Warp every hypothesis of the window by a nudge's flow (before -> after), or
        its :class:`~nudgeseg.perception.masks.ForwardMap`.

        With ``box`` the flow is that crop's, ``(h, w, 2)``, and only the crop of each
        hypothesis moves; outside it a hypothesis stays as it is (the loop's crop holds
        the pile, which holds every segment). ``warped`` is ``(h, moved)``: a hypothesis
        of the window (the same object) that the caller has already warped by this flow
        and closed by this radius (``moved``, of the crop with ``box``), taken as is.
        The oldest hypothesis of a full window is dropped instead of carried: the next
        :meth:`push` would drop it unread.
        """
        hypotheses = self.hypotheses[-self.n :]

        def moved(h: NDArray[np.uint16]) -> NDArray[np.uint16]:
            if warped is not None and h is warped[0]:
                return warped[1]
            return warp_labels(h if box is None else h[box], flow, close_radius_px=close_radius_px)

        if box is None:
            self.hypotheses = [moved(h) for h in hypotheses]
            return
        carried = []
        for h in hypotheses:
            whole = h.copy()  # the window's hypotheses are also the run's records
            whole[box] = moved(h)
            carried.append(whole)
        self.hypotheses = carried

    def push(self, labels: NDArray[np.uint16]) -> float:
        """Add the newest hypothesis; the change against the one ``n`` steps back."""
        self.hypotheses = [*self.hypotheses, labels][-(self.n + 1) :]
        if len(self.hypotheses) < self.n + 1:
            return float("nan")
        old, new = self.hypotheses[0], labels
        if self.min_area_px > 1:
            old, new = _without_small(old, self.min_area_px), _without_small(new, self.min_area_px)
        return 1.0 - mean_iou(old, new)

    def restart(self, labels: NDArray[np.uint16]) -> None:
        """Start over from ``labels`` (after a split sent the loop back to nudging)."""
        self.hypotheses = [labels]


def lost_area(lost: NDArray[np.bool_], *label_images: NDArray[np.uint16], margin_px: int) -> int:
    """Area of the solid parts of ``lost`` farther than ``margin_px`` from the segments.

    ``lost`` is where a nudge's flow failed its round trip inside the pile. Near a
    moving segment that is occlusion at its rim; away from every segment, a solid lost
    area means something moved that the flow could not follow (a topple).
    """
    rest = (lost & ~near_segments(*label_images, margin_px=margin_px)).view(np.uint8)
    if not rest.any():
        return 0
    return int(np.count_nonzero(open_mask(rest, margin_px // 2)))


def _without_small(labels: NDArray[np.uint16], min_area_px: int) -> NDArray[np.uint16]:
    """``labels`` with its segments smaller than ``min_area_px`` set to background."""
    small = np.bincount(labels.ravel()) < min_area_px
    small[0] = False
    return np.where(small[labels], 0, labels).astype(np.uint16) if small.any() else labels


def verification_incomplete(
    events: Sequence[SegmentEvent],
    lost_px: int,
    *,
    min_area_px: int,
    config: TerminationConfig = TerminationConfig(),
) -> bool:
    """Whether a verification push showed the hypothesis incomplete, beyond a split of
    the verified segment itself (which the loop tests from its descendants).

    True if the push split some other segment (the pushed one moved its neighbour and
    part of that stayed), or, with ``resume_on_new_segment``, revealed an object no
    segment held, or, with ``resume_on_lost_flow``, lost its flow over at least
    ``min_area_px`` (an object's worth) of solid area away from the segments: a topple
    gives flow that fails its round trip, so nothing is clustered and no segment is
    created or split; the hypothesis is then untested, not confirmed.
    """
    if any(e.action == "split" for e in events):
        return True
    if config.resume_on_new_segment and any(e.action == "created" for e in events):
        return True
    return config.resume_on_lost_flow and lost_px >= min_area_px


def verification_nudge(
    mask: NDArray[np.bool_],
    *,
    offset_px: float,
    avoid: NDArray[np.bool_] | None = None,
    not_from: NDArray[np.float64] | None = None,
    towards: NDArray[np.float64] | None = None,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """A push of one segment towards its geometric centre (Sec. II-C).

    The start point is chosen like ``N_1`` in Eq. (1): the vertex of the segment's convex
    hull farthest from its centroid, stepped ``offset_px`` outwards. A push from the
    farthest rim through the centre crosses the whole segment, so if the segment is two
    objects the tool meets one first and the two move differently. Hull vertices whose
    start point would fall on ``avoid`` (the other segments) are passed over when any
    other vertex is free, since the tool cannot be put down on another object.

    Parameters
    ----------
    mask : (H, W) bool segment.
    offset_px : distance outside the hull vertex where the tool starts, pixels.
    avoid : optional (H, W) bool pixels the start point should not lie on.
    not_from : optional (M, 2) unit push directions already tried (that touched
        nothing); the push then comes from the side least aligned with any of them
        (the opposite side after one miss).
    towards : optional (2,) (u, v) point to push towards instead of the centroid (the
        start is then the hull vertex farthest from it).

    Returns
    -------
    point_px : (2,) (u, v) start of the push, pixels.
    direction_px : (2,) unit (du, dv) from the start point towards the centroid.

    Raises
    ------
    ValueError
        If ``mask`` is not a non-empty (H, W) bool array.
    """
    mask = check_mask("mask", mask)
    if avoid is not None:
        avoid = check_mask("avoid", avoid, shape=mask.shape)
    if not mask.any():
        raise ValueError("mask must contain at least one True pixel")
    h, w = mask.shape
    vs, us = nonzero_in_box(mask)
    centre = np.array([us.mean(), vs.mean()])
    if towards is not None:
        centre = np.asarray(towards, dtype=np.float64).reshape(2)
    pts = np.stack([us, vs], axis=1).astype(np.int32)
    hull = cv2.convexHull(pts).reshape(-1, 2).astype(np.float64)
    radial = hull - centre
    dist = np.linalg.norm(radial, axis=1)
    if dist.max() < 1e-9:
        # A one-pixel segment has no rim; push it from the left.
        return np.clip(centre - [offset_px, 0.0], 0, [w - 1, h - 1]), np.array([1.0, 0.0])
    unit = radial / np.maximum(dist, 1e-9)[:, None]
    starts = np.clip(hull + offset_px * unit, [0.0, 0.0], [w - 1.0, h - 1.0])
    order = [int(i) for i in np.argsort(-dist, kind="stable")]
    if avoid is not None:
        free = ~avoid[np.rint(starts[:, 1]).astype(int), np.rint(starts[:, 0]).astype(int)]
        order = [i for i in order if free[i]] or order
    if not_from is not None:
        # Another side than the pushes tried already: the vertex whose push direction
        # (-unit) is least aligned with any of them, the farthest among equals.
        away = np.asarray(not_from, dtype=np.float64).reshape(-1, 2)
        alignment = np.max(-unit[order] @ away.T, axis=1)
        order = [order[int(np.argmin(alignment))]]
    point = starts[order[0]]
    direction = centre - point
    return point, direction / np.linalg.norm(direction)


def push_across(
    region: NDArray[np.bool_],
    labels: NDArray[np.integer],
    pile: NDArray[np.bool_],
    *,
    offset_px: float,
    not_from: NDArray[np.float64] | None = None,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """A push across a region of the pile that no segment explains, towards the pile.

    Such a region is mostly table between objects, so its own centroid is no target:
    the push starts outside the region's hull vertex farthest from the pile's centroid
    and goes towards that centroid, like ``N_1`` (Eq. (1)); a start on a segment is
    avoided, and ``not_from`` (directions tried already) sends it from another side.
    See :func:`verification_nudge`.
    """
    pv, pu = nonzero_in_box(np.asarray(pile, dtype=bool))
    return verification_nudge(
        region,
        offset_px=offset_px,
        avoid=np.asarray(labels) > 0,
        not_from=not_from,
        towards=np.array([pu.mean(), pv.mean()]) if pu.size else None,
    )


def unexplained_regions(
    pile: NDArray[np.bool_],
    labels: NDArray[np.integer],
    *,
    config: TerminationConfig = TerminationConfig(),
) -> list[NDArray[np.bool_]]:
    """Parts of the pile that no segment explains, largest first (addition).

    The active step's pile ``C({O})`` (Sec. II-A) is the first hypothesis of where the
    objects are; every segment explains a part of it. An object that no nudge has moved
    yet lies in the rest, which verification (Sec. II-C) treats like one more segment:
    if nudging it reveals a new motion, the hypothesis was incomplete. The rest is the
    pile minus the segments grown by ``unexplained_gap_px`` (their rims and the seams
    between them are not unexplained objects), opened with a disk of
    ``unexplained_open_radius_px`` so that slivers between segments go, and cut into
    connected regions of at least ``unexplained_min_area_px``.

    Parameters
    ----------
    pile : (H, W) bool pile hypothesis in the frame of ``labels``.
    labels : (H, W) uint16 hypothesis, 0 = background.
    config : the unexplained_* fields.

    Returns
    -------
    List of (H, W) bool masks, by decreasing area.
    """
    pile = check_mask("pile", pile)
    labels = check_labels("labels", labels, shape=pile.shape)
    seg = np.asarray((labels > 0).view(np.uint8))
    if config.unexplained_gap_px > 0:
        seg = np.asarray(cv2.dilate(seg, disk(config.unexplained_gap_px)))
    rest = np.asarray((pile & (seg == 0)).view(np.uint8))
    rest = open_mask(rest, config.unexplained_open_radius_px)
    n, comp, stats, _ = cv2.connectedComponentsWithStats(np.ascontiguousarray(rest), connectivity=8)
    order = np.argsort(-stats[1:, cv2.CC_STAT_AREA], kind="stable") + 1
    return [
        comp == i
        for i in order
        if stats[i, cv2.CC_STAT_AREA] >= max(config.unexplained_min_area_px, 1)
    ]
