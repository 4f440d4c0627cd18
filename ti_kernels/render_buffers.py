"""Kernels that fill the render buffers. Rendering only reads the simulation."""
import taichi as ti


@ti.kernel
def copy_positions(src: ti.template(), src_offset: ti.i32, n: ti.i32, dst_offset: ti.i32,
                   # outputs
                   dst: ti.template()):
    """dst[dst_offset + i] = src[src_offset + i] for i < n."""
    for i in range(n):
        dst[dst_offset + i] = src[src_offset + i]


@ti.kernel
def clear_normals(n: ti.i32,
                  # outputs
                  normals: ti.template()):
    for i in range(n):
        normals[i] = ti.Vector([0.0, 0.0, 0.0])


@ti.kernel
def normalize_normals(n: ti.i32,
                      # outputs
                      normals: ti.template()):
    for i in range(n):
        normals[i] = normals[i].normalized(1e-12)


@ti.kernel
def copy_ints(src: ti.template(), n: ti.i32,
              # outputs
              dst: ti.template()):
    """dst[i] = src[i] for i < n (the static prefix of a shared index buffer)."""
    for i in range(n):
        dst[i] = src[i]


@ti.kernel
def copy_vectors(src: ti.template(), n: ti.i32,
                 # outputs
                 dst: ti.template()):
    for i in range(n):
        dst[i] = src[i]


@ti.kernel
def accumulate_normals_range(verts: ti.template(), indices: ti.template(), n_faces: ti.i32,
                             # outputs
                             normals: ti.template()):
    """Area-weighted face normals of the first n_faces triangles added to their
    corners (atomics: render only); degenerate (0, 0, 0) placeholders add nothing."""
    for f in range(n_faces):
        i, j, k = indices[3 * f], indices[3 * f + 1], indices[3 * f + 2]
        fn = (verts[j] - verts[i]).cross(verts[k] - verts[i])
        normals[i] += fn
        normals[j] += fn
        normals[k] += fn


@ti.kernel
def pack_vertices(verts: ti.template(), normals: ti.template(), colors: ti.template(), n: ti.i32,
                  # outputs
                  vbo: ti.types.ndarray(dtype=ti.f32, ndim=2)):
    """GGUI's vertex layout (n, 12) f32 for the first n vertices: position
    0:3 (m), normal 3:6, texture coordinates 6:8 (unused, 0), colour 8:11,
    alpha 11 (1): what `scene.mesh` builds from the whole field every call,
    here only for the vertices drawn (knit.render.Renderer.mesh)."""
    for i in range(n):
        p, q, c = verts[i], normals[i], colors[i]
        for a in ti.static(range(3)):
            vbo[i, a] = p[a]
            vbo[i, 3 + a] = q[a]
            vbo[i, 8 + a] = c[a]
        vbo[i, 6] = 0.0
        vbo[i, 7] = 0.0
        vbo[i, 11] = 1.0


@ti.kernel
def ints_to_array(src: ti.template(), n: ti.i32,
                  # outputs
                  dst: ti.types.ndarray(dtype=ti.i32, ndim=1)):
    """dst[i] = src[i] for i < n (the index buffer's host copy)."""
    for i in range(n):
        dst[i] = src[i]


@ti.kernel
def skin_positions(rest: ti.template(), bones: ti.template(), weights: ti.template(),
                   rot: ti.template(), trans: ti.template(), n: ti.i32,
                   # outputs
                   dst: ti.template()):
    """Linear blend skinning (knit.avatar.Avatar.skin) of the first n rest
    vertices (m) into dst[:n]: dst_i = sum over the vertex's two bones b of
    w_ib (R_b rest_i + t_b), (R_b, t_b) bone b's skinning matrix."""
    for i in range(n):
        p = rest[i]
        out = ti.Vector([0.0, 0.0, 0.0])
        for c in ti.static(range(2)):
            b = bones[i][c]
            out += weights[i][c] * (rot[b] @ p + trans[b])
        dst[i] = out


@ti.kernel
def cull_back_faces(verts: ti.template(), indices: ti.template(), cullable: ti.template(),
                    f0: ti.i32, f1: ti.i32, eye: ti.types.vector(3, ti.f32),
                    # outputs
                    dst: ti.types.ndarray(dtype=ti.i32, ndim=1)):
    """dst = indices for the triangles f0 <= f < f1 that face the eye (their
    winding's normal toward it) or are not `cullable`, (0, 0, 0) placeholders
    for the others: on a closed, outward-wound surface seen from outside, a
    triangle facing away is always behind one that faces the eye, so leaving
    it out changes no pixel (knit.render.cullable_body_faces: where not)."""
    for f in range(f0, f1):
        i, j, k = indices[3 * f], indices[3 * f + 1], indices[3 * f + 2]
        fn = (verts[j] - verts[i]).cross(verts[k] - verts[i])
        front = cullable[f] == 0 or fn.dot(eye - verts[i]) > 0.0
        dst[3 * f] = ti.select(front, i, 0)
        dst[3 * f + 1] = ti.select(front, j, 0)
        dst[3 * f + 2] = ti.select(front, k, 0)
