"""Recordings and their replay: what is written is what is read, a replay of a run
decides as the run did, and bad recordings are refused in one line naming the file."""

from __future__ import annotations

import dataclasses
import json
import shutil
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "perception"))
from fake_robot import FakeRobot  # noqa: E402

from nudgeseg import io  # noqa: E402
from nudgeseg.cli import EXIT_BAD_INPUT, main  # noqa: E402
from nudgeseg.perception.flow import make_flow_estimator  # noqa: E402
from nudgeseg.perception.loop import NudgeSegConfig, NudgeSegResult, run_nudgeseg  # noqa: E402
from nudgeseg.robot.recording import (  # noqa: E402
    FORMAT,
    VERSION,
    RecordingError,
    RecordingRobot,
    load_recording,
)
from nudgeseg.robot.replay import ReplayError, ReplayRobot  # noqa: E402

CONFIG = dataclasses.replace(NudgeSegConfig(), max_nudges=4)


def _record(out: Path) -> tuple[FakeRobot, RecordingRobot, NudgeSegResult]:
    fake = FakeRobot(n_blobs=3, seed=1)
    robot = RecordingRobot(fake, out, labels_of=lambda i: fake.labels(), source={"seed": 0})
    result = run_nudgeseg(robot, make_flow_estimator("dis"), config=CONFIG, seed=0)
    return fake, robot, result


@pytest.fixture(scope="module")
def recorded(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, NudgeSegResult]:
    out = tmp_path_factory.mktemp("rec") / "recording"
    _, _, result = _record(out)
    return out, result


def test_a_recording_holds_every_frame_and_nudge_exactly(tmp_path: Path) -> None:
    out = tmp_path / "rec"
    frames: list = []
    fake = FakeRobot(n_blobs=2, seed=3)
    robot = RecordingRobot(fake, out, labels_of=lambda i: fake.labels())
    frames.append(robot.observe())
    frames.append(robot.move_camera(np.array([0.01, 0.0, 0.0])))
    report = robot.nudge(np.array([100.0, 120.0]), np.array([1.0, 0.2]), 0.02)
    frames.append(report.frame)

    rec = load_recording(out)
    meta = json.loads((out / "recording.json").read_text())
    assert (meta["format"], meta["version"]) == (FORMAT, VERSION)
    assert [f.taken_by for f in rec.frames] == ["observe", "move_camera", "nudge"]
    for got, want in zip(rec.frames, frames, strict=True):
        assert np.array_equal(got.frame.image, want.image)
        assert np.array_equal(got.frame.pose, want.pose)  # exact, not close
        assert (got.frame.index, got.frame.intrinsics, got.frame.table) == (
            want.index,
            want.intrinsics,
            want.table,
        )
    np.testing.assert_array_equal(rec.frames[1].translation, [0.01, 0.0, 0.0])
    (n,) = rec.nudges
    assert (n.before, n.after, n.contact) == (1, 2, report.contact)
    np.testing.assert_array_equal(n.start_world, report.start_world)
    np.testing.assert_array_equal(n.direction_px, [1.0, 0.2])
    assert n.pushed_m == report.pushed_m and n.distance_m == 0.02
    assert np.array_equal(rec.labels[2], fake.labels())


def test_a_replay_decides_as_the_recorded_run_did(recorded: tuple[Path, NudgeSegResult]) -> None:
    out, first = recorded
    robot = ReplayRobot(out)
    again = run_nudgeseg(robot, make_flow_estimator("dis"), config=CONFIG, seed=0)
    assert first.n_nudges >= 2
    assert np.array_equal(again.labels, first.labels)
    assert again.termination == first.termination
    assert len(robot.log) == first.n_nudges and all(n.same for n in robot.log)
    assert robot.frames_left == 0


def test_a_replay_logs_a_nudge_other_than_the_recorded_one(
    recorded: tuple[Path, NudgeSegResult],
) -> None:
    robot = ReplayRobot(recorded[0])
    robot.observe()
    robot.move_camera(np.zeros(3))
    report = robot.nudge(np.array([1.0, 2.0]), np.array([0.0, 1.0]), 0.5)
    assert report.frame.index == 2
    (n,) = robot.log
    assert not n.same
    np.testing.assert_array_equal(n.asked_point_px, [1.0, 2.0])
    assert n.recorded_distance_m != 0.5


def test_a_replay_refuses_to_go_past_the_end_or_off_the_recorded_calls(
    recorded: tuple[Path, NudgeSegResult],
) -> None:
    robot = ReplayRobot(recorded[0])
    with pytest.raises(ReplayError, match=r"taken by observe\(\), not nudge\(\)"):
        robot.nudge(np.zeros(2), np.array([1.0, 0.0]), 0.01)
    robot.observe()
    robot.move_camera(np.zeros(3))
    while robot.frames_left:
        robot.nudge(np.zeros(2), np.array([1.0, 0.0]), 0.01)
    with pytest.raises(ReplayError, match="ends after its"):
        robot.nudge(np.zeros(2), np.array([1.0, 0.0]), 0.01)


