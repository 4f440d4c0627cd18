"""Geometric loop model: charts, bonding-point interpolation, stitch geometry, tubes.

References: exact FILE:LINE:COL positions for chart errors; partition of unity
and corner reproduction for the interpolation weights; affine invariance of
the bonding points; Munden's relaxed plain-knit constants (l/c ~ 5.0-5.5,
l/w ~ 3.8-4.2, c/w ~ 0.76) for the loop length; 0.9 yarn diameters of
clearance between non-neighbouring yarn parts at rest; the closed-form
rotation-minimising frame of a helix (its normal turns by -tau s relative to
the Frenet normal, Bishop 1975) for the frames.
"""
import math
import os

os.environ.setdefault("TI_SKIP_VERSION_CHECK", "ON")

import numpy as np
import pytest
import taichi as ti
from scipy.spatial import cKDTree

from knit.chart import (PATTERNS, Cell, ChartError, Cross, available_patterns, load_chart,
                        parse_chart, plain_chart)
from knit.config import Gauge
from knit.loops import (band_courses, barycentric_weights, layer_point, place_loops, swatch,
                        trilinear_point, trilinear_weights)
from knit import stitches
from knit.stitches import LoopShape, Stitch, cross_offsets, in_cross, stitch_context, template
from knit.yarn import LEVELS, YarnGeometry, cardinal_segments, centrelines
from ti_kernels.tubes import double_reflection

GAUGE = Gauge()
D = GAUGE.yarn_diameter
SHIPPED = ["stockinette", "garter", "rib1x1", "rib2x2", "seed", "half_cardigan",
           "cable_left", "cable_right"]


@pytest.fixture(scope="module", autouse=True)
def taichi_cpu(ti_cpu):
    """Every test here runs on the session's Taichi (tests/conftest.py)."""
    return ti_cpu


def tube(n_wales=48, n_courses=8):
    """The test fixture: a tube of knitting at rest (closed courses, no selvedges)."""
    return swatch(GAUGE, n_wales, n_courses, closed=True)


def rest_points(sw, chart, samples=6):
    pl = place_loops(sw, chart, GAUGE)
    bp = layer_point(sw.particles(GAUGE.thickness), pl.bp_tri, pl.bp_bary, pl.bp_g, len(sw.vertices))
    pts, (loop_id, ystart) = centrelines(bp, pl, samples, pl.shape.tension)
    return pl, bp, pts, loop_id, ystart


def min_clearance(pts, ystart, neighbour_arc=2.0 * D):
    """Smallest distance between yarn samples that are not within `neighbour_arc`
    of each other along the same yarn (closed yarns measured round the loop)."""
    yarn = np.repeat(np.arange(len(ystart) - 1), np.diff(ystart))
    arc = np.zeros(len(pts))
    lap = np.full(len(ystart) - 1, np.inf)
    for y in range(len(ystart) - 1):
        a, b = ystart[y], ystart[y + 1]
        s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts[a:b], axis=0), axis=1))])
        arc[a:b] = s
        if np.allclose(pts[a], pts[b - 1]):
            lap[y] = s[-1]
    pairs = cKDTree(pts).query_pairs(1.5 * D, output_type="ndarray")
    i, j = pairs[:, 0], pairs[:, 1]
    da = np.abs(arc[i] - arc[j])
    da = np.minimum(da, lap[yarn[i]] - da)
    far = (yarn[i] != yarn[j]) | (da >= neighbour_arc)
    if not far.any():
        return 1.5 * D
    return float(np.linalg.norm(pts[i[far]] - pts[j[far]], axis=1).min())


# ---------------------------------------------------------------- charts

def test_chart_reads_bottom_up_and_repeats():
    ch = parse_chart("# comment\nkp\n\nTM\npk\n", "x.txt")
    assert (ch.height, ch.width) == (3, 2)
    assert [ch.stitch_at(0, w) for w in range(2)] == [Stitch.PURL, Stitch.KNIT]     # last line
    assert [ch.stitch_at(1, w) for w in range(2)] == [Stitch.TUCK, Stitch.MISS]     # upper case ok
    assert [ch.stitch_at(2, w) for w in range(2)] == [Stitch.KNIT, Stitch.PURL]
    assert ch.stitch_at(3, 0) == ch.stitch_at(0, 0) and ch.stitch_at(-1, 5) == ch.stitch_at(2, 1)


