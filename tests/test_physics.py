"""Physics verification of the mass-spring core against closed forms and conservation laws.

Every tolerance is tied to the integrator (velocity Verlet, float32 state) and
the step size; the reference formula is in a comment next to each check.
"""
import math
import os

os.environ.setdefault("TI_SKIP_VERSION_CHECK", "ON")

import numpy as np
import pytest
import taichi as ti

from knit.energy import total_energy
from knit.integrator import Integrator, Method
from knit.particles import ParticleSystemBuilder, SpringType, stable_dt, substeps_for
from ti_kernels.springs import gather_forces

EPS32 = float(np.finfo(np.float32).eps)
ZERO_G = (0.0, 0.0, 0.0)


@pytest.fixture(scope="module", autouse=True)
def taichi_cpu(ti_cpu):
    """Every test here runs on the session's Taichi (tests/conftest.py)."""
    return ti_cpu


def patch(nu=6, nv=5, w=0.01, c=0.008, t=0.004, mass=1e-3, k=None, fixed_top=False, rng=None,
          paired=True):
    """Two-layer lattice with every SpringType (interior particles carry 17 springs).

    With rng, every mass and spring stiffness is scaled by a random factor in [0.5, 2).
    paired: the cuboid's layout (knit.cuboid): every inner particle first, then the
    outer ones in the same order, each pair joined by its VOLUMETRIC spring and
    declared to the builder (pair_layers), so the force gather visits the two at
    once; else the layers interleaved, nothing paired.
    """
    k = k or {SpringType.STRETCH_COURSE: 60.0, SpringType.STRETCH_WALE: 80.0,
              SpringType.SHEAR: 10.0, SpringType.VOLUMETRIC: 40.0,
              SpringType.VOLUMETRIC_DIAGONAL: 40.0, SpringType.BENDING: 2.0}
    b = ParticleSystemBuilder()
    if paired:
        p = lambda u, v, l: l * nu * nv + u * nv + v
    else:
        p = lambda u, v, l: (u * nv + v) * 2 + l
    U, V, L = (a.ravel() for a in np.meshgrid(np.arange(nu), np.arange(nv), np.arange(2),
                                              indexing="ij"))
    x = np.zeros((2 * nu * nv, 3))
    x[p(U, V, L)] = np.stack([U * w, V * c, L * t], axis=-1)
    top = np.zeros(len(x), bool)
    top[p(U, V, L)] = V == nv - 1
    jitter = (lambda size: rng.uniform(0.5, 2.0, size)) if rng else (lambda size: 1.0)
    b.add_particles(x, mass * jitter(len(x)), fixed=fixed_top & top)
    U, V = np.meshgrid(np.arange(nu), np.arange(nv), indexing="ij")
    U, V = U.ravel(), V.ravel()

    def link(du, dv, l0, l1, kind):
        ok = (U + du < nu) & (V + dv < nv) & (U + du >= 0)
        u, v = U[ok], V[ok]
        i, j = p(u, v, l0), p(u + du, v + dv, l1)
        b.add_springs(i, j, np.linalg.norm(x[i] - x[j], axis=1), k[kind] * jitter(len(i)), kind)

    for l in (0, 1):
        link(1, 0, l, l, SpringType.STRETCH_COURSE)
        link(0, 1, l, l, SpringType.STRETCH_WALE)
        link(1, 1, l, l, SpringType.SHEAR)
        link(-1, 1, l, l, SpringType.SHEAR)
        link(2, 0, l, l, SpringType.BENDING)
        link(0, 2, l, l, SpringType.BENDING)
        link(1, 0, l, 1 - l, SpringType.VOLUMETRIC_DIAGONAL)
        link(0, 1, l, 1 - l, SpringType.VOLUMETRIC_DIAGONAL)
    link(0, 0, 0, 1, SpringType.VOLUMETRIC)
    if paired:
        b.pair_layers(nu * nv)
    return b


def chain(n=32, m=0.01, k=50.0, rest=0.01):
    b = ParticleSystemBuilder()
    b.add_particles(np.c_[np.arange(n) * rest, np.zeros(n), np.zeros(n)], m)
    b.add_springs(np.arange(n - 1), np.arange(1, n), rest, k, SpringType.STRETCH_COURSE)
    return b


