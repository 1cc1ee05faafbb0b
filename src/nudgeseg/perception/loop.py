"""The NudgeSeg method, written once: active step, repeated nudges, verification (Sec. II).

:func:`run_nudgeseg` drives any :class:`~nudgeseg.robot.interface.Robot` with any
:class:`~nudgeseg.perception.flow.FlowEstimator`:

(a) *Active step* (Sec. II-A). Observe, move the camera by ``camera_translation_m``,
    estimate flow and its uncertainty ``ρ`` between the two views, find the pile
    (:func:`~nudgeseg.perception.pile.find_pile`) and nudge at ``N_1`` (Eq. (1)) into
    the pile.
(b) *Interactive steps* (Sec. II-B). After every nudge: flow between the frame before and
    the frame after the nudge; motion clusters of that flow
    (:func:`~nudgeseg.perception.cluster.segment_motion`, Eqs. (2)-(4)); the previous
    hypothesis warped to the new frame (``Ĥ_j``) and merged with the clusters
    (Algorithm 1, :func:`~nudgeseg.perception.masks.refine_hypothesis`); the policy
    (Sec. II-B-1, Eq. (5)) picks the next nudge.
(c) *Termination and verification* (Sec. II-C). Once ``H_{i+n}`` agrees with ``H_i``
    (mean IoU, see :class:`NudgeSegConfig`), each segment is nudged once towards its
    geometric centre; if a segment splits, the interactive steps resume, otherwise the
    run ends. No run makes more than ``max_nudges`` nudges.

Frames. A hypothesis always lives in the pixel grid of the latest frame. Every flow goes
from the frame before a nudge to the frame after it, and the motion clusters of a nudge
are defined on the *before* grid (where the objects were); so the previous hypothesis,
the clusters and the object motion (flow minus the table's) are all forward-warped with
that flow before they are merged. The active step's flow is computed from the moved
view back to the first view, so that ``ρ``, the pile and ``N_1`` are in the coordinates
of the view the robot nudges from.

The loop draws and writes nothing; :class:`LoopHooks` hands every intermediate to the
caller.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal

import cv2
import numpy as np
from numpy.typing import NDArray

from nudgeseg.perception.cluster import (
    ClusterConfig,
    MotionSegmentation,
    compensate_camera_motion,
    segment_motion,
)
from nudgeseg.perception.flow import FlowEstimator, FlowResult
from nudgeseg.perception.masks import (
    MaskConfig,
    MotionEvidence,
    Refinement,
    SegmentHistory,
    mean_iou,
    merge_by_motion,
    refine_hypothesis,
    regularize,
    warp_flow,
    warp_labels,
    warp_mask,
)
from nudgeseg.perception.pile import PileConfig, PileEstimate, PileNotFoundError, find_pile
from nudgeseg.perception.policy import (
    NoSegmentError,
    PolicyConfig,
    choose_nudge,
    unexplained_regions,
    verification_nudge,
)
from nudgeseg.robot.interface import Frame, Robot

__all__ = [
    "NudgeSegConfig",
    "StepTimings",
    "StepRecord",
    "NudgeSegResult",
    "LoopHooks",
    "run_nudgeseg",
]

StepKind = Literal["active", "interactive", "verification"]
Termination = Literal["verified", "converged", "budget", "single_nudge", "pile_not_found"]


@dataclass(frozen=True)
class NudgeSegConfig:
    """All knobs of the method except the flow backend's, which the estimator owns."""

    pile: PileConfig = field(default_factory=PileConfig)  # active step, Sec. II-A
    cluster: ClusterConfig = field(default_factory=ClusterConfig)  # Eqs. (2)-(4)
    policy: PolicyConfig = field(default_factory=PolicyConfig)  # Sec. II-B-1
    masks: MaskConfig = field(default_factory=MaskConfig)  # Algorithm 1
    # Active-step camera motion, camera frame (x right, y down, z forward), metres.
    camera_translation_m: tuple[float, float, float] = (0.03, 0.0, 0.0)
    # Push lengths count from first contact. 5 mm moves the pushed rock 5-7 mm
    # (~10 px at 0.32 m), well inside what DIS tracks; longer pushes topple stacked
    # objects, whose flow fails. The first push, into the whole pile, is a little longer
    # so that it moves several objects at once.
    first_nudge_distance_m: float = 0.012  # push length of the first nudge at N_1, metres
    # Pixels whose flow uncertainty rho exceeds this are not clustered, in the flow
    # backend's rho units (pixels of forward-backward error for DIS; the oracle's rho is
    # 0 or its invalid value); None clusters every pixel. Where a nudge topples an object
    # the flow fails and its round trip misses by many pixels: without this bound those
    # pixels become ragged clusters that stay in the hypothesis as spurious segments.
    max_flow_uncertainty: float | None = 2.0
    # Motion is looked for within this margin of the pile and the segments, pixels (None:
    # in the whole frame). Nothing else on the table can move; see _Run._segment.
    roi_margin_px: int | None = 64
    n_compare: int = 2  # n of Sec. II-C: H_{i+n} is compared with H_i
    # Convergence when 1 - meanIoU(H_i warped to i+n, H_{i+n}) <= tau_converge. Masks
    # that follow rock rims pixel by pixel differ by ~0.2 between nudges even when no
    # segment changed, so a tighter bound is rarely met and verification (which explores
    # what no segment explains) would never run within the nudge budget.
    tau_converge: float = 0.3
    max_nudges: int = 15  # hard bound on the nudges of a run, all kinds together
    verification: bool = True  # ablation: False stops at convergence without verifying
    propagation: bool = True  # ablation: False merges with the *unwarped* previous masks
    single_large_nudge: bool = False  # ablation (0-MMS regime): one large nudge, no repeats
    large_nudge_distance_m: float = 0.05  # push length in single_large_nudge mode, metres

    @classmethod
    def paper(cls) -> NudgeSegConfig:
        """The method as printed: every addition beyond the paper switched off.

        What "as printed" means where the paper is vague is written at each switch;
        the thresholds the paper leaves to the user (τ_d, τ_M, τ_A, τ_H, τ, push
        lengths, the nudge budget) keep their tuned values.
        """
        d = cls()
        return dataclasses.replace(
            d,
            cluster=dataclasses.replace(
                d.cluster,
                compensate_camera=False,
                halo_removal=False,
                max_motions=1,
                refine_band_px=0,
            ),
            masks=dataclasses.replace(d.masks, merge=False, fill_holes=False, smooth_radius_px=0),
            policy=dataclasses.replace(d.policy, explore_unexplained=False),
            max_flow_uncertainty=None,
            roi_margin_px=None,
        )

    def __post_init__(self) -> None:
        if len(self.camera_translation_m) != 3 or not np.all(
            np.isfinite(self.camera_translation_m)
        ):
            raise ValueError(
                f"camera_translation_m must be 3 finite metres, got {self.camera_translation_m}"
            )
        if not np.linalg.norm(self.camera_translation_m) > 0:
            raise ValueError(
                "camera_translation_m must be non-zero: the active step needs parallax"
            )
        for name in ("first_nudge_distance_m", "large_nudge_distance_m"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        if self.roi_margin_px is not None and self.roi_margin_px < 0:
            raise ValueError(f"roi_margin_px must be >= 0 or None, got {self.roi_margin_px}")
        if self.n_compare < 1:
            raise ValueError(f"n_compare must be >= 1, got {self.n_compare}")
        if not 0.0 <= self.tau_converge < 1.0:
            raise ValueError(f"tau_converge must be in [0, 1), got {self.tau_converge}")
        if self.max_nudges < 1:
            raise ValueError(f"max_nudges must be >= 1, got {self.max_nudges}")


@dataclass(frozen=True)
class StepTimings:
    """Wall-clock seconds of the stages of one step."""

    flow_s: float = 0.0  # flow estimation (both flows in the active step)
    segmentation_s: float = 0.0  # motion segmentation; in the active step also find_pile
    policy_s: float = 0.0  # choosing this step's nudge
    propagation_s: float = 0.0  # warping and Algorithm 1
    robot_s: float = 0.0  # robot motion and frame capture

    @property
    def total_s(self) -> float:
        """Sum of all stages, seconds."""
        return self.flow_s + self.segmentation_s + self.policy_s + self.propagation_s + self.robot_s

    @property
    def perception_s(self) -> float:
        """Everything but the robot, seconds."""
        return self.total_s - self.robot_s


@dataclass(frozen=True)
class StepRecord:
    """One nudge of a run and what came of it."""

    index: int  # 0 for the active step (camera move + first nudge), then 1, 2, ...
    kind: StepKind  # active, interactive or verification
    point_px: NDArray[np.float64]  # (2,) (u, v) where the tool started, pixels
    direction_px: NDArray[np.float64]  # (2,) unit push direction in the image
    distance_m: float  # push length, metres
    label: int  # segment the nudge was aimed at (0 for the first nudge)
    kappa: float  # κ of that segment (nan where no policy chose it)
    reason: str  # why this nudge: "first_nudge", a policy reason, "verification", ...
    contact: bool  # whether the robot reported touching something
    n_clusters: int  # motion clusters of this nudge
    n_segments: int  # segments in the hypothesis after this step
    convergence: float  # 1 - meanIoU(H_{i-n}, H_i) after this step (nan before n steps)
    split: bool  # verification only: the verified segment split
    timings: StepTimings  # per-stage wall-clock seconds


@dataclass(frozen=True)
class NudgeSegResult:
    """Outcome of :func:`run_nudgeseg`."""

    labels: NDArray[np.uint16]  # (H, W) final hypothesis in the frame of `frame`
    frame: Frame  # the last observation
    pile: PileEstimate | None  # the active step's pile (None if none was found)
    steps: tuple[StepRecord, ...]  # one record per nudge
    hypotheses: tuple[NDArray[np.uint16], ...]  # H after each step, each in its own frame
    frames: tuple[Frame, ...]  # the frame each hypothesis lives in
    history: SegmentHistory  # which step created, updated, split or kept each segment
    termination: Termination  # why the run ended

    @property
    def n_nudges(self) -> int:
        """Number of nudges made."""
        return len(self.steps)


@dataclass(frozen=True)
class LoopHooks:
    """Optional callbacks through which callers watch a run; the loop draws nothing."""

    # (frame before the camera move, frame after, their flow and rho, the pile)
    on_active: Callable[[Frame, Frame, FlowResult, PileEstimate], None] | None = None
    # (record, frame before the nudge, frame after, flow before -> after, hypothesis after)
    on_step: Callable[[StepRecord, Frame, Frame, FlowResult, NDArray[np.uint16]], None] | None = (
        None
    )


@dataclass
class _Perceived:
    """What one nudge produced: the new frame, its flow, clusters and refined hypothesis."""

    after: Frame
    flow: FlowResult
    motion: MotionSegmentation
    refinement: Refinement
    policy_flow: NDArray[np.float32]  # residual flow warped onto the after grid
    policy_valid: NDArray[np.bool_]  # where a flow vector arrived on the after grid
    contact: bool
    timings: StepTimings
    lost_px: int  # pixels of the pile whose flow failed its round trip (rho > bound)


class _Run:
    """State of one run; :func:`run_nudgeseg` is its only user."""

    def __init__(
        self,
        robot: Robot,
        flow: FlowEstimator,
        config: NudgeSegConfig,
        hooks: LoopHooks,
    ) -> None:
        self.robot, self.flow, self.cfg, self.hooks = robot, flow, config, hooks
        self.steps: list[StepRecord] = []
        self.hypotheses: list[NDArray[np.uint16]] = []
        self.frames: list[Frame] = []
        self.history = SegmentHistory()
        # Past hypotheses warped along to the latest frame, for the test of Sec. II-C.
        self.window: list[NDArray[np.uint16]] = []
        # Which segments of the latest hypothesis were seen to move differently.
        self.evidence = MotionEvidence()
        # The active step's pile C({O}), carried along to the latest frame, plus what the
        # segments have shown to be part of it.
        self.pile: NDArray[np.bool_] | None = None
        # Masks that verification has still to nudge, carried along to the latest frame.
        self.regions: list[NDArray[np.bool_]] = []

    @property
    def budget_left(self) -> int:
        return self.cfg.max_nudges - len(self.steps)

    def perceive(
        self,
        before: Frame,
        labels: NDArray[np.uint16],
        point: NDArray[np.float64],
        direction: NDArray[np.float64],
        distance_m: float,
    ) -> _Perceived:
        """Nudge, then flow, motion clusters, propagation and Algorithm 1."""
        t0 = time.perf_counter()
        report = self.robot.nudge(point, direction, distance_m)
        after = report.frame
        t1 = time.perf_counter()
        fr = self.flow.estimate(before, after)
        t2 = time.perf_counter()
        bound = self.cfg.max_flow_uncertainty
        valid = None if bound is None else fr.uncertainty <= bound
        motion = self._segment(before, after, fr.flow, valid, labels)
        t3 = time.perf_counter()
        # The previous hypothesis and this nudge's clusters and object motion live on the
        # before grid; the hypothesis of this step lives on the after grid, so all three
        # are carried over by the nudge's own flow.
        propagated = warp_labels(labels, fr.flow) if self.cfg.propagation else labels
        close = self.cfg.masks.close_radius_px
        clusters = warp_labels(motion.labels, fr.flow, close_radius_px=close)
        # The object motion (table motion removed), moved onto the after grid; Algorithm 1
        # uses it to tell what moved with a cluster, the policy for Σ of Eq. (5).
        # Only vectors near the pile are read (by the segments), and flow that failed its
        # round trip is no evidence of how anything moved.
        sources = _near(labels, motion.labels, margin_px=_SOURCE_MARGIN_PX)
        if valid is not None:
            sources &= valid
        motion_j, motion_valid = warp_flow(motion.residual_flow, sources=sources)
        refinement = refine_hypothesis(
            propagated,
            clusters,
            config=self.cfg.masks,
            flow=motion_j,
            flow_valid=motion_valid,
            step=len(self.steps),
        )
        refinement = regularize(refinement, config=self.cfg.masks)
        refinement, evidence = merge_by_motion(
            refinement,
            motion_j,
            flow_valid=motion_valid,
            evidence=self.evidence,
            config=self.cfg.masks,
        )
        self.evidence = evidence
        self.window = [warp_labels(h, fr.flow) for h in self.window]
        pile_before = self.pile
        if self.pile is not None:
            self.pile = warp_mask(self.pile, fr.flow) | (refinement.labels > 0)
        self.regions = [warp_mask(m, fr.flow) for m in self.regions]
        t4 = time.perf_counter()
        timings = StepTimings(
            flow_s=t2 - t1, segmentation_s=t3 - t2, propagation_s=t4 - t3, robot_s=t1 - t0
        )
        lost = 0
        if valid is not None and pile_before is not None:
            lost = _lost_area(pile_before & ~valid, labels, motion.labels)
        return _Perceived(
            after,
            fr,
            motion,
            refinement,
            motion_j,
            motion_valid,
            bool(report.contact),
            timings,
            lost,
        )

    def _segment(
        self,
        before: Frame,
        after: Frame,
        flow: NDArray[np.float32],
        valid: NDArray[np.bool_] | None,
        labels: NDArray[np.uint16],
    ) -> MotionSegmentation:
        """:func:`segment_motion` on the part of the frame where things can have moved.

        A nudge moves the objects of the pile and nothing else; clustering the rest of
        the table only costs time (it is 3/4 of the frame). The crop is the bounding box
        of the pile and the segments grown by ``roi_margin_px``, which leaves enough
        table around them for the table-plane homography of a moving camera.
        """
        margin = self.cfg.roi_margin_px
        box = None if margin is None else _bounding_box(self.pile, labels, margin_px=margin)
        if box is None:
            return segment_motion(
                before.image, after.image, flow, valid=valid, config=self.cfg.cluster
            )
        # The table plane is fitted on the whole frame, where the table dominates; in the
        # crop the objects could outvote it.
        cc = self.cfg.cluster
        shift = np.eye(3)
        shift[:2, 2] = (box[1].start, box[0].start)
        crop_homography = None
        if cc.compensate_camera:
            _, full = compensate_camera_motion(
                flow,
                valid=valid,
                step=cc.homography_step,
                ransac_threshold_px=cc.ransac_threshold_px,
                min_inlier_fraction=cc.min_inlier_fraction,
                identity_tol_px=cc.identity_tol_px,
            )
            crop_homography = np.linalg.inv(shift) @ full @ shift
        crop = segment_motion(
            before.image[box],
            after.image[box],
            flow[box],
            valid=None if valid is None else valid[box],
            homography=crop_homography,
            config=cc,
        )
        h, w = before.image.shape
        lab = np.zeros((h, w), np.uint16)
        lab[box] = crop.labels
        moving = np.zeros((h, w), bool)
        moving[box] = crop.moving
        # Outside the crop nothing moved relative to the table: the residual is zero.
        residual = np.zeros((h, w, 2), np.float32)
        residual[box] = crop.residual_flow
        # The crop's homography in full-frame pixels: T H T^-1, T the crop's offset.
        homography = shift @ crop.homography @ np.linalg.inv(shift)
        return MotionSegmentation(lab, moving, residual, homography)

    def commit(
        self,
        before: Frame,
        p: _Perceived,
        *,
        kind: StepKind,
        point: NDArray[np.float64],
        direction: NDArray[np.float64],
        distance_m: float,
        label: int,
        kappa: float,
        reason: str,
        split: bool,
        extra: StepTimings,
    ) -> StepRecord:
        """Record a perceived step, update the convergence window and call the hook."""
        labels = p.refinement.labels
        self.history.add(p.refinement.events)
        self.window.append(labels)
        n = self.cfg.n_compare
        self.window = self.window[-(n + 1) :]
        convergence = (
            1.0 - mean_iou(self.window[0], labels) if len(self.window) == n + 1 else float("nan")
        )
        timings = StepTimings(
            flow_s=p.timings.flow_s + extra.flow_s,
            segmentation_s=p.timings.segmentation_s + extra.segmentation_s,
            policy_s=p.timings.policy_s + extra.policy_s,
            propagation_s=p.timings.propagation_s + extra.propagation_s,
            robot_s=p.timings.robot_s + extra.robot_s,
        )
        record = StepRecord(
            index=len(self.steps),
            kind=kind,
            point_px=np.asarray(point, dtype=np.float64),
            direction_px=np.asarray(direction, dtype=np.float64),
            distance_m=float(distance_m),
            label=int(label),
            kappa=float(kappa),
            reason=reason,
            contact=p.contact,
            n_clusters=int(p.motion.labels.max()),
            n_segments=len(p.refinement.events),
            convergence=float(convergence),
            split=split,
            timings=timings,
        )
        self.steps.append(record)
        self.hypotheses.append(labels)
        self.frames.append(p.after)
        if self.hooks.on_step is not None:
            self.hooks.on_step(record, before, p.after, p.flow, labels)
        return record


#: Margin around the segments and clusters within which flow is carried to the next
#: frame, pixels. The segments of the next frame are these warped by the same flow, so
#: their pixels receive vectors from here; the margin covers the closing of splat holes.
_SOURCE_MARGIN_PX = 4


def _bounding_box(
    pile: NDArray[np.bool_] | None, *label_images: NDArray[np.uint16], margin_px: int
) -> tuple[slice, slice] | None:
    """The bounding box of the pile and all segments grown by ``margin_px``, or None."""
    shape = label_images[0].shape
    union = np.zeros(shape, bool) if pile is None else pile.copy()
    for lab in label_images:
        union |= lab > 0
    rows = np.flatnonzero(union.any(axis=1))
    if rows.size == 0:
        return None
    cols = np.flatnonzero(union.any(axis=0))
    return (
        slice(max(int(rows[0]) - margin_px, 0), int(rows[-1]) + margin_px + 1),
        slice(max(int(cols[0]) - margin_px, 0), int(cols[-1]) + margin_px + 1),
    )


def _near(*label_images: NDArray[np.uint16], margin_px: int) -> NDArray[np.bool_]:
    """Pixels within ``margin_px`` of a segment of any of ``label_images``, (H, W) bool."""
    out = np.zeros(label_images[0].shape, bool)
    box = _bounding_box(None, *label_images, margin_px=margin_px)
    if box is None:
        return out
    union = np.zeros(out[box].shape, np.uint8)
    for lab in label_images:
        union |= (lab[box] > 0).view(np.uint8)
    d = 2 * margin_px + 1
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (d, d))
    out[box] = cv2.dilate(union, kernel) > 0
    return out


