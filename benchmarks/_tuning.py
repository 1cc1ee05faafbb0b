"""What the benchmark scripts that run tuning trials share: the seed list, config overrides
and the pool.

Imported by the scripts beside it (``python benchmarks/x.py`` puts this folder on the
path); not part of the package.
"""

from __future__ import annotations

import nudgeseg  # noqa: F401  (before numpy: pins OpenBLAS's kernels, nudgeseg/_process.py)

# isort: split
import argparse
import dataclasses
import multiprocessing as mp
import os
from collections.abc import Callable, Iterable
from concurrent.futures import ProcessPoolExecutor
from typing import Any, TypeVar

_J = TypeVar("_J")
_R = TypeVar("_R")


def parse_seeds(text: str) -> list[int]:
    """``"0-29"`` (a range, both ends included), ``"0,3,7"`` or ``"5"`` as a list of
    seeds; evaluation seeds (>= 1000) are refused, so no default is tuned on them."""
    try:
        if "-" in text:
            a, b = (int(x) for x in text.split("-"))
            seeds = list(range(a, b + 1))
        else:
            seeds = [int(x) for x in text.split(",")]
    except ValueError:
        raise SystemExit(f"--seeds must look like 0-29 or 0,3,7, got {text!r}") from None
    if not seeds:
        raise SystemExit(f"--seeds {text!r} names no seed")
    if max(seeds) >= 1000:
        raise SystemExit("seeds >= 1000 are evaluation seeds; tune on seeds < 100")
    return seeds


def config_with(overrides: dict[str, Any]):  # noqa: ANN201
    """The default ``NudgeSegConfig`` with ``overrides``: keys are its fields or
    ``"component.field"`` (e.g. ``"policy.distance_m"``)."""
    from nudgeseg.perception.loop import NudgeSegConfig

    cfg = NudgeSegConfig()
    nested: dict[str, dict[str, Any]] = {}
    for key, value in overrides.items():
        if "." in key:
            comp, name = key.split(".", 1)
            nested.setdefault(comp, {})[name] = value
        else:
            cfg = dataclasses.replace(cfg, **{key: value})
    for comp, kv in nested.items():
        cfg = dataclasses.replace(cfg, **{comp: dataclasses.replace(getattr(cfg, comp), **kv)})
    return cfg


def map_trials(fn: Callable[[_J], _R], jobs: Iterable[_J], workers: int) -> list[_R]:
    """``fn`` over ``jobs`` in ``workers`` spawned processes, results in job order."""
    with ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn")) as ex:
        return list(ex.map(fn, jobs))


def trial_arguments(description: str) -> argparse.ArgumentParser:
    """A parser with the options every tuning-trial script takes: ``--objects``,
    ``--seeds``, ``--ycb-dir``, ``--workers`` and ``--without`` (see :func:`without`)."""
    ap = argparse.ArgumentParser(description=description)
    ap.add_argument("--objects", default="ycb")
    ap.add_argument("--seeds", default="0-29", help="tuning seeds, e.g. 0-29")
    ap.add_argument("--ycb-dir", default=os.environ.get("NUDGESEG_YCB_DIR"))
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--without", default="", help="additions to switch off, comma-separated")
    return ap


def without(args: argparse.Namespace) -> tuple[str, ...]:
    """The additions named by ``--without``."""
    return tuple(w for w in args.without.split(",") if w)
