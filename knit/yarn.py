"""Yarn geometry each frame: bonding points -> splines -> tubes, in Taichi fields
ready for ONE `scene.mesh` call; and the yarn centrelines for export.

    yg = YarnGeometry(garment, chart, scene.gauge, budget_triangles=600_000)
    yg.update(sim.model.x, camera_pos=(0.0, 1.25, 2.6), focal_px=742.0)   # every frame
    scene.mesh(yg.vertices, indices=yg.indices, normals=yg.normals,
               per_vertex_color=yg.colors, vertex_count=yg.vertex_count,
               index_count=yg.index_count, two_sided=True)

Level of detail. A loop is drawn at one level (sides, samples per spline
segment) of LEVELS, from (3 sides, 1 sample) to (8 sides, 4 samples); it
costs 2 * sides * samples * segments triangles (a knit loop has 16 spline
segments: 96 triangles at the coarsest level, 512 at the finest). With a
camera, the candidates are the loops facing it (surface normal toward the
camera), nearest first; without one, every loop in knitting order. Given
the camera's focal length in pixels too (`focal_px`, the Renderer's), a
loop's tube diameter on screen, d = yarn_diameter * focal_px / distance,
caps its level (`finest_levels`): a yarn under MIN_YARN_PX wide is not
drawn (sub-pixel tubes only alias, see README), and a loop gets no level
finer than the first whose polygon of `sides` stays within
MAX_POLYGON_ERROR_PX of the circle (r (1 - cos(pi / sides)), r = d / 2). The
budget first gives the coarsest level to as many candidates as it holds,
nearest first (loops left out are not drawn: shade the garment surface
there, see `covered_vertices`); what is left then upgrades the nearest loops
one level at a time, so sides and samples fall off with distance. Levels are
chosen again when the camera moves more than `relevel_distance` (m) or every
`relevel_frames` frames, never in between: only then do the index and
colour buffers change; every frame rewrites positions and normals.
"""
from __future__ import annotations

import numpy as np
import taichi as ti

from knit.loops import LoopPlacement, place_loops
from knit.stitches import Stitch
from ti_kernels import tubes as tk
from ti_kernels.bonding import compute_bonding_points

LEVELS = ((3, 1), (3, 2), (4, 2), (6, 3), (8, 4))     # (sides, samples per segment), coarse -> fine
MIN_YARN_PX = 1.0            # px, the narrowest tube drawn (on screen, at the loop's distance)
MAX_POLYGON_ERROR_PX = 0.25  # px, how far a tube's polygon may fall inside its circle


def finest_levels(diameter_px: np.ndarray) -> np.ndarray:
    """(L,) int: the finest level index each loop needs for its tube diameter
    on screen (px), -1 where it is under MIN_YARN_PX. Level l > 0 is needed
    only once the sides of level l - 1 leave more than MAX_POLYGON_ERROR_PX
    between polygon and circle: r (1 - cos(pi / sides)) > error, r = d / 2."""
    d = np.asarray(diameter_px, np.float64)
    out = np.where(d >= MIN_YARN_PX, 0, -1).astype(np.int64)
    for lv in range(1, len(LEVELS)):
        sides = LEVELS[lv - 1][0]
        gap = 0.5 * d * (1.0 - np.cos(np.pi / sides))
        out = np.where((out == lv - 1) & (gap > MAX_POLYGON_ERROR_PX), lv, out)
    return out

STITCH_COLORS = {Stitch.KNIT: (0.80, 0.22, 0.25), Stitch.PURL: (0.25, 0.45, 0.80),
                 Stitch.TUCK: (0.95, 0.70, 0.20), Stitch.MISS: (0.30, 0.70, 0.35),
                 Stitch.CABLE: (0.65, 0.35, 0.75)}


def _ifield(n):
    return ti.field(ti.i32, shape=max(int(n), 1))


def _vfield(n):
    return ti.Vector.field(3, ti.f32, shape=max(int(n), 1))


