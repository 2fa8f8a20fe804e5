"""Shared fixtures."""

from __future__ import annotations

import pytest


@pytest.fixture(params=["numba", "torch"])
def backend(request, monkeypatch):
    """Run a test on both implementations of the RatSLAM core: the compiled CPU kernels and the tensor
    operations (the CUDA path). ``auto`` resolves to numba on the CPU unless the environment variable
    says ``torch``. Use it module-wide with ``pytestmark = pytest.mark.usefixtures("backend")``."""
    if request.param == "numba":
        pytest.importorskip("numba")
    monkeypatch.setenv("TORCHRL_RATSLAM_BACKEND", "auto" if request.param == "numba" else "torch")
    return request.param
