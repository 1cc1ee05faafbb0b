"""Flow perturbation of the noise study (Eqs. 10-11)."""

from __future__ import annotations

import numpy as np
import pytest

from nudgeseg.perception.noise import perturb_flow


def random_flow(seed: int = 0, shape: tuple[int, int] = (60, 80)) -> np.ndarray:
    rng = np.random.default_rng(seed)
    mag = rng.uniform(0.5, 10.0, shape)
    ang = rng.uniform(-np.pi, np.pi, shape)
    return np.stack([mag * np.cos(ang), mag * np.sin(ang)], axis=-1).astype(np.float32)


def polar(flow: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    f = flow.astype(np.float64)
    return np.hypot(f[..., 0], f[..., 1]), np.arctan2(f[..., 1], f[..., 0])


def angle_diff(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    d = np.abs(a - b) % (2 * np.pi)
    return np.minimum(d, 2 * np.pi - d)


def test_zero_noise_is_the_identity() -> None:
    flow = random_flow()
    out = perturb_flow(flow, seed=1)
    np.testing.assert_array_equal(out, flow)
    assert out is not flow and out.dtype == np.float32


def test_magnitude_noise_is_relative_bounded_and_keeps_angles() -> None:
    flow = random_flow()
    out = perturb_flow(flow, eps_magnitude_pct=20.0, seed=3)
    assert out.shape == flow.shape and out.dtype == np.float32
    m0, a0 = polar(flow)
    m1, a1 = polar(out)
    ratio = m1 / m0
    assert ratio.min() >= 0.8 - 1e-5 and ratio.max() <= 1.2 + 1e-5
    assert ratio.min() < 0.81 and ratio.max() > 1.19  # the bounds are reached: uniform on ±20 %
    assert abs(ratio.mean() - 1.0) < 0.01
    assert angle_diff(a1, a0).max() < 1e-5


def test_angle_noise_is_additive_bounded_and_keeps_magnitudes() -> None:
    flow = random_flow()
    out = perturb_flow(flow, eps_angle_deg=10.0, seed=4)
    m0, a0 = polar(flow)
    m1, a1 = polar(out)
    np.testing.assert_allclose(m1, m0, rtol=1e-5)
    d = np.rad2deg(angle_diff(a1, a0))
    assert d.max() <= 10.0 + 1e-3
    assert d.max() > 9.9 and d.mean() == pytest.approx(5.0, abs=0.2)


def test_angle_noise_does_not_depend_on_the_angle_origin() -> None:
    """A multiplicative Eq. (11) would leave vectors at angle 0 unperturbed."""
    flow = np.zeros((50, 50, 2), np.float32)
    flow[..., 0] = 4.0  # all at angle 0
    _, a1 = polar(perturb_flow(flow, eps_angle_deg=30.0, seed=5))
    assert np.rad2deg(np.abs(a1)).max() > 25.0
    assert np.rad2deg(np.abs(a1)).max() <= 30.0 + 1e-3


def test_seed_reproducibility_and_zero_vectors() -> None:
    flow = random_flow()
    flow[:5] = 0.0
    a = perturb_flow(flow, eps_magnitude_pct=10.0, eps_angle_deg=20.0, seed=7)
    b = perturb_flow(
        flow, eps_magnitude_pct=10.0, eps_angle_deg=20.0, seed=np.random.default_rng(7)
    )
    c = perturb_flow(flow, eps_magnitude_pct=10.0, eps_angle_deg=20.0, seed=8)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    assert not a[:5].any()


def test_bad_inputs_raise() -> None:
    flow = random_flow()
    with pytest.raises(ValueError, match="eps_magnitude_pct"):
        perturb_flow(flow, eps_magnitude_pct=-1.0)
    with pytest.raises(ValueError, match="eps_magnitude_pct"):
        perturb_flow(flow, eps_magnitude_pct=150.0)
    with pytest.raises(ValueError, match="eps_angle_deg"):
        perturb_flow(flow, eps_angle_deg=float("nan"))
    bad = flow.copy()
    bad[0, 0, 1] = np.inf
    with pytest.raises(ValueError, match="flow has 1 non-finite"):
        perturb_flow(bad, eps_angle_deg=5.0)
    with pytest.raises(ValueError, match=r"flow must have shape \(H, W, 2\)"):
        perturb_flow(flow[..., 0])
