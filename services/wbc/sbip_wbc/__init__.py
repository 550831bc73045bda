"""Hierarchical-QP whole-body controller service.

Its compiled kernels (``*_kernel.py``) call each other across modules, and numba checks a
cached kernel against its own file only: importing the package drops every cached kernel
when any kernel module changed since (``sbip.runtime.numba_cache``).
"""

from pathlib import Path

from sbip.runtime.numba_cache import guard_kernel_cache

STAMP_NAME = "sbip_wbc_kernels.sources"  # in numba's cache folder: the kernels' digest


def kernel_sources() -> list[Path]:
    """The modules of compiled kernels."""
    return sorted(Path(__file__).parent.glob("*_kernel.py"))


_CACHE_DIR = guard_kernel_cache(kernel_sources, kernel_sources(), STAMP_NAME)
