"""Camera calibration from a printed checkerboard lying on the table.

What a real robot needs before NudgeSeg can act through it: the pinhole intrinsics and
the table plane (paper Sec. I-A, the planar-table assumption), written as the
``camera.json`` that recordings use (:func:`nudgeseg.robot.recording.camera_json`).

- **Intrinsics** come from every view (``cv2.calibrateCamera``) as an *undistorted*
  pinhole, because that is all :class:`~nudgeseg.geometry.CameraIntrinsics` and the
  method model: distortion is held at zero, so frames must come from an undistorted (or
  low-distortion) camera; the reprojection error says how well the model fits. Model
  ``full`` fits fx, fy, cx, cy and needs at least :data:`MIN_VIEWS_FULL` views; model
  ``simple`` fits one focal length (square pixels, principal point at the image centre)
  and works from a single tilted view; or the intrinsics are given and only the pose is
  estimated.
- **Table** comes from one view (the table view) by ``cv2.solvePnP`` on the board's
  corners. The world is the table: ``z = 0`` on the sheet, ``z`` up (towards the
  camera), origin at the centre of the board's inner corners, ``x`` along the board's
  columns as OpenCV orders them. The camera pose is camera-to-world in OpenCV axes, as
  :attr:`Frame.pose <nudgeseg.robot.interface.Frame.pose>` is.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from nudgeseg import io
from nudgeseg.geometry import CameraIntrinsics, TablePlane
from nudgeseg.robot.recording import camera_json

INTRINSICS_MODELS = ("full", "simple")  # fitted models; "fixed" means given
MIN_VIEWS_FULL = 3  # views for fx, fy, cx, cy: fewer make the fit degenerate
MAX_BOARD_SIDE = 64  # inner corners along one side of a board
# camera.json has no distortion: keep it at zero in the fit.
_ZERO_DISTORTION = (
    cv2.CALIB_ZERO_TANGENT_DIST | cv2.CALIB_FIX_K1 | cv2.CALIB_FIX_K2 | cv2.CALIB_FIX_K3
)


class CalibrationError(ValueError):
    """Calibration input that cannot be used; the message names the image or value."""


@dataclass(frozen=True)
class Calibration:
    """Intrinsics and table pose estimated from checkerboard views."""

    intrinsics: CameraIntrinsics
    pose: NDArray[np.float64]  # (4, 4) camera-to-world of the table view, world = table
    table_camera: TablePlane  # the table in the table view's camera frame, normal up
    camera_height_m: float  # distance of the table view's camera above the table, m
    model: str  # "full", "simple" or "fixed"
    views: int  # images used for the intrinsics (1 for fixed ones)
    table_view: int  # index into the images of the table view
    rms_px: float  # reprojection error of the intrinsics fit over all views, pixels
    table_rms_px: float  # reprojection error of the table view's pose, pixels

    @property
    def table(self) -> TablePlane:
        """The table in the world: ``z = 0``."""
        return TablePlane()


def parse_board(text: str) -> tuple[int, int]:
    """``"COLSxROWS"`` inner corners (OpenCV's pattern size) as ``(cols, rows)``."""
    m = re.fullmatch(r"\s*(\d+)\s*[xX×]\s*(\d+)\s*", text)
    if m is None:
        raise CalibrationError(
            f"--board {text!r} must be COLSxROWS, the inner corners of the board, e.g. 9x6"
        )
    cols, rows = int(m.group(1)), int(m.group(2))
    if not (3 <= cols <= MAX_BOARD_SIDE and 3 <= rows <= MAX_BOARD_SIDE):
        raise CalibrationError(
            f"--board {text!r}: inner corners must be 3 to {MAX_BOARD_SIDE} a side "
            "(a board of 10x7 squares has 9x6 inner corners)"
        )
    return cols, rows


def board_points(cols: int, rows: int, square_m: float) -> NDArray[np.float32]:
    """Inner corners ``(rows*cols, 3)`` in the board frame, OpenCV's order (row by row),
    centred on the board, metres."""
    gx, gy = np.meshgrid(
        (np.arange(cols) - (cols - 1) / 2.0) * square_m,
        (np.arange(rows) - (rows - 1) / 2.0) * square_m,
    )
    return np.stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)], axis=1).astype(np.float32)


def find_corners(image: NDArray[np.uint8], board: tuple[int, int]) -> NDArray[np.float32] | None:
    """Sub-pixel inner corners ``(rows*cols, 2)`` (u, v) of ``board`` in a grey image, or
    None if the whole board is not found."""
    ok, corners = cv2.findChessboardCornersSB(image, board, flags=cv2.CALIB_CB_NORMALIZE_IMAGE)
    if not ok:
        # The classic detector copes with some boards SB misses (e.g. narrow margins).
        ok, corners = cv2.findChessboardCorners(
            image, board, flags=cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
        )
        if not ok:
            return None
        crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_MAX_ITER, 50, 1e-3)
        corners = cv2.cornerSubPix(image, corners, (5, 5), (-1, -1), crit)
    return np.asarray(corners, dtype=np.float32).reshape(-1, 2)


