"""Compiled twins of the numpy that embeds points in an adaptive mesh at a
remesh (knit.remesh.locate's candidate scan, knit.adaptive.layer_points and
the face-frame offsets of knit.adaptive.embed_layer_points; issue 5, part 4).

The yarn re-embeds every bonding point at every remesh (the default sweater:
359,376 points); in numpy that was most of the live window's remesh pause.
These kernels take numpy arrays (taichi ndarrays) of any length and compute
in float64 with the numpy code's formulas, so they return the same faces
and points up to rounding. Where a point lies on an edge shared by two faces
(a tie), rounding may pick the other face; both contain the point.

Shapes and units: material points u (P,2) m; triangles in material space
tri_u (F,3,2) m; particles x2 (2V,3) m (inner layer then outer); faces as
vertex ids tri (P,3); barycentrics (P,3); thickness fraction g (P,).
"""
import numpy as np
import taichi as ti

f64vec2 = ti.types.vector(2, ti.f64)
f64vec3 = ti.types.vector(3, ti.f64)

MISS_SCORE = -1e-12     # knit.remesh.locate: a point with a lower best score is in no face


@ti.func
def wedge(a, b):
    """a x b of 2-D vectors (the z of the cross product)."""
    return a[0] * b[1] - a[1] * b[0]


@ti.func
def barycentric2(p, a, b, c):
    """Barycentric coordinates of p in triangle (a, b, c), as knit.remesh.barycentric."""
    d1, d2, dp = b - a, c - a, p - a
    det = wedge(d1, d2)
    if det == 0.0:
        det = 1e-300
    l1 = wedge(dp, d2) / det
    l2 = wedge(d1, dp) / det
    return f64vec3(1.0 - l1 - l2, l1, l2)


@ti.kernel
def scan_cells(u: ti.types.ndarray(dtype=ti.f64, ndim=2),
               tri_u: ti.types.ndarray(dtype=ti.f64, ndim=3),
               start: ti.types.ndarray(dtype=ti.i64, ndim=1),
               bin_face: ti.types.ndarray(dtype=ti.i64, ndim=1),
               org: f64vec2, cell: ti.f64, dims_x: ti.i64, dims_y: ti.i64,
               # outputs
               face: ti.types.ndarray(dtype=ti.i64, ndim=1),
               bary: ti.types.ndarray(dtype=ti.f64, ndim=2)):
    """Per point, the face of its grid cell (knit.remesh.FaceGrid) whose least
    barycentric is largest, the first in the cell's order on a tie; face -1
    where that least barycentric is below MISS_SCORE (no face of the cell holds
    the point), else the barycentrics clamped at 0."""
    for i in range(u.shape[0]):
        p = f64vec2(u[i, 0], u[i, 1])
        cx = ti.min(ti.max(ti.cast(ti.floor((p[0] - org[0]) / cell), ti.i64), 0), dims_x - 1)
        cy = ti.min(ti.max(ti.cast(ti.floor((p[1] - org[1]) / cell), ti.i64), 0), dims_y - 1)
        c = cy * dims_x + cx
        best = ti.f64(-1e300)
        best_face = ti.i64(-1)
        best_w = f64vec3(0.0, 0.0, 0.0)
        for k in range(ti.cast(start[c], ti.i32), ti.cast(start[c + 1], ti.i32)):
            f = bin_face[k]
            w = barycentric2(p, f64vec2(tri_u[f, 0, 0], tri_u[f, 0, 1]),
                             f64vec2(tri_u[f, 1, 0], tri_u[f, 1, 1]),
                             f64vec2(tri_u[f, 2, 0], tri_u[f, 2, 1]))
            score = ti.min(w[0], w[1], w[2])
            if score > best:
                best, best_face, best_w = score, f, w
        face[i] = -1
        if best >= MISS_SCORE:
            face[i] = best_face
            for k in ti.static(range(3)):
                bary[i, k] = ti.max(best_w[k], 0.0)