def test_a_recording_folder_must_be_new_or_empty(tmp_path: Path) -> None:
    (tmp_path / "x").write_text("")
    with pytest.raises(ValueError, match="not empty"):
        RecordingRobot(FakeRobot(n_blobs=1), tmp_path)


def _drop_frame(d: Path) -> None:
    (d / "frames" / "000003.png").unlink()


def _nudge_names_a_missing_frame(d: Path) -> None:
    p = d / "nudges.jsonl"
    lines = p.read_text().splitlines()
    first = json.loads(lines[0]) | {"after": 99}
    p.write_text("\n".join([json.dumps(first), *lines[1:]]) + "\n")


def _shrink_a_frame(d: Path) -> None:
    p = d / "frames" / "000002.png"
    io.write_png(p, io.read_image(p)[:-10])


def _edit(name: str, change: Callable[[dict], None]) -> Callable[[Path], None]:
    def apply(d: Path) -> None:
        obj = json.loads((d / name).read_text())
        change(obj)
        (d / name).write_text(json.dumps(obj))

    return apply


_NO_K = _edit("camera.json", lambda c: c.pop("intrinsics"))
_V2 = _edit("recording.json", lambda m: m.update(version=2))
_FMT = _edit("recording.json", lambda m: m.update(format="x"))
BAD = {
    "missing frame": (_drop_frame, "000003.png: missing"),
    "nudge naming an absent frame": (
        _nudge_names_a_missing_frame,
        "nudges.jsonl: line 1 names frame 99",
    ),
    "frames of different sizes": (_shrink_a_frame, "000002.png: frame is 320x230"),
    "no intrinsics": (_NO_K, "camera.json: no 'intrinsics'"),
    "wrong version": (_V2, "recording.json: version 2 is not supported"),
    "wrong format": (_FMT, "recording.json: format is 'x'"),
    "not a recording": (lambda d: (d / "recording.json").unlink(), "recording.json: not found"),
}


@pytest.mark.parametrize("case", BAD)
def test_a_bad_recording_is_refused_naming_the_file_and_the_problem(
    case: str,
    recorded: tuple[Path, NudgeSegResult],
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    spoil, message = BAD[case]
    d = tmp_path / "bad"
    shutil.copytree(recorded[0], d)
    spoil(d)
    with pytest.raises(RecordingError, match=message.replace("(", r"\(")):
        load_recording(d)
    assert main(["segment", str(d), "--out", str(tmp_path / "out")]) == EXIT_BAD_INPUT
    err = capsys.readouterr().err
    assert err.startswith("nudgeseg segment: error: ") and err.count("\n") == 1
    assert message in err
    assert not (tmp_path / "out").exists()  # refused before any work


def test_segment_writes_labels_pictures_and_scores(
    recorded: tuple[Path, NudgeSegResult], tmp_path: Path
) -> None:
    out = tmp_path / "seg"
    assert main(["segment", str(recorded[0]), "--out", str(out), "--max-nudges", "4"]) == 0
    assert np.array_equal(io.read_labels(out / "labels.png"), recorded[1].labels)
    for name in ("final.png", "run.gif", "steps.json", "gt_labels.png", "active_step.png"):
        assert (out / name).is_file(), name
    result = json.loads((out / "result.json").read_text())
    assert result["same_decisions"] is True and result["nudges"] == recorded[1].n_nudges
    assert 0.0 <= result["iou"] <= 1.0 and result["objects"] == 3


@pytest.mark.slow
def test_a_simulated_run_recorded_and_segmented_gives_the_same_labels(tmp_path: Path) -> None:
    scene = ["--objects", "rocks", "--width", "320", "--height", "240", "--seed", "0"]
    run, rec, seg = tmp_path / "run", tmp_path / "rec", tmp_path / "seg"
    argv = ["run", *scene, "--max-nudges", "3", "--out", str(run), "--record", str(rec)]
    assert main(argv) == 0
    assert main(["segment", str(rec), "--out", str(seg)]) == 0
    assert np.array_equal(io.read_labels(seg / "labels.png"), io.read_labels(run / "labels.png"))
    ran = json.loads((run / "steps.json").read_text())
    replayed = json.loads((seg / "steps.json").read_text())
    assert [(s["point_px"], s["direction_px"], s["distance_m"]) for s in ran] == [
        (s["point_px"], s["direction_px"], s["distance_m"]) for s in replayed
    ]
    result = json.loads((seg / "result.json").read_text())
    assert result["same_decisions"] is True
    assert result["iou"] == json.loads((run / "result.json").read_text())["iou"]


def test_run_refuses_a_record_folder_that_is_not_new_before_any_work(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    (tmp_path / "rec").mkdir()
    (tmp_path / "rec" / "old.txt").write_text("")
    out = tmp_path / "run"
    argv = ["run", "--width", "64", "--height", "48", "--out", str(out)]
    assert main([*argv, "--record", str(tmp_path / "rec")]) == EXIT_BAD_INPUT
    assert "--record" in capsys.readouterr().err and not out.exists()
    assert main([*argv, "--record", str(out)]) == EXIT_BAD_INPUT
    assert "its own folder" in capsys.readouterr().err and not out.exists()
