"""Shared pytest setup: make the repo importable and start Taichi once on the CPU."""
import os
import sys
from pathlib import Path

import pytest

os.environ.setdefault("TI_SKIP_VERSION_CHECK", "ON")
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))


@pytest.fixture(scope="session")
def ti_cpu():
    """Taichi on the CPU in f32, initialised once per test session."""
    import taichi as ti
    ti.init(arch=ti.cpu, default_fp=ti.f32, offline_cache=True)
    return ti

try:    # property tests draw the same examples on every run: CI is deterministic
    from hypothesis import settings
    settings.register_profile("knitsim", derandomize=True)
    settings.load_profile("knitsim")
except ImportError:
    pass
