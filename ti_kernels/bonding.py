"""Bonding points from the particles, every frame (paper: BP formula; DESIGN.md part 3).

On the remeshed triangle mesh a bonding point is barycentric within its
triangle times linear across the two particle layers,
    BP = sum_c bary_c ((1 - g) x[tri_c] + g x[V + tri_c]),
and on a regular cell of 8 particles the paper's trilinear form
    BP = sum_mnl w_mnl(a, b, g) p[i+m, j+n, k+l].
Both weight sets sum to one, so a bonding point follows any affine motion
of its particles exactly. On an adaptive mesh (knit.adaptive) a point also
carries an offset o in its face's frame (e1 along corner 0 -> 1, e2 in the
face normal to it, n the normal; the face taken at the point's thickness g),
    BP += o_0 e1 + o_1 e2 + o_2 n,
set at each remesh so that no point moves; zero on the loop lattice.
"""
import taichi as ti


@ti.func
def barycentric_layer_point(x: ti.template(), tri, bary, g, V):
    """sum_c bary_c ((1-g) x[tri_c] + g x[V + tri_c]); tri ivec3, bary vec3, g scalar."""
    p = ti.Vector([0.0, 0.0, 0.0])
    for c in ti.static(range(3)):
        p += bary[c] * ((1.0 - g) * x[tri[c]] + g * x[V + tri[c]])
    return p


@ti.func
def layer_direction(x: ti.template(), tri, bary, V):
    """Unit inner -> outer direction at a bonding point (the local surface normal)."""
    n = ti.Vector([0.0, 0.0, 0.0])
    for c in ti.static(range(3)):
        n += bary[c] * (x[V + tri[c]] - x[tri[c]])
    return n.normalized(1e-12)


@ti.func
def face_frame_offset(x: ti.template(), tri, g, V, o):
    """o (vec3, m) in the frame of the face tri taken at thickness g."""
    q0 = (1.0 - g) * x[tri[0]] + g * x[V + tri[0]]
    q1 = (1.0 - g) * x[tri[1]] + g * x[V + tri[1]]
    q2 = (1.0 - g) * x[tri[2]] + g * x[V + tri[2]]
    e1 = q1 - q0
    n = e1.cross(q2 - q0).normalized(1e-20)
    e1 = e1.normalized(1e-20)
    return o[0] * e1 + o[1] * n.cross(e1) + o[2] * n


@ti.func
def trilinear_point(p: ti.template(), cell, abg):
    """sum_mnl w_mnl(a,b,g) p[cell[m,n,l]]: cell an 8-vector of particle ids
    ordered m*4 + n*2 + l; abg = (a, b, g)."""
    q = ti.Vector([0.0, 0.0, 0.0])
    for m, n, l in ti.static(ti.ndrange(2, 2, 2)):
        w = (abg[0] if m else 1.0 - abg[0]) * (abg[1] if n else 1.0 - abg[1]) * \
            (abg[2] if l else 1.0 - abg[2])
        q += w * p[cell[m * 4 + n * 2 + l]]
    return q


@ti.kernel
def compute_bonding_points(x: ti.template(), bp_tri: ti.template(), bp_bary: ti.template(),
                           bp_g: ti.template(), bp_off: ti.template(), n_bp: ti.i32,
                           n_vertices: ti.i32,
                           # outputs
                           bp: ti.template()):
    """bp[i] for i < n_bp from the particles x (2V,) vec3 m and the offsets
    bp_off (vec3 m, face frame); see the module docstring."""
    for i in range(n_bp):
        p = barycentric_layer_point(x, bp_tri[i], bp_bary[i], bp_g[i], n_vertices)
        o = bp_off[i]
        if o.norm_sqr() > 0.0:          # the lattice's points have none: its result unchanged
            p += face_frame_offset(x, bp_tri[i], bp_g[i], n_vertices, o)
        bp[i] = p


@ti.kernel
def compute_trilinear_points(p: ti.template(), bp_cell: ti.template(), bp_abg: ti.template(),
                             n_bp: ti.i32,
                             # outputs
                             bp: ti.template()):
    """Regular-cell form: bp[i] = trilinear_point(p, bp_cell[i], bp_abg[i])."""
    for i in range(n_bp):
        bp[i] = trilinear_point(p, bp_cell[i], bp_abg[i])
