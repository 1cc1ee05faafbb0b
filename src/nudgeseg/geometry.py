"""Pinhole camera and table-plane geometry shared by perception, robots and the simulator.

Conventions, stated once:

- Pixel coordinates ``(u, v)`` are (column, row) with the centre of pixel ``[0, 0]`` at
  ``(0, 0)``; ``u`` grows to the right, ``v`` grows downwards.
- A camera pose is a ``(4, 4)`` float64 camera-to-world transform in the OpenCV camera
  frame (``x`` right, ``y`` down, ``z`` forward along the optical axis). Metres.
- The table is the plane ``n . X = offset`` in world coordinates; in the simulator it is
  ``z = 0`` with ``n = (0, 0, 1)``.

The planar-table assumption of the paper (Sec. I-A) is what lets a monocular robot act:
an image point is lifted to the 3-D point where its ray meets the table, and an image
direction to a push direction in that plane.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray


@dataclass(frozen=True)
class CameraIntrinsics:
    """Pinhole intrinsics of an undistorted camera, in pixels."""

    width: int  # image width W, pixels
    height: int  # image height H, pixels
    fx: float  # focal length along u, pixels
    fy: float  # focal length along v, pixels
    cx: float  # principal point u, pixels (pixel-centre convention)
    cy: float  # principal point v, pixels

    @classmethod
    def from_fov(cls, width: int, height: int, hfov_deg: float) -> CameraIntrinsics:
        """Square-pixel intrinsics from a horizontal field of view in degrees."""
        if width <= 0 or height <= 0:
            raise ValueError(f"image size must be positive, got width={width}, height={height}")
        if not 1.0 < hfov_deg < 179.0:
            raise ValueError(f"hfov_deg must be in (1, 179) degrees, got {hfov_deg}")
        f = 0.5 * width / np.tan(np.deg2rad(hfov_deg) / 2.0)
        return cls(width, height, float(f), float(f), (width - 1) / 2.0, (height - 1) / 2.0)

    @property
    def matrix(self) -> NDArray[np.float64]:
        """The ``(3, 3)`` calibration matrix K."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def vfov_deg(self) -> float:
        """Vertical field of view in degrees."""
        return float(np.rad2deg(2.0 * np.arctan(0.5 * self.height / self.fy)))

    def to_dict(self) -> dict[str, float | int]:
        """JSON-friendly form."""
        return {
            "width": self.width,
            "height": self.height,
            "fx": self.fx,
            "fy": self.fy,
            "cx": self.cx,
            "cy": self.cy,
        }


@dataclass(frozen=True)
class TablePlane:
    """The support plane ``normal . X = offset`` in world coordinates (metres)."""

    normal: tuple[float, float, float] = (0.0, 0.0, 1.0)
    offset: float = 0.0

    def above(self, height_m: float) -> TablePlane:
        """The parallel plane ``height_m`` metres above this one (along its normal)."""
        norm = float(np.linalg.norm(np.asarray(self.normal, dtype=np.float64)))
        return TablePlane(self.normal, self.offset + float(height_m) * norm)


