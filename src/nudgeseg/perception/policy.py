"""Where and in which direction to nudge next (Sec. II-B-1, Eq. (5)).

The paper's policy looks at the optical flow of the last nudge inside every segment of
the current hypothesis, summarises it by its covariance ``Σ`` (Eq. (5)) and the
condition number ``κ = |λ_max| / |λ_min|`` of ``Σ``, and nudges the segment with the
*second* largest ``κ`` (``κ_*``) along its eigenvector ``v_min``; when ``κ_* ≤ τ`` the
motion cue behind it is deemed noise and the segment with the largest ``κ`` is nudged
instead.

Two things the paper leaves open are fixed here and documented where they are decided:

- ``v_min`` is only defined up to sign. We push *into the pile*: the sign is chosen so
  that ``v_min`` points from the segment's centroid towards the centroid of all
  segments. The tool then starts on the segment's side that faces away from the pile,
  which is where free table is, so the tool can be put down without landing on another
  object, and the push drives the segment against its neighbours, which is what makes
  them move differently and separate in the next flow.
- The nudge point. The tool must start just *outside* the segment, on the side opposite
  the push, so that the push moves the segment along the chosen direction: we walk from
  the centroid along ``-v`` to the segment's farthest pixel on that ray and step
  ``boundary_offset_px`` further out.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import cv2
import numpy as np
from numpy.typing import NDArray
from scipy import ndimage

from nudgeseg.perception.checks import check_flow, check_labels, check_mask

__all__ = [
    "NoSegmentError",
    "PolicyConfig",
    "ClusterStats",
    "NudgeDecision",
    "cluster_statistics",
    "choose_nudge",
    "verification_nudge",
    "boundary_point",
    "unexplained_regions",
]

#: Floor added to both eigenvalues of Σ before taking their ratio, px^2. A segment whose
#: flow is exactly constant (an oracle flow, a segment that did not move) has
#: ``λ_min = λ_max = 0``; with the floor its ``κ`` is 1, i.e. "no directional
#: structure", instead of 0/0. Real flow noise is ~1e-3 px^2 or more, so the floor does
#: not change ``κ`` of any segment whose flow varies measurably.
KAPPA_EPS = 1e-6


class NoSegmentError(ValueError):
    """The hypothesis holds no segment the policy could nudge."""


@dataclass(frozen=True)
class PolicyConfig:
    """Knobs of the nudging policy (Sec. II-B-1)."""

    kind: Literal["eigen", "random"] = "eigen"  # "eigen": the paper; "random": ablation
    tau_kappa: float = 1.5  # τ, condition-number threshold below which κ_* is noise
    distance_m: float = 0.005  # push length of a nudge after first contact, metres
    boundary_offset_px: float = 6.0  # how far outside the segment the tool starts, pixels
    min_area_px: int = 50  # segments smaller than this are not nudged, pixels
    min_flow_px: int = 20  # segments with fewer valid flow vectors get no statistics
    # Verification of the unexplained pile (see unexplained_regions): parts of the pile
    # that no segment covers are nudged like segments; False verifies segments only.
    explore_unexplained: bool = True
    unexplained_gap_px: int = 6  # segments are grown this much before they are removed, px
    unexplained_open_px: int = 15  # opening diameter that removes slivers between them, px
    unexplained_min_area_px: int = 1500  # smallest unexplained region worth a nudge, px
    # A verification push that touched nothing tested nothing: it is tried again from
    # another side, up to this many pushes per region (1 = no retry).
    unexplained_attempts: int = 2

    def __post_init__(self) -> None:
        if self.kind not in ("eigen", "random"):
            raise ValueError(f"kind must be 'eigen' or 'random', got {self.kind!r}")
        if not np.isfinite(self.tau_kappa) or self.tau_kappa < 1.0:
            raise ValueError(f"tau_kappa must be >= 1 (κ >= 1 always), got {self.tau_kappa}")
        if not self.distance_m > 0:
            raise ValueError(f"distance_m must be positive, got {self.distance_m}")
        if self.boundary_offset_px < 0:
            raise ValueError(f"boundary_offset_px must be >= 0, got {self.boundary_offset_px}")
        if self.unexplained_attempts < 1:
            raise ValueError(f"unexplained_attempts must be >= 1, got {self.unexplained_attempts}")
        for name in ("unexplained_gap_px", "unexplained_open_px", "unexplained_min_area_px"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if self.min_flow_px < 3:
            raise ValueError(
                f"min_flow_px must be >= 3 for a 2x2 covariance, got {self.min_flow_px}"
            )


@dataclass(frozen=True)
class ClusterStats:
    """Flow statistics of one segment (Eq. (5)); pixel units throughout."""

    label: int  # segment label k in the hypothesis
    area: int  # number of pixels of the segment
    centroid: NDArray[np.float64]  # (2,) (u, v) mean pixel position
    mean_flow: NDArray[np.float64]  # (2,) E(ṗ^k), (dx, dy) pixels
    covariance: NDArray[np.float64]  # (2, 2) Σ^k of Eq. (5), px^2
    lambda_min: float  # smaller eigenvalue of Σ^k, px^2
    lambda_max: float  # larger eigenvalue of Σ^k, px^2
    v_min: NDArray[np.float64]  # (2,) unit eigenvector of λ_min, (du, dv), sign arbitrary
    v_max: NDArray[np.float64]  # (2,) unit eigenvector of λ_max, (du, dv), sign arbitrary
    kappa: float  # κ = (|λ_max| + ε) / (|λ_min| + ε), ε = KAPPA_EPS; >= 1


@dataclass(frozen=True)
class NudgeDecision:
    """One nudge the policy asks for, in the pixel coordinates of the hypothesis."""

    label: int  # segment to nudge (0 when no segment was available)
    kappa: float  # κ of that segment (nan for the random policy without statistics)
    point_px: NDArray[np.float64]  # (2,) (u, v) where the tool starts, pixels
    direction_px: NDArray[np.float64]  # (2,) unit push direction in the image, (du, dv)
    reason: str  # which rule picked it, e.g. "second_largest_kappa"


def cluster_statistics(
    flow: NDArray[np.floating],
    labels: NDArray[np.integer],
    *,
    valid: NDArray[np.bool_] | None = None,
    min_flow_px: int = 3,
) -> list[ClusterStats]:
    """Per-segment flow covariance, its eigen-decomposition and condition number (Eq. (5)).

    Parameters
    ----------
    flow : (H, W, 2) float, ``(dx, dy)`` pixels, defined on the grid of ``labels``.
    labels : (H, W) uint16, 0 = background, 1..K segments.
    valid : optional (H, W) bool; only flow vectors where it is True enter the statistics
        (e.g. the pixels a forward-warped flow actually reached).
    min_flow_px : segments with fewer valid flow vectors than this are skipped.

    Returns
    -------
    One :class:`ClusterStats` per segment with enough valid flow, in increasing label
    order. ``Σ`` is the population covariance (normalised by N), as ``E(.)`` in Eq. (5).
    """
    labels = check_labels("labels", labels)
    flow = check_flow("flow", flow, shape=labels.shape)
    if valid is not None:
        valid = check_mask("valid", valid, shape=labels.shape)
    out: list[ClusterStats] = []
    boxes: list[tuple[slice, slice] | None] = ndimage.find_objects(labels)  # type: ignore[assignment]
    for k, box in enumerate(boxes, start=1):
        if box is None:
            continue
        mask = labels[box] == k
        rows, cols = np.nonzero(mask)
        area = int(rows.size)
        rows, cols = rows + box[0].start, cols + box[1].start
        fmask = mask if valid is None else mask & valid[box]
        f = flow[box][fmask].astype(np.float64)
        if len(f) < max(min_flow_px, 3):
            continue
        mean = f.mean(axis=0)
        cov = np.asarray(np.cov(f, rowvar=False, bias=True), dtype=np.float64)  # Eq. (5)
        eig = np.linalg.eigh(cov)  # ascending, Σ is symmetric PSD
        evals, evecs = np.asarray(eig.eigenvalues), np.asarray(eig.eigenvectors)
        lam_min, lam_max = float(evals[0]), float(evals[1])
        kappa = (abs(lam_max) + KAPPA_EPS) / (abs(lam_min) + KAPPA_EPS)
        out.append(
            ClusterStats(
                label=int(k),
                area=area,
                centroid=np.array([cols.mean(), rows.mean()], dtype=np.float64),
                mean_flow=mean,
                covariance=cov,
                lambda_min=lam_min,
                lambda_max=lam_max,
                v_min=evecs[:, 0].copy(),
                v_max=evecs[:, 1].copy(),
                kappa=float(kappa),
            )
        )
    return out


def boundary_point(
    mask: NDArray[np.bool_],
    centre: NDArray[np.float64],
    direction: NDArray[np.float64],
    *,
    offset_px: float,
) -> NDArray[np.float64]:
    """Start point for a push of ``mask`` along ``direction``.

    Walks from ``centre`` along ``-direction`` in half-pixel steps, takes the farthest
    sample that lies in ``mask`` (the farthest rather than the first exit so that a
    concave segment is pushed from its outer rim, not from inside a notch), and steps
    ``offset_px`` further along ``-direction``. The result is clipped to the image.

    Parameters
    ----------
    mask : (H, W) bool segment.
    centre : (2,) (u, v) pixels, usually the segment centroid.
    direction : (2,) push direction (du, dv); normalised here.
    offset_px : distance beyond the boundary, pixels.

    Returns
    -------
    (2,) float64 (u, v) pixels.
    """
    h, w = mask.shape
    d = np.asarray(direction, dtype=np.float64)
    d = d / np.linalg.norm(d)
    c = np.asarray(centre, dtype=np.float64)
    t = np.arange(0.0, float(np.hypot(h, w)), 0.5)
    pts = c[None, :] - t[:, None] * d[None, :]
    ui = np.rint(pts[:, 0]).astype(int)
    vi = np.rint(pts[:, 1]).astype(int)
    inside = (ui >= 0) & (ui < w) & (vi >= 0) & (vi < h)
    hit = np.zeros(len(t), dtype=bool)
    hit[inside] = mask[vi[inside], ui[inside]]
    t_edge = float(t[np.flatnonzero(hit)[-1]]) if hit.any() else 0.0
    p = c - (t_edge + offset_px) * d
    return np.clip(p, [0.0, 0.0], [w - 1.0, h - 1.0])


def _into_pile_sign(
    v: NDArray[np.float64], centroid: NDArray[np.float64], pile_centre: NDArray[np.float64]
) -> NDArray[np.float64]:
    """``v`` or ``-v``: the one that points from the segment towards the pile centre.

    When the segment sits on the pile centre (a single segment, or a segment in the
    middle of the pile) the projection is below a pixel and carries no information; we
    then fix the sign deterministically (first non-zero component positive) so that the
    same hypothesis always gives the same nudge.
    """
    proj = float(v @ (pile_centre - centroid))
    if abs(proj) >= 1.0:
        return v if proj > 0 else -v
    lead = v[0] if abs(v[0]) > 1e-9 else v[1]
    return v if lead > 0 else -v


def choose_nudge(
    flow: NDArray[np.floating],
    labels: NDArray[np.integer],
    *,
    config: PolicyConfig = PolicyConfig(),
    rng: int | np.random.Generator | None = None,
    valid: NDArray[np.bool_] | None = None,
) -> NudgeDecision:
    """Pick the next nudge from the flow of the last nudge and the current hypothesis.

    Parameters
    ----------
    flow : (H, W, 2) float, ``(dx, dy)`` pixels of the last nudge, on the grid of
        ``labels`` (the loop forward-warps it there).
    labels : (H, W) uint16 hypothesis ``H_i``, 0 = background.
    config : policy knobs.
    rng : seed or generator; only the random policy draws from it.
    valid : optional (H, W) bool, where ``flow`` is defined.

    Returns
    -------
    The :class:`NudgeDecision`. ``reason`` is one of ``"second_largest_kappa"``,
    ``"largest_kappa_fallback"`` (``κ_* ≤ τ``), ``"single_cluster"``, ``"random"``.

    Raises
    ------
    ValueError
        On malformed inputs.
    NoSegmentError
        If ``labels`` holds no segment of at least ``config.min_area_px`` pixels with
        ``config.min_flow_px`` valid flow vectors.
    """
    labels = check_labels("labels", labels)
    flow = check_flow("flow", flow, shape=labels.shape)
    gen = np.random.default_rng(rng)
    stats = [
        s
        for s in cluster_statistics(flow, labels, valid=valid, min_flow_px=config.min_flow_px)
        if s.area >= config.min_area_px
    ]
    if not stats:
        raise NoSegmentError(
            f"labels has no segment of at least {config.min_area_px} px with "
            f"{config.min_flow_px} valid flow vectors to nudge"
        )
    union = labels > 0
    vs, us = np.nonzero(union)
    pile_centre = np.array([us.mean(), vs.mean()])

    if config.kind == "random":
        # Ablation: a uniformly random segment pushed in a uniformly random direction.
        s = stats[int(gen.integers(len(stats)))]
        angle = float(gen.uniform(0.0, 2.0 * np.pi))
        direction = np.array([np.cos(angle), np.sin(angle)])
        reason = "random"
    else:
        order = sorted(stats, key=lambda st: st.kappa, reverse=True)
        if len(order) == 1:
            s, reason = order[0], "single_cluster"
        elif order[1].kappa > config.tau_kappa:
            # κ_*: the best-conditioned segment already gave a clean motion cue, so the
            # runner-up is the one whose next push is most informative (Sec. II-B-1).
            s, reason = order[1], "second_largest_kappa"
        else:
            s, reason = order[0], "largest_kappa_fallback"
        direction = _into_pile_sign(s.v_min, s.centroid, pile_centre)

    mask = labels == s.label
    point = boundary_point(mask, s.centroid, direction, offset_px=config.boundary_offset_px)
    return NudgeDecision(
        label=s.label,
        kappa=s.kappa,
        point_px=point,
        direction_px=direction / np.linalg.norm(direction),
        reason=reason,
    )


def verification_nudge(
    mask: NDArray[np.bool_],
    *,
    offset_px: float = PolicyConfig.boundary_offset_px,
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
    vs, us = np.nonzero(mask)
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


def unexplained_regions(
    pile: NDArray[np.bool_],
    labels: NDArray[np.integer],
    *,
    config: PolicyConfig = PolicyConfig(),
) -> list[NDArray[np.bool_]]:
    """Parts of the pile that no segment explains, largest first.

    The active step's pile ``C({O})`` (Sec. II-A) is the first hypothesis of where the
    objects are; every segment explains a part of it. An object that no nudge has moved
    yet lies in the rest, which verification (Sec. II-C) treats like one more segment:
    if nudging it reveals a new motion, the hypothesis was incomplete. The rest is the
    pile minus the segments grown by ``unexplained_gap_px`` (their rims and the seams
    between them are not unexplained objects), opened with a disk of
    ``unexplained_open_px`` so that slivers between segments go, and cut into connected
    regions of at least ``unexplained_min_area_px``.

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
        d = 2 * config.unexplained_gap_px + 1
        seg = np.asarray(cv2.dilate(seg, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (d, d))))
    rest = np.asarray((pile & (seg == 0)).view(np.uint8))
    if config.unexplained_open_px > 1:
        d = config.unexplained_open_px
        rest = np.asarray(
            cv2.morphologyEx(
                rest, cv2.MORPH_OPEN, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (d, d))
            )
        )
    n, comp, stats, _ = cv2.connectedComponentsWithStats(np.ascontiguousarray(rest), connectivity=8)
    order = np.argsort(-stats[1:, cv2.CC_STAT_AREA], kind="stable") + 1
    return [
        comp == i
        for i in order
        if stats[i, cv2.CC_STAT_AREA] >= max(config.unexplained_min_area_px, 1)
    ]
