"""The NudgeSeg method, written once: the phases of Fig. 2 around one step function.

:func:`run_nudgeseg` drives any :class:`~nudgeseg.robot.interface.Robot` with any
:class:`~nudgeseg.perception.flow.FlowEstimator`, any
:class:`~nudgeseg.perception.policy.Policy` and any
:class:`~nudgeseg.perception.segmenter.MotionSegmenter`, through four phases:

1. *Active* (Sec. II-A, :mod:`~nudgeseg.perception.pile`). Observe, move the camera by
   ``camera_translation_m``, estimate flow and its uncertainty ``ρ`` between the two
   views, find the pile and nudge at ``N_1`` (Eq. (1)) into it.
2. *Interactive* (Sec. II-B). The policy picks a nudge (Sec. II-B-1, Eq. (5)); after it,
   the segmenter clusters the flow of the nudge (Eqs. (2)-(4)), the previous hypothesis
   is warped to the new frame (``Ĥ_j``) and merged with the clusters (Algorithm 1,
   :mod:`~nudgeseg.perception.masks`). Repeated until ``H_{i+n}`` agrees with ``H_i``
   (Sec. II-C, :class:`~nudgeseg.perception.termination.ConvergenceWindow`).
3. *Verification of unexplained regions* (an addition,
   ``termination.explore_unexplained``): the parts of the pile no segment explains are
   pushed like segments; a new object sends the loop back to phase 2.
4. *Verification of segments* (Sec. II-C): each segment is nudged once towards its
   geometric centre; if one splits, back to phase 2, otherwise the run ends.

No run makes more than ``max_nudges`` nudges. Every nudge, of every phase, goes through
:meth:`_Run.step`: act, perceive (flow, motion segmentation, propagation, Algorithm 1)
and commit (record, convergence, hooks).

Frames. A hypothesis always lives in the pixel grid of the latest frame. Every flow goes
from the frame before a nudge to the frame after it, and the motion clusters of a nudge
are defined on the *before* grid (where the objects were); so the previous hypothesis,
the clusters and the object motion (flow minus the table's) are all forward-warped with
that flow before they are merged. The active step's flow is computed from the moved
view back to the first view, so that ``ρ``, the pile and ``N_1`` are in the coordinates
of the view the robot nudges from.

Crops. With the ``roi`` addition every interactive step works on the crop of the frames
around the pile and the segments (:meth:`_Run._box`): the flow and its rho are
computed there only (:func:`~nudgeseg.perception.flow.estimate_crop`), and the motion
segmentation, propagation, Algorithm 1 and the belief see crop-sized arrays; the
hypothesis and the run's masks are kept in the whole frame, and outside the crop they
do not change. The active step works on the whole frame, where the pile is looked for.

The loop draws and writes nothing; :class:`LoopHooks` hands every intermediate to the
caller.
"""

from __future__ import annotations

import dataclasses
import inspect
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from nudgeseg.geometry import pixel_rays
from nudgeseg.perception.belief import BeliefConfig, PileBelief
from nudgeseg.perception.checks import MIN_OBJECT_AREA_PX
from nudgeseg.perception.cluster import ClusterConfig, MotionSegmentation
from nudgeseg.perception.complete import CompletionConfig, complete_untextured
from nudgeseg.perception.flow import (
    FlowEstimator,
    FlowResult,
    estimate_where_changed,
    rho_scale,
)
from nudgeseg.perception.masks import (
    ForwardMap,
    MaskConfig,
    MotionEvidence,
    Refinement,
    SegmentEvent,
    SegmentHistory,
    forward_map,
    join_convex,
    labels_present,
    merge_by_motion,
    refine_hypothesis,
    regularize,
    touching_pairs,
    warp_flow,
    warp_labels,
    warp_mask,
)
from nudgeseg.perception.morphology import (
    Box,
    bounding_box,
    near_segments,
    uncrop,
)
from nudgeseg.perception.pile import (
    PileConfig,
    PileEstimate,
    PileNotFoundError,
    find_pile,
    height_map,
    raised_mask,
    rho_in_view,
)
from nudgeseg.perception.policy import Policy, PolicyConfig, PolicyView, make_policy
from nudgeseg.perception.segmenter import DBSCANSegmenter, MotionSegmenter
from nudgeseg.perception.snap import EdgeSnapConfig, snap_to_edges
from nudgeseg.perception.support import (
    StackedPart,
    SupportConfig,
    stacked_parts,
    support_height,
)
from nudgeseg.perception.termination import (
    ConvergenceWindow,
    TerminationConfig,
    lost_area,
    push_across,
    unexplained_regions,
    verification_incomplete,
    verification_nudge,
)
from nudgeseg.robot.interface import Frame, Robot

__all__ = [
    "NudgeSegConfig",
    "Addition",
    "ADDITIONS",
    "StepTimings",
    "StepRecord",
    "NudgeSegResult",
    "LoopHooks",
    "run_nudgeseg",
    "camera_move",
]

StepKind = Literal["active", "interactive", "verification"]
Termination = Literal["verified", "converged", "budget", "single_nudge", "pile_not_found"]
Verdict = Literal["confirmed", "incomplete", "budget"]


