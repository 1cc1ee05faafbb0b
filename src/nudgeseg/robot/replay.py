"""Replay of a recording as a :class:`~nudgeseg.robot.interface.Robot`.

:class:`ReplayRobot` hands out a recording's frames and nudge reports in the order they
were taken, whatever the method asks for; beside each recorded nudge it logs the nudge
the method asked for, so a replay shows where the method's decisions and the recorded
ones part. Running the same method with the same seed on a recording of its own run
asks for the same nudges and gets the same frames, hence the same labels.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from nudgeseg.geometry import CameraIntrinsics
from nudgeseg.robot.interface import Frame, NudgeReport
from nudgeseg.robot.recording import RecordedFrame, Recording, load_recording


class ReplayError(ValueError):
    """The method asked a replay for more than, or other than, what was recorded."""


@dataclass(frozen=True)
class ReplayedNudge:
    """A nudge the method asked for, beside the recorded nudge it was answered with."""

    step: int
    asked_point_px: NDArray[np.float64]  # (2,) pixels
    asked_direction_px: NDArray[np.float64]  # (2,) as asked (not normalised)
    asked_distance_m: float
    recorded_point_px: NDArray[np.float64]  # (2,) pixels
    recorded_direction_px: NDArray[np.float64]  # (2,)
    recorded_distance_m: float

    @property
    def same(self) -> bool:
        """Whether the method asked for the recorded nudge (to 1e-6 px, 1e-9 m)."""
        return bool(
            np.allclose(self.asked_point_px, self.recorded_point_px, rtol=0.0, atol=1e-6)
            and np.allclose(
                self.asked_direction_px, self.recorded_direction_px, rtol=0.0, atol=1e-6
            )
            and abs(self.asked_distance_m - self.recorded_distance_m) <= 1e-9
        )

    def to_dict(self) -> dict[str, object]:
        """JSON-friendly form."""
        return {
            "step": self.step,
            "same": self.same,
            "asked": {
                "point_px": self.asked_point_px.tolist(),
                "direction_px": self.asked_direction_px.tolist(),
                "distance_m": self.asked_distance_m,
            },
            "recorded": {
                "point_px": self.recorded_point_px.tolist(),
                "direction_px": self.recorded_direction_px.tolist(),
                "distance_m": self.recorded_distance_m,
            },
        }


class ReplayRobot:
    """Implements :class:`~nudgeseg.robot.interface.Robot` on a recording.

    Parameters
    ----------
    recording : a :class:`Recording` or the path of a recording folder.

    Every call takes the next recorded frame; a call of another kind than the one that
    took it (``observe`` where the robot nudged, say), or one past the last frame,
    raises :class:`ReplayError`.
    """

    def __init__(self, recording: Recording | str | Path) -> None:
        self.recording = (
            recording if isinstance(recording, Recording) else load_recording(recording)
        )
        self._next = 0  # position of the next frame to hand out
        self._nudges = {n.after: n for n in self.recording.nudges}
        self.log: list[ReplayedNudge] = []  # every nudge asked for, beside the recorded one

    @property
    def intrinsics(self) -> CameraIntrinsics:
        """The recorded camera's intrinsics."""
        return self.recording.intrinsics

    @property
    def frames_left(self) -> int:
        """How many recorded frames have not been handed out yet."""
        return len(self.recording.frames) - self._next

    def _take(self, call: str) -> RecordedFrame:
        frames = self.recording.frames
        if self._next >= len(frames):
            raise ReplayError(
                f"{call}(): the recording {self.recording.path} ends after its "
                f"{len(frames)} frames ({len(self.recording.nudges)} nudges); the method "
                "asked for more"
            )
        f = frames[self._next]
        if f.taken_by != call:
            raise ReplayError(
                f"{call}(): the recording's frame {f.frame.index} was taken by "
                f"{f.taken_by}(), not {call}(); the method does not follow the recording"
            )
        self._next += 1
        return f

    def observe(self) -> Frame:
        """The next recorded frame (taken by ``observe``)."""
        return self._take("observe").frame

    def move_camera(
        self,
        translation: NDArray[np.float64],
        rotation: NDArray[np.float64] | None = None,
    ) -> Frame:
        """The next recorded frame (taken by ``move_camera``); the move asked for is not
        checked against the recorded one, whose pose the frame carries."""
        return self._take("move_camera").frame

    def nudge(
        self,
        point_px: NDArray[np.float64],
        direction_px: NDArray[np.float64],
        distance_m: float,
        *,
        support_height_m: float = 0.0,
    ) -> NudgeReport:
        """The next recorded nudge's report; the nudge asked for is logged in :attr:`log`
        (a recording cannot push anew, so ``support_height_m`` changes nothing)."""
        f = self._take("nudge")
        n = self._nudges.get(f.frame.index)
        if n is None:
            raise ReplayError(
                f"nudge(): the recording's frame {f.frame.index} was taken by a nudge that "
                "nudges.jsonl does not list"
            )
        self.log.append(
            ReplayedNudge(
                n.step,
                np.asarray(point_px, dtype=np.float64).reshape(2).copy(),
                np.asarray(direction_px, dtype=np.float64).reshape(2).copy(),
                float(distance_m),
                n.point_px,
                n.direction_px,
                n.distance_m,
            )
        )
        return NudgeReport(
            f.frame,
            n.start_world.copy(),
            n.end_world.copy(),
            n.contact,
            n.tracking_error_m,
            n.pushed_m,
        )