def test_cable_cells_carry_position_and_direction():
    ch = parse_chart("p<<<<>>>>p")
    cells = ch.rows[0]
    assert [c.sub for c in cells[1:9]] == [0, 1, 2, 3, 0, 1, 2, 3]
    assert cells[1] == Cell(Stitch.CABLE, 0, Cross.LEFT) and cells[8] == Cell(Stitch.CABLE, 3, Cross.RIGHT)
    assert ch.cable_sub(0, 7) == 2


def test_shipped_patterns_load():
    assert set(SHIPPED) <= set(available_patterns())
    for name in SHIPPED:
        text = (PATTERNS / f"{name}.txt").read_text()
        assert text.startswith("#"), f"{name}: needs a comment line saying what it is"
        assert load_chart(PATTERNS / f"{name}.txt").height >= 1


@pytest.mark.parametrize("content, where", [
    (b"kkpp\nkkxp\n", "2:3: unknown stitch 'x'"),
    (b"# rib\nkp\n\nkpk\n", "4:3: row has 3 stitches but line 2 has 2"),
    (b"kkkkkk\nk<<<kk\n", "2:2: cable group '<<<' is 3 wide, must be 4"),
    (b"<<<<>>>\n", "1:5: cable group '>>>' is 3 wide"),
    (b"# nothing\n\n   \n", "1:1: empty chart"),
    (b"", "1:1: empty chart"),
    (b"kp\nk\x00p\n", "2:2: not a text file"),
    (b"kp\npk\xff\n", "2:3: not a text file"),
    (b"k\tp\n", "1:2: unknown stitch U+0009"),
])
def test_chart_errors_name_file_line_and_column(tmp_path, content, where):
    f = tmp_path / "bad.txt"
    f.write_bytes(content)
    with pytest.raises(ChartError) as e:
        load_chart(f)
    msg = str(e.value)
    assert msg.startswith(f"{f}:{where}"), msg
    assert msg.count("\n") == 0


def test_missing_chart_is_a_chart_error(tmp_path):
    with pytest.raises(ChartError, match=r":1:1: no such chart file"):
        load_chart(tmp_path / "nope.txt")


# ---------------------------------------------------------------- interpolation weights

def test_trilinear_weights_partition_unity_and_corners():
    rng = np.random.default_rng(0)
    a, b, g = rng.uniform(-0.5, 1.5, (3, 200))
    w = trilinear_weights(a, b, g)
    assert np.allclose(w.sum(axis=(1, 2, 3)), 1.0, atol=1e-12)
    cell = rng.normal(size=(2, 2, 2, 3))
    for m, n, l in np.ndindex(2, 2, 2):
        assert np.allclose(trilinear_point(cell, m, n, l), cell[m, n, l], atol=1e-12)


def test_barycentric_weights_partition_unity_and_corners():
    rng = np.random.default_rng(1)
    tri = rng.normal(size=(50, 3, 2))
    p = rng.normal(size=(50, 2))
    w = barycentric_weights(p, tri)
    assert np.allclose(w.sum(axis=1), 1.0, atol=1e-12)
    assert np.allclose(np.einsum("bc,bcx->bx", w, tri), p, atol=1e-9)
    for c in range(3):
        assert np.allclose(barycentric_weights(tri[:, c], tri), np.eye(3)[c], atol=1e-9)


def test_placement_weights_sum_to_one_and_vertices_are_in_their_band():
    sw = tube(24, 4)
    pl = place_loops(sw, load_chart(PATTERNS / "seed.txt"), GAUGE)
    assert np.allclose(pl.bp_bary.sum(axis=1), 1.0, atol=1e-6)
    assert pl.bp_tri.min() >= 0 and pl.bp_tri.max() < len(sw.vertices)
    inside = (pl.bp_bary.min(axis=1) > -1e-5)            # interior courses: no extrapolation
    top = pl.loop_course[pl.loop_id] == 3
    assert inside[~top].all()


