"""Body collision of the particles against the moving round-cone proxy.

Once per frame, contact generation: each particle gets the tangent planes of
its nearest primitives at the frame's start and end (`select_contacts`).
Each substep, after the Verlet position update, the planes are lerped to the
substep's time and a particle closer than `margin` is projected back out
(position projection); its velocity relative to the body loses its
approaching normal part, and Coulomb friction reduces the tangential part
(|dv_t| <= mu |v_n|). Because every primitive is convex, its tangent
half-space contains it: the planes are conservative.
"""
import numpy as np
import taichi as ti

from ti_kernels.body_sdf import round_cone_eval, round_cone_sdf
from ti_kernels.springs import load3, store3


@ti.func
def closest_primitive(p, cap_a: ti.template(), cap_b: ti.template(),
                      cap_ra: ti.template(), cap_rb: ti.template(), n_caps):
    """(signed distance, index) of the nearest round cone."""
    best = 1e9
    best_k = 0
    for k in range(n_caps):
        d = round_cone_sdf(p, cap_a[k], cap_b[k], cap_ra[k], cap_rb[k])
        if d < best:
            best = d
            best_k = k
    return best, best_k


@ti.func
def contact_velocity(v, v_body, n, friction):
    """Remove approaching normal velocity; Coulomb friction on the tangential part."""
    vr = v - v_body
    vn = vr.dot(n)
    out = v
    if vn < 0.0:
        vt = vr - vn * n
        vt_len = vt.norm()
        scale = ti.max(0.0, 1.0 - friction * (-vn) / ti.max(vt_len, 1e-12))
        out = v_body + vt * scale
    return out


N_PLANES = 2       # contact planes per particle per frame


def bounding_balls(a0, b0, a1, b1, radius) -> np.ndarray:
    """(P, 4) float32: per round cone, a ball (centre m, radius m) holding it at
    the frame's start (a0, b0) and end (a1, b1): centred on the mean of the four
    endpoints, reaching the farthest one plus `radius` (P,), the larger of
    its two radii (a round cone lies within its end spheres' hull), padded by
    1 mm for float32 rounding."""
    ends = np.stack([a0, b0, a1, b1], axis=1).astype(np.float64)      # (P, 4, 3)
    centre = ends.mean(axis=1)
    reach = np.linalg.norm(ends - centre[:, None], axis=2).max(axis=1)
    r = reach + np.asarray(radius, np.float64) + 1e-3
    return np.concatenate([centre, r[:, None]], axis=1).astype(np.float32)


@ti.kernel
def select_contacts(x: ti.template(), v: ti.template(), n: ti.i32, a0: ti.template(),
                    b0: ti.template(), a1: ti.template(), b1: ti.template(),
                    ra: ti.template(), rb: ti.template(), move_r: ti.template(),
                    move_t: ti.template(), bound: ti.template(), n_caps: ti.i32,
                    margin: ti.f32, frame_dt: ti.f32,
                    # outputs
                    plane0: ti.template(), plane1: ti.template(), plane_v: ti.template()):
    """Contact generation, once per frame (as PBD generates its collision
    constraints once per step, Mueller et al. 2007): for the particle's
    N_PLANES nearest primitives (nearest at the frame's start or end), the
    tangent plane (n, c), n.p = c, at the primitive's point nearest the
    particle at the frame start (a0, b0), and the same plane carried by the
    bone's rigid move over the frame (move_r, move_t) to the frame's end, and
    the body's velocity there (the motion of that material point, so a limb
    spinning or sliding along its own axis still drags the garment by
    friction). Each primitive is convex, so the half-space n.p >= c holds the
    primitive at both ends: keeping a particle outside it keeps it outside
    the body. Carrying the plane, not recomputing it at the frame's end, is
    the swept (continuous) part: a limb that moves past a particle within
    one frame pushes it along on the side it started, where a plane taken at
    the end, tangent to the moved limb at the point nearest the particle's
    old position, faces the other way and lets the limb tunnel through.
    A primitive the particle cannot reach this frame (further than margin +
    its endpoints' displacement + three times the particle's speed times the
    frame + 5 mm) gets no plane (n = 0, c = -1e9).

    bound[k] = (centre, radius) of a ball holding primitive k at the frame's
    start and end (`bounding_balls`): the distance to the ball's surface is a
    lower bound of both distances, so a primitive whose bound is beyond the
    N_PLANES-th best found so far (plus 10 um, far above the rounding) cannot
    enter the list and is skipped before its two distances are evaluated: the
    planes are bit for bit those of the full search (tested), at about a
    quarter of its cost on the default mannequin."""
    for i in range(n):
        p = x[i]
        best_d = ti.Vector([1e9] * N_PLANES)
        best_k = ti.Vector([-1] * N_PLANES)
        for k in range(n_caps):
            ball = bound[k]
            if (p - ti.Vector([ball[0], ball[1], ball[2]])).norm() - ball[3] \
                    <= best_d[N_PLANES - 1] + 1e-5:
                cd = ti.min(round_cone_sdf(p, a0[k], b0[k], ra[k], rb[k]),
                            round_cone_sdf(p, a1[k], b1[k], ra[k], rb[k]))
                ck = k
                for c in ti.static(range(N_PLANES)):
                    if cd < best_d[c]:
                        td, tk = best_d[c], best_k[c]
                        best_d[c], best_k[c] = cd, ck
                        cd, ck = td, tk
        reach = margin + 3.0 * v[i].norm() * frame_dt + 0.005
        for c in ti.static(range(N_PLANES)):
            k = best_k[c]
            p0 = ti.Vector([0.0, 0.0, 0.0, -1e9])
            p1 = ti.Vector([0.0, 0.0, 0.0, -1e9])
            vel = ti.Vector([0.0, 0.0, 0.0])
            if k >= 0:
                move = ti.max((a1[k] - a0[k]).norm(), (b1[k] - b0[k]).norm())
                if best_d[c] <= reach + move:
                    e0 = round_cone_eval(p, a0[k], b0[k], ra[k], rb[k])
                    n0 = ti.Vector([e0[1], e0[2], e0[3]])
                    p0 = ti.Vector([n0[0], n0[1], n0[2], n0.dot(p) - e0[0]])
                    # the contact point and the tangent plane there, carried by the
                    # bone's rigid move to the frame's end (swept: see the docstring)
                    q0 = p - e0[0] * n0
                    q1 = move_r[k] @ q0 + move_t[k]
                    n1 = move_r[k] @ n0
                    p1 = ti.Vector([n1[0], n1[1], n1[2], n1.dot(q1)])
                    vel = (q1 - q0) / frame_dt
            plane0[i, c] = p0
            plane1[i, c] = p1
            plane_v[i, c] = vel


