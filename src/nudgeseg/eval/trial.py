"""One NudgeSeg trial in the simulator: the place where perception, robot and ground
truth meet.

Perception sees only the :class:`~nudgeseg.robot.interface.Robot`; this module also
holds the robot's oracle, to build the oracle flow variant (named as such) and to score
the final hypothesis against the ground truth of the final frame.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from nudgeseg import io, viz
from nudgeseg.eval.anatomy import (
    AnatomyConfig,
    TrialAnatomy,
    classify_objects,
    finished_objects,
    moved_between,
    nudge_anatomy,
)
from nudgeseg.eval.metrics import SegmentationScores, score_segmentation
from nudgeseg.perception.belief import PileBelief
from nudgeseg.perception.flow import (
    FLOW_BACKENDS,
    FlowEstimator,
    FlowResult,
    estimate_crop,
    make_flow_estimator,
    rho_scale,
)
from nudgeseg.perception.loop import (
    LoopHooks,
    NudgeSegConfig,
    NudgeSegResult,
    StepRecord,
    run_nudgeseg,
)
from nudgeseg.perception.morphology import Box
from nudgeseg.perception.noise import perturb_flow
from nudgeseg.perception.pile import PileEstimate
from nudgeseg.robot.interface import Frame, Robot
from nudgeseg.robot.recording import RecordingRobot
from nudgeseg.robot.sim_robot import SimOracle, SimRobot
from nudgeseg.sim.scene import make_world
from nudgeseg.sim.world import WorldConfig

FLOW_CHOICES: tuple[str, ...] = tuple(FLOW_BACKENDS)  # the flow backends a trial can use


class NoisyFlow:
    """Wraps a flow estimator and perturbs its flow as Eqs. (10)-(11) (Table III)."""

    def __init__(
        self, base: FlowEstimator, *, eps_magnitude_pct: float, eps_angle_deg: float, seed: int
    ) -> None:
        self.base = base
        self.rho_scale = rho_scale(base)  # the noise leaves rho as the base gives it
        self.name = f"{base.name}+noise(M{eps_magnitude_pct:g}%,A{eps_angle_deg:g}deg)"
        self.eps_m, self.eps_a = eps_magnitude_pct, eps_angle_deg
        self._rng = np.random.default_rng(seed)

    def estimate(self, reference: Frame, moving: Frame) -> FlowResult:
        """The base flow with uniform magnitude and angle noise."""
        return self._perturb(self.base.estimate(reference, moving))

    def estimate_crop(self, reference: Frame, moving: Frame, box: Box) -> FlowResult:
        """The base flow of the crop ``box`` with the same noise."""
        return self._perturb(estimate_crop(self.base, reference, moving, box))

    def _perturb(self, r: FlowResult) -> FlowResult:
        noisy = perturb_flow(
            r.flow, eps_magnitude_pct=self.eps_m, eps_angle_deg=self.eps_a, seed=self._rng
        )
        return FlowResult(flow=noisy, uncertainty=r.uncertainty)


def make_flow(
    name: str,
    oracle: SimOracle,
    *,
    eps_magnitude_pct: float = 0.0,
    eps_angle_deg: float = 0.0,
    seed: int = 0,
) -> FlowEstimator:
    """The flow backend ``name``; ``oracle`` uses the simulator's ground truth."""
    if name not in FLOW_CHOICES:
        raise ValueError(f"unknown flow backend {name!r}: choose one of {list(FLOW_CHOICES)}")
    base = (
        make_flow_estimator("oracle", lookup=oracle.flow)
        if name == "oracle"
        else make_flow_estimator(name)
    )
    if eps_magnitude_pct or eps_angle_deg:
        return NoisyFlow(
            base, eps_magnitude_pct=eps_magnitude_pct, eps_angle_deg=eps_angle_deg, seed=seed
        )
    return base