def bound(model, damping=0.0):
    h = model.host
    return stable_dt(h.mass, h.spring_ij, h.spring_k, fixed=h.fixed, damping=damping)


def perturb(model, rng, dx=0.0, dv=0.0, drift=(0.0, 0.0, 0.0)):
    h = model.host
    model.set_state(x=h.x + dx * rng.standard_normal(h.x.shape),
                    v=np.asarray(drift) + dv * rng.standard_normal(h.x.shape))


def peak_growth(model, x0, dt, steps, measure, damping=0.0):
    """Largest measure() over a run from rest at x0 (inf once non-finite)."""
    model.set_state(x=x0, v=np.zeros((model.particle_count, 3)))
    integ, peak = Integrator(), 0.0
    for _ in range(steps):
        integ.step(model, dt, ZERO_G, damping=damping)
        value = measure()
        if not np.isfinite(value):
            return np.inf
        peak = max(peak, value)
    return peak


def test_free_fall_is_exact_for_constant_acceleration():
    rng = np.random.default_rng(1)
    b = ParticleSystemBuilder()
    b.add_particles(rng.uniform(-1, 1, (16, 3)), 0.1)
    model = b.finalize()
    v0 = rng.uniform(-1, 1, (16, 3))
    model.set_state(v=v0)
    x0 = model.positions().astype(np.float64)
    v0 = model.velocities().astype(np.float64)
    g, dt, steps = np.array([0.0, -9.81, 0.0]), 1e-3, 500
    integ = Integrator()
    for _ in range(steps):
        integ.step(model, dt, g)
    t = steps * dt
    # x(t) = x0 + v0 t + g t^2 / 2, v(t) = v0 + g t: Verlet is exact for constant a,
    # so only float32 rounding remains, at most ~1 ulp of the state per step.
    scale = np.abs(x0).max() + np.abs(v0).max() * t + 9.81 * t * t
    np.testing.assert_allclose(model.positions(), x0 + v0 * t + 0.5 * g * t * t,
                               rtol=0, atol=steps * EPS32 * scale)
    np.testing.assert_allclose(model.velocities(), v0 + g * t,
                               rtol=0, atol=steps * EPS32 * (np.abs(v0).max() + 9.81 * t))


def test_two_particle_spring_period():
    m1, m2, k, rest = 1.0, 3.0, 100.0, 1.0
    b = ParticleSystemBuilder()
    b.add_particle([0.0, 0.0, 0.0], m1)
    b.add_particle([rest + 0.1, 0.0, 0.0], m2)
    b.add_spring(0, 1, rest, k, SpringType.STRETCH_COURSE)
    model = b.finalize()
    mu = m1 * m2 / (m1 + m2)
    period = 2 * math.pi * math.sqrt(mu / k)  # T = 2 pi sqrt(mu / k)
    dt = period / 400  # omega dt = 0.016; Verlet's period error is (omega dt)^2 / 24
    assert dt < 0.1 * bound(model)
    integ, stretch = Integrator(), []
    for _ in range(1700):  # a little over four periods
        integ.step(model, dt, ZERO_G)
        x = model.positions()
        stretch.append(np.linalg.norm(x[1] - x[0]) - rest)
    s = np.array(stretch)
    idx = np.nonzero(np.sign(s[:-1]) != np.sign(s[1:]))[0]
    t_cross = (idx + 1 + s[idx] / (s[idx] - s[idx + 1])) * dt  # linear interpolation
    measured = 2 * (t_cross[-1] - t_cross[0]) / (len(t_cross) - 1)  # crossings are T/2 apart
    assert len(t_cross) >= 8
    assert abs(measured / period - 1) < 0.01
    # sharper: Verlet's discrete frequency (2/dt) asin(omega dt / 2) shortens T by (omega dt)^2/24
    wh = 2 * math.pi * dt / period
    assert measured / period - 1 == pytest.approx(-wh ** 2 / 24, abs=2e-6)


