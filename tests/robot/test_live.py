"""``nudgeseg live`` on an image sequence laid out from a recording: the same run as
``nudgeseg segment`` on that recording, and bad cameras refused in one line."""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "perception"))
from fake_robot import FakeRobot  # noqa: E402

from nudgeseg import io  # noqa: E402
from nudgeseg.cli import EXIT_BAD_INPUT, main  # noqa: E402
from nudgeseg.eval.live import run_live  # noqa: E402
from nudgeseg.eval.segment import segment_recording  # noqa: E402
from nudgeseg.perception.flow import make_flow_estimator  # noqa: E402
from nudgeseg.perception.loop import NudgeSegConfig, run_nudgeseg  # noqa: E402
from nudgeseg.perception.pile import PileConfig  # noqa: E402
from nudgeseg.perception.policy import PolicyConfig  # noqa: E402
from nudgeseg.robot.live import LiveRobot, StillnessConfig, load_camera_json, moved  # noqa: E402
from nudgeseg.robot.recording import RecordingRobot, load_recording  # noqa: E402

BUDGET = 6
# The fake pile's settings of tests/perception/test_loop.py (blobs ~50 px across at
# 1000 px/m) and the paper's policy; with them and seed 2 every nudge touches a blob
# and the run finds 3.
CONFIG = NudgeSegConfig(
    camera_translation_m=(0.015, 0.0, 0.0),
    camera_baseline_ratio=None,
    pile=PileConfig(border_px=12),
    first_nudge_distance_m=0.012,
    policy=PolicyConfig(distance_m=0.012, boundary_offset_px=4.0),
    max_nudges=BUDGET,
).without("explore-policy", "belief-verification")


