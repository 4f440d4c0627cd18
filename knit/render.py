"""Taichi GGUI rendering: one window (shown, or headless with show_window=False).

Everything is drawn in ONE mesh call: the software Vulkan driver grows
memory by about 0.3 MB for every mesh call per frame. Normals are computed by
our kernels and passed in, so GGUI runs no normals kernel of its own.

The call is `Renderer.mesh`, not `scene.mesh`: Taichi 1.7.4's `scene.mesh`
packs the WHOLE vertex field into a fresh vertex buffer and copies the whole
index field to numpy on every call, whatever vertex_count and index_count
say; the yarn's fields are sized for its triangle budget (600,000), so a
frame paid for 600,000 vertices even when none of the yarn was drawn (draw
13 ms and show 23 ms against 2 and 8 for the same frame from small fields,
960x540 on lavapipe). `mesh` packs only the vertices drawn into a vertex
buffer kept between frames, keeps a host copy of the indices that changes
only when they do, and hands both to the scene's own (C++) mesh call.

Body faces under the garment (`hidden_body_faces`: inside the sweater, away
from its openings) come first in the buffers; the views that draw the whole
garment surface start their call after them (`surface_offset`), so lavapipe
neither shades them nor paints over them (40 % of the body's 37,537
triangles).

Views: `surface` draws the body and the garment's outer particle layer;
`both` draws the body, the inner layer (the fabric behind the loops) and the
yarn tubes; `yarn` draws the body and the yarn, and the inner layer only
where the level of detail leaves loops undrawn; `layers` draws the outer
layer coloured by the hybrid model's layer (LAYER_COLORS).
"""
from __future__ import annotations

import math

import numpy as np
import taichi as ti
from taichi.ui.utils import get_field_info

from knit.config import Render
from ti_kernels import render_buffers as rb

VIEWS = ("both", "surface", "yarn", "layers")

# Colours of the layers view, by knit.layers label: tight, floating, loose.
LAYER_COLORS = np.array([[0.20, 0.45, 0.85],     # tight: blue, held by the body
                         [0.95, 0.75, 0.20],     # floating: amber, near-rigid
                         [0.80, 0.22, 0.25]],    # loose: red, folds
                        np.float32)


def focal_px(height: int, fov_deg: float) -> float:
    """Pixels per unit of size over distance on screen: the image height over
    2 tan(fov / 2), fov vertical (GGUI's Camera.fov)."""
    return float(height) / (2.0 * math.tan(math.radians(fov_deg) / 2.0))


HIDDEN_REACH = 0.06    # m: a hidden body vertex has a garment vertex this near, outside it
HIDDEN_MARGIN = 0.08   # m: ... and that garment vertex this far from every opening


def hidden_body_faces(body_vertices: np.ndarray, body_faces: np.ndarray, garment) -> np.ndarray:
    """(Fb,) bool: the body's triangles that the garment (knit.garment.Garment,
    at rest on the body at rest) hides from every camera outside it.

    A body vertex is hidden when its nearest garment vertex is within
    HIDDEN_REACH, lies outside it (along that garment vertex's outward
    normal) and is at least HIDDEN_MARGIN from the garment's boundary (the
    neck, hem and cuffs: what shows through an opening, or as an opening
    slides along a limb, stays); a face is hidden when its three vertices
    are. The garment is a closed tube between its openings, so nothing
    hidden shows in a view that draws its whole surface (tested pixel for
    pixel over the motion clips)."""
    from scipy.spatial import cKDTree
    from knit.remesh import connectivity
    X = np.asarray(garment.vertices, np.float64)
    con = connectivity(garment.faces, len(X))
    rim = np.unique(con.edges[con.boundary])
    to_rim = cKDTree(X[rim]).query(X)[0] if len(rim) else np.full(len(X), np.inf)
    B = np.asarray(body_vertices, np.float64)
    d, near = cKDTree(X).query(B)
    outside = np.einsum("ij,ij->i", X[near] - B, np.asarray(garment.normals, np.float64)[near]) > 0.0
    hidden = (d < HIDDEN_REACH) & outside & (to_rim[near] >= HIDDEN_MARGIN)
    return hidden[np.asarray(body_faces, np.int64)].all(axis=1)


