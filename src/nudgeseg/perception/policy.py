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
- A hypothesis without a segment to nudge (the last push moved nothing the clustering
  saw): the policy pushes into the pile again from a random vertex of its hull
  (:func:`retry_from_pile`).

The loop takes any :class:`Policy` (``choose(PolicyView, rng) -> NudgeDecision``); the
registered ones (:data:`POLICIES`) are ``eigen``, the paper's, and ``random``, the
ablation, both built from a :class:`PolicyConfig` by :func:`make_policy`.
:func:`choose_nudge` is the same rule as a plain function.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import cv2
import numpy as np
from numpy.typing import NDArray

from nudgeseg.perception.belief import PileBelief
from nudgeseg.perception.checks import MIN_OBJECT_AREA_PX, check_flow, check_labels, check_mask
from nudgeseg.perception.morphology import bounding_box, nonzero_in_box, segment_windows
from nudgeseg.perception.pile import PileEstimate
from nudgeseg.perception.termination import push_across, verification_nudge

__all__ = [
    "NoSegmentError",
    "PolicyConfig",
    "ClusterStats",
    "NudgeDecision",
    "PolicyView",
    "Policy",
    "EigenPolicy",
    "RandomPolicy",
    "ExplorePolicy",
    "POLICIES",
    "make_policy",
    "cluster_statistics",
    "choose_nudge",
    "boundary_point",
    "retry_from_pile",
]

#: Floor added to both eigenvalues of Σ before taking their ratio, px^2. A segment whose
#: flow is exactly constant (an oracle flow, a segment that did not move) has
#: ``λ_min = λ_max = 0``; with the floor its ``κ`` is 1, i.e. "no directional
#: structure", instead of 0/0. Real flow noise is ~1e-3 px^2 or more, so the floor does
#: not change ``κ`` of any segment whose flow varies measurably.
KAPPA_EPS = 1e-6


POLICIES: dict[str, Callable[[PolicyConfig], Policy]] = {}
"""Policies by name (filled at the end of this module); each factory takes the
:class:`PolicyConfig`. Register your own here to select it by ``PolicyConfig.kind``."""


class NoSegmentError(ValueError):
    """The hypothesis holds no segment the policy could nudge."""


