"""NudgeSeg on a live camera (``nudgeseg live``): a :class:`~nudgeseg.robot.live.LiveRobot`
instructs a person, a :class:`~nudgeseg.robot.recording.RecordingRobot` records what
happened, and the run's outputs are those of ``nudgeseg segment``."""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from nudgeseg.eval.segment import SEGMENT_FLOWS, write_outputs
from nudgeseg.eval.trial import PictureRecorder
from nudgeseg.perception.flow import make_flow_estimator
from nudgeseg.perception.loop import LoopHooks, NudgeSegConfig, NudgeSegResult, run_nudgeseg
from nudgeseg.robot.live import LiveRobot
from nudgeseg.robot.recording import RecordingRobot


@dataclass
class LiveOutcome:
    """A finished run on a live camera."""

    result: NudgeSegResult
    recording: Path
    flow: str
    seed: int
    seconds: float

    def summary(self, camera: str) -> dict[str, Any]:
        """The ``result.json`` record."""
        labels = self.result.labels
        return {
            "camera": camera,
            "recording": str(self.recording),
            "flow": self.flow,
            "seed": self.seed,
            "nudges": self.result.n_nudges,
            "segments": int(len(np.unique(labels[labels > 0]))),
            "termination": self.result.termination,
            "final_frame": self.result.frame.index,
            "seconds": self.seconds,
            "assumed": "poses after camera moves are the commanded ones; every nudge is "
            "reported as made, with contact, for the distance asked",
        }


def run_live(
    robot: LiveRobot,
    out: str | Path,
    *,
    flow: str = "dis",
    config: NudgeSegConfig | None = None,
    seed: int = 0,
    source: dict[str, Any] | None = None,
) -> LiveOutcome:
    """Run NudgeSeg on ``robot``, recording into ``out/recording`` as it goes, and write
    the outputs of :func:`~nudgeseg.eval.segment.write_outputs` into ``out``."""
    if flow not in SEGMENT_FLOWS:
        raise ValueError(f"--flow {flow!r}: a live camera can use {list(SEGMENT_FLOWS)}")
    config = NudgeSegConfig() if config is None else config
    t0 = time.perf_counter()
    rec_dir = Path(out) / "recording"
    recorded = RecordingRobot(
        robot, rec_dir,
        source={"live": True, "seed": seed, "max_nudges": config.max_nudges, "flow": flow}
        | dict(source or {}),
    )  # fmt: skip
    pictures = PictureRecorder()
    hooks = LoopHooks(on_active=pictures.on_active, on_step=pictures.on_step)
    result = run_nudgeseg(
        recorded, make_flow_estimator(flow), config=config, seed=seed, hooks=hooks
    )
    outcome = LiveOutcome(result, rec_dir, flow, seed, time.perf_counter() - t0)
    camera = str((source or {}).get("camera", ""))
    write_outputs(out, result, pictures, outcome.summary(camera))
    return outcome