def _kernel_points(x_np, pl, n_vertices):
    from ti_kernels.bonding import compute_bonding_points
    B = pl.bp_count
    x = ti.Vector.field(3, ti.f32, shape=len(x_np))
    x.from_numpy(x_np.astype(np.float32))
    tri = ti.Vector.field(3, ti.i32, shape=B)
    bary = ti.Vector.field(3, ti.f32, shape=B)
    g = ti.field(ti.f32, shape=B)
    off = ti.Vector.field(3, ti.f32, shape=B)      # zero: the lattice's points have no offset
    bp = ti.Vector.field(3, ti.f32, shape=B)
    tri.from_numpy(pl.bp_tri)
    bary.from_numpy(pl.bp_bary)
    g.from_numpy(pl.bp_g)
    compute_bonding_points(x, tri, bary, g, off, B, n_vertices, bp)
    return bp.to_numpy()


def test_bonding_points_kernel_matches_formula_and_is_affine_invariant():
    sw = tube(24, 4)
    pl = place_loops(sw, plain_chart(), GAUGE)
    V = len(sw.vertices)
    x = sw.particles(GAUGE.thickness)
    bp = _kernel_points(x, pl, V)
    assert np.allclose(bp, layer_point(x, pl.bp_tri, pl.bp_bary, pl.bp_g, V), atol=1e-6)
    # weights sum to one -> BP(A x + c) = A BP(x) + c exactly (up to float32)
    rng = np.random.default_rng(2)
    A = np.eye(3) + 0.3 * rng.normal(size=(3, 3))
    c = np.array([0.2, -0.1, 0.05])
    bp2 = _kernel_points(x @ A.T + c, pl, V)
    assert np.abs(bp2 - (bp.astype(np.float64) @ A.T + c)).max() < 2e-6


def test_trilinear_kernel_matches_numpy():
    from ti_kernels.bonding import compute_trilinear_points
    rng = np.random.default_rng(3)
    cell = rng.normal(size=(2, 2, 2, 3))
    abg = rng.uniform(0, 1, (64, 3))
    p = ti.Vector.field(3, ti.f32, shape=8)
    p.from_numpy(cell.reshape(8, 3).astype(np.float32))
    ids = ti.Vector.field(8, ti.i32, shape=64)
    ids.from_numpy(np.tile(np.arange(8, dtype=np.int32), (64, 1)))
    q = ti.Vector.field(3, ti.f32, shape=64)
    a3 = ti.Vector.field(3, ti.f32, shape=64)
    a3.from_numpy(abg.astype(np.float32))
    compute_trilinear_points(p, ids, a3, 64, q)
    assert np.allclose(q.to_numpy(), trilinear_point(cell, *abg.T), atol=1e-5)


# ---------------------------------------------------------------- stitch geometry

def test_default_gauge_follows_munden():
    assert abs(GAUGE.course_spacing / GAUGE.wale_spacing - 0.76) < 0.02


def test_plain_knit_loop_length_follows_munden():
    # Munden, relaxed plain knit: l/c ~ 5.0-5.5 and l/w ~ 3.8-4.2; 10 % allowed
    sw = swatch(GAUGE, 20, 3, closed=False)
    pl = place_loops(sw, plain_chart(), GAUGE)
    bp = layer_point(sw.particles(GAUGE.thickness), pl.bp_tri, pl.bp_bary, pl.bp_g, len(sw.vertices))
    y, S = 1, 32
    a, b = pl.yarn_start[y], pl.yarn_start[y + 1]
    curve = cardinal_segments(bp[a:b], False, S, pl.shape.tension)
    first = pl.yarn_loop_start[y]
    k0, k1 = (pl.loop_start[first + 5] - a) * S, (pl.loop_start[first + 15] - a) * S
    l = np.linalg.norm(np.diff(curve[k0:k1 + 1], axis=0), axis=1).sum() / 10
    assert 0.9 * 5.0 <= l / GAUGE.course_spacing <= 1.1 * 5.5, l / GAUGE.course_spacing
    assert 0.9 * 3.8 <= l / GAUGE.wale_spacing <= 1.1 * 4.2, l / GAUGE.wale_spacing
    assert abs(pl.shape.h1 + pl.shape.h2 - GAUGE.course_spacing) < 1e-12 and pl.shape.h1 > 0


COMPOSITIONS = {name: load_chart(PATTERNS / f"{name}.txt") for name in SHIPPED}
COMPOSITIONS.update({"miss (slip stitch)": parse_chart("kmkk\nkkkk"),
                     "purl miss": parse_chart("pmpp\npppp"),
                     "tuck": parse_chart("kkkt\nkkkk"),
                     "stacked miss": parse_chart("km\nkm\nkk")})


