"""The trial's wiring of perception to ground truth, without MuJoCo."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from nudgeseg.eval.trial import PictureRecorder, _pile_iou, active_pile_truth, trial_anatomy
from nudgeseg.geometry import CameraIntrinsics
from nudgeseg.perception.flow import FlowResult
from nudgeseg.perception.loop import NudgeSegResult, StepRecord, StepTimings
from nudgeseg.perception.masks import SegmentHistory
from nudgeseg.perception.pile import PileEstimate
from nudgeseg.robot.interface import Frame

H, W = 60, 80


def _frame(index: int) -> Frame:
    k = CameraIntrinsics(W, H, 80.0, 80.0, W / 2, H / 2)
    return Frame(np.zeros((H, W), np.uint8), k, np.eye(4), index)


def _pile(hull: NDArray[np.bool_]) -> PileEstimate:
    z2 = np.zeros(2)
    return PileEstimate(
        blobs=hull.astype(np.uint16),
        hull=hull,
        hull_polygon=np.zeros((0, 2)),
        chosen_blob=1,
        first_point=z2,
        first_direction=np.array([1.0, 0.0]),
        threshold=0.0,
        blob_mean_rho=np.ones(1),
        pile_centroid=z2,
        blob_centroid=z2,
        chosen_hull_polygon=np.zeros((0, 2)),
    )


def test_pile_is_scored_in_the_frame_it_lives_in() -> None:
    # The camera move shifts the objects 20 px to the left between frame 0 and frame 1;
    # the hull was found in frame 1's pixels and matches its objects exactly.
    gt0 = np.zeros((H, W), np.uint16)
    gt0[20:40, 30:60] = 1
    gt1 = np.roll(gt0, -20, axis=1)
    truth = {0: gt0, 1: gt1}
    pile = _pile(gt1 > 0)
    rec = PictureRecorder()
    flow = FlowResult(np.zeros((H, W, 2), np.float32), np.zeros((H, W), np.float32))
    rec.on_active(_frame(0), _frame(1), flow, pile)
    gt = active_pile_truth(rec, truth.__getitem__, default=gt0)
    assert _pile_iou(pile, gt) == 1.0
    # Frame 0's ground truth (the old choice) would give 10 / 50 = 0.2.
    assert _pile_iou(pile, gt0) == 0.2
    # Without a pile the default comes back and the pile IoU is 0.
    assert active_pile_truth(PictureRecorder(), truth.__getitem__, default=gt0) is gt0
    assert _pile_iou(None, gt0) == 0.0


class _FakeOracle:
    """Ground truth of frames 0..F-1: label images and object poses."""

    def __init__(self, labels: list[NDArray[np.uint16]], poses: NDArray[np.float64]) -> None:
        self._labels, self._poses = labels, poses

    @property
    def num_frames(self) -> int:
        return len(self._labels)

    def labels(self, index: int) -> NDArray[np.uint16]:
        return self._labels[index]

    def object_poses(self, index: int) -> NDArray[np.float64]:
        return self._poses[index]


def _step(index: int, *, contact: bool, n_clusters: int) -> StepRecord:
    return StepRecord(
        index=index,
        kind="active" if index == 0 else "interactive",
        point_px=np.zeros(2),
        direction_px=np.array([1.0, 0.0]),
        distance_m=0.005,
        label=0,
        kappa=float("nan"),
        reason="test",
        contact=contact,
        pushed_m=0.005 if contact else 0.0,
        n_clusters=n_clusters,
        n_segments=1,
        convergence=float("nan"),
        split=False,
        timings=StepTimings(),
    )


def test_trial_anatomy_scores_each_hypothesis_in_its_own_frame() -> None:
    # Frames: 0 before the camera move, 1 after it, 2..5 after nudges 0..3. Object 1 moves
    # 10 mm (and 10 px) in nudges 0 and 1; object 2 never moves and is outside the hull.
    def gt_at(shift: int) -> NDArray[np.uint16]:
        g = np.zeros((H, W), np.uint16)
        g[20:40, 10 + shift : 30 + shift] = 1
        g[20:40, 60:75] = 2
        return g

    gts = [gt_at(0), gt_at(0), gt_at(10), gt_at(20), gt_at(20), gt_at(20)]
    poses = np.tile(np.eye(4), (6, 2, 1, 1))
    poses[2:, 0, 0, 3] += 0.01
    poses[3:, 0, 0, 3] += 0.01
    # Hypothesis k lives in frame k + 2: it segments object 1 exactly there only.
    hyps = tuple((g == 1).astype(np.uint16) for g in gts[2:])
    frames = tuple(_frame(i) for i in range(2, 6))
    steps = (
        _step(0, contact=True, n_clusters=1),  # object 1 moves, nothing finished yet
        _step(1, contact=True, n_clusters=1),  # object 1 moves again, finished in frame 2
        _step(2, contact=False, n_clusters=0),
        _step(3, contact=True, n_clusters=0),  # contact, nothing moved
    )
    result = NudgeSegResult(
        hyps[-1], frames[-1], _pile(gts[1] == 1), steps, hyps, frames, SegmentHistory(), "budget"
    )
    a = trial_anatomy(result, _FakeOracle(gts, poses), _frame(1), names=["a", "b"])
    outcomes = [n.outcome for n in a.nudges]
    assert outcomes == ["moved_something_new", "moved_only_finished", "no_contact", "nothing_moved"]
    assert a.nudges[0].moved == (1,) and a.nudges[1].unfinished_moved == ()
    assert [o.cls for o in a.objects] == ["well", "never_moved_outside_pile"]
    assert a.objects[0].path_m == 0.02 and a.objects[1].name == "b"
    assert sum(a.to_dict()["objects"].values()) == 2


def test_trial_anatomy_without_a_pile_has_no_nudges() -> None:
    gt = np.zeros((H, W), np.uint16)
    gt[20:40, 10:30] = 1
    empty = np.zeros_like(gt)
    result = NudgeSegResult(empty, _frame(1), None, (), (), (), SegmentHistory(), "pile_not_found")
    a = trial_anatomy(result, _FakeOracle([gt, gt], np.tile(np.eye(4), (2, 1, 1, 1))), _frame(1))
    assert a.nudges == () and [o.cls for o in a.objects] == ["never_moved_outside_pile"]


def test_overlay_outlines_regions_in_yellow_and_rings_the_marks() -> None:
    from nudgeseg import viz

    img = np.full((60, 80), 100, np.uint8)
    region = np.zeros((60, 80), bool)
    region[10:30, 10:40] = True
    out = viz.overlay(img, None, regions=region, marks=[(60.0, 45.0)])
    assert tuple(out[10, 20]) == (255, 220, 0) and tuple(out[20, 25]) == (100, 100, 100)
    assert (out[45, 54:67] == 255).all(axis=1).any()  # the white ring crosses row 45