@dataclass(frozen=True)
class PolicyConfig:
    """Knobs of the nudging policy (Sec. II-B-1)."""

    # Key of POLICIES the loop builds: "explore" (default, an addition), "eigen" (the
    # paper's), "random" (the ablation).
    kind: str = "explore"
    tau_kappa: float = 1.5  # τ, condition-number threshold below which κ_* is noise
    distance_m: float = 0.005  # push length of a nudge after first contact, metres
    boundary_offset_px: float = 6.0  # how far outside the segment the tool starts, pixels
    min_flow_px: int = 20  # segments with fewer valid flow vectors get no statistics
    # Addition, off by default (the explore policy only): a segment the paper's rule
    # picks that touches a segment it was never seen apart from is pushed along the
    # line where the two touch, not along v_min. Pushed across that line, two objects
    # side by side move on together as one; pushed along it, friction between them is
    # all that carries the other along, so the two are seen apart (or, if they move on
    # as one, are more likely one object).
    shear_tied: bool = False
    shear_reach_px: int = 3  # a pixel of the segment within this of the other touches it

    def __post_init__(self) -> None:
        if self.kind not in POLICIES:
            raise ValueError(f"kind must be one of {sorted(POLICIES)}, got {self.kind!r}")
        if not np.isfinite(self.tau_kappa) or self.tau_kappa < 1.0:
            raise ValueError(f"tau_kappa must be >= 1 (κ >= 1 always), got {self.tau_kappa}")
        if not self.distance_m > 0:
            raise ValueError(f"distance_m must be positive, got {self.distance_m}")
        if self.boundary_offset_px < 0:
            raise ValueError(f"boundary_offset_px must be >= 0, got {self.boundary_offset_px}")
        if self.shear_reach_px < 1:
            raise ValueError(f"shear_reach_px must be >= 1, got {self.shear_reach_px}")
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
    distance_m: float = PolicyConfig.distance_m  # push length after first contact, metres
    region: NDArray[np.bool_] | None = None  # the unexplored region aimed at, if any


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
    # The segments' boxes, found within the box of all of them (a segment-free frame
    # border is most of a whole frame).
    occupied = bounding_box(labels > 0)
    if occupied is None:
        return []
    for k, box in segment_windows(labels, area=occupied):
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
    config: PolicyConfig | None = None,
    rng: int | np.random.Generator | None = None,
    valid: NDArray[np.bool_] | None = None,
    min_area_px: int = MIN_OBJECT_AREA_PX,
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
    min_area_px : segments smaller than this (the smallest object) are not nudged.

    Returns
    -------
    The :class:`NudgeDecision`. ``reason`` is one of ``"second_largest_kappa"``,
    ``"largest_kappa_fallback"`` (``κ_* ≤ τ``), ``"single_cluster"``, ``"random"``.

    Raises
    ------
    ValueError
        On malformed inputs.
    NoSegmentError
        If ``labels`` holds no segment of at least ``min_area_px`` pixels with
        ``config.min_flow_px`` valid flow vectors.
    """
    labels = check_labels("labels", labels)
    flow = check_flow("flow", flow, shape=labels.shape)
    config = config if config is not None else PolicyConfig()
    if config.kind not in _DECIDERS:
        raise ValueError(f"choose_nudge knows {sorted(_DECIDERS)}, not kind {config.kind!r}")
    stats = _nudgeable(flow, labels, valid, config, min_area_px)
    return _DECIDERS[config.kind](stats, labels, config, np.random.default_rng(rng))


def _object_sized(
    flow: NDArray[np.floating],
    labels: NDArray[np.uint16],
    valid: NDArray[np.bool_] | None,
    config: PolicyConfig,
    min_area_px: int,
) -> list[ClusterStats]:
    """Statistics of the segments of at least ``min_area_px`` with enough valid flow."""
    return [
        s
        for s in cluster_statistics(flow, labels, valid=valid, min_flow_px=config.min_flow_px)
        if s.area >= min_area_px
    ]


def _nudgeable(
    flow: NDArray[np.floating],
    labels: NDArray[np.uint16],
    valid: NDArray[np.bool_] | None,
    config: PolicyConfig,
    min_area_px: int,
) -> list[ClusterStats]:
    """Statistics of the segments a policy may nudge; :class:`NoSegmentError` if none."""
    stats = _object_sized(flow, labels, valid, config, min_area_px)
    if not stats:
        raise NoSegmentError(
            f"labels has no segment of at least {min_area_px} px with "
            f"{config.min_flow_px} valid flow vectors to nudge"
        )
    return stats


def _decision(
    s: ClusterStats,
    direction: NDArray[np.float64],
    labels: NDArray[np.uint16],
    reason: str,
    config: PolicyConfig,
) -> NudgeDecision:
    """Push segment ``s`` along ``direction`` from just outside its far rim."""
    mask = labels == s.label
    point = boundary_point(mask, s.centroid, direction, offset_px=config.boundary_offset_px)
    return NudgeDecision(
        label=s.label,
        kappa=s.kappa,
        point_px=point,
        direction_px=direction / np.linalg.norm(direction),
        reason=reason,
        distance_m=config.distance_m,
    )


def _eigen(
    stats: list[ClusterStats],
    labels: NDArray[np.uint16],
    config: PolicyConfig,
    gen: np.random.Generator,
) -> NudgeDecision:
    """The paper's policy (Sec. II-B-1): second largest κ along v_min, else largest κ."""
    vs, us = nonzero_in_box(labels > 0)
    pile_centre = np.array([us.mean(), vs.mean()])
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
    return _decision(s, direction, labels, reason, config)