def tube_clearance(chart):
    """(placement, min_clearance m) of a chart at rest on a tube holding whole repeats."""
    n_w = 48 if 48 % chart.width == 0 else 12 * chart.width
    pl, _, pts, _, ystart = rest_points(tube(n_w, 2 * chart.height + 4), chart)
    return pl, min_clearance(pts, ystart)


@pytest.mark.parametrize("name", list(COMPOSITIONS))
def test_yarns_keep_clear_of_each_other_at_rest(name):
    chart = COMPOSITIONS[name]
    pl, m = tube_clearance(chart)
    assert set(np.unique(pl.loop_stitch)) >= {int(c.stitch) for r in chart.rows for c in r}
    assert m >= 0.9 * D, f"{name}: yarns come within {m / D:.3f} d"


# 2/2 crosses the shipped charts do not show: closer together, on knit ground,
# left and right by turns, side by side (the fitted offsets serve them all)
CROSS_VARIANTS = {
    "left every 4th": "pkkkkp\npkkkkp\npkkkkp\np<<<<p",
    "right every 3rd, knit ground": "kkkkkk\nk>>>>k\nkkkkkk",
    "left every 2nd": "pkkkkp\np<<<<p",
    "right every 2nd": "pkkkkp\np>>>>p",
    "left and right by turns": "pkkkkp\np>>>>p\npkkkkp\np<<<<p",
    "two cables side by side": "kkkkkkkkkk\nk<<<<>>>>k",
    "two cables side by side, the other way": "kkkkkkkkkk\nkkkkkkkkkk\nk>>>><<<<k",
}


@pytest.mark.parametrize("name", list(CROSS_VARIANTS))
def test_cable_variants_keep_clear_at_rest(name):
    _, m = tube_clearance(parse_chart(CROSS_VARIANTS[name]))
    assert m >= 0.9 * D, f"{name}: yarns come within {m / D:.3f} d"


def test_cable_offsets_are_fitted_for_every_cross_context(monkeypatch):
    # every loop of a cross (the cable course and the heads below it) in the
    # shipped cable charts has fitted offsets of its template's shape; without
    # them (the map alone) the same chart's yarns come within 0.5 d
    offsets = cross_offsets()
    crossing = set()
    for name in ("cable_left", "cable_right"):
        chart = COMPOSITIONS[name]
        for course in range(chart.height):
            for wale in range(chart.width):
                ctx = stitch_context(chart, course, wale, 48)
                if in_cross(ctx):
                    assert ctx in offsets, ctx
                    assert offsets[ctx].shape == template(ctx, fitted=False).shape
                    crossing.add(ctx)
    assert len(crossing) == 16                  # 4 cable loops + 4 heads below, left and right
    monkeypatch.setattr(stitches, "cross_offsets", dict)
    _, _, pts, _, ystart = rest_points(tube(48, 16), COMPOSITIONS["cable_left"])
    assert min_clearance(pts, ystart) < 0.5 * D


def test_cable_stays_near_the_fabric():
    # the front pair must ride over the back pair, but the fit (a soft penalty
    # above g = 1.6, scripts/fit_cable.py) keeps its bonding points within
    # 0.85 t beyond the outer layer (the map alone lifts them 1.57 t), and no
    # deeper behind the inner layer than the tuck loops (g_deep), to 0.02 t
    shape = LoopShape()
    for name in ("cable_left", "cable_right"):
        chart = COMPOSITIONS[name]
        for wale in range(1, 5):
            for course in (0, chart.height - 1):
                ctx = stitch_context(chart, course, wale, 48)
                g = template(ctx, shape)[:, 2]
                assert g.max() <= 1.85 and g.min() >= shape.g_deep - 0.02, (name, ctx, g.min(), g.max())


def test_every_stitch_type_is_exercised():
    used = {int(c.stitch) for ch in COMPOSITIONS.values() for r in ch.rows for c in r}
    assert used == {int(s) for s in Stitch}


