"""The compact PWC-Net flow backend (Sec. II-D): loss, shapes, weights files, accuracy."""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from images import softplus as sp
from images import texture, translated

torch = pytest.importorskip("torch", reason="the PWC-Net backend needs torch==2.13.0")


from nudgeseg.geometry import CameraIntrinsics  # noqa: E402
from nudgeseg.perception.flow import FlowEstimator  # noqa: E402
from nudgeseg.perception.pwc import (  # noqa: E402
    DEFAULT_WEIGHTS,
    PWCConfig,
    PWCFlow,
    TilingConfig,
    WeightsError,
    build_network,
    correlation,
    downsample_flow,
    heteroscedastic_loss,
    load_weights,
    normalise_pair,
    save_weights,
    uncertainty_from_rho,
    warp,
)
from nudgeseg.robot.interface import Frame  # noqa: E402

torch.set_num_threads(1)

# A small network for the tests that do not need trained weights.
TINY = PWCConfig(
    pyramid_channels=(8, 8, 8, 8),
    finest_level=2,
    search_range=2,
    estimator_channels=(8,),
    context_channels=(8, 8),
    context_dilations=(1, 2),
    alpha=(1.0, 0.5, 0.25),
)


@pytest.fixture(scope="module")
def shipped() -> PWCFlow:
    assert DEFAULT_WEIGHTS.is_file(), f"shipped weights missing at {DEFAULT_WEIGHTS}"
    return PWCFlow()


# ----------------------------------------------------------------------------- loss


def test_loss_equals_hand_computed_value() -> None:
    eps = 1e-3
    t = torch.tensor
    # level 0: two pixels; errors (1, 2) and (0, 0); rho 0; both weights 1
    f0 = t([[[[0.0, 1.0]], [[0.0, 0.0]]]])  # (1, 2, 1, 2)
    g0 = t([[[[1.0, 1.0]], [[2.0, 0.0]]]])
    r0 = torch.zeros(1, 2, 1, 2)
    w0 = torch.ones(1, 1, 1, 2)
    # level 1: one pixel; error (0.5, 0); rho (1, -1); weight 1
    f1 = torch.zeros(1, 2, 1, 1)
    g1 = t([[[[0.5]], [[0.0]]]])
    r1 = t([[[[1.0]], [[-1.0]]]])
    w1 = torch.ones(1, 1, 1, 1)
    loss = heteroscedastic_loss([f0, f1], [r0, r1], [g0, g1], [w0, w1], (1.0, 0.5), epsilon=eps)
    pixel_a = 1 / sp(eps) + 2 / sp(eps) + 2 * sp(0.0)
    pixel_b = 0.0 + 2 * sp(0.0)
    level1 = 0.5 / sp(1 + eps) + 0 / sp(-1 + eps) + sp(1.0) + sp(-1.0)
    expected = (pixel_a + pixel_b) / 2 + 0.5 * level1
    assert float(loss) == pytest.approx(expected, rel=1e-6)


def test_loss_ignores_zero_weight_pixels_and_rewards_calibrated_rho() -> None:
    f = torch.zeros(1, 2, 1, 2)
    g = torch.tensor([[[[4.0, 100.0]], [[0.0, 0.0]]]])
    w = torch.tensor([[[[1.0, 0.0]]]])
    # the optimum of |e| / b + b is b = sqrt(|e|): softplus(rho) = 2 for the |e| = 4 channel
    rho_opt = math.log(math.exp(2.0) - 1.0)
    r = torch.full((1, 2, 1, 2), rho_opt)
    best = heteroscedastic_loss([f], [r], [g], [w], (1.0,), epsilon=0.0)
    for other in (rho_opt - 0.5, rho_opt + 0.5):
        r2 = r.clone()
        r2[:, 0] = other
        assert float(heteroscedastic_loss([f], [r2], [g], [w], (1.0,), epsilon=0.0)) > float(best)
    # the 100 px pixel has weight 0: its channel contributes nothing
    assert float(best) == pytest.approx(4 / 2 + 2 + 0 / 2 + 2, rel=1e-6)


def test_loss_rejects_mismatched_levels() -> None:
    f = torch.zeros(1, 2, 1, 1)
    with pytest.raises(ValueError, match="one entry per level"):
        heteroscedastic_loss([f, f], [f], [f], [f[:, :1]], (1.0,))


def test_downsample_flow_averages_valid_pixels_only() -> None:
    flow = torch.zeros(1, 2, 4, 4)
    flow[:, 0] = 3.0
    flow[:, 0, 0, 0] = 100.0  # invalid outlier
    valid = torch.ones(1, 1, 4, 4)
    valid[:, :, 0, 0] = 0.0
    f2, w2 = downsample_flow(flow, valid, 2)
    assert f2.shape == (1, 2, 2, 2)
    assert torch.allclose(f2[:, 0], torch.full((1, 2, 2), 3.0))
    assert float(w2[0, 0, 0, 0]) == pytest.approx(0.75)


