"""Adaptive remeshing of the garment (DESIGN.md part 7, paper Fig. 6; issue 5).

`knit.remesh` adapts one planar mesh in material space. The sweater is no
such mesh: its courses are closed rings (the body and sleeve tubes), the
sleeves are grafted onto the body at the underarm, and the yoke starts from
the join round. So the garment is cut into four charts, one per piece, each a
planar embedding of its cells:

  tube (body, sleeves)  cut along the seam at the rings' first loop (t = 0):
                        the seam vertices are duplicated, one copy each side,
                        u = ((t - 1/2) P_r, y_r): P_r the ring's rest girth,
                        y_r the rest distance up the piece (m)
  yoke                  an annulus, no cut: u = rho_r (cos 2 pi t, sin 2 pi t),
                        rho_r = neck girth / 2 pi + rest distance from the neck
                        (the yoke decreases about 2 pi loops a course, so a
                        flat annulus is close to isometric)

Each chart is remeshed on its own. Vertices a chart shares with another (the
seam's two copies, the grafted underarm, the join round) are locked: no edge
between two of them is split and none of them is collapsed, so both sides
stay identical and are welded back by their garment vertex id. The free
boundaries (hem, cuffs, neck) remesh like any boundary of knit.remesh.

Every vertex of an adaptive mesh keeps its chart coordinates; its rest
position is the uniform (loop-lattice) rest garment interpolated there, so
rest lengths are always measured on the same piecewise-linear rest surface.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import time

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from scipy.spatial import cKDTree

from knit import remesh as rm
from knit.garment import Garment, Piece


@dataclass
class Chart:
    """One piece of the garment as a planar mesh in material space.

    piece   Piece
    vertex  (n,) int64 garment vertex id of each chart vertex (seam copies share one)
    u       (n,2) float64 m, material coordinates, faces counter-clockwise in them
    faces   (f,3) int64 chart-local vertex ids
    locked  (n,) bool, shared with another chart or the seam's other side
    """
    piece: Piece
    vertex: np.ndarray
    u: np.ndarray
    faces: np.ndarray
    locked: np.ndarray


def _ring_distance(V: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    """Mean distance from ring a's vertices to the nearest of ring b's, m."""
    return float(cKDTree(V[b]).query(V[a])[0].mean())


def lscm(X: np.ndarray, faces: np.ndarray, u0: np.ndarray) -> np.ndarray:
    """Least-squares conformal map (Levy et al. 2002) of a disk-like mesh X (n,3)
    to the plane, (n,2) m: angles kept, the two vertices of u0 (n,2) furthest
    apart pinned where u0 has them, the result scaled to the rest area."""
    f = faces
    p0, p1, p2 = X[f[:, 0]], X[f[:, 1]], X[f[:, 2]]
    e1 = p1 - p0
    l1 = np.linalg.norm(e1, axis=1)
    ax = e1 / l1[:, None]
    nrm = np.cross(e1, p2 - p0)
    area2 = np.linalg.norm(nrm, axis=1)
    ay = np.cross(nrm / area2[:, None], ax)
    z = np.stack([np.zeros(len(f)) + 0j, l1 + 0j, ((p2 - p0) * ax).sum(1) + 1j * ((p2 - p0) * ay).sum(1)], 1)
    s = 1.0 / np.sqrt(area2)
    W = np.stack([z[:, 2] - z[:, 1], z[:, 0] - z[:, 2], z[:, 1] - z[:, 0]], 1) * s[:, None]   # (F,3)
    n = len(X)
    rows = np.repeat(np.arange(len(f)), 3)
    cols = f.ravel()
    a, b = W.real.ravel(), W.imag.ravel()
    # unknowns [u (n), v (n)]; rows: real parts then imaginary parts
    A = sp.csr_matrix((np.concatenate([a, -b, b, a]),
                       (np.concatenate([rows, rows, rows + len(f), rows + len(f)]),
                        np.concatenate([cols, cols + n, cols, cols + n]))), shape=(2 * len(f), 2 * n))
    i0 = int(np.argmin(u0[:, 0] + u0[:, 1]))
    i1 = int(np.argmax(np.linalg.norm(u0 - u0[i0], axis=1)))
    pin = np.array([i0, i1, i0 + n, i1 + n])
    val = np.array([u0[i0, 0], u0[i1, 0], u0[i0, 1], u0[i1, 1]])
    free = np.setdiff1d(np.arange(2 * n), pin)
    Af, Ap = A[:, free], A[:, pin]
    sol = spla.spsolve((Af.T @ Af).tocsc(), -(Af.T @ (Ap @ val)))
    out = np.zeros(2 * n)
    out[free], out[pin] = sol, val
    u = np.stack([out[:n], out[n:]], axis=1)
    area_u = np.abs(rm._cross2(u, f)).sum()
    c = u[i0]
    return c + (u - c) * np.sqrt(area2.sum() / area_u)


def garment_charts(g: Garment, conformal: bool = True) -> list[Chart]:
    """The four charts of a garment at rest (see the module docstring)."""
    V = g.vertices
    by_piece: dict[Piece, list] = {}
    for band in g.bands:
        by_piece.setdefault(Piece(g.ring_piece[band.upper]), []).append(band)
    charts = []
    for piece in (Piece.BODY, Piece.SLEEVE_L, Piece.SLEEVE_R, Piece.YOKE):
        bands = by_piece[piece]
        rings = [bands[0].lower] + [b.upper for b in bands]
        t_of = {bands[0].lower: bands[0].t_lower}
        t_of.update({b.upper: b.t_upper for b in bands})
        step = [_ring_distance(V, g.rings[r0], g.rings[r1]) for r0, r1 in zip(rings[:-1], rings[1:])]
        y = np.concatenate([[0.0], np.cumsum(step)])
        F = np.concatenate([g.faces[b.faces[0]:b.faces[1]] for b in bands]).astype(np.int64)
        # per (ring, vertex): t and the ring's coordinate
        gid, t, r_of = [], [], []
        for k, r in enumerate(rings):
            gid.append(g.rings[r].astype(np.int64))
            t.append(np.asarray(t_of[r], np.float64))
            r_of.append(np.full(len(g.rings[r]), k))
        gid, t, r_of = np.concatenate(gid), np.concatenate(t), np.concatenate(r_of)
        # a garment vertex may sit on two rings of one chart only at a graft; keep its first
        _, first = np.unique(gid, return_index=True)
        keep = np.zeros(len(gid), bool)
        keep[first] = True
        gid, t, r_of = gid[keep], t[keep], r_of[keep]
        local = -np.ones(g.vertex_count, np.int64)
        local[gid] = np.arange(len(gid))
        f = local[F]
        assert np.all(f >= 0), "a band face uses a vertex of no ring of its piece"
        girth = np.array([g.ring_girth(r) for r in rings])
        if piece == Piece.YOKE:
            rho = girth[-1] / (2 * np.pi) + (y[-1] - y)
            ang = 2 * np.pi * t
            u = np.stack([rho[r_of] * np.cos(ang), rho[r_of] * np.sin(ang)], axis=1)
            seam = np.zeros(len(gid), bool)
        else:
            # the seam: at the back of the body (the front stays seamless), along
            # the underarm of a sleeve (t = 0); faces spanning more than half a
            # ring wrap around it
            if piece == Piece.BODY:
                t = (t - 0.5) % 1.0
            tf = t[f]
            wrap = tf.max(axis=1) - tf.min(axis=1) > 0.5
            low = wrap[:, None] & (tf < 0.5)
            dup_src = np.unique(f[low])
            dup = -np.ones(len(gid), np.int64)
            dup[dup_src] = len(gid) + np.arange(len(dup_src))
            f = np.where(low, dup[f], f)
            n0 = len(gid)
            gid = np.concatenate([gid, gid[dup_src]])
            t = np.concatenate([t, t[dup_src] + 1.0])
            r_of = np.concatenate([r_of, r_of[dup_src]])
            seam = np.zeros(len(gid), bool)
            seam[dup_src] = True
            seam[n0:] = True
            u = np.stack([(t - 0.5) * girth[r_of], y[r_of]], axis=1)
        area = rm._cross2(u, f)
        if np.sum(area < 0) > len(f) // 2:                  # mirror: counter-clockwise in u
            u[:, 0] = -u[:, 0]
        if conformal:
            uc = lscm(V[gid], f, u)
            if np.all(rm._cross2(uc, f) > 0):
                u = uc
        charts.append(Chart(piece, gid, u, f, seam))
    # vertices in more than one chart are locked in each
    count = np.zeros(g.vertex_count, np.int64)
    for c in charts:
        np.add.at(count, np.unique(c.vertex), 1)
    for c in charts:
        c.locked |= count[c.vertex] > 1
    return charts


# ---------------------------------------------------------------- the adaptive mesh

@dataclass(kw_only=True)
class RemeshParams:
    """What the tension field asks for (scene [remesh], knit.config.Remesh).

    min_edge      m, the finest edge: one loop (a cell's diagonal, hypot(w, c))
    max_edge      m, the coarsest edge the scene allows
    refine_angle  rad, the normal turn one edge may span (curvature term)
    velocity_weight  s, 1 / the velocity difference per metre one edge may span
    layer_scale   (tight, floating, loose) multipliers of the tensor (> 1 refines)
    max_aspect    longest over shortest edge the tensor may ask for
    margin        collapse hysteresis of knit.remesh
    min_angle_deg no collapse may make a triangle with a smaller angle
    coarseness    >= 1: the field asks the edges the motion sets this many
                  times longer (min_edge, max_edge and the velocity term's
                  span scaled by it: that term and the clamps divided by its
                  square); the curvature term is kept, since a longer edge
                  across a turning surface (a shoulder, a sleeve) chords into
                  the body (scaled too, 2.9 % of the default sweater's points
                  sank over 1 mm at 0/1/0 x2; kept, 0.5 %, with 18 % more
                  vertices); the level the frame-budget controller switches
                  (knit.budget)
    """
    min_edge: float
    max_edge: float
    refine_angle: float = 0.3
    velocity_weight: float = 0.0
    layer_scale: tuple = (1.0, 0.5, 2.0)
    max_aspect: float = 2.5
    margin: float = 0.2
    min_angle_deg: float = 12.0
    coarseness: float = 1.0


@dataclass
class AdaptiveMesh:
    """The garment's simulation mesh: the charts welded into one surface.

    X       (V,3) float64 m, rest positions (the uniform rest garment interpolated)
    faces   (F,3) int64, oriented as the garment (outward)
    charts  list of Chart, `vertex` now the ids of this mesh
    """
    X: np.ndarray
    faces: np.ndarray
    charts: list

    @property
    def vertex_count(self) -> int:
        return len(self.X)


@dataclass
class RemeshResult:
    """One remesh of the garment.

    mesh             the new AdaptiveMesh
    x, v             (V',3) float64 current positions m / velocities m/s of its vertices
    transfer         (V',V) scipy.sparse CSR, old per-vertex values -> new: each
                     new vertex as a convex combination of the old vertices it
                     lies among (kept: itself; made: its old edge or face)
    max_F            largest F over the edges the pass could act on (all but locked seams)
    max_F_locked     largest F on the locked seams (left as they are)
    min_angle_deg    smallest triangle angle in material space
    splits, flips, collapses  operation counts over the charts
    ms               wall-clock time of the pass
    """
    mesh: AdaptiveMesh
    x: np.ndarray
    v: np.ndarray
    transfer: object
    max_F: float = 0.0
    max_F_locked: float = 0.0
    min_angle_deg: float = 0.0
    splits: int = 0
    flips: int = 0
    collapses: int = 0
    ms: float = 0.0
    R: list = field(default_factory=list, repr=False)   # per chart (n,2,2)


def triangle_angles(p: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(F,3) interior angles in degrees of triangles with corners p (V,d)."""
    out = []
    for k in range(3):
        a, b, c = p[faces[:, k]], p[faces[:, (k + 1) % 3]], p[faces[:, (k + 2) % 3]]
        d1, d2 = b - a, c - a
        cos = np.sum(d1 * d2, -1) / np.maximum(np.linalg.norm(d1, axis=-1) * np.linalg.norm(d2, axis=-1), 1e-300)
        out.append(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))
    return np.stack(out, axis=1)


# quadrature points (barycentric) and weights, exact for quadratics (Strang-Fix 6-point)
_QA, _QB = 0.445948490915965, 0.091576213509771
_QW = np.array([0.223381589678011] * 3 + [0.109951743655322] * 3)
_QP = np.array([[1 - 2 * _QA, _QA, _QA], [_QA, 1 - 2 * _QA, _QA], [_QA, _QA, 1 - 2 * _QA],
                [1 - 2 * _QB, _QB, _QB], [_QB, 1 - 2 * _QB, _QB], [_QB, _QB, 1 - 2 * _QB]])


class GarmentRemesher:
    """Remeshes a garment chart by chart against its uniform reference."""

    def __init__(self, garment: Garment, params: RemeshParams, areal_density: float, *,
                 scan=rm.scan_grid):
        """`scan`: every locate's candidate scan (knit.remesh.scan_grid, or its
        compiled twin ti_kernels.embedding.scan_grid once taichi is up)."""
        self.params = params
        self.scan = scan
        self.density = areal_density
        self.garment = garment
        self.reference = garment_charts(garment)
        self.ref_mesh = [rm.RemeshMesh(garment.vertices[c.vertex], c.u, None, c.faces) for c in self.reference]
        self.ref_grid = [rm.FaceGrid(m) for m in self.ref_mesh]   # locate's search grids, built once
        # kg per m^2 of material area, per reference face: the rest garment's
        # areal density carried through each chart's distortion
        self.kappa = []
        for c in self.reference:
            X = garment.vertices[c.vertex]
            aw = 0.5 * np.linalg.norm(np.cross(X[c.faces[:, 1]] - X[c.faces[:, 0]],
                                               X[c.faces[:, 2]] - X[c.faces[:, 0]]), axis=1)
            self.kappa.append(areal_density * aw / (0.5 * rm._cross2(c.u, c.faces)))
        self.uniform = AdaptiveMesh(garment.vertices.astype(np.float64).copy(),
                                    garment.faces.astype(np.int64).copy(),
                                    [Chart(c.piece, c.vertex.copy(), c.u.copy(), c.faces.copy(),
                                           c.locked.copy()) for c in self.reference])
        # 0.85: a locked edge then keeps F <= 1 even where the chart stretches it a little
        self.start, self.start_map = split_long_seams(self.uniform, 0.85 * params.min_edge)
        # kg, the lattice's particle-mass floor (knit.cuboid.lumped_mass: MASS_FLOOR x the median)
        from knit.cuboid import MASS_FLOOR, vertex_areas
        self.mass_floor = MASS_FLOOR * float(np.median(0.5 * areal_density
                                                 * vertex_areas(garment.vertices, garment.faces)))

    def lattice_rates(self, scene) -> tuple[float, float]:
        """(omega_max^2 1/s^2, damping rate 1/s) bounds of the loop lattice's
        particle system (knit.particles.stable_dt): an adaptive mesh's
        masses are floored to stay within them."""
        if getattr(self, "_rates", None) is None:
            from knit.cuboid import build_cuboid
            h = build_cuboid(self.garment, scene).arrays()
            ksum = np.bincount(h.spring_ij.ravel(), weights=np.repeat(h.spring_k, 2), minlength=len(h.mass))
            csum = np.bincount(h.spring_ij.ravel(), minlength=len(h.mass)) * scene.material.damping
            self._rates = (float(np.max(2.0 * ksum / h.mass)), float(np.max(2.0 * csum / h.mass)))
        return self._rates

    # ---- mass
    def masses(self, mesh: AdaptiveMesh) -> np.ndarray:
        """(V,) kg per vertex (one layer's share is half): a third of each face's
        mass, the face's mass the reference density integrated over its
        material area (6-point quadrature, each point located in the reference)."""
        m = np.zeros(mesh.vertex_count)
        for c, ref, grid, kappa in zip(mesh.charts, self.ref_mesh, self.ref_grid, self.kappa):
            tri = c.u[c.faces]                                          # (f,3,2)
            pts = np.einsum("qk,fkd->fqd", _QP, tri).reshape(-1, 2)
            face, _ = rm.locate(ref, pts, grid=grid, scan=self.scan)
            k = (kappa[face].reshape(len(c.faces), -1) * _QW).sum(axis=1)
            mf = k * 0.5 * rm._cross2(c.u, c.faces) / 3.0
            for j in range(3):
                np.add.at(m, c.vertex[c.faces[:, j]], mf)
        return m

    def rest_positions(self, chart_index: int, u: np.ndarray) -> np.ndarray:
        ref = self.ref_mesh[chart_index]
        face, bary = rm.locate(ref, u, grid=self.ref_grid[chart_index], scan=self.scan)
        return rm.interpolate(ref, ref.x, face, bary)

    def from_uniform(self, values: np.ndarray) -> np.ndarray:
        """Per-vertex values of the uniform garment (V,...) on the start mesh
        (its long seams split: a new vertex takes the mean of its edge's ends)."""
        values = np.asarray(values)
        P = self.start_map
        if values.dtype.kind in "iub":          # labels: the heavier end's (the first on ties)
            return values[np.asarray(P.argmax(axis=1)).ravel()]
        return P @ values

    def first(self, x: np.ndarray, v: np.ndarray, labels: np.ndarray | None = None) -> RemeshResult:
        """The first remesh, from the uniform garment's state (V,3) x, v and labels;
        the result's origins refer to the uniform garment's vertices."""
        res = self.remesh(self.start, self.from_uniform(x), self.from_uniform(v),
                          None if labels is None else self.from_uniform(labels))
        res.transfer = (res.transfer @ self.start_map).tocsr()
        return res

    # ---- the pass
    def tension(self, mesh: AdaptiveMesh, x: np.ndarray, v: np.ndarray,
                labels: np.ndarray | None) -> list:
        """Per chart (n,2,2) tension tensors from the current shape x, velocity
        v and layer labels (see knit.remesh.tension_field)."""
        p = self.params
        k = float(p.coarseness)          # the lengths the motion and the clamps ask for, x k
        normals = rm._vertex_normals(x, mesh.faces)
        out = []
        for c in mesh.charts:
            cm = rm.RemeshMesh(x[c.vertex], c.u, v[c.vertex], c.faces)
            G = rm.surface_metric(mesh.X[c.vertex], c.u, c.faces)
            out.append(rm.tension_field(
                cm, curvature_weight=1.0 / p.refine_angle, velocity_weight=p.velocity_weight / k,
                min_edge=k * p.min_edge, max_edge=k * p.max_edge,
                layer=None if labels is None else labels[c.vertex], layer_scale=p.layer_scale,
                normals=normals[c.vertex], metric=G, max_aspect=p.max_aspect))
        return out

    def remesh(self, mesh: AdaptiveMesh, x: np.ndarray, v: np.ndarray,
               labels: np.ndarray | None = None) -> RemeshResult:
        """Adapt `mesh` (current state x, v of its vertices, layer labels) to
        its tension field; the charts are remeshed independently and welded."""
        t0 = time.perf_counter()
        x = np.asarray(x, np.float64)
        v = np.asarray(v, np.float64)
        Rs = self.tension(mesh, x, v, labels)
        news, reps = [], []
        for c, R in zip(mesh.charts, Rs):
            cm = rm.RemeshMesh(x[c.vertex], c.u, v[c.vertex], c.faces)
            new, rep = rm.remesh(cm, R, margin=self.params.margin, locked=c.locked,
                                 min_angle_deg=self.params.min_angle_deg, scan=self.scan)
            news.append(new)
            reps.append(rep)
        # weld: a kept vertex is the old vertex it came from; a made one is new
        nv_old = mesh.vertex_count
        keys = []
        fresh = nv_old
        for c, new, rep in zip(mesh.charts, news, reps):
            kept = rep.origin_kind == rm.Origin.VERTEX
            key = np.where(kept, c.vertex[np.maximum(rep.origin_vertices[:, 0], 0)], -1)
            made = np.nonzero(~kept)[0]
            key[made] = fresh + np.arange(len(made))
            fresh += len(made)
            keys.append(key)
        allkeys = np.unique(np.concatenate(keys))
        gid = [np.searchsorted(allkeys, k) for k in keys]
        nv = len(allkeys)
        X = np.zeros((nv, 3))
        xn = np.zeros((nv, 3))
        vn = np.zeros((nv, 3))
        ov = -np.ones((nv, 3), np.int64)
        ow = np.zeros((nv, 3))
        charts, faces = [], []
        for ci, (c, new, rep, g) in enumerate(zip(mesh.charts, news, reps, gid)):
            X[g] = self.rest_positions(ci, new.u)
            xn[g], vn[g] = new.x, new.v
            oid = rep.origin_vertices
            ov[g] = np.where(oid >= 0, c.vertex[np.maximum(oid, 0)], -1)
            ow[g] = rep.origin_weights
            kept = rep.origin_kind == rm.Origin.VERTEX
            locked = np.zeros(new.vertex_count, bool)
            locked[kept] = c.locked[rep.origin_vertices[kept, 0]]
            charts.append(Chart(c.piece, g, new.u, new.faces, locked))
            faces.append(g[new.faces])
        # locked vertices are the old ones, exactly (both sides agree)
        old = allkeys < nv_old
        X[old] = mesh.X[allkeys[old]]
        xn[old], vn[old] = x[allkeys[old]], v[allkeys[old]]
        out = AdaptiveMesh(X, np.concatenate(faces), charts)
        ok = ov >= 0
        transfer = sp.csr_matrix((ow[ok], (np.nonzero(ok)[0], ov[ok])), shape=(nv, nv_old))
        res = RemeshResult(out, xn, vn, transfer, ms=0.0,
                           splits=sum(r.splits for r in reps), flips=sum(r.flips for r in reps),
                           collapses=sum(r.collapses for r in reps), R=[r.R for r in reps])
        res.max_F, res.max_F_locked = _max_F(charts, res.R)
        res.min_angle_deg = float(min(triangle_angles(c.u, c.faces).min() for c in charts))
        res.ms = (time.perf_counter() - t0) * 1e3
        return res


def split_long_seams(mesh: AdaptiveMesh, limit: float) -> AdaptiveMesh:
    """The mesh with every locked boundary edge (a seam shared by two charts)
    longer than `limit` (m, at rest) split at its midpoint, the same new vertex
    on both sides, until none is. Why: no pass may change a locked edge, and a
    triangle on a locked edge longer than the tension field allows needs other
    edges at least half as long: splits near it would never end (the grafted
    underarm and the decreases leave a few such edges)."""
    X = mesh.X.copy()
    charts = [Chart(c.piece, c.vertex.copy(), c.u.copy(), c.faces.copy(), c.locked.copy())
              for c in mesh.charts]
    parents = []
    for _ in range(16):
        found = {}
        per_chart = []
        for c in charts:
            con = rm.connectivity(c.faces, len(c.u))
            e = con.edges
            ge = np.sort(c.vertex[e], axis=1)
            long_ = (con.boundary & c.locked[e[:, 0]] & c.locked[e[:, 1]]
                     & (np.linalg.norm(X[ge[:, 1]] - X[ge[:, 0]], axis=1) > limit))
            # one split per face and sweep
            sel = np.nonzero(long_)[0]
            _, first = np.unique(con.edge_faces[sel, 0], return_index=True)
            sel = sel[first]
            per_chart.append((con, sel, ge[sel]))
            for key in map(tuple, ge[sel]):
                found.setdefault(key, len(X) + len(found))
        if not found:
            break
        keys = np.array(list(found))
        parents.append(keys)
        X = np.concatenate([X, 0.5 * (X[keys[:, 0]] + X[keys[:, 1]])])
        for ci, (c, (con, sel, ge)) in enumerate(zip(charts, per_chart)):
            if not len(sel):
                continue
            f, k = con.edge_faces[sel, 0], con.edge_slot[sel, 0]
            a, b, r = c.faces[f, k], c.faces[f, (k + 1) % 3], c.faces[f, (k + 2) % 3]
            m = len(c.u) + np.arange(len(sel))
            faces = c.faces.copy()
            faces[f] = np.stack([a, m, r], axis=1)
            faces = np.concatenate([faces, np.stack([m, b, r], axis=1)])
            charts[ci] = Chart(c.piece, np.concatenate([c.vertex, [found[tuple(x)] for x in ge]]),
                               np.concatenate([c.u, 0.5 * (c.u[a] + c.u[b])]), faces,
                               np.concatenate([c.locked, np.ones(len(sel), bool)]))
    faces = np.concatenate([c.vertex[c.faces] for c in charts])
    # each split vertex is the mean of its edge's ends, which may be split vertices too
    n0 = mesh.vertex_count
    P = sp.identity(n0, format="csr")
    for keys in parents:
        rows = np.repeat(np.arange(len(keys)), 2)
        P = sp.vstack([P, sp.csr_matrix((np.full(2 * len(keys), 0.5), (rows, keys.ravel())),
                                        shape=(len(keys), P.shape[0])) @ P], format="csr")
    return AdaptiveMesh(X, faces, charts), P


def _max_F(charts: list, Rs: list) -> tuple[float, float]:
    """Largest F over the edges a pass may act on, and over the locked seams."""
    free, seam = 0.0, 0.0
    for c, R in zip(charts, Rs):
        con = rm.connectivity(c.faces, len(c.u))
        e = con.edges
        F = rm.edge_metric(R[e[:, 0]], R[e[:, 1]], c.u[e[:, 1]] - c.u[e[:, 0]])
        lk = con.boundary & c.locked[e[:, 0]] & c.locked[e[:, 1]]
        free = max(free, float(F[~lk].max(initial=0.0)))
        seam = max(seam, float(F[lk].max(initial=0.0)))
    return free, seam


def mesh_report(mesh: AdaptiveMesh) -> list[str]:
    """Problems of the welded mesh: manifold, consistently oriented, every chart valid."""
    out = []
    try:
        rm.connectivity(mesh.faces, mesh.vertex_count)
    except ValueError as e:
        out.append(f"welded: {e}")
    if np.any(np.bincount(mesh.faces.ravel(), minlength=mesh.vertex_count) == 0):
        out.append("welded: unused vertex")
    for c in mesh.charts:
        probs = rm.mesh_problems(rm.RemeshMesh(np.zeros((len(c.u), 3)), c.u, None, c.faces))
        out.extend(f"{c.piece.name}: {p}" for p in probs)
    return out


def params_from_scene(scene) -> RemeshParams:
    """RemeshParams of a scene's [remesh] section; the finest edge is one loop."""
    from knit.config import remesh_max_edge
    r, g = scene.remesh, scene.gauge
    return RemeshParams(min_edge=float(np.hypot(g.wale_spacing, g.course_spacing)),
                        max_edge=remesh_max_edge(scene), refine_angle=r.refine_angle,
                        velocity_weight=r.velocity_weight,
                        layer_scale=(1.0, r.floating_scale, r.loose_scale),
                        max_aspect=r.max_aspect, min_angle_deg=r.min_angle,
                        coarseness=r.coarseness)


def remesh_current(sim) -> tuple[GarmentRemesher, RemeshResult]:
    """Remesh a KnitSim's loop-lattice garment in its current state (inner
    layer, velocities, its layers' labels): the remesher and its result."""
    V = sim.vertex_count
    remesher = GarmentRemesher(sim.garment, params_from_scene(sim.scene),
                               sim.scene.material.areal_density)
    x = sim.model.positions()[:V].astype(np.float64)
    v = sim.model.velocities()[:V].astype(np.float64)
    labels = sim.layers.labels if sim.layers is not None else None
    return remesher, remesher.first(x, v, labels)


def remesh_summary(sim) -> tuple[dict, RemeshResult]:
    """Remesh a KnitSim's garment in its current state (remesh_current) and
    say how it went: info --json --remesh's record."""
    V = sim.vertex_count
    remesher, res = remesh_current(sim)
    m0 = float(np.sum(sim.builder.arrays().mass))
    m1 = float(np.sum(remesher.masses(res.mesh)))
    rec = {"vertices_uniform": int(V), "vertices_adaptive": int(res.mesh.vertex_count),
           "max_F": float(max(res.max_F, res.max_F_locked)),
           "min_angle_deg": float(res.min_angle_deg),
           "mass_change_rel": (m1 - m0) / m0, "ms": float(res.ms)}
    return rec, res


# ---------------------------------------------------------------- loops stay embedded

@dataclass
class Embedding:
    """Points (a loop's bonding points, its anchor) embedded in an adaptive mesh.

    chart   (P,) int64 chart of each point
    face    (P,) int64 chart-local face it lies in (its material coordinates)
    bary    (P,3) float64 barycentrics in that face
    offset  (P,3) float64 m, the rest of the way to the point in the face's
            frame (edge 0->1, in-plane normal to it, face normal): what the
            flat face cannot show of the curved surface the point was on.
            Set at a remesh so that no point moves; it turns with its face.
    """
    chart: np.ndarray
    face: np.ndarray
    bary: np.ndarray
    offset: np.ndarray


def _face_frames(x: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(F,3,3) orthonormal frames of triangles, columns (e1, e2, n)."""
    e1 = x[faces[:, 1]] - x[faces[:, 0]]
    n = np.cross(e1, x[faces[:, 2]] - x[faces[:, 0]])
    e1 /= np.maximum(np.linalg.norm(e1, axis=1, keepdims=True), 1e-300)
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
    return np.stack([e1, np.cross(n, e1), n], axis=2)


def embed(mesh: AdaptiveMesh, x: np.ndarray, chart: np.ndarray, u: np.ndarray,
          points: np.ndarray | None = None, scan=rm.scan_grid) -> Embedding:
    """Locate material points (chart (P,), u (P,2) m) in the mesh (spatial hash
    in material space, knit.remesh.locate). With `points` (P,3), where they are
    now, the offsets make embedded_positions return exactly them (no jump at a
    remesh); without, they lie on the faces. `scan`: knit.remesh.locate's."""
    chart = np.asarray(chart, np.int64)
    face = np.zeros(len(chart), np.int64)
    bary = np.zeros((len(chart), 3))
    for ci, c in enumerate(mesh.charts):
        sel = np.nonzero(chart == ci)[0]
        if len(sel):
            face[sel], bary[sel] = rm.locate(rm.RemeshMesh(np.zeros((len(c.u), 3)), c.u, None, c.faces), u[sel],
                                              scan=scan)
    emb = Embedding(chart, face, bary, np.zeros((len(chart), 3)))
    if points is not None:
        on = embedded_positions(mesh, x, emb)
        for ci, c in enumerate(mesh.charts):
            sel = np.nonzero(chart == ci)[0]
            fr = _face_frames(x[c.vertex], c.faces)[face[sel]]
            emb.offset[sel] = np.einsum("pji,pj->pi", fr, np.asarray(points)[sel] - on[sel])
    return emb


def embedded_positions(mesh: AdaptiveMesh, x: np.ndarray, emb: Embedding) -> np.ndarray:
    """(P,3) m, the embedded points on the mesh in state x (V,3): barycentric in
    their face plus the offset in the face's frame."""
    out = np.zeros((len(emb.chart), 3))
    for ci, c in enumerate(mesh.charts):
        sel = np.nonzero(emb.chart == ci)[0]
        if not len(sel):
            continue
        xc = x[c.vertex]
        corners = c.faces[emb.face[sel]]
        fr = _face_frames(xc, c.faces)[emb.face[sel]]
        out[sel] = np.einsum("pk,pkd->pd", emb.bary[sel], xc[corners]) + np.einsum("pij,pj->pi", fr, emb.offset[sel])
    return out


# ---------------------------------------------------------------- the yarn's bonding points

def lattice_material_points(remesher: "GarmentRemesher", tri: np.ndarray,
                            bary: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Material coordinates of points barycentric in loop-lattice triangles
    (the yarn's bonding points, knit.loops): (chart (P,) int64, u (P,2) m),
    each point in the reference chart that holds its triangle (a seam
    vertex has one copy per side: the triangle's own chart corners are used)."""
    tri = np.asarray(tri, np.int64)
    key = lambda t: np.sort(t, axis=1) @ np.array([1, 1 << 21, 1 << 42], np.int64)
    keys, where = [], []
    for ci, c in enumerate(remesher.reference):
        keys.append(key(c.vertex[c.faces]))
        where.append(np.stack([np.full(len(c.faces), ci), np.arange(len(c.faces))], axis=1))
    keys, where = np.concatenate(keys), np.concatenate(where)
    order = np.argsort(keys, kind="stable")
    k = key(tri)
    pos = np.searchsorted(keys[order], k)
    hit = order[np.minimum(pos, len(order) - 1)]
    if np.any(keys[hit] != k):
        raise ValueError("lattice_material_points: a point's triangle is in no chart")
    chart, face = where[hit, 0], where[hit, 1]
    u = np.zeros((len(tri), 2))
    for ci, c in enumerate(remesher.reference):
        sel = np.nonzero(chart == ci)[0]
        corners = c.faces[face[sel]]                              # (p,3) local, lattice ids below
        lid = c.vertex[corners]
        for j in range(3):                                        # the local corner of tri[:, j]
            local = corners[np.arange(len(sel)), np.argmax(lid == tri[sel, j:j + 1], axis=1)]
            u[sel] += bary[sel, j:j + 1] * c.u[local]
    return chart, u


def layer_points(x2: np.ndarray, V: int, tri: np.ndarray, bary: np.ndarray, g: np.ndarray,
                 offset: np.ndarray | None = None) -> np.ndarray:
    """(P,3) m, numpy twin of ti_kernels.bonding.compute_bonding_points: points
    barycentric in tri at thickness g between the layers of x2 (2V,3), plus
    the offset in the face frame at that thickness."""
    x2 = np.asarray(x2, np.float64)
    gg = np.asarray(g, np.float64)[:, None, None]
    q = (1.0 - gg) * x2[tri] + gg * x2[V + np.asarray(tri)]       # (P,3,3)
    p = np.einsum("pk,pkd->pd", bary, q)
    if offset is not None:
        p += np.einsum("pij,pj->pi", _frames_of(q), offset)
    return p


def _frames_of(q: np.ndarray) -> np.ndarray:
    """(P,3,3) columns (e1, e2, n) of triangles q (P,3,3), as the bonding kernel."""
    e1 = q[:, 1] - q[:, 0]
    n = np.cross(e1, q[:, 2] - q[:, 0])
    e1 = e1 / np.maximum(np.linalg.norm(e1, axis=1, keepdims=True), 1e-300)
    n = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
    return np.stack([e1, np.cross(n, e1), n], axis=2)


def embed_layer_points(mesh: AdaptiveMesh, x2: np.ndarray, chart: np.ndarray, u: np.ndarray,
                       g: np.ndarray, points: np.ndarray):
    """Re-embed points of material coordinates (chart, u) at thickness g in a
    new mesh whose particles are x2 (2V,3): (tri (P,3) int64 vertex ids,
    bary (P,3), offset (P,3) m in the face frame) such that layer_points
    returns exactly `points` (P,3), where they are now: no point moves at a
    remesh (issue 5, part 4); the offset then turns with its face. Through the
    compiled kernels (ti_kernels.embedding; taichi initialised): the default
    sweater's 359,376 bonding points took 0.47-0.67 s here in numpy, now
    0.07-0.11 s (the yarn's whole re-embedding 0.58-0.88 -> 0.10-0.14 s)."""
    from ti_kernels import embedding as te
    emb = embed(mesh, np.zeros((mesh.vertex_count, 3)), chart, u, scan=te.scan_grid)
    tri = np.zeros((len(chart), 3), np.int64)
    for ci, c in enumerate(mesh.charts):
        sel = np.nonzero(emb.chart == ci)[0]
        tri[sel] = c.vertex[c.faces[emb.face[sel]]]
    offset = te.offsets_of(x2, mesh.vertex_count, tri, emb.bary, g, points)
    return tri, emb.bary, offset


# ---------------------------------------------------------------- springs on an adaptive mesh

def course_directions(g: Garment, charts: list) -> list:
    """Per reference chart, (f,2) unit course direction in material space of each
    face: its edge along a ring (both ends in one course of one piece)."""
    out = []
    for c in charts:
        key = g.piece[c.vertex].astype(np.int64) * 100000 + g.course[c.vertex]
        d = np.zeros((len(c.faces), 2))
        for k in range(3):
            a, b = c.faces[:, k], c.faces[:, (k + 1) % 3]
            same = (key[a] == key[b]) & ~np.any(d, axis=1)
            d[same] = c.u[b[same]] - c.u[a[same]]
        none = ~np.any(d, axis=1)
        d[none] = [1.0, 0.0]
        out.append(d / np.linalg.norm(d, axis=1, keepdims=True))
    return out


def _membrane_q(d: np.ndarray) -> np.ndarray:
    """(..., 3) q = (dx^2, dy^2, dx dy) / L of edges d (..., 2) m: a spring k
    along d stores 0.5 k (q . e)^2 under a homogeneous strain e = (e_cc, e_ww,
    2 e_cw) in the (course, wale) frame."""
    return np.stack([d[..., 0] ** 2, d[..., 1] ** 2, d[..., 0] * d[..., 1]], axis=-1) / \
        np.linalg.norm(d, axis=-1, keepdims=True)


MODULUS_CAP = 1.5     # a lattice face's modulus at most this x the median (trace)


def lattice_moduli(remesher: "GarmentRemesher", scene) -> list:
    """Per reference chart, (f,3,3) N/m, the loop lattice's in-plane stretch
    and shear springs (knit.cuboid) as a membrane over each lattice face:
    energy per rest area 0.5 e^T C e. A face holds half of each spring of its
    edges (course w, wale c and the cell's diagonal: shared with the face
    across) and half of the cell's other diagonal (the pair across the
    diagonal edge). The lattice's springs keep their stiffness where its
    cells are not w x c (girths with ease, decreases), so the modulus is
    measured face by face, not from the nominal gauge."""
    if getattr(remesher, "_moduli", None) is not None:
        return remesher._moduli
    from knit.cuboid import _stiffness
    from knit.particles import SpringType
    k_of = _stiffness(scene)
    out = []
    for gv, d, area, _ in course_frames(remesher, remesher.uniform):
        cos = np.abs(d[..., 0]) / np.linalg.norm(d, axis=2)
        k = np.where(cos > np.cos(np.radians(22.5)), k_of[SpringType.STRETCH_COURSE],
                     np.where(cos < np.cos(np.radians(67.5)), k_of[SpringType.STRETCH_WALE],
                              k_of[SpringType.SHEAR]))
        q = _membrane_q(d)
        C = np.einsum("fk,fka,fkb->fab", 0.5 * k, q, q)
        diag = np.argmin(np.abs(cos - np.cos(np.radians(45.0))), axis=1)
        other = d[np.arange(len(d)), diag] * [1.0, -1.0]          # the cell's other diagonal
        qo = _membrane_q(other)
        C += 0.5 * k_of[SpringType.SHEAR] * np.einsum("fa,fb->fab", qo, qo)
        C /= area[:, None, None]
        # a decrease's sliver faces give a few wild moduli (up to 30x the median):
        # the lattice's own mass floor hides them, an adaptive face would inherit them
        tr = np.trace(C, axis1=1, axis2=2)
        C *= np.minimum(1.0, MODULUS_CAP * np.median(tr) / np.maximum(tr, 1e-300))[:, None, None]
        out.append(C)
    remesher._moduli = out
    return out


def fit_edge_stiffness(d: np.ndarray, area: np.ndarray, C: np.ndarray) -> np.ndarray:
    """(F,3) N/m, the stiffness of each triangle's three edge springs so that
    together they store the membrane energy of C (F,3,3) over the triangle's
    area (F,) m^2 for every homogeneous strain, as nearly as three springs
    can: least squares on sum_e k_e q_e q_e^T = A C (Frobenius norm), with
    k >= 0 (an edge whose stiffness would be negative is dropped and the
    other two refitted). d (F,3,2) m the edges in the (course, wale) frame.
    Why per triangle: the stiffness then depends on the local shape of the
    mesh only, not on how edges happen to line up with the lattice, so a
    coarse and a fine region carry the same modulus (mesh independence);
    after van Gelder 1998, who fits springs to a triangle's membrane energy."""
    q = _membrane_q(d)
    M = np.einsum("fad,fbd->fab", q, q) ** 2               # <q_a q_a^T, q_b q_b^T>_F = (q_a . q_b)^2
    rhs = area[:, None] * np.einsum("fad,fde,fae->fa", q, C, q)
    active = np.ones(d.shape[:2], bool)
    k = np.zeros(d.shape[:2])
    for _ in range(3):
        Ma = np.where(active[:, :, None] & active[:, None, :], M, 0.0) + np.eye(3)[None] * (~active)[:, :, None]
        k = np.linalg.solve(Ma, np.where(active, rhs, 0.0)[..., None])[..., 0]
        neg = active & (k < 0)
        if not neg.any():
            break
        active &= ~neg
    return np.maximum(k, 0.0)


def course_frames(remesher: "GarmentRemesher", mesh: AdaptiveMesh):
    """Per chart of the mesh, (global face corners (f,3), edge vectors (f,3,2) m
    of each face's half-edges k -> k+1 in its own (course, wale) frame on the
    rest surface, rest areas (f,) m^2, unit course directions (f,3)). The course direction comes from the
    reference face under the face's material centroid, carried onto the rest
    triangle by the face's affine map u -> X."""
    if not hasattr(remesher, "course_dir"):
        remesher.course_dir = course_directions(remesher.garment, remesher.reference)
    out = []
    for ci, ch in enumerate(mesh.charts):
        gv = ch.vertex[ch.faces]
        P, U = mesh.X[gv], ch.u[ch.faces]                      # (f,3,3), (f,3,2)
        E3 = np.stack([P[:, 1] - P[:, 0], P[:, 2] - P[:, 0]], axis=2)      # (f,3,2)
        E2 = np.stack([U[:, 1] - U[:, 0], U[:, 2] - U[:, 0]], axis=2)      # (f,2,2)
        face, _ = rm.locate(remesher.ref_mesh[ci], U.mean(axis=1), grid=remesher.ref_grid[ci],
                            scan=remesher.scan)
        t = np.einsum("fij,fj->fi", E3, np.linalg.solve(E2, remesher.course_dir[ci][face][..., None])[..., 0])
        n = np.cross(E3[..., 0], E3[..., 1])
        area = 0.5 * np.linalg.norm(n, axis=1)
        n /= np.maximum(2.0 * area[:, None], 1e-300)
        t -= n * np.sum(t * n, axis=1, keepdims=True)
        t /= np.maximum(np.linalg.norm(t, axis=1, keepdims=True), 1e-300)
        b = np.cross(n, t)
        e = np.roll(P, -1, axis=1) - P                          # half-edge k: corner k -> k+1
        d = np.stack([np.einsum("fkd,fd->fk", e, t), np.einsum("fkd,fd->fk", e, b)], axis=2)
        out.append((gv, d, area, t))
    return out


def build_adaptive_cuboid(remesher: "GarmentRemesher", g: Garment, mesh: AdaptiveMesh, scene,
                          positions: np.ndarray | None = None):
    """The two-layer cuboid particle system (knit.cuboid's spring kinds) on an
    adaptive mesh: particles inner = vertex, outer = V + vertex; rest lengths
    from the rest geometry (mesh.X and its normals).

    In-plane springs are the mesh edges on each layer, classified by their
    angle to the course (< 22.5 deg course, > 67.5 deg wale, between: shear);
    their stiffness is fitted per triangle to the loop lattice's membrane
    modulus there (fit_edge_stiffness, lattice_moduli), so a homogeneous strain
    stores the lattice's energy per area whatever the mesh (no pair across an
    edge: the fit already carries the shear). Bending springs (the pair
    across each stretch edge) and the diagonal volumetric springs are scaled
    k (L_kind / L)^2 A_e / (w c), A_e the rest area beside the edge (doubled
    on a boundary); straight volumetric springs by the vertex's area.
    Masses from GarmentRemesher.masses, half per layer, floored as the
    lattice's are (knit.cuboid.lumped_mass) at MASS_FLOOR x the lattice's median
    particle mass, the total kept: a locked seam's crowded vertices would
    otherwise set the stability bound. Returns the builder."""
    from knit.cuboid import _stiffness
    from knit.particles import ParticleSystemBuilder, SpringType
    w, c_, t = scene.gauge.wale_spacing, scene.gauge.course_spacing, scene.gauge.thickness
    X, F = mesh.X, mesh.faces
    nv = mesh.vertex_count
    N = rm._vertex_normals(X, F)
    P = np.concatenate([X, X + t * N])
    mass = 0.5 * remesher.masses(mesh)
    springs = []                                     # (i, j, rest, k, kind); the masses' floor needs them
    con = rm.connectivity(F, nv)
    e = con.edges
    opp = con.opposite(F)
    key = e[:, 0] * nv + e[:, 1]                               # sorted (connectivity's order)
    moduli = lattice_moduli(remesher, scene)
    k_edge = np.zeros(len(e))
    cosang = np.zeros(len(e))
    for ci, (gv, d, area, _) in enumerate(course_frames(remesher, mesh)):
        ref_face, _ = rm.locate(remesher.ref_mesh[ci], mesh.charts[ci].u[mesh.charts[ci].faces].mean(axis=1),
                                grid=remesher.ref_grid[ci], scan=remesher.scan)
        kf = fit_edge_stiffness(d, area, moduli[ci][ref_face])
        a, bb = gv, np.roll(gv, -1, axis=1)
        idx = np.searchsorted(key, (np.minimum(a, bb) * nv + np.maximum(a, bb)).ravel())
        np.add.at(k_edge, idx, kf.ravel())
        cosang[idx] = (np.abs(d[..., 0]) / np.maximum(np.linalg.norm(d, axis=2), 1e-300)).ravel()
    kind = np.where(cosang > np.cos(np.radians(22.5)), SpringType.STRETCH_COURSE,
                    np.where(cosang < np.cos(np.radians(67.5)), SpringType.STRETCH_WALE, SpringType.SHEAR))
    f0 = con.edge_faces[:, 0]
    area_f = 0.5 * np.linalg.norm(np.cross(X[F[:, 1]] - X[F[:, 0]], X[F[:, 2]] - X[F[:, 0]]), axis=1)
    A_e = np.where(con.boundary, 2.0 * area_f[f0], area_f[f0] + area_f[np.maximum(con.edge_faces[:, 1], 0)])
    L = np.linalg.norm(X[e[:, 1]] - X[e[:, 0]], axis=1)
    L_kind = np.where(kind == SpringType.STRETCH_COURSE, w,
                      np.where(kind == SpringType.STRETCH_WALE, c_, float(np.hypot(w, c_))))
    k_of = _stiffness(scene)
    scale = L_kind ** 2 / L ** 2 * A_e / (w * c_)
    rest = lambda i, j: np.linalg.norm(P[j] - P[i], axis=1)
    across = (opp[:, 0] >= 0) & (opp[:, 1] >= 0)
    stretch = kind != SpringType.SHEAR
    live = k_edge > 0
    ij = np.concatenate([e[live], e[live] + nv])
    kind2 = np.concatenate([kind[live], kind[live]])
    k_edge *= mode_factor(remesher, scene, (P, F, course_frames(remesher, mesh), ij,
                                            np.concatenate([k_edge[live]] * 2)), kind2)
    for layer in (0, nv):
        for kd in (SpringType.STRETCH_COURSE, SpringType.STRETCH_WALE, SpringType.SHEAR):
            s = (kind == kd) & live
            i, j = e[s, 0] + layer, e[s, 1] + layer
            springs.append((i, j, rest(i, j), k_edge[s], kd))
        s = stretch & across
        i, j = opp[s, 0] + layer, opp[s, 1] + layer
        springs.append((i, j, rest(i, j), k_of[SpringType.BENDING] * scale[s], SpringType.BENDING))
    va = np.zeros(nv)
    for k in range(3):
        np.add.at(va, F[:, k], area_f / 3.0)
    vs = va / (w * c_)                                  # a lattice vertex owns one cell
    i = np.arange(nv)
    springs.append((i, i + nv, rest(i, i + nv), k_of[SpringType.VOLUMETRIC] * vs, SpringType.VOLUMETRIC))
    for a_, c2 in ((e[stretch, 0], e[stretch, 1]), (e[stretch, 1], e[stretch, 0])):
        kk = k_of[SpringType.VOLUMETRIC_DIAGONAL] * scale[stretch]
        springs.append((a_, c2 + nv, rest(a_, c2 + nv), kk, SpringType.VOLUMETRIC_DIAGONAL))
    # the stability bound: no particle stiffer for its mass than the lattice's
    # stiffest (knit.particles.stable_dt's Gershgorin rates), besides the floor
    ij = np.concatenate([np.stack([sp_[0], sp_[1]], 1) for sp_ in springs])
    kk = np.concatenate([sp_[3] for sp_ in springs])
    ksum = np.bincount(ij.ravel(), weights=np.repeat(kk, 2), minlength=2 * nv)
    csum = np.bincount(ij.ravel(), minlength=2 * nv) * scene.material.damping
    w2, gmax = remesher.lattice_rates(scene)
    mass = np.concatenate([mass, mass])
    floor = np.maximum(remesher.mass_floor, np.maximum(2.0 * ksum / w2, 2.0 * csum / max(gmax, 1e-300)))
    b = ParticleSystemBuilder()
    b.add_particles(P if positions is None else positions, floor_masses(mass, floor))
    for i, j, r, k, kd in springs:
        b.add_springs(i, j, r, k, kd)
    b.pair_layers(nv)          # inner i and outer nv + i, as knit.cuboid pairs them
    return b


def floor_masses(mass: np.ndarray, floor: np.ndarray) -> np.ndarray:
    """(N,) kg, masses raised to floor (N,) where below it, the total kept by
    taking the difference from the others in proportion (a few passes)."""
    total = mass.sum()
    m = mass.copy()
    for _ in range(4):
        m = np.maximum(m, floor)
        free = m > floor
        extra = m.sum() - total
        if extra <= 1e-15 * total or not free.any():
            break
        m[free] -= extra * m[free] / m[free].sum()
    return m


def mode_energies(x: np.ndarray, faces: np.ndarray, frames: list, ij: np.ndarray, k: np.ndarray,
                  group: np.ndarray, groups: int) -> np.ndarray:
    """(3, groups) sum of k q_s^2 over springs ij (M,2) (particles: vertex, or
    V + vertex on the outer layer) per group (M,), for the uniform strains
    s = course, wale, shear in each spring's own frame (the course frame of
    its first vertex: the mean of its faces' courses, from `frames`, a
    course_frames result). x (2V,3) the particles at rest."""
    V = len(x) // 2
    t = np.zeros((V, 3))
    for gv, _, area, tf in frames:
        for c in range(3):
            np.add.at(t, gv[:, c], area[:, None] * tf)
    n = rm._vertex_normals(x[:V], faces)
    t -= n * np.sum(t * n, axis=1, keepdims=True)
    t /= np.maximum(np.linalg.norm(t, axis=1, keepdims=True), 1e-300)
    b = np.cross(n, t)
    v = ij[:, 0] % V
    e = x[ij[:, 1]] - x[ij[:, 0]]
    q = _membrane_q(np.stack([np.sum(e * t[v], 1), np.sum(e * b[v], 1)], axis=1))
    return np.stack([np.bincount(group, weights=k * q[:, s] ** 2, minlength=groups) for s in range(3)])


def mode_factor(remesher, scene, ada: tuple, kind: np.ndarray) -> float:
    """One factor on the fitted in-plane stiffness so the whole mesh stores the
    loop lattice's stretch and shear energy summed over a uniform course,
    wale and shear strain (each spring's own frame). Why: three springs
    cannot hold a lattice cell's modulus exactly (it has four constants), so
    the per-triangle fit comes out about 15 % soft on any mesh; one factor
    takes that out (per mode factors, a 3x3 solve, overfit the frames and
    made a twist 1.33x stiffer). `ada` the adaptive (x, faces, frames, ij, k)
    of those springs; clamped to [0.5, 2]."""
    if getattr(remesher, "_mode_target", None) is None:
        from knit.cuboid import build_cuboid
        from knit.particles import SpringType
        h = build_cuboid(remesher.garment, scene).arrays()
        s = h.spring_kind <= SpringType.SHEAR
        remesher._mode_target = mode_energies(
            h.x, remesher.garment.faces, course_frames(remesher, remesher.uniform),
            h.spring_ij[s].astype(np.int64), h.spring_k[s], np.zeros(int(s.sum()), np.int64), 1)[:, 0]
    E = mode_energies(*ada, kind, 3)                     # (mode, kind)
    return float(np.clip(remesher._mode_target.sum() / E.sum(), 0.5, 2.0))
