"""NudgeSeg on a recording (``nudgeseg segment``): replay, segment, write, and score
where the recording holds ground-truth labels.

The recording's robot made its nudges already; :class:`~nudgeseg.robot.replay.ReplayRobot`
answers the method's nudges with the recorded ones in order and logs both, so the
result says whether the method decided as the recorded run did.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from nudgeseg import io
from nudgeseg.eval.metrics import SegmentationScores, score_segmentation
from nudgeseg.eval.trial import PictureRecorder, write_steps_and_pictures
from nudgeseg.perception.flow import FLOW_BACKENDS, make_flow_estimator
from nudgeseg.perception.loop import LoopHooks, NudgeSegConfig, NudgeSegResult, run_nudgeseg
from nudgeseg.robot.recording import Recording
from nudgeseg.robot.replay import ReplayRobot

#: Flow backends a recording can be segmented with (no ground-truth flow is recorded).
SEGMENT_FLOWS: tuple[str, ...] = tuple(n for n in FLOW_BACKENDS if n != "oracle")


@dataclass
class SegmentOutcome:
    """A finished run on a recording."""

    recording: Recording
    result: NudgeSegResult
    robot: ReplayRobot  # its ``log`` holds the asked and the recorded nudges
    flow: str
    seed: int
    seconds: float
    gt_labels: NDArray[np.uint16] | None  # ground truth of the final frame, where recorded
    scores: SegmentationScores | None

    @property
    def same_decisions(self) -> bool:
        """Whether every nudge asked for was the recorded one and all were used."""
        return all(n.same for n in self.robot.log) and len(self.robot.log) == len(
            self.recording.nudges
        )

    def summary(self) -> dict[str, Any]:
        """The ``result.json`` record."""
        s = self.scores
        out: dict[str, Any] = {
            "recording": str(self.recording.path),
            "source": self.recording.source,
            "flow": self.flow,
            "seed": self.seed,
            "nudges": self.result.n_nudges,
            "recorded_nudges": len(self.recording.nudges),
            "same_decisions": self.same_decisions,
            "segments": int(len(np.unique(self.result.labels[self.result.labels > 0]))),
            "termination": self.result.termination,
            "final_frame": self.result.frame.index,
            "seconds": self.seconds,
            "nudge_log": [n.to_dict() for n in self.robot.log],
        }
        if s is not None:
            out |= {
                "iou": s.iou,
                "dr50": s.dr50,
                "dr75": s.dr75,
                "iou_s": s.iou_s,
                "objects": s.objects,
                "metrics": s.to_dict(),
            }
        return out


def segment_recording(
    recording: Recording,
    *,
    flow: str = "dis",
    config: NudgeSegConfig | None = None,
    seed: int = 0,
    out: str | Path | None = None,
    step_pictures: bool = True,
) -> SegmentOutcome:
    """Run NudgeSeg on ``recording`` through a :class:`ReplayRobot`.

    With ``out`` writes ``labels.png``, ``result.json``, ``steps.json``, the pictures
    of :func:`~nudgeseg.eval.trial.write_steps_and_pictures` and, where the recording
    has the final frame's labels, ``gt_labels.png``. Raises
    :class:`~nudgeseg.robot.replay.ReplayError` when the method asks for more nudges
    than were recorded, or for another call than the recorded one.
    """
    if flow not in SEGMENT_FLOWS:
        raise ValueError(f"--flow {flow!r}: a recording can use {list(SEGMENT_FLOWS)}")
    config = NudgeSegConfig() if config is None else config
    t0 = time.perf_counter()
    robot = ReplayRobot(recording)
    rec = PictureRecorder()
    hooks = LoopHooks(on_active=rec.on_active, on_step=rec.on_step)
    result = run_nudgeseg(robot, make_flow_estimator(flow), config=config, seed=seed, hooks=hooks)
    gt = recording.labels.get(result.frame.index)
    outcome = SegmentOutcome(
        recording,
        result,
        robot,
        flow,
        seed,
        time.perf_counter() - t0,
        gt,
        None if gt is None else score_segmentation(result.labels, gt),
    )
    if out is not None:
        write_outputs(
            out, result, rec, outcome.summary(), gt_labels=gt, step_pictures=step_pictures
        )
    return outcome


def write_outputs(
    out: str | Path,
    result: NudgeSegResult,
    rec: PictureRecorder,
    summary: dict[str, Any],
    *,
    gt_labels: NDArray[np.uint16] | None = None,
    step_pictures: bool = True,
) -> None:
    """Write a run's ``labels.png``, ``gt_labels.png`` (where given), ``result.json``
    (``summary``) and the pictures of :func:`~nudgeseg.eval.trial.write_steps_and_pictures`."""
    d = io.ensure_dir(out)
    io.write_png(d / "labels.png", result.labels)
    if gt_labels is not None:
        io.write_png(d / "gt_labels.png", gt_labels)
    io.write_json(d / "result.json", summary)
    write_steps_and_pictures(result, rec, d, gt_labels=gt_labels, step_pictures=step_pictures)
