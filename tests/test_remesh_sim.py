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
    assert sim.model.pairs == sim.vertex_count         # the layers paired for the force gather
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


# ---------------------------------------------------------------- the yarn and the picture (issue 5, parts 4, 5)

@pytest.fixture(scope="module")
def session(ti_cpu):
    """A remeshed preview session with its yarn, headless and small."""
    from knit.config import load_scene
    from knit.session import Session
    scene = load_scene(PREVIEW)
    scene.remesh.every = 2
    s = Session(scene, "walk", size=(160, 120), show_window=False, view="both", remesh=True)
    yield s
    s.close()


def _lattice_yarn_at_rest(sim, yarn):
    from knit.adaptive import layer_points
    pl = yarn.placement
    return layer_points(sim.lattice_rest_x, sim.garment.vertex_count, pl.bp_tri,
                        pl.bp_bary.astype(np.float64), pl.bp_g)


def test_yarn_follows_the_remesh_and_no_point_jumps(session):
    """The yarn's bonding points re-embedded in every new mesh (material
    coordinates located in its charts, an offset in the face frame): at the
    start-up remesh they are where the lattice put them at rest, and at a
    remesh of the running garment no point moves more than 0.5 mm (issue 5,
    part 4); the yarn's fields are rewritten in place."""
    sim, yarn = session.sim, session.yarn
    fields = tuple(id(f) for f in (yarn.bp_tri, yarn.bp_bary, yarn.bp_off, yarn.bp))
    yarn.compute_points(sim.model.x)
    assert np.abs(yarn.bonding_points_numpy() - _lattice_yarn_at_rest(sim, yarn)).max() <= 0.5e-3
    for _ in range(6):
        session.advance()
    yarn.compute_points(sim.model.x)
    before = yarn.bonding_points_numpy()
    V0 = sim.vertex_count
    assert sim.remesh_now() is not None
    yarn.compute_points(sim.model.x)
    jump = np.linalg.norm(yarn.bonding_points_numpy() - before, axis=1).max()
    assert jump <= 0.5e-3
    assert yarn.n_vertices == sim.vertex_count and yarn.bp_tri.to_numpy().max() < sim.vertex_count
    assert tuple(id(f) for f in (yarn.bp_tri, yarn.bp_bary, yarn.bp_off, yarn.bp)) == fields
    print(f"\nremesh at frame {sim.frame}: {V0} -> {sim.vertex_count} vertices, the largest "
          f"yarn jump {jump * 1e3:.4f} mm")


def test_renderer_draws_the_current_mesh(session):
    """The garment surface's slots hold the simulation mesh now: its faces
    (the rest degenerate), its vertex count; the yarn's buffers stay behind them."""
    sim, r = session.sim, session.renderer
    assert r.garment_vertices == sim.vertex_count
    assert np.array_equal(r.garment_faces - r.n_body, sim.faces)
    idx = r.indices.to_numpy()[:3 * r.n_prefix_faces].reshape(-1, 3)
    g = idx[len(r.body_faces):]
    assert np.array_equal(g[:len(sim.faces)], sim.faces + r.n_body)
    assert not np.any(g[len(sim.faces):])
    img = session.render_frame()
    garment = np.abs(img.astype(int) - np.array(sim.scene.render.garment_color) * 255).sum(axis=2) < 90
    assert garment.mean() > 0.02                       # the sweater is drawn


