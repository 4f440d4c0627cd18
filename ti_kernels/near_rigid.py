"""The floating layer's near-rigid deformation (paper section 2.3, DESIGN.md part 8).

Once per frame, for the floating particles `order[n_phys : n_phys + n_float]`:

1. `predict_guides` (frame start): the guide g_i, where the body's motion over
   the frame carries the particle: each proxy primitive's rigid bone move
   (R_p, t_p) applied to x_i, blended with weights w_p = exp(-(d_p - d_min) / s)
   over the primitives' signed distances d_p (s = `blend`, m), so a particle
   between two bones follows both smoothly. During the substeps the floating
   particles slide from x_start to g (a fixed boundary for the physical ones).
2. `solve_near_rigid` (after the substeps): minimise
     E = sum_edges k_ij (|x_i - x_j| - r_ij)^2 + w sum_i S_i |x_i - g_i|^2,
   S_i = sum_j k_ij, over the floating particles, with the physical particles
   fixed as the boundary, by local-global Jacobi sweeps started at the guide:
   local: each edge's target offset r_ij (x_i - x_j)/|x_i - x_j|; global
   (Jacobi): x_i = (w S_i g_i + sum_j k_ij (x_j + offset_ij)) / ((1 + w) S_i).
   The edges are the particle system's springs (weights k_ij), the rest
   lengths r_ij those at the last division (`capture_reference_lengths`), so
   the layer keeps the shape it had: under a rigid motion of the body the
   guide is an exact minimiser (E = 0) and the solve returns it unchanged.
3. `finish_floating`: body collision against the proxy at the frame's end,
   then v = (x - x_start) / frame_dt so a particle promoted to a physical
   layer starts with its real velocity, and the non-rigid part of the
   frame's displacement, which the next frame's guide carries on (measured
   on the preview's arm raise, 60 frames after the settle: the largest
   correction |x - g| of a frame, median over the frames, fell from 0.85 mm
   without the carry to 0.19 mm with knit.hybrid.DRIFT_CARRY = 0.9).
"""
import taichi as ti

from ti_kernels.body_sdf import round_cone_eval, round_cone_sdf
from ti_kernels.collision import closest_primitive


@ti.kernel
def predict_guides(order: ti.template(), n_phys: ti.i32, n_float: ti.i32, x: ti.template(),
                   cap_a: ti.template(), cap_b: ti.template(), cap_a1: ti.template(),
                   cap_ra: ti.template(),
                   cap_rb: ti.template(), move_r: ti.template(), move_t: ti.template(),
                   n_caps: ti.i32, blend: ti.f32, frame_dt: ti.f32, x_drift: ti.template(),
                   carry: ti.f32,
                   # outputs
                   x_start: ti.template(), x_goal: ti.template(), v: ti.template(),
                   v_pred: ti.template()):
    """x_start = x; x_goal = the blended rigid bone moves applied to x (cap_a /
    cap_a1: each primitive's first endpoint at the frame start / end, which
    its move carries one onto the other), plus
    `carry` times the last frame's non-rigid displacement x_drift (the part of
    the motion the bones do not explain: temporally coherent, so predicting it
    keeps the physical neighbours and the solve in step); v = v_pred = the
    slide's velocity (what the physical neighbours' dashpots see)."""
    for k in range(n_phys, n_phys + n_float):
        i = order[k]
        p = x[i]
        d_min = 1e9
        for c in range(n_caps):
            d_min = ti.min(d_min, round_cone_sdf(p, cap_a[c], cap_b[c], cap_ra[c], cap_rb[c]))
        acc = ti.Vector([0.0, 0.0, 0.0])
        wsum = 0.0
        for c in range(n_caps):
            d = round_cone_sdf(p, cap_a[c], cap_b[c], cap_ra[c], cap_rb[c])
            w = ti.exp(-(d - d_min) / blend)
            if w > 1e-4:
                # R p + t, as a1 + R (p - a0): small vectors keep f32's precision
                acc += w * (cap_a1[c] + move_r[c] @ (p - cap_a[c]))
                wsum += w
        x_start[i] = p
        x_goal[i] = acc / wsum + carry * x_drift[i]
        v[i] = (x_goal[i] - p) / frame_dt
        v_pred[i] = v[i]


@ti.kernel
def capture_reference_lengths(x: ti.template(), n: ti.i32, adj_offset: ti.template(),
                              adj_other: ti.template(),
                              # outputs
                              ref_len: ti.template()):
    """ref_len[e] = |x_i - x_other(e)| for every CSR entry of the first n particles."""
    for i in range(n):
        for e in range(adj_offset[i], adj_offset[i + 1]):
            ref_len[e] = (x[i] - x[adj_other[e]]).norm()


