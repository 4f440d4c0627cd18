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


# Seconds each file took in a cold `make test` (2026-12-24, AMD EPYC, 2 cores).
# pytest-xdist's --dist loadfile hands files out by their number of tests, so a
# heavy file with few tests (the accuracy bench's one run) came last and one
# worker idled while the other finished it; handed out heaviest first, the
# two workers end together. Only the order changes; a file not listed runs
# after these.
FILE_SECONDS = {
    "test_layers.py": 140, "test_bench_accuracy.py": 128, "test_window.py": 120,
    "test_cli.py": 104, "test_remesh_sim.py": 68, "test_stability.py": 64, "test_sim.py": 56,
    "test_render.py": 41, "test_remesh.py": 36, "test_physics.py": 36, "test_guard.py": 33,
    "test_blocks.py": 32, "test_illustrate.py": 25, "test_padded.py": 25,
    "test_build_cache.py": 24, "test_loops.py": 24, "test_budget.py": 19,
    "test_determinism.py": 13, "test_avatar.py": 11, "test_garment.py": 10, "test_gap.py": 8,
    "test_collision.py": 8, "test_parsers.py": 7, "test_self_collision.py": 4,
}


def pytest_xdist_make_scheduler(config, log):
    if config.getvalue("dist") != "loadfile":
        return None
    from xdist.scheduler import LoadFileScheduling

    class HeaviestFirst(LoadFileScheduling):
        _ordered = False

        def _assign_work_unit(self, node):
            if not self._ordered:            # the queue is complete at the first hand-out
                weight = lambda scope: FILE_SECONDS.get(Path(scope.split("::")[0]).name, 0)
                units = sorted(self.workqueue.items(), key=lambda kv: -weight(kv[0]))
                self.workqueue.clear()
                self.workqueue.update(units)
                self._ordered = True
            super()._assign_work_unit(node)

    return HeaviestFirst(config, log)
