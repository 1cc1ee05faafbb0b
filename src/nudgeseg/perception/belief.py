"""What the nudges so far have shown about the pile: the belief an exploring policy acts on.

Not in the paper. The paper's policy (Sec. II-B-1) looks only at the flow of the last
nudge inside the current segments, so it keeps pushing objects it has already
separated and never pushes an object no nudge has moved yet: on YCB the runs ended with
a third of the objects never moved. The loop keeps a :class:`PileBelief` across the
nudges of a run, in the pixels of the latest frame, and hands it to the policy:

- ``moved``: every pixel some nudge's motion clusters covered. The part of the pile
  (Sec. II-A's hull, grown by the segments) that is neither moved nor a segment is
  *unexplored*: an object may sit there that no nudge has moved yet.
- ``tried``: pushes aimed at an unexplored region that revealed nothing (no new motion
  there). A region tried ``max_region_attempts`` times is explained as table, or as
  something that does not move.
- ``confirmations``: per segment, how many nudges moved it as one body since it was
  revealed (created, split off or merged) and kept its mask (IoU with its parent's
  carried mask at least ``stable_iou``). A segment that moved again without splitting
  or changing passed the test of the paper's verification (Sec. II-C: a push that does
  not split it) and its convergence test; it is *confirmed* and not pushed again.
- ``retry_factor``: after pushes that touched something but showed no motion (a
  perception miss on a low-texture object, or a push too short to move it), the next
  push is longer by this factor.
- A disruptive nudge (one that lost its flow over an object's worth of the pile, a
  topple) puts every segment near the lost area back in question.
- ``heights``: how high above the table each pixel's surface is, triangulated from the
  active step's camera move (:func:`~nudgeseg.perception.pile.height_map`) and carried
  by every nudge's flow; the loop starts a push on top of a box when its target stands
  on that box (``NudgeSegConfig.support``).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from nudgeseg.perception.masks import (
    ForwardMap,
    SegmentEvent,
    iou_matrix,
    solidity,
    warp_mask,
    warp_values,
)
from nudgeseg.perception.morphology import Box, bounding_box, near_segments, uncrop
from nudgeseg.perception.termination import TerminationConfig, unexplained_regions

__all__ = ["BeliefConfig", "PileBelief"]


@dataclass(frozen=True)
class BeliefConfig:
    """Knobs of the belief over the pile (an addition, used by the ``explore`` policy)."""

    # Pushes at an unexplored region that reveal nothing before it counts as explained.
    max_region_attempts: int = 3
    # A push into a region counts as "revealed nothing" when less than this share of the
    # region moved.
    region_moved_fraction: float = 0.2
    # Nudges a segment must move as one body after it was revealed to be confirmed, each
    # leaving its mask stable: IoU of at least stable_iou between the segment carried
    # over by the nudge's flow and its refined mask (the paper's convergence test, per
    # segment). On tuning seeds 0-11 "moved once" ended GrassMoss runs after 5.3 nudges
    # with a quarter of the rocks half segmented; "moved twice" lifted its IoU 0.65 ->
    # 0.71 but spent the whole budget on YCB. With snap-edges, tuning seeds 0-29:
    # confirmed at once (confirm_moves 0) gave YCB IoU 0.584 in 5.4 nudges against 0.671
    # in 12.8; stable_iou 0.7 gave YCB 0.680 (12.4 nudges) and Rocks 0.776 (9.4 against
    # 10.5) but GrassMoss 0.723 against 0.740 and ycb-more 0.370 against 0.403, so 0.8.
    confirm_moves: int = 1
    stable_iou: float | None = 0.8
    # Addition (part of belief-verification; the paper has no per-segment belief): a
    # segment revealed by a nudge (created, not split off or merged) that touches no
    # segment it was not seen apart from counts its revealing move as one confirmation:
    # nothing beside it moved with it, so the nudge that showed it was already a test of
    # it on its own. Only if its mask's solidity (area over its convex hull's) is at
    # least isolated_min_solidity: a cluster of several objects pushed as one is seldom
    # convex (without the bound YCB-attached lost 5.9 DR75 points). Tuning seeds 0-99 at
    # 0.92, paired: 0.2-0.7 fewer nudges on every sequence, IoU within +-0.01
    # (docs/issue10.md, "Confirming a segment revealed on its own").
    confirm_isolated_reveal: bool = True
    isolated_min_solidity: float = 0.92
    # Addition, off by default (with confirm_isolated_reveal): the same test after every
    # nudge, not only at the one that revealed the segment: an unconfirmed segment that
    # now touches no segment it was not seen apart from (a neighbour it was revealed with
    # may have been told apart from it since) and is that convex counts its reveal as
    # its confirmation then.
    confirm_isolated_later: bool = False
    # Push length factor after each push that touched something and showed no motion,
    # and its cap.
    retry_distance_factor: float = 2.0
    max_retry_factor: float = 4.0
    # A segment within this distance of a disruptive nudge's lost flow is put back in
    # question, pixels.
    disrupted_margin_px: int = 10
    # Where an object may sit unmoved: the pixels of the pile that the active step's
    # camera move showed raised above the table by at least this parallax, pixels
    # (nudgeseg.perception.pile.raised_mask). None: the whole pile, table included, so
    # that a region is as large as the pile and one push cannot test it.
    raised_parallax_px: float | None = 1.5

    def __post_init__(self) -> None:
        if self.max_region_attempts < 1:
            raise ValueError(f"max_region_attempts must be >= 1, got {self.max_region_attempts}")
        if not 0.0 < self.region_moved_fraction <= 1.0:
            raise ValueError(
                f"region_moved_fraction must be in (0, 1], got {self.region_moved_fraction}"
            )
        if self.stable_iou is not None and not 0.0 < self.stable_iou <= 1.0:
            raise ValueError(f"stable_iou must be in (0, 1] or None, got {self.stable_iou}")
        if not 0.0 <= self.isolated_min_solidity <= 1.0:
            raise ValueError(
                f"isolated_min_solidity must be in [0, 1], got {self.isolated_min_solidity}"
            )
        if self.confirm_moves < 0:
            raise ValueError(f"confirm_moves must be >= 0, got {self.confirm_moves}")
        if not 1.0 <= self.retry_distance_factor <= self.max_retry_factor:
            raise ValueError(
                "need 1 <= retry_distance_factor <= max_retry_factor, got "
                f"{self.retry_distance_factor} and {self.max_retry_factor}"
            )
        if self.raised_parallax_px is not None and not self.raised_parallax_px > 0:
            raise ValueError(
                f"raised_parallax_px must be positive or None, got {self.raised_parallax_px}"
            )
        if self.disrupted_margin_px < 0:
            raise ValueError(f"disrupted_margin_px must be >= 0, got {self.disrupted_margin_px}")


@dataclass
class _Tried:
    """A push at an unexplored region that revealed nothing."""

    region: NDArray[np.bool_]  # the region pushed, latest grid
    direction: NDArray[np.float64]  # (2,) unit image direction of the push


@dataclass
class PileBelief:
    """The belief over the pile, in the pixels of the latest frame (module docstring)."""

    config: BeliefConfig
    moved: NDArray[np.bool_]  # (H, W) pixels some nudge's clusters covered
    tried: list[_Tried] = field(default_factory=list)
    confirmations: dict[int, int] = field(default_factory=dict)  # label -> moves as one
    retry_factor: float = 1.0  # push length factor for the next nudge
    # (H, W) where the active step saw something above the table; None: anywhere.
    raised: NDArray[np.bool_] | None = None
    # (H, W) float32 height above the table of each pixel's surface, metres (NaN unknown);
    # None: not measured.
    heights: NDArray[np.float32] | None = None

    @classmethod
    def empty(
        cls,
        shape: tuple[int, int],
        config: BeliefConfig | None = None,
        *,
        raised: NDArray[np.bool_] | None = None,
        heights: NDArray[np.float32] | None = None,
    ) -> PileBelief:
        """A belief before any nudge: nothing moved, nothing tried, nothing confirmed."""
        config = config if config is not None else BeliefConfig()
        return cls(config, np.zeros(shape, bool), raised=raised, heights=heights)

    # ------------------------------------------------------------------ queries

    def confirmed(self) -> frozenset[int]:
        """Labels of the segments that moved as one body often enough since revealed."""
        need = self.config.confirm_moves
        return frozenset(k for k, n in self.confirmations.items() if n >= need)

    def unexplored(
        self,
        pile: NDArray[np.bool_],
        labels: NDArray[np.uint16],
        *,
        config: TerminationConfig | None = None,
    ) -> list[NDArray[np.bool_]]:
        """The parts of ``pile`` no nudge moved and no segment explains, largest first,
        less the regions tried ``max_region_attempts`` times (see
        :func:`~nudgeseg.perception.termination.unexplained_regions` for the shape
        rules)."""
        config = config if config is not None else TerminationConfig()
        candidates = pile & ~self.moved
        if self.raised is not None:
            candidates &= self.raised
        # Worked out on the candidates' box, grown by more than the segments' gap and
        # the opening reach: the same regions as on the whole frame, at a fraction of it.
        reach = config.unexplained_gap_px + config.unexplained_open_radius_px + 2
        box = bounding_box(candidates, margin_px=reach)
        if box is None:
            return []
        regions = [
            uncrop(r, box, pile.shape)
            for r in unexplained_regions(candidates[box], labels[box], config=config)
        ]
        return [r for r in regions if self.attempts(r) < self.config.max_region_attempts]

    def attempts(self, region: NDArray[np.bool_]) -> int:
        """Pushes at ``region`` (tried regions overlapping half of it or of themselves)."""
        area = int(np.count_nonzero(region))
        n = 0
        for t in self.tried:
            overlap = int(np.count_nonzero(t.region & region))
            if overlap * 2 >= min(area, int(np.count_nonzero(t.region))) and overlap > 0:
                n += 1
        return n

    def tried_directions(self, region: NDArray[np.bool_]) -> NDArray[np.float64] | None:
        """(M, 2) directions of the pushes that revealed nothing and crossed any part of
        ``region``, or None. Looser than :meth:`attempts` on purpose: a side already
        tried for a neighbouring region is no better a side for this one."""
        dirs = [t.direction for t in self.tried if np.any(t.region & region)]
        return np.array(dirs) if dirs else None

    def crop(self, box: Box) -> PileBelief:
        """The belief inside ``box``, for a step that works on that crop; its masks are
        copies, and :meth:`paste` puts the crop's updated belief back."""
        return PileBelief(
            self.config,
            self.moved[box].copy(),
            [_Tried(t.region[box].copy(), t.direction) for t in self.tried],
            dict(self.confirmations),
            self.retry_factor,
            None if self.raised is None else self.raised[box].copy(),
            None if self.heights is None else self.heights[box].copy(),
        )

    def paste(self, part: PileBelief, box: Box) -> None:
        """Take over ``part``, the belief of the crop ``box`` after a step (:meth:`crop`);
        outside the crop the masks stay as they were (no step changes them there)."""
        self.moved[box] = part.moved
        if self.raised is not None and part.raised is not None:
            self.raised[box] = part.raised
        if self.heights is not None and part.heights is not None:
            self.heights[box] = part.heights
        tried = []
        for t in part.tried:
            region = np.zeros_like(self.moved)
            region[box] = t.region
            tried.append(_Tried(region, t.direction))
        self.tried = tried
        self.confirmations, self.retry_factor = part.confirmations, part.retry_factor

    # ------------------------------------------------------------------ updates

    def carry(self, flow: NDArray[np.float32] | ForwardMap, *, close_radius_px: int) -> None:
        """Warp every mask of the belief by a nudge's flow (before -> after), or its
        :class:`~nudgeseg.perception.masks.ForwardMap`."""
        self.moved = warp_mask(self.moved, flow, close_radius_px=close_radius_px)
        if self.raised is not None:
            self.raised = warp_mask(self.raised, flow, close_radius_px=close_radius_px)
        if self.heights is not None:
            self.heights = warp_values(self.heights, flow)
        for t in self.tried:
            t.region = warp_mask(t.region, flow, close_radius_px=close_radius_px)
        self.tried = [t for t in self.tried if t.region.any()]

    def observe(
        self,
        clusters: NDArray[np.uint16],
        events: Sequence[SegmentEvent],
        labels: NDArray[np.uint16],
        *,
        contact: bool,
        lost: NDArray[np.bool_] | None = None,
        lost_px: int = 0,
        min_area_px: int = 1,
        previous: NDArray[np.uint16] | None = None,
        target: int = 0,
        independent: frozenset[int] | None = None,
    ) -> None:
        """Take in what one nudge showed (all on the after grid, after :meth:`carry`).

        Parameters
        ----------
        clusters : (H, W) the nudge's motion clusters, warped to the after grid.
        events : the refinement's events (one per segment of ``labels``).
        labels : (H, W) the refined hypothesis.
        contact : whether the robot reported touching something.
        lost : optional (H, W) where the nudge's flow failed inside the pile.
        lost_px : the solid lost area away from the segments (the loop's ``lost_area``).
        min_area_px : the smallest object; ``lost_px`` of at least this is disruptive.
        previous : optional (H, W) the previous hypothesis carried to the after grid
            (``Ĥ_j``); with ``stable_iou`` a move counts only where the segment's mask
            stayed that close to its parent's.
        target : the label (in the previous hypothesis) the nudge was aimed at, 0 none.
        independent : optional labels of ``labels`` that were seen to move apart from
            every segment they touch. Without it any move counts; with it, a move
            counts for the target's descendant and for these only: a segment that was
            only ever shoved along with its neighbours was never tested on its own.
        """
        moving = clusters > 0
        self.moved |= moving
        alone = self._revealed_alone(events, labels, independent)
        self._confirm(events, self._stability(previous, labels), target, independent, alone)
        cfg = self.config
        if cfg.confirm_isolated_reveal and cfg.confirm_isolated_later and independent:
            for k in independent:
                if self.confirmations.get(k, 0) == 0 and self._convex(labels, k):
                    self.confirmations[k] = 1
        if moving.any() or not contact:
            self.retry_factor = 1.0
        else:
            self.retry_factor = min(
                self.retry_factor * cfg.retry_distance_factor, cfg.max_retry_factor
            )
        if lost is not None and lost_px >= min_area_px:
            near = near_segments(
                lost.view(np.uint8).astype(np.uint16), margin_px=cfg.disrupted_margin_px
            )
            for k in np.unique(labels[near & (labels > 0)]):
                self.confirmations[int(k)] = 0

    def _revealed_alone(
        self,
        events: Sequence[SegmentEvent],
        labels: NDArray[np.uint16],
        independent: frozenset[int] | None,
    ) -> frozenset[int]:
        """With ``confirm_isolated_reveal``: the segments this nudge revealed (created,
        no parent) that touch no segment they were not seen apart from and whose mask is
        as convex as one object's (solidity at least ``isolated_min_solidity``: a cluster
        of several objects pushed as one is seldom convex)."""
        cfg = self.config
        if not cfg.confirm_isolated_reveal or independent is None:
            return frozenset()
        return frozenset(
            e.label
            for e in events
            if e.action == "created"
            and not e.parents
            and e.label in independent
            and self._convex(labels, e.label)
        )

    def _convex(self, labels: NDArray[np.uint16], k: int) -> bool:
        """Whether segment ``k`` is as convex as one object: solidity at least
        ``isolated_min_solidity``."""
        return solidity(labels == k) >= self.config.isolated_min_solidity

    def _stability(
        self, previous: NDArray[np.uint16] | None, labels: NDArray[np.uint16]
    ) -> dict[tuple[int, int], float] | None:
        """IoU of each (parent, child) pair of segments, or None without ``stable_iou``."""
        if previous is None or self.config.stable_iou is None:
            return None
        iou, rows, cols = iou_matrix(previous, labels)
        return {(a, b): float(iou[i, j]) for i, a in enumerate(rows) for j, b in enumerate(cols)}

    def _confirm(
        self,
        events: Sequence[SegmentEvent],
        stability: dict[tuple[int, int], float] | None = None,
        target: int = 0,
        independent: frozenset[int] | None = None,
        alone: frozenset[int] = frozenset(),
    ) -> None:
        """New confirmation counts from the refinement's events (module docstring);
        ``alone``: segments revealed in this nudge whose reveal counts as a move
        (``confirm_isolated_reveal``, see :meth:`_revealed_alone`)."""
        children: dict[int, int] = {}
        for e in events:
            for p in e.parents:
                children[p] = children.get(p, 0) + 1
        out: dict[int, int] = {}
        for e in events:
            if len(e.parents) != 1 or children[e.parents[0]] != 1 or e.action == "split":
                # revealed, split off or merged in this nudge
                out[e.label] = 1 if e.label in alone else 0
                continue
            before = self.confirmations.get(e.parents[0], 0)
            stable = stability is None or (
                stability.get((e.parents[0], e.label), 0.0) >= (self.config.stable_iou or 0.0)
            )
            tested = independent is None or e.parents[0] == target or e.label in independent
            out[e.label] = before + (1 if e.action == "updated" and stable and tested else 0)
        self.confirmations = out

    def record_attempt(
        self,
        region: NDArray[np.bool_],
        direction: NDArray[np.float64],
        moved: NDArray[np.bool_],
        *,
        always: bool = False,
    ) -> None:
        """Note a push at ``region`` (after grid) if less than ``region_moved_fraction``
        of it moved (``moved``: the nudge's clusters on the after grid), or ``always``
        (a part of a segment, which moves whenever its segment does)."""
        area = max(int(np.count_nonzero(region)), 1)
        if always or np.count_nonzero(region & moved) < self.config.region_moved_fraction * area:
            self.tried.append(_Tried(region.copy(), np.asarray(direction, dtype=np.float64)))
