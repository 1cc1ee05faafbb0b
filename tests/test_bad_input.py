"""A catalogue of hostile input: every case is refused before any work, with the exit
status of bad input (2), one line naming the problem, and nothing that existed changed.

Most cases call :func:`nudgeseg.cli.main` in this process (fast); the ``MUJOCO_GL``
cases need a fresh interpreter (``import mujoco`` reads the variable once).
"""

from __future__ import annotations

import json
import os
import re
import struct
import subprocess
import sys
import zlib
from pathlib import Path

import numpy as np
import pytest

from nudgeseg import io
from nudgeseg.cli import main
from nudgeseg.eval.methods import EvalSettings
from nudgeseg.eval.runner import RESULTS_NAME, Block, ResultsFile, run_eval
from nudgeseg.sim.objects import (
    ObjectFolderError,
    load_texture,
    resolve_object_set,
    scan_object_folder,
)
from nudgeseg.sim.world import CameraConfig, WorldConfig

ROOT = Path(__file__).resolve().parents[1]
SMALL = ["--width", "160", "--height", "120", "--max-nudges", "2"]


def _snapshot(root: Path) -> dict[str, tuple[int, bytes | None]]:
    """Every path under ``root`` with its mode and (for files) its bytes."""
    out: dict[str, tuple[int, bytes | None]] = {}
    for p in sorted(root.rglob("*")):
        out[str(p.relative_to(root))] = (p.stat().st_mode, p.read_bytes() if p.is_file() else None)
    return out


def _png_header(path: Path, width: int, height: int) -> None:
    """A PNG whose header claims ``width x height`` (no pixel data: cheap to write)."""

    def chunk(kind: bytes, data: bytes) -> bytes:
        return (
            struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))
        )

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IEND", b""))


def _cube(folder: Path, meta: dict[str, object] | str | None = None) -> Path:
    """An object folder with one small cube (and ``object.json`` if given)."""
    sub = folder / "cube"
    sub.mkdir(parents=True)
    v = [(x, y, z) for x in (0, 0.03) for y in (0, 0.03) for z in (0, 0.03)]
    faces = [(1, 2, 4), (1, 4, 3), (5, 7, 8), (5, 8, 6), (1, 5, 6), (1, 6, 2)]
    faces += [(3, 4, 8), (3, 8, 7), (1, 3, 7), (1, 7, 5), (2, 6, 8), (2, 8, 4)]
    text = "".join(f"v {a} {b} {c}\n" for a, b, c in v) + "".join(
        f"f {a} {b} {c}\n" for a, b, c in faces
    )
    (sub / "cube.obj").write_text(text)
    if meta is not None:
        (sub / "object.json").write_text(meta if isinstance(meta, str) else json.dumps(meta))
    return folder


@pytest.fixture
def world(tmp_path: Path) -> Path:
    """A folder with things a careless run could destroy."""
    (tmp_path / "a_file").write_text("precious\n")
    done = tmp_path / "done_run"
    done.mkdir()
    (done / "final.png").write_bytes(b"old picture")
    (done / "notes.txt").write_text("mine, not nudgeseg's\n")
    evald = tmp_path / "eval_run"
    evald.mkdir()
    (tmp_path / "img1.png").write_bytes(b"")
    io.write_png(tmp_path / "tiny.png", np.zeros((1, 1), np.uint8))
    io.write_png(tmp_path / "small.png", np.zeros((32, 32), np.uint8))
    io.write_png(tmp_path / "other.png", np.zeros((40, 32), np.uint8))
    _cube(tmp_path / "inf_mass", '{"mass_kg": Infinity}')
    _cube(tmp_path / "nan_scale", '{"scale": NaN}')
    _cube(tmp_path / "bool_mass", {"mass_kg": True})
    bomb = _cube(tmp_path / "bomb")
    _png_header(bomb / "cube" / "skin.png", 30000, 30000)
    return tmp_path


