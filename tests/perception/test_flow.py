"""Flow backends and input checks, on synthetic images with known motion."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from images import texture, translated

from nudgeseg.geometry import CameraIntrinsics
from nudgeseg.perception.checks import (
    check_flow,
    check_image,
    check_labels,
    check_map,
    check_mask,
    check_same_shape,
)
from nudgeseg.perception.flow import (
    FLOW_BACKENDS,
    DISConfig,
    DISFlow,
    FlowEstimator,
    FlowResult,
    OracleFlow,
    changed_box,
    estimate_crop,
    estimate_where_changed,
    flow_magnitude,
    forward_backward_error,
    make_flow_estimator,
    rho_scale,
    warp_by_flow,
)
from nudgeseg.robot.interface import Frame

H, W = 240, 320


def moving_disc(seed: int = 0, shift: tuple[int, int] = (6, 2), radius: int = 40):
    """Textured disc on a textured table, translated by ``shift``; returns a, b, disc mask."""
    rng = np.random.default_rng(seed)
    bg = texture(rng, (H, W))
    obj = texture(rng, (H, W))
    yy, xx = np.mgrid[0:H, 0:W]
    c = (W / 2, H / 2)
    in_a = (xx - c[0]) ** 2 + (yy - c[1]) ** 2 < radius**2
    in_b = (xx - c[0] - shift[0]) ** 2 + (yy - c[1] - shift[1]) ** 2 < radius**2
    a = np.where(in_a, obj, bg)
    b = np.where(in_b, np.roll(obj, shift[::-1], axis=(0, 1)), bg)
    return a.astype(np.uint8), b.astype(np.uint8), in_a


def frame(img: np.ndarray, index: int) -> Frame:
    intr = CameraIntrinsics.from_fov(img.shape[1], img.shape[0], 60.0)
    return Frame(image=img, intrinsics=intr, pose=np.eye(4), index=index)


@pytest.mark.parametrize("preset", ["ultrafast", "fast", "medium"])
def test_dis_recovers_subpixel_translation_in_interior(preset: str) -> None:
    rng = np.random.default_rng(1)
    a = texture(rng, (H, W))
    b = translated(a, 3.3, -2.7)
    res = DISFlow(DISConfig(preset=preset)).estimate_images(a, b)
    assert res.flow.shape == (H, W, 2) and res.flow.dtype == np.float32
    err = np.linalg.norm(res.flow - np.float32([3.3, -2.7]), axis=2)[16:-16, 16:-16]
    assert err.mean() < 0.5
    assert np.percentile(err, 95) < 0.5


def test_dis_zero_motion_gives_zero_flow_and_low_rho() -> None:
    a = texture(np.random.default_rng(2), (H, W))
    res = DISFlow().estimate_images(a, a.copy())
    assert np.abs(res.flow).max() < 0.05
    assert res.uncertainty.max() < 0.1


def test_rho_is_high_on_occlusion_boundary_and_low_on_background() -> None:
    a, b, disc = moving_disc()
    res = DISFlow(DISConfig(uncertainty="forward_backward")).estimate_images(a, b)
    rho = res.uncertainty
    assert rho.dtype == np.float32 and rho.shape == (H, W) and rho.min() >= 0
    ring = cv2.dilate(disc.view(np.uint8), np.ones((7, 7), np.uint8)) > cv2.erode(
        disc.view(np.uint8), np.ones((7, 7), np.uint8)
    )
    far = ~(cv2.dilate(disc.view(np.uint8), np.ones((41, 41), np.uint8)).astype(bool))
    far[:16], far[-16:], far[:, :16], far[:, -16:] = False, False, False, False
    assert np.median(rho[ring]) > 5 * np.median(rho[far])
    assert np.median(rho[ring]) > 0.5


def test_photometric_and_no_uncertainty_modes() -> None:
    a, b, _ = moving_disc()
    photometric = DISFlow(DISConfig(uncertainty="photometric")).estimate_images(a, b)
    none = DISFlow(DISConfig(uncertainty="none")).estimate_images(a, b)
    assert photometric.uncertainty.min() >= 0 and photometric.uncertainty.max() > 0
    assert not none.uncertainty.any()
    np.testing.assert_array_equal(photometric.flow, none.flow)


def test_forward_backward_error_is_zero_for_consistent_pair() -> None:
    fwd = np.zeros((H, W, 2), np.float32)
    fwd[..., 0] = 2.5
    bwd = -fwd
    assert forward_backward_error(fwd, bwd)[:, : W - 4].max() < 1e-5
    assert forward_backward_error(fwd, np.zeros_like(fwd)).min() == pytest.approx(2.5)


def test_warp_by_flow_undoes_translation() -> None:
    a = texture(np.random.default_rng(3), (H, W))
    b = np.roll(a, (2, 5), axis=(0, 1))  # content moves by (dx, dy) = (5, 2)
    flow = np.zeros((H, W, 2), np.float32)
    flow[...] = (5, 2)
    back = warp_by_flow(b, flow)
    np.testing.assert_array_equal(back[:-2, :-5], a[:-2, :-5])


def test_dis_estimate_takes_frames_and_is_a_flow_estimator() -> None:
    a, b, _ = moving_disc()
    dis = DISFlow()
    assert isinstance(dis, FlowEstimator) and dis.name == "dis"
    res = dis.estimate(frame(a, 0), frame(b, 1))
    np.testing.assert_array_equal(res.flow, dis.estimate_images(a, b).flow)


def test_oracle_flow_calls_lookup_with_indices_and_flags_invalid() -> None:
    calls = []
    gt = np.full((H, W, 2), 3.0, np.float32)
    valid = np.ones((H, W), bool)
    valid[:, :10] = False

    def lookup(i: int, j: int):
        calls.append((i, j))
        return gt, valid

    oracle = OracleFlow(lookup, invalid_uncertainty=50.0)
    assert isinstance(oracle, FlowEstimator) and oracle.name == "oracle"
    img = np.zeros((H, W), np.uint8)
    res = oracle.estimate(frame(img, 4), frame(img, 7))
    assert calls == [(4, 7)]
    assert isinstance(res, FlowResult)
    # The flow is passed through (invalid pixels keep their true motion); rho flags them.
    assert np.all(res.flow == 3.0)
    assert np.all(res.uncertainty[:, :10] == 50.0) and np.all(res.uncertainty[:, 10:] == 0.0)
    # (constant flow: no motion boundary, so valid pixels have rho 0)


def test_oracle_rho_marks_both_sides_of_a_motion_boundary() -> None:
    # A square moving 3 px right over a static background: rho is the motion difference
    # within edge_radius_px of the square's edge, on both sides, and zero elsewhere.
    gt = np.zeros((H, W, 2), np.float32)
    gt[20:40, 30:50, 0] = 3.0
    valid = np.ones((H, W), bool)
    img = np.zeros((H, W), np.uint8)
    res = OracleFlow(lambda i, j: (gt, valid), edge_radius_px=4).estimate(
        frame(img, 0), frame(img, 1)
    )
    rho = res.uncertainty
    assert rho[30, 27] == pytest.approx(3.0) and rho[30, 32] == pytest.approx(3.0)  # left edge
    assert rho[30, 47] == pytest.approx(3.0) and rho[30, 52] == pytest.approx(3.0)  # right edge
    assert rho[30, 40] == 0.0 and rho[30, 20] == 0.0 and rho[5, 5] == 0.0
    plain = OracleFlow(lambda i, j: (gt, valid), edge_radius_px=0).estimate(
        frame(img, 0), frame(img, 1)
    )
    assert not plain.uncertainty.any()
    with pytest.raises(ValueError, match="edge_radius_px"):
        OracleFlow(lambda i, j: (gt, valid), edge_radius_px=-1)


def test_oracle_rho_stays_low_on_a_turning_surface() -> None:
    # A disc turning about its centre by 0.4 rad: its true flow changes by ~0.4 px per
    # pixel, 8 px at its rim, but has no step anywhere inside it. rho must stay below the
    # method's 2 px bound inside and mark the rim, where the disc meets the still table.
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float32)
    cy, cx, r = 30.0, 40.0, 20.0
    disc = (yy - cy) ** 2 + (xx - cx) ** 2 < r**2
    gt = np.zeros((H, W, 2), np.float32)
    gt[..., 0] = np.where(disc, -0.4 * (yy - cy), 0.0)
    gt[..., 1] = np.where(disc, 0.4 * (xx - cx), 0.0)
    img = np.zeros((H, W), np.uint8)
    rho = (
        OracleFlow(lambda i, j: (gt, np.ones((H, W), bool)))
        .estimate(frame(img, 0), frame(img, 1))
        .uncertainty
    )
    inner = (yy - cy) ** 2 + (xx - cx) ** 2 < (r - 3) ** 2
    assert rho[inner].max() < 1.0
    assert rho[int(cy), int(cx + r - 1)] > 5.0 and rho[int(cy), int(cx + r + 1)] > 5.0


def test_registry() -> None:
    assert set(FLOW_BACKENDS) >= {"dis", "oracle"}
    dis = make_flow_estimator("dis", preset="fast")
    assert isinstance(dis, DISFlow) and dis.config.preset == "fast"
    with pytest.raises(ValueError, match="lookup"):
        make_flow_estimator("oracle")
    oracle = make_flow_estimator("oracle", lookup=lambda i, j: (None, None))
    assert isinstance(oracle, OracleFlow)
    assert "pwc" in FLOW_BACKENDS and "learned" in FLOW_BACKENDS
    with pytest.raises(ValueError, match="unknown flow backend"):
        make_flow_estimator("raft")


def test_rho_scale_defaults_to_one_and_is_checked() -> None:
    from nudgeseg.eval.trial import NoisyFlow

    dis = DISFlow()
    assert rho_scale(dis) == 1.0
    dis.rho_scale = 3.0  # type: ignore[attr-defined]
    assert rho_scale(dis) == 3.0
    # the Table III wrapper keeps its base's units
    assert rho_scale(NoisyFlow(dis, eps_magnitude_pct=5, eps_angle_deg=0, seed=0)) == 3.0
    dis.rho_scale = 0.0  # type: ignore[attr-defined]
    with pytest.raises(ValueError, match="rho_scale"):
        rho_scale(dis)


def test_dis_config_rejects_bad_values() -> None:
    with pytest.raises(ValueError, match="preset"):
        DISConfig(preset="slow")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="rho_blur_sigma"):
        DISConfig(rho_blur_sigma=-1.0)
    with pytest.raises(ValueError, match="crop_finest_scale must be >= 0 or None, got -1"):
        DISConfig(crop_finest_scale=-1)
    with pytest.raises(ValueError, match="crop_gradient_iterations must be >= 1 or None, got 0"):
        DISConfig(crop_gradient_iterations=0)
    with pytest.raises(ValueError, match="window_coarse_scale must be >= 0, got -1"):
        DISConfig(window_coarse_scale=-1)


def test_dis_rejects_bad_images() -> None:
    a = np.zeros((H, W), np.uint8)
    with pytest.raises(ValueError, match="reference_image.*uint8"):
        DISFlow().estimate_images(a.astype(np.float32), a)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="moving_image.*shape"):
        DISFlow().estimate_images(a, a[:-1])
    with pytest.raises(ValueError, match="reference_image.*non-empty"):
        DISFlow().estimate_images(a[:0], a[:0])
    with pytest.raises(ValueError, match="reference_image.*2-D"):
        DISFlow().estimate_images(np.zeros((H, W, 3), np.uint8), a)


def test_checks_name_argument_and_value() -> None:
    flow = np.zeros((4, 5, 2), np.float32)
    flow[0, 0, 0] = np.nan
    flow[1, 1, 1] = np.inf
    with pytest.raises(ValueError, match="my_flow has 2 non-finite"):
        check_flow("my_flow", flow)
    with pytest.raises(ValueError, match=r"my_flow must have shape \(H, W, 2\), got \(4, 5, 3\)"):
        check_flow("my_flow", np.zeros((4, 5, 3)))
    with pytest.raises(ValueError, match=r"my_flow must have spatial shape \(3, 5\)"):
        check_flow("my_flow", np.zeros((4, 5, 2)), shape=(3, 5))
    with pytest.raises(ValueError, match="my_flow must be a"):
        check_flow("my_flow", [[0.0, 0.0]])
    assert check_flow("f", np.zeros((2, 2, 2), np.float64)).dtype == np.float32
    with pytest.raises(ValueError, match="img.*uint8.*float64"):
        check_image("img", np.zeros((3, 3)))
    with pytest.raises(ValueError, match="labels has negative"):
        check_labels("labels", np.full((3, 3), -1, np.int32))
    assert check_labels("labels", np.ones((3, 3), np.int64)).dtype == np.uint16
    with pytest.raises(ValueError, match="valid must have dtype bool"):
        check_mask("valid", np.ones((3, 3), np.uint8))
    with pytest.raises(ValueError, match="rho has 1 non-finite"):
        check_map("rho", np.array([[0.0, np.nan]]))
    with pytest.raises(ValueError, match=r"a \(3, 3\), b \(3, 4\)"):
        check_same_shape(a=np.zeros((3, 3)), b=np.zeros((3, 4, 2)))
    assert check_same_shape(a=np.zeros((3, 4)), b=np.zeros((3, 4, 2))) == (3, 4)


def test_the_flow_of_a_crop_is_computed_on_the_crop_only() -> None:
    """The image backends run on the crop (their flow is the crop's own); an estimator
    without ``estimate_crop`` is cropped after a full-frame call."""
    a, b, disc = moving_disc(shift=(5, 2))
    box = (slice(40, 200), slice(60, 260))
    dis = DISFlow()
    crop = estimate_crop(dis, frame(a, 0), frame(b, 1), box)
    # A crop is solved down to crop_finest_scale (0), the whole frame to finest_scale (1).
    fine = DISFlow(DISConfig(finest_scale=0))
    own = fine.estimate_images(np.ascontiguousarray(a[box]), np.ascontiguousarray(b[box]))
    assert crop.flow.shape == (160, 200, 2) and crop.uncertainty.shape == (160, 200)
    # (equal up to DIS's multi-threaded summation order)
    np.testing.assert_allclose(crop.flow, own.flow, atol=1e-4)
    np.testing.assert_allclose(crop.uncertainty, own.uncertainty, atol=1e-3)
    coarse = dis.estimate_images(np.ascontiguousarray(a[box]), np.ascontiguousarray(b[box]))
    assert np.abs(crop.flow - coarse.flow).max() > 1e-3
    same = DISFlow(DISConfig(crop_finest_scale=None))
    np.testing.assert_allclose(
        estimate_crop(same, frame(a, 0), frame(b, 1), box).flow, coarse.flow, atol=1e-4
    )
    # With no box (the roi addition off) the whole frame goes through the crop path.
    np.testing.assert_allclose(
        estimate_crop(dis, frame(a, 0), frame(b, 1), None).flow,
        fine.estimate_images(a, b).flow,
        atol=1e-4,
    )
    inner = disc[box] & (cv2.erode(disc[box].astype(np.uint8), np.ones((15, 15))) > 0)
    np.testing.assert_allclose(np.median(crop.flow[inner], axis=0), (5, 2), atol=0.3)
    # More gradient-descent iterations change the crop's flow only, and still find the
    # motion; the whole frame keeps the preset's.
    longer = DISFlow(DISConfig(crop_gradient_iterations=40))
    crop40 = estimate_crop(longer, frame(a, 0), frame(b, 1), box)
    assert np.abs(crop40.flow - crop.flow).max() > 1e-3
    np.testing.assert_allclose(np.median(crop40.flow[inner], axis=0), (5, 2), atol=0.3)
    np.testing.assert_allclose(
        longer.estimate(frame(a, 0), frame(b, 1)).flow,
        dis.estimate(frame(a, 0), frame(b, 1)).flow,
        atol=1e-4,
    )

    class FullOnly:
        name = "full-only"

        def estimate(self, reference: Frame, moving: Frame) -> FlowResult:
            return dis.estimate(reference, moving)

    full = dis.estimate(frame(a, 0), frame(b, 1))
    cropped = estimate_crop(FullOnly(), frame(a, 0), frame(b, 1), box)
    np.testing.assert_allclose(cropped.flow, full.flow[box], atol=1e-4)
    np.testing.assert_allclose(cropped.uncertainty, full.uncertainty[box], atol=1e-4)
    whole = estimate_crop(FullOnly(), frame(a, 0), frame(b, 1), None)
    assert whole.flow.shape == (H, W, 2)


def test_the_forward_backward_error_does_not_depend_on_where_the_flows_lie() -> None:
    """The same flows at other addresses give the same rho to the last bit (a trial run
    after other trials in one process must not part ways with the same trial run first).
    cv2.magnitude on the strided components changed with the buffers' 16-byte offsets."""
    rng = np.random.default_rng(1)
    h, w = 443, 666
    fw = rng.normal(0.0, 3.0, (h, w, 2)).astype(np.float32)
    bw = rng.normal(0.0, 3.0, (h, w, 2)).astype(np.float32)

    def at_offset(a: np.ndarray, offset: int) -> np.ndarray:
        buf = np.empty(a.nbytes + 128, np.uint8)
        start = (-buf.ctypes.data) % 64 + offset
        out = np.ndarray(a.shape, a.dtype, buffer=buf, offset=start)
        out[...] = a
        return out

    ref = forward_backward_error(fw, bw)
    for offset in range(0, 64, 4):
        got = forward_backward_error(at_offset(fw, offset), at_offset(bw, offset))
        np.testing.assert_array_equal(got, ref)
    np.testing.assert_allclose(flow_magnitude(fw), np.hypot(fw[..., 0], fw[..., 1]), rtol=1e-6)


def test_the_changed_box_holds_what_moved_and_not_the_sensor_noise() -> None:
    """The box of the pixels where two frames differ spans the moved disc where it was
    and where it went, grown by the margin; sensor noise alone changes nothing."""
    a, b, disc = moving_disc(shift=(5, 2), radius=25)
    rows, cols = changed_box(a, b, margin_px=10)  # type: ignore[misc]
    vs, us = np.nonzero(disc)
    # The disc at its start and 5 px right, 2 px down; the blur spreads the change by a
    # pixel or two either way.
    assert vs.min() - 13 <= rows.start <= vs.min() - 8
    assert vs.max() + 2 + 9 <= rows.stop <= vs.max() + 2 + 14
    assert us.min() - 13 <= cols.start <= us.min() - 8
    assert us.max() + 5 + 9 <= cols.stop <= us.max() + 5 + 14
    noisy = np.clip(a + np.random.default_rng(1).normal(0, 1.5, a.shape), 0, 255).astype(np.uint8)
    assert changed_box(a, noisy, margin_px=10) is None
    assert changed_box(a, a.copy(), margin_px=10) is None
    assert changed_box(a, b, margin_px=1000) == (slice(0, H), slice(0, W))
    with pytest.raises(ValueError, match="moving"):
        changed_box(a, b[:-1], margin_px=10)


def test_the_flow_is_solved_only_where_the_frames_changed() -> None:
    """Inside the changed window the flow is the estimator's own on that window (the
    disc's motion); outside it, where the images are the same, flow and rho are zero.
    The whole crop is solved where most of it changed, or with the margin None."""
    a, b, disc = moving_disc(shift=(5, 2), radius=25)
    fa, fb = frame(a, 0), frame(b, 1)
    dis = DISFlow()
    box = (slice(20, 220), slice(30, 300))
    fr, window = estimate_where_changed(dis, fa, fb, box, margin_px=32)
    assert window is not None and fr.flow.shape == (200, 270, 2)
    rows, cols = window
    assert (rows.stop - rows.start) * (cols.stop - cols.start) < 0.4 * 200 * 270
    outside = np.ones((200, 270), bool)
    outside[window] = False
    assert not fr.flow[outside].any() and not fr.uncertainty[outside].any()
    own = dis.estimate_window(fa, fb, box, window)
    np.testing.assert_allclose(fr.flow[window], own.flow, atol=1e-4)
    np.testing.assert_allclose(fr.uncertainty[window], own.uncertainty, atol=1e-3)
    # An estimator without estimate_window is handed the window as its crop.
    whole = (slice(20 + rows.start, 20 + rows.stop), slice(30 + cols.start, 30 + cols.stop))

    class CropOnly:
        name = "crop-only"

        def estimate(self, reference: Frame, moving: Frame) -> FlowResult:
            return dis.estimate(reference, moving)

        def estimate_crop(self, reference: Frame, moving: Frame, box: tuple) -> FlowResult:
            return dis.estimate_crop(reference, moving, box)

    plain, same = estimate_where_changed(CropOnly(), fa, fb, box, margin_px=32)
    assert same == window
    np.testing.assert_allclose(
        plain.flow[window], estimate_crop(dis, fa, fb, whole).flow, atol=1e-4
    )
    inner = disc[box] & (cv2.erode(disc[box].astype(np.uint8), np.ones((9, 9))) > 0)
    np.testing.assert_allclose(np.median(fr.flow[inner], axis=0), (5, 2), atol=0.3)
    # Off: the crop as estimate_crop solves it.
    off, none = estimate_where_changed(dis, fa, fb, box, margin_px=None)
    assert none is None
    np.testing.assert_allclose(off.flow, estimate_crop(dis, fa, fb, box).flow, atol=1e-4)
    # The whole view moved (a camera that drifted): the whole crop is solved.
    moved = translated(a, 2.0, 1.0)
    drift, none = estimate_where_changed(dis, fa, frame(moved, 1), box, margin_px=32)
    assert none is None
    np.testing.assert_allclose(
        drift.flow, estimate_crop(dis, fa, frame(moved, 1), box).flow, atol=1e-4
    )
    np.testing.assert_allclose(np.median(drift.flow.reshape(-1, 2), axis=0), (2, 1), atol=0.2)
    # Nothing changed: zero flow, no window, no call to the estimator.
    still, none = estimate_where_changed(
        FailingEstimator(), fa, frame(a.copy(), 1), box, margin_px=32
    )
    assert none is None and not still.flow.any() and not still.uncertainty.any()


class FailingEstimator:
    """A flow estimator that must not be called."""

    name = "failing"

    def estimate(self, reference: Frame, moving: Frame) -> FlowResult:
        raise AssertionError("the estimator was called")


def test_dis_on_a_window_starts_from_the_whole_crop_and_keeps_a_motion_the_window_loses() -> None:
    """A disc moved 16 px right and 4 down: DIS on the crop finds it, DIS on the window
    of the change alone (a shallower pyramid, less context) does not; started from a
    coarse pass over the crop, the window's DIS finds it as the crop's does."""
    a, b, disc = moving_disc(shift=(16, 4), radius=30)
    fa, fb = frame(a, 0), frame(b, 1)
    dis = DISFlow(DISConfig(large_motion=False))
    box = (slice(0, H), slice(0, W))
    _, window = estimate_where_changed(dis, fa, fb, box, margin_px=32)
    assert window is not None
    inner = disc & (cv2.erode(disc.astype(np.uint8), np.ones((9, 9))) > 0)
    crop = estimate_crop(dis, fa, fb, box).flow
    np.testing.assert_allclose(np.median(crop[inner], axis=0), (16, 4), atol=0.3)
    alone = np.zeros_like(crop)
    alone[window] = estimate_crop(dis, fa, fb, window).flow
    assert np.linalg.norm(np.median(alone[inner], axis=0) - (16, 4)) > 5.0
    started = np.zeros_like(crop)
    started[window] = dis.estimate_window(fa, fb, box, window).flow
    np.testing.assert_allclose(np.median(started[inner], axis=0), (16, 4), atol=0.3)
