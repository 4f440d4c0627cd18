"""Full physics on padded (vec4) copies of x and v_pred (knit.sim, ti_kernels.springs.load3):
the same numbers as on the model's vec3 fields, bit for bit (the per-particle
gather; the blocked one, which sums in another order, is tests/test_blocks.py's)."""
import numpy as np
import pytest

from knit.config import load_scene

FRAMES = 4


def _run(scene_path, padded):
    from knit.sim import KnitSim
    sim = KnitSim(load_scene(scene_path), "walk", ratios=(1.0, 0.0, 0.0))
    sim.padded, sim.blocked = padded, False
    for _ in range(FRAMES):
        sim.step()
    m = sim.model
    return m.positions(), m.velocities(), m.accelerations(), m.v_pred.to_numpy()[:m.particle_count]


def test_padded_substeps_equal_the_vec3_ones_bit_for_bit(ti_cpu, coarse_scene):
    x, v, a, vp = _run(coarse_scene, True)
    x0, v0, a0, vp0 = _run(coarse_scene, False)
    assert np.abs(x0 - x0[0]).max() > 0.01 and np.abs(v0).max() > 0.01   # it moved
    for got, want in ((x, x0), (v, v0), (a, a0), (vp, vp0)):
        np.testing.assert_array_equal(got, want)


def test_a_new_sim_runs_padded(ti_cpu, coarse_scene):
    from knit.sim import KnitSim
    sim = KnitSim(load_scene(coarse_scene), "walk", ratios=(1.0, 0.0, 0.0))
    assert sim.padded and sim.blocked and sim.x4.n == 4 and sim.x4.shape[0] == sim.model.capacity_particles
