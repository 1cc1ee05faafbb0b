"""The whole NudgeSeg loop on a MuJoCo-free fake robot (Sec. II), plus the fake itself."""

from __future__ import annotations

import ast
import dataclasses
from pathlib import Path

import numpy as np
import pytest
from fake_robot import FakeRobot

import nudgeseg.perception as perception
from nudgeseg.perception.belief import BeliefConfig
from nudgeseg.perception.checks import MIN_OBJECT_AREA_PX
from nudgeseg.perception.cluster import MotionSegmentation
from nudgeseg.perception.flow import DISConfig, DISFlow, FlowResult
from nudgeseg.perception.loop import LoopHooks, NudgeSegConfig, NudgeSegResult, run_nudgeseg
from nudgeseg.perception.masks import iou_matrix, mean_iou
from nudgeseg.perception.pile import PileConfig
from nudgeseg.perception.policy import PolicyConfig
from nudgeseg.perception.segmenter import DBSCANSegmenter, MotionSegmenter
from nudgeseg.perception.snap import segment_cores
from nudgeseg.perception.support import SupportConfig
from nudgeseg.perception.termination import TerminationConfig
from nudgeseg.robot.interface import Frame, Robot

# The fake sees the table at 1000 px/m. Its blobs are ~50 px across, so nudges of 12 mm
# (objects move ~8 px) keep the flow within what DIS tracks for small objects, and a
# 15 mm camera step gives ~7 px of parallax at the pile's outline. DIS "medium": on
# these 240 x 320 frames "ultrafast" and "fast" err by ~1.2 px (median) on a moved
# blob against 0.2 px for "medium", and "ultrafast" rarely finds the pile at all.
FAKE_CONFIG = NudgeSegConfig(
    camera_translation_m=(0.015, 0.0, 0.0),
    camera_baseline_ratio=None,
    pile=PileConfig(border_px=12),
    first_nudge_distance_m=0.012,
    policy=PolicyConfig(distance_m=0.012, boundary_offset_px=4.0),
    max_nudges=15,
    # The scripted scenes below were laid out for the functions' smallest object (their
    # squares' slivers and corners fall under it); the method's own default is half.
    min_object_area_px=MIN_OBJECT_AREA_PX,
    # The scripted blobs lie apart and are convex, so with the reveal counted as a
    # confirmation (the default) the first nudge confirms every one of them and the run
    # ends there; these tests are of the pushes and verification that come after it
    # (tests/perception/test_belief.py tests the option itself).
    belief=BeliefConfig(confirm_isolated_reveal=False),
)


#: The belief additions switched off: the paper's policy and one verification push per
#: segment, for the tests of those mechanics.
WITHOUT_BELIEF = ("explore-policy", "belief-verification")


def _flow() -> DISFlow:
    return DISFlow(DISConfig(preset="medium"))


# ------------------------------------------------------------------ the fake robot


def test_fake_robot_is_a_robot_and_is_deterministic() -> None:
    a, b = FakeRobot(n_blobs=3, seed=5), FakeRobot(n_blobs=3, seed=5)
    assert isinstance(a, Robot)
    fa, fb = a.observe(), b.observe()
    np.testing.assert_array_equal(fa.image, fb.image)
    assert fa.image.shape == (240, 320) and fa.image.dtype == np.uint8
    gt = a.labels()
    assert set(np.unique(gt)) == {0, 1, 2, 3}
    f1 = a.move_camera(np.array([0.01, 0.0, 0.0]))
    assert f1.index == fa.index + 1
    assert not np.array_equal(f1.image, fa.image)


def test_fake_robot_nudge_moves_the_contacted_blob_along_the_push() -> None:
    robot = FakeRobot(n_blobs=1, seed=5)
    blob = robot.blobs[0]
    centre = robot._blob_image_centre(blob).copy()
    d = np.array([1.0, 0.0])
    start = centre - (max(blob.axes) + 5.0) * d
    report = robot.nudge(start, d, 0.015)
    assert report.contact and robot.nudges[-1]["hit"] == 0
    moved = robot._blob_image_centre(blob) - centre
    # 15 px of push minus the gap of 5 px or a little more (the tool has a 2 px radius).
    assert 8.0 < moved[0] < 13.0 and abs(moved[1]) < 1e-9
    np.testing.assert_allclose(report.end_world - report.start_world, [0.015, 0.0, 0.0])
    miss = robot.nudge(np.array([5.0, 5.0]), np.array([0.0, 1.0]), 0.01)
    assert not miss.contact


def test_fake_robot_passes_motion_on_to_touching_blobs() -> None:
    robot = FakeRobot(n_blobs=2, seed=5)
    c0, c1 = (robot._blob_image_centre(b).copy() for b in robot.blobs)
    n = (c1 - c0) / np.linalg.norm(c1 - c0)
    robot.nudge(c0 - (max(robot.blobs[0].axes) + 4.0) * n, n, 0.015)
    moves = robot.nudges[-1]["moves"]
    assert isinstance(moves, dict) and set(moves) == {0, 1}
    # Pushed head-on, the neighbour takes `transfer` of the motion, along the centre line.
    np.testing.assert_allclose(moves[1], robot.transfer * (moves[0] @ n) * n, atol=1e-6)


# ---------------------------------------------------------------------- the loop


