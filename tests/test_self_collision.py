"""Self-collision: the hashed pair lists equal a brute-force search; the repulsion
equals its formula, conserves momentum, stops two colliding sheets at the
closed-form depth and stays finite for coincident particles."""
import math

import numpy as np
import pytest
import taichi as ti

from ti_kernels.self_collision import SelfCollision, extra_stiffness, gather_repulsion

CAP = 1600       # particles: the capacity every test's fields are allocated at, once
K = 8            # max pairs per particle


def brute_force_pairs(x, active, rest_x, radius, min_rest, max_pairs):
    """(P, 2) int64, i < j: each active particle's max_pairs nearest active partners
    within radius (ties by index), not closer than min_rest at rest, kept when
    mutual. Distances in float32, as the kernels compute them."""
    x, rest_x = np.asarray(x, np.float32), np.asarray(rest_x, np.float32)
    idx = np.flatnonzero(active)
    d2 = ((x[idx, None, :] - x[None, idx, :]) ** 2).sum(-1)
    r2 = ((rest_x[idx, None, :] - rest_x[None, idx, :]) ** 2).sum(-1)
    ok = (d2 < np.float32(radius) ** 2) & (r2 >= np.float32(min_rest) ** 2)
    np.fill_diagonal(ok, False)
    chosen = set()
    for a in range(len(idx)):
        cand = np.flatnonzero(ok[a])
        nearest = cand[np.lexsort((idx[cand], d2[a, cand]))[:max_pairs]]
        chosen.update((int(idx[a]), int(idx[b])) for b in nearest)
    mutual = sorted((i, j) for i, j in chosen if i < j and (j, i) in chosen)
    return np.array(mutual, np.int64).reshape(-1, 2)


def reference_forces(x, v, pairs, thickness, k, damping):
    """(N, 3) float64 N: k (t - d) n + damping max(-v_rel.n, 0) n on i, the opposite on j."""
    f = np.zeros_like(x, np.float64)
    i, j = pairs[:, 0], pairs[:, 1]
    d = x[i].astype(np.float64) - x[j]
    dist = np.linalg.norm(d, axis=1)
    touch = (dist < thickness) & (dist > 1e-10)
    n = d[touch] / dist[touch, None]
    vn = np.einsum("ij,ij->i", v[i[touch]].astype(np.float64) - v[j[touch]], n)
    fp = (k * (thickness - dist[touch]) + damping * np.maximum(-vn, 0.0))[:, None] * n
    np.add.at(f, i[touch], fp)
    np.add.at(f, j[touch], -fp)
    return f