@dataclass(frozen=True)
class NudgeSegConfig:
    """All knobs of the method except the flow backend's, which the estimator owns."""

    pile: PileConfig = field(default_factory=PileConfig)  # active step, Sec. II-A
    cluster: ClusterConfig = field(default_factory=ClusterConfig)  # Eqs. (2)-(4)
    policy: PolicyConfig = field(default_factory=PolicyConfig)  # Sec. II-B-1
    masks: MaskConfig = field(default_factory=MaskConfig)  # Algorithm 1
    termination: TerminationConfig = field(default_factory=TerminationConfig)  # Sec. II-C
    belief: BeliefConfig = field(default_factory=BeliefConfig)  # addition, see belief.py
    # Addition, see complete.py: the final hypothesis grows over untextured object parts.
    completion: CompletionConfig = field(default_factory=CompletionConfig)
    # Pixels farther than this outside the pile are the table the completion's
    # "untextured" level is measured on, pixels.
    completion_table_margin_px: int = 20
    # Addition, see snap.py: the final hypothesis's rims move onto the image's edges.
    edge_snap: EdgeSnapConfig = field(default_factory=EdgeSnapConfig)
    # Not in the paper and off by default (see support.py): a push at an object that
    # stands on another starts on the top of that support, heights triangulated from the
    # active step's camera move; {"support.enabled": true} turns it on.
    support: SupportConfig = field(default_factory=SupportConfig)
    # The smallest object, pixels: smaller clusters, segments and split-off parts go,
    # smaller segments are not nudged. Half of nudgeseg.perception.checks'
    # MIN_OBJECT_AREA_PX (800, the default of the functions that take it): ycb-more's
    # marker shows 300-1000 px and its clamp 500-1300 px, so at 800 their clusters were
    # dropped (moved but never segmented) or left to a neighbour's segment. Tuning seeds,
    # IoU paired 400 minus 800 with its 95 % interval: ycb-more 0-49 +0.075 +- 0.039
    # (DR50 62 -> 71 %), Rocks 0-59 +0.026 +- 0.024, GrassMoss 0-59 +0.007 +- 0.030,
    # YCB 0-29 -0.013 +- 0.037 and 30-59 +0.030 +- 0.051, YCB-attached 0-29
    # +0.016 +- 0.033 and 30-89 +0.033 +- 0.036; it costs nudges: +1.6 (Rocks), +1.5
    # (GrassMoss), +0.4 / +1.0 (YCB), +0.1 / +0.9 (YCB-attached), +0.9 (ycb-more)
    # (docs/issue10.md, "The smallest segment").
    min_object_area_px: int = MIN_OBJECT_AREA_PX // 2
    # The smallest segment the policy and verification push, the smallest part whose
    # appearance in a verification push reopens the search, and the smallest segment
    # the convergence test compares, pixels (None: min_object_area_px, every kept
    # segment). Off by default. With 800 the segments of 400-800 px are kept but left
    # alone: on ycb-more 0-49 it keeps most of the gain of 400 (IoU +0.068 +- 0.038
    # against 800) without its extra nudges (-0.04 +- 0.63), but on GrassMoss 0-59 it
    # lost DR75 (-7.6 +- 6.1 points against 800): pieces of a clump that no push tests
    # stay pieces. An option for object sets of thin objects.
    min_nudged_area_px: int | None = None
    # Active-step camera motion, camera frame (x right, y down, z forward), metres.
    camera_translation_m: tuple[float, float, float] = (0.03, 0.0, 0.0)
    # Addition (None = off, as printed: the paper moves the camera by a fixed amount it
    # does not give): the camera move is scaled to this fraction of the distance from
    # the camera to the table along its optical axis, in the direction of
    # camera_translation_m. The parallax that separates the pile from the table grows
    # with baseline / distance, so a fixed move that suits a close view (0.32 m) sees
    # too little at 0.75 m: on tuning seeds 0-20 of ycb the hull held 66 % of the
    # objects with 3 cm and 100 % with 9.4 cm (ratio 0.125); rocks 96 -> 100 % (4 cm).
    camera_baseline_ratio: float | None = 0.125
    # Push lengths count from first contact. 5 mm moves the pushed rock 5-7 mm
    # (~10 px at 0.32 m), well inside what DIS tracks; longer pushes topple stacked
    # objects, whose flow fails. The first push, into the whole pile, is a little longer
    # so that it moves several objects at once.
    first_nudge_distance_m: float = 0.012  # push length of the first nudge at N_1, metres
    # Addition (None = off, as printed): pixels whose flow uncertainty rho exceeds this
    # are not clustered, in pixels of DIS's forward-backward error (the oracle's rho is 0
    # or its invalid value); a backend with other units scales it by its rho_scale
    # (nudgeseg.perception.flow.rho_scale). Where a nudge topples
    # an object the flow fails and its round trip misses by many pixels: without this
    # bound those pixels become ragged clusters that stay as spurious segments.
    max_flow_uncertainty: float | None = 2.0
    # Addition (None = off): every interactive step works on the crop of the frames
    # around the pile and the segments, grown by this margin, pixels: the flow and rho,
    # the motion clusters, propagation and Algorithm 1, the belief (issue 12). Nothing
    # else on the table can move; the margin covers the motion of a nudge (5-20 px)
    # and holds the table that the segmenter's table homography is fitted on. A step
    # costs about what its crop's area does (30 % of the frame on rocks, 60 % on YCB),
    # and flow errors far from the pile stay out of the hypothesis. DIS on a crop is a
    # little less accurate than on the whole frame (end-point error on the moving
    # pixels of rocks tuning steps 2.8 px against 2.5 px, the same on YCB); on tuning
    # seeds 0-29 the mean IoU with 64 px was within 0.015 of the whole-frame flow on
    # rocks, grassmoss and ycb, with 32 px 0.012-0.024 below it.
    roi_margin_px: int | None = 64
    # Not in the paper, off by default (None; issue 12): within that crop, the flow and
    # rho are solved only on the window where the two frames differ
    # (flow.estimate_where_changed), grown by this margin, pixels, and are zero where the
    # images are the same; the segmenter is told the window (its ``roi``). A nudge moves
    # one to three objects: at 32 px the window is 0.3-0.5 of the crop, and DIS started
    # from a coarse pass over the whole crop (DISConfig.window_coarse_scale) keeps the
    # crop's end-point error on the moving pixels (YCB 1.71 against 1.70 px, Rocks 1.85
    # against 1.83, YCB-attached 1.64 against 1.66; tuning seeds) at 0.3 (YCB) to 0.7
    # (Rocks) of the flow's time. Tuning seeds 0-59, paired against off: IoU +0.006
    # (Rocks), +0.014 (GrassMoss), +0.006 (YCB), but YCB-attached -0.034 +- 0.034 (seeds
    # 60-99: -0.022 +- 0.029), so it stays off. Most of that loss is the paper's kappa
    # rule, which took part of its exploration from DIS's noise on still segments, now
    # exactly zero (docs/benchmarks.md). Above 0.7 of the crop changed (a camera that
    # drifts between frames) the whole crop is solved.
    change_margin_px: int | None = None
    # Margin around the segments and clusters within which a nudge's object motion is
    # carried to the next frame, pixels. The segments of the next frame are these
    # warped by the same flow, so their pixels receive vectors from here; the margin
    # covers the closing of splat holes.
    propagation_margin_px: int = 4
    # Hard bound on the nudges of a run, all kinds together (the paper gives none). The
    # last nudges of a long run add little: on tuning seeds 0-29 the loop's hypothesis
    # after nudge 12 has, averaged over YCB trials, 0.004 IoU less than its last one at
    # 15 (benchmarks/iou_by_nudge.py; nudges 13-15 raised a trial's IoU 33 times and
    # lowered it 17 times, by more than 0.05 only 2 and 3 times). 12 against 15
    # (IoU, nudges): YCB 0.674 / 11.1 against 0.676 / 12.8, Rocks 0.794 / 9.8 against
    # 0.795 / 10.4, GrassMoss 0.751 / 8.4 against 0.755 / 8.9, YCB-attached 0.715 / 10.3
    # against 0.719 / 11.4, ycb-more 0.439 / 10.1 against 0.432 / 11.0; 10 cost YCB 0.011.
    max_nudges: int = 12
    verification: bool = True  # ablation: False stops at convergence without verifying
    propagation: bool = True  # ablation: False merges with the *unwarped* previous masks
    single_large_nudge: bool = False  # ablation (0-MMS regime): one large nudge, no repeats
    large_nudge_distance_m: float = 0.05  # push length in single_large_nudge mode, metres

    @property
    def nudged_area_px(self) -> int:
        """The smallest segment the policy nudges, and an object's worth of lost flow
        (``min_nudged_area_px`` or, if None, ``min_object_area_px``)."""
        if self.min_nudged_area_px is None:
            return self.min_object_area_px
        return self.min_nudged_area_px

    @classmethod
    def paper(cls) -> NudgeSegConfig:
        """The method as printed: every addition of :data:`ADDITIONS` switched off.

        What "as printed" means where the paper is vague is written at each switch;
        the thresholds the paper leaves to the user (τ_d, τ_M, τ_A, τ_H, τ, push
        lengths, the nudge budget) keep their tuned values.
        """
        return cls().without(*ADDITIONS)

    def without(self, *names: str) -> NudgeSegConfig:
        """This config with the named :data:`ADDITIONS` switched off.

        Raises
        ------
        ValueError
            On a name that is not an addition (the message lists them).
        """
        cfg = self
        for name in names:
            if name not in ADDITIONS:
                raise ValueError(f"unknown addition {name!r}; choose from {sorted(ADDITIONS)}")
            cfg = _replace_path(cfg, ADDITIONS[name].field, ADDITIONS[name].off)
        return cfg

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
        ratio = self.camera_baseline_ratio
        if ratio is not None and not (np.isfinite(ratio) and 0 < ratio <= 1):
            raise ValueError(f"camera_baseline_ratio must be in (0, 1] or None, got {ratio}")
        for name in ("first_nudge_distance_m", "large_nudge_distance_m"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        if self.min_object_area_px < 1:
            raise ValueError(f"min_object_area_px must be >= 1, got {self.min_object_area_px}")
        for name in ("roi_margin_px", "change_margin_px", "propagation_margin_px"):
            value = getattr(self, name)
            if value is not None and value < 0:
                raise ValueError(f"{name} must be >= 0, got {value}")
        small = self.min_nudged_area_px
        if small is not None and small < 1:
            raise ValueError(f"min_nudged_area_px must be >= 1 or None, got {small}")
        if self.max_nudges < 1:
            raise ValueError(f"max_nudges must be >= 1, got {self.max_nudges}")


def camera_move(frame: Frame, config: NudgeSegConfig) -> NDArray[np.float64]:
    """The active step's camera translation (camera frame, metres) from ``frame``.

    ``config.camera_translation_m``, or with ``camera_baseline_ratio`` that direction
    scaled to the ratio times the distance from the camera to the table along its
    optical axis. A view whose axis misses the table (or lies in it) keeps the
    unscaled translation.
    """
    t = np.asarray(config.camera_translation_m, dtype=np.float64)
    ratio = config.camera_baseline_ratio
    if ratio is None:
        return t
    k = frame.intrinsics
    origin, rays = pixel_rays(np.array([[k.cx, k.cy]]), k, frame.pose)
    normal = np.asarray(frame.table.normal, dtype=np.float64)
    denom = float(rays[0] @ normal)
    if abs(denom) < 1e-9:
        return t
    distance = (frame.table.offset - float(origin @ normal)) / denom
    if not np.isfinite(distance) or distance <= 0:
        return t
    return t / np.linalg.norm(t) * ratio * distance


def _replace_path(config: Any, path: str, value: Any) -> Any:
    """``config`` with the dotted field ``path`` (e.g. ``"cluster.halo_removal"``) set."""
    head, _, rest = path.partition(".")
    if not rest:
        return dataclasses.replace(config, **{head: value})
    return dataclasses.replace(config, **{head: _replace_path(getattr(config, head), rest, value)})


@dataclass(frozen=True)
class Addition:
    """A step of the method beyond the paper, and the switch that turns it off."""

    name: str  # key of ADDITIONS
    section: str  # the part of the paper it extends
    field: str  # dotted NudgeSegConfig field that switches it
    off: Any  # the field's value with the addition off (the method as printed)
    description: str  # one line: what it does


def _additions(*items: Addition) -> dict[str, Addition]:
    return {a.name: a for a in items}


#: Every addition beyond the paper, in the order of the method; ``paper()`` turns all off.
ADDITIONS: dict[str, Addition] = _additions(
    Addition(
        "out-of-view-rho",
        "II-A",
        "pile.ignore_out_of_view",
        False,
        "rho of pixels whose flow leaves the view is no evidence of the pile",
    ),
    Addition(
        "scaled-baseline",
        "II-A",
        "camera_baseline_ratio",
        None,
        "the camera move is scaled to the distance to the table, for the same parallax",
    ),
    Addition(
        "camera-compensation",
        "II-B",
        "cluster.compensate_camera",
        False,
        "the table plane's homography is removed from the flow before clustering",
    ),
    Addition(
        "halo-removal",
        "II-B",
        "cluster.halo_removal",
        False,
        "a pixel moves only where its flow explains the frames better than the table's motion",
    ),
    Addition(
        "affine-split",
        "II-B",
        "cluster.max_motions",
        1,
        "a cluster whose flow holds several affine motions is split, one segment per motion",
    ),
    Addition(
        "edge-refinement",
        "II-B",
        "cluster.refine_band_px",
        0,
        "each cluster's affine motion competes with the table's for the pixels at its edge",
    ),
    Addition(
        "second-pass",
        "II-B",
        "cluster.second_pass_grid_step",
        None,
        "moving pixels no cluster took are clustered again on a lattice twice as fine",
    ),
    Addition(
        "split-disconnected",
        "II-B",
        "cluster.split_disconnected",
        False,
        "a cluster in several connected pieces becomes one segment per piece",
    ),
    Addition(
        "rho-bound",
        "II-B",
        "max_flow_uncertainty",
        None,
        "flow that fails its round trip (rho above a bound) is not clustered",
    ),
    Addition(
        "roi",
        "II-B",
        "roi_margin_px",
        None,
        "each interactive step works on a crop around the pile and the segments",
    ),
    Addition(
        "moved-with",
        "Algorithm 1",
        "masks.moved_with",
        False,
        "the uncovered part of a matched segment that moved with its cluster stays in it",
    ),
    Addition(
        "divide-clusters",
        "Algorithm 1",
        "masks.divide_clusters",
        False,
        "a cluster over several segments is divided among them instead of merging them",
    ),
    Addition(
        "regularize",
        "Algorithm 1",
        "masks.regularize",
        False,
        "every segment's holes are filled and its spurs opened",
    ),
    Addition(
        "merge",
        "Algorithm 1",
        "masks.merge",
        False,
        "neighbours that moved as one body and were never seen apart are merged",
    ),
    Addition(
        "weighed-merge",
        "Algorithm 1",
        "masks.weigh_evidence",
        False,
        "only strong evidence of two bodies vetoes a merge; one-body nudges outvote weak",
    ),
    Addition(
        "join-convex",
        "Algorithm 1",
        "masks.join_solidity",
        None,
        "touching final segments whose union is convex, never seen apart, are joined",
    ),
    Addition(
        "join-edge",
        "Algorithm 1",
        "masks.join_edge_grad",
        None,
        "touching final segments with no image edge between them, never seen apart, joined",
    ),
    Addition(
        "complete-untextured",
        "Algorithm 1",
        "completion.enabled",
        False,
        "the final segments take the untextured pixels next to them (not table, not seen)",
    ),
    Addition(
        "snap-edges",
        "Algorithm 1",
        "edge_snap.enabled",
        False,
        "the final segments' rims move onto the nearest intensity edge (random walker)",
    ),
    Addition(
        "explore-policy",
        "II-B-1",
        "policy.kind",
        "eigen",
        "nudges go to never-moved parts of the pile and unconfirmed segments (belief.py)",
    ),
    Addition(
        "belief-verification",
        "II-C",
        "termination.use_belief",
        False,
        "verification skips confirmed segments and parts of the pile already explained",
    ),
    Addition(
        "verify-merged",
        "II-C",
        "termination.verify_merged",
        False,
        "a confirmed segment that merging made (or one of its ancestors) is verified anyway",
    ),
    Addition(
        "explore-unexplained",
        "II-C",
        "termination.explore_unexplained",
        False,
        "parts of the pile that no segment explains are verified too, first",
    ),
    Addition(
        "resume-on-new-segment",
        "II-C",
        "termination.resume_on_new_segment",
        False,
        "a verification push that reveals a new object sends the loop back to nudging",
    ),
    Addition(
        "resume-on-lost-flow",
        "II-C",
        "termination.resume_on_lost_flow",
        False,
        "so does one that loses its flow over an object's worth of the pile (a topple)",
    ),
)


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

    def __add__(self, other: StepTimings) -> StepTimings:
        pairs = zip(dataclasses.astuple(self), dataclasses.astuple(other), strict=True)
        return StepTimings(*(a + b for a, b in pairs))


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
    pushed_m: float  # how far the robot reported pushing after first contact, metres
    n_clusters: int  # motion clusters of this nudge
    n_segments: int  # segments in the hypothesis after this step
    convergence: float  # 1 - meanIoU(H_{i-n}, H_i) after this step (nan before n steps)
    split: bool  # verification only: the verified segment split
    timings: StepTimings  # per-stage wall-clock seconds
    # Height above the table of the surface the push started on, metres (0: the table;
    # only with the support option, support.py).
    support_m: float = 0.0


@dataclass(frozen=True)
class NudgeSegResult:
    """Outcome of :func:`run_nudgeseg`."""

    # (H, W) final hypothesis in the frame of `frame`: the last of `hypotheses`, grown
    # over the untextured pixels next to its segments (the complete-untextured addition)
    # and its rims snapped to the image's edges (the snap-edges addition)
    labels: NDArray[np.uint16]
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
    # (record, the belief after the step, the unexplored parts of the pile then); only
    # steps after the active step's pile was found, in the frame of the hypothesis
    on_belief: Callable[[StepRecord, PileBelief, tuple[NDArray[np.bool_], ...]], None] | None = None
    # (frame before the nudge, frame after, the step's crop of the whole frame, what the
    # segmenter was given: the crop's flow and its valid mask or None, and what it gave
    # back), once per nudge, right after the motion segmentation; for studying or
    # replaying the segmenter on the run's own inputs (benchmarks/score_segmenter.py)
    on_motion: (
        Callable[
            [Frame, Frame, Box, NDArray[np.float32], NDArray[np.bool_] | None, MotionSegmentation],
            None,
        ]
        | None
    ) = None


@dataclass(frozen=True)
class _Nudge:
    """A nudge to make, decided by a phase."""

    kind: StepKind
    point: NDArray[np.float64]  # (2,) (u, v) start of the push, pixels
    direction: NDArray[np.float64]  # (2,) unit push direction in the image
    distance_m: float  # push length after first contact, metres
    label: int  # segment aimed at (0: none)
    reason: str
    kappa: float = float("nan")
    timings: StepTimings = StepTimings()  # deciding it (and, active step, finding the pile)
    region: NDArray[np.bool_] | None = None  # the unexplored region aimed at, before grid


@dataclass
class _Perceived:
    """What one nudge produced: the new frame, its flow, clusters and refined hypothesis."""

    after: Frame
    flow: FlowResult  # of the crop `box` only
    box: Box  # the crop the step worked on (slices of the whole frame)
    motion: MotionSegmentation  # of the crop `box`
    refinement: Refinement  # in the whole frame
    policy_flow: NDArray[np.float32]  # residual flow warped onto the after grid (whole)
    policy_valid: NDArray[np.bool_]  # where a flow vector arrived on the after grid
    contact: bool
    pushed_m: float  # reported push length after first contact, metres
    timings: StepTimings
    lost_px: int  # pixels of the pile whose flow failed its round trip (rho > bound)
    support_m: float = 0.0  # height of the surface the push started on (0: the table)


def _takes_support(robot: Robot) -> bool:
    """Whether ``robot.nudge`` takes the ``support_height_m`` keyword (a user's robot
    written against the paper's interface may not)."""
    try:
        params = inspect.signature(robot.nudge).parameters
    except (TypeError, ValueError):
        return False
    return "support_height_m" in params or any(
        q.kind is inspect.Parameter.VAR_KEYWORD for q in params.values()
    )


class _Run:
    """State of one run and its phases; :func:`run_nudgeseg` is its only user."""

    def __init__(
        self,
        robot: Robot,
        flow: FlowEstimator,
        config: NudgeSegConfig,
        hooks: LoopHooks,
        policy: Policy,
        segmenter: MotionSegmenter,
        rng: np.random.Generator,
    ) -> None:
        self.robot, self.flow, self.cfg, self.hooks = robot, flow, config, hooks
        self.policy, self.segmenter, self.rng = policy, segmenter, rng
        # A robot whose nudge() takes no support_height_m always pushes from the table.
        self.can_lift = config.support.enabled and _takes_support(robot)
        self.steps: list[StepRecord] = []
        self.hypotheses: list[NDArray[np.uint16]] = []
        self.frames: list[Frame] = []
        self.history = SegmentHistory()
        # Segments below the smallest nudged one do not hold up convergence either.
        self.window = ConvergenceWindow(
            config.termination.n_compare, min_area_px=config.min_nudged_area_px or 1
        )
        # Which segments of the latest hypothesis were seen to move differently.
        self.evidence = MotionEvidence()
        # The active step's pile; its hull C({O}) carried along to the latest frame, plus
        # what the segments have shown to be part of it.
        self.pile_estimate: PileEstimate | None = None
        self.pile: NDArray[np.bool_] = np.zeros((0, 0), bool)
        # Masks that verification has still to nudge, carried along to the latest frame.
        self.regions: list[NDArray[np.bool_]] = []
        # The latest hypothesis, the frame it lives in, and the last nudge's perception.
        self.labels: NDArray[np.uint16] = np.zeros((0, 0), np.uint16)
        self.before: Frame | None = None
        self.last: _Perceived | None = None
        # What the nudges so far showed about the pile (an addition, belief.py), and
        # its unexplored regions as of the step count they were computed at.
        self.belief: PileBelief | None = None
        self._unexplored_at: tuple[int, list[NDArray[np.bool_]]] = (-1, [])
        # The stacked parts among them (support.py), with the pushes that test them.
        self._stacked: list[StackedPart] = []

    @property
    def budget_left(self) -> int:
        return self.cfg.max_nudges - len(self.steps)

    def result(self, why: Termination) -> NudgeSegResult:
        assert self.before is not None
        return NudgeSegResult(
            self._final_labels(),
            self.before,
            self.pile_estimate,
            tuple(self.steps),
            tuple(self.hypotheses),
            tuple(self.frames),
            self.history,
            why,
        )

    def _final_labels(self) -> NDArray[np.uint16]:
        """The final hypothesis: completed over its untextured parts (complete.py), then
        its rims snapped to the image's edges (snap.py)."""
        assert self.before is not None
        return snap_to_edges(self.before.image, self._completed(), config=self.cfg.edge_snap)

    def _completed(self) -> NDArray[np.uint16]:
        """The final hypothesis: touching segments with a convex union (or, with
        ``masks.join_edge_grad``, no image edge between them) joined
        (``masks.join_solidity``, masks.join_convex), then grown over the untextured
        parts next to its segments (complete.py); no growing without a pile (no table
        to measure texture on)."""
        image = self.before.image if self.before is not None else None
        labels = join_convex(self.labels, self.evidence, config=self.cfg.masks, image=image)
        c = self.cfg.completion
        if not c.enabled or self.pile.shape != labels.shape or not labels.any():
            return labels
        assert self.before is not None
        near = near_segments(
            self.pile.astype(np.uint16),
            labels,
            margin_px=self.cfg.completion_table_margin_px,
        )
        return complete_untextured(self.before.image, labels, ~near, config=c)

    # ------------------------------------------------------------------ the step

    def step(
        self, nudge: _Nudge, split_of: Callable[[_Perceived], bool] | None = None
    ) -> tuple[_Perceived, StepRecord]:
        """Make ``nudge``, perceive what it did, commit the new hypothesis."""
        assert self.before is not None
        before = self.before
        for part in self._stacked if nudge.region is not None else ():
            if part.mask is nudge.region:
                # A part stacked on a segment is pushed from the top it lies on.
                nudge = dataclasses.replace(
                    nudge,
                    point=part.point_px,
                    direction=part.direction_px,
                    reason=f"{nudge.reason}_stacked",
                )
                break
        p = self._perceive(before, nudge)
        record = self._commit(before, nudge, p, split=split_of(p) if split_of else False)
        self.labels, self.before, self.last = p.refinement.labels, p.after, p
        if self.hooks.on_belief is not None and self.belief is not None:
            self.hooks.on_belief(record, self.belief, tuple(self._unexplored()))
        return p, record

    def _perceive(self, before: Frame, nudge: _Nudge) -> _Perceived:
        """Nudge, then flow, motion clusters, propagation and Algorithm 1, all on the
        step's crop (:meth:`_box`); the new hypothesis comes back in the whole frame."""
        cfg = self.cfg
        t0 = time.perf_counter()
        support = self._support(nudge)
        if support > 0.0:
            report = self.robot.nudge(
                nudge.point, nudge.direction, nudge.distance_m, support_height_m=support
            )
        else:
            report = self.robot.nudge(nudge.point, nudge.direction, nudge.distance_m)
        after = report.frame
        t1 = time.perf_counter()
        box = self._box()
        crop: Box = box if box is not None else (slice(None), slice(None))
        fr, window = estimate_where_changed(
            self.flow, before, after, box, margin_px=cfg.change_margin_px
        )
        t2 = time.perf_counter()
        bound = cfg.max_flow_uncertainty
        valid = None if bound is None else fr.uncertainty <= bound * rho_scale(self.flow)
        motion = self.segmenter.segment(
            np.ascontiguousarray(before.image[crop]),
            np.ascontiguousarray(after.image[crop]),
            fr.flow,
            valid=valid,
            roi=window,
        )
        t3 = time.perf_counter()
        if self.hooks.on_motion is not None:
            self.hooks.on_motion(before, after, crop, fr.flow, valid, motion)
        labels, pile = self.labels[crop], self.pile[crop]
        # Every mask of the step moves by the same flow: round it once.
        fmap = forward_map(fr.flow)
        refinement, motion_j, motion_valid, clusters, propagated = self._propagate(
            labels, fmap, motion, valid
        )
        lost, lost_mask = 0, None
        if valid is not None:
            lost_mask = pile & ~valid
            lost = lost_area(
                lost_mask,
                labels,
                motion.labels,
                margin_px=cfg.termination.lost_margin_px,
            )
        self._carry(fmap, refinement, crop, propagated)
        self._believe(
            nudge,
            fmap,
            clusters,
            propagated,
            refinement,
            bool(report.contact),
            lost_mask,
            lost,
            crop,
        )
        shape = self.labels.shape
        whole = Refinement(uncrop(refinement.labels, crop, shape), refinement.events)
        policy_flow, policy_valid = uncrop(motion_j, crop, shape), uncrop(motion_valid, crop, shape)
        t4 = time.perf_counter()
        timings = StepTimings(
            flow_s=t2 - t1, segmentation_s=t3 - t2, propagation_s=t4 - t3, robot_s=t1 - t0
        )
        return _Perceived(
            after,
            fr,
            crop,
            motion,
            whole,
            policy_flow,
            policy_valid,
            bool(report.contact),
            float(report.pushed_m),
            timings,
            lost,
            support,
        )

    def _support(self, nudge: _Nudge) -> float:
        """The height of the surface ``nudge`` should start on (support.py); 0 for the
        table, and always without heights or for the first nudge (no target)."""
        belief = self.belief
        if not self.can_lift or belief is None or belief.heights is None:
            return 0.0
        if nudge.label > 0:
            target = self.labels == nudge.label
        elif nudge.region is not None:
            target = nudge.region
        else:
            return 0.0
        if not target.any():
            return 0.0
        return support_height(belief.heights, nudge.point, target, config=self.cfg.support)

    def _box(self) -> Box | None:
        """The crop a step works on: where a nudge can have moved something, the pile
        and the segments, grown by ``roi_margin_px`` (the motion of a nudge, and enough
        table around the pile for the segmenter's table homography); None (the whole
        frame) with the ``roi`` addition off. Outside it nothing is computed and no mask
        of the run changes: none reaches there (all lie in the pile)."""
        margin = self.cfg.roi_margin_px
        if margin is None:
            return None
        return bounding_box(self.pile | (self.labels > 0), margin_px=margin)

    def _propagate(
        self,
        labels: NDArray[np.uint16],
        flow: ForwardMap,
        motion: MotionSegmentation,
        valid: NDArray[np.bool_] | None,
    ) -> tuple[
        Refinement, NDArray[np.float32], NDArray[np.bool_], NDArray[np.uint16], NDArray[np.uint16]
    ]:
        """Warp ``H_i`` (``labels``) and the clusters to the after grid by the nudge's
        flow (its ``ForwardMap``), then Algorithm 1 and the additions after it
        (regularisation, merging by motion evidence); also returns the warped clusters
        and the warped ``H_i`` (``Ĥ_j``)."""
        cfg = self.cfg
        close = cfg.masks.close_radius_px
        # The previous hypothesis and this nudge's clusters and object motion live on the
        # before grid; the hypothesis of this step lives on the after grid, so all three
        # are carried over by the nudge's own flow.
        propagated = warp_labels(labels, flow, close_radius_px=close) if cfg.propagation else labels
        clusters = warp_labels(motion.labels, flow, close_radius_px=close)
        # The object motion (table motion removed), moved onto the after grid; Algorithm 1
        # uses it to tell what moved with a cluster, the policy for Σ of Eq. (5). Only
        # vectors near the segments are read, and flow that failed its round trip is no
        # evidence of how anything moved.
        sources = near_segments(labels, motion.labels, margin_px=cfg.propagation_margin_px)
        if valid is not None:
            sources &= valid
        motion_j, motion_valid = warp_flow(motion.residual_flow, sources=sources)
        refinement = refine_hypothesis(
            propagated,
            clusters,
            config=cfg.masks,
            flow=motion_j,
            flow_valid=motion_valid,
            step=len(self.steps),
            min_area_px=cfg.min_object_area_px,
        )
        refinement = regularize(refinement, config=cfg.masks, min_area_px=cfg.min_object_area_px)
        refinement, self.evidence = merge_by_motion(
            refinement,
            motion_j,
            flow_valid=motion_valid,
            evidence=self.evidence,
            config=cfg.masks,
        )
        return refinement, motion_j, motion_valid, clusters, propagated

    def _carry(
        self,
        flow: ForwardMap,
        refinement: Refinement,
        box: Box,
        propagated: NDArray[np.uint16],
    ) -> None:
        """Carry the run's other masks (window, pile, regions) to the after grid; ``flow``,
        ``refinement`` and ``propagated`` (``Ĥ_j``) are of the crop ``box``, outside which
        the masks stay."""
        close = self.cfg.masks.close_radius_px
        # The window's newest hypothesis is H_i, which _propagate has warped already.
        warped = (self.labels, propagated) if self.cfg.propagation else None
        self.window.carry(flow, close_radius_px=close, box=box, warped=warped)
        self.pile = self.pile.copy()
        self.pile[box] = warp_mask(self.pile[box], flow, close_radius_px=close) | (
            refinement.labels > 0
        )
        regions = []
        for m in self.regions:
            moved = m.copy()
            moved[box] = warp_mask(m[box], flow, close_radius_px=close)
            regions.append(moved)
        self.regions = regions

    def _believe(
        self,
        nudge: _Nudge,
        flow: ForwardMap,
        clusters: NDArray[np.uint16],
        propagated: NDArray[np.uint16],
        refinement: Refinement,
        contact: bool,
        lost_mask: NDArray[np.bool_] | None,
        lost_px: int,
        box: Box,
    ) -> None:
        """Carry the belief to the after grid and take in what this nudge showed; the
        flow and every mask are of the crop ``box``."""
        if self.belief is None:
            return
        close = self.cfg.masks.close_radius_px
        belief = self.belief.crop(box)
        belief.carry(flow, close_radius_px=close)
        if nudge.region is not None:
            # A stacked part (support.py) lies inside a segment: it moves whenever that
            # segment does, so any push at it is an attempt.
            inside = self.can_lift and bool(
                np.count_nonzero(self.labels[nudge.region]) * 2 > nudge.region.sum()
            )
            region = warp_mask(nudge.region[box], flow, close_radius_px=close)
            belief.record_attempt(region, nudge.direction, clusters > 0, always=inside)
        belief.observe(
            clusters,
            refinement.events,
            refinement.labels,
            contact=contact,
            lost=lost_mask,
            lost_px=lost_px if self.cfg.termination.resume_on_lost_flow else 0,
            min_area_px=self.cfg.nudged_area_px,
            previous=propagated,
            target=nudge.label,
            independent=self._independent(refinement.labels),
        )
        self.belief.paste(belief, box)

    def _tied(self, labels: NDArray[np.uint16]) -> frozenset[tuple[int, int]]:
        """Touching segments never seen to move apart, as pairs (a, b), a < b."""
        pairs = touching_pairs(labels, reach_px=self.cfg.masks.adjacency_px)
        return frozenset((int(a), int(b)) for a, b in pairs if not self.evidence.is_distinct(a, b))

    def _independent(self, labels: NDArray[np.uint16]) -> frozenset[int]:
        """Segments seen to move apart from every segment they touch."""
        tied = {k for pair in self._tied(labels) for k in pair}
        return frozenset(int(k) for k in labels_present(labels) if k > 0 and k not in tied)

    def _unexplored(self) -> list[NDArray[np.bool_]]:
        """The parts of the pile no nudge moved and no segment explains (belief.py);
        computed once per step (the belief hook and the next nudge both ask)."""
        if self.belief is None:
            return []
        if self._unexplored_at[0] != len(self.steps):
            regions = self.belief.unexplored(self.pile, self.labels, config=self.cfg.termination)
            sc = self.cfg.support
            if self.can_lift and self.belief.heights is not None and sc.max_attempts > 0:
                pv, pu = np.nonzero(self.pile)
                self._stacked = [
                    part
                    for part in stacked_parts(
                        self.labels,
                        self.belief.heights,
                        min_area_px=self.cfg.nudged_area_px,
                        towards=np.array([pu.mean(), pv.mean()]) if pu.size else None,
                        config=sc,
                    )
                    if self.belief.attempts(part.mask) < sc.max_attempts
                ]
                regions += [part.mask for part in self._stacked]
            self._unexplored_at = (len(self.steps), regions)
        return self._unexplored_at[1]

    def _commit(self, before: Frame, nudge: _Nudge, p: _Perceived, *, split: bool) -> StepRecord:
        """Record a perceived step, update the convergence window and call the hook."""
        labels = p.refinement.labels
        self.history.add(p.refinement.events)
        convergence = self.window.push(labels)
        record = StepRecord(
            index=len(self.steps),
            kind=nudge.kind,
            point_px=np.asarray(nudge.point, dtype=np.float64),
            direction_px=np.asarray(nudge.direction, dtype=np.float64),
            distance_m=float(nudge.distance_m),
            label=int(nudge.label),
            kappa=float(nudge.kappa),
            reason=nudge.reason,
            contact=p.contact,
            pushed_m=p.pushed_m,
            n_clusters=int(p.motion.labels.max()),
            n_segments=len(p.refinement.events),
            convergence=float(convergence),
            split=split,
            timings=p.timings + nudge.timings,
            support_m=p.support_m,
        )
        self.steps.append(record)
        self.hypotheses.append(labels)
        self.frames.append(p.after)
        if self.hooks.on_step is not None:
            # The hook sees the whole frame's flow: the crop's, and no motion outside.
            shape = labels.shape
            flow = FlowResult(
                uncrop(p.flow.flow, p.box, shape), uncrop(p.flow.uncertainty, p.box, shape)
            )
            self.hooks.on_step(record, before, p.after, flow, labels)
        return record

    def _incomplete(self, p: _Perceived) -> bool:
        """Whether a verification push showed the hypothesis incomplete (Sec. II-C)."""
        return verification_incomplete(
            self._object_sized(p.refinement.events),
            p.lost_px,
            min_area_px=self.cfg.nudged_area_px,
            config=self.cfg.termination,
        )

    def _pushed_from(self, mask: NDArray[np.bool_], reach_px: float) -> list[NDArray[np.float64]]:
        """Directions of the earlier pushes with contact (after the first nudge, which
        pushes the whole pile) whose path's first ``reach_px`` pixels cross ``mask``:
        pushes that met this segment (where it was then; it has moved a few pixels a
        nudge since, which the reach covers)."""
        h, w = mask.shape
        t = np.arange(0.0, reach_px + 1.0, 2.0)
        out = []
        for r in self.steps:
            if not r.contact or r.kind == "active":
                continue
            path = r.point_px[None, :] + t[:, None] * r.direction_px[None, :]
            u = np.clip(np.rint(path[:, 0]).astype(int), 0, w - 1)
            v = np.clip(np.rint(path[:, 1]).astype(int), 0, h - 1)
            if mask[v, u].any():
                out.append(np.asarray(r.direction_px, dtype=np.float64))
        return out

    def _object_sized(self, events: Sequence[SegmentEvent]) -> list[SegmentEvent]:
        """``events`` without the segments below ``min_nudged_area_px`` (all if None):
        a part smaller than the smallest nudged segment is not verified and does not
        reopen the search."""
        small = self.cfg.min_nudged_area_px
        return list(events) if small is None else [e for e in events if e.area >= small]

    # ---------------------------------------------------------------- the phases

    def active_phase(self) -> bool:
        """Sec. II-A: camera move, ρ, the pile and the first nudge; False if no pile."""
        cfg = self.cfg
        t0 = time.perf_counter()
        frame0 = self.robot.observe()
        frame1 = self.robot.move_camera(camera_move(frame0, cfg))
        t1 = time.perf_counter()
        # Reference = the moved view: rho, the pile and N_1 come out in the pixels of the
        # view the robot stays at and nudges from.
        active_flow = self.flow.estimate(frame1, frame0)
        t2 = time.perf_counter()
        self.before, self.labels = frame1, np.zeros(frame1.image.shape, np.uint16)
        try:
            pile = find_pile(self._pile_evidence(active_flow), config=cfg.pile)
        except PileNotFoundError:
            return False
        t3 = time.perf_counter()
        if self.hooks.on_active is not None:
            self.hooks.on_active(frame0, frame1, active_flow, pile)
        self.pile_estimate, self.pile = pile, pile.hull.copy()
        raised = None
        if cfg.belief.raised_parallax_px is not None:
            raised = raised_mask(
                active_flow.flow,
                active_flow.uncertainty,
                min_parallax_px=cfg.belief.raised_parallax_px,
                max_rho=(cfg.max_flow_uncertainty or cfg.belief.raised_parallax_px)
                * rho_scale(self.flow),
                homography_config=cfg.cluster,
            )
        heights = None
        if self.can_lift:
            bound = (cfg.max_flow_uncertainty or 2.0) * rho_scale(self.flow)
            heights = height_map(
                active_flow.flow,
                active_flow.uncertainty <= bound,
                frame1.intrinsics,
                frame1.pose,
                frame0.pose,
                frame1.table,
                box=bounding_box(pile.hull, margin_px=cfg.roi_margin_px or 64),
            )
        self.belief = PileBelief.empty(pile.hull.shape, cfg.belief, raised=raised, heights=heights)
        large = cfg.single_large_nudge
        nudge = _Nudge(
            "active",
            pile.first_point,
            pile.first_direction,
            cfg.large_nudge_distance_m if large else cfg.first_nudge_distance_m,
            label=0,
            reason="first_nudge",
            timings=StepTimings(flow_s=t2 - t1, segmentation_s=t3 - t2, robot_s=t1 - t0),
        )
        self.step(nudge)
        return True

    def _pile_evidence(self, result: FlowResult) -> NDArray[np.float32]:
        """ρ of the camera move, less what only says "left the view" (an addition)."""
        pc = self.cfg.pile
        if not pc.ignore_out_of_view:
            return result.uncertainty
        return rho_in_view(result.flow, result.uncertainty, margin_px=pc.view_margin_px)

    def interactive_phase(self) -> bool:
        """Sec. II-B: nudges chosen by the policy until ``H_{i+n}`` agrees with ``H_i``;
        False if the budget ran out first."""
        assert self.last is not None and self.pile_estimate is not None
        while self.budget_left > 0:
            t0 = time.perf_counter()
            view = PolicyView(
                self.labels,
                self.last.policy_flow,
                self.last.policy_valid,
                self.pile_estimate,
                len(self.steps),
                self.cfg.nudged_area_px,
                belief=self.belief,
                unexplored=tuple(self._unexplored()),
                pile_mask=self.pile,
                tied=self._tied(self.labels) if self.cfg.policy.shear_tied else frozenset(),
            )
            d = self.policy.choose(view, self.rng)
            if d is None:
                return True  # the policy has nothing left to learn: verify
            nudge = _Nudge(
                "interactive",
                d.point_px,
                d.direction_px,
                d.distance_m,
                d.label,
                d.reason,
                kappa=d.kappa,
                timings=StepTimings(policy_s=time.perf_counter() - t0),
                region=d.region,
            )
            _, record = self.step(nudge)
            if self.labels.any() and record.convergence <= self.cfg.termination.tau_converge:
                return True
        return False

    def verify_unexplained(self) -> Verdict:
        """Addition: push each part of the pile that no segment explains (largest first)
        from its far side into the pile; a new motion means the hypothesis was
        incomplete. A push that touched nothing is tried again from another side."""
        tc, offset = self.cfg.termination, self.cfg.policy.boundary_offset_px
        if tc.use_belief and self.belief is not None:
            return self._verify_unexplored() if tc.explore_unexplained else "confirmed"
        self.regions = (
            unexplained_regions(self.pile, self.labels, config=tc) if tc.explore_unexplained else []
        )
        tried: list[NDArray[np.float64]] = []  # directions of the current region's pushes
        while self.regions:
            if self.budget_left <= 0:
                return "budget"
            region = self.regions[0]
            if not region.any():
                self.regions.pop(0)
                tried = []
                continue
            t0 = time.perf_counter()
            point, direction = push_across(
                region,
                self.labels,
                self.pile,
                offset_px=offset,
                not_from=np.array(tried) if tried else None,
            )
            nudge = _Nudge(
                "verification",
                point,
                direction,
                self.cfg.policy.distance_m,
                label=0,
                reason="verification_unexplained",
                timings=StepTimings(policy_s=time.perf_counter() - t0),
            )
            p, record = self.step(nudge, split_of=self._incomplete)
            if record.split:
                return "incomplete"
            tried.append(direction)
            if p.contact or len(tried) >= tc.unexplained_attempts:
                # Touched something that did not split, or out of tries: verified.
                self.regions.pop(0)
                tried = []
        return "confirmed"

    def _verify_unexplored(self) -> Verdict:
        """:meth:`verify_unexplained` with the belief: each part of the pile no nudge
        moved is pushed until it moves or was tried ``belief.max_region_attempts``
        times, from another side after each push that revealed nothing."""
        offset = self.cfg.policy.boundary_offset_px
        assert self.belief is not None
        while regions := self._unexplored():
            if self.budget_left <= 0:
                return "budget"
            region = regions[0]
            t0 = time.perf_counter()
            point, direction = push_across(
                region,
                self.labels,
                self.pile,
                offset_px=offset,
                not_from=self.belief.tried_directions(region),
            )
            nudge = _Nudge(
                "verification",
                point,
                direction,
                self.cfg.policy.distance_m * self.belief.retry_factor,
                label=0,
                reason="verification_unexplained",
                timings=StepTimings(policy_s=time.perf_counter() - t0),
                region=region,
            )
            _, record = self.step(nudge, split_of=self._incomplete)
            if record.split:
                return "incomplete"
        return "confirmed"

    def verify_segments(self) -> Verdict:
        """Sec. II-C: each segment once, towards its geometric centre; a split (the
        segment gets more than one descendant) means the hypothesis was incomplete.
        With ``termination.verify_attempts`` > 1 (and the belief), a segment the push
        left unconfirmed is pushed again."""
        offset = self.cfg.policy.boundary_offset_px
        # Segments below the smallest nudged one are not pushed for their own sake.
        pending = [e.label for e in self._object_sized(self.history.at(self.steps[-1].index))]
        tc = self.cfg.termination
        belief = self.belief if tc.use_belief else None
        if belief is not None and tc.skip_confirmed:
            # A segment a nudge moved as one body since it was revealed passed the test.
            confirmed = belief.confirmed()
            if tc.verify_merged:
                merged = self.history.merged()
                confirmed = frozenset(q for q in confirmed if q not in merged)
            pending = [q for q in pending if q not in confirmed]
        # Per pending segment, the directions of its pushes that touched nothing, and
        # how many pushes it has had.
        missed: dict[int, list[NDArray[np.float64]]] = {}
        pushes: dict[int, int] = {}
        while pending:
            if self.budget_left <= 0:
                return "budget"
            target = pending.pop(0)
            mask = self.labels == target
            # A repeated push is longer after contact without motion (the belief's factor).
            factor = belief.retry_factor if belief is not None and pushes.get(target) else 1.0
            t0 = time.perf_counter()
            tried = list(missed.get(target, []))
            if tc.verify_new_side_px is not None:
                tried += self._pushed_from(mask, offset + tc.verify_new_side_px)
            point, direction = verification_nudge(
                mask,
                offset_px=offset,
                avoid=(self.labels > 0) & ~mask,
                not_from=np.array(tried) if tried else None,
            )
            nudge = _Nudge(
                "verification",
                point,
                direction,
                self.cfg.policy.distance_m * factor,
                label=target,
                reason="verification",
                timings=StepTimings(policy_s=time.perf_counter() - t0),
            )

            def split(p: _Perceived, target: int = target) -> bool:
                events = self._object_sized(p.refinement.events)
                return len([e for e in events if target in e.parents]) > 1

            p, record = self.step(nudge, split_of=split)
            if record.split or self._incomplete(p):
                return "incomplete"
            # Labels are renumbered by every refinement: follow the pending segments.
            renumber = {
                e.parents[0]: e.label
                for e in p.refinement.events
                if e.action in ("updated", "kept") and e.parents
            }
            pending = [renumber[q] for q in pending if q in renumber]
            missed = {renumber[q]: d for q, d in missed.items() if q in renumber}
            pushes = {renumber[q]: n for q, n in pushes.items() if q in renumber}
            follow = renumber.get(target)
            if follow is None or belief is None or follow in belief.confirmed():
                continue
            pushes[follow] = pushes.get(follow, 0) + 1
            if pushes[follow] < tc.verify_attempts:
                pending.insert(0, follow)
                if not p.contact:
                    missed.setdefault(follow, []).append(direction)
        return "confirmed"


def run_nudgeseg(
    robot: Robot,
    flow: FlowEstimator,
    *,
    config: NudgeSegConfig = NudgeSegConfig(),
    seed: int | np.random.Generator | None = None,
    hooks: LoopHooks | None = None,
    policy: Policy | None = None,
    segmenter: MotionSegmenter | None = None,
) -> NudgeSegResult:
    """Segment the objects of a pile by repeated nudging (Sec. II, the whole method).

    Parameters
    ----------
    robot : the robot to drive; nudge points are in the pixels of its current view.
    flow : flow backend used for every flow of the run (active and interactive).
    config : all method knobs.
    seed : seed or generator, converted once; handed to the policy (the random policy,
        the retry push when a nudge revealed nothing).
    hooks : optional callbacks (pictures, progress).
    policy : picks the interactive nudges; default the registered policy
        ``config.policy.kind`` (:func:`~nudgeseg.perception.policy.make_policy`).
    segmenter : motion segmentation of each nudge; default
        :class:`~nudgeseg.perception.segmenter.DBSCANSegmenter` with ``config.cluster``
        and ``config.min_object_area_px``.

    Returns
    -------
    :class:`NudgeSegResult`; ``labels`` is (H, W) uint16 in the last frame's pixels.
    ``termination`` is ``"verified"`` (converged and no segment split on verification),
    ``"converged"`` (verification disabled), ``"budget"`` (``max_nudges`` reached),
    ``"single_nudge"`` (``single_large_nudge`` mode) or ``"pile_not_found"``.
    """
    cfg = config
    run = _Run(
        robot,
        flow,
        cfg,
        hooks or LoopHooks(),
        policy if policy is not None else make_policy(cfg.policy),
        segmenter
        if segmenter is not None
        else DBSCANSegmenter(cfg.cluster, min_area_px=cfg.min_object_area_px),
        np.random.default_rng(seed),
    )
    if not run.active_phase():
        return run.result("pile_not_found")
    if cfg.single_large_nudge:
        return run.result("single_nudge")
    while True:
        if not run.interactive_phase():
            return run.result("budget")
        if not cfg.verification:
            return run.result("converged")
        verdict = run.verify_unexplained()
        if verdict == "confirmed":
            verdict = run.verify_segments()
        if verdict == "budget":
            return run.result("budget")
        if verdict == "confirmed":
            return run.result("verified")
        # The hypothesis was incomplete: back to nudging, with a fresh convergence window.
        run.window.restart(run.labels)