def test_remesh_schedule_keeps_its_share(session):
    """Remeshes between frames every [remesh] every frames from the current
    state, the interval stretched so that they stay within max_share of the
    frame time on average; sim.times and info record them."""
    sim = session.sim
    sc = sim.scene
    n0 = sim.times.remeshes
    while sim.times.remeshes == n0:                   # the first scheduled remesh
        assert sim.frame <= sc.simulation.settle_frames + 2 * sc.remesh.every
        session.advance()
    t, r = sim.times, sc.remesh
    assert sim.frame >= sc.simulation.settle_frames + r.every
    assert t.per_frame()["remesh"] > 0 and 0 < t.remesh_share() <= 1
    frame_ms = sim.recent_frame_ms()                # the median of the last frames, no remesh
    assert 0 < frame_ms <= np.median(sim._recent_ms) + 1e-9
    gap = sim.next_remesh - sim.frame
    # the next one waits long enough for this one's cost to be max_share of the frames
    assert gap >= r.every and gap >= sim.last_remesh_ms * (1 - r.max_share) / (r.max_share * frame_ms)
    session.advance()
    rec = sim.info()["remesh"]
    assert rec["vertices_adaptive"] == sim.vertex_count and rec["remeshes"] == t.remeshes
    assert abs(rec["mass_change_rel"]) <= 1e-3
    x = sim.model.positions()
    assert np.all(np.isfinite(x)) and sim.penetration() <= sc.simulation.collision_margin + 2e-3
    print(f"\n{t.remeshes} remeshes, {rec['remesh_ms_avg']:.0f} ms each, "
          f"{100 * rec['share']:.1f} % of the frame time")


# ---------------------------------------------------------------- the command line (issue 5, part 7)

def _run(*args):
    import os
    import subprocess
    import sys
    root = Path(PREVIEW).parent.parent.parent
    env = dict(os.environ, TI_SKIP_VERSION_CHECK="ON", KNITSIM_PROGRESS="0")
    env.pop("DISPLAY", None)
    return subprocess.run([sys.executable, str(root / "main.py"), *args], cwd=root, env=env,
                          capture_output=True, text=True, timeout=600)


def test_scene_key_turns_remeshing_on_and_info_reports_the_sims_mesh(tmp_path):
    import json
    scene = tmp_path / "remeshed.toml"
    scene.write_text(Path(PREVIEW).read_text() + "\n[remesh]\nenabled = true\n")
    r = _run("info", "--json", "--scene", str(scene))
    assert r.returncode == 0, r.stderr
    info = json.loads(r.stdout)
    rec = info["remesh"]
    assert set(rec) >= {"vertices_uniform", "vertices_adaptive", "max_F", "min_angle_deg",
                        "mass_change_rel", "ms"}
    assert info["vertices"] == rec["vertices_adaptive"] and info["particles"] == 2 * info["vertices"]
    assert rec["max_F"] <= 1.0 + 1e-9 and rec["min_angle_deg"] >= 10.0
    assert abs(rec["mass_change_rel"]) <= 1e-3


def test_export_remesh_view_mesh_writes_frames(tmp_path):
    out = tmp_path / "frames"
    r = _run("export", "--scene", PREVIEW, "--remesh", "--view", "mesh", "--frames", "2",
             "--size", "160x120", "--out", str(out))
    assert r.returncode == 0, r.stderr
    assert len(list(out.glob("*.png"))) == 2
    assert "remesh: 3283 -> " in r.stdout


# ---------------------------------------------------------------- remeshing levels (issue 7, part 7)

