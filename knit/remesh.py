"""Adaptive anisotropic remeshing (paper Fig. 6 and eq. 4), after Narain, Samii
and O'Brien 2012, "Adaptive anisotropic remeshing for cloth simulation".

Geometry only: numpy in, numpy out, nothing about springs or Taichi. The
caller rebuilds its particle system from the new mesh (knit/cuboid.py builds
springs on any triangle mesh) and re-embeds its loops with `locate`.

Material space is the plane of `u` (m): (wale * w, course * c). Every size
decision is made there, through a per-vertex tension (sizing) tensor R_i, a
symmetric positive 2x2 matrix in 1/m^2. For an edge ij with material vector
u_ij = u_j - u_i, the action factor (paper eq. 4)

    F_ij = u_ij^T ((R_i + R_j) / 2) u_ij

is its squared length measured in the metric R: F_ij > 1 means the edge is too
long to show the detail the tensor asks for. R = I / h^2 asks for edges of
length h in every direction; eigenvalues 1/a^2, 1/b^2 ask for a-long edges
along the first eigenvector and b-long ones along the second.

One `remesh` pass (Narain et al. 2012, sec. 4):
  split    every edge with F > 1, largest first, in independent sets (no two
           splits in one sweep share a face), each sweep followed by flips;
  flip     interior edges to the anisotropic Delaunay triangulation of the
           metric, never inverting a triangle in material space;
  collapse an edge only if every edge it creates has F <= 1 - margin, no
           triangle inverts in material space or turns over (> 90 degrees) in
           world space, and the link condition keeps the surface manifold;
           boundary vertices slide only along a straight stretch of the
           boundary, and boundary corners stay.
Passes repeat until every F <= 1 (or `max_passes`).

The mesh must be a planar embedding in material space: every face counter-
clockwise in u, no overlaps. A closed tube (a garment ring) has to be cut
along a seam first; its material coordinates wrap around.
"""
from __future__ import annotations

import enum
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
from scipy.spatial import cKDTree


class Layer(enum.IntEnum):
    """Region layer of a vertex (DESIGN.md part 6)."""
    TIGHT = 0
    FLOATING = 1
    LOOSE = 2


class Origin(enum.IntEnum):
    """How a vertex of a remeshed mesh relates to the mesh it came from."""
    VERTEX = 0   # it is old vertex origin_vertices[i, 0]
    EDGE = 1     # on old edge (a, b) = origin_vertices[i, :2] at t = origin_weights[i, 1]
    FACE = 2     # inside old face with corners origin_vertices[i], weights origin_weights[i]


# A triangle is degenerate below this ratio of twice its area to the sum of
# its squared edge lengths (about the sine of its smallest angle / 3).
_MIN_SHAPE = 1e-9
# A boundary vertex is a corner when the boundary turns there by more than this sine.
_CORNER_SIN = 1e-9
# Flip only edges that break the Delaunay criterion by more than this (the
# sine of the excess angle); cocircular quads (every cell of a regular grid) stay.
_FLIP_TOL = 1e-6


# ---------------------------------------------------------------- mesh and connectivity

@dataclass
class Connectivity:
    """Edges of a consistently oriented manifold triangle mesh.

    edges       (E,2) int64 vertex ids, i < j
    face_edges  (F,3) int64 edge of half-edge k of each face (faces[f,k] -> faces[f,k+1])
    edge_faces  (E,2) int64 the face on each side, -1 where there is none (side 1 on the boundary)
    edge_slot   (E,2) int64 which half-edge k of that face the edge is, -1 where none
    """
    edges: np.ndarray
    face_edges: np.ndarray
    edge_faces: np.ndarray
    edge_slot: np.ndarray

    @property
    def boundary(self) -> np.ndarray:
        """(E,) bool, edges with a single face."""
        return self.edge_faces[:, 1] < 0

    def opposite(self, faces: np.ndarray) -> np.ndarray:
        """(E,2) int64, the vertex across the edge in each of its faces, -1 where none."""
        out = -np.ones_like(self.edge_faces)
        for s in (0, 1):
            ok = self.edge_faces[:, s] >= 0
            f, k = self.edge_faces[ok, s], self.edge_slot[ok, s]
            out[ok, s] = faces[f, (k + 2) % 3]
        return out


