"""The hybrid layers (issue 4): detail complexity, region factor, division,
hysteresis, the calibration cache, the near-rigid floating layer, seams,
and that the hybrid reduces to full physics exactly."""
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from knit import layers as L

ROOT = Path(__file__).resolve().parent.parent
PREVIEW = ROOT / "assets" / "scenes" / "preview.toml"


@pytest.fixture(scope="module")
def preview_mesh():
    from knit import build_cache
    from knit.config import load_scene
    scene = load_scene(PREVIEW)
    avatar = build_cache.avatar(scene.mannequin)     # the builds the simulations start from
    g = build_cache.garment(scene, avatar)
    off, nbr = L.vertex_adjacency(g.faces, g.vertex_count)
    return scene, avatar, g, off, nbr


@pytest.fixture(autouse=True)
def private_cache(tmp_path_factory, monkeypatch):
    monkeypatch.setenv("KNITSIM_CACHE", str(tmp_path_factory.getbasetemp() / "knitsim-cache"))
    monkeypatch.setenv("KNITSIM_PROGRESS", "0")


def rest_sigma(scene, avatar, g, off, nbr):
    """A real region factor of the rest garment: its gap to the body and detail."""
    gap, _ = avatar.sdf(g.vertices)
    D = L.detail_complexity(g.vertices, g.normals, off, nbr)
    return L.region_factor(gap, D, 0.5)


# ---- pure functions

def test_detail_complexity_is_zero_on_a_plane_and_h2_over_2r_on_a_sphere():
    import trimesh
    R = 0.1
    s = trimesh.creation.icosphere(subdivisions=4, radius=R)
    off, nbr = L.vertex_adjacency(s.faces, len(s.vertices))
    d = L.detail_complexity(s.vertices, s.vertex_normals, off, nbr)
    src = np.repeat(np.arange(len(s.vertices)), np.diff(off))
    h2 = np.bincount(src, weights=np.sum((s.vertices[nbr] - s.vertices[src]) ** 2, axis=1)) / np.diff(off)
    # a neighbour at chord h lies h^2 / (2R) below the tangent plane
    np.testing.assert_allclose(d, h2 / (2 * R), rtol=0.02)
    grid = np.stack(np.meshgrid(np.arange(6.0), np.arange(6.0)), -1).reshape(-1, 2)
    pts = np.c_[grid, np.zeros(len(grid))]
    faces = np.array([[r * 6 + c, r * 6 + c + 1, (r + 1) * 6 + c] for r in range(5) for c in range(5)]
                     + [[r * 6 + c + 1, (r + 1) * 6 + c + 1, (r + 1) * 6 + c]
                        for r in range(5) for c in range(5)])
    off, nbr = L.vertex_adjacency(faces, len(pts))
    d = L.detail_complexity(pts, np.tile([0.0, 0.0, 1.0], (len(pts), 1)), off, nbr)
    assert np.abs(d).max() < 1e-12


def test_region_factor_is_the_papers_weighted_sum():
    G = np.array([0.0, 0.01, 0.02, -0.005])
    D = np.array([0.004, 0.0, 0.002, 0.001])
    s = L.region_factor(G, D, 0.3)
    np.testing.assert_allclose(s, 0.3 * np.maximum(G, 0) / 0.02 + 0.7 * D / 0.004)
    assert np.argsort(L.region_factor(G, D, 1.0))[-1] == 2      # a = 1: by the gap alone
    assert np.argsort(L.region_factor(G, D, 0.0))[-1] == 0      # a = 0: by the detail alone


@pytest.mark.parametrize("ratios", [(0.35, 0.30, 0.35), (0.2, 0.6, 0.2), (0.1, 0.8, 0.1),
                                    (0.5, 0.0, 0.5)])
def test_division_keeps_the_requested_proportions_within_2_percent(preview_mesh, ratios):
    scene, avatar, g, off, nbr = preview_mesh
    labels = L.divide(rest_sigma(*preview_mesh), ratios, off, nbr, min_island=16)
    share = np.bincount(labels, minlength=3) / len(labels)
    np.testing.assert_allclose(share, ratios, atol=0.02)