def _sheared(
    d: NudgeDecision,
    labels: NDArray[np.uint16],
    tied: frozenset[tuple[int, int]],
    config: PolicyConfig,
) -> NudgeDecision:
    """``d`` turned along the line where its segment touches the tied neighbour it
    shares the longest contact with (``shear_tied``); ``d`` itself if it has none.

    The line is the principal axis of the segment's pixels within ``shear_reach_px`` of
    that neighbour. Of its two senses the one whose start point (outside the segment's
    far end, :func:`boundary_point`) lies off every other segment is taken, so the tool
    lands on the table; if both or neither do, the one towards the pile's centre.
    """
    k = d.label
    others = [b if a == k else a for a, b in tied if k in (a, b)]
    if not others:
        return d
    mask = labels == k
    around = bounding_box(mask, margin_px=config.shear_reach_px)
    if around is None:
        return d
    box = labels[around]
    own = box == k
    kernel = np.ones((2 * config.shear_reach_px + 1,) * 2, np.uint8)
    best: tuple[int, NDArray[np.intp], NDArray[np.intp]] | None = None
    for other in others:
        near = cv2.dilate((box == other).astype(np.uint8), kernel).astype(bool) & own
        vs, us = np.nonzero(near)
        if len(vs) >= 5 and (best is None or len(vs) > best[0]):
            best = (len(vs), us, vs)
    if best is None:
        return d
    pts = np.stack([best[1], best[2]], axis=1).astype(np.float64)
    pts -= pts.mean(axis=0)
    _, vecs = np.linalg.eigh(pts.T @ pts)
    along = vecs[:, 1]  # the contact's long axis, (du, dv)
    ys, xs = nonzero_in_box(mask)
    centroid = np.array([xs.mean(), ys.mean()])
    pv, pu = nonzero_in_box(labels > 0)
    pile_centre = np.array([pu.mean(), pv.mean()])
    into = _into_pile_sign(along, centroid, pile_centre)
    h, w = labels.shape

    def lands_free(direction: NDArray[np.float64]) -> bool:
        p = boundary_point(mask, centroid, direction, offset_px=config.boundary_offset_px)
        u, v = int(round(p[0])), int(round(p[1]))
        return bool(labels[min(max(v, 0), h - 1), min(max(u, 0), w - 1)] == 0)

    free = [lands_free(into), lands_free(-into)]
    direction = -into if free == [False, True] else into
    point = boundary_point(mask, centroid, direction, offset_px=config.boundary_offset_px)
    return dataclasses.replace(
        d, point_px=point, direction_px=direction, reason=f"{d.reason}_sheared"
    )


def _random(
    stats: list[ClusterStats],
    labels: NDArray[np.uint16],
    config: PolicyConfig,
    gen: np.random.Generator,
) -> NudgeDecision:
    """Ablation: a uniformly random segment pushed in a uniformly random direction."""
    s = stats[int(gen.integers(len(stats)))]
    angle = float(gen.uniform(0.0, 2.0 * np.pi))
    return _decision(s, np.array([np.cos(angle), np.sin(angle)]), labels, "random", config)


#: A rule that picks a nudge among the nudgeable segments' statistics.
_Decider = Callable[
    [list[ClusterStats], NDArray[np.uint16], PolicyConfig, np.random.Generator], NudgeDecision
]
# The explore policy's rule among the segments it still has to learn about is the paper's.
_DECIDERS: dict[str, _Decider] = {"eigen": _eigen, "random": _random, "explore": _eigen}