@dataclass(frozen=True)
class TrialSpec:
    """Everything that fixes one trial."""

    objects: str = "rocks"  # object set name or folder
    seed: int = 0  # scene seed (object choice, count, pile) and robot noise
    robot: str = "arm"  # embodiment
    flow: str = "dis"  # flow backend
    count: int | None = None  # objects per scene; drawn from the set's range if None
    ycb_dir: str | None = None  # folder of the YCB sets
    world: WorldConfig = field(default_factory=WorldConfig)
    method: NudgeSegConfig = field(default_factory=NudgeSegConfig)
    eps_magnitude_pct: float = 0.0  # ε_M of Eq. (10)
    eps_angle_deg: float = 0.0  # ε_A of Eq. (11)


@dataclass
class TrialOutcome:
    """A finished trial: the method's result, the ground truth and the scores."""

    spec: TrialSpec
    result: NudgeSegResult
    gt_labels: NDArray[np.uint16]
    scores: SegmentationScores
    pile_iou: float
    seconds: float
    scene_faults: list[str]
    instances: list[str]
    glued: list[bool]
    oracle: SimOracle  # ground truth of every frame the trial took (evaluation only)
    initial_frame: Frame | None = None  # the view before the first nudge (after the camera move)
    write_error: str | None = None  # why the trial's files could not all be written, if so
    anatomy: TrialAnatomy | None = None  # why each object ended as it did (eval.anatomy)

    def summary(self) -> dict[str, Any]:
        """The ``result.json`` record."""
        s = self.scores
        return {
            "objects_set": self.spec.objects,
            "seed": self.spec.seed,
            "robot": self.spec.robot,
            "flow": self.spec.flow,
            "iou": s.iou,
            "dr50": s.dr50,
            "dr75": s.dr75,
            "iou_s": s.iou_s,
            "nudges": self.result.n_nudges,
            "objects": s.objects,
            "segments": s.segments,
            "pile_iou": self.pile_iou,
            "termination": self.result.termination,
            "seconds": self.seconds,
            "metrics": s.to_dict(),
            "instances": self.instances,
            "glued": self.glued,
            "scene_faults_retried": self.scene_faults,
        } | ({} if self.anatomy is None else {"anatomy": self.anatomy.to_dict()})


def _pile_iou(pile: PileEstimate | None, gt: NDArray[np.uint16]) -> float:
    """IoU of the pile hull ``C({O})`` with the union of the objects of ``gt``.

    ``gt`` is the ``(H, W)`` ground truth of the frame the hull lives in; 0 without a pile.
    """
    if pile is None:
        return 0.0
    fg = gt > 0
    inter = np.count_nonzero(pile.hull & fg)
    union = np.count_nonzero(pile.hull | fg)
    return float(inter / union) if union else 0.0


def active_pile_truth(
    rec: PictureRecorder,
    labels_of: Callable[[int], NDArray[np.uint16]],
    *,
    default: NDArray[np.uint16],
) -> NDArray[np.uint16]:
    """The ``(H, W)`` ground truth the active step's pile hull is scored against.

    The pile and its hull come out of the flow from the moved view to the first view, in
    the pixels of the moved view (frame 1, the view the robot nudges from), so that is
    the frame whose ground truth they are compared with; ``labels_of`` looks a frame's
    ground truth up by index (:meth:`SimOracle.labels`). ``default`` without a pile.
    """
    if rec.active is None:
        return default
    return labels_of(rec.active[1].index)


class PoseOracle(Protocol):
    """What :func:`trial_anatomy` reads of a :class:`SimOracle`."""

    @property
    def num_frames(self) -> int:
        """How many frames were taken."""
        ...

    def labels(self, index: int) -> NDArray[np.uint16]:
        """``(H, W)`` instance labels of frame ``index``."""
        ...

    def object_poses(self, index: int) -> NDArray[np.float64]:
        """``(K, 4, 4)`` object poses when frame ``index`` was taken."""
        ...