class YarnGeometry:
    """Tube mesh of the yarns of a garment knitted from a chart.

    Fields (allocated once; V0 = vertex_offset, I0 = index_offset, Vcap =
    the budget, an upper bound of the vertices it can take):
      vertices (V0 + Vcap,) vec3 f32 m     tube vertices from V0 on
      normals  (V0 + Vcap,) vec3 f32       unit, outward
      colors   (V0 + Vcap,) vec3 f32       linear RGB in [0,1]
      indices  (I0 + 3 budget,) i32        flat triangle list, absolute vertex ids
      bp       (B + 3Y,) vec3 f32 m        bonding points, padded per yarn (`padded_layout`)
      bp_tri (B + 3Y,) ivec3, bp_bary (B + 3Y,) vec3 f32, bp_g (B + 3Y,) f32   their weights
      bp_off (B + 3Y,) vec3 f32 m          offset in the face frame (zero on the loop
                                           lattice; set by `remesh`, knit.adaptive)
      loop_p0, loop_nseg, loop_next, loop_npts (L,) i32   first padded point,
                                           spline segments, next loop's first point, points
      loop_phi (L,) f32 rad                twist spread along each loop (see build_tubes)
      loop_color (L,) vec3 f32             colour of each loop's tube
      draw_loop, draw_sides, draw_samples, draw_vbase, draw_ibase, draw_vcount (L,) i32
                                           the drawn loops and their level, buffer offsets
    vertex_count, index_count: how much of the buffers to draw (prefixes,
    including the reserved V0 / I0 slots, which the caller may fill with the
    body and the garment surface so that everything is one mesh call).
    """

    def __init__(self, garment, chart, gauge, budget_triangles: int = 600_000, *,
                 tension: float | None = None, color_by: str = "yarn",
                 base_color=(0.70, 0.18, 0.22), vertex_offset: int = 0, index_offset: int = 0,
                 relevel_distance: float = 0.05, relevel_frames: int = 30,
                 placement: LoopPlacement | None = None):
        self.garment, self.chart, self.gauge = garment, chart, gauge
        self.placement = pl = placement or place_loops(garment, chart, gauge)
        self.radius = 0.5 * float(gauge.yarn_diameter)
        self.tension = float(pl.shape.tension if tension is None else tension)
        self.budget = int(budget_triangles)
        self.vertex_offset, self.index_offset = int(vertex_offset), int(index_offset)
        self.relevel_distance, self.relevel_frames = relevel_distance, relevel_frames
        self.n_vertices = pl.n_vertices
        self.n_loops = pl.loop_count
        self._static_fields(pl)
        vcap = max(1, min(self.budget, self._max_vertices()))
        self.vertices = _vfield(self.vertex_offset + vcap)
        self.normals = _vfield(self.vertex_offset + vcap)
        self.colors = _vfield(self.vertex_offset + vcap)
        self.indices = _ifield(self.index_offset + 3 * max(self.budget, 1))
        self.draw_loop, self.draw_sides, self.draw_samples = (_ifield(self.n_loops) for _ in range(3))
        self.draw_vbase, self.draw_ibase, self.draw_vcount = (_ifield(self.n_loops) for _ in range(3))
        self.loop_phi = ti.field(ti.f32, shape=max(self.n_loops, 1))   # rad, twist per loop (see build_tubes)
        self.loop_color = _vfield(self.n_loops)
        self.loop_color.from_numpy(self._loop_colors(color_by, base_color))
        self.cs = ti.Vector.field(2, ti.f32, shape=(9, 8))
        self.cs.from_numpy(tk.side_table(8))
        self._centre, self._normal = _vfield(self.n_loops), _vfield(self.n_loops)
        self.n_draw = 0
        self.level_of_loop = -np.ones(self.n_loops, np.int8)
        self._camera, self._frames_since, self._fresh, self._levels_set = None, 0, True, False
        self._x = None
        self._points_stale = False
        self.vertex_count = self.vertex_offset
        self.index_count = self.index_offset
        self.version = self.index_version = 0    # bumped when the tubes / the indices are rewritten

    # ---------------------------------------------------------------- setup
    def _static_fields(self, pl: LoopPlacement):
        """Upload the placement, padded per yarn (see `padded_layout`)."""
        src, loop_p0, loop_next, self.real_slots = padded_layout(pl)
        self.n_bp = len(src)
        self.bp = _vfield(self.n_bp)
        self.bp_tri = ti.Vector.field(3, ti.i32, shape=self.n_bp)
        self.bp_bary = _vfield(self.n_bp)
        self.bp_g = ti.field(ti.f32, shape=self.n_bp)
        self.bp_off = _vfield(self.n_bp)                   # zero until a remesh
        self._src = src
        self._material = None                              # (chart, u) once remeshed
        self._embedding = None                             # (tri, bary, offset) unpadded, once remeshed
        self.bp_tri.from_numpy(pl.bp_tri[src].astype(np.int32))
        self.bp_bary.from_numpy(pl.bp_bary[src].astype(np.float32))
        self.bp_g.from_numpy(pl.bp_g[src].astype(np.float32))
        L = pl.loop_count
        self.loop_seg = self._segments(pl)                             # (L,) spline segments per loop
        self.loop_p0, self.loop_nseg, self.loop_next, self.loop_npts = (_ifield(L) for _ in range(4))
        self.loop_p0.from_numpy(loop_p0.astype(np.int32))
        self.loop_nseg.from_numpy(self.loop_seg.astype(np.int32))
        self.loop_next.from_numpy(loop_next.astype(np.int32))
        self.loop_npts.from_numpy(np.diff(pl.loop_start).astype(np.int32))

    @staticmethod
    def _segments(pl: LoopPlacement) -> np.ndarray:
        nseg = np.diff(pl.loop_start).astype(np.int64)
        last = pl.yarn_loop_start[1:] - 1                     # last loop of each yarn
        open_last = last[~pl.yarn_closed & (np.diff(pl.yarn_loop_start) > 0)]
        nseg[open_last] -= 1
        return nseg

    def _max_vertices(self) -> int:
        sides, samples = LEVELS[-1]
        return int(((self.loop_seg * samples + 1) * sides).sum())

    def _loop_colors(self, color_by: str, base) -> np.ndarray:
        pl = self.placement
        base = np.asarray(base, np.float32)
        if color_by == "stitch":
            return np.array([STITCH_COLORS[Stitch(s)] for s in pl.loop_stitch], np.float32)
        if color_by == "yarn":                   # alternate courses a little lighter / darker
            shade = np.where(pl.loop_course % 2 == 0, 1.0, 0.82).astype(np.float32)
            return np.clip(base[None, :] * shade[:, None], 0.0, 1.0)
        if color_by == "uniform":
            return np.tile(base, (pl.loop_count, 1))
        raise ValueError(f"color_by: expected 'stitch', 'yarn' or 'uniform', got {color_by!r}")

    # ---------------------------------------------------------------- level of detail
    @staticmethod
    def level_costs(nseg: np.ndarray) -> np.ndarray:
        """(L, levels) triangles of each loop at each level."""
        return np.stack([2 * s * S * nseg for s, S in LEVELS], axis=1)

    def choose_levels(self, centres=None, normals=None, camera_pos=None,
                      focal_px: float | None = None) -> np.ndarray:
        """Level index per loop (-1: not drawn) for the budget; see the module
        docstring. focal_px (with a camera): the image height over
        2 tan(fov / 2), so that a size s at distance r spans s focal_px / r px."""
        cost = self.level_costs(self.loop_seg)
        level = -np.ones(self.n_loops, np.int8)
        finest = np.full(self.n_loops, len(LEVELS) - 1)
        if camera_pos is None:
            order = np.arange(self.n_loops)
        else:
            to_cam = np.asarray(camera_pos, np.float64)[None, :] - centres
            facing = np.einsum("ij,ij->i", normals, to_cam) > 0.0
            dist = np.linalg.norm(to_cam, axis=1)
            order = np.nonzero(facing)[0]
            order = order[np.argsort(dist[order], kind="stable")]
            if focal_px is not None:
                finest = finest_levels(2.0 * self.radius * float(focal_px) / np.maximum(dist, 1e-9))
                order = order[finest[order] >= 0]     # a prefix: finest falls with distance
        c0 = np.cumsum(cost[order, 0])
        n0 = int(np.searchsorted(c0, self.budget, side="right"))
        level[order[:n0]] = 0
        left = self.budget - (int(c0[n0 - 1]) if n0 else 0)
        drawn = order[:n0]
        for lv in range(1, len(LEVELS)):
            drawn = drawn[finest[drawn] >= lv]
            extra = np.cumsum(cost[drawn, lv] - cost[drawn, lv - 1])
            m = int(np.searchsorted(extra, left, side="right"))
            if m == 0:
                break
            level[drawn[:m]] = lv
            left -= int(extra[m - 1])
            drawn = drawn[:m]
        return level

    def relevel(self, camera_pos=None, x_field=None, focal_px: float | None = None):
        """Choose levels now (for the bonding points of the last update, or of
        x_field; focal_px as `choose_levels`) and rebuild the index and colour
        buffers."""
        if x_field is not None:
            self._x = x_field
            self.compute_points(x_field)
        elif self._points_stale:                   # skipped while no loop was drawn
            self.compute_points(self._x)
        centres = normals = None
        if camera_pos is not None:
            tk.loop_centres(self.bp, self._x, self.bp_tri, self.bp_bary, self.n_vertices,
                            self.loop_p0, self.loop_npts, self.n_loops, self._centre, self._normal)
            centres, normals = self._centre.to_numpy(), self._normal.to_numpy()
        level = self.choose_levels(centres, normals, camera_pos, focal_px)
        self.apply_levels(level)
        self._camera = None if camera_pos is None else np.asarray(camera_pos, np.float64)
        self._frames_since = 0

    def apply_levels(self, level: np.ndarray):
        """Upload a level assignment (level per loop, -1 = not drawn)."""
        self.level_of_loop = np.asarray(level, np.int8)
        self._levels_set = True
        loops = np.nonzero(self.level_of_loop >= 0)[0]
        lv = self.level_of_loop[loops]
        sides = np.array([s for s, _ in LEVELS], np.int64)[lv]
        samples = np.array([S for _, S in LEVELS], np.int64)[lv]
        nseg = self.loop_seg[loops]
        vcount = (nseg * samples + 1) * sides
        icount = 6 * nseg * samples * sides
        vbase = (self.vertex_offset + np.concatenate([[0], np.cumsum(vcount)[:-1]])).astype(np.int64)
        ibase = (self.index_offset + np.concatenate([[0], np.cumsum(icount)[:-1]])).astype(np.int64)
        self.n_draw = len(loops)
        pad = lambda a: np.pad(np.asarray(a, np.int32), (0, self.n_loops - len(a)))
        for f, a in ((self.draw_loop, loops), (self.draw_sides, sides), (self.draw_samples, samples),
                     (self.draw_vbase, vbase), (self.draw_ibase, ibase), (self.draw_vcount, vcount)):
            f.from_numpy(pad(a))
        self._fresh = True
        self.version += 1
        self.index_version += 1
        self.vertex_count = self.vertex_offset + int(vcount.sum())
        self.index_count = self.index_offset + int(icount.sum())
        if self.n_draw:
            tk.build_tube_indices(self.loop_nseg, self.draw_loop, self.draw_sides, self.draw_samples,
                                  self.draw_vbase, self.draw_ibase, self.n_draw, self.indices)
            tk.fill_tube_colors(self.loop_color, self.draw_loop, self.draw_vbase, self.draw_vcount,
                                self.n_draw, 0, self.colors)

    # ---------------------------------------------------------------- per frame
    def compute_points(self, x_field):
        """The bonding points `bp` from the particles x (2V,) vec3 (no tubes)."""
        compute_bonding_points(x_field, self.bp_tri, self.bp_bary, self.bp_g, self.bp_off,
                               self.n_bp, self.n_vertices, self.bp)
        self._points_stale = False

    def embed_at_rest(self, sim):
        """Embed the yarn in a simulation's current mesh as the lattice put it
        at rest (offsets relative to the rest shapes); on the lattice itself,
        the placement's own weights. For one geometry timed on several sims."""
        pl = self.placement
        self._embedding, self.n_vertices = None, pl.n_vertices
        self.bp_tri.from_numpy(pl.bp_tri[self._src].astype(np.int32))
        self.bp_bary.from_numpy(pl.bp_bary[self._src].astype(np.float32))
        self.bp_off.fill(0.0)
        self._levels_set = False
        if sim.mesh is not None:
            self.remesh(sim.remesher, sim.mesh, sim.rest_x, sim.lattice_rest_x)

    def remesh(self, remesher, mesh, x_new: np.ndarray, x_old: np.ndarray):
        """Re-embed every bonding point in a new adaptive mesh (issue 5, part 4):
        its material coordinates (from the loop lattice, once) located in the
        new charts, with the offset in the face frame that keeps it where it
        was in the old particles x_old (2V_old,3): no point moves at a
        remesh. x_new (2V,3) are the new mesh's particles; the fields are
        rewritten in place."""
        from knit.adaptive import embed_layer_points, lattice_material_points
        from ti_kernels.embedding import points_of
        pl = self.placement
        g = pl.bp_g.astype(np.float64)
        tri0, bary0 = pl.bp_tri.astype(np.int64), pl.bp_bary.astype(np.float64)
        if self._material is None:
            self._material = lattice_material_points(remesher, tri0, bary0)
        if self._embedding is None:                 # on the lattice still
            self._embedding = (tri0, bary0, np.zeros((pl.bp_count, 3)))
        tri, bary, off = self._embedding
        points = points_of(x_old, self.n_vertices, tri, bary, g, off)
        self._embedding = embed_layer_points(mesh, x_new, *self._material, g, points)
        tri, bary, off = self._embedding
        self.n_vertices = int(mesh.vertex_count)
        self.bp_tri.from_numpy(tri[self._src].astype(np.int32))
        self.bp_bary.from_numpy(bary[self._src].astype(np.float32))
        self.bp_off.from_numpy(off[self._src].astype(np.float32))
        self._levels_set = False                    # loops' cells changed: choose again

    def update(self, x_field, camera_pos=None, focal_px: float | None = None):
        """Bonding points from the particles x (2V,) vec3, then the tubes
        (levels chosen again as the module docstring says, with focal_px as
        `choose_levels`)."""
        self._x = x_field
        if self._needs_relevel(camera_pos):
            self.relevel(camera_pos, x_field=x_field, focal_px=focal_px)
        elif self.n_draw:
            self.compute_points(x_field)
        else:                      # no loop drawn (all under a pixel, say): the points can wait
            self._points_stale = True
        self._frames_since += 1
        for _ in range(2 if self._fresh else 1):       # a fresh level set first learns its twists
            self._tubes(x_field)
        self._fresh = False

    def _tubes(self, x_field):
        if self.n_draw:
            self.version += 1
            tk.build_tubes(self.bp, x_field, self.bp_tri, self.bp_bary, self.n_vertices,
                           self.loop_p0, self.loop_nseg, self.loop_next, self.draw_loop,
                           self.draw_sides, self.draw_samples, self.draw_vbase, self.n_draw,
                           self.cs, self.radius, self.tension, self.loop_phi, self.vertices,
                           self.normals)

    def _needs_relevel(self, camera_pos) -> bool:
        if not self._levels_set:
            return True
        if camera_pos is None:
            return self._camera is not None
        if self._camera is None:
            return True
        moved = np.linalg.norm(np.asarray(camera_pos, np.float64) - self._camera)
        return moved > self.relevel_distance or self._frames_since >= self.relevel_frames

    # ---------------------------------------------------------------- read-outs
    @property
    def triangle_count(self) -> int:
        return (self.index_count - self.index_offset) // 3

    def covered_vertices(self) -> np.ndarray:
        """(V,) bool: garment vertices of the cells whose loops are drawn now; a
        surface triangle with all three covered lies under drawn yarn."""
        pl = self.placement
        drawn = np.nonzero(self.level_of_loop >= 0)[0]
        cov = np.zeros(self.n_vertices, bool)
        tri = pl.bp_tri if self._embedding is None else self._embedding[0]
        if len(drawn):
            bps = np.concatenate([np.arange(pl.loop_start[l], pl.loop_start[l + 1]) for l in drawn])
            cov[tri[bps].ravel()] = True
        return cov

    def bonding_points_numpy(self) -> np.ndarray:
        """(B,3) the bonding points of the last update, in placement order (unpadded)."""
        if self._points_stale:
            self.compute_points(self._x)
        return self.bp.to_numpy()[self.real_slots]

    def points_numpy(self, samples: int = 4) -> dict:
        """Centreline polylines of every yarn for export (the yarn npz of the issue):
        points (P,3) float32 m, yarn_start (Y+1,) int64, loop_id (P,) int32,
        stitch (P,) uint8, radius (m), gauge float64 [c, w, t, d]. A closed yarn
        repeats its first point at the end."""
        pl = self.placement
        pts, loop_id = centrelines(self.bonding_points_numpy(), pl, samples, self.tension)
        g = self.gauge
        return {"points": pts.astype(np.float32), "yarn_start": loop_id[1],
                "loop_id": loop_id[0].astype(np.int32), "stitch": pl.loop_stitch[loop_id[0]].astype(np.uint8),
                "radius": np.float64(self.radius),
                "gauge": np.array([g.course_spacing, g.wale_spacing, g.thickness, g.yarn_diameter],
                                  np.float64)}

    def mesh_numpy(self) -> dict:
        """The drawn tube mesh as numpy (for trimesh export): vertices (N,3),
        normals (N,3), colors (N,3), faces (F,3) int32 (ids from 0)."""
        v0, n = self.vertex_offset, self.vertex_count
        faces = self.indices.to_numpy()[self.index_offset:self.index_count].reshape(-1, 3) - v0
        return {"vertices": self.vertices.to_numpy()[v0:n], "normals": self.normals.to_numpy()[v0:n],
                "colors": self.colors.to_numpy()[v0:n], "faces": faces.astype(np.int32)}


