"""Full physics on padded (vec4) copies of x and v_pred (knit.sim, ti_kernels.springs.load3):
the same numbers as on the model's vec3 fields, bit for bit (the per-particle
gather; the blocked one, which sums in another order, is tests/test_blocks.py's);
and one substep per kernel launch as two."""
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


def test_one_substep_per_launch_equals_two_bit_for_bit(ti_cpu, coarse_scene, monkeypatch):
    """KNITSIM_UNROLL (the tests' 1, the command line's 2): the same frames, bit
    for bit, in the default hybrid: its settle frames run blocked full physics,
    the rest the hybrid's substeps (an odd count's remainder launch of 1 under
    2 is the kernel 1 runs). One simulation runs both, reset in between: a
    reset starts the same frames again."""
    from knit.cli import substep_unroll
    from knit.sim import UNROLL, KnitSim
    monkeypatch.setenv("KNITSIM_UNROLL", "2")
    assert substep_unroll() == 2
    monkeypatch.delenv("KNITSIM_UNROLL")
    assert substep_unroll() == UNROLL == 2                # the command line's default
    monkeypatch.setenv("KNITSIM_UNROLL", "1")
    scene = load_scene(coarse_scene)
    scene.simulation.settle_frames = 3              # the hybrid's frames after the settle
    scene.layers.calibration_frames = 4             # any division will do
    scene.simulation.substeps = 57                  # odd (the bound's is 56): 2 needs a remainder
    sim = KnitSim(scene, "walk")
    assert sim.unroll == 1 and sim.layers.active and sim.substeps == 57
    out = {}
    for unroll in (1, 2):
        sim.unroll = unroll
        sim.reset()
        assert sim._launch_steps() == ([1] if unroll == 1 else [1, 2])
        for _ in range(6):
            sim.step()
        m = sim.model
        out[unroll] = (m.positions(), m.velocities(), m.v_pred.to_numpy()[:m.particle_count])
    assert np.abs(out[1][1]).max() > 0.01                            # it moved
    for got, want in zip(out[2], out[1]):
        np.testing.assert_array_equal(got, want)