@pytest.mark.parametrize("name", ["stockinette", "half_cardigan", "cable_left"])
def test_yarn_polylines_are_continuous(name):
    chart = COMPOSITIONS[name]
    pl, bp, pts, loop_id, ystart = rest_points(tube(48, 8), chart, samples=4)
    for y in range(len(ystart) - 1):
        seg = np.linalg.norm(np.diff(pts[ystart[y]:ystart[y + 1]], axis=0), axis=1)
        assert seg.max() < 0.5 * GAUGE.wale_spacing           # no jumps (4 samples a segment)
        a, b = pl.yarn_start[y], pl.yarn_start[y + 1]
        assert np.allclose(pts[ystart[y]:ystart[y + 1]:4][:b - a], bp[a:b], atol=1e-9)  # through every BP
        assert np.allclose(pts[ystart[y]], pts[ystart[y + 1] - 1])                      # closed round
    assert (np.diff(loop_id[ystart[0]:ystart[1] - 1]) >= 0).all()      # loops in ring order


def _crossings(p, q):
    """xy crossings of polylines p, q (n,3): list of (z of p, z of q) there."""
    out = []
    for i in range(len(p) - 1):
        a, r = p[i, :2], p[i + 1, :2] - p[i, :2]
        b, s = q[:-1, :2], q[1:, :2] - q[:-1, :2]
        den = r[0] * s[:, 1] - r[1] * s[:, 0]
        ok = np.abs(den) > 1e-18
        qa = b - a
        u = np.where(ok, (qa[:, 0] * s[:, 1] - qa[:, 1] * s[:, 0]) / np.where(ok, den, 1), -1)
        v = np.where(ok, (qa[:, 0] * r[1] - qa[:, 1] * r[0]) / np.where(ok, den, 1), -1)
        for j in np.nonzero(ok & (u >= 0) & (u < 1) & (v >= 0) & (v < 1))[0]:
            out.append((p[i, 2] + u[j] * (p[i + 1, 2] - p[i, 2]), q[j, 2] + v[j] * (q[j + 1, 2] - q[j, 2])))
    return out


@pytest.mark.parametrize("text", ["k", "p", "k\np", "p\nk"])
def test_consecutive_courses_interlock(text):
    # loop (1, k) passes through loop (0, k): seen from the front, the upper
    # loop's legs cross the lower loop's head once behind it and once in front
    sw = swatch(GAUGE, 6, 3, closed=False)
    pl, bp, pts, loop_id, ystart = rest_points(sw, parse_chart(text), samples=8)
    lower = pts[ystart[0]:ystart[1]][loop_id[ystart[0]:ystart[1]] == 2]
    upper = pts[ystart[1]:ystart[2]][loop_id[ystart[1]:ystart[2]] == pl.yarn_loop_start[1] + 2]
    half = len(upper) // 2
    for leg in (upper[:half], upper[half:]):
        z = _crossings(leg, lower)
        assert len(z) >= 2
        order = {np.sign(zl - zu) for zl, zu in z}
        assert order == {-1.0, 1.0}, z                    # over at one crossing, under at the other
        assert min(abs(zl - zu) for zl, zu in z) > 0.9 * D * 0.5


@pytest.mark.parametrize("cross, front", [("<<<<", (2, 3)), (">>>>", (0, 1))])
def test_cable_cross_swaps_the_pairs_front_over_back(cross, front):
    # 2/2 cross on a flat swatch, the cross in course 1 (course 0 would be the
    # extrapolated hem): the front pair's crowns end above the back pair's
    # feet and vice versa (the wale order swaps), and wherever a front-pair
    # loop crosses a back-pair loop in plan view it lies in front (+z, the
    # outer face) by at least the 0.9 yarn diameters of clearance every stitch
    # keeps; left and right are mirrors
    sw = swatch(GAUGE, 6, 3, closed=False)
    pl, bp, pts, loop_id, ystart = rest_points(sw, parse_chart(f"pkkkkp\np{cross}p\npkkkkp"), samples=8)
    w = GAUGE.wale_spacing
    first = pl.yarn_loop_start[1]
    curve = {s: pts[ystart[1]:ystart[2]][loop_id[ystart[1]:ystart[2]] == first + 1 + s] for s in range(4)}
    crown = {s: curve[s][np.argmax(curve[s][:, 1]), 0] / w - 1 for s in range(4)}
    back = tuple(s for s in range(4) if s not in front)
    for f, b in zip(front, back):
        assert abs(crown[f] - (b + 0.5)) < 0.05 and abs(crown[b] - (f + 0.5)) < 0.05, crown
    gaps = [zf - zb for f in front for b in back for zf, zb in _crossings(curve[f], curve[b])]
    assert len(gaps) >= 4
    assert min(gaps) >= 0.9 * D, gaps


