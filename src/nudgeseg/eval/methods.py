"""The methods of the evaluation, registered by name: NudgeSeg, its ablations, baselines.

Every method runs on the same trials (a sequence and a seed, :mod:`.sequences`). Two
kinds:

*Active* methods are NudgeSeg with one thing changed, or (``paper``) with every addition
beyond the paper taken out (:data:`METHODS`); each is one simulated interaction
through :func:`nudgeseg.eval.trial.run_trial`, scored on its final frame.

- ``nudgeseg``: the default settings (the exploring policy and the belief over the pile,
  :mod:`nudgeseg.perception.belief`), with the run's robot (``--robot``, default arm).
- ``paper``: NudgeSeg as printed, :meth:`NudgeSegConfig.paper()
  <nudgeseg.perception.loop.NudgeSegConfig.paper>` (every addition beyond the paper
  off), with the run's robot and nudge budget (``--max-nudges``).
- ``nudgeseg-quadrotor``: the default settings on the quadrotor (camera drift, imprecise
  tool), whatever ``--robot`` says.
- ``single-large-nudge``: one large nudge and no repeats; the regime the paper gives
  0-MMS (Sec. III-B: "a single large nudge as presented in the original work"). It is an
  ablation of NudgeSeg standing in the 0-MMS column, not 0-MMS (no event camera here).
- ``random-policy``: nudges aimed at random segments, in random directions, instead of
  the exploring policy (Sec. II-B-1 ablated; verification keeps the belief).
- ``no-propagation``: the previous hypothesis is merged without warping it by the flow.
- ``no-verification``: the run ends at convergence, without the verification nudges.
- ``oracle-flow``: the simulator's ground-truth flow instead of DIS.
- ``learned-flow``: the learned flow, DIS refined by a small network, and its
  uncertainty (:mod:`nudgeseg.perception.refine`) instead of DIS alone.
- ``learned-rho``: DIS's flow with that network's uncertainty instead of DIS's
  forward-backward rho.
- ``pwc-flow``: the learned PWC-Net flow and uncertainty (:mod:`nudgeseg.perception.pwc`)
  instead of DIS.

*Passive* methods (:mod:`.baselines`) see single frames of the default ``nudgeseg``
interaction of the same trial (same seed and robot): the initial frame, before anything
moved, and the frame after every nudge. Each frame is scored against the simulator's
ground truth of that frame and the trial keeps the best time index
(:func:`~nudgeseg.eval.metrics.best_over_time`), as the paper scores Mask R-CNN and
PointRend. Their ``nudges`` is the number of nudges before the frame that was kept.

The initial frame is the view before the first nudge (after the active step's camera
move), :attr:`~nudgeseg.eval.trial.TrialOutcome.initial_frame`.

Flow noise (Table III) applies to methods that use flow; :attr:`Method.uses_flow` says
which.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from nudgeseg import io, viz
from nudgeseg.eval.baselines import SEGMENTERS
from nudgeseg.eval.baselines import segment as passive_segment
from nudgeseg.eval.metrics import SegmentationScores, best_time_index, score_segmentation
from nudgeseg.eval.sequences import SequenceSpec, trial_seed
from nudgeseg.eval.trial import TrialOutcome, TrialSpec
from nudgeseg.perception.loop import ADDITIONS, NudgeSegConfig
from nudgeseg.sim.world import WorldConfig

__all__ = [
    "METHODS",
    "DEFAULT_METHODS",
    "ADDITION_METHODS",
    "TABLE_II_METHODS",
    "EvalSettings",
    "Method",
    "MethodRun",
    "NoiseSetting",
    "PassiveRun",
    "TABLE_III_NOISE",
    "base_spec",
    "interaction_frames",
    "resolve_methods",
    "run_passive",
]


@dataclass(frozen=True)
class NoiseSetting:
    """Uniform flow noise of Eqs. (10)-(11) (Table III); both zero is "No Error"."""

    eps_magnitude_pct: float = 0.0  # ε_M of Eq. (10), percent
    eps_angle_deg: float = 0.0  # ε_A of Eq. (11), degrees

    def __post_init__(self) -> None:
        if not 0.0 <= self.eps_magnitude_pct <= 100.0:
            raise ValueError(f"eps_magnitude_pct must be in [0, 100], got {self.eps_magnitude_pct}")
        if not 0.0 <= self.eps_angle_deg <= 180.0:
            raise ValueError(f"eps_angle_deg must be in [0, 180], got {self.eps_angle_deg}")

    @property
    def key(self) -> str:
        """``"none"``, ``"M5"``, ``"A10"`` or ``"M5A10"``: the ``noise`` field of results."""
        parts = []
        if self.eps_magnitude_pct:
            parts.append(f"M{self.eps_magnitude_pct:g}")
        if self.eps_angle_deg:
            parts.append(f"A{self.eps_angle_deg:g}")
        return "".join(parts) or "none"

    @property
    def is_zero(self) -> bool:
        """Whether this is the no-noise setting."""
        return not (self.eps_magnitude_pct or self.eps_angle_deg)

    @classmethod
    def parse(cls, text: str) -> NoiseSetting:
        """Read a key such as ``none``, ``M5``, ``A10`` or ``M5A10``.

        Raises
        ------
        ValueError
            If ``text`` is not of that form; the message names it.
        """
        import re

        t = text.strip()
        if t.lower() in ("none", "0", ""):
            return cls()
        m = re.fullmatch(r"(?:M(\d+(?:\.\d+)?))?(?:A(\d+(?:\.\d+)?))?", t, flags=re.IGNORECASE)
        if m is None or not (m.group(1) or m.group(2)):
            raise ValueError(
                f"bad noise setting {text!r}: use none, M<percent>, A<degrees> or M<p>A<d> "
                "(e.g. M5, A10, M5A10)"
            )
        return cls(float(m.group(1) or 0.0), float(m.group(2) or 0.0))


#: Table III: no error, ε_M ∈ {5, 10, 20} %, ε_A ∈ {10, 20, 30}°.
TABLE_III_NOISE: tuple[NoiseSetting, ...] = (
    NoiseSetting(),
    NoiseSetting(eps_magnitude_pct=5.0),
    NoiseSetting(eps_magnitude_pct=10.0),
    NoiseSetting(eps_magnitude_pct=20.0),
    NoiseSetting(eps_angle_deg=10.0),
    NoiseSetting(eps_angle_deg=20.0),
    NoiseSetting(eps_angle_deg=30.0),
)


@dataclass(frozen=True)
class EvalSettings:
    """What every method of one evaluation run shares: camera, robot, budget, data."""

    world: WorldConfig = field(default_factory=WorldConfig)  # camera size, noise, ...
    method: NudgeSegConfig = field(default_factory=NudgeSegConfig)  # NudgeSeg's defaults
    robot: str = "arm"  # embodiment of the nudgeseg method, its ablations and the passive frames
    ycb_dir: str | None = None  # folder of the YCB scans

    def fingerprint(self) -> dict[str, Any]:
        """The settings that change results, flattened to dotted names.

        A run folder holds results of one fingerprint (``run.json``); every field of the
        world and NudgeSeg configs is in it, so a changed default shows up by name
        (``nudgeseg.cluster.tau_d``). The YCB folder's path is not in it.
        """
        out: dict[str, Any] = {"robot": self.robot}
        out.update(_flatten("world", dataclasses.asdict(self.world)))
        out.update(_flatten("nudgeseg", dataclasses.asdict(self.method)))
        return out


def _flatten(prefix: str, value: Any) -> dict[str, Any]:
    if isinstance(value, dict):
        flat: dict[str, Any] = {}
        for k, v in value.items():
            flat.update(_flatten(f"{prefix}.{k}", v))
        return flat
    return {prefix: value}


@dataclass(frozen=True)
class Method:
    """A registered method: how its trial spec differs from NudgeSeg's, or which baseline."""

    name: str  # registry key, the ``method`` field of results
    kind: Literal["active", "passive"]  # an interaction of its own, or frames of nudgeseg's
    description: str  # one line for reports
    configure: Callable[[TrialSpec], TrialSpec] | None = None  # active: default spec -> its spec
    segmenter: str | None = None  # passive: key of baselines.SEGMENTERS
    paper_column: str | None = None  # the paper's column it stands beside in Table II

    @property
    def uses_flow(self) -> bool:
        """Whether flow noise (Table III) applies to this method."""
        return self.kind == "active"