def test_the_final_labels_take_the_untextured_half_of_a_blob() -> None:
    """complete-untextured: a blob whose right half is uniform moves, but only its
    textured half shows it; the final labels (not the steps' hypotheses) take the rest."""

    def run(config: NudgeSegConfig) -> tuple[FakeRobot, NudgeSegResult]:
        robot = FakeRobot(n_blobs=3, seed=0)
        tex = robot.blobs[0].texture
        tex[:, tex.shape[1] // 2 :] = float(tex.mean())
        return robot, run_nudgeseg(robot, _flow(), config=config, seed=0)

    robot, res = run(FAKE_CONFIG.without("snap-edges"))
    blob = robot.labels() == 1
    hyp, lab = res.hypotheses[-1], res.labels
    assert np.all(lab[hyp > 0] == hyp[hyp > 0])  # it only adds
    grown = lab != hyp
    assert np.count_nonzero(grown) >= 100
    assert np.count_nonzero(grown & blob) >= 0.95 * np.count_nonzero(grown)

    def blob_iou(labels: np.ndarray) -> float:
        seg = labels == np.bincount(labels[blob], minlength=2)[1:].argmax() + 1
        return float(np.count_nonzero(seg & blob) / np.count_nonzero(seg | blob))

    assert blob_iou(lab) >= blob_iou(hyp) + 0.05
    _, off = run(FAKE_CONFIG.without("complete-untextured", "snap-edges"))
    np.testing.assert_array_equal(off.labels, off.hypotheses[-1])
    np.testing.assert_array_equal(off.labels, hyp)


@pytest.mark.parametrize(("n_blobs", "seed"), [(3, 0), (4, 1)])
def test_the_final_labels_snap_onto_the_blobs_edges(n_blobs: int, seed: int) -> None:
    """snap-edges: the final labels' rims move onto the blobs' outlines (IoU with the
    truth up by 0.02 or more; measured +0.04), and the steps are those of the loop
    without it (it runs on the final hypothesis only)."""

    def run(config: NudgeSegConfig) -> tuple[FakeRobot, NudgeSegResult]:
        robot = FakeRobot(n_blobs=n_blobs, seed=seed)
        return robot, run_nudgeseg(robot, _flow(), config=config, seed=seed)

    robot, res = run(FAKE_CONFIG)
    _, off = run(FAKE_CONFIG.without("snap-edges"))
    gt = robot.labels()
    assert len(res.hypotheses) == len(off.hypotheses)
    for a, b in zip(res.hypotheses, off.hypotheses, strict=True):
        np.testing.assert_array_equal(a, b)
    assert np.count_nonzero(res.labels != off.labels) >= 100
    assert mean_iou(res.labels, gt) >= mean_iou(off.labels, gt) + 0.02


@pytest.mark.parametrize(("n_blobs", "seed"), [(3, 0), (4, 1)])
def test_loop_segments_the_fake_pile(n_blobs: int, seed: int) -> None:
    robot = FakeRobot(n_blobs=n_blobs, seed=seed)
    seen: dict[str, int] = {"active": 0, "step": 0}

    def on_active(f0, f1, flow_result, pile) -> None:  # type: ignore[no-untyped-def]
        seen["active"] += 1
        assert pile.hull.shape == f1.image.shape

    def on_step(record, before, after, flow_result, labels) -> None:  # type: ignore[no-untyped-def]
        seen["step"] += 1
        assert after.index > before.index
        assert labels.dtype == np.uint16

    res = run_nudgeseg(
        robot, _flow(), config=FAKE_CONFIG, seed=0, hooks=LoopHooks(on_active, on_step)
    )
    gt = robot.labels()
    iou, _, _ = iou_matrix(res.labels, gt)
    per_blob = iou.max(axis=0)
    assert mean_iou(res.labels, gt) >= 0.7
    assert (per_blob >= 0.5).all(), per_blob
    assert res.termination == "verified"
    assert 2 <= res.n_nudges <= FAKE_CONFIG.max_nudges
    assert res.labels.dtype == np.uint16 and res.labels.shape == gt.shape
    assert res.frame.index == robot.index
    # Records: one per nudge, the active step first, then interactive nudges; the
    # verification pushes come last (none where every segment was confirmed already).
    assert [s.index for s in res.steps] == list(range(res.n_nudges))
    assert res.steps[0].kind == "active" and res.steps[0].reason == "first_nudge"
    kinds = [s.kind for s in res.steps[1:]]
    assert kinds == sorted(kinds, key=["interactive", "verification"].index) or (
        "verification" in kinds
    )
    assert len(res.hypotheses) == len(res.frames) == res.n_nudges
    # The final labels are the last hypothesis, completed and snapped to the image's
    # edges: every segment keeps its core and its label.
    hyp = res.hypotheses[-1]
    core = segment_cores(hyp, FAKE_CONFIG.edge_snap.core_px)
    np.testing.assert_array_equal(res.labels[core], hyp[core])
    assert set(np.unique(res.labels)) == set(np.unique(hyp))
    for s in res.steps:
        t = s.timings
        assert min(t.flow_s, t.segmentation_s, t.policy_s, t.propagation_s, t.robot_s) >= 0
        # The robot's push outcome is recorded: driven on after contact, or nothing.
        assert 0 <= s.pushed_m <= s.distance_m + 1e-9 and (s.contact or s.pushed_m == 0)
        assert s.n_segments == int(res.hypotheses[s.index].max())
    assert seen == {"active": 1, "step": res.n_nudges}
    assert res.history.at(res.steps[-1].index), "every step records its segments"


class _ZeroFlow:
    """Zero flow everywhere, and a rho that is high on a square ring (a 'pile')."""

    name = "zero"

    def estimate(self, reference: Frame, moving: Frame) -> FlowResult:
        h, w = reference.image.shape
        rho = np.zeros((h, w), np.float32)
        rho[60:180, 100:220] = 5.0
        rho[70:170, 110:210] = 0.0
        return FlowResult(np.zeros((h, w, 2), np.float32), rho)


def lab(*masks: np.ndarray) -> np.ndarray:
    """A label image with segment k = masks[k-1] (later masks win)."""
    out = np.zeros(masks[0].shape, np.uint16)
    for k, m in enumerate(masks, start=1):
        out[m] = k
    return out


class _Scripted:
    """A motion segmenter that returns scripted label images, one per nudge.

    The scripts are whole frames, so the loops that use it work on the whole frame
    (``roi_margin_px=None``, as in ``SCRIPTED``).
    """

    name = "scripted"

    def __init__(self, script) -> None:  # type: ignore[no-untyped-def]
        self.script = script  # callable: call number (1, 2, ...) -> labels
        self.calls = 0
        self.inputs: list[tuple[np.ndarray, np.ndarray]] = []  # (before, flow) per call

    def segment(self, before, after, flow, *, valid=None, roi=None) -> MotionSegmentation:  # type: ignore[no-untyped-def]
        self.calls += 1
        self.inputs.append((before, flow))
        labels = self.script(self.calls)
        return MotionSegmentation(labels, labels > 0, np.zeros_like(flow), np.eye(3))


def test_a_split_on_verification_sends_the_loop_back_to_nudging() -> None:
    """Scripted motion clusters: a pair found as one segment splits when verified."""
    a = np.zeros((240, 320), bool)
    b = np.zeros((240, 320), bool)
    a[80:120, 120:160] = True
    b[80:120, 160:200] = True

    script = [lab(a | b), lab(a | b), lab(a, b), lab(a, b), lab(a), lab(b)]
    segmenter = _Scripted(lambda n: script[n - 1])
    # The script has no cluster for a nudge of the unexplained pile, so that is not
    # verified; and the squares keep their corners (no smoothing opening).
    config = dataclasses.replace(
        FAKE_CONFIG,
        termination=TerminationConfig(n_compare=1, explore_unexplained=False),
        masks=dataclasses.replace(FAKE_CONFIG.masks, smooth_radius_px=0),
        roi_margin_px=None,
    ).without(*WITHOUT_BELIEF, "snap-edges")  # scripted masks, not the frames' objects
    res = run_nudgeseg(
        FakeRobot(n_blobs=2, seed=0), _ZeroFlow(), config=config, segmenter=segmenter
    )
    kinds = [s.kind for s in res.steps]
    assert kinds == [
        "active",
        "interactive",
        "verification",
        "interactive",
        "verification",
        "verification",
    ]
    assert [s.split for s in res.steps] == [False, False, True, False, False, False]
    assert res.termination == "verified"
    assert mean_iou(res.labels, lab(a, b)) == 1.0
    assert [e.action for e in res.history.at(2)] == ["updated", "split"]


def test_a_split_off_part_below_the_smallest_nudged_segment_does_not_reopen_the_search() -> None:
    """A verification push cuts a 600 px part off a segment. The part is kept either way
    (the smallest segment is 400 px). By default that is a split and the loop goes back
    to nudging; with min_nudged_area_px 800 the part is below the smallest nudged
    segment, so the push confirms the segment and the run is verified."""
    a = np.zeros((240, 320), bool)
    c = np.zeros((240, 320), bool)
    a[80:120, 120:160] = True  # 1600 px
    c[80:120, 160:175] = True  # 600 px
    script = [lab(a | c), lab(a | c), lab(a, c)]
    base = dataclasses.replace(SCRIPTED, min_object_area_px=400).without(*WITHOUT_BELIEF)
    runs = {
        small: run_nudgeseg(
            FakeRobot(n_blobs=2, seed=0),
            _ZeroFlow(),
            config=dataclasses.replace(base, min_nudged_area_px=small, max_nudges=5),
            segmenter=_Scripted(lambda n: script[min(n, len(script)) - 1]),
        )
        for small in (None, 800)
    }
    default = runs[None]
    assert [s.kind for s in default.steps[:4]] == [
        "active",
        "interactive",
        "verification",
        "interactive",
    ]
    assert default.steps[2].split
    small = runs[800]
    assert [s.kind for s in small.steps] == ["active", "interactive", "verification"]
    assert not small.steps[2].split
    assert small.termination == "verified"
    assert mean_iou(small.labels, lab(a, c)) == 1.0


def test_loop_stops_at_the_nudge_budget() -> None:
    res = run_nudgeseg(
        FakeRobot(n_blobs=3, seed=0),
        _flow(),
        config=dataclasses.replace(FAKE_CONFIG, max_nudges=3).without(*WITHOUT_BELIEF),
    )
    assert res.termination == "budget"
    assert res.n_nudges == 3


def test_single_large_nudge_ablation_makes_one_nudge() -> None:
    config = dataclasses.replace(FAKE_CONFIG, single_large_nudge=True, large_nudge_distance_m=0.02)
    res = run_nudgeseg(FakeRobot(n_blobs=3, seed=0), _flow(), config=config)
    assert res.termination == "single_nudge"
    assert res.n_nudges == 1 and res.steps[0].distance_m == 0.02


def test_without_verification_the_loop_stops_at_convergence() -> None:
    # The paper's stopping rule; the exploring policy may also stop when it has nothing
    # left to learn, before the convergence window is full.
    config = dataclasses.replace(FAKE_CONFIG, verification=False).without(*WITHOUT_BELIEF)
    res = run_nudgeseg(FakeRobot(n_blobs=3, seed=0), _flow(), config=config)
    assert res.termination == "converged"
    assert all(s.kind != "verification" for s in res.steps)
    assert res.steps[-1].convergence <= config.termination.tau_converge


def test_an_empty_table_has_no_pile() -> None:
    res = run_nudgeseg(FakeRobot(n_blobs=0, seed=0), _flow(), config=FAKE_CONFIG)
    assert res.termination == "pile_not_found"
    assert res.n_nudges == 0 and res.pile is None and not res.labels.any()


def test_bad_config_names_the_field() -> None:
    with pytest.raises(ValueError, match="max_nudges"):
        NudgeSegConfig(max_nudges=0)
    with pytest.raises(ValueError, match="camera_translation_m"):
        NudgeSegConfig(camera_translation_m=(0.0, 0.0, 0.0))
    with pytest.raises(ValueError, match="roi_margin_px"):
        NudgeSegConfig(roi_margin_px=-1)
    with pytest.raises(ValueError, match="change_margin_px must be >= 0, got -2"):
        NudgeSegConfig(change_margin_px=-2)
    with pytest.raises(ValueError, match="min_nudged_area_px.*0"):
        NudgeSegConfig(min_nudged_area_px=0)


def test_perception_imports_no_simulator_files_or_argparse() -> None:
    banned = {"nudgeseg.sim", "mujoco", "argparse"}
    for path in Path(perception.__file__).parent.glob("*.py"):
        tree = ast.parse(path.read_text())
        for node in ast.walk(tree):
            names: list[str] = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module:
                names = [node.module]
            for name in names:
                assert not any(name == b or name.startswith(b + ".") for b in banned), (
                    f"{path.name} imports {name}"
                )


def test_verification_nudges_the_unexplained_pile_and_resumes_on_a_new_object() -> None:
    """Scripted clusters: the pile holds an object no segment explains; verifying the
    unexplained part of the pile moves it, which sends the loop back to nudging."""
    a = np.zeros((240, 320), bool)
    c = np.zeros((240, 320), bool)
    a[80:120, 120:160] = True
    c[130:170, 170:210] = True

    segmenter = _Scripted(lambda n: lab(a) if n <= 2 else lab(a, c))
    config = dataclasses.replace(
        FAKE_CONFIG,
        termination=TerminationConfig(n_compare=1, unexplained_attempts=1),
        masks=dataclasses.replace(FAKE_CONFIG.masks, smooth_radius_px=0),
        roi_margin_px=None,
    ).without(*WITHOUT_BELIEF, "snap-edges")  # scripted masks, not the frames' objects
    res = run_nudgeseg(
        FakeRobot(n_blobs=2, seed=0), _ZeroFlow(), config=config, segmenter=segmenter
    )
    reasons = [s.reason for s in res.steps]
    # Active step, one interactive nudge (converged), then the unexplained pile first.
    assert reasons[:3] == ["first_nudge", res.steps[1].reason, "verification_unexplained"]
    assert res.steps[2].kind == "verification" and res.steps[2].split
    assert [e.action for e in res.history.at(2)] == ["updated", "created"]
    # Back to the interactive steps, then verified with both objects.
    assert res.steps[3].kind == "interactive"
    assert res.termination == "verified"
    assert mean_iou(res.labels, lab(a, c)) == 1.0
    # The first verification of the unexplained pile pushed into the square pile from
    # outside segment a.
    p, d = res.steps[2].point_px, res.steps[2].direction_px
    assert not a[int(round(p[1])), int(round(p[0]))] and abs(np.linalg.norm(d) - 1) < 1e-9


# ------------------------------------------------- behaviour of the loop's parts


class _ScriptedFlow:
    """Flow and rho given per call (call 1 is the active step's)."""

    name = "scripted"

    def __init__(self, flow_of, rho_of) -> None:  # type: ignore[no-untyped-def]
        self.flow_of, self.rho_of, self.calls = flow_of, rho_of, 0

    def estimate(self, reference: Frame, moving: Frame) -> FlowResult:
        self.calls += 1
        shape = reference.image.shape
        return FlowResult(self.flow_of(self.calls, shape), self.rho_of(self.calls, shape))


def _ring_rho(call: int, shape: tuple[int, int]) -> np.ndarray:
    """The rho of _ZeroFlow: a square ring, so the pile is the square 60:180 x 100:220."""
    return _ZeroFlow().estimate(_frame(shape), _frame(shape)).uncertainty


def _zero_flow(call: int, shape: tuple[int, int]) -> np.ndarray:
    return np.zeros((*shape, 2), np.float32)


def _frame(shape: tuple[int, int]) -> Frame:
    robot = FakeRobot(n_blobs=0, seed=0)
    f = robot.observe()
    assert f.image.shape == shape
    return f


def _square(v0: int, u0: int, size: int = 40) -> np.ndarray:
    m = np.zeros((240, 320), bool)
    m[v0 : v0 + size, u0 : u0 + size] = True
    return m


SCRIPTED = dataclasses.replace(
    FAKE_CONFIG,
    termination=TerminationConfig(n_compare=1, explore_unexplained=False),
    masks=dataclasses.replace(FAKE_CONFIG.masks, smooth_radius_px=0),
    roi_margin_px=None,  # the scripts are whole frames
    # The scripted masks are not the frames' objects: no snapping to the frames' edges.
    edge_snap=dataclasses.replace(FAKE_CONFIG.edge_snap, enabled=False),
)


def test_flow_above_the_uncertainty_bound_is_not_clustered() -> None:
    seen: list[np.ndarray | None] = []

    class Recording(_Scripted):
        def segment(self, before, after, flow, *, valid=None, roi=None) -> MotionSegmentation:  # type: ignore[no-untyped-def]
            seen.append(valid)
            return super().segment(before, after, flow, valid=valid, roi=roi)

    a = _square(80, 120)
    # rho is 0 or 5: a bound of 2 drops the ring; scaled by 3 (a backend in other units)
    # it keeps it
    for bound, scale in ((2.0, 1.0), (2.0, 3.0), (None, 1.0)):
        seen.clear()
        config = dataclasses.replace(SCRIPTED, max_flow_uncertainty=bound, max_nudges=2)
        flow = _ZeroFlow()
        flow.rho_scale = scale  # type: ignore[attr-defined]  # a backend's rho units
        run_nudgeseg(
            FakeRobot(n_blobs=2, seed=0),
            flow,
            config=config,
            segmenter=Recording(lambda n: lab(a)),
        )
        if bound is None:
            assert all(v is None for v in seen)
            continue
        rho = _ring_rho(1, (240, 320))
        assert len(seen) == 2
        for v in seen:
            assert v is not None
            np.testing.assert_array_equal(v, rho <= bound * scale)
            assert v.all() == (scale == 3.0)


def test_a_step_works_on_the_pile_and_segments_grown_by_the_roi_margin() -> None:
    """The segmenter gets the crop of the frames and of the flow around the pile, and
    what it finds there lands at the crop's place in the whole frame."""
    a = _square(80, 120)  # rows and cols 80:120
    segmenter = _Scripted(lambda n: np.zeros((240, 320), np.uint16))
    robot = FakeRobot(n_blobs=2, seed=0)
    config = dataclasses.replace(SCRIPTED, max_nudges=2, roi_margin_px=10)

    def script(n: int) -> np.ndarray:
        # The crop of the whole-frame script that the segmenter was handed.
        h, w = segmenter.inputs[-1][0].shape
        return lab(a)[50 : 50 + h, 90 : 90 + w]

    segmenter.script = script
    befores: list[np.ndarray] = []
    hooks = LoopHooks(on_step=lambda rec, before, after, flow, labels: befores.append(before.image))
    res = run_nudgeseg(robot, _ZeroFlow(), config=config, segmenter=segmenter, hooks=hooks)
    # The pile is the square 60:180 x 100:220 (hull of the rho ring), a lies inside it.
    for before, flow in segmenter.inputs:
        h, w = before.shape
        assert abs(h - 140) <= 2 and abs(w - 140) <= 2
        assert flow.shape == (h, w, 2)
    np.testing.assert_array_equal(segmenter.inputs[0][0], befores[0][50 : 50 + h, 90 : 90 + w])
    assert (res.hypotheses[0] > 0).sum() == a.sum()
    assert (res.hypotheses[0] > 0)[a].all()
    segmenter = _Scripted(lambda n: lab(a))
    config = dataclasses.replace(config, roi_margin_px=None)
    run_nudgeseg(FakeRobot(n_blobs=2, seed=0), _ZeroFlow(), config=config, segmenter=segmenter)
    assert [before.shape for before, _ in segmenter.inputs] == [(240, 320), (240, 320)]


def test_lost_flow_on_verification_sends_the_loop_back_to_nudging() -> None:
    """A verification push whose flow fails over a solid part of the pile away from the
    segments (a topple) tested nothing: the loop nudges again, unless switched off."""
    a = _square(80, 120)

    def rho(call: int, shape: tuple[int, int]) -> np.ndarray:
        out = _ring_rho(call, shape)
        if call == 4:  # active, first nudge, interactive, then the verification push
            out[130:170, 170:210] = 9.0
        return out

    for resume in (True, False):
        termination = dataclasses.replace(SCRIPTED.termination, resume_on_lost_flow=resume)
        res = run_nudgeseg(
            FakeRobot(n_blobs=2, seed=0),
            _ScriptedFlow(_zero_flow, rho),
            config=dataclasses.replace(SCRIPTED, termination=termination).without(*WITHOUT_BELIEF),
            segmenter=_Scripted(lambda n: lab(a)),
        )
        kinds = [s.kind for s in res.steps]
        assert res.termination == "verified"
        if resume:
            assert kinds == ["active", "interactive", "verification", "interactive", "verification"]
        else:
            assert kinds == ["active", "interactive", "verification"]


def test_when_nothing_is_segmented_the_policy_pushes_into_the_pile_again() -> None:
    res = run_nudgeseg(
        FakeRobot(n_blobs=2, seed=0),
        _ZeroFlow(),
        config=dataclasses.replace(SCRIPTED, max_nudges=3).without(*WITHOUT_BELIEF),
        segmenter=_Scripted(lambda n: np.zeros((240, 320), np.uint16)),
        seed=4,
    )
    assert res.termination == "budget"
    assert res.pile is not None
    for s in res.steps[1:]:
        assert s.reason == "no_segment_pile_retry" and s.label == 0
        # From outside the pile's hull, towards its centroid.
        u, v = np.rint(s.point_px).astype(int)
        assert not res.pile.hull[v, u]
        to_centre = res.pile.pile_centroid - s.point_px
        assert s.direction_px @ to_centre / np.linalg.norm(to_centre) > 0.999


def test_without_propagation_the_previous_masks_are_not_warped() -> None:
    """Every nudge's flow moves everything 10 px right; the one segment seen in the first
    nudge follows it only if the hypothesis is propagated."""

    def shift(call: int, shape: tuple[int, int]) -> np.ndarray:
        f = np.zeros((*shape, 2), np.float32)
        if call > 1:
            f[..., 0] = 10.0
        return f

    a = _square(80, 120)
    moved = {}
    for propagation in (True, False):
        res = run_nudgeseg(
            FakeRobot(n_blobs=2, seed=0),
            _ScriptedFlow(shift, _ring_rho),
            config=dataclasses.replace(SCRIPTED, max_nudges=2, propagation=propagation),
            segmenter=_Scripted(lambda n: lab(a) if n == 1 else np.zeros((240, 320), np.uint16)),
        )
        h0, h1 = res.hypotheses
        moved[propagation] = np.nonzero(h1)[1].mean() - np.nonzero(h0)[1].mean()
    assert moved[True] == pytest.approx(10.0, abs=0.5)
    assert moved[False] == pytest.approx(0.0, abs=0.5)


def test_the_random_policy_drives_the_loop_reproducibly() -> None:
    a, b = _square(80, 120), _square(130, 170)
    config = dataclasses.replace(
        SCRIPTED, policy=dataclasses.replace(SCRIPTED.policy, kind="random"), verification=False
    )
    points = []
    for seed in (0, 0, 1):
        res = run_nudgeseg(
            FakeRobot(n_blobs=2, seed=0),
            _ZeroFlow(),
            config=config,
            segmenter=_Scripted(lambda n: lab(a, b)),
            seed=seed,
        )
        assert [s.reason for s in res.steps[1:]] == ["random"]
        points.append(res.steps[1].point_px)
    np.testing.assert_array_equal(points[0], points[1])
    assert not np.allclose(points[0], points[2])


def test_a_policy_passed_in_chooses_the_interactive_nudges() -> None:
    from nudgeseg.perception.policy import NudgeDecision, Policy, PolicyView

    views: list[PolicyView] = []

    class Leftwards:
        name = "leftwards"

        def choose(self, view: PolicyView, rng: np.random.Generator) -> NudgeDecision:
            views.append(view)
            return NudgeDecision(
                label=0,
                kappa=float("nan"),
                point_px=np.array([230.0, 120.0]),
                direction_px=np.array([-1.0, 0.0]),
                reason="leftwards",
                distance_m=0.004,
            )

    assert isinstance(Leftwards(), Policy)
    a = _square(80, 120)
    res = run_nudgeseg(
        FakeRobot(n_blobs=2, seed=0),
        _ZeroFlow(),
        config=dataclasses.replace(SCRIPTED, max_nudges=3, verification=False),
        segmenter=_Scripted(lambda n: lab(a)),
        policy=Leftwards(),
    )
    assert [s.reason for s in res.steps[1:]] == ["leftwards"]
    assert res.steps[1].distance_m == 0.004
    assert views[0].step == 1 and views[0].labels.shape == (240, 320)
    assert views[0].pile is res.pile


def test_the_default_segmenter_and_policy_satisfy_their_protocols() -> None:
    from nudgeseg.perception.policy import POLICIES, Policy, make_policy

    assert isinstance(DBSCANSegmenter(), MotionSegmenter)
    for kind in POLICIES:
        policy = make_policy(PolicyConfig(kind=kind))
        assert isinstance(policy, Policy) and policy.name == kind


def test_paper_switches_off_every_addition_and_only_those() -> None:
    from nudgeseg.perception.loop import ADDITIONS

    def get(cfg: object, path: str) -> object:
        for part in path.split("."):
            cfg = getattr(cfg, part)
        return cfg

    default, paper = NudgeSegConfig(), NudgeSegConfig.paper()
    for a in ADDITIONS.values():
        assert get(paper, a.field) == a.off, a.name
        assert get(default, a.field) != a.off, a.name
        alone = default.without(a.name)
        assert get(alone, a.field) == a.off
        assert (
            dataclasses.replace(
                alone, **{a.field.split(".")[0]: get(default, a.field.split(".")[0])}
            )
            == default
        )
    # Everything the paper leaves to the user keeps its tuned value.
    assert paper.cluster.tau_d == default.cluster.tau_d and paper.masks.tau_h == default.masks.tau_h
    assert paper.max_nudges == default.max_nudges
    with pytest.raises(ValueError, match="'no-such-step'"):
        default.without("no-such-step")


def test_with_the_belief_confirmed_segments_get_no_verification_push() -> None:
    """Two separate squares, revealed by the first nudge and moved as one body each by the
    next (the pushed one, and the other seen apart from every neighbour: it has none):
    both are confirmed, the policy has nothing left to learn and the run is verified
    without a verification push. As printed, each gets its verification push."""
    a, b = _square(80, 110), _square(80, 190)
    for without, kinds in (
        ((), ["active", "interactive"]),
        (WITHOUT_BELIEF, ["active", "interactive", "verification", "verification"]),
    ):
        res = run_nudgeseg(
            FakeRobot(n_blobs=2, seed=0),
            _ZeroFlow(),
            config=SCRIPTED.without(*without),
            segmenter=_Scripted(lambda n: lab(a, b)),
        )
        assert [s.kind for s in res.steps] == kinds
        assert res.termination == "verified"
        assert mean_iou(res.labels, lab(a, b)) == 1.0


def test_a_verification_push_that_moved_nothing_is_made_again() -> None:
    """Two squares revealed by the first nudge; no later push shows any motion, so no
    verification push confirms its segment. With verify_attempts=2 each segment gets a
    second push: longer after contact without motion, from the other side after a push
    that touched nothing. As printed (1), one push each."""
    a, b = _square(80, 110), _square(80, 190)

    def run(attempts: int) -> NudgeSegResult:
        termination = dataclasses.replace(SCRIPTED.termination, verify_attempts=attempts)
        return run_nudgeseg(
            FakeRobot(n_blobs=2, seed=0),
            _ZeroFlow(),
            config=dataclasses.replace(SCRIPTED, termination=termination),
            segmenter=_Scripted(lambda n: lab(a, b) if n == 1 else np.zeros((240, 320), np.uint16)),
        )

    once = [s for s in run(1).steps if s.kind == "verification"]
    assert [s.label for s in once] == [1, 2]
    twice = [s for s in run(2).steps if s.kind == "verification"]
    assert [s.label for s in twice] == [1, 1, 2, 2]
    first, again = twice[0], twice[1]
    assert first.contact and again.distance_m > first.distance_m  # touched, nothing seen
    missed, other_side = twice[2], twice[3]
    assert not missed.contact and other_side.distance_m == missed.distance_m
    assert missed.direction_px @ other_side.direction_px < -0.9
    with pytest.raises(ValueError, match="verify_attempts"):
        TerminationConfig(verify_attempts=0)


def test_a_verification_push_comes_from_a_side_no_earlier_push_met_its_segment_from() -> None:
    """Two touching blobs segmented as one (the scripted segmenter returns their union).
    The policy pushes it from the left and it moves as one. As printed, verification
    pushes from the hull vertex farthest from the centre, here again on the left: the
    same test. With verify_new_side_px it comes from the right, and still touches it."""

    def run(side: float | None) -> NudgeSegResult:
        robot = FakeRobot(n_blobs=2, seed=0)
        termination = dataclasses.replace(SCRIPTED.termination, verify_new_side_px=side)
        config = dataclasses.replace(SCRIPTED, termination=termination, max_nudges=4)
        return run_nudgeseg(
            robot,
            _ZeroFlow(),
            config=config.without(*WITHOUT_BELIEF),
            segmenter=_Scripted(lambda n: lab(robot.labels() > 0)),
        )

    for side, same_side in ((None, True), (30.0, False)):
        steps = run(side).steps
        assert [s.kind for s in steps] == ["active", "interactive", "verification"]
        pushed, verified = steps[1], steps[2]
        assert pushed.contact and verified.contact and pushed.label == verified.label == 1
        alignment = float(pushed.direction_px @ verified.direction_px)
        assert alignment > 0.5 if same_side else alignment < -0.9
    with pytest.raises(ValueError, match="verify_new_side_px"):
        TerminationConfig(verify_new_side_px=-1.0)


def test_the_final_labels_join_a_convex_whole_with_join_solidity() -> None:
    """The scripted segmenter cuts one can into its lid and its label every nudge; no
    nudge shows them moving apart. The final hypothesis keeps the two segments by
    default and joins them with masks.join_solidity; the run's own hypotheses (and so
    its nudges) are the same either way."""
    yy, xx = np.mgrid[0:240, 0:320]
    lid = ((yy - 110) / 30.0) ** 2 + ((xx - 130) / 15.0) ** 2 <= 1
    label = np.zeros((240, 320), bool)
    label[80:141, 130:220] = True
    label &= ~lid
    runs = [
        run_nudgeseg(
            FakeRobot(n_blobs=2, seed=0),
            _ZeroFlow(),
            config=dataclasses.replace(
                SCRIPTED,
                masks=dataclasses.replace(SCRIPTED.masks, join_solidity=join),
                max_nudges=4,
            ),
            segmenter=_Scripted(lambda n: lab(lid, label)),
        )
        for join in (None, 0.85)
    ]
    assert mean_iou(runs[0].labels, lab(lid, label)) == 1.0
    assert mean_iou(runs[1].labels, lab(lid | label)) == 1.0
    assert [s.point_px.tolist() for s in runs[0].steps] == [
        s.point_px.tolist() for s in runs[1].steps
    ]


def test_a_raised_part_of_the_pile_that_never_moves_is_pushed_from_three_sides() -> None:
    """The camera move shows something raised inside the pile (parallax); no push makes
    it move (the segmenter sees nothing). The exploring policy pushes it three times,
    each from another side, then counts it as explained and falls back to the pile."""

    def flow(call: int, shape: tuple[int, int]) -> np.ndarray:
        out = np.zeros((*shape, 2), np.float32)
        if call == 1:  # the camera move: 3 px of parallax over a square in the pile
            out[100:150, 140:190] = (3.0, 0.0)
        return out

    res = run_nudgeseg(
        FakeRobot(n_blobs=2, seed=0),
        _ScriptedFlow(flow, _ring_rho),
        config=dataclasses.replace(SCRIPTED, max_nudges=5),
        segmenter=_Scripted(lambda n: np.zeros((240, 320), np.uint16)),
        seed=0,
    )
    reasons = [s.reason for s in res.steps]
    assert reasons == ["first_nudge", *["explore_unmoved"] * 3, "no_segment_pile_retry"]
    d = np.array([s.direction_px for s in res.steps[1:4]])
    assert d[0] @ d[1] < 0  # the second push comes from the opposite side
    assert max(d[2] @ d[0], d[2] @ d[1]) < 0.9  # the third from yet another
    for s in res.steps[1:4]:  # each starts outside the square and crosses it
        ahead = s.point_px + np.arange(1, 80)[:, None] * s.direction_px
        assert (
            (ahead[:, 0] > 140) & (ahead[:, 0] < 190) & (ahead[:, 1] > 100) & (ahead[:, 1] < 150)
        ).any()
    assert res.termination == "budget"


def test_the_belief_hook_sees_every_step_after_the_pile_was_found() -> None:
    seen: list[tuple[int, frozenset[int], int]] = []

    def on_belief(record, belief, unexplored) -> None:  # type: ignore[no-untyped-def]
        assert all(m.dtype == bool and m.shape == belief.moved.shape for m in unexplored)
        seen.append((record.index, belief.confirmed(), len(unexplored)))

    res = run_nudgeseg(
        FakeRobot(n_blobs=3, seed=0),
        _flow(),
        config=FAKE_CONFIG,
        hooks=LoopHooks(on_belief=on_belief),
    )
    assert [i for i, _, _ in seen] == list(range(res.n_nudges))
    assert seen[-1][1], "a verified run ends with confirmed segments"


def test_push_height_leaves_a_robot_without_the_keyword_pushing_from_the_table() -> None:
    # FakeRobot.nudge takes no support_height_m (a robot written against the paper's
    # interface): with the option on, the loop must never pass it, and runs as without.
    on = dataclasses.replace(FAKE_CONFIG, support=SupportConfig(enabled=True))
    res = run_nudgeseg(FakeRobot(n_blobs=3, seed=0), _flow(), config=on, seed=0)
    ref = run_nudgeseg(FakeRobot(n_blobs=3, seed=0), _flow(), config=FAKE_CONFIG, seed=0)
    assert all(s.support_m == 0.0 for s in res.steps)
    assert np.array_equal(res.labels, ref.labels) and res.n_nudges == ref.n_nudges


def test_with_the_change_window_a_step_solves_the_flow_where_the_frames_changed() -> None:
    """change_margin_px: the segmenter is told the window where the frames differ, the
    flow is zero outside it, and the run still segments the blobs."""
    seen: list[tuple[tuple[int, int], object, np.ndarray]] = []

    class Recording(DBSCANSegmenter):
        def segment(self, before, after, flow, *, valid=None, roi=None) -> MotionSegmentation:  # type: ignore[no-untyped-def]
            seen.append((before.shape, roi, flow))
            return super().segment(before, after, flow, valid=valid, roi=roi)

    config = dataclasses.replace(FAKE_CONFIG, change_margin_px=16)
    segmenter = Recording(config.cluster, min_area_px=config.min_object_area_px)
    res = run_nudgeseg(FakeRobot(n_blobs=3, seed=0), _flow(), config=config, segmenter=segmenter)
    windows = [(shape, roi, flow) for shape, roi, flow in seen if roi is not None]
    assert len(windows) >= len(seen) // 2 >= 1
    for shape, roi, flow in windows:
        rows, cols = roi  # type: ignore[misc]
        assert (rows.stop - rows.start) * (cols.stop - cols.start) < 0.7 * shape[0] * shape[1]
        outside = np.ones(shape, bool)
        outside[roi] = False  # type: ignore[index]
        assert not flow[outside].any()
        assert flow[roi].any()  # type: ignore[index]
    assert len(np.unique(res.labels[res.labels > 0])) >= 2


def test_the_motion_hook_gets_every_nudges_segmenter_inputs_and_they_replay_exactly() -> None:
    robot = FakeRobot(n_blobs=3, seed=0)
    calls: list[tuple] = []

    def on_motion(before, after, box, flow, valid, motion) -> None:  # type: ignore[no-untyped-def]
        calls.append((before.image[box].copy(), after.image[box].copy(), flow, valid, motion))
        assert after.index > before.index
        assert flow.shape[:2] == motion.labels.shape == before.image[box].shape

    res = run_nudgeseg(
        robot, _flow(), config=FAKE_CONFIG, seed=0, hooks=LoopHooks(on_motion=on_motion)
    )
    assert len(calls) == res.n_nudges
    replay = DBSCANSegmenter(FAKE_CONFIG.cluster, min_area_px=FAKE_CONFIG.min_object_area_px)
    for before, after, flow, valid, motion in calls:
        again = replay.segment(before, after, flow, valid=valid)
        np.testing.assert_array_equal(again.labels, motion.labels)
    assert any(m.labels.any() for *_, m in calls)


class _MovingScripted(_Scripted):
    """:class:`_Scripted` whose clusters moved 3 px to the right (their object motion)."""

    def segment(self, before, after, flow, *, valid=None, roi=None) -> MotionSegmentation:  # type: ignore[no-untyped-def]
        out = super().segment(before, after, flow, valid=valid, roi=roi)
        residual = np.zeros_like(flow)
        residual[out.labels > 0] = (3.0, 0.0)
        return dataclasses.replace(out, residual_flow=residual)


def test_a_confirmed_segment_that_merging_made_is_verified_anyway() -> None:
    """Two squares are revealed 5 px apart, then grow to touch and move as one body:
    merging by motion joins them, and the next push moves the joined segment as one,
    which confirms it. With verify-merged the confirmed, merged segment still gets its
    verification push; without it, verification skips it."""
    a, b = _square(80, 110, size=38), _square(80, 153, size=37)
    b_touching = _square(80, 148, size=42)

    def script(n: int) -> np.ndarray:
        if n == 1:
            return lab(a, b)
        if n == 2:
            return lab(a, b_touching)
        return lab(a | b_touching)

    def run(*without: str) -> NudgeSegResult:
        return run_nudgeseg(
            FakeRobot(n_blobs=2, seed=0),
            _ZeroFlow(),
            config=SCRIPTED.without(*without),
            segmenter=_MovingScripted(script),
        )

    on, off = run(), run("verify-merged")
    assert [len(np.unique(h)) - 1 for h in on.hypotheses[:3]] == [2, 1, 1]
    verified_on = [s for s in on.steps if s.kind == "verification"]
    verified_off = [s for s in off.steps if s.kind == "verification"]
    assert len(verified_on) == len(verified_off) + 1
    assert verified_on[-1].label == 1 and verified_off == []
    assert on.termination == off.termination == "verified"
    assert mean_iou(on.labels, lab(a | b_touching)) > 0.99