@pytest.mark.parametrize("paired", [True, False])
def test_momentum_is_conserved_without_external_forces(paired):
    rng = np.random.default_rng(2)
    model = patch(paired=paired).finalize()
    perturb(model, rng, dx=5e-4, dv=0.05, drift=(0.1, -0.05, 0.02))
    damping = 2e-3  # dashpots too: both ends see the same v_pred, so pair forces cancel
    dt = 0.5 * bound(model, damping)
    mass = model.host.mass[:, None]
    p0 = (mass * model.velocities()).sum(axis=0)
    scale = (mass * np.abs(model.velocities())).sum()
    integ = Integrator()
    for _ in range(500):
        integ.step(model, dt, ZERO_G, damping=damping)
    # sum_i m_i v_i is constant: every internal force has an equal and opposite partner;
    # float32 leaves ~eps * sqrt(steps) of the momentum scale sum_i m_i |v_i|.
    p1 = (mass * model.velocities()).sum(axis=0)
    assert np.abs(p1 - p0).max() / scale < 1e-5


def test_undamped_energy_drift_at_half_the_bound():
    swing, drift = {}, {}
    for fraction in (0.5, 0.25):
        model = patch().finalize()
        perturb(model, np.random.default_rng(3), dx=5e-4)
        dt = fraction * bound(model)
        integ, e0, energy = Integrator(), total_energy(model), []
        for _ in range(2000):
            integ.step(model, dt, ZERO_G)
            energy.append(total_energy(model))
        e = np.array(energy)
        swing[fraction] = np.abs(e - e0).max() / e0
        drift[fraction] = abs(e[-200:].mean() - e[:200].mean()) / e0
    # Verlet is symplectic: the measured E swings by O((omega dt)^2) around a conserved
    # shadow energy (up to (omega dt / 2)^2 per mode, <= 1/4 at half the bound) but does
    # not drift. Drift = change of the mean over the first and last 10 % of the run.
    assert drift[0.5] < 0.01
    assert swing[0.5] < 0.25
    assert 3.0 < swing[0.5] / swing[0.25] < 5.0  # the swing is second order in dt


def test_fixed_particles_stay_exactly_fixed_under_gravity():
    model = patch(fixed_top=True).finalize()
    fixed = model.host.fixed
    x0 = model.positions()
    dt = 0.9 * bound(model, 1e-3)
    integ = Integrator()
    for _ in range(300):
        integ.step(model, dt, (0.0, -9.81, 0.0), damping=1e-3, air_damping=0.5)
    x1 = model.positions()
    assert fixed.sum() == 12
    assert np.array_equal(x1[fixed], x0[fixed])  # bit for bit
    assert np.all(model.velocities()[fixed] == 0)
    assert np.all(np.isfinite(x1)) and (x0 - x1)[~fixed, 1].min() > 1e-4  # the rest fell


def test_stable_dt_is_the_verlet_bound_on_a_chain():
    n, m, k, rest = 32, 0.01, 50.0, 0.01
    b = chain(n, m, k, rest)
    model = b.finalize()
    # interior particles carry 2k: min_i sqrt(2 m / sum_j k_ij) = sqrt(m / k)
    assert bound(model) == pytest.approx(math.sqrt(m / k), rel=1e-12)
    fixed = np.zeros(n, bool)
    fixed[0] = True  # a fixed particle does not constrain dt, whatever its mass
    light = model.host.mass.copy()
    light[0] = 1e-9
    assert stable_dt(light, model.host.spring_ij, k, fixed=fixed) == pytest.approx(math.sqrt(m / k))
    # free-free chain: omega_max = 2 sqrt(k/m) sin(pi (n-1) / (2n)); Verlet needs omega dt < 2
    laplacian = np.diag(np.r_[1.0, 2.0 * np.ones(n - 2), 1.0]) - np.eye(n, k=1) - np.eye(n, k=-1)
    omega_max = math.sqrt(np.linalg.eigvalsh(k / m * laplacian).max())
    assert omega_max == pytest.approx(2 * math.sqrt(k / m) * math.sin(math.pi * (n - 1) / (2 * n)))
    assert bound(model) <= 2 / omega_max < 1.01 * bound(model)  # Gershgorin: safe and tight
    rng, amp = np.random.default_rng(4), 1e-4 * rest
    x = model.host.x.copy()
    x[:, 0] += amp * rng.standard_normal(n)  # excites every mode, the top one included
    displacement = lambda: np.abs(model.positions() - model.host.x).max()
    growth = {f: peak_growth(model, x, f * 2 / omega_max, 400, displacement) / amp
              for f in (0.95, 1.05)}
    # stable: bounded by 1/sqrt(1 - (omega dt/2)^2) ~ 3 per mode; unstable: x1.9 per step
    assert growth[0.95] < 10 and growth[1.05] > 1e3


