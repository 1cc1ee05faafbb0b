"""What the benchmark scripts that run tuning trials share: the seed list and the pool.

Imported by the scripts beside it (``python benchmarks/x.py`` puts this folder on the
path); not part of the package.
"""

from __future__ import annotations

import multiprocessing as mp
from collections.abc import Callable, Iterable
from concurrent.futures import ProcessPoolExecutor
from typing import TypeVar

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


def map_trials(fn: Callable[[_J], _R], jobs: Iterable[_J], workers: int) -> list[_R]:
    """``fn`` over ``jobs`` in ``workers`` spawned processes, results in job order."""
    with ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn")) as ex:
        return list(ex.map(fn, jobs))
