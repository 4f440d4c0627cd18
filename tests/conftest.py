"""Shared pytest setup: make the repo importable and start Taichi once on the CPU."""
import os
import sys
from pathlib import Path

import pytest

os.environ.setdefault("TI_SKIP_VERSION_CHECK", "ON")
for _var in ("OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):   # as knit/__init__.py: before numpy
    os.environ.setdefault(_var, "1")
# Taichi's opt_level 0 here and in the tests' subprocesses: kernels compile in
# half the time (knit.cli.opt_level; the command line keeps Taichi's 1)
os.environ.setdefault("KNITSIM_OPT_LEVEL", "0")
# one substep per launch of the substep kernels: one kernel to compile per new
# simulation, not two (knit.cli.substep_unroll; the frames are the same bit for bit)
os.environ.setdefault("KNITSIM_UNROLL", "1")
# the built avatars and garments (knit.build_cache) in the user's cache for every
# test and subprocess, also those that give the calibrations a KNITSIM_CACHE of
# their own: keyed by their inputs and source, so shared safely
os.environ.setdefault("KNITSIM_BUILD_CACHE", str(Path(os.environ.get("XDG_CACHE_HOME")
                                                       or Path.home() / ".cache") / "knitsim"))
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))


@pytest.fixture(scope="session")
def ti_cpu():
    """Taichi on the CPU in f32, initialised once per test session."""
    import taichi as ti
    from knit.taichi_setup import short_debug_info
    short_debug_info()                      # as the command line does (knit.cli.init_taichi)
    from knit.cli import OFFLINE_CACHE_BYTES, opt_level
    ti.init(arch=ti.cpu, default_fp=ti.f32, offline_cache=True,    # the cache as the command line's
            offline_cache_max_size_of_files=OFFLINE_CACHE_BYTES, opt_level=opt_level())
    return ti

try:    # property tests draw the same examples on every run: CI is deterministic
    from hypothesis import settings
    settings.register_profile("knitsim", derandomize=True)
    settings.load_profile("knitsim")
except ImportError:
    pass


COARSE_SCENE = """# the preview sweater at 1.5x its gauge (about 1,400 loops): for tests whose
# claim does not depend on the lattice's resolution
name = "coarse"
motion = "walk"

[gauge]
wale_spacing = 0.030
course_spacing = 0.0228
thickness = 0.006
yarn_diameter = 0.004

[render]
width = 480
height = 270

[remesh]
max_edge = 0.06   # at least one loop of this coarser gauge (0.038 m)
"""


@pytest.fixture(scope="session")
def coarse_scene(tmp_path_factory):
    """Path of a scene file: the preview sweater knit 1.5x coarser."""
    path = tmp_path_factory.mktemp("scenes") / "coarse.toml"
    path.write_text(COARSE_SCENE)
    return path