def test_purl_mirrors_knit_across_the_thickness():
    s = LoopShape()
    k = template(stitch_context(plain_chart(), 0, 0, 10), s)
    p = template(stitch_context(parse_chart("p"), 0, 0, 10), s)
    assert np.allclose(p[:, 2], 1.0 - k[:, 2]) and np.allclose(p[:, :2], k[:, :2])
    assert k[:, 1].max() > 1.0 >= k[:, 1].min() >= 0.0        # the head reaches into the next course


def test_band_courses_run_up_the_swatch():
    assert list(band_courses(tube(12, 5))) == [0, 1, 2, 3, 4]


# ---------------------------------------------------------------- frames and tubes

@ti.kernel
def _helix_frames(pos: ti.template(), tan: ti.template(), n: ti.i32, r: ti.template()):
    ti.loop_config(serialize=True)
    for i in range(1, n):
        r[i] = double_reflection(pos[i - 1], tan[i - 1], r[i - 1], pos[i], tan[i])


def test_rotation_minimising_frames_on_a_helix():
    # helix (R cos s', R sin s', h s'): Frenet normal N = -(cos, sin, 0); the RMF
    # normal turns against N by -tau * arc (tau = h / (R^2 + h^2)) [Bishop 1975]
    R, h, n = 0.01, 0.004, 2000
    s = np.linspace(0.0, 4 * np.pi, n)
    pos = np.stack([R * np.cos(s), R * np.sin(s), h * s], 1)
    tan = np.stack([-R * np.sin(s), R * np.cos(s), np.full(n, h)], 1) / math.hypot(R, h)
    N = -np.stack([np.cos(s), np.sin(s), np.zeros(n)], 1)
    f = [ti.Vector.field(3, ti.f32, shape=n) for _ in range(3)]
    f[0].from_numpy(pos.astype(np.float32))
    f[1].from_numpy(tan.astype(np.float32))
    r0 = np.zeros((n, 3), np.float32)
    r0[0] = N[0]
    f[2].from_numpy(r0)
    _helix_frames(f[0], f[1], n, f[2])
    r = f[2].to_numpy().astype(np.float64)
    assert np.abs(np.linalg.norm(r, axis=1) - 1).max() < 1e-4          # unit
    assert np.abs(np.einsum("ij,ij->i", r, tan)).max() < 1e-4           # normal to the tangent
    B = np.cross(tan, N)
    theta = np.unwrap(np.arctan2(np.einsum("ij,ij->i", r, B), np.einsum("ij,ij->i", r, N)))
    arc = s * math.hypot(R, h)
    tau = h / (R * R + h * h)
    assert np.abs(theta - (-tau * arc)).max() < 2e-3


def _min_rotate(v, t0, t1):
    """Rotate v by the smallest rotation taking unit t0 to unit t1 (Rodrigues)."""
    axis = np.cross(t0, t1)
    s = np.linalg.norm(axis, axis=1, keepdims=True)
    c = np.einsum("ij,ij->i", t0, t1)[:, None]
    k = axis / np.maximum(s, 1e-12)
    return v * c + np.cross(k, v) * s + k * np.einsum("ij,ij->i", k, v)[:, None] * (1 - c)