@ti.func
def face_points(x2: ti.template(), V, i, tri: ti.template(), g: ti.template()):
    """The corners of point i's face at its thickness g: (1-g) inner + g outer."""
    q = ti.Matrix.zero(ti.f64, 3, 3)
    for c in ti.static(range(3)):
        a = tri[i, c]
        for d in ti.static(range(3)):
            q[c, d] = (1.0 - g[i]) * x2[a, d] + g[i] * x2[V + a, d]
    return q


@ti.func
def face_frame(q):
    """Columns (e1, e2, n) of the face q (rows its corners), as
    knit.adaptive._frames_of and the bonding kernel."""
    r0 = f64vec3(q[0, 0], q[0, 1], q[0, 2])
    e1 = f64vec3(q[1, 0], q[1, 1], q[1, 2]) - r0
    n = e1.cross(f64vec3(q[2, 0], q[2, 1], q[2, 2]) - r0)
    e1 = e1 / ti.max(e1.norm(), 1e-300)
    n = n / ti.max(n.norm(), 1e-300)
    e2 = n.cross(e1)
    return ti.Matrix.cols([e1, e2, n])


@ti.func
def on_face(q, bary: ti.template(), i):
    p = f64vec3(0.0, 0.0, 0.0)
    for c in ti.static(range(3)):
        p += bary[i, c] * f64vec3(q[c, 0], q[c, 1], q[c, 2])
    return p


@ti.kernel
def face_frame_map(x2: ti.types.ndarray(dtype=ti.f64, ndim=2), V: ti.i64,
                   tri: ti.types.ndarray(dtype=ti.i64, ndim=2),
                   bary: ti.types.ndarray(dtype=ti.f64, ndim=2),
                   g: ti.types.ndarray(dtype=ti.f64, ndim=1),
                   given: ti.types.ndarray(dtype=ti.f64, ndim=2), inverse: ti.template(),
                   # outputs
                   out: ti.types.ndarray(dtype=ti.f64, ndim=2)):
    """Per point, its spot on its face at thickness g, p0, and the face frame
    F: out = p0 + F given (given the offsets: the points,
    knit.adaptive.layer_points), or with `inverse` out = F^T (given - p0)
    (given the points: the offsets that reach them; F is orthonormal)."""
    for i in range(tri.shape[0]):
        q = face_points(x2, V, i, tri, g)
        v = f64vec3(given[i, 0], given[i, 1], given[i, 2])
        r = f64vec3(0.0, 0.0, 0.0)
        if ti.static(inverse):
            r = face_frame(q).transpose() @ (v - on_face(q, bary, i))
        else:
            r = on_face(q, bary, i) + face_frame(q) @ v
        for d in ti.static(range(3)):
            out[i, d] = r[d]


def scan_grid(grid, pts):
    """knit.remesh.scan_grid compiled: grid a knit.remesh.FaceGrid, pts (P,2) m.
    Returns face (P,) int64 (-1: in no face of its cell) and bary (P,3)."""
    P = len(pts)
    face = np.full(P, -1, np.int64)
    bary = np.zeros((P, 3))
    if P and len(grid.bin_face):
        scan_cells(_f64(pts), _f64(grid.tri), _i64(grid.start), _i64(grid.bin_face),
                   f64vec2(float(grid.org[0]), float(grid.org[1])), float(grid.cell),
                   int(grid.dims[0]), int(grid.dims[1]), face, bary)
    return face, bary


def points_of(x2, V: int, tri, bary, g, offset):
    """knit.adaptive.layer_points compiled (with the offsets): (P,3) m."""
    return _face_frame_map(x2, V, tri, bary, g, offset, False)


def offsets_of(x2, V: int, tri, bary, g, points):
    """The face-frame offsets (P,3) m that make points_of return `points`."""
    return _face_frame_map(x2, V, tri, bary, g, points, True)


def _face_frame_map(x2, V, tri, bary, g, given, inverse: bool):
    out = np.zeros((len(tri), 3))
    if len(tri):
        face_frame_map(_f64(x2), int(V), _i64(tri), _f64(bary), _f64(g), _f64(given), inverse, out)
    return out


def _f64(a):
    return np.ascontiguousarray(a, np.float64)


def _i64(a):
    return np.ascontiguousarray(a, np.int64)
