"""Calibration images: a printed checkerboard lying on the textured table, in MuJoCo.

A scene of its own (no pile, no tool), so the scenes of :mod:`nudgeseg.sim.world` render
exactly as before. The board is the plane ``z = 0`` of the world; the table texture lies
1 mm below it, around the sheet.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass

os.environ.setdefault("MUJOCO_GL", "egl")

import cv2  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402
from numpy.typing import NDArray  # noqa: E402

from nudgeseg.geometry import CameraIntrinsics, TablePlane, look_at, rotation_about  # noqa: E402
from nudgeseg.sim import procedural  # noqa: E402
from nudgeseg.sim.render import OffscreenRenderer  # noqa: E402
from nudgeseg.sim.world import _CV_TO_MJ, CameraConfig  # noqa: E402

TEXELS_PER_SQUARE = 64  # texture resolution of one board square


@dataclass(frozen=True)
class CheckerboardViews:
    """Rendered checkerboard images with the simulator's ground truth."""

    images: tuple[NDArray[np.uint8], ...]  # grey (H, W) uint8 each, with sensor noise
    intrinsics: CameraIntrinsics  # the true intrinsics
    poses: tuple[NDArray[np.float64], ...]  # (4, 4) true camera-to-world, OpenCV axes
    corners_world: NDArray[np.float64]  # (rows*cols, 3) inner corners, OpenCV's order, m
    table: TablePlane  # the board's (and table's) plane in the world: z = 0


def board_image(cols: int, rows: int, *, margin_squares: float = 1.0) -> NDArray[np.uint8]:
    """The printed sheet: ``(cols + 1) x (rows + 1)`` squares (``cols x rows`` inner
    corners, OpenCV's pattern size) in a white margin; grey uint8, row 0 at the top."""
    s = TEXELS_PER_SQUARE
    m = int(round(margin_squares * s))
    h, w = (rows + 1) * s + 2 * m, (cols + 1) * s + 2 * m
    img = np.full((h, w), 235, dtype=np.uint8)
    for r in range(rows + 1):
        for c in range(cols + 1):
            if (r + c) % 2 == 0:
                img[m + r * s : m + (r + 1) * s, m + c * s : m + (c + 1) * s] = 20
    return img


def calibration_poses(camera: CameraConfig | None = None, n: int = 8) -> list[NDArray[np.float64]]:
    """``n`` camera-to-world poses around the usual viewing pose: its distance, its tilt
    varied by ±20°, azimuth by ±60°, target by ±5 cm and roll about the optical axis by
    ±20° (without the roll, a full pinhole fit misplaces the principal point by pixels);
    the last pose is the viewing pose itself."""
    camera = CameraConfig() if camera is None else camera
    dist = 0.42 if camera.distance_m is None else camera.distance_m
    out = []
    for k in range(n - 1):
        phase = 2 * np.pi * k / max(n - 1, 1)
        tilt = np.deg2rad(np.clip(camera.tilt_deg + 20.0 * np.cos(phase), 5.0, 70.0))
        az = np.deg2rad(camera.azimuth_deg + 60.0 * np.sin(phase))
        target = 0.05 * np.array([np.sin(2 * phase), np.cos(phase), 0.0])
        eye = target + dist * np.array(
            [np.sin(tilt) * np.cos(az), np.sin(tilt) * np.sin(az), np.cos(tilt)]
        )
        pose = look_at(eye, target)
        pose[:3, :3] = pose[:3, :3] @ rotation_about(
            (0.0, 0.0, 1.0), np.deg2rad(20.0) * np.sin(phase + 0.7)
        )
        out.append(pose)
    out.append(camera.viewing_pose())
    return out


