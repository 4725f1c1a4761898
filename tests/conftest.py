"""Shared fixtures. The Mitsuba variant is set by the fixture a test asks for."""
from __future__ import annotations

import os

import pytest

os.environ.setdefault("DIFFCAP_NO_PROGRESS", "1")
# Small linear solves (template fits) run ~7x slower with multithreaded BLAS on a loaded 2-core box.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")


@pytest.fixture(scope="session")
def mi_rgb():
    """Mitsuba in the rgb variant (cuda_ad_rgb where a GPU exists, else llvm_ad_rgb)."""
    from diffcap.core import mitsuba_env

    return mitsuba_env.init("rgb")