def trial_anatomy(
    result: NudgeSegResult,
    oracle: PoseOracle,
    before_first: Frame | None,
    *,
    names: list[str] | None = None,
    config: AnatomyConfig | None = None,
) -> TrialAnatomy:
    """The failure anatomy of a finished run (:mod:`nudgeseg.eval.anatomy`).

    Parameters
    ----------
    result : NudgeSegResult
        The run; ``result.hypotheses[k]`` lives in ``result.frames[k]``, the frame after
        nudge ``k``.
    oracle : PoseOracle
        Ground truth of every frame the run took (a :class:`SimOracle`).
    before_first : Frame or None
        The view before the first nudge (after the camera move): the frame the pile hull
        lives in and nudge 0 starts from; ``None`` takes the final frame (no nudge made).
    names : list of str, optional
        Instance names, one per object.
    config : AnatomyConfig, optional
        Thresholds; ``None`` uses the defaults.
    """
    config = AnatomyConfig() if config is None else config
    final = result.frame.index
    start = final if before_first is None else before_first.index
    poses = np.stack([oracle.object_poses(i) for i in range(oracle.num_frames)])
    objects = classify_objects(
        result.labels,
        oracle.labels(final),
        oracle.labels(start),
        None if result.pile is None else result.pile.hull,
        poses,
        names=names,
        config=config,
    )
    k = poses.shape[1]
    # Nudge k goes from the frame of hypothesis k - 1 (the moved view and the empty
    # hypothesis for k = 0) to the frame of hypothesis k. No nudge without a pile.
    n = len(result.steps)
    befores = ([start] + [f.index for f in result.frames])[:n]
    hyps = ([np.zeros_like(result.labels)] + list(result.hypotheses))[:n]
    nudges = []
    for rec, b, hyp, after in zip(result.steps, befores, hyps, result.frames, strict=True):
        nudges.append(
            nudge_anatomy(
                rec.index,
                contact=rec.contact,
                n_clusters=rec.n_clusters,
                moved=moved_between(
                    oracle.object_poses(b), oracle.object_poses(after.index), config=config
                ),
                finished=finished_objects(hyp, oracle.labels(b), k, config=config),
            )
        )
    return TrialAnatomy(objects, tuple(nudges))


class PictureRecorder:
    """Loop hooks that keep what the pictures need."""

    def __init__(self) -> None:
        self.active: tuple[Frame, Frame, FlowResult, PileEstimate] | None = None
        self.steps: list[tuple[StepRecord, Frame, Frame, NDArray[np.uint16]]] = []
        # per step index: (confirmed segments, union of the unexplored parts of the pile)
        self.beliefs: dict[int, tuple[frozenset[int], NDArray[np.bool_] | None]] = {}
        self.t_last = time.perf_counter()

    def on_active(self, f0: Frame, f1: Frame, flow: FlowResult, pile: PileEstimate) -> None:
        self.active = (f0, f1, flow, pile)

    def on_step(
        self,
        rec: StepRecord,
        before: Frame,
        after: Frame,
        flow: FlowResult,
        labels: NDArray[np.uint16],
    ) -> None:
        self.steps.append((rec, before, after, labels.copy()))

    def on_belief(
        self, rec: StepRecord, belief: PileBelief, unexplored: tuple[NDArray[np.bool_], ...]
    ) -> None:
        union = np.logical_or.reduce(unexplored) if unexplored else None
        self.beliefs[rec.index] = (belief.confirmed(), union)


