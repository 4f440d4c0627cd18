"""The force kernel's blocks (knit.particles.find_blocks, ti_kernels.springs.block_forces,
ti_kernels.garment_step.blocked_substeps): which particles they take, and that
visiting them a block at a time gives the forces of the per-particle CSR gather
to float32 rounding (only the order of the sums differs)."""
import numpy as np
import pytest

from knit.config import load_scene
from knit.particles import MIN_RUN, find_blocks
from ti_kernels.springs import LANES, SLOTS

OFFS = np.r_[-3:0, 1:15]                 # SLOTS offsets of a synthetic alike row


def _csr(n, alike):
    """A CSR of n particles: rows of SLOTS entries at OFFS for i in `alike`, else ROW_MIN
    entries to i + 1 (no two alike), all of stiffness 5 (entries at i + 1 wrap around)."""
    rows = [(i + OFFS) if i in alike else (np.full(SLOTS - 1, i + 1) % n) for i in range(n)]
    offset = np.zeros(n + 1, np.int64)
    np.cumsum([len(r) for r in rows], out=offset[1:])
    other = np.concatenate(rows)
    return offset, other, np.full(len(other), 5.0)


def test_whole_runs_give_whole_blocks_and_an_overlapping_last_one():
    assert OFFS.size == SLOTS and LANES == 16 and MIN_RUN <= 10
    alike = set(range(3, 50)) | set(range(60, 70))        # runs of 47 and 10 particles
    b = find_blocks(*_csr(100, alike))
    assert b.start.tolist() == [3, 19, 34, 60]             # 47 = 2 x 16 + 15; 10 padded
    assert b.first.tolist() == [0, 0, 1, 0]                # the overlap: 34's lane 0 is 19's
    assert b.last.tolist() == [16, 16, 16, 10]             # lanes 70-75 read, not kicked
    assert np.all(b.offset == OFFS) and np.all(b.k == 5.0)
    assert b.covered == 57 and len(b.single) == 100 - 57 and len(b.pair) == 0


def test_a_short_run_pads_on_the_side_its_neighbours_are_in_range():
    # lanes 75-90 would read 90 + 14 >= 100: the block takes lanes 69-84 instead
    b = find_blocks(*_csr(100, set(range(75, 85))))
    assert b.start.tolist() == [69] and b.first.tolist() == [6] and b.last.tolist() == [16]
    b = find_blocks(*_csr(20, set(range(3, 13))))           # no 16 lanes fit: left out
    assert len(b.start) == 0 and len(b.single) == 20
    b = find_blocks(*_csr(100, set(range(20, 20 + MIN_RUN - 1))))    # too short a run
    assert len(b.start) == 0


@pytest.fixture(scope="module")
def settled(ti_cpu, coarse_scene):
    from knit.sim import KnitSim
    sim = KnitSim(load_scene(coarse_scene), "walk", ratios=(1.0, 0.0, 0.0))
    sim.blocked = False
    for _ in range(3):
        sim.step()
    return sim


def test_blocks_partition_the_garment_and_match_its_rows(settled):
    m = settled.model
    n, P, b, h = m.particle_count, m.pairs, m.blocks, m.host
    assert b.covered > 0.25 * n         # alike runs (the coarse gauge's courses are short)
    kicked = np.concatenate([s + np.arange(f, e) for s, f, e in zip(b.start, b.first, b.last)])
    visits = np.concatenate([kicked, b.pair, b.pair + P, b.single])
    np.testing.assert_array_equal(np.sort(visits), np.arange(n))     # each exactly once
    for t in range(len(b.start)):
        lanes = b.start[t] + np.arange(LANES)
        assert lanes.min() + b.offset[t].min() >= 0 and lanes.max() + b.offset[t].max() < n
        for i in lanes[b.first[t]:b.last[t]]:
            row = slice(h.adj_offset[i], h.adj_offset[i + 1])
            np.testing.assert_array_equal(h.adj_other[row] - i, b.offset[t])
            np.testing.assert_array_equal(h.adj_k[row], b.k[t])
    outside = np.concatenate([b.pair, b.pair + P, b.single])      # their neighbours' padded copies
    need = np.zeros(n, bool)
    need[outside] = True
    for i in outside:
        need[h.adj_other[h.adj_offset[i]:h.adj_offset[i + 1]]] = True
    np.testing.assert_array_equal(m.halo.to_numpy()[:n].astype(bool), need)
    ell = m.ell_kr.to_numpy()[:len(b.start)]                # k x rest of each lane's entries
    i = b.start[0] + b.first[0]
    row = slice(h.adj_offset[i], h.adj_offset[i + 1])
    np.testing.assert_allclose(ell[0, :, b.first[0]], (h.adj_k * h.adj_rest)[row], rtol=1e-6)


