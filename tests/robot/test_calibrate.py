"""Calibration from checkerboard images rendered in the simulator, against its truth."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from nudgeseg import io
from nudgeseg.cli import main
from nudgeseg.geometry import pixel_to_table
from nudgeseg.robot.calibrate import CalibrationError, calibrate, parse_board
from nudgeseg.robot.recording import read_camera_json
from nudgeseg.sim.checkerboard import CheckerboardViews, render_checkerboard_views

BOARD = (9, 6)
SQUARE_M = 0.03


@pytest.fixture(scope="module")
def views() -> CheckerboardViews:
    return render_checkerboard_views(board=BOARD, square_m=SQUARE_M, seed=1)


def _errors(cal, views: CheckerboardViews, view: int = -1) -> tuple[float, float, float]:
    """Normal error (degrees), camera height error (mm), worst focal error (%)."""
    pose = views.poses[view]
    up_true = pose[:3, :3].T @ np.array([0.0, 0.0, 1.0])  # table up in the camera frame
    n = np.asarray(cal.table_camera.normal)
    deg = float(np.degrees(np.arccos(np.clip(n @ up_true, -1.0, 1.0))))
    mm = 1000.0 * abs(-cal.table_camera.offset - pose[2, 3])
    k, t = cal.intrinsics, views.intrinsics
    pct = 100.0 * max(abs(k.fx / t.fx - 1.0), abs(k.fy / t.fy - 1.0))
    return deg, mm, pct


def test_full_model_recovers_the_simulated_table_and_focal_length(views) -> None:
    cal = calibrate(views.images, board=BOARD, square_m=SQUARE_M)
    deg, mm, pct = _errors(cal, views)
    print(f"full: normal {deg:.3f} deg, height {mm:.2f} mm, focal {pct:.2f} %")
    assert deg < 1.0 and mm < 2.0 and pct < 3.0
    assert abs(cal.camera_height_m - views.poses[-1][2, 3]) < 0.002
    assert cal.rms_px < 0.5 and cal.model == "full" and cal.views == len(views.images)
    # The pose puts the table at z = 0: the corners lifted from the image lie on a grid
    # of the board's square size.
    from nudgeseg.robot.calibrate import find_corners

    uv = find_corners(views.images[-1], BOARD)
    assert uv is not None
    pts = pixel_to_table(uv, cal.intrinsics, cal.pose)
    steps = np.linalg.norm(np.diff(pts.reshape(BOARD[1], BOARD[0], 3), axis=1), axis=2)
    assert np.all(np.abs(steps - SQUARE_M) < 0.001)


def test_simple_model_from_one_view_and_fixed_intrinsics(views) -> None:
    one = calibrate(views.images[-1:], board=BOARD, square_m=SQUARE_M, model="simple")
    deg, mm, pct = _errors(one, views)
    print(f"simple, 1 view: normal {deg:.3f} deg, height {mm:.2f} mm, focal {pct:.2f} %")
    assert deg < 1.0 and mm < 5.0 and pct < 3.0
    assert one.intrinsics.fx == one.intrinsics.fy
    fixed = calibrate(
        views.images[:1], board=BOARD, square_m=SQUARE_M, intrinsics=views.intrinsics,
        table_view=0,
    )  # fmt: skip
    deg, mm, pct = _errors(fixed, views, view=0)
    print(f"fixed intrinsics: normal {deg:.3f} deg, height {mm:.2f} mm")
    assert deg < 1.0 and mm < 2.0 and pct == 0.0 and fixed.model == "fixed"


def test_too_few_views_for_the_full_model_are_refused(views) -> None:
    with pytest.raises(CalibrationError, match="too few"):
        calibrate(views.images[:2], board=BOARD, square_m=SQUARE_M)


@pytest.mark.parametrize("text", ["9", "9x", "2x6", "9x0", "axb", "100x6"])
def test_bad_board_is_refused(text: str) -> None:
    with pytest.raises(CalibrationError, match="--board"):
        parse_board(text)


def test_cli_writes_a_camera_json_that_the_recording_reader_reads(views, tmp_path: Path) -> None:
    names = []
    for i, img in enumerate(views.images):
        io.write_png(tmp_path / f"b{i}.png", img)
        names.append(str(tmp_path / f"b{i}.png"))
    out = tmp_path / "camera.json"
    argv = ["calibrate", *names, "--board", "9x6", "--square-mm", "30", "--out", str(out)]
    assert main(argv) == 0
    cam = read_camera_json(out)
    assert cam.table.normal == (0.0, 0.0, 1.0) and cam.table.offset == 0.0
    assert abs(cam.intrinsics.fx / views.intrinsics.fx - 1.0) < 0.03
    assert abs(cam.poses[0][2, 3] - views.poses[-1][2, 3]) < 0.002
    # --fix-intrinsics reads that file back; --table-view picks another image.
    out2 = tmp_path / "camera2.json"
    argv2 = [
        "calibrate", names[0], "--board", "9x6", "--square-mm", "30", "--out", str(out2),
        "--fix-intrinsics", str(out), "--table-view", "0",
    ]  # fmt: skip
    assert main(argv2) == 0
    cam2 = read_camera_json(out2)
    assert cam2.intrinsics == cam.intrinsics
    assert abs(cam2.poses[0][2, 3] - views.poses[0][2, 3]) < 0.002


def test_cli_bad_input_exits_2_with_one_line_naming_the_problem(
    views, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    good = tmp_path / "good.png"
    io.write_png(good, views.images[-1])
    blank = tmp_path / "blank.png"
    io.write_png(blank, np.full((600, 800), 128, dtype=np.uint8))
    broken = tmp_path / "broken.png"
    broken.write_bytes(b"not a png")
    out = tmp_path / "camera.json"
    base = ["--square-mm", "30", "--out", str(out)]
    cases = [
        ([str(good), str(blank), str(good), "--board", "9x6", *base], "blank.png"),
        ([str(good), str(broken), "--board", "9x6", *base], "broken.png"),
        ([str(tmp_path / "missing.png"), "--board", "9x6", *base], "missing.png"),
        ([str(good), "--board", "9x6", *base], "too few"),
        ([str(good), "--board", "nine", *base], "--board"),
        ([str(good), "--board", "9x6", *base, "--table-view", "3"], "--table-view"),
        ([str(good), "--board", "9x6", "--square-mm", "nan", "--out", str(out)], "square-mm"),
    ]
    for argv, named in cases:
        assert main(["calibrate", *argv]) == 2, argv
        lines = capsys.readouterr().err.strip().splitlines()
        # argparse's refusals (as for every command) put the usage before the line.
        assert named in lines[-1] and (len(lines) == 1 or lines[0].startswith("usage:")), lines
    assert not out.exists()
