"""Where a push starts from when its target stands on another object (not in the paper).

The paper's robot pushes at one height just above the table. A tool that starts on the
table and pushes at 12 mm hits whatever stands on the table first, so an object lying
on a box (a can on the cracker box) moves only ever together with its box, and the
two stay one segment: on YCB tuning seeds 0-29, 30 of the 228 objects rested on other
objects only (not on the table), and 10 of them ended merged into their support (33 %,
against 7 % of the objects on the table).

The active step's camera move gives every pixel's height above the table
(:func:`~nudgeseg.perception.pile.height_map`, carried by the belief). A push whose
start point sees the top of something (a support) and whose target stands on that
support is asked to start on the support's top
(``Robot.nudge(..., support_height_m=...)``): the robot lifts the start pixel onto the
plane that high and pushes its usual height above it. The target stands on the support
when its lowest visible parts are not below the support's top (a can standing on the
table beside a box has its sides down to the table) and its top rises at least
``clearance_m + margin_m`` above it (else the tool would pass over it).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from nudgeseg.perception.checks import check_labels, check_mask
from nudgeseg.perception.morphology import disk, segment_windows, uncrop

__all__ = ["SupportConfig", "StackedPart", "support_height", "stacked_parts"]


@dataclass(frozen=True)
class SupportConfig:
    """Knobs of :func:`support_height` (the ``push-height`` addition)."""

    # Off by default: every push starts on the table, as in the paper. On, YCB tuning
    # seeds 0-29 gave IoU 0.678 / DR75 63.7 % in 10.9 nudges against 0.674 / 64.3 % in
    # 11.1 (16 of 326 pushes started on a support; see the module docstring); seeds
    # 0-99, paired: +0.009 +- 0.012 IoU, +1.5 +- 1.9 points DR75. Not a clear gain.
    enabled: bool = False
    # A start point whose surface is lower than this is on the table, metres.
    min_support_m: float = 0.02
    # The robot's push height above the surface it starts on, metres (SimRobot's tool
    # pushes 12 mm above it).
    clearance_m: float = 0.012
    # The target's top must rise this much above the push height, metres.
    margin_m: float = 0.01
    # The target's lowest parts (this percentile of its heights) may lie at most
    # below_m under the support's top for it to stand on the support, metres.
    low_percentile: float = 10.0
    below_m: float = 0.01
    top_percentile: float = 75.0  # the target's top: this percentile of its heights
    radius_px: int = 4  # the support is the median height within this of the start, px
    # The support must be flat there: the interquartile range of its heights within
    # this, metres. A start point on the side of a box seen from above and aslant reads
    # heights that change by centimetres across a few pixels; the tool cannot stand on
    # that (the window's rim may see an edge, hence quartiles).
    flat_m: float = 0.01
    min_samples: int = 5  # fewer known heights than this (start or target): table
    max_support_m: float = 0.13  # higher supports are not pushed from, metres
    # Stacked parts (stacked_parts): a segment's flat top is the most frequent height
    # (bins of plateau_bin_m) of at least min_support_m over at least a small object's
    # area; a part rising clearance_m + margin_m above it, of at least a small object's
    # area, whose rim within the segment lies between the top (less below_m) and that
    # rise for at least on_top_fraction, may be another object lying on it. Each is
    # pushed once from the top (max_attempts), like a never-moved part of the pile.
    plateau_bin_m: float = 0.005
    on_top_fraction: float = 0.5
    rim_px: int = 3
    max_attempts: int = 1
    # A stacked part's push starts on the top, this far from the part, pixels.
    start_min_px: float = 5.0
    start_max_px: float = 14.0

    def __post_init__(self) -> None:
        for name in (
            "min_support_m",
            "clearance_m",
            "margin_m",
            "below_m",
            "max_support_m",
            "flat_m",
            "plateau_bin_m",
        ):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be finite and >= 0, got {v}")
        for name in ("low_percentile", "top_percentile"):
            v = getattr(self, name)
            if not 0.0 <= v <= 100.0:
                raise ValueError(f"{name} must be in [0, 100], got {v}")
        if self.radius_px < 0:
            raise ValueError(f"radius_px must be >= 0, got {self.radius_px}")
        if self.min_samples < 1:
            raise ValueError(f"min_samples must be >= 1, got {self.min_samples}")
        if not self.plateau_bin_m > 0:
            raise ValueError(f"plateau_bin_m must be > 0, got {self.plateau_bin_m}")
        if not 0.0 <= self.on_top_fraction <= 1.0:
            raise ValueError(f"on_top_fraction must be in [0, 1], got {self.on_top_fraction}")
        if self.rim_px < 1:
            raise ValueError(f"rim_px must be >= 1, got {self.rim_px}")
        if self.max_attempts < 0:
            raise ValueError(f"max_attempts must be >= 0, got {self.max_attempts}")


def support_height(
    heights: NDArray[np.floating],
    point_px: NDArray[np.floating],
    target: NDArray[np.bool_],
    *,
    config: SupportConfig = SupportConfig(),
) -> float:
    """The height of the surface a push at ``target`` should start on, metres (0: the
    table).

    Parameters
    ----------
    heights : (H, W) height above the table of each pixel's surface, metres, NaN unknown.
    point_px : (2,) (u, v) start of the push, pixels.
    target : (H, W) bool, the segment or region the push is aimed at.
    config : see :class:`SupportConfig`.

    Returns
    -------
    The median height around the start point (the target's own pixels left out) when
    it is at least ``min_support_m``, at most ``max_support_m``, flat (``flat_m``), the
    target stands on it and rises high enough above it (module docstring); else 0.
    """
    hts = np.asarray(heights, dtype=np.float32)
    if hts.ndim != 2:
        raise ValueError(f"heights must be an (H, W) array, got shape {hts.shape}")
    target = check_mask("target", target, shape=hts.shape)
    if not config.enabled:
        return 0.0
    p = np.asarray(point_px, dtype=np.float64).reshape(-1)
    if p.shape != (2,) or not np.all(np.isfinite(p)):
        raise ValueError(f"point_px must be a finite (u, v), got {p.tolist()}")
    h, w = hts.shape
    u, v = int(round(p[0])), int(round(p[1]))
    r = config.radius_px
    if not (0 <= u < w and 0 <= v < h):
        return 0.0
    win = (slice(max(v - r, 0), v + r + 1), slice(max(u - r, 0), u + r + 1))
    around = hts[win][~target[win]]
    around = around[np.isfinite(around)]
    if around.size < config.min_samples:
        return 0.0
    support = float(np.median(around))
    if not config.min_support_m <= support <= config.max_support_m:
        return 0.0
    q1, q3 = np.percentile(around, [25.0, 75.0])
    if float(q3 - q1) > config.flat_m:
        return 0.0
    own = hts[target]
    own = own[np.isfinite(own)]
    if own.size < config.min_samples:
        return 0.0
    low = float(np.percentile(own, config.low_percentile))
    top = float(np.percentile(own, config.top_percentile))
    if low < support - config.below_m or top < support + config.clearance_m + config.margin_m:
        return 0.0
    return support


@dataclass(frozen=True)
class StackedPart:
    """A part of a segment that may be an object lying on the segment's top, and the
    push that would test it: from the top, across the part."""

    mask: NDArray[np.bool_]  # (H, W) the part
    point_px: NDArray[np.float64]  # (2,) (u, v) start of the push, on the top
    direction_px: NDArray[np.float64]  # (2,) unit image direction, towards the part
    support_m: float  # height of the top, metres


def stacked_parts(
    labels: NDArray[np.uint16],
    heights: NDArray[np.floating],
    *,
    min_area_px: int,
    towards: NDArray[np.floating] | None = None,
    config: SupportConfig = SupportConfig(),
) -> list[StackedPart]:
    """Parts of segments that may be objects lying on the segment's flat top.

    A nudge from the table moves a box together with everything lying on it, so Algorithm
    1 keeps them one segment. Where a segment's heights show a flat top (a plateau) and a
    part rising clearly above it that sits on it (its rim inside the segment is on the
    plateau), that part is a candidate object of its own; the loop pushes it from the
    plateau (:func:`support_height`), as it pushes a never-moved part of the pile. A
    standing box has no plateau under its top; a single object's curved top seldom
    rises ``clearance_m + margin_m`` above a flat part of itself.

    The push starts on the plateau between ``start_min_px`` and ``start_max_px`` from
    the part, on the side of the part away from ``towards`` (the pile's centre, so that
    it pushes inwards), and goes through the part's centroid; a part with no such start
    that :func:`support_height` accepts is left out.

    Parameters
    ----------
    labels : (H, W) uint16 hypothesis, 0 = background.
    heights : (H, W) heights above the table, metres, NaN unknown.
    min_area_px : the smallest object, pixels (plateaus and parts smaller are ignored).
    towards : optional (2,) (u, v) the pushes should head for.
    config : see :class:`SupportConfig`.

    Returns
    -------
    The parts, largest first; none when ``config.enabled`` is off.
    """
    lab = check_labels("labels", labels)
    hts = np.asarray(heights, dtype=np.float32)
    if hts.shape != lab.shape:
        raise ValueError(f"heights has shape {hts.shape}, the labels {lab.shape}")
    if not config.enabled:
        return []
    rise = config.clearance_m + config.margin_m
    ring_kernel = disk(config.rim_px)
    found: list[tuple[int, StackedPart]] = []
    for k, box in segment_windows(lab, config.rim_px + 1):
        seg = lab[box] == k
        win = hts[box]
        known = seg & np.isfinite(win)
        raised = known & (win >= config.min_support_m)
        if np.count_nonzero(raised) < 2 * min_area_px:
            continue
        values = win[raised]
        bins = np.floor(values / config.plateau_bin_m).astype(np.int64)
        counts = np.bincount(bins - bins.min())
        top_bin = int(np.argmax(counts)) + int(bins.min())
        if counts.max() < min_area_px:
            continue
        on_bin = bins == top_bin
        plateau = float(np.median(values[on_bin]))
        upper = (known & (win > plateau + rise)).view(np.uint8)
        n, comp, stats, _ = cv2.connectedComponentsWithStats(upper, connectivity=8)
        # Where a part meets the top: its own lower sides (between the top and the
        # part's threshold) or the top itself, not a drop below the top.
        between = known & (win >= plateau - config.below_m) & (win <= plateau + rise)
        for i in range(1, n):
            if stats[i, cv2.CC_STAT_AREA] < min_area_px:
                continue
            part = comp == i
            rim = (cv2.dilate(part.view(np.uint8), ring_kernel) > 0) & ~part & seg
            n_rim = int(np.count_nonzero(rim))
            if n_rim == 0 or np.count_nonzero(rim & between) < config.on_top_fraction * n_rim:
                continue
            top = seg & known & (np.abs(win - plateau) <= config.plateau_bin_m)
            mask = uncrop(part, box, lab.shape)
            push = _push_from_top(mask, uncrop(top, box, lab.shape), hts, towards, config)
            if push is not None:
                found.append((int(stats[i, cv2.CC_STAT_AREA]), push))
    found.sort(key=lambda t: -t[0])
    return [p for _, p in found]


def _push_from_top(
    part: NDArray[np.bool_],
    top: NDArray[np.bool_],
    heights: NDArray[np.float32],
    towards: NDArray[np.floating] | None,
    config: SupportConfig,
    tries: int = 8,
) -> StackedPart | None:
    """The push at ``part`` from a point of ``top`` (the plateau it lies on), or None."""
    outside = np.ascontiguousarray((~part).view(np.uint8))
    dist = cv2.distanceTransform(outside, cv2.DIST_L2, 3)
    vs, us = np.nonzero(top & (dist >= config.start_min_px) & (dist <= config.start_max_px))
    if vs.size == 0:
        return None
    pv, pu = np.nonzero(part)
    centre = np.array([pu.mean(), pv.mean()])
    pts = np.column_stack([us, vs]).astype(np.float64)
    away = centre - np.asarray(towards, dtype=np.float64) if towards is not None else None
    if away is not None and np.linalg.norm(away) > 1e-9:
        score = (pts - centre) @ (away / np.linalg.norm(away))
    else:
        score = -dist[vs, us].astype(np.float64)
    for j in np.argsort(-score, kind="stable")[:tries]:
        start = pts[j]
        direction = centre - start
        norm = float(np.linalg.norm(direction))
        if norm < 1e-9:
            continue
        support = support_height(heights, start, part, config=config)
        if support > 0.0:
            return StackedPart(part, start, direction / norm, support)
    return None
