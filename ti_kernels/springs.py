"""Spring forces: the pure per-spring func and the per-particle CSR gather.

Each particle sums the forces of its own incident springs (CSR rows built by
`knit.particles.build_csr`), so a parallel loop over particles writes only its
own entry: race-free without atomics. Every spring is evaluated twice (once
from each end), but both ends compute bit-identical opposite forces, so
momentum is conserved up to the rounding of the sums.

Rows hold at least ROW_MIN (16) entries (short rows padded with zero self
entries), so `row_force` sums the first ROW_MIN in a loop of fixed length,
which LLVM vectorises with no scalar remainder (8 lanes, hardware gathers on
the AVX-512 Xeons here), and only the rest in a loop of variable length.
Most garment rows have 17 entries; summing all 17 in one variable loop
(a vector body and a scalar remainder) cost 1.12x the fixed-length form
(alternating rounds, the default sweater's substep).

Paired particles (`knit.particles.ParticleSystemBuilder.pair_layers`: the
cuboid's inner and outer particle of a vertex, g and g + P) are visited
together by `pair_accelerations`: their straight-through spring, the last
entry of both rows, is evaluated once for both, and the rows before it have
exactly 16 entries for almost every vertex, so they run in the fixed-length
loop alone. The default sweater's full-physics substep (alternating rounds,
a 2-core Xeon): 0.80-0.82x the plain variable-length gather with pairs,
0.85-0.92x with the fixed-length rows alone.

Full physics visits runs of particles with alike rows (same neighbour
offsets and stiffness entry by entry, knit.particles.find_blocks) 16 at a
time instead (`block_forces`): vectorised across the particles, with plain
vector loads of SoA positions, not gathers; the rows above serve the rest.
"""
import taichi as ti

vec3 = ti.types.vector(3, ti.f32)

ROW_MIN = 16    # every CSR row has at least this many entries (knit.particles.build_csr)
SLOTS = ROW_MIN + 1     # entries of a paired particle's row in a block (knit.particles.Blocks)
LANES = 16      # particles a block visits together: LLVM vectorises a loop of 16 or more


# Positions and predicted velocities may live in vec3 fields or in vec4 fields
# whose 4th component is padding: knit.sim's full-physics substeps run on vec4
# copies, so a 16-byte particle never straddles a cache line in the force
# loop's gathers. The default sweater's substep measured 0.965x its vec3 form
# (20 alternating rounds from one saved state, bit for bit the same results),
# whole frames 0.967x and 0.987x (24 and 16 rounds of 3 frames). Kernels read
# and write them through load3 / store3, the plain access for a vec3 field.
@ti.func
def load3(f: ti.template(), i):
    """f[i] as a vec3, for a vec3 or a padded vec4 field."""
    r = vec3(0.0, 0.0, 0.0)
    if ti.static(f.n == 3):
        r = f[i]
    else:
        w = f[i]
        r = vec3(w[0], w[1], w[2])
    return r


@ti.func
def store3(f: ti.template(), i, value):
    """f[i] = value (a vec3), for a vec3 or a padded vec4 field (padding 0)."""
    if ti.static(f.n == 3):
        f[i] = value
    else:
        f[i] = ti.Vector([value[0], value[1], value[2], 0.0])


@ti.func
def spring_force(xi, xj, vi, vj, kr, k, damping):
    """Force (N) on particle i from a spring to j: Hooke plus a dashpot along the spring.

    f_i = [k (l - rest) + damping (v_j - v_i).u] u, with u = (x_j - x_i) / l,
    written as s d with d = x_j - x_i and s = k + (damping (v_j - v_i).d / l - kr) / l,
    kr = k rest (stored per CSR entry, from float64): one sqrt and one division
    serve both terms, and the scalar takes five operations (this form measured
    0.96x the substep of k (1 - rest / l) + ..., alternating rounds; float32
    error the same, 2e-6 of a typical force). None is fused: Taichi 1.7's
    optimised IR carries no `contract` flag and its CPU code generator keeps
    LLVM's default fusion setting, which needs one, so a spring costs about 30
    vector operations beside its two 3-component gathers. l is floored at 1e-10 m so coincident
    particles give zero, not NaN.
    """
    d = xj - xi
    inv_l = 1.0 / ti.sqrt(ti.max(d.dot(d), 1e-20))
    s = k + inv_l * (damping * (vj - vi).dot(d) * inv_l - kr)
    return s * d


@ti.func
def row_force(xi, vi, x, v, lo, hi, adj_other, adj_kr, adj_k, damping):
    """Force (N) of the CSR entries [lo, hi) on a particle at xi, vi; hi - lo >= ROW_MIN."""
    f = vec3(0.0, 0.0, 0.0)
    for e in range(lo, lo + ROW_MIN):           # fixed length: vectorised, no scalar remainder
        j = adj_other[e]
        f += spring_force(xi, load3(x, j), vi, load3(v, j), adj_kr[e], adj_k[e], damping)
    for e in range(lo + ROW_MIN, hi):
        j = adj_other[e]
        f += spring_force(xi, load3(x, j), vi, load3(v, j), adj_kr[e], adj_k[e], damping)
    return f