def test_uncertainty_is_alpha_weighted_mean_of_levels() -> None:
    r_fine = torch.zeros(1, 2, 2, 2)
    r_coarse = torch.full((1, 2, 1, 1), 3.0)
    u = uncertainty_from_rho([r_fine, r_coarse], (4, 4), (1.0, 0.5))
    rho_bar = (1.0 * 0.0 + 0.5 * 3.0) / 1.5
    assert u.shape == (1, 4, 4)
    assert torch.allclose(u, torch.full((1, 4, 4), 2 * sp(rho_bar) ** 2))


# ----------------------------------------------------------------------------- building blocks


def test_correlation_matches_direct_computation_and_gradcheck() -> None:
    g = torch.Generator().manual_seed(0)
    f1 = torch.randn(1, 3, 5, 6, generator=g, dtype=torch.float64)
    f2 = torch.randn(1, 3, 5, 6, generator=g, dtype=torch.float64)
    c = correlation(f1, f2, 1)
    assert c.shape == (1, 9, 5, 6)
    # channel (dy + 1) * 3 + (dx + 1) holds displacement (dx, dy); check (dx, dy) = (1, -1)
    k = 0 * 3 + 2
    y, x = 2, 3
    assert float(c[0, k, y, x]) == pytest.approx(
        float((f1[0, :, y, x] * f2[0, :, y - 1, x + 1]).mean())
    )
    assert float(c[0, k, 0, x]) == 0.0  # f2 is zero above the image
    a = f1.clone().requires_grad_(True)
    b = f2.clone().requires_grad_(True)
    assert torch.autograd.gradcheck(lambda p, q: correlation(p, q, 1), (a, b))


def test_warp_by_integer_flow_shifts() -> None:
    x = torch.arange(20.0).reshape(1, 1, 4, 5)
    flow = torch.zeros(1, 2, 4, 5)
    flow[:, 0] = 1.0  # sample one column to the right
    out = warp(x, flow)
    assert torch.allclose(out[0, 0, :, :4], x[0, 0, :, 1:])
    assert torch.all(out[0, 0, :, 4] == 0)


def test_normalise_pair_is_invariant_to_common_gain_and_offset() -> None:
    a = torch.rand(2, 1, 8, 8) * 255
    b = torch.rand(2, 1, 8, 8) * 255
    n1 = normalise_pair(a, b)
    n2 = normalise_pair(0.5 * a + 20, 0.5 * b + 20)
    assert torch.allclose(n1[0], n2[0], atol=1e-4) and torch.allclose(n1[1], n2[1], atol=1e-4)