def test_tube_frames_are_continuous_orthonormal_and_barely_twist():
    sw = tube(24, 4)
    x = ti.Vector.field(3, ti.f32, shape=2 * len(sw.vertices))
    x.from_numpy(sw.particles(GAUGE.thickness).astype(np.float32))
    yg = YarnGeometry(sw, COMPOSITIONS["rib1x1"], GAUGE, budget_triangles=10 ** 6, color_by="stitch")
    level = len(LEVELS) - 1                                          # the finest: 8 sides, 4 samples
    sides, samples = LEVELS[level]
    yg.apply_levels(np.full(yg.n_loops, level, np.int8))
    yg.update(x)
    yg.update(x)
    m = yg.mesh_numpy()
    ring = m["vertices"].reshape(-1, sides, 3).astype(np.float64)
    centre = ring.mean(axis=1)
    assert np.allclose(np.linalg.norm(ring - centre[:, None], axis=2), yg.radius, rtol=1e-3)
    assert np.allclose(np.linalg.norm(m["normals"], axis=1), 1.0, atol=1e-4)
    r = (ring[:, 0] - centre) / yg.radius
    t = np.cross(ring[:, 1] - ring[:, 0], ring[:, 2] - ring[:, 1])
    t /= np.linalg.norm(t, axis=1, keepdims=True)
    assert np.abs(np.einsum("ij,ij->i", r, t)).max() < 1e-3          # orthonormal frames
    starts = np.concatenate([[0], np.cumsum(yg.loop_seg * samples + 1)])
    pl = yg.placement
    for l in range(yg.n_loops):
        a, b = starts[l], starts[l + 1]
        pred = _min_rotate(r[a:b - 1], t[a:b - 1], t[a + 1:b])      # no twist: RMF transport
        twist = np.arctan2(np.einsum("ij,ij->i", np.cross(pred, r[a + 1:b]), t[a + 1:b]),
                           np.einsum("ij,ij->i", pred, r[a + 1:b]))
        # where the samples resolve the bend (tangent turns < 45 deg a step), the
        # frames are rotation minimising up to the spread twist (|phi| <= pi per loop)
        resolved = np.einsum("ij,ij->i", t[a:b - 1], t[a + 1:b]) > math.cos(math.pi / 4)
        assert resolved.mean() > 0.8
        assert np.abs(twist[resolved]).max() < math.pi / (b - a - 1) + 0.02
        y = pl.loop_band[l]
        nxt = l + 1 if l + 1 < pl.yarn_loop_start[y + 1] else pl.yarn_loop_start[y]
        assert np.abs(ring[b - 1] - ring[starts[nxt]]).max() < 1e-6   # meets the next loop's ring


def test_yarn_geometry_budget_levels_and_buffers():
    sw = tube(48, 6)
    x = ti.Vector.field(3, ti.f32, shape=2 * len(sw.vertices))
    x.from_numpy(sw.particles(GAUGE.thickness).astype(np.float32))
    budget = 40_000
    yg = YarnGeometry(sw, COMPOSITIONS["rib2x2"], GAUGE, budget_triangles=budget,
                      vertex_offset=100, index_offset=30)
    cam = np.array([0.0, 0.015, 0.25])                            # in front of the tube (+z)
    yg.update(x, camera_pos=cam)
    assert 0 < yg.triangle_count <= budget
    idx = yg.indices.to_numpy()[30:yg.index_count]
    assert idx.min() >= 100 and idx.max() < yg.vertex_count
    drawn = yg.level_of_loop >= 0
    assert 0 < drawn.sum() < yg.n_loops
    centres = np.array([yg.bonding_points_numpy()[yg.placement.loop_start[l]:yg.placement.loop_start[l + 1]].mean(0)
                        for l in range(yg.n_loops)])
    assert (centres[drawn, 2] > 0).all()                          # only loops facing the camera
    dist = np.linalg.norm(centres - cam, axis=1)
    lv = yg.level_of_loop[drawn]
    order = np.argsort(dist[drawn])
    assert (np.diff(lv[order].astype(int)) <= 0).all()            # detail falls off with distance
    assert yg.level_of_loop[drawn].max() > 0


def test_finest_levels_stop_where_the_polygon_is_within_the_error_on_screen():
    """finest_levels against its closed form: under MIN_YARN_PX nothing; else
    level l > 0 only where level l-1's polygon leaves more than
    MAX_POLYGON_ERROR_PX inside the circle, r (1 - cos(pi / sides)), and no
    level past the first whose polygon is within it."""
    from knit.yarn import MAX_POLYGON_ERROR_PX, MIN_YARN_PX, finest_levels
    d = np.linspace(0.1, 12.0, 2000)
    lv = finest_levels(d)
    gap = lambda sides, dd: 0.5 * dd * (1.0 - math.cos(math.pi / sides))
    assert (np.diff(lv) >= 0).all()
    for di, l in zip(d, lv):
        if di < MIN_YARN_PX:
            assert l == -1
            continue
        assert l >= 0
        if l > 0:
            assert gap(LEVELS[l - 1][0], di) > MAX_POLYGON_ERROR_PX
        if l < len(LEVELS) - 1:
            assert gap(LEVELS[l][0], di) <= MAX_POLYGON_ERROR_PX
    assert lv[-1] == len(LEVELS) - 1                       # 12 px: the finest level