def _with_method(**changes: Any) -> Callable[[TrialSpec], TrialSpec]:
    def configure(spec: TrialSpec) -> TrialSpec:
        return dataclasses.replace(spec, method=dataclasses.replace(spec.method, **changes))

    return configure


def _as_printed(spec: TrialSpec) -> TrialSpec:
    # The budget is the run's (--max-nudges), not part of what the paper prints.
    paper = dataclasses.replace(NudgeSegConfig.paper(), max_nudges=spec.method.max_nudges)
    return dataclasses.replace(spec, method=paper)


def _without(addition: str) -> Callable[[TrialSpec], TrialSpec]:
    def configure(spec: TrialSpec) -> TrialSpec:
        return dataclasses.replace(spec, method=spec.method.without(addition))

    return configure


def _random_policy(spec: TrialSpec) -> TrialSpec:
    policy = dataclasses.replace(spec.method.policy, kind="random")
    return dataclasses.replace(spec, method=dataclasses.replace(spec.method, policy=policy))


METHODS: dict[str, Method] = {
    "nudgeseg": Method(
        "nudgeseg", "active", "NudgeSeg, default settings", lambda s: s, paper_column="NudgeSeg"
    ),
    "paper": Method(
        "paper",
        "active",
        "NudgeSeg as printed: every addition beyond the paper off",
        _as_printed,
        paper_column="NudgeSeg",
    ),
    "nudgeseg-quadrotor": Method(
        "nudgeseg-quadrotor",
        "active",
        "NudgeSeg, default settings, on the quadrotor",
        lambda s: dataclasses.replace(s, robot="quadrotor"),
    ),
    "single-large-nudge": Method(
        "single-large-nudge",
        "active",
        "ablation: one large nudge, no repeats (the paper's 0-MMS regime; not 0-MMS)",
        _with_method(single_large_nudge=True),
        paper_column="0-MMS",
    ),
    "random-policy": Method(
        "random-policy", "active", "ablation: random nudge policy", _random_policy
    ),
    "no-propagation": Method(
        "no-propagation", "active", "ablation: no mask propagation", _with_method(propagation=False)
    ),
    "no-verification": Method(
        "no-verification",
        "active",
        "ablation: no verification step",
        _with_method(verification=False),
    ),
    "oracle-flow": Method(
        "oracle-flow",
        "active",
        "NudgeSeg with the simulator's ground-truth flow",
        lambda s: dataclasses.replace(s, flow="oracle"),
    ),
    "learned-flow": Method(
        "learned-flow",
        "active",
        "NudgeSeg with the learned flow (DIS refined by a network) and its uncertainty",
        lambda s: dataclasses.replace(s, flow="learned"),
    ),
    "learned-rho": Method(
        "learned-rho",
        "active",
        "NudgeSeg with DIS's flow and the learned uncertainty (the network's rho)",
        lambda s: dataclasses.replace(s, flow="learned-rho"),
    ),
    "pwc-flow": Method(
        "pwc-flow",
        "active",
        "NudgeSeg with the learned PWC-Net flow and its uncertainty (Sec. II-D)",
        lambda s: dataclasses.replace(s, flow="pwc"),
    ),
    **{
        name: Method(
            name, "passive", seg.description, segmenter=name, paper_column="PointRend / Mask-RCNN"
        )
        for name, seg in SEGMENTERS.items()
    },
    # One ablation per addition beyond the paper: NudgeSeg with that one switched off.
    **{
        f"without-{a.name}": Method(
            f"without-{a.name}",
            "active",
            f"NudgeSeg without one addition ({a.section}): {a.description}",
            _without(a.name),
        )
        for a in ADDITIONS.values()
    },
}

