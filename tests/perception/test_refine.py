"""The learned flow, DIS refined by a network (Sec. II-D): inputs, loss, weights, accuracy."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from images import softplus as sp
from images import texture, translated

torch = pytest.importorskip("torch", reason="the learned flow needs torch==2.13.0")


from nudgeseg.perception.flow import (  # noqa: E402
    DISFlow,
    FlowEstimator,
    make_flow_estimator,
    warp_by_flow,
)
from nudgeseg.perception.pwc import WeightsError, save_weights  # noqa: E402
from nudgeseg.perception.refine import (  # noqa: E402
    REFINE_WEIGHTS,
    LearnedFlow,
    RefineConfig,
    build_refine_network,
    load_refine_weights,
    refine_inputs,
    refine_loss,
    refine_uncertainty,
    save_refine_weights,
)

torch.set_num_threads(1)

TINY = RefineConfig(channels=(4, 4, 4))


@pytest.fixture(scope="module")
def shipped() -> LearnedFlow:
    assert REFINE_WEIGHTS.is_file(), f"shipped weights missing at {REFINE_WEIGHTS}"
    return LearnedFlow()


# ----------------------------------------------------------------------------- loss


def test_loss_equals_hand_computed_value() -> None:
    # one pixel of a 1x1 image, two channels: Eq. (7) with alpha = 1 and eps = 1e-3
    flow = torch.tensor([[[[1.0]], [[-2.0]]]])
    target = torch.tensor([[[[1.5]], [[0.0]]]])
    rho = torch.tensor([[[[0.3]], [[-1.0]]]])
    weight = torch.ones(1, 1, 1, 1)
    got = float(refine_loss(flow, rho, target, weight, RefineConfig()))
    want = 0.5 / sp(0.3 + 1e-3) + sp(0.3) + 2.0 / sp(-1.0 + 1e-3) + sp(-1.0)
    assert got == pytest.approx(want, rel=1e-6)
    # a zero-weight pixel changes nothing; the mean is over weighted pixels
    flow2 = torch.cat([flow, torch.full_like(flow, 50.0)], 3)
    target2 = torch.cat([target, torch.zeros_like(target)], 3)
    rho2 = torch.cat([rho, torch.zeros_like(rho)], 3)
    weight2 = torch.tensor([[[[1.0, 0.0]]]])
    assert float(refine_loss(flow2, rho2, target2, weight2)) == pytest.approx(want, rel=1e-6)


def test_uncertainty_is_the_predicted_l1_error() -> None:
    # the loss's minimiser over rho is softplus(rho) = sqrt(|e|): uncertainty = sum |e_c|
    e = torch.tensor([0.25, 4.0])
    rho = torch.log(torch.expm1(e.sqrt())).reshape(1, 2, 1, 1).requires_grad_(True)
    loss = refine_loss(torch.zeros(1, 2, 1, 1), rho, e.reshape(1, 2, 1, 1), torch.ones(1, 1, 1, 1))
    loss.backward()
    assert rho.grad is not None and float(rho.grad.abs().max()) < 2e-3
    assert float(refine_uncertainty(rho.detach())[0, 0, 0]) == pytest.approx(4.25, rel=1e-4)


# ----------------------------------------------------------------------------- inputs, network


def test_inputs_hold_the_warped_frame_the_loop_and_the_out_of_view_flag() -> None:
    a = texture(1, (40, 56))
    b = translated(a, 3.0, 0.0)
    fwd = np.zeros((40, 56, 2), np.float32)
    fwd[..., 0] = 3.0
    bwd = -fwd
    bwd[:, :10, 0] = 0.0  # a backward flow that disagrees on the left
    x = refine_inputs(a, b, fwd, bwd, RefineConfig(loop_scale=2.0, flow_scale=16.0))
    assert x.shape == (8, 40, 56) and x.dtype == np.float32
    # the warped moving frame matches the reference where the flow is right: residual ~0
    assert float(np.abs(x[2][:, 5:-8]).mean()) < 0.05
    # normalised by the pair's mean and std
    assert abs(float(x[0].mean())) < 0.2 and 0.7 < float(x[0].std()) < 1.3
    np.testing.assert_allclose(x[3], 3.0 / 16.0)
    np.testing.assert_allclose(x[4], 0.0)
    # loop f(x) + b(x + f(x)): -3 + 3 = 0 where x + 3 lands in the agreeing part
    np.testing.assert_allclose(x[5][:, 12:], 0.0, atol=1e-6)
    np.testing.assert_allclose(x[5][:, :6], 3.0 / 2.0, atol=1e-6)
    # x + 3 leaves the image in the last 3 columns
    assert np.all(x[7][:, -3:] == 1) and np.all(x[7][:, :-3] == 0)


def test_network_has_declared_shapes_and_starts_as_dis() -> None:
    net = build_refine_network(TINY, seed=0)
    flow = torch.randn(2, 2, 16, 24)
    out = net(torch.zeros(2, 8, 32, 48), flow)
    assert out.shape == (2, 4, 16, 24)
    refined, rho = net.full(out)
    assert refined.shape == (2, 2, 32, 48) and rho.shape == (2, 2, 32, 48)
    # initialised to (almost) the DIS flow itself and rho at the configured prior
    with torch.no_grad():
        out = net(torch.randn(1, 8, 32, 48), flow[:1])
    assert float((out[:, :2] - flow[:1]).abs().mean()) < 0.1 * float(flow.abs().mean())
    assert float(out[:, 2:].mean()) == pytest.approx(TINY.initial_rho, abs=0.2)


def test_full_resolution_rho_reads_its_evidence_pixel_by_pixel() -> None:
    net = build_refine_network(RefineConfig(channels=(4, 4, 4), full_rho=True), seed=0)
    x = torch.randn(1, 8, 32, 48)
    x[:, 7] = (x[:, 7] > 1.0).float()  # the out-of-view flag is 0 or 1
    half = torch.randn(1, 2, 16, 24)
    with torch.no_grad():
        out = net(x, half)
        feats = net.rho_features(out, half, x)
        full = net.full_rho(out, half, x)
        err = net.full_error(out, half, x)
    assert feats.shape == (1, 12, 16, 24) and full.shape == err.shape == (1, 2, 32, 48)
    assert float(feats.min()) >= 0.0
    loop = (x[:, 5:7] * net.config.loop_scale).abs()
    assert torch.allclose(feats[:, 2:4], torch.nn.functional.max_pool2d(loop, 2))
    assert torch.allclose(feats[:, 4:6], (out[:, :2] - half).abs())
    assert torch.equal(feats[:, 6], feats[:, 7])
    # softplus(rho)^2 is the predicted L1 error, the head's output
    predicted = torch.nn.functional.softplus(full) ** 2
    assert torch.allclose(predicted, err, rtol=1e-3, atol=1e-6)
    # one failing pixel raises rho around it only (its 2 x 2 block, then the upsampling)
    x2 = x.clone()
    x2[0, 5, 20, 30] += 5.0
    with torch.no_grad():
        diff = (net.full_error(out, half, x2) - err).abs()[0, 0]
    assert float(diff[20, 30]) > 0.0
    far = torch.ones_like(diff, dtype=torch.bool)
    far[17:23, 27:33] = False
    assert float(diff[far].max()) == 0.0
    # Without full_rho there is no head and rho is the upsampled one.
    plain = build_refine_network(TINY, seed=0)
    with torch.no_grad():
        out = plain(x, half)
    assert plain.rho_head is None
    assert torch.equal(plain.full_rho(out, half, x), plain.full(out)[1])
    with pytest.raises(ValueError, match="full_rho"):
        plain.full_error(out, half, x)


def test_inference_gives_bit_for_bit_what_training_computes() -> None:
    """Without gradients the blend and the pooling take faster paths; same numbers."""
    net = build_refine_network(RefineConfig(channels=(4, 4, 4), full_rho=True), seed=2)
    with torch.no_grad():  # random weights, so that every neighbour weighs in
        for p in net.parameters():
            p.add_(0.3 * torch.randn_like(p))
    x = torch.randn(1, 8, 40, 56)
    half = torch.randn(1, 2, 20, 28)
    trained = net(x, half)
    feats = net.rho_features(trained, half, x)
    with torch.no_grad():
        inferred = net(x, half)
        assert torch.equal(inferred, trained.detach())
        assert torch.equal(net.rho_features(inferred, half, x), feats.detach())


def test_a_flow_with_the_full_resolution_rho_keeps_the_flow(tmp_path: Path) -> None:
    import dataclasses

    plain = build_refine_network(TINY, seed=0)
    full = build_refine_network(dataclasses.replace(TINY, full_rho=True), seed=1)
    full.load_state_dict(plain.state_dict(), strict=False)
    a = LearnedFlow(save_refine_weights(tmp_path / "a.pt", plain))
    b = LearnedFlow(save_refine_weights(tmp_path / "b.pt", full))
    ref = texture(3, (60, 90))
    mov = translated(ref, 1.5, -0.5)
    ra, rb = a.estimate_images(ref, mov), b.estimate_images(ref, mov)
    np.testing.assert_allclose(ra.flow, rb.flow, atol=1e-5)  # the same network, same flow
    assert rb.uncertainty.shape == ref.shape and np.isfinite(rb.uncertainty).all()
    assert float(rb.uncertainty.min()) > 0.0
    assert not np.allclose(ra.uncertainty, rb.uncertainty)


def test_head_blends_dis_flow_of_the_chosen_neighbour() -> None:
    # all weight on one offset: the output is the DIS flow shifted from that neighbour
    net = build_refine_network(RefineConfig(channels=(4, 4, 4), dilations=(2,)), seed=0)
    with torch.no_grad():
        net.head.weight.zero_()
        net.head.bias.zero_()
        k = net.offsets.index((0, 2))  # the neighbour 2 columns to the right
        net.head.bias[k] = 50.0
        flow = torch.arange(2 * 8 * 12, dtype=torch.float32).reshape(1, 2, 8, 12)
        out = net(torch.zeros(1, 8, 16, 24), flow)
    assert torch.allclose(out[0, :2, :, :-2], flow[0, :, :, 2:], atol=1e-4)
    assert torch.allclose(out[0, :2, :, -1], flow[0, :, :, -1], atol=1e-4)  # replicated edge


def test_config_validation_names_the_field() -> None:
    with pytest.raises(ValueError, match="channels"):
        RefineConfig(channels=(4, 0, 4))
    with pytest.raises(ValueError, match="flow_scale"):
        RefineConfig(flow_scale=0.0)
    with pytest.raises(ValueError, match="preset"):
        RefineConfig(dis_preset="slow")  # type: ignore[arg-type]
    assert RefineConfig.from_dict(TINY.to_dict()) == TINY
    with pytest.raises(ValueError, match="bogus"):
        RefineConfig.from_dict({**TINY.to_dict(), "bogus": 1})


def test_import_does_not_load_torch() -> None:
    code = (
        "import sys, nudgeseg.perception.refine, nudgeseg.perception.flow; "
        "print('torch' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


# ----------------------------------------------------------------------------- weights files


def test_save_and_load_round_trip(tmp_path: Path) -> None:
    net = build_refine_network(TINY, seed=3)
    p = save_refine_weights(tmp_path / "w.pt", net, meta={"steps": 7})
    net2, meta = load_refine_weights(p)
    assert net2.config == TINY and meta == {"steps": 7}
    x, f = torch.randn(1, 8, 16, 16), torch.randn(1, 2, 8, 8)
    with torch.no_grad():
        assert torch.equal(net(x, f), net2(x, f))


def test_bad_weights_name_the_file(tmp_path: Path) -> None:
    with pytest.raises(WeightsError, match="not found"):
        load_refine_weights(tmp_path / "missing.pt")
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a torch file")
    with pytest.raises(WeightsError, match="junk.pt"):
        load_refine_weights(junk)
    # a PWC-Net file is another format
    from nudgeseg.perception.pwc import PWCConfig, build_network

    pwc = tmp_path / "pwc.pt"
    save_weights(
        pwc,
        build_network(PWCConfig(pyramid_channels=(4, 4), finest_level=1, alpha=(1.0, 0.5)), seed=0),
    )
    with pytest.raises(WeightsError, match="nudgeseg-refine-v1"):
        load_refine_weights(pwc)
    # tensors of the wrong shape
    blob = torch.load(save_refine_weights(tmp_path / "w.pt", build_refine_network(TINY)))
    blob["config"]["channels"] = [4, 4, 8]
    torch.save(blob, tmp_path / "w.pt")
    with pytest.raises(WeightsError, match="w.pt.*do not fit"):
        load_refine_weights(tmp_path / "w.pt")


def test_a_weights_file_may_carry_its_rho_scale(tmp_path: Path, shipped: LearnedFlow) -> None:
    from nudgeseg.perception.flow import rho_scale

    assert rho_scale(shipped) == LearnedFlow.rho_scale == 2.5  # the shipped file has none
    net = build_refine_network(TINY)
    own = LearnedFlow(save_refine_weights(tmp_path / "own.pt", net, meta={"rho_scale": 1.25}))
    assert rho_scale(own) == 1.25 and rho_scale(shipped) == 2.5
    for bad in (0.0, -1.0, "two", float("nan")):
        path = save_refine_weights(tmp_path / "bad.pt", net, meta={"rho_scale": bad})
        with pytest.raises(WeightsError, match="bad.pt has rho_scale"):
            LearnedFlow(path)


def test_shipped_weights_load_offline_and_are_small(shipped: LearnedFlow) -> None:
    assert isinstance(shipped, FlowEstimator) and shipped.name == "learned"
    assert REFINE_WEIGHTS.stat().st_size < 10 * 2**20
    assert shipped.meta.get("steps", 0) > 0 and shipped.meta.get("model") == "learned"
    # both stages of the recipe: the network, then its full-resolution rho
    assert shipped.config.full_rho and shipped.meta.get("rho_stage_steps", 0) > 0
    assert isinstance(make_flow_estimator("learned"), LearnedFlow)
    # no network access is needed: a fresh interpreter with sockets disabled loads them
    code = (
        "import socket\n"
        "def no(*a, **k): raise OSError('network disabled')\n"
        "socket.socket.connect = no\n"
        "from nudgeseg.perception.refine import LearnedFlow\n"
        "print(LearnedFlow().meta['steps'] > 0)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "True"


# ----------------------------------------------------------------------------- accuracy


@pytest.mark.parametrize("shift", [(2.6, -1.4), (7.3, 4.2)])
def test_known_translation_is_recovered_to_half_a_pixel(
    shipped: LearnedFlow, shift: tuple[float, float]
) -> None:
    a = texture(3, (190, 250))  # not a multiple of 8: the padding path
    b = translated(a, *shift)
    r = shipped.estimate_images(a, b)
    assert r.flow.shape == (190, 250, 2) and r.uncertainty.shape == (190, 250)
    m = 16  # content leaves or enters the view at the borders
    err = np.linalg.norm(r.flow[m:-m, m:-m] - np.float32(shift), axis=-1)
    assert float(err.mean()) < 0.5, f"mean EPE {err.mean():.2f} px for shift {shift}"


def test_uncertainty_is_higher_on_occluded_than_on_visible_pixels(shipped: LearnedFlow) -> None:
    # a textured square moves 8 px right over a static textured table: the table strip
    # it covers in frame 1 is occluded
    h, w, s, d = 160, 224, 64, 8
    table = texture(5, (h, w), sigma=1.5)
    square = texture(6, (s, s), sigma=3.0)
    y0, x0 = 48, 64
    a, b = table.copy(), table.copy()
    a[y0 : y0 + s, x0 : x0 + s] = square
    b[y0 : y0 + s, x0 + d : x0 + d + s] = square
    r = shipped.estimate_images(a, b)
    occluded = np.zeros((h, w), bool)
    occluded[y0 : y0 + s, x0 + s : x0 + s + d] = True
    far = np.ones((h, w), bool)
    far[y0 - 24 : y0 + s + 24, x0 - 24 : x0 + s + d + 24] = False
    far[:16], far[-16:], far[:, :16], far[:, -16:] = False, False, False, False
    u_occ = float(r.uncertainty[occluded].mean())
    u_vis = float(r.uncertainty[far].mean())
    assert u_occ > 3.0 * u_vis, f"occluded {u_occ:.3f} px vs visible {u_vis:.3f} px"
    # and the flow of the square itself is the motion
    inner = np.linalg.norm(
        r.flow[y0 + 8 : y0 + s - 8, x0 + 8 : x0 + s - 8] - np.float32([d, 0]), axis=-1
    )
    assert float(inner.mean()) < 0.5


def test_refinement_on_the_crop_matches_its_own_call(shipped: LearnedFlow) -> None:
    from nudgeseg.geometry import CameraIntrinsics
    from nudgeseg.robot.interface import Frame

    a = texture(8, (120, 160))
    b = translated(a, 1.5, 0.5)
    k = CameraIntrinsics.from_fov(160, 120, 77.0)
    f0, f1 = Frame(a, k, np.eye(4), 0), Frame(b, k, np.eye(4), 1)
    box = (slice(20, 100), slice(30, 150))
    crop = shipped.estimate_crop(f0, f1, box)
    own = shipped.estimate_images(np.ascontiguousarray(a[box]), np.ascontiguousarray(b[box]))
    np.testing.assert_allclose(crop.flow, own.flow, atol=1e-5)
    assert crop.flow.shape == (80, 120, 2)


def test_estimate_images_rejects_bad_input(shipped: LearnedFlow) -> None:
    a = texture(1, (40, 40))
    with pytest.raises(ValueError, match="moving_image"):
        shipped.estimate_images(a, a[:30])
    with pytest.raises(ValueError, match="reference_image"):
        shipped.estimate_images(a.astype(np.float32), a)


def test_learned_beats_dis_on_a_warped_texture(shipped: LearnedFlow) -> None:
    # a smooth non-rigid warp DIS's patches only approximate
    a = texture(11, (192, 256), sigma=1.5)
    yy, xx = np.mgrid[0:192, 0:256].astype(np.float32)
    true = np.stack([3.0 + 2.0 * np.sin(xx / 30.0), 1.5 * np.cos(yy / 25.0)], -1).astype(np.float32)
    b = warp_by_flow(a, -true)  # approximately: b(x + f) = a(x) for a smooth f
    m = 16
    gt_err = lambda f: float(np.linalg.norm(f - true, axis=-1)[m:-m, m:-m].mean())  # noqa: E731
    e_dis = gt_err(DISFlow().estimate_images(a, b).flow)
    e_learned = gt_err(shipped.estimate_images(a, b).flow)
    assert e_learned < e_dis + 0.05, f"learned {e_learned:.3f} px, DIS {e_dis:.3f} px"


def test_learned_rho_keeps_dis_flow_and_takes_the_network_rho(shipped: LearnedFlow) -> None:
    a = texture(12, (96, 128))
    b = translated(a, 2.0, 1.0)
    both = make_flow_estimator("learned-rho")
    assert isinstance(both, LearnedFlow) and both.name == "learned-rho"
    r = both.estimate_images(a, b)
    dis = DISFlow(shipped.config.dis).estimate_images(a, b)
    np.testing.assert_array_equal(r.flow, dis.flow)
    np.testing.assert_allclose(r.uncertainty, shipped.estimate_images(a, b).uncertainty)
    with pytest.raises(ValueError, match="'fast'"):
        LearnedFlow(flow="fast")  # type: ignore[arg-type]
