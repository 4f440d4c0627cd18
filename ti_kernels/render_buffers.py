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