#: Occlusion at a moving object's rim also fails the flow's round trip, in a band about
#: as wide as the motion next to the object's segment. Lost flow counts only away from
#: the segments (by this much, pixels) and as a solid area (an opening of this radius).
_LOST_MARGIN_PX = 10


def _lost_area(lost: NDArray[np.bool_], *label_images: NDArray[np.uint16]) -> int:
    """Area of the solid parts of ``lost`` away from the segments, pixels."""
    near = _near(*label_images, margin_px=_LOST_MARGIN_PX)
    rest = (lost & ~near).view(np.uint8)
    if not rest.any():
        return 0
    d = 2 * (_LOST_MARGIN_PX // 2) + 1
    opened = cv2.morphologyEx(
        rest, cv2.MORPH_OPEN, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (d, d))
    )
    return int(np.count_nonzero(opened))


def _incomplete(p: _Perceived, cfg: NudgeSegConfig) -> bool:
    """Whether a verification push showed the hypothesis incomplete: it split a segment
    (the pushed one moved its neighbour and part of that stayed), revealed an object no
    segment held yet (a "created" segment), or was :func:`_inconclusive`. Either sends the
    loop back to nudging, like a split of the verified segment."""
    return any(e.action in ("created", "split") for e in p.refinement.events) or _inconclusive(
        p, cfg
    )