def _rms(obj: NDArray[np.float32], uv: NDArray[np.float32], k: NDArray[np.float64],
         rvec: Any, tvec: Any) -> float:  # fmt: skip
    proj, _ = cv2.projectPoints(obj, rvec, tvec, k, None)
    return float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - uv) ** 2, axis=1))))


def calibrate(
    images: Sequence[NDArray[np.uint8]],
    *,
    board: tuple[int, int],
    square_m: float,
    table_view: int = -1,
    intrinsics: CameraIntrinsics | None = None,
    model: str = "full",
    names: Sequence[str] | None = None,
) -> Calibration:
    """Estimate intrinsics and the table plane from views of a checkerboard on the table.

    Parameters
    ----------
    images : grey ``(H, W)`` uint8 images, all of one size, each showing the whole board.
    board : ``(cols, rows)`` inner corners.
    square_m : side of a square, metres.
    table_view : index of the view whose camera pose is wanted (default the last).
    intrinsics : known intrinsics; then none are fitted (``model`` is ignored).
    model : ``"full"`` (fx, fy, cx, cy; at least :data:`MIN_VIEWS_FULL` views) or
        ``"simple"`` (one focal length, centred principal point; one view or more).
    names : what to call each image in messages (default ``image 0``, ...).

    Raises
    ------
    CalibrationError
        No images, images of different sizes, an image without the board (named), too
        few views for the model, a bad ``table_view``, ``square_m`` or ``model``.
    """
    _, label, table_view, (h, w) = _check_inputs(
        images, square_m, table_view, intrinsics, model, names
    )
    obj = board_points(*board, square_m)
    uvs = [_corners_or_raise(img, board, name) for name, img in zip(label, images, strict=True)]
    found, model, used, rms = _fit_intrinsics(obj, uvs, (w, h), intrinsics, model)
    return _table_pose(obj, uvs[table_view], found, label[table_view], model, used, table_view, rms)


def _check_inputs(
    images: Sequence[NDArray[np.uint8]],
    square_m: float,
    table_view: int,
    intrinsics: CameraIntrinsics | None,
    model: str,
    names: Sequence[str] | None,
) -> tuple[int, list[str], int, tuple[int, int]]:
    """The checks of :func:`calibrate`: (view count, names, table view index, (H, W))."""
    n = len(images)
    label = list(names) if names is not None else [f"image {i}" for i in range(n)]
    if n == 0:
        raise CalibrationError("no images given")
    if not (np.isfinite(square_m) and 0 < square_m < 1.0):
        raise CalibrationError(f"square size must be in (0, 1000) mm, got {square_m * 1000} mm")
    if not -n <= table_view < n:
        raise CalibrationError(f"table view {table_view} is not one of the {n} images")
    table_view %= n
    if intrinsics is None and model not in INTRINSICS_MODELS:
        raise CalibrationError(f"intrinsics model {model!r} is not one of {INTRINSICS_MODELS}")
    if intrinsics is None and model == "full" and n < MIN_VIEWS_FULL:
        raise CalibrationError(
            f"{n} image(s) are too few to fit fx, fy, cx, cy (at least {MIN_VIEWS_FULL} "
            "views of the board at different angles); give more, --fix-intrinsics FILE, "
            "or --intrinsics-model simple"
        )
    h, w = images[0].shape[:2]
    for name, img in zip(label, images, strict=True):
        if img.ndim != 2 or img.dtype != np.uint8:
            raise CalibrationError(
                f"{name}: must be a grey uint8 image, got {img.dtype} {img.shape}"
            )
        if img.shape != (h, w):
            raise CalibrationError(
                f"{name}: is {img.shape[1]}x{img.shape[0]} but {label[0]} is {w}x{h}"
            )
    if intrinsics is not None and (intrinsics.width, intrinsics.height) != (w, h):
        raise CalibrationError(
            f"the fixed intrinsics are for {intrinsics.width}x{intrinsics.height} images, "
            f"the images are {w}x{h}"
        )
    return n, label, table_view, (h, w)


def _corners_or_raise(
    img: NDArray[np.uint8], board: tuple[int, int], name: str
) -> NDArray[np.float32]:
    uv = find_corners(img, board)
    if uv is None:
        raise CalibrationError(
            f"{name}: no {board[0]}x{board[1]} checkerboard found (is all of it in view, "
            "and are COLSxROWS its inner corners?)"
        )
    return uv