def time_update(yg: YarnGeometry, x_field, camera_pos=None, repeats: int = 20,
                focal_px: float | None = None) -> dict:
    """Benchmark stage: ms per `update` (best of 3 batches, after warm-up), and
    what it drew. For `bench`, as its own stage next to the physics."""
    import time
    for _ in range(3):
        yg.update(x_field, camera_pos, focal_px)
    best = float("inf")
    for _ in range(3):
        ti.sync()
        t0 = time.perf_counter()
        for _ in range(repeats):
            yg.update(x_field, camera_pos, focal_px)
        ti.sync()
        best = min(best, (time.perf_counter() - t0) / repeats)
    return {"ms_per_frame": best * 1e3, "loops": yg.n_loops, "loops_drawn": yg.n_draw,
            "bonding_points": yg.placement.bp_count, "triangles": yg.triangle_count,
            "vertices": yg.vertex_count - yg.vertex_offset, "budget_triangles": yg.budget}


# ---------------------------------------------------------------- padded bonding points

def padded_layout(pl: LoopPlacement):
    """Per yarn, one control point before its bonding points and two after:
    a closed yarn wraps (P[n-1] | P[0..n-1] | P[0], P[1]), an open one repeats
    its ends (P[0] | ... | P[n-1], P[n-1]). Returns (src (B+3Y,) placement
    index of each padded slot, loop_p0 (L,) padded index of each loop's first
    point, loop_next (L,) padded index of the next loop's first point or -1,
    real (B,) padded slot of each placement point)."""
    src, real = [], np.empty(pl.bp_count, np.int64)
    for y in range(pl.yarn_count):
        a, b = int(pl.yarn_start[y]), int(pl.yarn_start[y + 1])
        if b == a:
            continue
        idx = np.arange(a, b)
        if pl.yarn_closed[y]:
            pad = np.concatenate([idx[-1:], idx, idx[:1], idx[1:2] if b - a > 1 else idx[:1]])
        else:
            pad = np.concatenate([idx[:1], idx, idx[-1:], idx[-1:]])
        real[a:b] = len(src) + 1 + np.arange(b - a)
        src.extend(pad.tolist())
    loop_p0 = real[pl.loop_start[:-1]]
    loop_next = -np.ones(pl.loop_count, np.int64)
    for y in range(pl.yarn_count):
        l0, l1 = int(pl.yarn_loop_start[y]), int(pl.yarn_loop_start[y + 1])
        if l1 == l0:
            continue
        loop_next[l0:l1 - 1] = loop_p0[l0 + 1:l1]
        if pl.yarn_closed[y]:
            loop_next[l1 - 1] = loop_p0[l1 - 1] + (pl.loop_start[l1] - pl.loop_start[l1 - 1])
    return np.asarray(src, np.int64), loop_p0, loop_next, real