def _inconclusive(p: _Perceived, cfg: NudgeSegConfig) -> bool:
    """Whether a verification push moved something whose motion could not be seen.

    A push that topples an object gives flow that fails its round trip over the
    object, so nothing is clustered there and no segment is created or split; the
    hypothesis is not confirmed by that, it is untested. When at least an object's worth
    (``masks.min_area_px``) of solid area of the pile, away from the segments, lost its
    flow, the loop goes back to nudging as after a split, and the next verification
    tests the region again.
    """
    return p.lost_px >= cfg.masks.min_area_px


def _rho_in_view(result: FlowResult, *, margin_px: float = 16.0) -> NDArray[np.float32]:
    """ρ with the pixels whose flow leaves the other view set to zero.

    A pixel whose flow points out of the image, or to within ``margin_px`` (about one
    flow patch) of its border, has no reliable correspondence because the camera moved,
    not because the pile occludes it; its ρ says nothing about depth and would put a
    band of "pile" along the image border.
    """
    flow, rho = result.flow, result.uncertainty
    h, w = rho.shape
    us = np.arange(w, dtype=np.float32)[None, :] + flow[..., 0]
    vs = np.arange(h, dtype=np.float32)[:, None] + flow[..., 1]
    inside = (us >= margin_px) & (us <= w - 1 - margin_px)
    inside &= (vs >= margin_px) & (vs <= h - 1 - margin_px)
    # The pixels near the reference image's own border have no full patch either.
    m = int(np.ceil(margin_px))
    inside[:m], inside[-m:], inside[:, :m], inside[:, -m:] = False, False, False, False
    return np.where(inside, rho, 0.0).astype(np.float32)