def test_damped_bound_is_exact_for_a_single_spring():
    # relative motion mu r'' = -k r - c r': stable iff (omega dt / 2)^2 + (c / mu) dt <= 1,
    # and for two equal masses Gershgorin's 2k/m, 2c/m are exactly k/mu, c/mu.
    m, k, c = 0.01, 50.0, 0.05
    b = ParticleSystemBuilder()
    b.add_particles([[0, 0, 0], [0.01, 0, 0]], m)
    b.add_spring(0, 1, 0.01, k, SpringType.STRETCH_COURSE)
    model = b.finalize()
    h = bound(model, c)
    mu = m / 2
    assert (math.sqrt(k / mu) * h / 2) ** 2 + c / mu * h == pytest.approx(1.0)
    amp = 1e-6
    stretch = lambda: abs(np.linalg.norm(np.diff(model.positions(), axis=0)) - 0.01)
    growth = {f: peak_growth(model, [[0, 0, 0], [0.01 + amp, 0, 0]], f * h, 300, stretch,
                             damping=c) / amp
              for f in (0.95, 1.05)}
    assert growth[0.95] <= 1.0 and growth[1.05] > 1e3  # 1.05x: x1.5 per step


def test_csr_gather_matches_naive_per_spring_forces():
    rng = np.random.default_rng(5)
    model = patch(fixed_top=True, rng=rng).finalize()
    perturb(model, rng, dx=1e-3, dv=0.1)
    h, x, v = model.host, model.positions(), model.velocities()
    g, c = np.array([0.3, -9.81, 0.1]), 3e-3
    gather_forces(model.x, model.v, model.inv_mass, model.adj_offset, model.adj_other,
                  model.adj_kr, model.adj_k, model.particle_count, g, c, model.a)
    # f_i = [k (l - rest) + c (v_j - v_i).u] u, u = (x_j - x_i)/l; f_j = -f_i; a = g + F/m
    x, v = x.astype(np.float64), v.astype(np.float64)
    i, j = h.spring_ij[:, 0], h.spring_ij[:, 1]
    d = x[j] - x[i]
    l = np.linalg.norm(d, axis=1)
    u = d / l[:, None]
    s = h.spring_k * (l - h.spring_rest) + c * np.einsum("ij,ij->i", v[j] - v[i], u)
    force = np.zeros_like(x)
    np.add.at(force, i, s[:, None] * u)
    np.add.at(force, j, -s[:, None] * u)
    ref = np.where(h.fixed[:, None], 0.0, g + force * h.inv_mass[:, None])
    err = np.linalg.norm(model.accelerations() - ref) / np.linalg.norm(ref - g)
    assert err < 1e-5


def test_fused_and_hooked_verlet_paths_agree():
    rng = np.random.default_rng(6)
    model = patch().finalize()
    perturb(model, rng, dx=5e-4, dv=0.05)
    x0, v0 = model.positions(), model.velocities()
    args = dict(gravity=(0.0, -9.81, 0.0), damping=1e-3, air_damping=0.5)
    dt, integ, hooked, out = 0.5 * bound(model, 1e-3), Integrator(), [], {}
    for path in ("hook", "step", "run"):
        model.set_state(x=x0, v=v0)
        if path == "run":
            integ.run(model, dt, 9, **args)  # two 4-substep launches and one single
        for _ in range(9 if path != "run" else 0):
            integ.step(model, dt, **args,
                       after_positions=hooked.append if path == "hook" else None)
        out[path] = model.positions()
    assert hooked == [dt] * 9
    # same float32 operations in the same order, up to the compiler's contraction choices
    scale = np.abs(x0).max()
    for path in ("step", "run"):
        np.testing.assert_allclose(out[path], out["hook"], rtol=0, atol=8 * EPS32 * scale)