def connectivity(faces: np.ndarray, vertex_count: int) -> Connectivity:
    """Edges and edge-face adjacency. Raises ValueError on an edge with more
    than two faces or two faces that disagree on orientation."""
    faces = np.asarray(faces, np.int64)
    a = faces.reshape(-1)
    b = faces[:, [1, 2, 0]].reshape(-1)
    key = np.minimum(a, b) * vertex_count + np.maximum(a, b)
    # one stable sort: the half-edges by edge, each edge's in face order
    order = np.argsort(key, kind="stable")
    ks = key[order]
    first = np.ones(len(order), bool)
    first[1:] = ks[1:] != ks[:-1]
    if len(order) and np.diff(np.r_[np.flatnonzero(first), len(order)]).max() > 2:
        raise ValueError("non-manifold mesh: an edge has more than two faces")
    uniq = ks[first]
    edge_of = np.cumsum(first) - 1                  # edge id of each sorted half-edge
    inv = np.empty(len(order), np.int64)
    inv[order] = edge_of
    edges = np.stack([uniq // vertex_count, uniq % vertex_count], axis=1)
    he = -np.ones((len(edges), 2), np.int64)
    he[edge_of[first], 0] = order[first]
    he[edge_of[~first], 1] = order[~first]
    two = he[:, 1] >= 0
    if np.any(a[he[two, 0]] != b[he[two, 1]]):
        raise ValueError("faces are not consistently oriented")
    slot = np.where(he >= 0, he % 3, -1)
    return Connectivity(edges, inv.reshape(-1, 3), np.where(he >= 0, he // 3, -1), slot)


@dataclass
class RemeshMesh:
    """A triangle mesh with material coordinates, what remeshing works on.

    x      (V,3) float64 m, world positions
    u      (V,2) float64 m, material coordinates (wale * w, course * c)
    v      (V,3) float64 m/s, velocities
    faces  (F,3) int64, counter-clockwise in material space (positive signed area in u)
    """
    x: np.ndarray
    u: np.ndarray
    v: np.ndarray
    faces: np.ndarray

    def __post_init__(self):
        self.x = np.asarray(self.x, np.float64).reshape(-1, 3)
        self.u = np.asarray(self.u, np.float64).reshape(-1, 2)
        self.v = np.zeros_like(self.x) if self.v is None else np.asarray(self.v, np.float64).reshape(-1, 3)
        self.faces = np.asarray(self.faces, np.int64).reshape(-1, 3)

    @property
    def vertex_count(self) -> int:
        return len(self.u)

    def connectivity(self) -> Connectivity:
        return connectivity(self.faces, self.vertex_count)

    def edges(self) -> np.ndarray:
        """(E,2) int64 unique edges, i < j."""
        return self.connectivity().edges

    def material_areas(self) -> np.ndarray:
        """(F,) signed face areas in material space, m^2 (positive: counter-clockwise)."""
        return 0.5 * _cross2(self.u, self.faces)

    def vertex_normals(self) -> np.ndarray:
        """(V,3) area-weighted unit world normals (orientation follows the faces)."""
        return _vertex_normals(self.x, self.faces)

    def boundary_vertices(self) -> np.ndarray:
        """(V,) bool, vertices on a boundary edge."""
        c = self.connectivity()
        out = np.zeros(self.vertex_count, bool)
        out[c.edges[c.boundary].ravel()] = True
        return out


def mesh_problems(mesh: RemeshMesh) -> list[str]:
    """Consistency check (ARCSim runs one after every stage): empty when the
    mesh is manifold, oriented, positive in material space and has no unused
    or out-of-range vertices."""
    out = []
    f = mesh.faces
    if len(f) and (f.min() < 0 or f.max() >= mesh.vertex_count):
        return ["face index out of range"]
    if np.any((f[:, 0] == f[:, 1]) | (f[:, 1] == f[:, 2]) | (f[:, 2] == f[:, 0])):
        out.append("face with a repeated vertex")
    try:
        mesh.connectivity()
    except ValueError as e:
        out.append(str(e))
    if np.any(mesh.material_areas() <= 0):
        out.append(f"{int(np.sum(mesh.material_areas() <= 0))} faces not counter-clockwise in material space")
    if np.any(np.bincount(f.ravel(), minlength=mesh.vertex_count) == 0):
        out.append("unused vertex")
    return out


def _cross2(u: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Twice the signed material-space area of each face."""
    a, b, c = u[faces[:, 0]], u[faces[:, 1]], u[faces[:, 2]]
    return _wedge(b - a, c - a)


def _inv2(A: np.ndarray) -> np.ndarray:
    """Inverses of (...,2,2) matrices in closed form (numpy's batched inv is slow for 2x2)."""
    det = A[..., 0, 0] * A[..., 1, 1] - A[..., 0, 1] * A[..., 1, 0]
    out = np.empty_like(A)
    out[..., 0, 0], out[..., 1, 1] = A[..., 1, 1] / det, A[..., 0, 0] / det
    out[..., 0, 1], out[..., 1, 0] = -A[..., 0, 1] / det, -A[..., 1, 0] / det
    return out


def _wedge(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    return p[..., 0] * q[..., 1] - p[..., 1] * q[..., 0]


def _vertex_normals(x: np.ndarray, faces: np.ndarray) -> np.ndarray:
    fn = np.cross(x[faces[:, 1]] - x[faces[:, 0]], x[faces[:, 2]] - x[faces[:, 0]])
    n = np.zeros_like(x)
    for k in range(3):
        np.add.at(n, faces[:, k], fn)
    return n / (np.linalg.norm(n, axis=1, keepdims=True) + 1e-300)


def _vertex_faces(faces: np.ndarray, vertex_count: int) -> tuple[np.ndarray, np.ndarray]:
    """Vertex -> incident faces as CSR: faces of vertex i are face[start[i]:start[i+1]]."""
    flat = faces.reshape(-1)
    order = np.argsort(flat, kind="stable")
    start = np.zeros(vertex_count + 1, np.int64)
    start[1:] = np.cumsum(np.bincount(flat, minlength=vertex_count))
    return order // 3, start


def _expand(start: np.ndarray, ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For CSR rows `ids`: (row number in ids, position in the CSR data) of every entry."""
    cnt = start[ids + 1] - start[ids]
    rep = np.repeat(np.arange(len(ids)), cnt)
    off = np.arange(len(rep)) - np.repeat(np.cumsum(cnt) - cnt, cnt)
    return rep, start[ids][rep] + off


def _shape_ok(p0: np.ndarray, p1: np.ndarray, p2: np.ndarray) -> np.ndarray:
    """Counter-clockwise and not degenerate, for triangles (..., 2) in material space."""
    a2 = _wedge(p1 - p0, p2 - p0)
    s = np.sum((p1 - p0) ** 2, -1) + np.sum((p2 - p1) ** 2, -1) + np.sum((p0 - p2) ** 2, -1)
    return a2 > _MIN_SHAPE * s


# ---------------------------------------------------------------- tension field

def tension_field(mesh: RemeshMesh, *, curvature_weight: float, velocity_weight: float,
                  min_edge: float, max_edge: float, layer: np.ndarray | None = None,
                  layer_scale: tuple = (1.0, 0.5, 2.0), normals: np.ndarray | None = None,
                  metric: np.ndarray | None = None, max_aspect: float | None = None) -> np.ndarray:
    """Per-vertex tension tensor R_i, (V,2,2) float64 in 1/m^2, in material coordinates.

    Per face, with the material Jacobian D_u = [u1-u0, u2-u0]:
      curvature  grad_u n = [n1-n0, n2-n0] D_u^-1   (3x2, 1/m; the shape operator
                 pulled back to material space, from vertex-normal differences)
                 M_curv = curvature_weight^2 (grad_u n)^T grad_u n
                 curvature_weight (1/rad) is 1 / the normal turn one edge may span
      velocity   grad_u v = [v1-v0, v2-v0] D_u^-1   (3x2, 1/s)
                 M_vel = velocity_weight^2 (grad_u v)^T grad_u v
                 velocity_weight (s) is 1 / the velocity difference (m/s per m of
                 material) one edge may span
    M_f = M_curv + M_vel (Narain et al. 2012, sec. 3), averaged to the vertices
    weighted by material area. The eigenvalues are clamped to
    [1/max_edge^2, 1/min_edge^2]: no edge longer than max_edge (m) survives,
    and no edge of length <= min_edge (one loop) is ever split. `layer` (V,)
    int Layer multiplies each vertex's clamped tensor by layer_scale[layer]
    (tight, floating, loose): > 1 refines (loose, rich in folds), < 1
    coarsens (floating, near rigid) where the shape asks for more than
    max_edge; the result is clamped again.

    `normals` (V,3) replaces the mesh's own vertex normals (a chart cut from a
    larger surface has one-sided normals on its cut). `metric` (V,2,2), the
    rest surface's first fundamental form in these coordinates (world length^2
    = u^T G u), makes the clamp act on world lengths (`clamp_in_metric`);
    max_aspect bounds the anisotropy (see `clamp_tensor`).
    """
    u, f = mesh.u, mesh.faces
    du = np.stack([u[f[:, 1]] - u[f[:, 0]], u[f[:, 2]] - u[f[:, 0]]], axis=2)     # (F,2,2)
    du_inv = _inv2(du)
    m_face = np.zeros((len(f), 2, 2))
    nrm = mesh.vertex_normals() if normals is None else np.asarray(normals, np.float64)
    for field_, weight in ((nrm, curvature_weight), (mesh.v, velocity_weight)):
        if weight == 0.0:
            continue
        d = np.stack([field_[f[:, 1]] - field_[f[:, 0]], field_[f[:, 2]] - field_[f[:, 0]]], axis=2)
        g = d @ du_inv                                                                # (F,3,2)
        m_face += weight ** 2 * np.einsum("fki,fkj->fij", g, g)
    area = np.abs(0.5 * _wedge(du[:, :, 0], du[:, :, 1]))
    R = np.zeros((mesh.vertex_count, 2, 2))
    w = np.zeros(mesh.vertex_count)
    for k in range(3):
        np.add.at(R, f[:, k], area[:, None, None] * m_face)
        np.add.at(w, f[:, k], area)
    R /= np.maximum(w, 1e-300)[:, None, None]
    lo, hi = 1.0 / max_edge ** 2, 1.0 / min_edge ** 2
    clamp = ((lambda T: clamp_in_metric(T, metric, lo, hi, max_aspect)) if metric is not None
             else (lambda T: clamp_tensor(T, lo, hi, max_aspect)))
    if layer is not None:
        # clamped first, so a loose layer refines even where the shape asks for
        # nothing finer than max_edge; clamped again, so nothing leaves the bounds
        R = clamp(R) * np.asarray(layer_scale, np.float64)[np.asarray(layer)][:, None, None]
    return clamp(R)


def clamp_in_metric(R: np.ndarray, G: np.ndarray, lo: float, hi: float,
                    max_aspect: float | None = None) -> np.ndarray:
    """clamp_tensor measured in the metric G (...,2,2) (world length^2 =
    u^T G u): R is taken to G^-1/2 R G^-1/2, where lengths are world lengths,
    clamped there and brought back, so the bounds lo, hi are on world edges."""
    lam, Q = np.linalg.eigh(0.5 * (G + np.swapaxes(G, -1, -2)))
    lam = np.maximum(lam, 1e-300)
    half = np.einsum("...ik,...k,...jk->...ij", Q, np.sqrt(lam), Q)
    ihalf = np.einsum("...ik,...k,...jk->...ij", Q, 1.0 / np.sqrt(lam), Q)
    Rw = clamp_tensor(ihalf @ R @ ihalf, lo, hi, max_aspect)
    return half @ Rw @ half


def surface_metric(X: np.ndarray, u: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(V,2,2) first fundamental form G = J^T J of the map u -> X (J = dX/du
    per face, 3x2), averaged to the vertices by material area: a material
    vector du has world length sqrt(du^T G du)."""
    f = faces
    du = np.stack([u[f[:, 1]] - u[f[:, 0]], u[f[:, 2]] - u[f[:, 0]]], axis=2)
    dx = np.stack([X[f[:, 1]] - X[f[:, 0]], X[f[:, 2]] - X[f[:, 0]]], axis=2)
    J = dx @ _inv2(du)
    Gf = np.einsum("fki,fkj->fij", J, J)
    area = np.abs(0.5 * _wedge(du[:, :, 0], du[:, :, 1]))
    G = np.zeros((len(u), 2, 2))
    w = np.zeros(len(u))
    for k in range(3):
        np.add.at(G, f[:, k], area[:, None, None] * Gf)
        np.add.at(w, f[:, k], area)
    return G / np.maximum(w, 1e-300)[:, None, None]


def clamp_tensor(R: np.ndarray, lo: float, hi: float, max_aspect: float | None = None) -> np.ndarray:
    """Symmetrise R (...,2,2) and clamp its eigenvalues to [lo, hi]; with
    max_aspect, also raise the smaller one to at least larger / max_aspect^2,
    so no element is asked to be more than max_aspect times longer one way
    than the other (Narain et al. 2012 bound the aspect ratio likewise)."""
    R = 0.5 * (R + np.swapaxes(R, -1, -2))
    lam, Q = np.linalg.eigh(R)
    lam = np.clip(lam, lo, hi)
    if max_aspect is not None:
        lam = np.maximum(lam, lam[..., -1:] / max_aspect ** 2)
    return np.einsum("...ik,...k,...jk->...ij", Q, lam, Q)


def edge_metric(R_i: np.ndarray, R_j: np.ndarray, u_ij: np.ndarray) -> np.ndarray:
    """Action factor F_ij = u_ij^T ((R_i + R_j)/2) u_ij (paper eq. 4), over (...,2,2)
    tensors and (...,2) material edge vectors; dimensionless."""
    M = 0.5 * (R_i + R_j)
    d0, d1 = u_ij[..., 0], u_ij[..., 1]
    return M[..., 0, 0] * d0 * d0 + (M[..., 0, 1] + M[..., 1, 0]) * d0 * d1 + M[..., 1, 1] * d1 * d1


# ---------------------------------------------------------------- the three operations

@dataclass
class _State:
    """The mesh being remeshed, plus what rides along: R (V,2,2), the old
    vertex each vertex is (src, -1 for a vertex made by a split), and `dirty`
    (V,) bool, vertices whose star changed since collapses were last checked
    (a collapse found invalid stays invalid until a or b turns dirty), and
    `locked` (V,) bool, vertices that must survive unchanged (a seam shared
    with another chart)."""
    x: np.ndarray
    u: np.ndarray
    v: np.ndarray
    R: np.ndarray
    src: np.ndarray
    faces: np.ndarray
    dirty: np.ndarray
    locked: np.ndarray = None     # (V,) bool: never collapsed; no boundary edge between two split

    def touch(self, faces: np.ndarray) -> None:
        self.dirty[self.faces[faces].ravel()] = True

    def metric(self, edges: np.ndarray) -> np.ndarray:
        i, j = edges[:, 0], edges[:, 1]
        return edge_metric(self.R[i], self.R[j], self.u[j] - self.u[i])


class _Claims:
    """The faces each candidate operation claims, as Python lists for the greedy scan."""

    def __init__(self, claim_rep: np.ndarray, claim_face: np.ndarray):
        srt = np.argsort(claim_rep, kind="stable")
        start = np.zeros(int(claim_rep.max(initial=-1)) + 2, np.int64)
        start[1:] = np.cumsum(np.bincount(claim_rep))
        self.faces = claim_face[srt].tolist()
        self.start = start.tolist()


def _greedy_independent(order: np.ndarray, claims: _Claims, taken: set | None = None) -> np.ndarray:
    """Candidates taken greedily in `order` (best first), each only if none of the
    faces it claims is in `taken` or claimed by one taken before: a maximal
    independent set, so the operations of one sweep touch disjoint faces.
    `taken` (a set of face ids) grows by the faces claimed. A Python loop (numpy
    has no sequential scan) over C-level set operations."""
    taken = set() if taken is None else taken
    faces, start = claims.faces, claims.start
    out = []
    for c in order.tolist():
        fs = faces[start[c]:start[c + 1]]
        if taken.isdisjoint(fs):
            taken.update(fs)
            out.append(c)
    return np.asarray(out, np.int64)


def split_position(x0, x1, n0, n1):
    """World position of a new vertex on edge x0-x1 (Narain et al. 2012 place it
    by a quadratic surface estimate): the midpoint moved along the mean normal by
    the sagitta of the circle through both ends whose normals are n0, n1. Its
    curvature kappa = d.(n1 - n0) / |d|^2 is exact for a circle in the plane of
    d and the normals (kappa = 1/r on a cylinder edge across the axis); the
    sagitta of a chord of half-length h is kappa h^2 / (1 + sqrt(1 - kappa^2 h^2))."""
    d = x1 - x0
    L2 = np.maximum(np.sum(d * d, -1), 1e-300)
    kappa = np.sum(d * (n1 - n0), -1) / L2
    h2 = 0.25 * L2
    s = kappa * h2 / (1.0 + np.sqrt(np.maximum(1.0 - kappa ** 2 * h2, 0.0)))
    nm = n0 + n1
    nm /= np.maximum(np.linalg.norm(nm, axis=-1, keepdims=True), 1e-300)
    return 0.5 * (x0 + x1) + s[..., None] * nm


def _split_sweep(st: _State) -> np.ndarray:
    """Split an independent set of the edges with F > 1, largest first. Each
    face holds at most one split edge, so it becomes two faces in place and
    orientation carries over. Returns the ids of the faces made or changed."""
    con = connectivity(st.faces, len(st.u))
    Fe = st.metric(con.edges)
    split_ok = Fe > 1.0
    if st.locked is not None:          # a locked boundary is shared: both sides must agree
        split_ok &= ~(con.boundary & st.locked[con.edges[:, 0]] & st.locked[con.edges[:, 1]])
    cand = np.nonzero(split_ok)[0]
    if len(cand) == 0:
        return np.zeros(0, np.int64)
    ef = con.edge_faces[cand]
    side = ef >= 0
    rep = np.repeat(np.arange(len(cand)), side.sum(axis=1))
    sel = cand[_greedy_independent(np.argsort(-Fe[cand], kind="stable"), _Claims(rep, ef[side]))]
    i, j = con.edges[sel, 0], con.edges[sel, 1]
    n = _vertex_normals(st.x, st.faces)
    nv = len(st.u)
    new = nv + np.arange(len(sel))
    st.x = np.concatenate([st.x, split_position(st.x[i], st.x[j], n[i], n[j])])
    st.u = np.concatenate([st.u, 0.5 * (st.u[i] + st.u[j])])
    st.v = np.concatenate([st.v, 0.5 * (st.v[i] + st.v[j])])
    st.R = np.concatenate([st.R, 0.5 * (st.R[i] + st.R[j])])
    st.src = np.concatenate([st.src, -np.ones(len(sel), np.int64)])
    st.dirty = np.concatenate([st.dirty, np.ones(len(sel), bool)])
    if st.locked is not None:
        st.locked = np.concatenate([st.locked, np.zeros(len(sel), bool)])
    mid = -np.ones(len(con.edges), np.int64)
    mid[sel] = new
    fm = mid[con.face_edges]                                      # (F,3)
    hit = np.nonzero(fm.max(axis=1) >= 0)[0]
    k = np.argmax(fm[hit], axis=1)
    m = fm[hit, k]
    p0 = st.faces[hit, k]
    p1 = st.faces[hit, (k + 1) % 3]
    p2 = st.faces[hit, (k + 2) % 3]
    faces = st.faces.copy()
    faces[hit] = np.stack([p0, m, p2], axis=1)
    nf = len(faces)
    st.faces = np.concatenate([faces, np.stack([m, p1, p2], axis=1)])
    changed = np.concatenate([hit, nf + np.arange(len(hit))])
    st.touch(changed)
    return changed


def _quad(f: np.ndarray, con: "Connectivity", e: np.ndarray):
    """The two faces of interior edges e and their quad: (f0, f1, i, j, k, l),
    edge i-j, k across it in f0 = (i, j, k), l across it in f1."""
    f0, k0 = con.edge_faces[e, 0], con.edge_slot[e, 0]
    f1, k1 = con.edge_faces[e, 1], con.edge_slot[e, 1]
    i, j, k = f[f0, k0], f[f0, (k0 + 1) % 3], f[f0, (k0 + 2) % 3]
    return f0, f1, i, j, k, f[f1, (k1 + 2) % 3]


def _edge_is_new(con: "Connectivity", nv: int, k: np.ndarray, l: np.ndarray) -> np.ndarray:
    """(n,) bool: no edge k-l exists yet (one could only off a planar embedding)."""
    keys = con.edges[:, 0] * nv + con.edges[:, 1]
    kl = np.minimum(k, l) * nv + np.maximum(k, l)
    pos = np.clip(np.searchsorted(keys, kl), 0, len(keys) - 1)
    return keys[pos] != kl


def _apply_flips(st: "_State", f: np.ndarray, quad, c: np.ndarray, priority: np.ndarray) -> np.ndarray:
    """Flip the candidate edges c of `quad` (_quad's tuple) that share no face,
    lowest `priority` first (greedy independent set): i-j becomes k-l, the
    faces (k, i, l) and (l, j, k) in place of f0, f1. Returns the flipped ones."""
    f0, f1, i, j, k, l = quad
    rep = np.repeat(np.arange(len(c)), 2)
    claim = np.stack([f0[c], f1[c]], axis=1).ravel()
    pick = c[_greedy_independent(np.argsort(priority[c], kind="stable"), _Claims(rep, claim))]
    faces = f.copy()
    faces[f0[pick]] = np.stack([k[pick], i[pick], l[pick]], axis=1)
    faces[f1[pick]] = np.stack([l[pick], j[pick], k[pick]], axis=1)
    st.faces = faces
    return pick


def delaunay_violation(ui, uj, uk, ul, M):
    """Narain et al. 2012, sec. 4.2: edge ij between faces (i, j, k) and (j, i, l)
    is anisotropically Delaunay in the metric M when the angles at k and l, both
    measured in M, sum to at most pi. Returns sin(angle_k + angle_l) (negative:
    flip), the angles computed in the metric so the value is scale free."""
    def angle(p, q):                                              # sin, cos of the angle p..q in M
        dot = np.einsum("...i,...ij,...j->...", p, M, q)
        cr = np.sqrt(np.maximum(np.linalg.det(M), 0.0)) * _wedge(p, q)
        norm = np.sqrt(np.einsum("...i,...ij,...j->...", p, M, p) * np.einsum("...i,...ij,...j->...", q, M, q))
        norm = np.maximum(norm, 1e-300)
        return cr / norm, dot / norm
    sk, ck = angle(ui - uk, uj - uk)
    sl, cl = angle(uj - ul, ui - ul)
    return sk * cl + ck * sl


def _flip_sweep(st: _State, guard: bool = False, near: np.ndarray | None = None) -> np.ndarray:
    """Flip an independent set of the edges that break the Delaunay criterion,
    worst first, where the flip keeps both new triangles counter-clockwise.
    Only edges of the faces `near` (ids) are tested; None tests all.
    `guard`: never trade an edge for one that must be split. After collapses
    this breaks a cycle: with R varying, the four-vertex tensor of the flip test
    and the two-vertex one of F disagree, so split -> collapse -> flip could
    repeat forever. Returns the ids of the flipped faces."""
    f = st.faces
    con = connectivity(f, len(st.u))
    inner = ~con.boundary
    if near is not None:
        mark = np.zeros(len(f), bool)
        mark[near] = True
        inner &= mark[con.edge_faces[:, 0]] | mark[np.maximum(con.edge_faces[:, 1], 0)]
    e = np.nonzero(inner)[0]
    f0, f1, i, j, k, l = _quad(f, con, e)
    u = st.u
    M = 0.25 * (st.R[i] + st.R[j] + st.R[k] + st.R[l])
    bad = delaunay_violation(u[i], u[j], u[k], u[l], M)
    ok = (bad < -_FLIP_TOL) & _shape_ok(u[k], u[i], u[l]) & _shape_ok(u[l], u[j], u[k])
    if guard:
        F_kl = edge_metric(st.R[k], st.R[l], u[l] - u[k])
        ok &= F_kl <= np.maximum(1.0, edge_metric(st.R[i], st.R[j], u[j] - u[i]))
    ok &= _edge_is_new(con, len(u), k, l)
    if not ok.any():
        return np.zeros(0, np.int64)
    pick = _apply_flips(st, f, (f0, f1, i, j, k, l), np.nonzero(ok)[0], bad)
    changed = np.concatenate([f0[pick], f1[pick]])
    st.touch(changed)
    return changed


def _flip_until_delaunay(st: _State, guard: bool = False, near: np.ndarray | None = None,
                         max_sweeps: int = 64) -> int:
    """Flip sweeps until none flips; each sweep after the first tests only the
    edges of the faces the previous one flipped."""
    total = 0
    for _ in range(max_sweeps):
        near = _flip_sweep(st, guard, near)
        total += len(near) // 2
        if len(near) == 0:
            break
    return total


def _quality_flips(st: _State, min_sine: float, max_sweeps: int = 16) -> int:
    """Flip interior edges of triangles with an angle below the bound where the
    flip raises the smaller of the two triangles' smallest angles (in material
    space) and makes no edge with F > 1: the metric's Delaunay flips leave a
    few slivers where the tensor is anisotropic. Returns the flips made."""
    total = 0
    for _ in range(max_sweeps):
        f = st.faces
        con = connectivity(f, len(st.u))
        u = st.u
        fs = _min_sine(u[f[:, 0]], u[f[:, 1]], u[f[:, 2]])
        e = np.nonzero(~con.boundary)[0]
        f0, f1 = con.edge_faces[e, 0], con.edge_faces[e, 1]
        e = e[(fs[f0] < min_sine) | (fs[f1] < min_sine)]
        if len(e) == 0:
            break
        f0, f1, i, j, k, l = _quad(f, con, e)
        before = np.minimum(fs[f0], fs[f1])
        after = np.minimum(_min_sine(u[k], u[i], u[l]), _min_sine(u[l], u[j], u[k]))
        ok = (after > before * (1 + 1e-9)) & _shape_ok(u[k], u[i], u[l]) & _shape_ok(u[l], u[j], u[k])
        ok &= edge_metric(st.R[k], st.R[l], u[l] - u[k]) <= 1.0
        ok &= _edge_is_new(con, len(u), k, l)
        c = np.nonzero(ok)[0]
        if len(c) == 0:
            break
        total += len(_apply_flips(st, f, (f0, f1, i, j, k, l), c, before))
    return total


def _corners(u: np.ndarray, con: Connectivity) -> np.ndarray:
    """(V,) bool boundary corners: where the boundary turns, or meets itself."""
    nv = len(u)
    b = con.boundary
    ends = con.edges[b]
    deg = np.bincount(ends.ravel(), minlength=nv)
    corner = (deg != 2) & (deg > 0)
    # each boundary vertex's two boundary neighbours
    nb = -np.ones((nv, 2), np.int64)
    order = np.argsort(ends.ravel(), kind="stable")
    owner = ends.ravel()[order]
    other = ends[:, ::-1].ravel()[order]
    first = np.ones(len(owner), bool)
    first[1:] = owner[1:] != owner[:-1]
    nb[owner[first], 0] = other[first]
    nb[owner[~first], 1] = other[~first]
    on = np.nonzero(deg == 2)[0]
    p, q = u[nb[on, 0]] - u[on], u[nb[on, 1]] - u[on]
    sin = np.abs(_wedge(p, q)) / np.maximum(np.linalg.norm(p, axis=1) * np.linalg.norm(q, axis=1), 1e-300)
    straight = (sin <= _CORNER_SIN) & (np.sum(p * q, axis=1) < 0)
    corner[on[~straight]] = True
    return corner


def _collapse_candidates(st: _State, con: Connectivity, margin: float):
    """Directed collapses a -> b (remove a, keep b) worth checking: a or b is
    dirty, F_ab <= 1 - margin (a longer edge would only create longer ones),
    the boundary rules hold (a boundary vertex that is no corner slides along a
    boundary edge), and so does the link condition (Dey et al.: a and b share
    exactly the vertices across ab), which keeps the surface manifold.
    Returns a, b, edge id, shortest first."""
    nv = len(st.u)
    Fe = st.metric(con.edges)
    bnd_e = con.boundary
    bnd_v = np.zeros(nv, bool)
    bnd_v[con.edges[bnd_e].ravel()] = True
    ce = np.nonzero((Fe <= 1.0 - margin) & (st.dirty[con.edges[:, 0]] | st.dirty[con.edges[:, 1]]))[0]
    eid = np.concatenate([ce, ce])
    a = np.concatenate([con.edges[ce, 0], con.edges[ce, 1]])
    b = np.concatenate([con.edges[ce, 1], con.edges[ce, 0]])
    ok = ~_corners(st.u, con)[a] & (~bnd_v[a] | bnd_e[eid])
    if st.locked is not None:
        ok &= ~st.locked[a]
    a, b, eid = a[ok], b[ok], eid[ok]
    A = sp.csr_matrix((np.ones(2 * len(con.edges)), (con.edges.ravel(), con.edges[:, ::-1].ravel())),
                      shape=(nv, nv))
    common = np.asarray((A @ A)[a, b]).ravel()
    ok = common == np.where(bnd_e[eid], 1, 2)
    order = np.argsort(Fe[eid[ok]], kind="stable")
    return a[ok][order], b[ok][order], eid[ok][order]


def _min_sine(p0: np.ndarray, p1: np.ndarray, p2: np.ndarray) -> np.ndarray:
    """Sine of the smallest angle of triangles (..., 2): each corner's sine is
    |2 area| / (the product of its two edges); an angle near 180 degrees leaves
    the other two small, so the smallest sine bounds the smallest angle."""
    a2 = np.abs(_wedge(p1 - p0, p2 - p0))
    l0 = np.linalg.norm(p2 - p1, axis=-1)
    l1 = np.linalg.norm(p0 - p2, axis=-1)
    l2 = np.linalg.norm(p1 - p0, axis=-1)
    return a2 / np.maximum(np.maximum(l1 * l2, l2 * l0), np.maximum(l0 * l1, 1e-300))


def _collapse_valid(st: _State, a, b, o, vf, start, normals, margin: float,
                    min_sine: float = 0.0) -> np.ndarray:
    """(n,) bool: collapse a -> b keeps every surviving face of a (a replaced by
    b) counter-clockwise and non-degenerate in material space, turned by less
    than 90 degrees in world space, and creates no edge b-c with F > 1 - margin.
    o (n,2): the vertices across edge ab (their edges to b exist already);
    normals (F,3): the faces' world normals, unnormalised."""
    u, x, f = st.u, st.x, st.faces
    rep, pos = _expand(start, a)
    face = vf[pos]
    fv = f[face]
    ar, br = a[rep], b[rep]
    keep = (fv[:, 0] != br) & (fv[:, 1] != br) & (fv[:, 2] != br)      # faces of ab vanish
    rep, face, fv, ar, br = rep[keep], face[keep], fv[keep], ar[keep], br[keep]
    ka = np.where(fv[:, 0] == ar, 0, np.where(fv[:, 1] == ar, 1, 2))
    c1 = np.take_along_axis(fv, ((ka + 1) % 3)[:, None], axis=1)[:, 0]
    c2 = np.take_along_axis(fv, ((ka + 2) % 3)[:, None], axis=1)[:, 0]
    good = _shape_ok(u[br], u[c1], u[c2])
    if min_sine > 0.0:
        good &= _min_sine(u[br], u[c1], u[c2]) >= min_sine
    x1, x2, xb = x[c1], x[c2], x[br]
    good &= np.einsum("ij,ij->i", normals[face], _cross3(x1 - xb, x2 - xb)) > 0.0
    oo = o[rep]
    Rb, ub = st.R[br], u[br]
    for c in (c1, c2):
        made = (c != oo[:, 0]) & (c != oo[:, 1])
        good &= ~made | (edge_metric(Rb, st.R[c], u[c] - ub) <= 1.0 - margin)
    return np.bincount(rep[~good], minlength=len(a)) == 0


def _cross3(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    return np.stack([p[:, 1] * q[:, 2] - p[:, 2] * q[:, 1], p[:, 2] * q[:, 0] - p[:, 0] * q[:, 2],
                     p[:, 0] * q[:, 1] - p[:, 1] * q[:, 0]], axis=1)


def _collapse_sweep(st: _State, margin: float, min_sine: float = 0.0) -> np.ndarray:
    """Collapse an independent set of valid edge collapses, shortest (in F) first.
    Collapse (a -> b) removes vertex a and reconnects its faces to b; it claims
    the faces of a and of b, so collapses of one sweep never interact. Returns
    the ids (after the sweep) of the faces around every kept b."""
    nv = len(st.u)
    con = connectivity(st.faces, nv)
    a, b, eid = _collapse_candidates(st, con, margin)
    st.dirty[:] = False
    if len(a) == 0:
        return np.zeros(0, np.int64)
    vf, start = _vertex_faces(st.faces, nv)
    f = st.faces
    normals = _cross3(st.x[f[:, 1]] - st.x[f[:, 0]], st.x[f[:, 2]] - st.x[f[:, 0]])
    ok = _collapse_valid(st, a, b, con.opposite(f)[eid], vf, start, normals, margin, min_sine)
    a, b = a[ok], b[ok]
    if len(a) == 0:
        return np.zeros(0, np.int64)
    ra, pa = _expand(start, a)
    rb, pb = _expand(start, b)
    claim_rep, claim_face = np.concatenate([ra, rb]), vf[np.concatenate([pa, pb])]
    win = _greedy_independent(np.arange(len(a)), _Claims(claim_rep, claim_face))
    st.touch(claim_face[np.isin(claim_rep, win)])                  # winners' and losers' stars
    a, b = a[win], b[win]
    remap = np.arange(nv)
    remap[a] = b
    faces = remap[st.faces]
    keepf = (faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 2] != faces[:, 0])
    keepv = np.ones(nv, bool)
    keepv[a] = False
    newid = np.cumsum(keepv) - 1
    kept_b = np.zeros(nv, bool)
    kept_b[b] = True
    faces = faces[keepf]
    changed = np.nonzero(kept_b[faces].any(axis=1))[0]
    st.faces = newid[faces]
    st.x, st.u, st.v, st.R, st.src = st.x[keepv], st.u[keepv], st.v[keepv], st.R[keepv], st.src[keepv]
    st.dirty = st.dirty[keepv]
    if st.locked is not None:
        st.locked = st.locked[keepv]
    return changed


# ---------------------------------------------------------------- remesh

@dataclass
class RemeshReport:
    """What a remesh did and how to map the new mesh onto the old one.

    splits, flips, collapses  operation counts;  passes  outer passes run
    max_F            largest action factor F over the new mesh's edges (<= 1 on success),
                     locked boundary edges (which no pass may change) left out
    R                (V',2,2) tension tensors carried to the new vertices, 1/m^2
    origin_kind      (V',) int8 Origin of each new vertex
    origin_vertices  (V',3) int64 old vertex ids (-1 padding)
    origin_weights   (V',3) float64 weights on them, summing to one:
                     new u = sum_k w_k old_u[origin_vertices[:, k]]
                     VERTEX: (i, -1, -1), (1, 0, 0); EDGE (a, b) at t: (a, b, -1), (1-t, t, 0);
                     FACE: the old face's corners and barycentrics
    face_map         (F',) int64 old face containing each new face's material centroid
    per_pass         (splits, collapses, max_F after the pass) for each pass
    """
    splits: int = 0
    flips: int = 0
    collapses: int = 0
    passes: int = 0
    max_F: float = 0.0
    R: np.ndarray = field(default=None, repr=False)
    origin_kind: np.ndarray = field(default=None, repr=False)
    origin_vertices: np.ndarray = field(default=None, repr=False)
    origin_weights: np.ndarray = field(default=None, repr=False)
    face_map: np.ndarray = field(default=None, repr=False)
    per_pass: list = field(default_factory=list, repr=False)   # (splits, collapses, max_F) a pass


def remesh(mesh: RemeshMesh, R: np.ndarray, *, margin: float = 0.2, max_passes: int = 10,
           max_sweeps: int = 200, locked: np.ndarray | None = None,
           min_angle_deg: float = 0.0, scan=None) -> tuple[RemeshMesh, RemeshReport]:
    """Adapt the mesh to the tension field R (V,2,2) 1/m^2 (Narain et al. 2012).

    Each pass: split sweeps (each followed by Delaunay flips) until no edge has
    F > 1, then collapse sweeps (each followed by flips) until none is valid.
    Passes repeat until every F <= 1 or `max_passes`; `margin` is the collapse
    hysteresis (a collapse may create no edge with F > 1 - margin), and
    `max_sweeps` caps the sweeps of one kind in a pass. `locked` (V,) bool
    marks vertices shared with another chart: never collapsed, and a boundary
    edge between two of them is never split (an F > 1 there is left as it is).
    `min_angle_deg` > 0: a collapse may create no triangle with a smaller
    angle in material space, and a last sweep flips edges of the triangles
    still below it where that helps (the metric's Delaunay flips alone leave
    slivers where the tensor is anisotropic); not a guarantee. `scan`: the
    origin map's locates' (`locate`; default scan_grid).
    Returns the new mesh
    and a RemeshReport (counts, the carried tensors, and the origin map)."""
    problems = mesh_problems(mesh)
    if problems:
        raise ValueError("remesh needs a valid material-space mesh: " + "; ".join(problems))
    R = np.asarray(R, np.float64)
    st = _State(mesh.x.copy(), mesh.u.copy(), mesh.v.copy(), R.copy(),
                np.arange(mesh.vertex_count), mesh.faces.copy(), np.ones(mesh.vertex_count, bool),
                None if locked is None else np.asarray(locked, bool).copy())
    rep = RemeshReport()
    min_sine = float(np.sin(np.radians(min_angle_deg)))
    rep.flips += _flip_until_delaunay(st)

    def split_phase() -> int:
        done = 0
        for _ in range(max_sweeps):
            nv = len(st.u)
            changed = _split_sweep(st)
            if nv == len(st.u):
                break
            done += len(st.u) - nv
            rep.flips += _flip_until_delaunay(st, near=changed)
        return done

    def collapse_phase() -> int:
        done = 0
        for _ in range(max_sweeps):
            nv = len(st.u)
            changed = _collapse_sweep(st, margin, min_sine)
            if nv == len(st.u):
                break
            done += nv - len(st.u)
            rep.flips += _flip_until_delaunay(st, guard=True, near=changed)
        return done

    for _ in range(max_passes):
        rep.passes += 1
        s_n = split_phase()                           # leaves every F <= 1
        c_n = collapse_phase()
        rep.splits += s_n
        rep.collapses += c_n
        rep.max_F = _max_F(st)
        rep.per_pass.append((s_n, c_n, rep.max_F))
        if c_n == 0 or rep.max_F <= 1.0:
            break
    if rep.max_F > 1.0:                               # out of passes: end on splits
        rep.splits += split_phase()
        rep.max_F = _max_F(st)
    if min_sine > 0.0:
        rep.flips += _quality_flips(st, min_sine)
    new = RemeshMesh(st.x, st.u, st.v, st.faces)
    rep.R = st.R
    _origins(mesh, new, st.src, rep, scan or scan_grid)
    return new, rep


def _max_F(st: _State) -> float:
    """Largest F over the edges a pass may change (a locked seam is left as it is)."""
    con = connectivity(st.faces, len(st.u))
    e = con.edges
    if st.locked is not None:
        e = e[~(con.boundary & st.locked[e[:, 0]] & st.locked[e[:, 1]])]
    return float(st.metric(e).max()) if len(e) else 0.0


def _origins(old: RemeshMesh, new: RemeshMesh, src: np.ndarray, rep: RemeshReport, scan) -> None:
    """Fill the report's origin map: kept vertices are themselves, new ones are
    located in the old mesh (on an old edge when a barycentric vanishes)."""
    nv = new.vertex_count
    kind = np.full(nv, Origin.VERTEX, np.int8)
    ids = -np.ones((nv, 3), np.int64)
    w = np.zeros((nv, 3))
    kept = src >= 0
    ids[kept, 0] = src[kept]
    w[kept, 0] = 1.0
    made = np.nonzero(~kept)[0]
    if len(made):
        face, bary = locate(old, new.u[made], scan=scan)
        corners = old.faces[face]
        tiny = bary < 1e-12
        on_edge = tiny.sum(axis=1) == 1
        kind[made] = np.where(on_edge, Origin.EDGE, Origin.FACE)
        # on an edge: roll the vanishing weight to the last slot, so (a, b, -1), (1-t, t, 0)
        shift = np.where(on_edge, (np.argmax(tiny, axis=1) + 1) % 3, 0)
        cols = (shift[:, None] + np.arange(3)) % 3
        rows = np.arange(len(made))[:, None]
        ids[made] = corners[rows, cols]
        w[made] = bary[rows, cols]
        ids[made[on_edge], 2] = -1
        w[made[on_edge], 2] = 0.0
        w[made] /= w[made].sum(axis=1, keepdims=True)
    rep.origin_kind, rep.origin_vertices, rep.origin_weights = kind, ids, w
    centroid = new.u[new.faces].mean(axis=1)
    rep.face_map = locate(old, centroid, scan=scan)[0]


# ---------------------------------------------------------------- embedding

def barycentric(p: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """(...,3) barycentric coordinates of 2-D points p in triangles (a, b, c)."""
    d1, d2, dp = b - a, c - a, p - a
    det = _wedge(d1, d2)
    det = np.where(det == 0.0, 1e-300, det)
    l1 = _wedge(dp, d2) / det
    l2 = _wedge(d1, dp) / det
    return np.stack([1.0 - l1 - l2, l1, l2], axis=-1)


def _closest_on_triangle(p, a, b, c):
    """Squared distance and clamped barycentrics of the point of triangle (a, b, c)
    nearest to p, for points outside it (the nearest point is on an edge)."""
    shape = np.broadcast_shapes(p.shape, a.shape)[:-1]
    best_d = np.full(shape, np.inf)
    best_w = np.zeros(shape + (3,))
    for s, (q0, q1) in enumerate(((a, b), (b, c), (c, a))):
        e = q1 - q0
        t = np.clip(np.sum((p - q0) * e, -1) / np.maximum(np.sum(e * e, -1), 1e-300), 0.0, 1.0)
        d = np.sum((q0 + t[..., None] * e - p) ** 2, -1)
        better = d < best_d
        wts = np.zeros_like(best_w)
        wts[..., s] = 1.0 - t
        wts[..., (s + 1) % 3] = t
        best_d = np.where(better, d, best_d)
        best_w = np.where(better[..., None], wts, best_w)
    return best_d, best_w


class FaceGrid:
    """A mesh's faces binned into a uniform hash grid over material space by
    their bounding boxes (`locate`'s search structure): build it once for a
    mesh that does not change and pass it to every `locate` in it."""

    def __init__(self, mesh: RemeshMesh, cell: float | None = None):
        u, f = mesh.u, mesh.faces
        self.tri = tri = u[f]                                         # (F,3,2)
        lo, hi = tri.min(axis=1), tri.max(axis=1)
        if cell is None:
            cell = float(np.sqrt(np.abs(mesh.material_areas()).mean()))
        self.cell = cell
        self.org = org = lo.min(axis=0)
        self.dims = dims = np.maximum(np.ceil((hi.max(axis=0) - org) / cell).astype(np.int64), 1)
        i0 = np.clip(np.floor((lo - org) / cell).astype(np.int64), 0, dims - 1)
        i1 = np.clip(np.floor((hi - org) / cell).astype(np.int64), 0, dims - 1)
        span = i1 - i0 + 1
        cnt = span[:, 0] * span[:, 1]
        frep = np.repeat(np.arange(len(f)), cnt)
        off = np.arange(len(frep)) - np.repeat(np.cumsum(cnt) - cnt, cnt)
        cx = i0[frep, 0] + off % span[frep, 0]
        cy = i0[frep, 1] + off // span[frep, 0]
        cid = cy * dims[0] + cx
        self.bin_face = frep[np.argsort(cid, kind="stable")]
        self.start = np.zeros(dims[0] * dims[1] + 1, np.int64)
        self.start[1:] = np.cumsum(np.bincount(cid, minlength=dims[0] * dims[1]))
        self._centroids = None

    def centroid_tree(self):
        if self._centroids is None:
            self._centroids = cKDTree(self.tri.mean(axis=1))
        return self._centroids


def scan_grid(grid: FaceGrid, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """`locate`'s candidate scan: per point (P,2) m, among the faces of its grid
    cell the one whose least barycentric is largest (the first in the cell's
    order on a tie); face -1 where that is below -1e-12 (no face of the cell
    holds the point), else the barycentrics clamped at 0. The compiled twin
    is ti_kernels.embedding.scan_grid."""
    tri, org, dims, cell, start, bin_face = grid.tri, grid.org, grid.dims, grid.cell, grid.start, grid.bin_face
    pc = np.clip(np.floor((pts - org) / cell).astype(np.int64), 0, dims - 1)
    pi, p = _expand(start, pc[:, 1] * dims[0] + pc[:, 0])
    fi = bin_face[p]
    w = barycentric(pts[pi], tri[fi, 0], tri[fi, 1], tri[fi, 2])
    score = w.min(axis=1)
    face = -np.ones(len(pts), np.int64)
    bary = np.zeros((len(pts), 3))
    if len(pi):
        # per point (pi is non-decreasing: _expand keeps the points' order) its best
        # score, and the first candidate that reaches it (a stable sort's pick)
        seg = np.flatnonzero(np.r_[True, pi[1:] != pi[:-1]])
        best = np.maximum.reduceat(score, seg)
        at = np.flatnonzero(score == np.repeat(best, np.diff(np.r_[seg, len(pi)])))
        top = at[np.r_[True, pi[at][1:] != pi[at][:-1]]]
        hit = score[top] >= -1e-12
        face[pi[top[hit]]] = fi[top[hit]]
        bary[pi[top[hit]]] = np.clip(w[top[hit]], 0.0, None)
    return face, bary


def locate(mesh: RemeshMesh, points_u: np.ndarray, *, cell: float | None = None,
           grid: FaceGrid | None = None, scan=scan_grid) -> tuple[np.ndarray, np.ndarray]:
    """Containing face and barycentrics of material-space points (P,2) m.

    Faces are binned into a uniform hash grid over material space by their
    bounding boxes (cell: default the root of the mean face area; `grid`: one
    built before for this mesh, FaceGrid), each point tests only the faces of
    its cell (`scan`: scan_grid, or its compiled twin), so the cost is about
    O(P + F). A point in no face (outside the mesh) gets the nearest face
    among those of the 8 nearest face centroids, with the barycentrics of the
    nearest point on it (clamped: all >= 0).
    Returns face (P,) int64 and bary (P,3) float64."""
    pts = np.asarray(points_u, np.float64).reshape(-1, 2)
    f = mesh.faces
    g = grid if grid is not None else FaceGrid(mesh, cell)
    face, bary = scan(g, pts)
    tri = g.tri
    miss = np.nonzero(face < 0)[0]
    if len(miss):
        k = min(8, len(f))
        _, near = g.centroid_tree().query(pts[miss], k=k)
        near = near.reshape(len(miss), k)
        d, wts = _closest_on_triangle(pts[miss][:, None, :], tri[near, 0], tri[near, 1], tri[near, 2])
        j = np.argmin(d, axis=1)
        face[miss] = near[np.arange(len(miss)), j]
        bary[miss] = wts[np.arange(len(miss)), j]
    bary /= bary.sum(axis=1, keepdims=True)
    return face, bary


def interpolate(mesh: RemeshMesh, values: np.ndarray, face: np.ndarray, bary: np.ndarray) -> np.ndarray:
    """Per-vertex values (V,...) interpolated at located points: sum_k bary_k values[corner_k]."""
    corners = mesh.faces[face]
    return np.einsum("pk,pk...->p...", bary, values[corners])


def mass_lumped(mesh: RemeshMesh, areal_density: float) -> np.ndarray:
    """Per-vertex mass (V,) kg: a third of the material-space area of every
    incident face times areal_density (kg/m^2); sums to density x total area."""
    a = np.abs(mesh.material_areas()) * (areal_density / 3.0)
    m = np.zeros(mesh.vertex_count)
    for k in range(3):
        np.add.at(m, mesh.faces[:, k], a)
    return m