def _retry_from_pile(
    pile: PileEstimate, rng: np.random.Generator, offset_px: float
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """A push into the pile from a random vertex of its hull, for when nothing is segmented.

    Used when a nudge moved nothing the clustering could see (the tool missed, or the
    objects did not budge), so the policy has no segment to work on.
    """
    poly = pile.hull_polygon
    vertex = poly[int(rng.integers(len(poly)))]
    d = pile.pile_centroid - vertex
    norm = float(np.linalg.norm(d))
    d = pile.first_direction if norm < 1e-6 else d / norm
    return vertex - offset_px * d, d


def run_nudgeseg(
    robot: Robot,
    flow: FlowEstimator,
    *,
    config: NudgeSegConfig = NudgeSegConfig(),
    seed: int | np.random.Generator | None = None,
    hooks: LoopHooks | None = None,
) -> NudgeSegResult:
    """Segment the objects of a pile by repeated nudging (Sec. II, the whole method).

    Parameters
    ----------
    robot : the robot to drive; nudge points are in the pixels of its current view.
    flow : flow backend used for every flow of the run (active and interactive).
    config : all method knobs.
    seed : seed or generator, converted once; used by the random policy and the retry
        push when a nudge revealed nothing.
    hooks : optional callbacks (pictures, progress).

    Returns
    -------
    :class:`NudgeSegResult`; ``labels`` is (H, W) uint16 in the last frame's pixels.
    ``termination`` is ``"verified"`` (converged and no segment split on verification),
    ``"converged"`` (verification disabled), ``"budget"`` (``max_nudges`` reached),
    ``"single_nudge"`` (``single_large_nudge`` mode) or ``"pile_not_found"``.
    """
    cfg = config
    rng = np.random.default_rng(seed)
    hooks = hooks or LoopHooks()
    run = _Run(robot, flow, cfg, hooks)

    def result(
        labels: NDArray[np.uint16], frame: Frame, pile: PileEstimate | None, why: Termination
    ) -> NudgeSegResult:
        return NudgeSegResult(
            labels,
            frame,
            pile,
            tuple(run.steps),
            tuple(run.hypotheses),
            tuple(run.frames),
            run.history,
            why,
        )

    # (a) Active step, Sec. II-A.
    t0 = time.perf_counter()
    frame0 = robot.observe()
    frame1 = robot.move_camera(np.asarray(cfg.camera_translation_m, dtype=np.float64))
    t1 = time.perf_counter()
    # Reference = the moved view: rho, the pile and N_1 come out in the pixels of the
    # view the robot stays at and nudges from.
    active_flow = flow.estimate(frame1, frame0)
    t2 = time.perf_counter()
    empty = np.zeros(frame1.image.shape, np.uint16)
    try:
        pile = find_pile(_rho_in_view(active_flow), config=cfg.pile)
    except PileNotFoundError:
        return result(empty, frame1, None, "pile_not_found")
    t3 = time.perf_counter()
    if hooks.on_active is not None:
        hooks.on_active(frame0, frame1, active_flow, pile)
    active_extra = StepTimings(flow_s=t2 - t1, segmentation_s=t3 - t2, robot_s=t1 - t0)

    run.pile = pile.hull.copy()
    distance = cfg.large_nudge_distance_m if cfg.single_large_nudge else cfg.first_nudge_distance_m
    before = frame1
    p = run.perceive(before, empty, pile.first_point, pile.first_direction, distance)
    run.commit(
        before,
        p,
        kind="active",
        point=pile.first_point,
        direction=pile.first_direction,
        distance_m=distance,
        label=0,
        kappa=float("nan"),
        reason="first_nudge",
        split=False,
        extra=active_extra,
    )
    if cfg.single_large_nudge:
        return result(p.refinement.labels, p.after, pile, "single_nudge")

    labels, before, last = p.refinement.labels, p.after, p
    while True:
        # (b) Interactive steps until H_{i+n} agrees with H_i.
        converged = False
        while run.budget_left > 0:
            t0 = time.perf_counter()
            try:
                d = choose_nudge(
                    last.policy_flow, labels, config=cfg.policy, rng=rng, valid=last.policy_valid
                )
                point, direction, label, kappa, reason = (
                    d.point_px,
                    d.direction_px,
                    d.label,
                    d.kappa,
                    d.reason,
                )
            except NoSegmentError:
                # No segment to work on (nothing moved yet): push into the pile again.
                point, direction = _retry_from_pile(pile, rng, cfg.policy.boundary_offset_px)
                label, kappa, reason = 0, float("nan"), "no_segment_pile_retry"
            policy_s = time.perf_counter() - t0
            p = run.perceive(before, labels, point, direction, cfg.policy.distance_m)
            rec = run.commit(
                before,
                p,
                kind="interactive",
                point=point,
                direction=direction,
                distance_m=cfg.policy.distance_m,
                label=label,
                kappa=kappa,
                reason=reason,
                split=False,
                extra=StepTimings(policy_s=policy_s),
            )
            labels, before, last = p.refinement.labels, p.after, p
            if labels.any() and rec.convergence <= cfg.tau_converge:
                converged = True
                break
        if not converged:
            return result(labels, before, pile, "budget")
        if not cfg.verification:
            return result(labels, before, pile, "converged")

        # (c) Verification, Sec. II-C: each segment once, towards its geometric centre.
        # The parts of the pile that no segment explains come first: they are where an
        # object that never moved would be (see unexplained_regions).
        run.regions = (
            unexplained_regions(run.pile, labels, config=cfg.policy)
            if cfg.policy.explore_unexplained and run.pile is not None
            else []
        )
        split_any = False
        tried: list[NDArray[np.float64]] = []  # directions of the current region's pushes
        while run.regions:
            if run.budget_left <= 0:
                return result(labels, before, pile, "budget")
            region = run.regions[0]
            if not region.any():
                run.regions.pop(0)
                tried = []
                continue
            t0 = time.perf_counter()
            # From the region's far side into the pile, like N_1 (Eq. (1)): an unexplained
            # region is mostly table between objects, so its own centroid is no target;
            # the push crosses the region towards the pile and meets what stands in it.
            pv, pu = np.nonzero(run.pile)
            point, direction = verification_nudge(
                region,
                offset_px=cfg.policy.boundary_offset_px,
                avoid=labels > 0,
                not_from=np.array(tried) if tried else None,
                towards=np.array([pu.mean(), pv.mean()]) if pu.size else None,
            )
            policy_s = time.perf_counter() - t0
            p = run.perceive(before, labels, point, direction, cfg.policy.distance_m)
            revealed = _incomplete(p, cfg)
            run.commit(
                before,
                p,
                kind="verification",
                point=point,
                direction=direction,
                distance_m=cfg.policy.distance_m,
                label=0,
                kappa=float("nan"),
                reason="verification_unexplained",
                split=revealed,
                extra=StepTimings(policy_s=policy_s),
            )
            labels, before, last = p.refinement.labels, p.after, p
            if revealed:
                split_any = True
                break
            tried.append(direction)
            if p.contact or len(tried) >= cfg.policy.unexplained_attempts:
                # Touched something that did not split, or out of tries: verified.
                run.regions.pop(0)
                tried = []
        pending = [] if split_any else [e.label for e in run.history.at(run.steps[-1].index)]
        while pending:
            if run.budget_left <= 0:
                return result(labels, before, pile, "budget")
            target = pending.pop(0)
            mask = labels == target
            t0 = time.perf_counter()
            point, direction = verification_nudge(
                mask, offset_px=cfg.policy.boundary_offset_px, avoid=(labels > 0) & ~mask
            )
            policy_s = time.perf_counter() - t0
            p = run.perceive(before, labels, point, direction, cfg.policy.distance_m)
            events = p.refinement.events
            # A split is the refinement giving the verified segment more than one
            # descendant: two motion clusters in it, or a cluster plus a static remainder.
            children = [e for e in events if target in e.parents]
            split = len(children) > 1
            revealed = _incomplete(p, cfg)
            run.commit(
                before,
                p,
                kind="verification",
                point=point,
                direction=direction,
                distance_m=cfg.policy.distance_m,
                label=target,
                kappa=float("nan"),
                reason="verification",
                split=split,
                extra=StepTimings(policy_s=policy_s),
            )
            labels, before, last = p.refinement.labels, p.after, p
            if split or revealed:
                split_any = True
                break
            # Labels are renumbered by every refinement: follow the pending segments.
            renumber = {
                e.parents[0]: e.label
                for e in events
                if e.action in ("updated", "kept") and e.parents
            }
            pending = [renumber[q] for q in pending if q in renumber]
        if not split_any:
            return result(labels, before, pile, "verified")
        # A segment split: back to the interactive steps, with a fresh convergence window.
        run.window = [labels]