@ti.func
def particle_acceleration(i, x, v, inv_mass, adj_offset, adj_other, adj_kr, adj_k,
                          gravity, damping):
    """a_i = g + F_i / m_i over particle i's CSR row (m/s^2); zero for a fixed particle."""
    return row_acceleration(i, adj_offset[i], adj_offset[i + 1], x, v, inv_mass, adj_other,
                            adj_kr, adj_k, gravity, damping)


@ti.func
def row_acceleration(i, lo, hi, x, v, inv_mass, adj_other, adj_kr, adj_k, gravity, damping):
    """particle_acceleration with particle i's row the entries [lo, hi) of a CSR."""
    acc = vec3(0.0, 0.0, 0.0)
    w = inv_mass[i]
    if w > 0.0:
        f = row_force(load3(x, i), load3(v, i), x, v, lo, hi, adj_other, adj_kr, adj_k,
                      damping)
        acc = gravity + w * f
    return acc


@ti.func
def pair_accelerations(p, q, x, v, inv_mass, adj_offset, adj_other, adj_kr, adj_k,
                       gravity, damping):
    """(a_p, a_q) of paired particles p and q (m/s^2), as particle_acceleration
    gives them: the last entry of both rows is their spring to each other (built
    so by knit.particles.build_csr), evaluated once; rows hold ROW_MIN + 1 or more."""
    return pair_row_accelerations(p, q, adj_offset[p], adj_offset[p + 1], adj_offset[q],
                                  adj_offset[q + 1], x, v, inv_mass, adj_other, adj_kr, adj_k,
                                  gravity, damping)


@ti.func
def pair_row_accelerations(p, q, lo_p, hi_p, lo_q, hi_q, x, v, inv_mass, adj_other, adj_kr,
                           adj_k, gravity, damping):
    """pair_accelerations with the rows of p and q the entries [lo_p, hi_p) and
    [lo_q, hi_q) of a CSR."""
    xp, vp, xq, vq = load3(x, p), load3(v, p), load3(x, q), load3(v, q)
    hp = hi_p - 1
    f_pq = spring_force(xp, xq, vp, vq, adj_kr[hp], adj_k[hp], damping)
    fp = row_force(xp, vp, x, v, lo_p, hp, adj_other, adj_kr, adj_k, damping)
    fq = row_force(xq, vq, x, v, lo_q, hi_q - 1, adj_other, adj_kr, adj_k, damping)
    ap, aq = vec3(0.0, 0.0, 0.0), vec3(0.0, 0.0, 0.0)
    if inv_mass[p] > 0.0:
        ap = gravity + inv_mass[p] * (fp + f_pq)
    if inv_mass[q] > 0.0:
        aq = gravity + inv_mass[q] * (fq - f_pq)
    return ap, aq


@ti.kernel
def gather_forces(x: ti.template(), v: ti.template(), inv_mass: ti.template(),
                  adj_offset: ti.template(), adj_other: ti.template(), adj_kr: ti.template(),
                  adj_k: ti.template(), n: ti.i32, gravity: vec3, damping: ti.f32,
                  # outputs
                  a: ti.template()):
    """a = g + F(x, v) / m for the first n particles; dashpots see the v passed in."""
    for i in range(n):
        a[i] = particle_acceleration(i, x, v, inv_mass, adj_offset, adj_other, adj_kr,
                                     adj_k, gravity, damping)


@ti.func
def block_forces(t, x, v, blk_start: ti.template(), blk_offset: ti.template(),
                 ell_kr: ti.template(), blk_k: ti.template(), damping):
    """Spring forces (N) on the LANES particles of block t (knit.particles.Blocks),
    as three local vectors of LANES (x, y and z components).

    The block's particles i = start + l have alike rows: entry s is a spring to
    i + offset[s], with k x rest per lane in a block-major array (ell_kr[t, s, l]:
    a block's are one stretch of memory) and k per slot (blk_k[t, s]). So
    across the lane loop every load is at consecutive addresses, and with x
    and v in SoA fields (ti.Layout.SOA) LLVM vectorises that loop over the 16
    lanes with plain vector loads, where the CSR row
    (row_force) gathers each neighbour's components one by one. Each lane
    sums its SLOTS springs in row order, its pair spring included (evaluated
    by both ends, as every other spring)."""
    b = blk_start[t]
    fx = ti.Vector([0.0] * LANES)
    fy = ti.Vector([0.0] * LANES)
    fz = ti.Vector([0.0] * LANES)
    for l in range(LANES):                      # fixed length: vectorised across particles
        i = b + l
        xi, vi = x[i], v[i]
        f = vec3(0.0, 0.0, 0.0)
        for s in ti.static(range(SLOTS)):
            j = i + blk_offset[t, s]
            f += spring_force(xi, x[j], vi, v[j], ell_kr[t, s, l], blk_k[t, s], damping)
        fx[l], fy[l], fz[l] = f[0], f[1], f[2]
    return fx, fy, fz