@ti.func
def jacobi_offset(i, x, goal, adj_offset, adj_other, adj_k, ref_len, w):
    """The global step of one floating particle (module docstring, step 2),
    as its offset from the guide: with delta_i = x_i - g_i and d = x_i - x_j,
    x_new - g_i = sum_j k_ij (delta_i - d + r_ij d / |d|) / ((1 + w) S_i).
    Every term is small (an edge, a correction), so f32 keeps them to ~1e-7 of
    an edge instead of ~1e-7 of a position 1.5 m from the origin: a layer that
    only moves rigidly keeps delta = 0 frame after frame."""
    acc = ti.Vector([0.0, 0.0, 0.0])
    s = 0.0
    xi = x[i]
    delta = xi - goal
    for e in range(adj_offset[i], adj_offset[i + 1]):
        k = adj_k[e]
        if k > 0.0:
            d = xi - x[adj_other[e]]
            l = d.norm()
            off = d
            if l > 1e-12:
                off = d * (ref_len[e] / l)
            acc += k * (delta - d + off)
            s += k
    out = ti.Vector([0.0, 0.0, 0.0])
    if s > 0.0:
        out = acc / ((1.0 + w) * s)
    return out


@ti.kernel
def solve_near_rigid(order: ti.template(), n_phys: ti.i32, n_float: ti.i32,
                     adj_offset: ti.template(), adj_other: ti.template(), adj_k: ti.template(),
                     ref_len: ti.template(), x_goal: ti.template(), weight: ti.f32,
                     iterations: ti.template(),
                     # outputs: x of the floating particles; scratch (offsets from the guide)
                     x: ti.template(), x_tmp: ti.template()):
    """Start at the guide, then `iterations` Jacobi sweeps (double-buffered)."""
    for k in range(n_phys, n_phys + n_float):
        i = order[k]
        x[i] = x_goal[i]
    for _ in ti.static(range(iterations)):
        for k in range(n_phys, n_phys + n_float):
            i = order[k]
            x_tmp[i] = jacobi_offset(i, x, x_goal[i], adj_offset, adj_other, adj_k, ref_len,
                                     weight)
        for k in range(n_phys, n_phys + n_float):
            i = order[k]
            x[i] = x_goal[i] + x_tmp[i]


@ti.kernel
def finish_floating(order: ti.template(), n_phys: ti.i32, n_float: ti.i32,
                    inv_mass: ti.template(), x_start: ti.template(), x_goal: ti.template(),
                    frame_dt: ti.f32, carry: ti.f32,
                    cap_a: ti.template(), cap_b: ti.template(), cap_ra: ti.template(),
                    cap_rb: ti.template(), n_caps: ti.i32, margin: ti.f32,
                    # outputs: x, v, v_pred of the floating particles; their x_drift
                    x: ti.template(), v: ti.template(), v_pred: ti.template(),
                    x_drift: ti.template()):
    """Body collision at the frame's end against the proxy itself (its signed
    distance, not the frame's contact planes: a plane tangent where the
    particle was at the frame start may cut off room the particle now has, so
    it would push a layer that only rode along with a rotating body), then
    the frame's mean velocity and the non-rigid displacement (x minus the
    bones' move alone)."""
    for k in range(n_phys, n_phys + n_float):
        i = order[k]
        if inv_mass[i] > 0.0:
            d, c = closest_primitive(x[i], cap_a, cap_b, cap_ra, cap_rb, n_caps)
            if d < margin:
                e = round_cone_eval(x[i], cap_a[c], cap_b[c], cap_ra[c], cap_rb[c])
                x[i] += (margin - e[0]) * ti.Vector([e[1], e[2], e[3]])
        v[i] = (x[i] - x_start[i]) / frame_dt
        v_pred[i] = v[i]
        x_drift[i] = x[i] - x_goal[i] + carry * x_drift[i]


@ti.kernel
def edge_residual(order: ti.template(), n_phys: ti.i32, n_float: ti.i32, x: ti.template(),
                  adj_offset: ti.template(), adj_other: ti.template(), adj_k: ti.template(),
                  ref_len: ti.template()) -> ti.f32:
    """Largest relative edge-length deviation |l - r| / r over the floating particles' springs."""
    worst = 0.0
    for k in range(n_phys, n_phys + n_float):
        i = order[k]
        for e in range(adj_offset[i], adj_offset[i + 1]):
            if adj_k[e] > 0.0 and ref_len[e] > 0.0:
                l = (x[i] - x[adj_other[e]]).norm()
                ti.atomic_max(worst, ti.abs(l - ref_len[e]) / ref_len[e])
    return worst


@ti.kernel
def vertex_residual(order: ti.template(), n_phys: ti.i32, n_float: ti.i32, V: ti.i32,
                    x: ti.template(), adj_offset: ti.template(), adj_other: ti.template(),
                    adj_k: ti.template(), ref_len: ti.template(),
                    # outputs
                    out: ti.template()):
    """out[v] = the largest |l - r| / r over the springs of vertex v's floating
    particles (inner i and outer V + i), 0 for a vertex not floating."""
    for v in range(V):
        out[v] = 0.0
    for k in range(n_phys, n_phys + n_float):
        i = order[k]
        worst = 0.0
        for e in range(adj_offset[i], adj_offset[i + 1]):
            if adj_k[e] > 0.0 and ref_len[e] > 0.0:
                l = (x[i] - x[adj_other[e]]).norm()
                worst = ti.max(worst, ti.abs(l - ref_len[e]) / ref_len[e])
        ti.atomic_max(out[i % V], worst)
