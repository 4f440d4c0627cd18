"""The adaptive mesh in a running KnitSim (issue 5, parts 3 and 5): the
start-up remesh refills the particle model in place, keeps the mass, needs
no more substeps than the loop lattice, carries the layers over by area,
and the remeshed garment simulates; the default path never remeshes."""
from pathlib import Path

import numpy as np
import pytest

PREVIEW = str(Path(__file__).resolve().parent.parent / "assets" / "scenes" / "preview.toml")


@pytest.fixture(scope="module")
def remeshed(ti_cpu):
    from knit.config import load_scene
    from knit.sim import KnitSim
    sim = KnitSim(load_scene(PREVIEW), "walk")
    before = {"labels": sim.layers.labels.copy(), "substeps": sim.substeps, "V": sim.vertex_count,
              "mass": float(sim.builder.arrays().mass.sum()), "faces": sim.faces.copy(),
              "fields": (id(sim.model.x), id(sim.model.adj_k), id(sim.layers.dyn_G)),
              "capacity": (sim.model.capacity_particles, sim.model.capacity_springs)}
    sim.start_remesh(progress=False)
    return sim, before


def test_default_path_does_not_remesh(remeshed):
    import inspect
    from knit.config import load_scene
    from knit.sim import KnitSim
    assert load_scene(PREVIEW).remesh.enabled is False
    assert inspect.signature(KnitSim).parameters["remesh"].default is False


def test_remesh_refills_in_place_keeps_mass_and_substeps(remeshed):
    sim, before = remeshed
    a = sim.builder.arrays()
    assert sim.mesh is not None and sim.vertex_count == sim.mesh.vertex_count
    assert sim.particle_count == 2 * sim.vertex_count and len(sim.rest_x) == sim.particle_count
    assert (id(sim.model.x), id(sim.model.adj_k), id(sim.layers.dyn_G)) == before["fields"]
    assert (sim.model.capacity_particles, sim.model.capacity_springs) == before["capacity"]
    assert abs(a.mass.sum() - before["mass"]) <= 1e-3 * before["mass"]          # 0.1 %
    assert sim.substeps <= before["substeps"]                                      # stability bound
    print(f"\npreview: {before['V']} -> {sim.vertex_count} vertices, substeps "
          f"{before['substeps']} -> {sim.substeps}, {sim.remesh_ms:.0f} ms")


def test_layers_carried_over_by_area(remeshed):
    """Each new vertex takes the layer of the old vertex it is made most of:
    the share of the garment's area in each layer stays within 2 % (vertex
    counts do not: the loose layer is refined, the floating coarsened)."""
    from knit.cuboid import vertex_areas
    sim, before = remeshed
    a0 = vertex_areas(sim.garment.vertices, sim.garment.faces)
    a1 = vertex_areas(sim.mesh.X, sim.mesh.faces)
    assert len(sim.layers.labels) == sim.vertex_count
    for k in range(3):
        s0 = a0[before["labels"] == k].sum() / a0.sum()
        s1 = a1[sim.layers.labels == k].sum() / a1.sum()
        assert abs(s1 - s0) <= 0.02, (k, s0, s1)
    assert sim.layers.n_phys + sim.layers.n_float == sim.particle_count


def test_remeshed_garment_simulates(remeshed):
    sim, _ = remeshed
    for _ in range(12):
        sim.step()
    x, v = sim.model.positions(), sim.model.velocities()
    assert np.all(np.isfinite(x)) and np.all(np.isfinite(v))
    assert sim.guard.recoveries == 0
    assert sim.penetration() <= sim.scene.simulation.collision_margin + 2e-3
    assert sim.info()["vertices"] == sim.vertex_count