def _fit_intrinsics(
    obj: NDArray[np.float32],
    uvs: list[NDArray[np.float32]],
    size: tuple[int, int],
    intrinsics: CameraIntrinsics | None,
    model: str,
) -> tuple[CameraIntrinsics, str, int, float]:
    """The intrinsics (fixed, or fitted by the model): (intrinsics, model, views, rms px)."""
    n, (w, h) = len(uvs), size
    if intrinsics is not None:
        k, used, rms, model = intrinsics.matrix, 1, float("nan"), "fixed"
    else:
        flags = _ZERO_DISTORTION
        k0 = None
        if model == "simple":
            f0 = float(max(w, h))
            k0 = np.array([[f0, 0.0, (w - 1) / 2.0], [0.0, f0, (h - 1) / 2.0], [0.0, 0.0, 1.0]])
            flags |= (
                cv2.CALIB_USE_INTRINSIC_GUESS | cv2.CALIB_FIX_PRINCIPAL_POINT
                | cv2.CALIB_FIX_ASPECT_RATIO
            )  # fmt: skip
        rms, k_fit, _, _, _ = cv2.calibrateCamera(
            [obj] * n, uvs, (w, h), k0, np.zeros(5), flags=flags
        )
        k, used, rms = np.asarray(k_fit, dtype=np.float64), n, float(rms)
        if not np.all(np.isfinite(k)) or k[0, 0] <= 0 or k[1, 1] <= 0:
            raise CalibrationError(f"the fit gave no usable intrinsics ({k.tolist()})")
    found = CameraIntrinsics(w, h, float(k[0, 0]), float(k[1, 1]), float(k[0, 2]), float(k[1, 2]))
    return found, model, used, rms


def _table_pose(
    obj: NDArray[np.float32],
    uv: NDArray[np.float32],
    found: CameraIntrinsics,
    name: str,
    model: str,
    used: int,
    table_view: int,
    rms: float,
) -> Calibration:
    """The table view's board pose (solvePnP) as the camera pose over the table."""
    ok, rvec, tvec = cv2.solvePnP(obj, uv, found.matrix, None, flags=cv2.SOLVEPNP_IPPE)
    if not ok:
        raise CalibrationError(f"{name}: the board's pose could not be estimated")
    rvec, tvec = cv2.solvePnPRefineLM(obj, uv, found.matrix, None, rvec, tvec)
    table_rms = _rms(obj, uv, found.matrix, rvec, tvec)
    r_cb, _ = cv2.Rodrigues(rvec)
    t_cb = np.asarray(tvec, dtype=np.float64).reshape(3)
    # World = board frame, turned over if need be so that z points to the camera.
    if (-(r_cb.T @ t_cb))[2] < 0:
        r_cb = r_cb @ np.diag([1.0, -1.0, -1.0])
    pose = np.eye(4)
    pose[:3, :3] = r_cb.T
    pose[:3, 3] = -(r_cb.T @ t_cb)
    up_cam = r_cb[:, 2]  # the table's up in the camera frame
    return Calibration(
        intrinsics=found,
        pose=pose,
        table_camera=TablePlane(
            (float(up_cam[0]), float(up_cam[1]), float(up_cam[2])), float(up_cam @ t_cb)
        ),
        camera_height_m=float(pose[2, 3]),
        model=model,
        views=used,
        table_view=table_view,
        rms_px=rms,
        table_rms_px=table_rms,
    )


def calibration_json(
    cal: Calibration, *, board: tuple[int, int], square_m: float, images: Sequence[str] = ()
) -> dict[str, Any]:
    """The ``camera.json`` of a calibration: the recordings' format (intrinsics, table,
    convention, one frame entry with the table view's pose) and a ``calibration`` key
    with how it was made and the table in the camera frame."""
    frames = [io.to_jsonable({"index": 0, "taken_by": "observe", "pose": cal.pose})]
    return camera_json(
        cal.intrinsics,
        cal.table,
        frames,
        calibration=io.to_jsonable(
            {
                "board": f"{board[0]}x{board[1]}",
                "square_mm": square_m * 1000.0,
                "model": cal.model,
                "views": cal.views,
                "images": list(images),
                "table_view": cal.table_view,
                "rms_px": None if not np.isfinite(cal.rms_px) else cal.rms_px,
                "table_rms_px": cal.table_rms_px,
                "camera_height_m": cal.camera_height_m,
                "table_camera": {
                    "normal": list(cal.table_camera.normal),
                    "offset": cal.table_camera.offset,
                    "convention": "normal . X = offset, X in the table view's camera frame "
                    "(OpenCV axes), normal pointing up from the table, metres",
                },
                "distortion": "none fitted: the intrinsics are an undistorted pinhole",
            }
        ),
    )


def write_calibration(
    path: str | Path,
    cal: Calibration,
    *,
    board: tuple[int, int],
    square_m: float,
    images: Sequence[str] = (),
) -> None:
    """Write :func:`calibration_json` to ``path`` atomically."""
    io.write_json(path, calibration_json(cal, board=board, square_m=square_m, images=images))
