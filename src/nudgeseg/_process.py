"""Settings of the Python process that NudgeSeg's numbers depend on, made on import.

They act before the libraries they tune are loaded, so ``import nudgeseg`` first (the
CLI, the evaluation's workers and the benchmarks do).
"""

from __future__ import annotations

import os
import platform
import sys


def cpu_has(*flags: str) -> bool:
    """Whether /proc/cpuinfo lists every one of ``flags`` (False where it cannot be read)."""
    try:
        with open("/proc/cpuinfo", encoding="ascii", errors="replace") as f:
            for line in f:
                if line.startswith("flags"):
                    have = set(line.split(":", 1)[1].split())
                    return all(flag in have for flag in flags)
    except OSError:
        return False
    return False


def pin_openblas_kernels() -> None:
    """Make numpy's and scipy's OpenBLAS use the same kernels on every x86 machine.

    OpenBLAS picks its kernels by CPU at load time (DYNAMIC_ARCH): SkylakeX ones where
    it sees AVX-512, Haswell ones on AVX2 machines. The two sum in different orders, so
    a least-squares fit or an eigen-decomposition differs in its last bits, a nudge
    lands a fraction of a pixel elsewhere, and a trial's physics diverges: 4 of 16
    evaluation trials differed between two AMD EPYC machines, one with AVX-512, until
    this was set (then 0). ``OPENBLAS_CORETYPE=Haswell`` pins the AVX2 kernels, which
    every x86 CPU with AVX2 and FMA runs. It only works before OpenBLAS is loaded, i.e.
    before numpy is first imported; a user's own setting wins. Elsewhere (no AVX2, or
    not x86) nothing is set, and results may differ from the README's in the last bits.
    """
    if "OPENBLAS_CORETYPE" in os.environ or "numpy" in sys.modules:
        return
    if platform.machine().lower() not in ("x86_64", "amd64"):
        return
    if cpu_has("avx2", "fma"):
        os.environ["OPENBLAS_CORETYPE"] = "Haswell"