def test_forward_pass_has_declared_shapes() -> None:
    cfg = PWCConfig()
    net = build_network(cfg)
    with torch.no_grad():
        out = net(torch.randn(2, 1, 64, 96), torch.randn(2, 1, 64, 96))
    assert cfg.strides == (4, 8, 16, 32)
    assert len(out.flows) == len(out.rhos) == cfg.num_flow_levels == 4
    for f, r, s in zip(out.flows, out.rhos, cfg.strides, strict=True):
        assert f.shape == r.shape == (2, 2, 64 // s, 96 // s)


def test_config_validation_names_the_field() -> None:
    with pytest.raises(ValueError, match="alpha"):
        PWCConfig(alpha=(1.0, 0.5))
    with pytest.raises(ValueError, match="search_range"):
        PWCConfig(search_range=0)
    assert PWCConfig.from_dict(PWCConfig().to_dict()) == PWCConfig()
    with pytest.raises(ValueError, match="unknown PWCConfig fields"):
        PWCConfig.from_dict({"channels": 3})


def test_import_does_not_load_torch() -> None:
    code = "import sys, nudgeseg.perception.pwc, nudgeseg.perception; print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


# ----------------------------------------------------------------------------- weights files


def test_shipped_weights_load_and_give_finite_flow(shipped: PWCFlow) -> None:
    assert isinstance(shipped, FlowEstimator) and shipped.name == "pwc"
    a = texture(1, (90, 130))
    b = translated(a, 2.0, 1.0)
    k = CameraIntrinsics.from_fov(130, 90, 77.0)
    r = shipped.estimate(Frame(a, k, np.eye(4), 0), Frame(b, k, np.eye(4), 1))
    assert r.flow.shape == (90, 130, 2) and r.flow.dtype == np.float32
    assert r.uncertainty.shape == (90, 130) and r.uncertainty.dtype == np.float32
    assert np.all(np.isfinite(r.flow)) and np.all(np.isfinite(r.uncertainty))
    assert np.all(r.uncertainty >= 0)
    assert DEFAULT_WEIGHTS.stat().st_size < 8 * 2**20
    assert shipped.meta.get("steps", 0) > 0


@pytest.mark.parametrize("shift", [(2.5, -1.5), (9.0, 6.0)])
def test_translated_texture_flow_within_one_pixel(
    shipped: PWCFlow, shift: tuple[float, float]
) -> None:
    a = texture(3, (192, 256))
    b = translated(a, *shift)
    r = shipped.estimate_images(a, b)
    m = 24  # content leaves or enters the view at the borders
    err = np.linalg.norm(r.flow[m:-m, m:-m] - np.float32(shift), axis=-1)
    assert float(err.mean()) < 1.0, f"mean EPE {err.mean():.2f} px for shift {shift}"


def test_tiled_inference_on_a_large_image_is_within_one_pixel(shipped: PWCFlow) -> None:
    a = texture(4, (300, 400))  # 3 x 2 tiles of 320 x 256
    b = translated(a, 6.0, -3.5)
    r = shipped.estimate_images(a, b)
    assert r.flow.shape == (300, 400, 2) and r.uncertainty.shape == (300, 400)
    m = 24
    err = np.linalg.norm(r.flow[m:-m, m:-m] - np.float32([6.0, -3.5]), axis=-1)
    assert float(err.mean()) < 1.0, f"mean EPE {err.mean():.2f} px"


def test_tiling_config_validation() -> None:
    with pytest.raises(ValueError, match="tile"):
        TilingConfig(tile=(300, 256))
    with pytest.raises(ValueError, match="min_overlap_px"):
        TilingConfig(min_overlap_px=400)
    with pytest.raises(ValueError, match="ramp_px"):
        TilingConfig(ramp_px=0)


def test_zero_motion_gives_near_zero_flow(shipped: PWCFlow) -> None:
    a = texture(5, (128, 160))
    r = shipped.estimate_images(a, a.copy())
    assert float(np.abs(r.flow).mean()) < 0.3


def test_estimate_images_rejects_bad_input(shipped: PWCFlow) -> None:
    a = texture(0, (64, 64))
    with pytest.raises(ValueError, match="moving_image"):
        shipped.estimate_images(a, texture(0, (64, 80)))
    with pytest.raises(ValueError, match="reference_image"):
        shipped.estimate_images(a.astype(np.float32), a)  # type: ignore[arg-type]


def test_save_and_load_round_trip(tmp_path: Path) -> None:
    net = build_network(TINY, seed=3)
    p = save_weights(tmp_path / "tiny.pt", net, meta={"steps": 7})
    net2, meta = load_weights(p)
    assert meta == {"steps": 7} and net2.config == TINY
    for (k, v), (k2, v2) in zip(net.state_dict().items(), net2.state_dict().items(), strict=True):
        assert k == k2 and torch.equal(v, v2)
    PWCFlow(p).estimate_images(texture(0, (40, 50)), texture(1, (40, 50)))


def test_weights_of_the_wrong_shape_name_the_file(tmp_path: Path) -> None:
    p = save_weights(tmp_path / "tiny.pt", build_network(TINY))
    with pytest.raises(WeightsError, match=r"tiny\.pt.*shape"):
        load_weights(p, config=PWCConfig())
    blob = torch.load(p, weights_only=True)
    key = next(iter(blob["state_dict"]))
    blob["state_dict"][key] = torch.zeros(3, 3)
    bad = tmp_path / "reshaped.pt"
    torch.save(blob, bad)
    with pytest.raises(WeightsError, match=rf"reshaped\.pt.*{key}"):
        PWCFlow(bad)


@pytest.mark.parametrize("content", [b"", b"not a torch file at all", "truncated"])
def test_corrupt_weights_name_the_file(tmp_path: Path, content: bytes | str) -> None:
    p = tmp_path / "corrupt.pt"
    if content == "truncated":
        good = save_weights(tmp_path / "good.pt", build_network(TINY)).read_bytes()
        p.write_bytes(good[: len(good) // 2])
    else:
        assert isinstance(content, bytes)
        p.write_bytes(content)
    with pytest.raises(WeightsError, match=r"corrupt\.pt"):
        load_weights(p)


def test_foreign_or_missing_weights_name_the_file(tmp_path: Path) -> None:
    other = tmp_path / "other.pt"
    torch.save({"model": {}}, other)
    with pytest.raises(WeightsError, match=r"other\.pt is not a NudgeSeg PWC-Net"):
        load_weights(other)
    with pytest.raises(WeightsError, match=r"absent\.pt not found"):
        PWCFlow(tmp_path / "absent.pt")
    assert issubclass(WeightsError, ValueError)
