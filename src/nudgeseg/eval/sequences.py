"""The evaluation sequences of the paper's Table I, and the seeds of their trials.

A *sequence* is an object set plus the trials drawn from it. Trial ``t`` of any sequence
is the scene of seed :func:`trial_seed` ``(t) = EVAL_SEED_BASE + t``; the seed fixes the
object choice, the object count ``N_i`` (drawn from the set's range ``N``), the textures
and the pile, and, through the simulated robot, its sensor noise and drift.

Seeds are kept apart by purpose:

- ``TUNING_SEEDS`` = 0-99: anything that tunes a default (the passive baselines'
  parameters in :mod:`nudgeseg.eval.baselines`, the perception defaults, benchmarks that
  inspect scenes) uses seeds from this range only;
- evaluation seeds are ``EVAL_SEED_BASE + t`` = 1000, 1001, ...: never seen while tuning.

:func:`trial_seed` refuses a trial index that would leave the evaluation range. Every
method of an evaluation runs on the same seeds, so the methods meet the same piles.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from nudgeseg.sim.objects import OBJECT_SETS, resolve_object_set

__all__ = [
    "EVAL_SEED_BASE",
    "MAX_TRIALS",
    "SEQUENCES",
    "TABLE_SEQUENCES",
    "TUNING_SEEDS",
    "SequenceSpec",
    "resolve_sequence",
    "trial_seed",
]

TUNING_SEEDS = range(0, 100)  # seeds any tuning may use; never evaluated
EVAL_SEED_BASE = 1000  # seed of trial 0 of every sequence
MAX_TRIALS = 100_000  # trial indices must stay below this (seeds 1000 .. 100999)
DEFAULT_TRIALS = 25  # trials per sequence (Sec. III-B: "average ... over 25 trial runs")


@dataclass(frozen=True)
class SequenceSpec:
    """One evaluation sequence: which objects, how many per scene, and its name in Table I."""

    name: str  # registry key and the ``sequence`` field of results
    objects: str  # object set name or object folder handed to the simulator
    count_range: tuple[int, int]  # N: objects per scene N_i, inclusive range (Table I)
    glued: bool  # whether some objects are glued pairs (adversarial samples)
    paper_name: str  # how the paper writes it ("" for a user folder)
    description: str = ""  # one line for reports


def _registered(name: str, paper_name: str) -> SequenceSpec:
    oset = OBJECT_SETS[name]
    return SequenceSpec(
        name=name,
        objects=name,
        count_range=oset.count_range,
        glued=oset.glued_pairs[1] > 0,
        paper_name=paper_name,
        description=oset.description,
    )


#: The four sequences of Table I, in the paper's order. Count ranges come from the
#: object sets themselves, so the table cannot disagree with what the simulator draws.
SEQUENCES: dict[str, SequenceSpec] = {
    "grassmoss": _registered("grassmoss", "GrassMoss"),
    "rocks": _registered("rocks", "Rocks"),
    "ycb": _registered("ycb", "YCB"),
    "ycb-attached": _registered("ycb-attached", "YCB-attached"),
}
TABLE_SEQUENCES: tuple[str, ...] = tuple(SEQUENCES)


def resolve_sequence(name: str, *, ycb_dir: str | Path | None = None) -> SequenceSpec:
    """A registered sequence, or a sequence made of an object folder.

    Parameters
    ----------
    name : str
        A key of :data:`SEQUENCES` or a path to an object folder (the folder format of
        :func:`nudgeseg.sim.objects.scan_object_folder`).
    ycb_dir : str or Path, optional
        Folder of the YCB scans, for the ``ycb`` sequences (else ``$NUDGESEG_YCB_DIR``).

    Returns
    -------
    SequenceSpec

    Raises
    ------
    ValueError
        On an unknown name, a folder that cannot be read, or a YCB sequence without its
        folder; the message names the value.
    """
    if name in SEQUENCES:
        seq = SEQUENCES[name]
        oset, folder = resolve_object_set(seq.objects, ycb_dir=ycb_dir)
        if oset.needs_folder and folder is None:
            raise ValueError(
                f"sequence {name!r} reads YCB scans from a folder: pass --ycb-dir PATH "
                "(or set NUDGESEG_YCB_DIR), e.g. ../shared/data/ycb"
            )
        return seq
    path = Path(name)
    if not (path.exists() or "/" in name or name.startswith(".")):
        raise ValueError(
            f"unknown sequence {name!r}: choose one of {list(SEQUENCES)} or give an object folder"
        )
    if not path.is_dir():
        raise ValueError(f"sequence folder {name!r} does not exist or is not a directory")
    oset, _ = resolve_object_set(str(path), ycb_dir=ycb_dir)
    return SequenceSpec(
        name=str(path),
        objects=str(path),
        count_range=oset.count_range,
        glued=False,
        paper_name="",
        description=oset.description,
    )


def trial_seed(trial: int) -> int:
    """The scene seed of trial ``trial`` (0-based) of any sequence: ``EVAL_SEED_BASE + trial``.

    Raises
    ------
    ValueError
        If ``trial`` is negative or not below :data:`MAX_TRIALS`.
    """
    if not 0 <= trial < MAX_TRIALS:
        raise ValueError(f"trial index must be in [0, {MAX_TRIALS}), got {trial}")
    seed = EVAL_SEED_BASE + int(trial)
    assert seed not in TUNING_SEEDS
    return seed