def run_trial(
    spec: TrialSpec,
    *,
    out: str | Path | None = None,
    progress: bool = False,
    step_pictures: bool = True,
    record: str | Path | None = None,
    reuse_scene: bool = False,
    on_motion: Callable[..., None] | None = None,
) -> TrialOutcome:
    """Build the scene, run NudgeSeg through the simulated robot, score the result.

    With ``out`` the trial's files (labels, result, steps, pictures, animation) are
    written there; ``step_pictures=False`` leaves out the full-size ``step_NN.png`` of
    every nudge (about 1.7 MB each at 800x600; ``run.gif`` still shows every step).
    With ``record`` (a new or empty folder) every frame, camera move and nudge is also
    written there as a recording with ground-truth labels
    (:mod:`nudgeseg.robot.recording`), which ``nudgeseg segment`` replays. With
    ``reuse_scene`` the settled scene is kept in this process for the next trial of the
    same scene (another method, another flow noise): see ``make_world``'s ``reuse``; the
    results are the same to the last bit.
    """
    t0 = time.perf_counter()
    world_cfg = spec.world
    world, faults = make_world(
        spec.objects,
        spec.seed,
        count=spec.count,
        ycb_dir=spec.ycb_dir,
        config=world_cfg,
        reuse=reuse_scene,
    )
    try:
        robot = SimRobot(world, spec.robot, seed=spec.seed)
        flow = make_flow(
            spec.flow,
            robot.oracle,
            eps_magnitude_pct=spec.eps_magnitude_pct,
            eps_angle_deg=spec.eps_angle_deg,
            seed=spec.seed,
        )
        rec = PictureRecorder()
        driven: Robot = robot
        if record is not None:
            driven = RecordingRobot(
                robot,
                record,
                labels_of=robot.oracle.labels,
                source=_recording_source(spec),
            )

        def on_step(
            r: StepRecord, b: Frame, a: Frame, f: FlowResult, lab: NDArray[np.uint16]
        ) -> None:
            rec.on_step(r, b, a, f, lab)
            if progress:
                print(
                    f"  step {r.index:2d} {r.kind:12s} segments {r.n_segments:2d} "
                    f"conv {r.convergence:5.2f}  {r.timings.total_s:5.2f} s",
                    flush=True,
                )

        hooks = LoopHooks(
            on_active=rec.on_active,
            on_step=on_step,
            on_belief=rec.on_belief,
            on_motion=on_motion,
        )
        result = run_nudgeseg(driven, flow, config=spec.method, seed=spec.seed, hooks=hooks)
        gt = robot.oracle.labels(result.frame.index)
        scores = score_segmentation(result.labels, gt)
        pile_gt = active_pile_truth(rec, robot.oracle.labels, default=gt)
        outcome = TrialOutcome(
            spec=spec,
            result=result,
            gt_labels=gt,
            scores=scores,
            pile_iou=_pile_iou(result.pile, pile_gt),
            seconds=time.perf_counter() - t0,
            scene_faults=faults,
            instances=[g.name for g in world.groups],
            glued=[g.glued for g in world.groups],
            oracle=robot.oracle,
            # The view before the first nudge: frame 1 (after the camera move).
            initial_frame=robot.frames[min(1, len(robot.frames) - 1)],
        )
        outcome.anatomy = trial_anatomy(
            result, robot.oracle, outcome.initial_frame, names=outcome.instances
        )
        if out is not None:
            try:
                write_trial(outcome, rec, Path(out), step_pictures=step_pictures)
            except OSError as exc:
                # A full or read-only disk costs the files, never the finished result.
                outcome.write_error = f"{type(exc).__name__}: {exc}"
        return outcome
    finally:
        world.close()


def _centroids(labels: NDArray[np.uint16], which: frozenset[int]) -> list[tuple[float, float]]:
    """(u, v) centroid of each segment of ``labels`` in ``which``."""
    out = []
    for k in sorted(which):
        vs, us = np.nonzero(labels == k)
        if vs.size:
            out.append((float(us.mean()), float(vs.mean())))
    return out


def _recording_source(spec: TrialSpec) -> dict[str, Any]:
    """What a recording of a simulated trial says about where it came from."""
    return {
        "kind": "simulator",
        "objects": spec.objects,
        "seed": spec.seed,
        "robot": spec.robot,
        "count": spec.count,
        "flow": spec.flow,
        "max_nudges": spec.method.max_nudges,
    }