@ti.func
def collide_particle(i, alpha, x, v, v_pred, plane0: ti.template(), plane1: ti.template(),
                     plane_v: ti.template(), margin, friction):
    """Keep particle i `margin` outside its contact planes, lerped to substep
    fraction alpha of the frame (bone motion interpolated across substeps):
    position projection, then the velocity relative to the body loses its
    approaching normal part and Coulomb friction acts on the tangential part.

    A plane clearly out of reach is skipped before its normalisation (a sqrt and
    a division, most of the cost): the normals are unit at the frame's start and
    end, so the lerped normal is at most unit long and the unnormalised distance
    s = n.x - c (lerped between the two ends' values, linear in alpha) is below
    the true distance d wherever s > 0. Where s > 1.01 margin + 10 um (far above
    the rounding of d) the plane cannot touch the particle; every other plane goes
    through the full test, so results are bit for bit those without the skip.
    s is computed from the ends' planes, not from the lerped q, so that the
    compiler (fast math) cannot share terms with d and change its rounding."""
    gap = 1.01 * margin + 1e-5
    for c in ti.static(range(N_PLANES)):
        q0 = plane0[i, c]
        if q0[3] > -1e8:                                   # a plane this frame
            q1 = plane1[i, c]
            xi = load3(x, i)
            s0 = q0[0] * xi[0] + q0[1] * xi[1] + q0[2] * xi[2] - q0[3]
            s1 = q1[0] * xi[0] + q1[1] * xi[1] + q1[2] * xi[2] - q1[3]
            if s0 + alpha * (s1 - s0) <= gap:              # else: out of reach
                q = q0 + alpha * (plane1[i, c] - q0)
                nrm = ti.Vector([q[0], q[1], q[2]])
                inv = 1.0 / ti.max(nrm.norm(), 1e-12)      # a lerped normal is short
                nrm *= inv
                d = nrm.dot(load3(x, i)) - q[3] * inv
                if d < margin:
                    store3(x, i, load3(x, i) + (margin - d) * nrm)
                    v[i] = contact_velocity(v[i], plane_v[i, c], nrm, friction)
                    store3(v_pred, i, contact_velocity(load3(v_pred, i), plane_v[i, c], nrm,
                                                       friction))


@ti.kernel
def max_penetration(x: ti.template(), n: ti.i32, cap_a: ti.template(), cap_b: ti.template(),
                    cap_ra: ti.template(), cap_rb: ti.template(), n_caps: ti.i32) -> ti.f32:
    """Deepest particle inside the body, m (0 if none)."""
    deepest = 0.0
    for i in range(n):
        d, k = closest_primitive(x[i], cap_a, cap_b, cap_ra, cap_rb, n_caps)
        ti.atomic_max(deepest, -d)
    return deepest
