"""The paper's cuboid particle system (Fig. 2-3), built on any triangle mesh.

Every garment vertex carries two particles: inner (k = 0, toward the body)
at the vertex and outer (k = 1) `thickness` along its normal. Particle index:
inner = vertex id, outer = V + vertex id, declared as pairs to the builder
(`pair_layers`: the force gather visits both at once). Springs, all with rest lengths from
the rest garment (so they can be regenerated for any mesh, remeshed or not):

  STRETCH_COURSE       mesh edges along a course (same ring), each layer; rest ~ w
  STRETCH_WALE         mesh edges between courses running up the wale; rest ~ c
  SHEAR                cell diagonals: the diagonal edges of the triangulated
                       cells, and the pair of vertices across each of them
                       (the cell's other diagonal); each layer
  BENDING              the pair of vertices across each stretch edge: spans two
                       cells (skip-one), resists folding; each layer
  VOLUMETRIC           inner to outer of one vertex (straight through); rest t
  VOLUMETRIC_DIAGONAL  inner of a vertex to the outer of each stretch neighbour
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from knit.config import Scene
from knit.garment import Garment
from knit.particles import ParticleSystemBuilder, SpringType


@dataclass
class Topology:
    """Edges of a triangle mesh and what lies across them.

    edges     (E,2) int64 vertex ids, i < j
    kind      (E,) SpringType of the edge (STRETCH_COURSE, STRETCH_WALE or SHEAR)
    opposite  (E,2) int64 the two vertices across an interior edge, -1 on the boundary
    """
    edges: np.ndarray
    kind: np.ndarray
    opposite: np.ndarray


def mesh_topology(V: np.ndarray, F: np.ndarray, ring_of: np.ndarray, tangent: np.ndarray) -> Topology:
    """Classify edges by material direction: same course -> STRETCH_COURSE;
    across courses and nearly perpendicular to the course -> STRETCH_WALE;
    across courses and slanted (|cos| > 0.55 to the course, i.e. about a
    cell's diagonal w/sqrt(w^2+c^2) ~ 0.8) -> SHEAR."""
    he = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
    opp = np.concatenate([F[:, 2], F[:, 0], F[:, 1]])
    key = np.sort(he, axis=1)
    edges, inv = np.unique(key, axis=0, return_inverse=True)
    inv = inv.ravel()
    opposite = -np.ones((len(edges), 2), np.int64)
    order = np.argsort(inv, kind="stable")
    first = np.ones(len(order), bool)
    first[1:] = inv[order][1:] != inv[order][:-1]
    opposite[inv[order][first], 0] = opp[order][first]
    second = ~first
    opposite[inv[order][second], 1] = opp[order][second]
    i, j = edges[:, 0], edges[:, 1]
    kind = np.full(len(edges), SpringType.STRETCH_COURSE, np.int32)
    cross = ring_of[i] != ring_of[j]
    e = V[j] - V[i]
    e /= np.linalg.norm(e, axis=1, keepdims=True)
    t = tangent[i]
    cosang = np.abs(np.einsum("ij,ij->i", e, t))
    kind[cross & (cosang <= 0.55)] = SpringType.STRETCH_WALE
    kind[cross & (cosang > 0.55)] = SpringType.SHEAR
    return Topology(edges, kind, opposite)


def course_tangents(V: np.ndarray, rings: list) -> tuple[np.ndarray, np.ndarray]:
    """Unit tangent of each vertex's course and the ring each vertex belongs to
    (the first ring that lists it: grafted vertices stay in their first course)."""
    tangent = np.zeros_like(V)
    ring_of = -np.ones(len(V), np.int64)
    for r, ids in enumerate(rings):
        t = V[np.roll(ids, -1)] - V[np.roll(ids, 1)]
        fresh = ring_of[ids] < 0
        tangent[ids[fresh]] = t[fresh]
        ring_of[ids[fresh]] = r
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True) + 1e-12
    return tangent, ring_of