def _spec(cols: int, rows: int, square_m: float, camera: CameraConfig) -> mujoco.MjSpec:
    spec = mujoco.MjSpec()
    spec.visual.global_.offwidth = max(camera.width, 64)
    spec.visual.global_.offheight = max(camera.height, 64)
    spec.visual.quality.shadowsize = 0
    spec.visual.quality.offsamples = 0
    spec.visual.headlight.ambient = [0.5, 0.5, 0.5]
    spec.visual.headlight.diffuse = [0.0, 0.0, 0.0]
    spec.visual.headlight.specular = [0.0, 0.0, 0.0]
    spec.visual.map.znear = 0.01
    spec.stat.extent = 1.0
    spec.stat.center = [0.0, 0.0, 0.0]

    table_rgb = procedural.table_texture(7, size=512)
    tex = spec.add_texture(
        name="table_tex", type=mujoco.mjtTexture.mjTEXTURE_2D,
        width=table_rgb.shape[1], height=table_rgb.shape[0], nchannel=3,
    )  # fmt: skip
    tex.data = np.ascontiguousarray(table_rgb).tobytes()
    mat = spec.add_material(name="table_mat", texuniform=True, texrepeat=[1.0, 1.0], specular=0.0)
    mat.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = "table_tex"
    spec.worldbody.add_geom(
        name="table", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[1.0, 1.0, 0.01],
        pos=[0.0, 0.0, -0.001], material="table_mat",
    )  # fmt: skip

    sheet = board_image(cols, rows)
    rgb = np.repeat(sheet[..., None], 3, axis=2)
    btex = spec.add_texture(
        name="board_tex", type=mujoco.mjtTexture.mjTEXTURE_2D,
        width=rgb.shape[1], height=rgb.shape[0], nchannel=3,
    )  # fmt: skip
    btex.data = np.ascontiguousarray(rgb).tobytes()
    bmat = spec.add_material(name="board_mat", texrepeat=[1.0, 1.0], specular=0.0)
    bmat.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = "board_tex"
    texel_m = square_m / TEXELS_PER_SQUARE
    spec.worldbody.add_geom(
        name="board", type=mujoco.mjtGeom.mjGEOM_PLANE,
        size=[0.5 * rgb.shape[1] * texel_m, 0.5 * rgb.shape[0] * texel_m, 0.01],
        material="board_mat",
    )  # fmt: skip
    spec.worldbody.add_light(
        name="key", pos=[0.2, -0.1, 1.2], dir=[-0.15, 0.08, -1.0], castshadow=False,
        diffuse=[0.5, 0.5, 0.5], specular=[0.0, 0.0, 0.0],
        type=mujoco.mjtLightType.mjLIGHT_DIRECTIONAL,
    )  # fmt: skip
    rig = spec.worldbody.add_body(name="camera_rig", mocap=True)
    rig.add_camera(name="view", fovy=camera.intrinsics.vfov_deg)
    return spec


def board_corners_world(cols: int, rows: int, square_m: float) -> NDArray[np.float64]:
    """Inner corners ``(rows*cols, 3)`` of the board of :func:`render_checkerboard_views`
    in the world, in the order of the sheet's texture rows (image v of a camera that sees
    the sheet upright), each row left to right."""
    # The sheet's texture row 0 is at +y (MuJoCo maps texture v upwards onto a plane).
    xs = (np.arange(cols) - (cols - 1) / 2.0) * square_m
    ys = -(np.arange(rows) - (rows - 1) / 2.0) * square_m
    gx, gy = np.meshgrid(xs, ys)
    return np.stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)], axis=1)


def render_checkerboard_views(
    poses: Sequence[NDArray[np.float64]] | None = None,
    *,
    board: tuple[int, int] = (9, 6),
    square_m: float = 0.03,
    camera: CameraConfig | None = None,
    seed: int | np.random.Generator | None = 0,
) -> CheckerboardViews:
    """Render a ``board = (cols, rows)`` inner-corner checkerboard lying on the table.

    Parameters
    ----------
    poses : camera-to-world ``(4, 4)`` poses (OpenCV axes); default
        :func:`calibration_poses` of ``camera``.
    board : inner corners along the sheet's width and height (OpenCV's pattern size).
    square_m : side of one square, metres.
    camera : size, field of view and sensor noise of the camera (default the scenes').
    seed : the sensor noise.

    Returns
    -------
    CheckerboardViews with the images and the true intrinsics and poses.
    """
    camera = CameraConfig() if camera is None else camera
    camera.validate()
    cols, rows = board
    rng = np.random.default_rng(seed)
    poses = calibration_poses(camera) if poses is None else list(poses)
    model = _spec(cols, rows, square_m, camera).compile()
    data = mujoco.MjData(model)
    cam_id = model.camera("view").id
    rig = int(model.body_mocapid[model.body("camera_rig").id])
    renderer = OffscreenRenderer(model, camera.width, camera.height)
    images = []
    try:
        for pose in poses:
            pose = np.asarray(pose, dtype=np.float64)
            quat = np.empty(4)
            mujoco.mju_mat2Quat(quat, (pose[:3, :3] @ _CV_TO_MJ).ravel())
            data.mocap_pos[rig] = pose[:3, 3]
            data.mocap_quat[rig] = quat
            mujoco.mj_forward(model, data)
            rgb, _, _ = renderer.render(data, cam_id, labels=False)
            img = np.asarray(cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY), dtype=np.float32)
            if camera.noise_std > 0:
                img += rng.normal(0.0, camera.noise_std, size=img.shape).astype(np.float32)
            images.append(np.clip(np.rint(img), 0, 255).astype(np.uint8))
    finally:
        renderer.close()
    return CheckerboardViews(
        tuple(images), camera.intrinsics, tuple(np.asarray(p, dtype=np.float64) for p in poses),
        board_corners_world(cols, rows, square_m), TablePlane(),
    )  # fmt: skip


__all__ = [
    "CheckerboardViews",
    "board_corners_world",
    "board_image",
    "calibration_poses",
    "render_checkerboard_views",
]
