"""Exact ground-truth optical flow between two simulated frames.

Each pixel of frame *i* is lifted to 3-D with its depth, moved with the rigid motion of
the body it belongs to (the table and background do not move), and projected into
frame *j*. A pixel is valid only if it lands inside frame *j* in front of the camera and
is visible there: frame *j*'s depth at the landing pixel agrees with the moved point's
depth and its label is the same body (otherwise it is occluded in *j*).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from nudgeseg.geometry import CameraIntrinsics


@dataclass(frozen=True)
class FrameTruth:
    """What the simulator knew when it took a frame."""

    labels: NDArray[np.uint16]  # (H, W) instance ids, 0 = table/background
    depth: NDArray[np.float32]  # (H, W) metres along the optical axis, inf = nothing
    camera_pose: NDArray[np.float64]  # (4, 4) true camera-to-world
    object_poses: NDArray[np.float64]  # (K, 4, 4) world transforms of bodies 1..K


def ground_truth_flow(
    src: FrameTruth,
    dst: FrameTruth,
    intrinsics: CameraIntrinsics,
    *,
    depth_tol_m: float = 0.004,
    depth_tol_rel: float = 0.01,
) -> tuple[NDArray[np.float32], NDArray[np.bool_]]:
    """Flow ``(H, W, 2)`` float32 ``(dx, dy)`` from ``src`` to ``dst`` and its validity.

    The flow is the true image motion of every pixel that sees a surface (0 where it sees
    nothing); ``valid`` marks the pixels whose point is visible in ``dst`` too.

    Parameters
    ----------
    src, dst : ground truth of the two frames.
    intrinsics : the camera's intrinsics (same for both frames).
    depth_tol_m, depth_tol_rel : a landing pixel whose depth differs from the moved point's
        by more than ``depth_tol_m + depth_tol_rel * depth`` is occluded.
    """
    h, w = src.depth.shape
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    z = src.depth.astype(np.float64)
    finite = np.isfinite(z)
    z = np.where(finite, z, 1.0)
    pc = np.stack(
        [(u - intrinsics.cx) / intrinsics.fx * z, (v - intrinsics.cy) / intrinsics.fy * z, z], -1
    )
    # Per-pixel rigid motion: camera i -> world -> (body motion) -> camera j.
    k = len(src.object_poses)
    motions = np.empty((k + 1, 4, 4))
    motions[0] = np.eye(4)
    for b in range(k):
        motions[b + 1] = dst.object_poses[b] @ np.linalg.inv(src.object_poses[b])
    cam = np.linalg.inv(dst.camera_pose)[None] @ motions @ src.camera_pose[None]
    # The pixels of each body, in raster order, from one stable sort of the labels
    # (instead of a full-image mask per body): the same rows as ``pc[labels == b]``.
    flat = src.labels.ravel()
    order = np.argsort(flat, kind="stable")
    ends = np.cumsum(np.bincount(flat, minlength=k + 1))
    pcf, pj = pc.reshape(-1, 3), np.empty_like(pc)
    pjf = pj.reshape(-1, 3)
    for b in range(k + 1):
        idx = order[(ends[b - 1] if b else 0) : ends[b]]
        if idx.size:
            pjf[idx] = pcf[idx] @ cam[b, :3, :3].T + cam[b, :3, 3]
    zj = pj[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uj = intrinsics.fx * pj[..., 0] / zj + intrinsics.cx
        vj = intrinsics.fy * pj[..., 1] / zj + intrinsics.cy
    flow = np.stack([uj - u, vj - v], -1).astype(np.float32)
    ui, vi = np.rint(uj), np.rint(vj)
    inside = finite & (zj > 0) & (ui >= 0) & (ui < w) & (vi >= 0) & (vi < h)
    ui = np.where(inside, ui, 0).astype(np.int64)
    vi = np.where(inside, vi, 0).astype(np.int64)
    dz = dst.depth[vi, ui].astype(np.float64)
    visible = np.abs(dz - zj) < depth_tol_m + depth_tol_rel * zj
    same = dst.labels[vi, ui] == src.labels
    valid = inside & visible & same
    # The geometric flow is kept where the point is hidden or leaves the view in j (it is
    # still the point's true motion); only pixels that see no surface get 0.
    flow[~finite] = 0.0
    return flow, valid