def test_division_leaves_no_islands_and_low_sigma_is_tight(preview_mesh):
    scene, avatar, g, off, nbr = preview_mesh
    sigma = rest_sigma(*preview_mesh)
    labels = L.divide(sigma, (0.35, 0.30, 0.35), off, nbr, min_island=16)
    comp = L._components(labels, off, nbr)
    assert np.bincount(comp).min() >= 16
    means = [sigma[labels == k].mean() for k in range(3)]
    assert means[0] < means[1] < means[2]
    # without the island filter, a noisy sigma does make islands (the filter is what removes them)
    noisy = sigma + np.random.default_rng(0).normal(0, sigma.std(), len(sigma))
    raw = L.divide(noisy, (0.35, 0.30, 0.35), off, nbr, min_island=1)
    assert np.bincount(L._components(raw, off, nbr)).min() < 16
    clean = L.divide(noisy, (0.35, 0.30, 0.35), off, nbr, min_island=16)
    assert np.bincount(L._components(clean, off, nbr)).min() >= 16


def test_hysteresis_holds_a_steady_poses_labels_still(preview_mesh):
    scene, avatar, g, off, nbr = preview_mesh
    sigma = rest_sigma(*preview_mesh)
    rng = np.random.default_rng(1)
    first = L.divide(sigma, (0.35, 0.30, 0.35), off, nbr, min_island=16)
    flips_with, flips_without = 0, 0
    prev_with = prev_without = first
    for _ in range(10):          # a steady pose: the same sigma up to sampling noise
        s = sigma * (1 + rng.normal(0, 0.01, len(sigma)))
        w = L.divide(s, (0.35, 0.30, 0.35), off, nbr, previous=prev_with, hysteresis=0.02,
                     min_island=16)
        wo = L.divide(s, (0.35, 0.30, 0.35), off, nbr, min_island=16)
        flips_with += int(np.sum(w != prev_with))
        flips_without += int(np.sum(wo != prev_without))
        prev_with, prev_without = w, wo
    assert flips_with == 0
    assert flips_without > 0
    # a real change (sigma reversed) still moves the labels past the hysteresis
    moved = L.divide(-sigma, (0.35, 0.30, 0.35), off, nbr, previous=first, hysteresis=0.02,
                     min_island=16)
    assert np.mean(moved != first) > 0.3


# ---- with the simulation

def make_sim(ti_cpu, ratios, clip=None, simulation=None, **layer_keys):
    from knit.config import load_scene
    from knit.sim import KnitSim
    scene = load_scene(PREVIEW)
    scene = replace(scene, layers=replace(scene.layers, **layer_keys))
    if simulation:
        scene = replace(scene, simulation=replace(scene.simulation, **simulation))
    return KnitSim(scene, clip, ratios=ratios)


EXACT_SCRIPT = """
import sys
from dataclasses import replace
import numpy as np, taichi as ti
from knit.cli import opt_level
ti.init(arch=ti.cpu, fast_math=False, offline_cache=True, opt_level=opt_level())
import knit.sim as ks
from knit.config import load_scene
base = load_scene(sys.argv[1])

# the hybrid without a floating layer against full physics: one simulation, both ways
scene = replace(base, layers=replace(base.layers, self_collision=False))
sim = ks.KnitSim(scene, ratios=(1.0, 0.0, 0.0))
runs = {}
for ratios in ((1.0, 0.0, 0.0), (0.5, 0.0, 0.5)):
    sim.set_ratios(ratios)
    sim.reset()
    c = sim.layers.counts()
    print("LAYERS", *ratios, int(sim.layers.active), c["tight"], c["floating"], c["loose"])
    for _ in range(28):          # the settle frames (full physics in both), then 8 hybrid ones
        sim.step()
    runs[ratios] = sim.model.positions(), sim.model.velocities()
(a, va), (b, vb) = runs.values()
print("EXACT", int(np.array_equal(a, b)), int(np.array_equal(va, vb)),
      float(np.abs(a - sim.rest_x).max()))

# the hybrid substeps by the floating flag, over the active list, and on one thread
scene = replace(base, simulation=replace(base.simulation, settle_frames=8),
                layers=replace(base.layers, calibration_frames=30))
sim = ks.KnitSim(scene, ratios=(0.2, 0.6, 0.2))
ways = {"flag": (0.0, 0), "list": (1.01, 0), "serial": (1.01, 10 ** 9)}
out = {}
for w, (ks.LIST_SHARE, ks.SERIAL_BELOW) in ways.items():
    sim.reset()
    for _ in range(14):          # the settle frames, then 6 hybrid ones
        sim.step()
    out[w] = sim.model.positions(), sim.model.velocities()
h = sim.layers
print("COUNTS", sim.particle_count, h.n_phys, h.n_active, int(h.self_colliding))
for w in ("list", "serial"):
    print("SAME", w, int(np.array_equal(out["flag"][0], out[w][0])),
          int(np.array_equal(out["flag"][1], out[w][1])))
print("MOVED", float(np.abs(out["flag"][0] - sim.rest_x).max()))
"""