# (name, argv with {w} for the fixture folder, pattern the last stderr line must match)
CASES: list[tuple[str, list[str], str]] = [
    ("seed negative", ["run", "--seed", "-1", "--out", "{w}/r"], r"argument --seed: .*got -1"),
    ("seed not integer", ["run", "--seed", "1.5", "--out", "{w}/r"], r"argument --seed: .*'1.5'"),
    ("seed huge", ["run", "--seed", str(2**64), "--out", "{w}/r"], r"argument --seed: "),
    ("count zero", ["run", "--count", "0", "--out", "{w}/r"], r"argument --count: .*\[1, 30\]"),
    ("count 1000", ["run", "--count", "1000", "--out", "{w}/r"], r"argument --count: "),
    ("noise nan", ["run", "--noise", "nan", "--out", "{w}/r"], r"argument --noise: .*finite"),
    ("noise inf", ["run", "--noise", "inf", "--out", "{w}/r"], r"argument --noise: .*'inf'"),
    ("noise negative", ["run", "--noise", "-1", "--out", "{w}/r"], r"argument --noise: "),
    ("blur nan", ["run", "--blur", "nan", "--out", "{w}/r"], r"argument --blur: .*'nan'"),
    ("blur inf", ["run", "--blur", "inf", "--out", "{w}/r"], r"argument --blur: .*'inf'"),
    ("width tiny", ["run", "--width", "8", "--out", "{w}/r"], r"argument --width: .*got 8"),
    ("width huge", ["run", "--width", "10000", "--out", "{w}/r"], r"argument --width: "),
    ("height huge", ["run", "--height", "7500", "--out", "{w}/r"], r"argument --height: "),
    (
        "too many pixels",
        ["run", "--width", "4096", "--height", "4096", "--out", "{w}/r"],
        r"camera size 4096x4096 is too large",
    ),
    (
        "distance zero",
        ["run", "--camera-distance", "0", "--out", "{w}/r"],
        r"argument --camera-distance: ",
    ),
    (
        "distance inf",
        ["run", "--camera-distance", "inf", "--out", "{w}/r"],
        r"argument --camera-distance: .*'inf'",
    ),
    ("budget zero", ["run", "--max-nudges", "0", "--out", "{w}/r"], r"argument --max-nudges: "),
    ("budget 1e9", ["run", "--max-nudges", "1e9", "--out", "{w}/r"], r"argument --max-nudges: "),
    ("robot unknown", ["run", "--robot", "heli", "--out", "{w}/r"], r"argument --robot: .*'heli'"),
    ("objects empty", ["run", "--objects", "", "--out", "{w}/r"], r"the object set is empty"),
    ("objects unknown", ["run", "--objects", "legos", "--out", "{w}/r"], r"unknown object set"),
    (
        "objects missing folder",
        ["run", "--objects", "./no/such/folder", "--out", "{w}/r"],
        r"object folder no/such/folder does not exist",
    ),
    (
        "mass Infinity",
        ["run", "--objects", "{w}/inf_mass", "--out", "{w}/r"],
        r"mass_kg must be a finite number.*Infinity|mass_kg must be a finite number.*inf",
    ),
    (
        "scale NaN",
        ["run", "--objects", "{w}/nan_scale", "--out", "{w}/r"],
        r"scale must be a positive number, got nan",
    ),
    (
        "mass true",
        ["run", "--objects", "{w}/bool_mass", "--out", "{w}/r"],
        r"mass_kg must be a finite number",
    ),
    (
        "texture bomb",
        ["run", "--objects", "{w}/bomb", "--count", "1", "--out", "{w}/r", *SMALL],
        r"skin.png: texture is too large to decode safely .*900000000 pixels.*16384 texels",
    ),
    ("out is a file", ["run", "--out", "{w}/a_file"], r"--out .*a_file exists and is not a folder"),
    (
        "out below a file",
        ["run", "--out", "{w}/a_file/sub"],
        r"--out .*a_file/sub cannot be created: .*a_file is not a folder",
    ),
    (
        "out not empty",
        ["run", "--out", "{w}/done_run"],
        r"--out .*done_run is not empty.*--overwrite",
    ),
    (
        "overwrite foreign files",
        ["run", "--out", "{w}/done_run", "--overwrite"],
        r"holds files nudgeseg run did not write \(notes.txt\)",
    ),
    (
        "camera move nan",
        ["scene", "--camera-move", "nan", "0", "0", "--out", "{w}/s"],
        r"argument --camera-move: .*'nan'",
    ),
    (
        "camera move far",
        ["scene", "--camera-move", "5", "0", "0", "--out", "{w}/s"],
        r"argument --camera-move: .*\[-1, 1\]",
    ),
    ("scene out is a file", ["scene", "--out", "{w}/a_file"], r"exists and is not a folder"),
    (
        "trials zero",
        ["eval", "--sequence", "rocks", "--trials", "0", "--out", "{w}/e"],
        r"--trials",
    ),
    (
        "trials 1e9",
        ["eval", "--sequence", "rocks", "--trials", "1e9", "--out", "{w}/e"],
        r"argument --trials: .*'1e9'",
    ),
    (
        "trials a billion",
        ["eval", "--sequence", "rocks", "--trials", "1000000000", "--out", "{w}/e"],
        r"argument --trials: .*\[1, 100000\]",
    ),
    (
        "workers zero",
        ["eval", "--sequence", "rocks", "--workers", "0", "--out", "{w}/e"],
        r"argument --workers: ",
    ),
    (
        "workers 1e5",
        ["eval", "--sequence", "rocks", "--workers", "100000", "--out", "{w}/e"],
        r"argument --workers: ",
    ),
    ("sequence empty", ["eval", "--sequence", ",", "--out", "{w}/e"], r"names no sequence"),
    ("no sequence", ["eval", "--out", "{w}/e"], r"give --sequence NAME"),
    (
        "method unknown",
        ["eval", "--sequence", "rocks", "--methods", "bogus", "--out", "{w}/e"],
        r"bogus",
    ),
    (
        "noise setting bad",
        ["eval", "--sequence", "rocks", "--noise", "Mnan", "--out", "{w}/e"],
        r"Mnan",
    ),
    ("eval out is a file", ["eval", "--sequence", "rocks", "--out", "{w}/a_file"], r"a_file"),
    (
        "eval width nan",
        ["eval", "--sequence", "rocks", "--width", "nan", "--out", "{w}/e"],
        r"--width",
    ),
    ("report missing", ["report", "{w}/no_run"], r"does not exist"),
    ("gallery negative", ["report", "{w}/eval_run", "--gallery-limit", "-1"], r"--gallery-limit"),
    (
        "flow 1x1",
        ["flow", "{w}/tiny.png", "{w}/tiny.png", "--method", "dis", "--out", "{w}/f"],
        r"tiny.png is 1x1: flow needs at least 16x16",
    ),
    (
        "flow sizes differ",
        ["flow", "{w}/small.png", "{w}/other.png", "--method", "dis", "--out", "{w}/f"],
        r"same size",
    ),
    (
        "flow empty file",
        ["flow", "{w}/img1.png", "{w}/small.png", "--method", "dis", "--out", "{w}/f"],
        r"could not be decoded",
    ),
    (
        "flow out is a file",
        ["flow", "{w}/small.png", "{w}/small.png", "--out", "{w}/a_file"],
        r"a_file",
    ),
    ("train minutes nan", ["train-flow", "--out", "{w}/w.pt", "--minutes", "nan"], r"--minutes"),
    ("train minutes zero", ["train-flow", "--out", "{w}/w.pt", "--minutes", "0"], r"--minutes"),
    (
        "train out is a folder",
        ["train-flow", "--out", "{w}/done_run", "--minutes", "1"],
        r"done_run is a folder",
    ),
]


