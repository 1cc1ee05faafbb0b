"""Synthetic flow corruption for the paper's flow-noise study (Sec. III, Analysis, Eqs. 10-11)."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from nudgeseg.perception.checks import check_flow

__all__ = ["perturb_flow"]


def perturb_flow(
    flow: NDArray[np.float32],
    *,
    eps_magnitude_pct: float = 0.0,
    eps_angle_deg: float = 0.0,
    seed: int | np.random.Generator | None = None,
) -> NDArray[np.float32]:
    """Corrupt a flow field's magnitude and angle independently at each pixel.

    With ``M`` and ``A`` the magnitude and angle of the flow vector at pixel ``x`` and
    ``U(eps)`` independent draws, uniform on ``[-eps, eps]``:

    - Eq. (10): ``M~ = (1 + U(eps_M) / 100) M``, a relative error of at most
      ``eps_M`` percent;
    - Eq. (11) is printed as ``A~ = (1 + U(eps_A)) A``, multiplicative on the angle. We
      implement the additive form ``A~ = A + U(eps_A)``, with ``eps_A`` in degrees,
      because the paper states the bounds as angles (``eps_A = 10, 20, 30`` degrees,
      "±10°") and a multiplicative error would depend on where the angle's origin is: a
      vector at A = 0 would never be perturbed, one at A = 180° perturbed the most, and a
      factor ``1 + U(10)`` would scale angles by up to 11. The additive form bounds the
      angular error by ``eps_A`` for every direction.

    The flow is rebuilt as ``M~ (cos A~, sin A~)``. Zero vectors stay zero.

    Parameters
    ----------
    flow : (H, W, 2) float32, (dx, dy) pixels.
    eps_magnitude_pct : ``eps_M`` in percent, in [0, 100] (beyond 100 a magnitude could
        turn negative and flip the vector).
    eps_angle_deg : ``eps_A`` in degrees, in [0, 180].
    seed : seed or generator for the uniform draws.

    Returns
    -------
    (H, W, 2) float32 perturbed flow. With both eps at 0 it equals ``flow`` exactly
    (a copy).
    """
    flow = check_flow("flow", flow)
    if not (np.isfinite(eps_magnitude_pct) and 0.0 <= eps_magnitude_pct <= 100.0):
        raise ValueError(f"eps_magnitude_pct must be in [0, 100], got {eps_magnitude_pct}")
    if not (np.isfinite(eps_angle_deg) and 0.0 <= eps_angle_deg <= 180.0):
        raise ValueError(f"eps_angle_deg must be in [0, 180], got {eps_angle_deg}")
    if eps_magnitude_pct == 0.0 and eps_angle_deg == 0.0:
        # Exact identity: a polar round trip would add float rounding.
        return flow.copy()
    rng = np.random.default_rng(seed)
    h, w = flow.shape[:2]
    # numpy, not cv2.cartToPolar, whose angles are only accurate to about 0.3 degrees.
    fx = flow[..., 0].astype(np.float64)
    fy = flow[..., 1].astype(np.float64)
    magnitude = np.hypot(fx, fy)
    angle = np.arctan2(fy, fx)
    if eps_magnitude_pct > 0:
        # Eq. (10)
        magnitude *= 1.0 + rng.uniform(-eps_magnitude_pct, eps_magnitude_pct, (h, w)) / 100.0
    if eps_angle_deg > 0:
        # Eq. (11), additive form (see docstring)
        angle += np.deg2rad(rng.uniform(-eps_angle_deg, eps_angle_deg, (h, w)))
    out = np.empty((h, w, 2), np.float32)
    out[..., 0] = magnitude * np.cos(angle)
    out[..., 1] = magnitude * np.sin(angle)
    return out