def test_paired_gather_equals_the_particle_rows():
    """The pair visit (ti_kernels.springs.pair_accelerations: both layers of a
    vertex at once, their spring evaluated once) against the same system with
    nothing paired (every particle's whole row), fixed particles among them."""
    rng = np.random.default_rng(8)
    b = patch(fixed_top=True, rng=rng)
    models = {}
    for pairs in (b.pairs, 0):
        b.pair_layers(pairs)
        models[pairs] = m = b.finalize()
        assert m.pairs == pairs
        perturb(m, np.random.default_rng(9), dx=5e-4, dv=0.05)
    start = models[0].positions()
    args = dict(gravity=(0.0, -9.81, 0.0), damping=1e-3, air_damping=0.5)
    dt = 0.5 * bound(models[0], 1e-3)
    for m in models.values():
        Integrator().run(m, dt, 9, **args)
    paired, rows = models[30].positions(), models[0].positions()
    fixed = models[0].host.fixed
    assert fixed.sum() == 12 and np.array_equal(paired[fixed], start[fixed])
    assert np.abs(rows - start).max() > 1e-4                          # it moved
    # the same float32 springs summed in another order: a few ulps of the scale
    np.testing.assert_allclose(paired, rows, rtol=0, atol=16 * EPS32 * np.abs(rows).max())


def test_scale_stiffness_scales_every_spring_force_and_keeps_rest_lengths():
    model = patch(rng=np.random.default_rng(10)).finalize()
    perturb(model, np.random.default_rng(11), dx=1e-3)
    forces = []
    for factor in (1.0, 2.5):
        model.scale_stiffness(factor)
        gather_forces(model.x, model.v, model.inv_mass, model.adj_offset, model.adj_other,
                      model.adj_kr, model.adj_k, model.particle_count, ZERO_G, 0.0, model.a)
        forces.append(model.accelerations())
    # Hooke's k (l - rest): every force 2.5x, none from a moved rest length
    np.testing.assert_allclose(forces[1], 2.5 * forces[0], rtol=0,
                               atol=1e-5 * np.abs(forces[0]).max())
    model.set_state(x=model.host.x)            # at rest: no force, whatever the stiffness
    gather_forces(model.x, model.v, model.inv_mass, model.adj_offset, model.adj_other,
                  model.adj_kr, model.adj_k, model.particle_count, ZERO_G, 0.0, model.a)
    assert np.abs(model.accelerations()).max() < 1e-3 * np.abs(forces[1]).max()


@ti.func
def floor_contact(i, dt, x, v, v_pred):
    """Inelastic floor at y = 0: the shape of a body-collision `constrain` func."""
    if x[i][1] < 0.0:
        x[i][1] = 0.0
        v[i][1] = ti.max(v[i][1], 0.0)
        v_pred[i][1] = ti.max(v_pred[i][1], 0.0)


@ti.kernel
def floor_kernel(n: ti.i32, dt: ti.f32, inv_mass: ti.template(),
                 # outputs: x, v, v_pred (in place)
                 x: ti.template(), v: ti.template(), v_pred: ti.template()):
    for i in range(n):
        if inv_mass[i] > 0.0:
            floor_contact(i, dt, x, v, v_pred)


def test_fused_constrain_equals_the_hook_and_keeps_particles_out():
    model = patch().finalize()
    x0 = model.host.x + np.array([0.0, 0.004, 0.0])  # starts just above the floor
    dt, out = 0.5 * bound(model, 1e-3), {}
    m = model
    hook = lambda dt: floor_kernel(m.particle_count, dt, m.inv_mass, m.x, m.v, m.v_pred)
    for path in ("hook", "fused"):
        model.set_state(x=x0, v=np.zeros_like(x0))
        integ = Integrator(constrain=floor_contact if path == "fused" else None)
        for _ in range(200):
            integ.step(model, dt, (0.0, -9.81, 0.0), damping=1e-3,
                       after_positions=hook if path == "hook" else None)
        out[path] = model.positions()
    assert out["fused"][:, 1].min() >= 0.0 and out["hook"][:, 1].min() >= 0.0
    assert np.isclose(out["fused"][:, 1], 0.0).sum() > 0  # it did land
    np.testing.assert_allclose(out["fused"], out["hook"], rtol=0, atol=1e-6)