SEAM_MARGIN = 0.02     # m: body faces this near an open edge of its mesh are never culled


def cullable_body_faces(body_vertices: np.ndarray, body_faces: np.ndarray) -> np.ndarray:
    """(Fb,) bool: the body's triangles that back-face culling may leave out.
    The body is closed but for the open ends of its limb and neck tubes,
    buried in the torso; a crack along those seams could show a triangle
    facing away, so the faces with a vertex within SEAM_MARGIN of an open
    edge are always drawn (86 % of the default body's faces stay cullable).
    With the hidden faces and these left out, the picture changes only where
    the body pokes through the garment (tests/test_render.py)."""
    from scipy.spatial import cKDTree
    from knit.remesh import connectivity
    V = np.asarray(body_vertices, np.float64)
    con = connectivity(body_faces, len(V))
    rim = np.unique(con.edges[con.boundary])
    if not len(rim):
        return np.ones(len(body_faces), bool)
    near = cKDTree(V[rim]).query(V)[0] < SEAM_MARGIN
    return ~near[np.asarray(body_faces, np.int64)].any(axis=1)


class Renderer:
    """Draws the skinned body, the garment surface and (optionally) the yarn.

    Buffers: with yarn, the YarnGeometry's fields, whose leading slots
    (vertex_offset = Vb + Vg, index_offset = 3 (Fb + Fg)) hold body and
    surface; without, our own:
      verts   (Vb + Vg [+ yarn],) vec3 f32 m   body first, then garment, then yarn
      normals, colors (same,) vec3 f32
      indices (3 (Fb + Fg) [+ yarn],) i32     flat, absolute vertex ids
    Vg and Fg are the garment's capacity (the loop lattice's, with some
    headroom when the simulation remeshes, knit.sim.REMESH_HEADROOM): on an adaptive
    mesh (`set_mesh`) the first Vg' <= Vg slots hold its vertices and the
    faces past its Fg' <= Fg are degenerate placeholders. `hidden_body`
    (Fb,) bool: the body faces under the garment (hidden_body_faces), put
    first and skipped where the whole surface is drawn (surface_offset;
    `cull_hidden` False draws them). After `bind_body`, the body is skinned
    here and its faces turned away from the camera are left out of each
    call (`cull_back`; False draws them).
    """

    def __init__(self, cfg: Render, body_faces: np.ndarray, n_body: int,
                 garment_faces: np.ndarray, n_garment: int, garment_colors: np.ndarray,
                 size: tuple[int, int] | None = None, show_window: bool = False,
                 title: str = "knitsim", view: str = "surface", yarn=None,
                 face_capacity: int | None = None, hidden_body: np.ndarray | None = None):
        if view not in VIEWS:
            raise ValueError(f"view must be one of {VIEWS}")
        self.cfg, self.view, self.yarn = cfg, view, yarn
        self.size = size or (cfg.width, cfg.height)
        self.n_body, self.n_garment = n_body, n_garment      # garment: the slots' capacity
        self.garment_vertices = n_garment                    # the simulation mesh's vertices now
        self.garment_face_capacity = max(len(garment_faces), face_capacity or 0)
        hidden = np.zeros(len(body_faces), bool) if hidden_body is None else np.asarray(hidden_body, bool)
        self.body_faces = body_faces.astype(np.int32)[np.argsort(~hidden, kind="stable")]
        self.n_hidden_faces = int(hidden.sum())               # the first ones of body_faces
        self.cull_hidden = True
        self.cull_back = False          # bind_body turns it on (the body must be closed)
        self._skin_avatar = None        # bind_body: the avatar update_posed skins
        self.garment_faces = garment_faces.astype(np.int32) + n_body
        n = n_body + n_garment
        self.n_prefix_faces = len(self.body_faces) + self.garment_face_capacity
        if yarn is not None:
            if yarn.vertex_offset != n or yarn.index_offset != 3 * self.n_prefix_faces:
                raise ValueError("yarn geometry must reserve the body and surface slots")
            self.verts, self.normals = yarn.vertices, yarn.normals
            self.colors, self.indices = yarn.colors, yarn.indices
        else:
            self.verts = ti.Vector.field(3, ti.f32, shape=n)
            self.normals = ti.Vector.field(3, ti.f32, shape=n)
            self.colors = ti.Vector.field(3, ti.f32, shape=n)
            self.indices = ti.field(ti.i32, shape=3 * self.n_prefix_faces)
        self._prefix_idx = ti.field(ti.i32, shape=3 * self.n_prefix_faces)   # staging
        self._color_staging = ti.Vector.field(3, ti.f32, shape=n)
        self._version = self._index_version = 0       # bumped when the buffers change
        self._host_buffers()
        self.set_garment_colors(garment_colors)
        self.set_surface_faces(np.ones(len(garment_faces), bool))
        self.window = ti.ui.Window(title, self.size, show_window=show_window, vsync=show_window)
        self.canvas = self.window.get_canvas()
        self.scene = self.window.get_scene()
        self.camera = ti.ui.Camera()
        self.camera.position(*cfg.camera_position)
        self.camera.lookat(*cfg.camera_lookat)
        self.camera.up(0.0, 1.0, 0.0)
        self.camera.fov(cfg.fov)
        # px per (size / distance) on screen: the yarn's level of detail (knit.yarn)
        self.focal_px = focal_px(self.size[1], cfg.fov)

    def set_garment_colors(self, garment_colors: np.ndarray):
        """Per-vertex colours (Vg, 3) in [0, 1] of the garment surface (the body's stay)."""
        n = self.n_body + self.n_garment
        col = np.empty((n, 3), np.float32)
        col[:self.n_body] = self.cfg.body_color
        col[self.n_body:] = self.cfg.garment_color
        col[self.n_body:self.n_body + len(garment_colors)] = garment_colors
        self._color_staging.from_numpy(col)
        rb.copy_vectors(self._color_staging, n, self.colors)
        self.changed()

    def set_surface_faces(self, keep: np.ndarray):
        """Draw only the garment triangles where keep (F,) is true; the others
        become degenerate placeholders so the buffer layout stays fixed."""
        g = np.zeros((self.garment_face_capacity, 3), np.int32)
        g[:len(self.garment_faces)] = np.where(keep[:, None], self.garment_faces, 0)
        self._prefix_idx.from_numpy(np.concatenate([self.body_faces, g]).reshape(-1))
        rb.copy_ints(self._prefix_idx, 3 * self.n_prefix_faces, self.indices)
        self.changed(indices=True)

    def attach_yarn(self, yarn):
        """Move to another YarnGeometry's buffers (its leading slots reserved
        as at construction), the body's and surface's colours and faces
        carried over."""
        n = self.n_body + self.n_garment
        col = self.colors.to_numpy()[:n]
        self.yarn = yarn
        self.verts, self.normals, self.colors, self.indices = (yarn.vertices, yarn.normals,
                                                               yarn.colors, yarn.indices)
        full = self.colors.to_numpy()
        full[:n] = col
        self.colors.from_numpy(full)
        self._host_buffers()
        self.set_surface_faces(np.ones(len(self.garment_faces), bool))

    def _host_buffers(self):
        """What `mesh` hands to GGUI, sized for the fields: the vertex buffer in
        GGUI's layout (V, 12) f32 and a host copy of the indices (I,) i32."""
        self._vbo = np.zeros((self.verts.shape[0], 12), np.float32)
        self._idx = np.zeros(self.indices.shape[0], np.int32)
        self._vbo_key, self._vbo_rows = None, 0     # which buffers' version the rows hold
        self._idx_key, self._idx_rows = None, 0
        self._idx_culled = False                    # whether the copy's body faces are culled

    def changed(self, indices: bool = False):
        """Say that the buffers were written (colours, positions; with
        indices, the index buffer too), so the next `mesh` packs them again."""
        self._version += 1
        if indices:
            self._index_version += 1

    def set_mesh(self, faces: np.ndarray, n_vertices: int, garment_colors: np.ndarray):
        """Draw the garment surface from a new simulation mesh (a remesh): its
        faces (F',3) and vertex count within the lattice's capacity, colours (V',3)."""
        if n_vertices > self.n_garment or len(faces) > self.garment_face_capacity:
            raise ValueError("set_mesh: the mesh exceeds the renderer's garment capacity")
        self.garment_vertices = int(n_vertices)
        self.garment_faces = np.asarray(faces, np.int32) + self.n_body
        self.set_garment_colors(garment_colors)
        self.set_surface_faces(np.ones(len(faces), bool))

    @property
    def surface_index_count(self) -> int:
        """Indices of the body's and the current garment's triangles: the
        prefix without the placeholders past an adaptive mesh's faces."""
        return 3 * (len(self.body_faces) + len(self.garment_faces))

    @property
    def surface_offset(self) -> int:
        """Where a call that draws the whole garment surface starts in the
        index buffer: past the hidden body faces (none while `cull_hidden` is
        off, or in the yarn view, which leaves out the surface under drawn
        loops: the body shows through their gaps)."""
        whole = self.view in ("both", "surface", "layers")
        return 3 * self.n_hidden_faces if self.cull_hidden and whole else 0

    @property
    def surface_vertex_count(self) -> int:
        """Vertices of the body and of the current garment mesh."""
        return self.n_body + self.garment_vertices

    @property
    def surface_layer(self) -> int:
        """0: the inner particle layer (under the yarn), 1: the outer one: in the
        surface views, and in the yarn views while the level of detail draws no
        loop (all under a pixel wide), where the fabric's outer face is what
        shows (the inner one lets the body's shoulders speck through it)."""
        if self.view in ("surface", "layers"):
            return 1
        return 1 if self.yarn is not None and self.yarn._levels_set and self.yarn.n_draw == 0 else 0

    def bind_body(self, avatar):
        """Skin the body here from now on (`update_posed`): the avatar's rest
        mesh (the body's vertices, in its order) and binding as fields, and
        leave out the body triangles that face away from the camera
        (`cull_back`: the body is a closed surface wound outward)."""
        n, B = self.n_body, len(avatar.joint_rest)
        if len(avatar.mesh_v) != n:
            raise ValueError("bind_body: the avatar's mesh is not this renderer's body")
        self._skin_avatar = avatar
        self._rest = ti.Vector.field(3, ti.f32, shape=n)            # m, rest pose
        self._bones = ti.Vector.field(2, ti.i32, shape=n)           # the two bones of a vertex
        self._weights = ti.Vector.field(2, ti.f32, shape=n)         # their weights (sum 1)
        self._rot = ti.Matrix.field(3, 3, ti.f32, shape=B)          # skinning matrices: R
        self._trans = ti.Vector.field(3, ti.f32, shape=B)           # ... and t, m
        self._rest.from_numpy(np.asarray(avatar.mesh_v, np.float32))
        self._bones.from_numpy(np.asarray(avatar.skin_bones, np.int32))
        self._weights.from_numpy(np.asarray(avatar.skin_weights, np.float32))
        self._cullable = ti.field(ti.i32, shape=len(self.body_faces))   # 1: may be culled
        self._cullable.from_numpy(cullable_body_faces(avatar.mesh_v, self.body_faces)
                                  .astype(np.int32))
        self.cull_back = True

    def update_posed(self, pose, root, particles_x, camera_pos=None):
        """Fill the buffers: the body skinned here (bind_body) from the pose
        (15, 3) rad and root (3,) m (Avatar.skin's vertices to f32 rounding,
        without its numpy pass: 2 ms a frame on the default body), the garment
        surface and yarn from the particle field x (inner layer, then outer)."""
        if self._skin_avatar is None:
            raise RuntimeError("Renderer.update_posed: call bind_body(avatar) first")
        mats = self._skin_avatar.skinning_matrices(pose, root)
        self._rot.from_numpy(mats[:, :3, :3].astype(np.float32))
        self._trans.from_numpy(mats[:, :3, 3].astype(np.float32))
        rb.skin_positions(self._rest, self._bones, self._weights, self._rot, self._trans,
                          self.n_body, self.verts)
        Vg = self.garment_vertices
        rb.copy_positions(particles_x, self.surface_layer * Vg, Vg, self.n_body, self.verts)
        n = self.n_body + self.n_garment
        rb.clear_normals(n, self.normals)
        rb.accumulate_normals_range(self.verts, self.indices, self.surface_index_count // 3,
                                    self.normals)
        rb.normalize_normals(n, self.normals)
        self.changed()
        if self.yarn is not None:
            relevel = self.yarn._needs_relevel(camera_pos)
            self.yarn.update(particles_x, camera_pos=camera_pos, focal_px=self.focal_px)
            if relevel and self.view == "yarn":
                cov = self.yarn.covered_vertices()
                gf = self.garment_faces - self.n_body
                self.set_surface_faces(~cov[gf].all(axis=1))

    def lights(self, eye=None):
        """Background, camera and lights of a frame (before its mesh calls); the
        point light sits off `eye` (default the scene's camera position)."""
        self.canvas.set_background_color(tuple(self.cfg.background))
        self.scene.set_camera(self.camera)
        self.scene.ambient_light((0.35, 0.35, 0.38))
        cp = np.asarray(self.cfg.camera_position if eye is None else eye, np.float64)
        self.scene.point_light(pos=tuple(cp + np.array([1.5, 2.0, 0.5])), color=(0.8, 0.8, 0.8))

    def draw(self):
        """Draw one frame into the canvas, in one mesh call."""
        self.lights()
        off = self.surface_offset
        if self.yarn is not None and self.yarn.triangle_count > 0:
            self.mesh(self.yarn.index_count - off, index_offset=off, vertex_count=self.yarn.vertex_count)
        else:                                  # no tube: the used prefix alone
            self.mesh(self.surface_index_count - off, index_offset=off)
        self.canvas.scene(self.scene)

    def mesh(self, index_count: int, index_offset: int = 0, vertex_count: int | None = None,
             color=None, wireframe: bool = False):
        """One mesh call on these buffers: triangles index_offset/3 .. (index_offset
        + index_count)/3 of `indices` over the first vertex_count vertices
        (default: body and the current garment); per-vertex colours, or one `color`
        (r, g, b). Packs what changed since the last call (module docstring)."""
        nv = self.surface_vertex_count if vertex_count is None else int(vertex_count)
        ni = int(index_offset) + int(index_count)
        yv = (-1, -1) if self.yarn is None else (self.yarn.version, self.yarn.index_version)
        key = (self._version, yv[0])
        if key != self._vbo_key:
            self._vbo_key, self._vbo_rows = key, 0
        if nv > self._vbo_rows:
            rb.pack_vertices(self.verts, self.normals, self.colors, nv, self._vbo)
            self._vbo_rows = nv
        key = (self._index_version, yv[1])
        if key != self._idx_key or self._idx_culled != self.cull_back:
            self._idx_key, self._idx_rows = key, 0
        if ni > self._idx_rows:
            rb.ints_to_array(self.indices, ni, self._idx)
            self._idx_rows = ni
        f0, f1 = int(index_offset) // 3, min(ni // 3, len(self.body_faces))
        if self.cull_back and f1 > f0:         # this frame's back faces of the body
            eye = np.asarray(self.camera.curr_position, np.float32).reshape(3)
            rb.cull_back_faces(self.verts, self.indices, self._cullable, f0, f1, ti.Vector(eye),
                               self._idx)
        self._idx_culled = self.cull_back
        self.scene.scene.mesh(get_field_info(self._vbo[:nv]), color is None,
                              get_field_info(self._idx[:ni]),
                              tuple(color) if color is not None else (0.5, 0.5, 0.5),
                              True, int(index_count), int(index_offset), nv, 0, bool(wireframe))

    def capture(self) -> np.ndarray:
        """The drawn frame as (H, W, 3) uint8. Headless: call once per frame."""
        img = self.window.get_image_buffer_as_numpy()         # (W, H, 4) float, y up
        img = np.flip(np.transpose(img[:, :, :3], (1, 0, 2)), axis=0)
        return (np.clip(img, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)

    def close(self):
        self.window.destroy()