# ---------------------------------------------------------------- numpy splines

def cardinal_segments(P: np.ndarray, closed: bool, samples: int, tension: float) -> np.ndarray:
    """Samples (n_seg * samples + 1, k) of the cardinal spline through P (n,k)
    (k = 3 for points), u = 0, 1/S, ... on each segment, ending on the last
    point (closed: back on the first). Same formula and end rule as the tube
    kernel: a closed yarn wraps round, an open one repeats its end points.
    Linear in P (scripts/fit_cable.py samples the identity)."""
    P = np.asarray(P, np.float64)
    n = len(P)
    if closed:
        E = np.vstack([P[-1:], P, P[:2]])
    else:
        E = np.vstack([P[:1], P, P[-1:], P[-1:]])
    p0, p1, p2, p3 = E[:-3], E[1:-2], E[2:-1], E[3:]
    if not closed:
        p0, p1, p2, p3 = p0[:n - 1], p1[:n - 1], p2[:n - 1], p3[:n - 1]
    u = (np.arange(samples) / samples)[None, :, None]
    k = 0.5 * (1.0 - tension)
    u2, u3 = u * u, u * u * u
    out = ((2 * u3 - 3 * u2 + 1) * p1[:, None] + (u3 - 2 * u2 + u) * k * (p2 - p0)[:, None]
           + (-2 * u3 + 3 * u2) * p2[:, None] + (u3 - u2) * k * (p3 - p1)[:, None])
    last = P[:1] if closed else P[-1:]
    return np.vstack([out.reshape(-1, P.shape[1]), last])


def centrelines(bp: np.ndarray, pl: LoopPlacement, samples: int, tension: float):
    """All yarn centrelines: (points (P,3), (loop_id (P,), yarn_start (Y+1,)))."""
    pts, lid, starts = [], [], [0]
    for y in range(pl.yarn_count):
        a, b = int(pl.yarn_start[y]), int(pl.yarn_start[y + 1])
        if b - a < 2:
            starts.append(starts[-1])
            continue
        c = cardinal_segments(bp[a:b], bool(pl.yarn_closed[y]), samples, tension)
        seg_loop = pl.loop_id[a:b] if pl.yarn_closed[y] else pl.loop_id[a:b - 1]
        ids = np.append(np.repeat(seg_loop, samples), pl.loop_id[a] if pl.yarn_closed[y] else pl.loop_id[b - 1])
        pts.append(c)
        lid.append(ids)
        starts.append(starts[-1] + len(c))
    return np.vstack(pts), (np.concatenate(lid), np.asarray(starts, np.int64))