def _step_json(r: StepRecord) -> dict[str, Any]:
    d = dataclasses.asdict(r)
    d["timings"] = dataclasses.asdict(r.timings) | {
        "total_s": r.timings.total_s,
        "perception_s": r.timings.perception_s,
    }
    return io.to_jsonable(d)


def write_trial(
    outcome: TrialOutcome, rec: PictureRecorder, out: Path, *, step_pictures: bool = True
) -> None:
    """Write labels, ground truth, result/steps JSON and the pictures of a trial
    (``step_NN.png`` only with ``step_pictures``)."""

    out = io.ensure_dir(out)
    res = outcome.result
    io.write_png(out / "labels.png", res.labels)
    io.write_png(out / "gt_labels.png", outcome.gt_labels)
    io.write_json(out / "result.json", outcome.summary())
    write_steps_and_pictures(
        res, rec, out, gt_labels=outcome.gt_labels, step_pictures=step_pictures
    )


def write_steps_and_pictures(
    res: NudgeSegResult,
    rec: PictureRecorder,
    out: Path,
    *,
    gt_labels: NDArray[np.uint16] | None = None,
    step_pictures: bool = True,
) -> None:
    """Write ``steps.json``, the active step's pictures, ``step_NN.png`` (with
    ``step_pictures``), ``final.png`` (beside ``gt_labels`` where given) and ``run.gif``."""
    io.write_json(out / "steps.json", [_step_json(r) for r in res.steps])
    frames_gif = []
    if rec.active is not None:
        f0, f1, fl, pile = rec.active
        rho = viz.colormap(fl.uncertainty)
        hull = viz.overlay(
            f1.image,
            pile.hull.astype(np.uint16),
            alpha=0.25,
            arrow=(pile.first_point, pile.first_direction),
            text="pile hull + N1",
        )
        io.write_png(out / "active_uncertainty.png", rho)
        io.write_png(
            out / "active_step.png",
            viz.contact_sheet(
                [f0.image, f1.image, rho, viz.labels_to_color(pile.blobs), hull],
                [
                    "frame before camera move",
                    "after camera move",
                    "uncertainty rho",
                    "blobs O_k",
                    "pile hull and first nudge",
                ],
            ),
        )
        frames_gif.append(hull)
    for rec_step, before, after, labels in rec.steps:
        caption = f"step {rec_step.index} {rec_step.kind}: {rec_step.n_segments} segments"
        why = rec_step.reason.replace("_", " ")
        touched = "" if rec_step.contact else ", touched nothing"
        shown_before = viz.overlay(
            before.image,
            None,
            arrow=(rec_step.point_px, rec_step.direction_px),
            text=f"nudge: {why}{touched}",
        )
        confirmed, unexplored = rec.beliefs.get(rec_step.index, (frozenset(), None))
        if confirmed:
            caption += f", {len(confirmed)} confirmed"
        shown_after = viz.overlay(
            after.image,
            labels,
            text=caption,
            regions=unexplored,
            marks=_centroids(labels, confirmed),
        )
        if step_pictures:
            io.write_png(
                out / f"step_{rec_step.index:02d}.png",
                np.concatenate([shown_before, shown_after], 1),
            )
        frames_gif.append(shown_before)
        frames_gif.append(shown_after)
    final = viz.overlay(res.frame.image, res.labels, text="final segmentation")
    if gt_labels is None:
        io.write_png(out / "final.png", final)
    else:
        truth = viz.overlay(res.frame.image, gt_labels, text="ground truth")
        io.write_png(out / "final.png", np.concatenate([final, truth], 1))
    frames_gif.append(final)
    small = [f[::2, ::2] for f in frames_gif]
    io.write_gif(out / "run.gif", np.stack(small))