#: The ``without-*`` methods; ``--methods additions`` names them all.
ADDITION_METHODS: tuple[str, ...] = tuple(f"without-{a}" for a in ADDITIONS)
#: What ``--methods`` (and ``all``) means: every method but the ``without-*`` ones.
DEFAULT_METHODS: tuple[str, ...] = tuple(m for m in METHODS if m not in ADDITION_METHODS)
TABLE_II_METHODS: tuple[str, ...] = (
    "nudgeseg",
    "paper",
    "single-large-nudge",
    "passive-fh",
    "passive-ws",
)


def resolve_methods(names: str | list[str] | tuple[str, ...]) -> tuple[str, ...]:
    """Split and check a comma-separated method list.

    ``all`` stands for :data:`DEFAULT_METHODS`, ``additions`` for
    :data:`ADDITION_METHODS` (NudgeSeg without each addition beyond the paper).

    Raises
    ------
    ValueError
        On an unknown method name (named in the message) or an empty list.
    """
    items = names.split(",") if isinstance(names, str) else list(names)
    out: list[str] = []
    for raw in items:
        n = raw.strip()
        if not n:
            continue
        if n in ("all", "additions"):
            out.extend(DEFAULT_METHODS if n == "all" else ADDITION_METHODS)
            continue
        if n not in METHODS:
            raise ValueError(
                f"unknown method {n!r}: choose from {list(METHODS)}, 'all' or 'additions'"
            )
        out.append(n)
    if not out:
        raise ValueError(f"no method given in {names!r}")
    return tuple(dict.fromkeys(out))