# The particle-mass floor, a fraction of the median (lumped_mass). Measured on
# the default sweater: 0.5 -> 255 substeps, 0.7 -> 219 (-14 %; 0.8 -> 215), 3.9 %
# of the particles at the floor; the same 24 walk frames at the same step
# differ by 0.13 mm RMS (max 2.2 mm) between 0.5 and 0.7, the preview's 40 by
# 0.32 mm (max 3.4), against 0.88 mm RMS for full physics at the automatic
# step against the reference at twice the substeps.
MASS_FLOOR = 0.7


def vertex_areas(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """A third of the area of every incident triangle, (V,) m^2."""
    a = 0.5 * np.linalg.norm(np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]]), axis=1)
    out = np.zeros(len(V))
    for k in range(3):
        np.add.at(out, F[:, k], a / 3.0)
    return out


def lumped_mass(area: np.ndarray, areal_density: float, floor: float | None = None) -> np.ndarray:
    """Per-particle mass, kg, each layer carrying half of its vertex's area.

    A few crowded vertices (at grafts, decreases and the yoke's folds) own
    little area; their small mass would set the stability bound for the whole
    garment. Masses are floored at `floor` (default MASS_FLOOR) x the median
    and the total scaled back, so the garment weighs exactly areal_density x
    area."""
    floor = MASS_FLOOR if floor is None else floor
    m = 0.5 * areal_density * area
    total = m.sum()
    m = np.maximum(m, floor * np.median(m))
    return m * (total / m.sum())


def _stiffness(scene: Scene) -> dict:
    m = scene.material
    return {SpringType.STRETCH_COURSE: m.stretch_course, SpringType.STRETCH_WALE: m.stretch_wale,
            SpringType.SHEAR: m.shear, SpringType.BENDING: m.bending,
            SpringType.VOLUMETRIC: m.volumetric, SpringType.VOLUMETRIC_DIAGONAL: m.volumetric}


def build_cuboid(garment: Garment, scene: Scene, builder: ParticleSystemBuilder | None = None,
                 positions: np.ndarray | None = None) -> ParticleSystemBuilder:
    """Particles and springs of the two-layer system for a garment at rest.
    `positions` (2V,3) overrides where the particles start (rest lengths still
    come from the rest garment)."""
    b = builder or ParticleSystemBuilder()
    V, F, N = garment.vertices, garment.faces, garment.normals
    nv = len(V)
    t = scene.gauge.thickness
    X = np.concatenate([V, V + t * N])                   # rest positions (2V,3) m
    mass = lumped_mass(vertex_areas(V, F), scene.material.areal_density)
    first = b.particle_count
    b.add_particles(X if positions is None else positions, np.concatenate([mass, mass]))
    tangent, ring_of = course_tangents(V, garment.rings)
    topo = mesh_topology(V, F, ring_of, tangent)
    k_of = _stiffness(scene)
    rest = lambda i, j: np.linalg.norm(X[j] - X[i], axis=1)

    def add(i, j, kind):
        i, j = np.asarray(i), np.asarray(j)
        ok = (i >= 0) & (j >= 0) & (i != j)
        i, j = i[ok], j[ok]
        if len(i):
            b.add_springs(i, j, rest(i, j), k_of[kind], kind)

    ei, ej = topo.edges[:, 0], topo.edges[:, 1]
    stretch = topo.kind != SpringType.SHEAR
    across = (topo.opposite[:, 0] >= 0) & (topo.opposite[:, 1] >= 0)
    for layer in (0, nv):
        for kind in (SpringType.STRETCH_COURSE, SpringType.STRETCH_WALE, SpringType.SHEAR):
            sel = topo.kind == kind
            add(ei[sel] + layer, ej[sel] + layer, kind)
        sel = ~stretch & across
        add(topo.opposite[sel, 0] + layer, topo.opposite[sel, 1] + layer, SpringType.SHEAR)
        sel = stretch & across
        add(topo.opposite[sel, 0] + layer, topo.opposite[sel, 1] + layer, SpringType.BENDING)
    add(np.arange(nv), np.arange(nv) + nv, SpringType.VOLUMETRIC)
    add(ei[stretch], ej[stretch] + nv, SpringType.VOLUMETRIC_DIAGONAL)
    add(ej[stretch], ei[stretch] + nv, SpringType.VOLUMETRIC_DIAGONAL)
    if first == 0:          # inner and outer of a vertex share the force gather's visit
        b.pair_layers(nv)
    return b