@pytest.fixture(scope="module")
def exact_runs(tmp_path_factory, coarse_scene):
    """EXACT_SCRIPT's lines, keyed by their first word: in a process of its own,
    for LLVM's fast-math off (ti.init), on the coarse sweater."""
    import os
    import subprocess
    import sys
    cache = tmp_path_factory.mktemp("exact-cache")
    env = dict(os.environ, TI_SKIP_VERSION_CHECK="ON", PYTHONPATH=str(ROOT),
               KNITSIM_CACHE=str(cache), KNITSIM_PROGRESS="0")
    r = subprocess.run([sys.executable, "-c", EXACT_SCRIPT, str(coarse_scene)], capture_output=True,
                       text=True, env=env, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    lines = {}
    for ln in r.stdout.splitlines():
        if ln.split() and ln.split()[0] in ("LAYERS", "EXACT", "COUNTS", "SAME", "MOVED"):
            lines.setdefault(ln.split()[0], []).append(ln.split()[1:])
    return lines


def test_hybrid_without_floating_layer_equals_full_physics_exactly(exact_runs):
    """Bit for bit, with LLVM's fast-math off: with it on (the default) the two
    kernels' sums may be reassociated differently and agree to rounding only.
    One simulation runs full physics (the plain kernel), then 0.5/0/0.5 (the
    hybrid's, with tight and loose layers and no floating one), reset between."""
    (full, hyb) = exact_runs["LAYERS"]
    assert full[3] == "0" and hyb[3] == "1"           # the plain kernel, then the hybrid one
    tight, floating, loose = (int(v) for v in hyb[4:])
    assert tight > 0 and loose > 0 and floating == 0
    line = exact_runs["EXACT"][0]
    assert line[0] == "1" and line[1] == "1"             # positions and velocities identical
    assert float(line[2]) > 1e-3                          # and the garment moved


def test_hybrid_substeps_over_the_active_list_equal_the_flag_loop_exactly(exact_runs):
    """The hybrid substeps visit either every particle (by the floating flag)
    or only the physical particles and the floating ones a spring ties to
    them, in parallel or on one thread: with a floating layer, a loose layer
    and its self-collision, all three give the same positions and velocities
    bit for bit (fast-math off, as above), though the list leaves most
    floating particles out. One simulation runs the three ways, reset between."""
    n, phys, active, sc = (int(v) for v in exact_runs["COUNTS"][0])
    assert sc == 1 and 0 < phys < active < 0.8 * n       # a boundary ring, most floating left out
    assert exact_runs["SAME"] == [["list", "1", "1"], ["serial", "1", "1"]]
    assert float(exact_runs["MOVED"][0][0]) > 1e-3


def test_calibration_is_cached_by_scene_and_motion(ti_cpu, tmp_path, monkeypatch):
    """One simulation calibrates (a file written), calibrates again (the file
    read, not recomputed), and for another motion (another key); a damaged
    file is recomputed, not trusted."""
    monkeypatch.setenv("KNITSIM_CACHE", str(tmp_path))
    sim = make_sim(ti_cpu, (0.35, 0.30, 0.35), calibration_frames=6)
    h = sim.layers
    files = sorted(tmp_path.glob("calibration-*.npz"))
    assert len(files) == 1 and h.calibration_path == files[0]
    G, D = h.dynamic_data()
    labels = h.labels.copy()
    stamp = files[0].stat().st_mtime_ns
    for f in (h.dyn_G, h.dyn_D, h.dyn_D2):
        f.fill(0.0)
    def refuse():
        raise AssertionError("calibrated again instead of reading the file")
    with monkeypatch.context() as m:                # a recomputation steps the simulation
        m.setattr(sim, "step", refuse)
        h.calibrate()
    assert sorted(tmp_path.glob("calibration-*.npz")) == files     # read, not recomputed
    assert files[0].stat().st_mtime_ns == stamp
    np.testing.assert_array_equal(h.dynamic_data()[0], G)
    np.testing.assert_array_equal(h.dynamic_data()[1], D)
    h.divide(hysteresis=False)
    np.testing.assert_array_equal(h.labels, labels)
    sim.set_clip("arm_raise")
    h.calibrate()
    assert len(list(tmp_path.glob("calibration-*.npz"))) == 2      # another motion, another key
    assert not np.array_equal(h.dynamic_data()[0], G)
    # the gap is the body distance: positive outside, a few cm for this ease
    assert 0.0 < np.median(G) < 0.06
    # a corrupt cache file is recomputed, not trusted
    files[0].write_bytes(b"not an npz")
    sim.set_clip("walk")
    h.calibrate()
    with np.load(files[0]) as z:
        assert z["G"].shape == G.shape
    np.testing.assert_array_equal(h.dynamic_data()[0], G)          # the same run, the same data


def rigid_clip():
    """The whole body turns and slides as one: the pelvis rotates, the root moves."""
    from knit.motion import clip_from_dict
    return clip_from_dict({"duration": 2.0, "key": [
        {"t": 0.0, "pelvis": [0, 0, 0], "root": [0, 0, 0]},
        {"t": 1.0, "pelvis": [0, 25, 0], "root": [0.05, 0.02, 0.0]}]}, name="rigid")


def test_near_rigid_keeps_edge_lengths_exactly_under_a_rigid_body_motion(ti_cpu):
    """All floating, the body turning and sliding as one. The collision margin
    is 0 here: the rest garment touches the body in places, and a 1 mm margin
    would push those particles out in the first frame, a (tiny) deformation
    that is the collision's, not the solve's."""
    sim = make_sim(ti_cpu, (0.0, 1.0, 0.0), clip=rigid_clip(), simulation={"collision_margin": 0.0},
                   calibration_frames=20)
    assert sim.layers.counts()["floating"] == sim.vertex_count
    for _ in range(sim.scene.simulation.settle_frames):   # settles in full physics
        sim.step()
    x0 = sim.model.positions().astype(np.float64)
    for _ in range(35):
        sim.step()
    x = sim.model.positions().astype(np.float64)
    assert np.abs(x - x0).max() > 0.02                     # it moved several cm
    # every spring keeps its length to f32's resolution at 1.5 m from the
    # origin (1.2e-7 m); the shortest (0.5 mm, at a graft) makes that 2.4e-4 relative
    assert sim.layers.residual() < 1e-3
    ij = sim.model.host.spring_ij
    l0 = np.linalg.norm(x0[ij[:, 0]] - x0[ij[:, 1]], axis=1)
    l1 = np.linalg.norm(x[ij[:, 0]] - x[ij[:, 1]], axis=1)
    assert np.abs(l1 - l0).max() < 5e-6      # m: 35 frames of f32 rounding, a few ulps each


def test_near_rigid_under_the_arm_raise_and_seams(ti_cpu):
    """Floating edges stay near their reference lengths while the arm rises,
    and where the layers meet the solve moves a floating particle less than
    1 mm from where the body's motion put it (the physical neighbours saw
    that position during the substeps): no seam jumps."""
    sim = make_sim(ti_cpu, (0.35, 0.30, 0.35), clip="arm_raise", calibration_frames=60)
    h, m = sim.layers, sim.model
    ij = m.host.spring_ij
    worst_jump, devs = 0.0, []
    for f in range(60):
        before = h.labels.copy()
        sim.step()
        if f < 25:
            continue
        same = np.concatenate([before == h.labels] * 2)
        x = m.positions().astype(np.float64)
        fl = np.concatenate([h.labels == L.FLOATING] * 2)
        a, b = fl[ij[:, 0]], fl[ij[:, 1]]
        boundary = np.zeros(len(x), bool)
        boundary[ij[a & ~b, 0]] = True
        boundary[ij[b & ~a, 1]] = True
        guide = h.x_goal.to_numpy()[:len(x)]
        jump = np.linalg.norm(x - guide, axis=1)[boundary & same]
        worst_jump = max(worst_jump, float(jump.max()))
        devs.append(h.edge_deviation())
    assert worst_jump < 1e-3                                # m
    d = np.concatenate(devs)
    assert np.percentile(d, 99) < 0.12 and np.median(d) < 0.01
    assert np.isfinite(m.positions()).all() and sim.penetration() < 2e-3


def close_fold_pairs(sim, distance):
    """Particle pairs of the loose layer closer than `distance` now that are
    far apart in the rest shape (a fold touching itself), by brute force."""
    from scipy.spatial import cKDTree
    h = sim.layers
    x = sim.model.positions().astype(np.float64)
    loose = np.flatnonzero(np.concatenate([h.labels == L.LOOSE] * 2))
    pairs = cKDTree(x[loose]).query_pairs(distance, output_type="ndarray")
    i, j = loose[pairs[:, 0]], loose[pairs[:, 1]]
    far = np.linalg.norm(sim.rest_x[i] - sim.rest_x[j], axis=1) > h.sc_exclude
    return int(far.sum())


def arms_down_clip():
    """The arms come down from the A-pose to 12 degrees from vertical and
    stay: each sleeve's inner side meets the torso's side."""
    from knit.motion import clip_from_dict
    down = {"upperarm_l": [0, 0, -28], "upperarm_r": [0, 0, 28]}
    return clip_from_dict({"duration": 4.0, "key": [{"t": 0.0}, dict(t=1.0, **down),
                                                   dict(t=3.0, **down)]}, name="arms_down")


def test_self_collision_keeps_the_loose_layers_folds_apart(ti_cpu):
    """Arms down, all loose: without the repulsion, sleeve and torso particles
    come closer than half the repulsion distance; with it, none do, fewer
    come within the full distance, and the penalty's stiffness raises the
    substeps (it enters the stability bound)."""
    on = make_sim(ti_cpu, (0.0, 0.0, 1.0), clip=arms_down_clip(), self_collision=True,
                  calibration_frames=70)
    off = make_sim(ti_cpu, (0.0, 0.0, 1.0), clip=arms_down_clip(), self_collision=False,
                   calibration_frames=70)
    assert on.layers.self_colliding and not off.layers.self_colliding
    assert on.substeps > off.substeps
    t = on.layers.sc_thickness
    half_on = half_off = full_on = full_off = 0
    for f in range(70):
        on.step()
        off.step()
        if f >= 30 and f % 5 == 0:
            half_on += close_fold_pairs(on, 0.5 * t)
            half_off += close_fold_pairs(off, 0.5 * t)
            full_on += close_fold_pairs(on, t)
            full_off += close_fold_pairs(off, t)
    assert half_off > 0, "the sleeves should meet the torso"
    assert half_on == 0
    assert full_on < 0.7 * full_off
    pairs = on.layers.sc.pairs_numpy()
    loose = np.concatenate([on.layers.labels == L.LOOSE] * 2)
    assert len(pairs) > 0 and loose[pairs].all()
    assert np.isfinite(on.model.positions()).all()


def test_fast_motion_promotes_failing_floating_vertices_and_demotes_them_after(ti_cpu):
    """Issue 8 part 2: the arms fly up in 0.3 s and hold. Floating vertices the
    guide cannot follow are promoted to physics, which keeps the floating
    layer's edges nearer their reference lengths than without promotion; once
    the pose holds, they are demoted back to the division's layer."""
    from knit.hybrid import PROMOTE_FRAMES
    from knit.motion import clip_from_dict
    up = {"upperarm_l": [0, 0, 45], "upperarm_r": [0, 0, -45]}
    clip = clip_from_dict({"duration": 6.0, "key": [{"t": 0.0}, dict(t=0.3, **up),
                                                   dict(t=5.7, **up)]}, name="fling")
    sim = make_sim(ti_cpu, (0.35, 0.30, 0.35), clip=clip, calibration_frames=40)
    runs = {}
    for promote in (False, True):           # one simulation, reset: the same start for both
        sim.reset()
        sim.layers.promote = promote
        worst, peak = 0.0, 0
        for f in range(40):
            sim.step()
            if f >= 20:
                worst = max(worst, float(np.percentile(sim.layers.edge_deviation(), 99)))
                peak = max(peak, sim.layers.promoted_count)
        runs[promote] = (worst, peak)
    assert runs[False][1] == 0 and runs[True][1] > 0
    assert runs[True][0] < runs[False][0]
    for _ in range(PROMOTE_FRAMES + 40):          # the pose holds; a re-division comes
        sim.step()
    assert sim.layers.promoted_count == 0
    np.testing.assert_array_equal(sim.layers.labels, sim.layers.base_labels)


def test_warm_up_compiles_the_frame_kernels_without_touching_a_field(ti_cpu):
    """KnitSim.warm_up (run before the live window) launches every kernel of a
    frame, full physics' and the hybrid's, with nothing to do: every field of
    the model, the contacts and the layers is bit for bit what it was."""
    sim = make_sim(ti_cpu, (0.35, 0.30, 0.35), calibration_frames=4)
    for _ in range(2):
        sim.step()
    h, m = sim.layers, sim.model
    assert h.sc is not None and h.n_loose > 0
    fields = [m.x, m.v, m.a, m.v_pred, h.x_start, h.x_goal, h.x_drift, h.x_tmp, h.dyn_G, h.dyn_D,
              h.dyn_D2, h.vres, h.ref_len, h.sc.pair_count, h.sc.pair_other]
    n_pairs = h.sc.particle_count
    fields += [sim.plane0, sim.plane1, sim.plane_v]
    before = [f.to_numpy() for f in fields]
    assert np.abs(before[1]).max() > 0                     # moving: a write would show
    sim.warm_up()                                          # full physics' kernels, then the layers'
    assert sim.layers is h
    for f, b in zip(fields, before):
        np.testing.assert_array_equal(f.to_numpy(), b)
    assert h.sc.particle_count == n_pairs