def base_spec(
    sequence: SequenceSpec, trial: int, settings: EvalSettings, noise: NoiseSetting
) -> TrialSpec:
    """The default NudgeSeg spec of a trial; active methods change it with ``configure``."""
    return TrialSpec(
        objects=sequence.objects,
        seed=trial_seed(trial),
        robot=settings.robot,
        flow="dis",
        count=None,
        ycb_dir=settings.ycb_dir,
        world=settings.world,
        method=settings.method,
        eps_magnitude_pct=noise.eps_magnitude_pct,
        eps_angle_deg=noise.eps_angle_deg,
    )


def method_spec(name: str, base: TrialSpec) -> TrialSpec:
    """The trial spec of active method ``name`` on the trial of ``base``."""
    m = METHODS[name]
    if m.kind != "active" or m.configure is None:
        raise ValueError(f"method {name!r} is passive: it has no trial spec of its own")
    return m.configure(base)


@dataclass(frozen=True)
class MethodRun:
    """What one method produced on one trial: the fields of its ``results.jsonl`` row."""

    scores: SegmentationScores  # of the final frame (active) or the best frame (passive)
    nudges: int  # nudges made (active) or nudges before the best frame (passive)
    seconds: float  # wall-clock seconds of this method on this trial
    extra: dict[str, Any] = field(default_factory=dict)  # method-specific fields


def active_run(outcome: TrialOutcome) -> MethodRun:
    """The :class:`MethodRun` of an active method's finished trial."""
    summary = outcome.summary()
    return MethodRun(
        scores=outcome.scores,
        nudges=outcome.result.n_nudges,
        seconds=outcome.seconds,
        extra={
            "termination": outcome.result.termination,
            "pile_iou": summary["pile_iou"],
            "count": len(outcome.instances),
            "instances": summary["instances"],
            "glued": summary["glued"],
            "scene_faults_retried": summary["scene_faults_retried"],
            "flow": outcome.spec.flow,
            "robot": outcome.spec.robot,
        }
        | ({} if outcome.anatomy is None else {"anatomy": outcome.anatomy.to_dict()}),
    )


@dataclass(frozen=True)
class InteractionFrames:
    """The frames a passive method sees, with ground truth, in time order."""

    images: tuple[NDArray[np.uint8], ...]  # (H, W) uint8 frames
    gts: tuple[NDArray[np.uint16], ...]  # (H, W) uint16 ground truth of each frame
    nudges_before: tuple[int, ...]  # how many nudges preceded each frame
    initial_frame_ok: bool  # the interaction had an initial frame (it found a pile)