def test_coarseness_scales_the_motion_terms_and_keeps_the_curvature_term(remeshed):
    """Coarseness k asks the edges the motion sets k times longer: with the
    curvature term off, the tension tensors (and their clamps, [1/max_edge^2,
    1/min_edge^2]) are the level-1 ones over k^2. The curvature term is
    kept: with the motion term off, a vertex whose level-1 tensor lies within
    both levels' clamps has the same tensor at level k (a coarse edge across
    a turning surface chords into the body: scaled too, 2.9 % of the default
    sweater's points sank over 1 mm at 0/1/0 x2, against 0.5 %)."""
    import dataclasses
    sim, _ = remeshed
    r, V = sim.remesher, sim.vertex_count
    x, v = sim.model.positions()[:V].astype(np.float64), sim.model.velocities()[:V].astype(np.float64)
    v = v + np.random.default_rng(0).normal(0.0, 0.05, v.shape)      # some motion to refine by
    base = r.params

    def both(labels, **kw):
        try:
            r.params = dataclasses.replace(base, **kw)
            R1 = r.tension(sim.mesh, x, v, labels)
            r.params = dataclasses.replace(base, coarseness=2.0, **kw)
            R2 = r.tension(sim.mesh, x, v, labels)
        finally:
            r.params = base
        return np.concatenate(R1), np.concatenate(R2)

    R1, R2 = both(sim.layers.labels, refine_angle=1e12, velocity_weight=5.0)   # motion alone
    assert np.allclose(R2, R1 / 4.0, rtol=1e-9, atol=0.0)
    lo, hi = 0.004, 0.3                      # m: wide clamps (the preview's are 25-30 mm)
    R1, R2 = both(None, velocity_weight=0.0, min_edge=lo, max_edge=hi)          # curvature alone
    top1, top2 = np.linalg.eigvalsh(R1)[:, 1], np.linalg.eigvalsh(R2)[:, 1]   # across the turn
    inside = (top1 > 1.5 / hi ** 2) & (top1 < 1.0 / (1.5 * 2.0 * lo) ** 2)
    assert inside.mean() > 0.05, inside.mean()
    # (to 1e-3: the other direction's clamp differs between the levels, and the
    # clamp in the rest metric couples the two a little; scaled, it is 0.25)
    np.testing.assert_allclose(top2[inside], top1[inside], rtol=1e-3, atol=0.0)


def test_set_remesh_switches_the_level_online(session):
    """The frame-budget controller's switch: set_remesh(2.0) remeshes the
    running garment now at twice the edge length (fewer vertices, the mass
    kept, the yarn re-embedded without a jump, the renderer on the new mesh),
    set_remesh(True) goes back to level 1; the lattice is never a level."""
    sim, yarn, r = session.sim, session.yarn, session.renderer
    session.advance()
    V1, m1 = sim.vertex_count, float(sim.builder.arrays().mass.sum())
    yarn.compute_points(sim.model.x)
    before = yarn.bonding_points_numpy()
    assert sim.set_remesh(2.0) is not None and sim.remesh_coarseness == 2.0
    V2 = sim.vertex_count
    assert V2 < 0.7 * V1
    assert abs(float(sim.builder.arrays().mass.sum()) - m1) <= 1e-3 * m1
    yarn.compute_points(sim.model.x)
    assert np.linalg.norm(yarn.bonding_points_numpy() - before, axis=1).max() <= 0.5e-3
    assert r.garment_vertices == sim.vertex_count
    assert sim.next_remesh == sim.frame + max(sim.scene.remesh.every, 1)
    assert sim.set_remesh(2.0) is None                    # already there: nothing done
    for _ in range(3):
        session.advance()                                 # a scheduled remesh keeps the level
    assert sim.remesh_coarseness == 2.0 and abs(sim.vertex_count - V2) <= 0.2 * V2
    x = sim.model.positions()
    assert np.all(np.isfinite(x)) and sim.guard.recoveries == 0
    assert sim.set_remesh(True) is not None and sim.remesh_coarseness == 1.0
    assert sim.vertex_count > 1.3 * V2
    with pytest.raises(ValueError, match="loop lattice"):
        sim.set_remesh(False)
    with pytest.raises(ValueError, match=">= 1"):
        sim.set_remesh(0.5)
    print(f"\nlevels: x1 {V1} -> x2 {V2} -> x1 {sim.vertex_count} vertices")


def test_a_lattice_simulation_has_no_remeshing_level(ti_cpu):
    from knit.budget import remesh_level
    from knit.config import load_scene
    from knit.sim import KnitSim
    sim = KnitSim(load_scene(PREVIEW), "walk", ratios=(1.0, 0.0, 0.0))
    assert sim.remesh_coarseness is None and remesh_level(sim) is False
    assert sim.set_remesh(False) is None
    with pytest.raises(ValueError, match="loop lattice"):
        sim.set_remesh(2.0)


