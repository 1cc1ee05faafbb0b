"""Importing nudgeseg pins OpenBLAS's kernels, so a seed gives the same run on every
x86 machine (nudgeseg/_process.py says why)."""

from __future__ import annotations

import os
import platform
import subprocess
import sys

import pytest

from nudgeseg._process import cpu_has


def _python(code: str, **env_changes: str | None) -> str:
    env = dict(os.environ)
    for key, value in env_changes.items():
        if value is None:
            env.pop(key, None)
        else:
            env[key] = value
    out = subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True
    )
    return out.stdout.strip()


_ARCHITECTURES = """
import nudgeseg, numpy, scipy.linalg
from threadpoolctl import threadpool_info
print(sorted({i["architecture"] for i in threadpool_info() if i["internal_api"] == "openblas"}))
"""


def test_numpy_and_scipy_use_the_haswell_kernels_after_importing_nudgeseg() -> None:
    if platform.machine().lower() not in ("x86_64", "amd64") or not cpu_has("avx2", "fma"):
        pytest.skip("the kernels are pinned on x86 CPUs with AVX2 and FMA only")
    # Without the pin an AVX-512 machine loads the SkylakeX kernels here.
    assert _python(_ARCHITECTURES, OPENBLAS_CORETYPE=None) == "['Haswell']"


def test_a_users_own_openblas_coretype_wins() -> None:
    code = "import nudgeseg, os; print(os.environ['OPENBLAS_CORETYPE'])"
    assert _python(code, OPENBLAS_CORETYPE="Sandybridge") == "Sandybridge"


def test_nothing_is_set_once_numpy_is_loaded() -> None:
    # Too late to take effect, so not set: the environment must not claim a pin.
    code = "import numpy, nudgeseg, os; print(os.environ.get('OPENBLAS_CORETYPE'))"
    assert _python(code, OPENBLAS_CORETYPE=None) == "None"