def cloud(rng, n, radius, clustered):
    """n float32 points in a 10-radius box around the origin (negative cells too).
    Clustered: half of them in clumps of 40 (sigma 0.3 radius), so those have far
    more than K neighbours within the radius."""
    x = rng.uniform(-5 * radius, 5 * radius, (n, 3))
    if clustered:
        m = n // 2
        centres = rng.uniform(-4 * radius, 4 * radius, (m // 40 + 1, 3))
        x[:m] = centres[np.arange(m) // 40] + rng.normal(0, 0.3 * radius, (m, 3))
    return x.astype(np.float32)


@pytest.fixture(scope="module")
def sc(ti_cpu):
    return SelfCollision(CAP, max_pairs=K)


@pytest.fixture(scope="module")
def sc4(ti_cpu):
    """4 buckets, the fewest allowed: every bucket holds many cells, the 9 rows
    around a particle share buckets and half of them wrap around the table's end,
    so each partner must still be seen once, not twice or never."""
    return SelfCollision(CAP, max_pairs=K, table_size=4)


@pytest.fixture(scope="module")
def buf(ti_cpu):
    """Particle fields at capacity: x, rest_x (m), v (m/s), active (i32), inv_mass
    (1/kg), force (N)."""
    vec = lambda: ti.Vector.field(3, ti.f32, shape=CAP)
    return {"x": vec(), "rest_x": vec(), "v": vec(), "force": vec(),
            "active": ti.field(ti.i32, shape=CAP), "inv_mass": ti.field(ti.f32, shape=CAP)}


def upload(buf, x, active=None, rest_x=None, v=None, inv_mass=None):
    """Write the first len(x) particles, zero the rest of the capacity."""
    n = len(x)

    def put(name, a, default, dtype):
        a = np.asarray(default if a is None else a, dtype)
        buf[name].from_numpy(np.concatenate([a, np.zeros((CAP - n,) + a.shape[1:], dtype)]))
    put("x", x, None, np.float32)
    put("rest_x", rest_x, x, np.float32)
    put("v", v, np.zeros((n, 3)), np.float32)
    put("active", active, np.ones(n), np.int32)
    put("inv_mass", inv_mass, np.ones(n), np.float32)


def build(sc, buf, n, radius, min_rest):
    sc.build_pairs(buf["x"], buf["active"], n, radius, buf["rest_x"], min_rest)
    return sc.pairs_numpy()


def random_case(seed, clustered, n=1500, radius=0.01):
    rng = np.random.default_rng(seed)
    x = cloud(rng, n, radius, clustered)
    rest_x = x + rng.normal(0, radius, x.shape).astype(np.float32)  # some pairs: rest neighbours
    return x, rest_x, rng.random(n) < 0.7, radius


# ---- structure: the pair lists ---------------------------------------------------------------

@pytest.mark.parametrize("clustered", [False, True])
@pytest.mark.parametrize("small_table", [False, True])
def test_pairs_equal_brute_force(sc, sc4, buf, clustered, small_table):
    x, rest_x, active, radius = random_case(1 + clustered, clustered)
    s = sc4 if small_table else sc
    upload(buf, x, active, rest_x)
    got = build(s, buf, len(x), radius, 0.5 * radius)
    want = brute_force_pairs(x, active, rest_x, radius, 0.5 * radius, K)
    assert len(want) > 500                          # many pairs, so the comparison bites
    np.testing.assert_array_equal(got, want)
    count = s.pair_count.to_numpy()[:len(x)]
    if clustered:
        assert count.max() == K                     # some lists were full: nearest kept
    assert not np.any(count[~active])               # inactive particles have no list
    assert not np.isin(got, np.flatnonzero(~active)).any()   # and are in no one's list


def test_rest_neighbours_are_excluded(sc, buf):
    # a folded strip: rest positions on a line at 1 mm, current positions the same
    # except that the second half is folded back 1.5 mm above the first
    n, h = 40, 0.001
    rest_x = np.stack([np.arange(n) * h, np.zeros(n), np.zeros(n)], 1).astype(np.float32)
    x = rest_x.copy()
    half = n // 2
    x[half:, 0] = rest_x[half - 1 - np.arange(n - half), 0]
    x[half:, 2] = 0.0015
    upload(buf, x, rest_x=rest_x)
    got = build(sc, buf, n, 0.002, 3 * h)
    np.testing.assert_array_equal(got, brute_force_pairs(x, np.ones(n, bool), rest_x, 0.002,
                                                         3 * h, K))
    # only across the fold, never a strip neighbour
    assert len(got) and np.all((got[:, 0] < half) & (got[:, 1] >= half))


def test_lists_are_symmetric(sc, buf):
    x, rest_x, active, radius = random_case(7, True)
    upload(buf, x, active, rest_x)
    build(sc, buf, len(x), radius, 0.5 * radius)
    count = sc.pair_count.to_numpy()
    other = sc.pair_other.to_numpy()
    lists = [set(other[i, :count[i]].tolist()) for i in range(len(x))]
    assert all(len(lists[i]) == count[i] for i in range(len(x)))   # no duplicates
    assert all(i in lists[j] for i in range(len(x)) for j in lists[i])


def test_rebuild_with_another_count_reuses_the_fields(sc, buf):
    fields = (sc.pair_count, sc.pair_other, sc.cell_start, sc.sorted_id)
    for n, seed in ((1500, 3), (400, 4), (1600, 5), (0, 6)):
        x, rest_x, active, radius = random_case(seed, True, n=max(n, 1))
        x, rest_x, active = x[:n], rest_x[:n], active[:n]
        upload(buf, x, active, rest_x)
        got = build(sc, buf, n, radius, 0.5 * radius)
        np.testing.assert_array_equal(got, brute_force_pairs(x, active, rest_x, radius,
                                                             0.5 * radius, K))
        assert not np.any(sc.pair_count.to_numpy()[n:])   # rows past n emptied
    assert fields == (sc.pair_count, sc.pair_other, sc.cell_start, sc.sorted_id)
    with pytest.raises(ValueError):
        build(sc, buf, CAP + 1, 0.01, 0.0)


# ---- closed forms and conservation: the forces -----------------------------------------------

def test_forces_equal_formula_and_conserve_momentum(sc, buf):
    rng = np.random.default_rng(11)
    x, rest_x, active, radius = random_case(11, True)
    thickness, k, damping = 0.8 * radius, 200.0, 0.05
    v = rng.normal(0, 0.5, x.shape).astype(np.float32)
    upload(buf, x, active, rest_x, v)
    n = len(x)
    pairs = build(sc, buf, n, radius, 0.5 * radius)
    gather_repulsion(buf["x"], buf["v"], n, sc.pair_count, sc.pair_other, thickness, k, damping,
                     buf["force"])
    f = buf["force"].to_numpy()[:n].astype(np.float64)
    want = reference_forces(x, v, pairs, thickness, k, damping)
    scale = np.abs(want).max()
    assert scale > 0.1 and np.isfinite(f).all()
    np.testing.assert_allclose(f, want, atol=1e-5 * scale)
    # linear and angular momentum: every pair force is exactly opposite (central), so
    # the totals are only the rounding of the per-particle f32 sums of <= K terms
    bound = 2 * K * np.finfo(np.float32).eps * np.abs(f).sum()
    assert np.abs(f.sum(0)).max() < bound
    assert np.abs(np.cross(x.astype(np.float64), f).sum(0)).max() < bound * np.abs(x).max()


def test_coincident_particles_give_zero_finite_force(sc, buf):
    x = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0015]], np.float32)
    v = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, -1.0], [0.0, 0.0, 0.0]], np.float32)
    upload(buf, x, rest_x=x + np.arange(3)[:, None] * 1.0, v=v)   # far apart at rest
    build(sc, buf, 3, 0.003, 0.01)
    assert sc.pairs_numpy().tolist() == [[0, 1], [0, 2], [1, 2]]
    gather_repulsion(buf["x"], buf["v"], 3, sc.pair_count, sc.pair_other, 0.002, 100.0, 1.0,
                     buf["force"])
    f = buf["force"].to_numpy()[:3]
    assert np.isfinite(f).all()
    # the coincident pair adds nothing; particle 2 pushes both down by k (t - d) = 0.05 N,
    # plus particle 0's dashpot (approaching at 1 m/s, damping 1 N s/m)
    np.testing.assert_allclose(f, reference_forces(x, v, np.array([[0, 2], [1, 2]]), 0.002,
                                                   100.0, 1.0), atol=1e-6)
    assert f[0, 2] == pytest.approx(-0.05 - 1.0, rel=1e-5)