@pytest.fixture(scope="module")
def recorded(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("live") / "recording"
    # A scene in which every nudge touches a blob (test_live_on_a_sequence_...).
    fake = FakeRobot(n_blobs=3, seed=6)
    robot = RecordingRobot(fake, out, labels_of=lambda i: fake.labels(), source={"seed": 0})
    run_nudgeseg(robot, make_flow_estimator("dis"), config=CONFIG, seed=0)
    return out


@pytest.fixture(scope="module")
def segmented(recorded: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("seg") / "out"
    segment_recording(load_recording(recorded), config=CONFIG, seed=0, out=out)
    return out


@pytest.fixture(scope="module")
def segmented_cli(recorded: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("seg") / "out"
    argv = ["segment", str(recorded), "--out", str(out), "--seed", "0"]
    assert main([*argv, "--max-nudges", str(BUDGET)]) == 0
    return out


def _sequence(recorded: Path, folder: Path, *, hold: int = 0) -> str:
    """The recording's frames as ``folder/%06d.png``; with ``hold``, each frame after
    the first follows a frame of motion and is held ``hold + 1`` times, and the first
    is held ``hold + 1`` times, as a camera watching a person would see them."""
    folder.mkdir()
    frames = [f.frame.image for f in load_recording(recorded).frames]
    seq: list[np.ndarray] = []
    rng = np.random.default_rng(0)
    for n, img in enumerate(frames):
        if hold and n > 0:
            seq.append(rng.integers(0, 256, img.shape, dtype=np.uint8))  # the hand in view
        seq += [img] * (hold + 1 if hold else 1)
    for n, img in enumerate(seq):
        io.write_png(folder / f"{n:06d}.png", img)
    return str(folder / "%06d.png")


def _live(tmp_path: Path, camera: str, camera_json: Path, *extra: str) -> int:
    argv = ["live", "--camera", camera, "--camera-json", str(camera_json)]
    return main([*argv, "--out", str(tmp_path / "out"), "--seed", "0",
                 "--max-nudges", str(BUDGET), *extra])  # fmt: skip


def _live_api(tmp_path: Path, camera: str, recorded: Path, still_frames: int) -> Path:
    out = tmp_path / "out"
    robot = LiveRobot(
        camera, load_camera_json(recorded / "camera.json"), out,
        stillness=StillnessConfig(still_frames=still_frames), say=lambda s: None,
    )  # fmt: skip
    run_live(robot, out, config=CONFIG, seed=0)
    robot.close()
    return out


def _assert_same_run(
    live_out: Path,
    segmented: Path,
    recorded: Path,
    *,
    min_segments: int = 3,
    same_moves: bool = True,
) -> None:
    got = io.read_labels(live_out / "labels.png")
    want = io.read_labels(segmented / "labels.png")
    assert len(np.unique(got[got > 0])) >= min_segments  # a real segmentation
    np.testing.assert_array_equal(got, want)
    result = json.loads((live_out / "result.json").read_text())
    assert result["nudges"] == json.loads((segmented / "result.json").read_text())["nudges"]
    for name in ("final.png", "run.gif", "steps.json", "instruction.png"):
        assert (live_out / name).is_file(), name
    # The live run's own recording holds the same frames (those it used: a run that
    # verifies early stops before the recording ends), and the nudges as asked.
    again = load_recording(live_out / "recording")
    original = load_recording(recorded)
    assert len(again.frames) == 2 + result["nudges"] <= len(original.frames)
    for a, b in zip(again.frames, original.frames, strict=False):
        assert a.taken_by == b.taken_by
        np.testing.assert_array_equal(a.frame.image, b.frame.image)
        if not same_moves:
            continue
        np.testing.assert_allclose(a.frame.pose, b.frame.pose, atol=1e-9)  # commanded moves
    for n, m in zip(again.nudges, original.nudges, strict=False):
        assert n.contact and n.pushed_m == n.distance_m
        if same_moves:
            np.testing.assert_allclose(n.point_px, m.point_px, atol=1e-6)
            assert n.distance_m == m.distance_m


def test_live_on_a_sequence_of_a_recording_gives_the_segment_labels(
    recorded: Path, segmented: Path, tmp_path: Path
) -> None:
    # A person gives no contact feedback: live reports contact on every nudge, so the
    # comparison needs a recording in which every nudge touched something.
    assert all(n.contact for n in load_recording(recorded).nudges)
    camera = _sequence(recorded, tmp_path / "frames")
    _assert_same_run(_live_api(tmp_path, camera, recorded, 0), segmented, recorded)


def test_the_stillness_wait_skips_motion_and_takes_the_frame_at_rest(
    recorded: Path, segmented: Path, tmp_path: Path
) -> None:
    camera = _sequence(recorded, tmp_path / "frames", hold=3)
    _assert_same_run(_live_api(tmp_path, camera, recorded, 3), segmented, recorded)


def test_the_live_command_matches_the_segment_command(
    recorded: Path, segmented_cli: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    camera = _sequence(recorded, tmp_path / "frames")
    assert _live(tmp_path, camera, recorded / "camera.json", "--still-frames", "0") == 0
    out = capsys.readouterr().out
    assert "push from pixel" in out and "move the camera by x +" in out
    # The command's default settings are not the fake pile's: other camera move and
    # nudges than recorded (poses are the commanded ones), and fewer segments.
    _assert_same_run(tmp_path / "out", segmented_cli, recorded, min_segments=0, same_moves=False)


def test_frame_differencing_ignores_noise_and_sees_motion() -> None:
    rng = np.random.default_rng(0)
    a = rng.integers(50, 200, (60, 80), dtype=np.uint8)
    noisy = np.clip(a + rng.normal(0, 2, a.shape), 0, 255).astype(np.uint8)
    cfg = StillnessConfig()
    assert not moved(a, noisy, cfg)
    hand = a.copy()
    hand[10:30, 10:30] = 255 - hand[10:30, 10:30]
    assert moved(a, hand, cfg)


def _bad(tmp_path: Path, capsys: pytest.CaptureFixture[str], camera: str, cj: Path) -> str:
    assert _live(tmp_path, camera, cj, "--still-frames", "0") == EXIT_BAD_INPUT
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    assert not (tmp_path / "out").exists()  # refused before anything is written
    return err


def test_bad_cameras_and_camera_json_exit_2_in_one_line(
    recorded: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    cj = recorded / "camera.json"
    camera = _sequence(recorded, tmp_path / "frames")
    err = _bad(tmp_path, capsys, str(tmp_path / "nothing" / "%06d.png"), cj)
    assert "no image file matches the pattern" in err
    err = _bad(tmp_path, capsys, "97", cj)
    assert "--camera 97" in err and "does not open" in err
    no_k = tmp_path / "no_k.json"
    cam = json.loads(cj.read_text())
    no_k.write_text(json.dumps({k: v for k, v in cam.items() if k != "intrinsics"}))
    assert "no 'intrinsics'" in _bad(tmp_path, capsys, camera, no_k)
    small = tmp_path / "small.json"
    small.write_text(json.dumps(cam | {"intrinsics": cam["intrinsics"] | {"width": 100}}))
    err = _bad(tmp_path, capsys, camera, small)
    assert "frame 0 is 320x240" in err and "100x240" in err
    shutil.rmtree(tmp_path / "frames")


@pytest.mark.slow
def test_a_simulator_recording_played_through_live_gives_the_segment_labels(
    tmp_path: Path,
) -> None:
    """The issue's check: a MuJoCo run recorded with --record, laid out as an image
    sequence and run through `live`, gives the labels `segment` gives on the recording.
    (The scene is one whose pushes all touch something: a person reports no contact, so
    live counts every push as a contact.)"""
    scene = ["--objects", "rocks", "--width", "400", "--height", "300", "--seed", "3"]
    run, rec, seg = tmp_path / "run", tmp_path / "rec", tmp_path / "seg"
    budget = ["--max-nudges", "4"]
    assert main(["run", *scene, *budget, "--out", str(run), "--record", str(rec)]) == 0
    assert all(n.contact for n in load_recording(rec).nudges)
    assert main(["segment", str(rec), "--out", str(seg)]) == 0
    camera = _sequence(rec, tmp_path / "frames")
    argv = ["live", "--camera", camera, "--camera-json", str(rec / "camera.json")]
    out = tmp_path / "live"
    assert main([*argv, "--out", str(out), "--still-frames", "0", "--seed", "3", *budget]) == 0
    got, want = io.read_labels(out / "labels.png"), io.read_labels(seg / "labels.png")
    assert got.any()
    np.testing.assert_array_equal(got, want)
    np.testing.assert_array_equal(want, io.read_labels(run / "labels.png"))