def test_yarn_levels_follow_the_tube_width_on_screen():
    """With focal_px, a loop's tube diameter on screen D f / distance caps its
    level (finest_levels) and loops under MIN_YARN_PX are not drawn; the
    budget, large here, binds nothing."""
    from knit.yarn import MIN_YARN_PX, finest_levels
    sw = tube(48, 6)
    x = ti.Vector.field(3, ti.f32, shape=2 * len(sw.vertices))
    x.from_numpy(sw.particles(GAUGE.thickness).astype(np.float32))
    yg = YarnGeometry(sw, COMPOSITIONS["rib2x2"], GAUGE, budget_triangles=2_000_000)
    cam = np.array([0.0, 0.015, 0.25])
    yg.update(x, camera_pos=cam)                           # no focal: every facing loop, finest
    facing = yg.level_of_loop >= 0
    assert (yg.level_of_loop[facing] == len(LEVELS) - 1).all()
    centres = np.array([yg.bonding_points_numpy()[yg.placement.loop_start[l]:yg.placement.loop_start[l + 1]].mean(0)
                        for l in range(yg.n_loops)])
    dist = np.linalg.norm(centres - cam, axis=1)
    f = MIN_YARN_PX * np.median(dist[facing]) / D          # 1 px at the median distance
    yg.relevel(cam, focal_px=f)
    want = np.where(facing, finest_levels(D * f / dist), -1)
    close = np.abs(D * f / dist - MIN_YARN_PX) < 1e-3      # f32 centres: leave the ties out
    np.testing.assert_array_equal(yg.level_of_loop[~close], want[~close])
    assert 0 < (yg.level_of_loop >= 0).sum() < facing.sum()
    yg.relevel(cam, focal_px=8.0 * f)                      # 8 px at the median: finer levels
    assert yg.level_of_loop.max() == len(LEVELS) - 1 and (yg.level_of_loop >= 0).sum() == facing.sum()
    # all under a pixel: nothing drawn, and the points wait until read, then follow x
    bp0 = yg.bonding_points_numpy()
    yg.relevel(cam, focal_px=1e-3 * f)
    assert yg.n_draw == 0 and yg.triangle_count == 0
    shift = np.array([0.01, -0.02, 0.005], np.float32)
    x.from_numpy(x.to_numpy() + shift)
    yg.update(x, camera_pos=cam, focal_px=1e-3 * f)
    np.testing.assert_allclose(yg.bonding_points_numpy(), bp0 + shift, atol=1e-6)
    x.from_numpy(x.to_numpy() + shift)                     # again, and choose levels from them
    yg.update(x, camera_pos=cam, focal_px=1e-3 * f)        # (nothing drawn: points skipped)
    yg.relevel(cam + 2 * shift, focal_px=8.0 * f)          # the loops where they are now
    assert (yg.level_of_loop >= 0).sum() == facing.sum()
    np.testing.assert_allclose(yg.bonding_points_numpy(), bp0 + 2 * shift, atol=1e-6)


def test_points_numpy_matches_the_yarn_npz_format():
    sw = tube(24, 4)
    x = ti.Vector.field(3, ti.f32, shape=2 * len(sw.vertices))
    x.from_numpy(sw.particles(GAUGE.thickness).astype(np.float32))
    yg = YarnGeometry(sw, COMPOSITIONS["half_cardigan"], GAUGE, budget_triangles=20_000)
    yg.update(x)
    out = yg.points_numpy(samples=3)
    P = len(out["points"])
    assert out["points"].dtype == np.float32 and out["points"].shape == (P, 3)
    assert out["yarn_start"].dtype == np.int64 and out["yarn_start"][0] == 0 and out["yarn_start"][-1] == P
    assert len(out["yarn_start"]) == yg.placement.yarn_count + 1
    assert out["loop_id"].dtype == np.int32 and out["loop_id"].shape == (P,)
    assert out["stitch"].dtype == np.uint8 and set(np.unique(out["stitch"])) == {0, 1, 2}
    assert out["radius"] == pytest.approx(D / 2)
    assert out["gauge"].dtype == np.float64 and np.allclose(
        out["gauge"], [GAUGE.course_spacing, GAUGE.wale_spacing, GAUGE.thickness, D])