# ---------------------------------------------------------------- off the frame loop (knit.remesh_worker)

def test_remesh_worker_matches_the_remesher_and_applies_without_a_jump(ti_cpu, capsys):
    """The live window's worker process remeshes a snapshot of a frame while
    the frames go on: its mesh is the one the same remesher makes in this
    process from the same snapshot (numpy's scan both), and applied frames
    later it moves no particle kept from the old mesh (the displacement since
    the snapshot carried over); stale work is dropped after an in-line
    remesh; a worker that dies leaves the remeshing in line."""
    import time
    from knit.adaptive import GarmentRemesher, params_from_scene
    from knit.config import load_scene
    from knit.remesh_worker import RemeshWorker
    from knit.sim import KnitSim
    scene = load_scene(PREVIEW)
    scene.remesh.every = 3
    sim = KnitSim(scene, "walk", remesh=True)
    for _ in range(scene.simulation.settle_frames - 1):
        sim.step()
    w = sim.remesh_worker = RemeshWorker(sim)
    applied = []
    sim.remesh_hooks.append(lambda s, x_old: applied.append((x_old.copy(), s.model.positions())))
    try:
        t0 = time.perf_counter()
        while not w._ready():                               # the process builds its remesher
            assert time.perf_counter() - t0 < 120 and not w.dead
            time.sleep(0.05)
        sent = None
        while sim.times.remeshes == 0:
            V = sim.vertex_count
            sim.step()                                      # sends a job, later applies it
            if sent is None and w.busy is not None:
                sent = (sim.mesh, sim._worker_snapshot.copy(), sim.model.velocities()[:V].astype(np.float64),
                        sim.layers.labels.copy(), sim.frame)
            assert sim.frame < scene.simulation.settle_frames + 200 and not w.dead
        mesh0, x0, v0, labels0, frame0 = sent
        assert sim.frame > frame0                           # applied frames after the snapshot
        res = sim.remesh_result
        ref = GarmentRemesher(sim.garment, params_from_scene(scene), scene.material.areal_density)
        expect = ref.remesh(mesh0, x0, v0, labels0)
        assert np.array_equal(res.mesh.faces, expect.mesh.faces)
        np.testing.assert_array_equal(res.x, expect.x)
        # the vertices kept from the old mesh stay where the frame left them, both layers
        (x_old, x_new), = applied
        T = res.transfer.tocsr()
        kept = np.nonzero((T.getnnz(axis=1) == 1) & (T.max(axis=1).toarray().ravel() == 1.0))[0]
        src = T[kept].indices
        V0, V1 = len(x0), sim.vertex_count
        assert len(kept) > 0.5 * V1 and not np.allclose(x_old[src], x0[src], atol=1e-4)   # it moved since
        np.testing.assert_allclose(x_new[kept], x_old[src], atol=2e-6)
        np.testing.assert_allclose(x_new[V1 + kept], x_old[V0 + src], atol=2e-6)
        assert sim.guard.recoveries == 0
        # a job made for an older mesh is dropped: remesh in line while one is in flight
        sim.next_remesh = sim.frame
        sim.step()                                          # sends the next job
        assert w.busy is not None
        sim.remesh_now()
        n = sim.times.remeshes
        while w.busy is not None:
            sim.step()
        assert sim.times.remeshes == n                      # the stale result was not applied
        # a worker that dies: the sim says so and remeshes in line
        w._proc.terminate()
        w._proc.join(timeout=10)
        sim.next_remesh = sim.frame + 1
        while sim.remesh_worker is not None:
            sim.step()
            assert sim.frame < sim.next_remesh + 5
        sim.step()
        assert sim.times.remeshes == n + 1
        assert "remesh worker failed" in capsys.readouterr().err
    finally:
        w.close()
        sim.remesh_worker = None