def test_euler_variants_match_their_amplification_factors():
    # linear oscillator, omega h = 0.1: explicit Euler multiplies E by (1 + (omega h)^2) each
    # step; symplectic Euler keeps E within O(omega h) of E0.
    m, k, rest, stretch = 1.0, 100.0, 1.0, 1e-2
    b = ParticleSystemBuilder()
    b.add_particles([[0, 0, 0], [rest + stretch, 0, 0]], m)
    b.add_spring(0, 1, rest, k, SpringType.STRETCH_COURSE)
    model = b.finalize()
    wh, steps = 0.1, 200
    dt = wh / math.sqrt(k / (m / 2))
    ratio = {}
    for method in (Method.EXPLICIT_EULER, Method.SYMPLECTIC_EULER):
        model.set_state(x=model.host.x, v=np.zeros((2, 3)))
        e0, integ, energies = total_energy(model), Integrator(method), []
        for _ in range(steps):
            integ.step(model, dt, ZERO_G)
            energies.append(total_energy(model) / e0)
        ratio[method] = np.array(energies)
    assert ratio[Method.EXPLICIT_EULER][-1] == pytest.approx((1 + wh ** 2) ** steps, rel=0.02)
    assert np.abs(ratio[Method.SYMPLECTIC_EULER] - 1).max() < 2 * wh


def test_builder_csr_and_refill_invariants():
    b = patch(nu=4, nv=3)
    model = b.finalize(capacity_particles=100, capacity_springs=400)
    h = model.host
    assert model.particle_count == 24 and model.spring_count == b.spring_count
    assert np.array_equal(model.adj_offset.to_numpy()[:25], h.adj_offset)
    assert h.adj_offset[-1] == len(h.adj_other) == 2 * model.spring_count + np.sum(h.adj_k == 0)
    assert h.pairs == 12
    for layout in (h, patch(nu=4, nv=3, paired=False).arrays()):
        P = layout.pairs
        for p in range(len(layout.x)):
            # each row: this particle's springs, sorted by neighbour, padded with self
            # entries to 16; a paired particle's spring to its partner last, after 16 or more
            lo, hi = layout.adj_offset[p], layout.adj_offset[p + 1]
            row, pad = layout.adj_other[lo:hi], layout.adj_k[lo:hi] == 0
            partner = (p + P) % (2 * P) if P else -1
            if P:
                assert row[-1] == partner and hi - lo >= 17
                assert layout.adj_k[hi - 1] > 0 and np.sum(row == partner) == 1
                row, pad = row[:-1], pad[:-1]
            assert np.all(np.diff(row) >= 0) and len(row) >= 16
            assert np.all(row[pad] == p) and np.all(layout.adj_rest[lo:hi][:len(row)][pad] == 0)
            ij = layout.spring_ij
            mine = np.sort(np.r_[ij[ij[:, 0] == p, 1], ij[ij[:, 1] == p, 0]])
            assert np.array_equal(np.sort(layout.adj_other[lo:hi][layout.adj_k[lo:hi] > 0]), mine)
    lonely = chain(n=3)
    lonely.add_particle((1.0, 0.0, 0.0), 0.01)     # no spring: a row of 16 self entries
    off = lonely.arrays().adj_offset
    assert np.diff(off).tolist() == [16, 16, 16, 16]
    unjoined = chain(n=4)
    unjoined.pair_layers(2)                        # 0-2 and 1-3 have no spring between them
    with pytest.raises(ValueError, match="pair 0, 2 has no spring"):
        unjoined.arrays()
    x_field = model.x
    model.refill(patch(nu=5, nv=4))  # a new topology in the same fields
    assert model.x is x_field and model.particle_count == 40
    small = patch(nu=3, nv=3)  # shrinking leaves padding that kernels must not see
    fresh = small.finalize()
    model.refill(small)
    for mod in (model, fresh):
        mod.set_state(x=small.arrays().x * 1.01)  # stretched: nonzero forces
        gather_forces(mod.x, mod.v, mod.inv_mass, mod.adj_offset, mod.adj_other, mod.adj_kr,
                      mod.adj_k, mod.particle_count, ZERO_G, 0.0, mod.a)
    assert np.array_equal(model.accelerations(), fresh.accelerations())
    assert np.abs(fresh.accelerations()).max() > 0
    with pytest.raises(ValueError, match="capacity"):
        model.refill(patch(nu=10, nv=10))
    with pytest.raises(ValueError):
        b.add_spring(0, 0, 0.01, 1.0, SpringType.SHEAR)
    assert substeps_for(1 / 30, 1e-3, 0.9) == math.ceil(1 / 30 / 0.9e-3)
    assert substeps_for(1 / 30, 1.0) == 1