@pytest.mark.parametrize(("name", "argv", "pattern"), CASES, ids=[c[0] for c in CASES])
def test_the_cli_refuses_bad_input(
    name: str,
    argv: list[str],
    pattern: str,
    world: Path,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.chdir(world)
    before = _snapshot(world)
    code = main([a.replace("{w}", str(world)) for a in argv])
    err = capsys.readouterr().err
    assert code == 2, err
    assert "Traceback" not in err
    lines = [line for line in err.splitlines() if line.strip()]
    # One line says it all (argparse prints its usage above it).
    assert lines and lines[-1].startswith(f"nudgeseg {argv[0]}: error: "), lines[-1:]
    assert re.search(pattern, lines[-1]), lines[-1]
    assert _snapshot(world) == before


# ---------------------------------------------------------------- library entry points


@pytest.mark.parametrize(
    ("kwargs", "pattern"),
    [
        ({"noise_std": float("nan")}, "noise_std must be a finite number"),
        ({"blur_px": float("inf")}, "blur_px must be a finite number"),
        ({"width": 800.5}, "width must be an integer"),
        ({"width": 10000, "height": 7500}, "too large"),
        ({"hfov_deg": float("nan")}, "hfov_deg"),
        ({"noise_std": 1e6}, "at most 255"),
    ],
)
def test_camera_config_refuses_bad_numbers(kwargs: dict[str, object], pattern: str) -> None:
    with pytest.raises(ValueError, match=pattern):
        CameraConfig(**kwargs).validate()  # type: ignore[arg-type]


def test_world_config_refuses_nan_anywhere() -> None:
    with pytest.raises(ValueError, match="friction must be a finite number"):
        WorldConfig(friction=float("nan")).validate()


def test_object_folders_refuse_non_finite_and_huge(world: Path) -> None:
    with pytest.raises(ObjectFolderError, match="mass_kg must be a finite number"):
        scan_object_folder(world / "inf_mass")
    with pytest.raises(ObjectFolderError, match="too large to decode safely"):
        load_texture(world / "bomb" / "cube" / "skin.png")
    _png_header(world / "long.png", 20000, 100)  # few pixels, but one side too long
    with pytest.raises(ObjectFolderError, match="texture is 20000x100 texels; at most 16384"):
        load_texture(world / "long.png")
    with pytest.raises(ValueError, match="empty"):
        resolve_object_set("  ")


def test_run_eval_refuses_huge_requests_before_any_work(tmp_path: Path) -> None:
    block = [Block(("rocks",), ("nudgeseg",))]
    with pytest.raises(ValueError, match=r"trials must be in \[1, 100000\]"):
        run_eval(tmp_path / "e", block, trials=10**9, progress=False)
    with pytest.raises(ValueError, match="workers must be in"):
        run_eval(tmp_path / "e", block, trials=1, workers=0, progress=False)
    bad = EvalSettings(world=WorldConfig(camera=CameraConfig(noise_std=float("nan"))))
    with pytest.raises(ValueError, match="noise_std"):
        run_eval(tmp_path / "e", block, trials=1, settings=bad, progress=False)
    assert not (tmp_path / "e").exists()


def test_check_output_dir_refuses_a_full_disk(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import shutil

    usage = shutil.disk_usage(tmp_path)
    monkeypatch.setattr(shutil, "disk_usage", lambda _p: usage._replace(free=5_000_000))
    with pytest.raises(ValueError, match=r"not enough free space, 5.0 MB free .* about 100 MB"):
        io.check_output_dir(tmp_path / "x", need_bytes=100_000_000)
    assert not (tmp_path / "x").exists()


# ------------------------------------------------------------------- results.jsonl


def test_report_names_unreadable_and_repeated_lines_on_the_terminal(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    row = {"sequence": "rocks", "trial": 0, "method": "nudgeseg", "noise": "none"}
    rf = ResultsFile(tmp_path / RESULTS_NAME)
    rf.append([row | {"status": "ok", "iou": 0.5}])
    rf.append([row | {"status": "ok", "iou": 1.0}])  # appended by hand with a valid key
    with open(rf.path, "a") as f:
        f.write('{"sequence": "rocks", "trial": 1, "meth')  # truncated last line
    latest = rf.latest()
    assert latest[("rocks", 0, "nudgeseg", "none")]["iou"] == 0.5  # the real trial counts
    assert rf.bad_lines == [3] and rf.duplicates == [2]
    main(["report", str(tmp_path)])
    err = capsys.readouterr().err
    assert "1 unreadable line(s) skipped (line 3)" in err
    assert "1 repeated line(s) of an already finished trial ignored (line 2)" in err


# ----------------------------------------------------------------------- MUJOCO_GL


def _cli(*argv: str, gl: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    env = dict(os.environ, MUJOCO_GL=gl, PYTHONPATH=str(ROOT / "src"))
    return subprocess.run(
        [sys.executable, "-m", "nudgeseg.cli", *argv],
        env=env,
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=120,
    )


def test_a_bad_mujoco_gl_breaks_only_the_commands_that_render(world: Path) -> None:
    row = {"sequence": "rocks", "trial": 0, "method": "nudgeseg", "noise": "none", "iou": 0.5}
    ResultsFile(world / "eval_run" / RESULTS_NAME).append([row | {"status": "ok"}])
    report = _cli("report", "eval_run", gl="bogus", cwd=world)
    assert report.returncode == 0, report.stderr
    assert "Traceback" not in report.stderr


@pytest.mark.slow
def test_a_bad_mujoco_gl_is_named_by_the_commands_that_render(world: Path) -> None:
    shown = _cli("--help", gl="bogus", cwd=world)
    assert shown.returncode == 0 and "nudgeseg" in shown.stdout, shown.stderr
    before = _snapshot(world)
    done = _cli("run", "--out", "r", *SMALL, gl="bogus", cwd=world)
    assert done.returncode == 2
    last = done.stderr.strip().splitlines()[-1]
    assert "MUJOCO_GL='bogus' cannot render" in last and "values that work here: egl" in last
    assert "Traceback" not in done.stderr
    assert _snapshot(world) == before


def test_an_animation_keeps_its_frames_and_refuses_a_wrong_shape(tmp_path: Path) -> None:
    import imageio.v3 as iio

    frames = np.zeros((3, 40, 60, 3), np.uint8)
    frames[0, :, :30] = (200, 30, 30)
    frames[1, 10:30, 20:40] = (30, 200, 30)
    frames[2] = np.linspace(0, 255, 60, dtype=np.uint8)[None, :, None]
    io.write_gif(tmp_path / "run.gif", frames, duration_ms=300)
    back = np.asarray(iio.imread(tmp_path / "run.gif", index=None))[..., :3]
    assert back.shape == frames.shape
    assert np.abs(back.astype(int) - frames.astype(int)).mean() < 4.0
    with pytest.raises(ValueError, match=r"\(N, H, W, 3\) uint8.*\(40, 60\)"):
        io.write_gif(tmp_path / "bad.gif", frames[0, ..., 0])