def project(
    points_world: ArrayLike, intrinsics: CameraIntrinsics, pose: ArrayLike
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Project world points into the image.

    Parameters
    ----------
    points_world : (N, 3) array, metres.
    intrinsics : the camera's intrinsics.
    pose : (4, 4) camera-to-world transform.

    Returns
    -------
    uv : (N, 2) pixel coordinates.
    z : (N,) depth along the optical axis, metres (non-positive means behind the camera).
    """
    p = np.asarray(points_world, dtype=np.float64).reshape(-1, 3)
    world_to_cam = np.linalg.inv(np.asarray(pose, dtype=np.float64))
    pc = p @ world_to_cam[:3, :3].T + world_to_cam[:3, 3]
    z = pc[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = intrinsics.fx * pc[:, 0] / z + intrinsics.cx
        v = intrinsics.fy * pc[:, 1] / z + intrinsics.cy
    return np.stack([u, v], axis=1), z


def pixel_rays(
    uv: ArrayLike, intrinsics: CameraIntrinsics, pose: ArrayLike
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """World-frame ray origin ``(3,)`` and unit directions ``(N, 3)`` through pixels ``(N, 2)``."""
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    pose = np.asarray(pose, dtype=np.float64)
    d_cam = np.stack(
        [
            (uv[:, 0] - intrinsics.cx) / intrinsics.fx,
            (uv[:, 1] - intrinsics.cy) / intrinsics.fy,
            np.ones(len(uv)),
        ],
        axis=1,
    )
    d = d_cam @ pose[:3, :3].T
    return pose[:3, 3].copy(), d / np.linalg.norm(d, axis=1, keepdims=True)


def pixel_to_table(
    uv: ArrayLike,
    intrinsics: CameraIntrinsics,
    pose: ArrayLike,
    table: TablePlane = TablePlane(),
) -> NDArray[np.float64]:
    """Lift pixels ``(N, 2)`` to the 3-D points ``(N, 3)`` where their rays meet the table.

    Raises ``ValueError`` if a ray is parallel to the table or meets it behind the camera.
    """
    origin, dirs = pixel_rays(uv, intrinsics, pose)
    n = np.asarray(table.normal, dtype=np.float64)
    denom = dirs @ n
    t = (table.offset - origin @ n) / np.where(np.abs(denom) < 1e-12, np.nan, denom)
    if not np.all(np.isfinite(t)) or np.any(t <= 0):
        bad = np.asarray(uv, dtype=np.float64).reshape(-1, 2)[~(np.isfinite(t) & (t > 0))]
        raise ValueError(f"pixel(s) {bad.tolist()} do not see the table plane")
    return origin + t[:, None] * dirs


def image_direction_to_table(
    uv: ArrayLike,
    direction: ArrayLike,
    intrinsics: CameraIntrinsics,
    pose: ArrayLike,
    table: TablePlane = TablePlane(),
    *,
    step_px: float = 10.0,
) -> NDArray[np.float64]:
    """Map an image direction at pixel ``uv`` to a unit push direction ``(3,)`` in the table plane.

    The direction is the image of the short segment ``uv -> uv + step_px * direction``
    lifted onto the table, so it is exact for a pinhole camera and a planar table.
    """
    uv = np.asarray(uv, dtype=np.float64).reshape(2)
    d = np.asarray(direction, dtype=np.float64).reshape(2)
    norm = np.linalg.norm(d)
    if not np.isfinite(norm) or norm < 1e-12:
        raise ValueError(f"direction must be a finite non-zero 2-vector, got {d.tolist()}")
    pts = pixel_to_table(np.stack([uv, uv + step_px * d / norm]), intrinsics, pose, table)
    w = pts[1] - pts[0]
    return w / np.linalg.norm(w)


def look_at(
    eye: ArrayLike, target: ArrayLike, up: ArrayLike = (0.0, 0.0, 1.0)
) -> NDArray[np.float64]:
    """Camera-to-world pose (OpenCV axes) of a camera at ``eye`` looking at ``target``."""
    eye = np.asarray(eye, dtype=np.float64)
    z = np.asarray(target, dtype=np.float64) - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, np.asarray(up, dtype=np.float64))
    if np.linalg.norm(x) < 1e-9:
        x = np.cross(z, np.array([0.0, 1.0, 0.0]))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    pose = np.eye(4)
    pose[:3, 0], pose[:3, 1], pose[:3, 2], pose[:3, 3] = x, y, z, eye
    return pose


def rotation_about(axis: ArrayLike, angle_rad: float) -> NDArray[np.float64]:
    """Rodrigues rotation matrix ``(3, 3)`` for ``angle_rad`` about ``axis``."""
    a = np.asarray(axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    k = np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
    return np.eye(3) + np.sin(angle_rad) * k + (1.0 - np.cos(angle_rad)) * (k @ k)
