"""NudgeSeg: zero-shot object segmentation by repeated physical interaction."""

from nudgeseg._process import pin_openblas_kernels

__version__ = "0.1.0"

# Must come before numpy is loaded (nudgeseg/_process.py says why): the same BLAS
# kernels on every x86 machine, so a seed gives the same run everywhere.
pin_openblas_kernels()

__all__ = ["__version__", "pin_openblas_kernels"]