def _one_launch(sim, blocked, dt=None):
    """(x, v, a, v_pred) after one launch of 4 substeps of dt (default the sim's)
    from the sim's state, blocked or not."""
    m = sim.model
    saved = [f.to_numpy() for f in (m.x, m.v, m.a, m.v_pred)]
    sim.blocked, sim_dt = blocked, sim.dt
    sim.dt = sim_dt if dt is None else dt
    n = m.particle_count
    from ti_kernels.garment_step import copy_in
    x, v_pred = sim._working()
    copy_in(m.x, n, x)
    sim._full_launch(n, 1.0)(0, 4)
    out = x.to_numpy()[:n, :3], m.velocities(), m.accelerations(), v_pred.to_numpy()[:n, :3]
    for f, value in zip((m.x, m.v, m.a, m.v_pred), saved):
        f.from_numpy(value)
    sim.blocked, sim.dt = False, sim_dt
    return out


def _reference(sim, x, v_pred):
    """(a, scale) in float64 over the CSR: a = g + F(x, v_pred) / m as the spring
    funcs define it, and scale = the sum over each particle's entries of the
    terms that cancel in a spring's force (k l, k rest, damping |dv|, N) over m:
    float32 rounds each spring's force by a few 1e-7 of its terms."""
    h, damping = sim.model.host, sim.scene.material.damping
    n = len(h.x)
    owner = np.repeat(np.arange(n), np.diff(h.adj_offset))
    d = x[h.adj_other].astype(np.float64) - x[owner]
    dv = v_pred[h.adj_other].astype(np.float64) - v_pred[owner]
    inv_l = 1.0 / np.sqrt(np.maximum(np.einsum("ij,ij->i", d, d), 1e-20))
    s = h.adj_k + inv_l * (damping * np.einsum("ij,ij->i", dv, d) * inv_l
                           - h.adj_k * h.adj_rest)
    f = s[:, None] * d
    w = h.inv_mass[:, None]
    force = np.zeros((n, 3))
    np.add.at(force, owner, f)
    terms = h.adj_k / inv_l + h.adj_k * h.adj_rest + damping * np.linalg.norm(dv, axis=1)
    scale = np.zeros(n)
    np.add.at(scale, owner, terms)
    free = h.inv_mass > 0
    a = np.where(free[:, None], np.asarray(sim.gravity) + w * force, 0.0)
    return a, scale * h.inv_mass


def test_blocked_forces_equal_the_float64_ones_to_rounding(settled):
    # dt = 0: the drift leaves x and v as they are (contacts aside): each gather's
    # accelerations against float64 sums over its own x and v_pred
    for blocked in (True, False):
        x, _, a, v_pred = _one_launch(settled, blocked, dt=0.0)
        ref, scale = _reference(settled, x, v_pred)
        assert np.abs(ref).max() > 10.0                     # springs are working
        err = np.abs(a - ref).max(axis=1)
        assert np.all(err <= 1e-6 * scale), (blocked, (err / scale).max())    # 3e-8 seen


def test_blocked_substeps_equal_the_per_particle_ones_to_rounding(settled):
    x, v, a, _ = _one_launch(settled, True)
    x0, v0, a0, _ = _one_launch(settled, False)
    assert np.abs(x - x0).max() < 1e-6 and np.abs(x0 - settled.model.positions()).max() > 1e-5
    # velocities as far apart as a position rounding of 1e-6 m makes over a substep
    assert np.abs(v - v0).max() < 1e-6 / settled.dt


def test_scaled_stiffness_reaches_the_blocks(ti_cpu, coarse_scene):
    from knit.sim import KnitSim
    sim = KnitSim(load_scene(coarse_scene), "walk", ratios=(1.0, 0.0, 0.0))
    sim.blocked = False
    sim.step()
    k_before = sim.model.blk_k.to_numpy()
    sim.model.scale_stiffness(3.0)
    np.testing.assert_allclose(sim.model.blk_k.to_numpy(), 3.0 * k_before, rtol=1e-6)
    x, _, a, v_pred = _one_launch(sim, True, dt=0.0)
    sim.model.host.adj_k = sim.model.host.adj_k * 3.0     # the float64 reference's springs
    ref, scale = _reference(sim, x, v_pred)
    assert np.all(np.abs(a - ref).max(axis=1) <= 1e-6 * scale)


def test_blocked_frames_follow_the_unblocked_ones(ti_cpu, coarse_scene):
    from knit.sim import KnitSim
    runs = {}
    sim = KnitSim(load_scene(coarse_scene), "walk", ratios=(1.0, 0.0, 0.0))
    for blocked in (True, False):           # one simulation, reset: the same start for both
        sim.reset()
        sim.blocked = blocked
        for _ in range(4):
            sim.step()
        runs[blocked] = sim.model.positions()
    moved = np.abs(runs[False] - runs[False][0]).max()
    assert moved > 0.01
    # float32 rounding of the sums only, grown over 4 frames of ~100 substeps
    assert np.abs(runs[True] - runs[False]).max() < 5e-5