def retry_from_pile(
    pile: PileEstimate, rng: np.random.Generator, *, offset_px: float
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """A push into the pile from a random vertex of its hull, for when nothing is segmented.

    Used when a nudge moved nothing the clustering could see (the tool missed, or the
    objects did not budge), so the policy has no segment to work on. The paper does not
    say what happens then; pushing into the pile again from elsewhere is our choice.
    """
    poly = pile.hull_polygon
    vertex = poly[int(rng.integers(len(poly)))]
    d = pile.pile_centroid - vertex
    norm = float(np.linalg.norm(d))
    d = pile.first_direction if norm < 1e-6 else d / norm
    return vertex - offset_px * d, d


# ------------------------------------------------------------------ pluggable policies


@dataclass(frozen=True)
class PolicyView:
    """What a policy sees before an interactive nudge, all in the latest frame's pixels."""

    labels: NDArray[np.uint16]  # (H, W) hypothesis H_i, 0 = background
    flow: NDArray[np.float32]  # (H, W, 2) the last nudge's object motion on this grid, px
    flow_valid: NDArray[np.bool_]  # (H, W) where a flow vector arrived
    pile: PileEstimate  # the active step's pile (Sec. II-A), in the view nudged from
    step: int  # index the nudge will have (1 for the first interactive nudge)
    min_area_px: int = MIN_OBJECT_AREA_PX  # the smallest object, pixels
    # What the nudges so far showed (nudgeseg.perception.belief); None outside the loop.
    belief: PileBelief | None = None
    # The parts of the pile no nudge moved and no segment explains, largest first.
    unexplored: tuple[NDArray[np.bool_], ...] = ()
    # The pile as the loop carries it (the active step's hull plus the segments).
    pile_mask: NDArray[np.bool_] | None = None
    # The pairs (a, b), a < b, of touching segments no nudge has seen move apart.
    tied: frozenset[tuple[int, int]] = frozenset()


@runtime_checkable
class Policy(Protocol):
    """Anything that picks the next interactive nudge (Sec. II-B-1)."""

    name: str

    def choose(self, view: PolicyView, rng: np.random.Generator) -> NudgeDecision | None:
        """The next nudge, or None when nothing is left to learn (the loop then goes on
        to verification); it must not raise for a hypothesis without segments."""
        ...


class _ConfiguredPolicy:
    """A policy of this module: a decider, plus the pile retry when nothing is segmented."""

    name = ""

    def __init__(self, config: PolicyConfig | None = None) -> None:
        self.config = config if config is not None else PolicyConfig()

    def choose(self, view: PolicyView, rng: np.random.Generator) -> NudgeDecision | None:
        """The next nudge (:meth:`decide`; never None for eigen and random)."""
        return self.decide(view, rng)

    def decide(self, view: PolicyView, rng: np.random.Generator) -> NudgeDecision:
        """:func:`choose_nudge` with this policy's rule; :func:`retry_from_pile` if no
        segment can be nudged (label 0, reason ``"no_segment_pile_retry"``)."""
        try:
            stats = _nudgeable(
                view.flow, view.labels, view.flow_valid, self.config, view.min_area_px
            )
        except NoSegmentError:
            point, direction = retry_from_pile(
                view.pile, rng, offset_px=self.config.boundary_offset_px
            )
            return NudgeDecision(
                label=0,
                kappa=float("nan"),
                point_px=point,
                direction_px=direction,
                reason="no_segment_pile_retry",
                distance_m=self.config.distance_m,
            )
        return _DECIDERS[self.name](stats, view.labels, self.config, rng)


class EigenPolicy(_ConfiguredPolicy):
    """The paper's policy (Sec. II-B-1, Eq. (5)): second largest κ, along v_min."""

    name = "eigen"


class RandomPolicy(_ConfiguredPolicy):
    """Ablation: a random segment in a random direction."""

    name = "random"


class ExplorePolicy(_ConfiguredPolicy):
    """Addition: spend each nudge where it can still teach something (the default).

    With the belief of :mod:`nudgeseg.perception.belief`:

    1. an unexplored part of the pile (never moved, no segment; largest first) is
       pushed across, from its far side towards the pile's centre, from another side
       after each push that revealed nothing (reason ``"explore_unmoved"``);
    2. otherwise the paper's rule (second largest κ along ``v_min``) picks among the
       segments that are not yet confirmed (moved as one body since they were
       revealed); a segment without flow statistics is pushed towards its centre;
    3. otherwise nothing is left to learn: None, and the loop verifies; but with no
       segment at all, the pile is pushed again (:func:`retry_from_pile`).

    Every push is ``retry_factor`` times longer after pushes that touched something and
    showed no motion. Without a belief (outside the loop) it is the eigen policy.
    """

    name = "explore"

    def choose(self, view: PolicyView, rng: np.random.Generator) -> NudgeDecision | None:
        """The next nudge by the rules of the class docstring."""
        belief = view.belief
        if belief is None or (not view.unexplored and not view.labels.any()):
            # Nothing segmented and nothing unexplored: the pile retry of the others.
            return self.decide(view, rng)
        scale = belief.retry_factor
        distance = self.config.distance_m * scale
        offset = self.config.boundary_offset_px
        if view.unexplored:
            region = view.unexplored[0]
            pile = view.pile_mask if view.pile_mask is not None else view.pile.hull
            point, direction = push_across(
                region,
                view.labels,
                pile,
                offset_px=offset,
                not_from=belief.tried_directions(region),
            )
            return NudgeDecision(
                0, float("nan"), point, direction, "explore_unmoved", distance, region
            )
        confirmed = belief.confirmed()
        sized = _object_sized(
            view.flow, view.labels, view.flow_valid, self.config, view.min_area_px
        )
        stats = [s for s in sized if s.label not in confirmed]
        if stats:
            d = _eigen(stats, view.labels, self.config, rng)
            if self.config.shear_tied and view.tied:
                d = _sheared(d, view.labels, view.tied, self.config)
            return dataclasses.replace(d, distance_m=distance)
        areas = np.bincount(view.labels.ravel())
        open_ = [
            k for k in range(1, len(areas)) if areas[k] >= view.min_area_px and k not in confirmed
        ]
        if not open_:
            return None
        k = max(open_, key=lambda q: areas[q])
        mask = view.labels == k
        point, direction = verification_nudge(
            mask, offset_px=offset, avoid=(view.labels > 0) & ~mask
        )
        return NudgeDecision(k, float("nan"), point, direction, "explore_no_statistics", distance)


POLICIES.update(eigen=EigenPolicy, random=RandomPolicy, explore=ExplorePolicy)


def make_policy(config: PolicyConfig | None = None) -> Policy:
    """The registered policy ``config.kind``, built with ``config``."""
    config = config if config is not None else PolicyConfig()
    return POLICIES[config.kind](config)