@ti.kernel
def drift(n: ti.i32, dt: ti.f32, v: ti.template(),
          # outputs
          x: ti.template()):
    for i in range(n):
        x[i] += dt * v[i]


def test_colliding_sheets_stop_at_the_closed_form_depth_and_rebound(sc, buf):
    # two aligned 10 x 10 sheets (spacing s > thickness, so only facing particles
    # touch) closing at 2 v0. Facing pair: reduced mass m/2, one spring k, so
    # m v0^2 = k delta^2 / 2 -> deepest penetration delta = v0 sqrt(2 m / k), and
    # without damping it leaves at v0 (energy conserved by symplectic Euler, to O(w dt)).
    side, s, t = 10, 0.003, 0.002            # -, m lattice spacing, m thickness
    m, k, v0, dt = 1e-4, 500.0, 0.5, 1e-5    # kg, N/m, m/s, s (w dt = 0.03)
    g = np.stack(np.meshgrid(np.arange(side) * s, np.arange(side) * s), -1).reshape(-1, 2)
    gap0 = t + 0.0005
    a = np.c_[g, np.zeros(len(g))]
    b = np.c_[g, np.full(len(g), gap0)]
    x = np.concatenate([a, b]).astype(np.float32)
    v = np.concatenate([np.tile([0, 0, v0], (len(g), 1)), np.tile([0, 0, -v0], (len(g), 1))])
    rest_x = np.concatenate([a, b + [1.0, 0.0, 0.0]])    # far apart at rest: a fold
    n, nb = len(x), len(g)
    # the radius 4 mm also reaches in-sheet neighbours (3 mm) and 4 across-sheet
    # diagonals: 9 candidates for K = 8 unless the rest distance excludes the sheet's own
    upload(buf, x, rest_x=rest_x, v=v, inv_mass=np.full(n, 1.0 / m))
    assert extra_stiffness(k, K) == K * k
    min_gap, steps, rebuild = math.inf, 260, 10   # rebuild: 0.1 mm of approach between builds
    for step in range(steps):
        if step % rebuild == 0:
            sc.build_pairs(buf["x"], buf["active"], n, 0.004, buf["rest_x"], 0.0035)
        sc.apply(buf["x"], buf["v"], buf["inv_mass"], buf["active"], t, k, 0.0, dt)
        drift(n, dt, buf["v"], buf["x"])
        xz = buf["x"].to_numpy()[:n, 2]
        min_gap = min(min_gap, float((xz[nb:] - xz[:nb]).min()))
    delta = v0 * math.sqrt(2 * m / k)
    assert min_gap > 0.5 * t                             # stopped, not passed through
    assert min_gap == pytest.approx(t - delta, abs=0.05 * delta)
    vz = buf["v"].to_numpy()[:n, 2]
    np.testing.assert_allclose(vz[:nb], -v0, rtol=0.02)  # rebounded elastically
    np.testing.assert_allclose(vz[nb:], v0, rtol=0.02)
    assert sc.pair_count.to_numpy()[:n].max() <= 5       # no sheet neighbour in a list