def interaction_frames(outcome: TrialOutcome) -> InteractionFrames:
    """The initial frame and the frame after every nudge of a finished interaction.

    The initial frame is the view before the first nudge (after the active step's camera
    move), so every frame a passive method sees is from the same viewpoint.
    """
    images: list[NDArray[np.uint8]] = []
    gts: list[NDArray[np.uint16]] = []
    before: list[int] = []
    first = outcome.initial_frame
    if first is not None:
        images.append(first.image)
        gts.append(outcome.oracle.labels(first.index))
        before.append(0)
    for k, frame in enumerate(outcome.result.frames):
        images.append(frame.image)
        gts.append(outcome.oracle.labels(frame.index))
        before.append(k + 1)
    return InteractionFrames(tuple(images), tuple(gts), tuple(before), first is not None)


@dataclass(frozen=True)
class PassiveRun:
    """A passive method's result on one trial, with its per-frame labels for pictures."""

    run: MethodRun
    labels: tuple[NDArray[np.uint16], ...]  # the segmentation of every frame


def run_passive(name: str, frames: InteractionFrames) -> PassiveRun:
    """Segment every frame with passive method ``name`` and keep the best time index."""
    m = METHODS[name]
    if m.kind != "passive" or m.segmenter is None:
        raise ValueError(f"method {name!r} is not a passive baseline")
    if not frames.images:
        raise ValueError("the interaction has no frame to segment")
    t0 = time.perf_counter()
    labels = tuple(passive_segment(img, method=m.segmenter) for img in frames.images)
    scores = [score_segmentation(lab, gt) for lab, gt in zip(labels, frames.gts, strict=True)]
    best = best_time_index(scores)
    run = MethodRun(
        scores=scores[best],
        nudges=frames.nudges_before[best],
        seconds=time.perf_counter() - t0,
        extra={
            "best_index": best,
            "frames_scored": len(scores),
            "iou_per_frame": [s.iou for s in scores],
            "initial_frame_ok": frames.initial_frame_ok,
        },
    )
    return PassiveRun(run=run, labels=labels)


# ------------------------------------------------------------------------- pictures


def write_active_pictures(outcome: TrialOutcome, out: Path) -> None:
    """Add ``first.png`` to the folder :func:`run_trial` wrote: the first frame as drawn.

    :func:`run_trial` draws the first frame (with the pile hull and the first nudge) as
    the first picture of ``run.gif``; it is copied out for the gallery when the pile was
    found, and the final frame is used otherwise.
    """
    import imageio.v3 as iio

    gif = out / "run.gif"
    if outcome.result.pile is not None and gif.is_file():
        first = np.asarray(iio.imread(gif, index=0))[..., :3]
    else:
        first = viz.to_rgb(outcome.result.frame.image)[::2, ::2]
    io.write_png(out / "first.png", first)


def write_passive_pictures(
    name: str, frames: InteractionFrames, passive: PassiveRun, out: Path
) -> None:
    """Pictures of a passive trial: first frame, best-frame masks beside ground truth, a GIF."""

    out = io.ensure_dir(out)
    best = int(passive.run.extra["best_index"])
    io.write_png(out / "first.png", viz.to_rgb(frames.images[0])[::2, ::2])
    io.write_png(out / "labels.png", passive.labels[best])
    io.write_png(out / "gt_labels.png", frames.gts[best])
    final = viz.overlay(frames.images[best], passive.labels[best], text=f"{name}, best frame")
    truth = viz.overlay(frames.images[best], frames.gts[best], text="ground truth")
    io.write_png(out / "final.png", np.concatenate([final, truth], 1))
    shown = [
        viz.overlay(img, lab, text=f"{name} after {n} nudges")[::2, ::2]
        for img, lab, n in zip(frames.images, passive.labels, frames.nudges_before, strict=True)
    ]
    io.write_gif(out / "run.gif", np.stack(shown))
