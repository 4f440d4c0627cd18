"""The garment built by ease allowance: girths, gauge, topology, rest state."""
import numpy as np
import pytest

from knit.avatar import Avatar
from knit.config import Scene
from knit.cuboid import MASS_FLOOR, course_tangents, lumped_mass, mesh_topology, vertex_areas
from knit.garment import (Piece, build_garment, eval_cross_section, fit_cross_section,
                          loft, offset_curve, offset_for_girth, polygon_perimeter)
from knit.particles import SpringType


@pytest.fixture(scope="module")
def built():
    scene = Scene()
    avatar = Avatar(scene.mannequin)
    return scene, avatar, build_garment(scene, avatar)


def test_polynomial_fit_recovers_an_ellipse():
    # paper eq. 2 on a known section: a 0.18 x 0.12 m ellipse, fitted front and back
    t = np.linspace(0, 2 * np.pi, 400, endpoint=False)
    pts = np.stack([0.18 * np.cos(t), 0.12 * np.sin(t)], 1)
    curve = eval_cross_section(fit_cross_section(pts, degree=10), n=2000)
    r = np.sqrt((curve[:, 0] / 0.18) ** 2 + (curve[:, 1] / 0.12) ** 2)
    inner = np.abs(curve[:, 0]) < 0.16            # a graph y(x) cannot follow the vertical tips
    assert np.max(np.abs(r[inner] - 1.0) * 0.12) < 1e-3     # within 1 mm


def test_offset_of_a_circle_adds_two_pi_d():
    # a convex curve moved out by d gains 2 pi d of perimeter
    t = np.linspace(0, 2 * np.pi, 2000, endpoint=False)
    circle = 0.1 * np.stack([np.cos(t), np.sin(t)], 1)
    d = offset_for_girth(circle, polygon_perimeter(circle) + 0.08)
    assert d == pytest.approx(0.08 / (2 * np.pi), rel=1e-3)
    assert polygon_perimeter(offset_curve(circle, d)) == pytest.approx(2 * np.pi * 0.1 + 0.08, rel=1e-4)


def test_loft_of_equal_rings_gives_quads_and_of_unequal_rings_closes():
    a, b = np.arange(6), np.arange(6, 12)
    tris = loft(a, b, np.arange(6) / 6, np.arange(6) / 6)
    assert len(tris) == 12
    c = np.arange(12, 16)
    tris = loft(a, c, np.arange(6) / 6, np.arange(4) / 4)
    assert len(tris) == 10                                   # n_a + n_b triangles
    edges = {tuple(sorted(e)) for t in tris for e in ((t[0], t[1]), (t[1], t[2]), (t[2], t[0]))}
    for ring in (a, c):                                      # every ring edge is used
        for i in range(len(ring)):
            assert tuple(sorted((ring[i], ring[(i + 1) % len(ring)]))) in edges


def test_girth_at_every_characteristic_ring_is_body_plus_ease(built):
    scene, avatar, g = built
    names = {"hip", "waist", "bust", "neck", "wrist_l", "wrist_r", "elbow_l", "elbow_r",
             "upper_arm_l", "upper_arm_r"}
    assert names <= set(g.characteristic)
    for name in names:
        c = g.characteristic[name]
        body = polygon_perimeter(avatar.cross_section(c["center"], c["e1"], c["e2"], c["prims"]))
        assert g.ring_girth(c["ring"]) == pytest.approx(body + c["ease"], rel=0.01), name


def test_loop_lattice_keeps_the_gauge(built):
    scene, avatar, g = built
    assert 15_000 <= g.loop_count <= 25_000
    tangent, ring_of = course_tangents(g.vertices, g.rings)
    topo = mesh_topology(g.vertices, g.faces, ring_of, tangent)
    length = np.linalg.norm(g.vertices[topo.edges[:, 1]] - g.vertices[topo.edges[:, 0]], axis=1)
    course = np.median(length[topo.kind == SpringType.STRETCH_COURSE])
    wale = np.median(length[topo.kind == SpringType.STRETCH_WALE])
    assert course == pytest.approx(scene.gauge.wale_spacing, rel=0.05)
    assert wale == pytest.approx(scene.gauge.course_spacing, rel=0.15)


def test_one_connected_oriented_surface_with_four_openings(built):
    _, _, g = built
    F = g.faces
    he = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
    _, count = np.unique(np.sort(he, axis=1), axis=0, return_counts=True)
    assert count.max() == 2                                  # manifold
    assert len(np.unique(he, axis=0)) == len(he)             # consistently oriented
    V, E = g.vertex_count, len(count)
    assert V - E + len(F) == -2                              # a sphere with 4 holes
    assert set(np.unique(g.piece)) == {int(p) for p in Piece}


def test_garment_starts_outside_the_body_facing_out(built):
    scene, avatar, g = built
    d, n = avatar.sdf(g.vertices)
    assert d.min() > 0.0
    assert np.mean(np.einsum("ij,ij->i", g.normals, n) > 0) > 0.97


def test_lumped_masses_keep_the_garments_weight_above_the_floor(built):
    """Both layers together weigh areal density x area (the floor's mass is
    taken back from every particle in proportion); no particle is lighter than
    MASS_FLOOR x the raw median (after that rescale), and every particle above
    the floor keeps its share of the area."""
    scene, _, g = built
    rho = scene.material.areal_density
    area = vertex_areas(g.vertices, g.faces)
    raw = 0.5 * rho * area
    m = lumped_mass(area, rho)
    assert 2.0 * m.sum() == pytest.approx(rho * area.sum(), rel=1e-12)
    floored = raw < MASS_FLOOR * np.median(raw)
    scale = m[~floored] / raw[~floored]
    assert np.ptp(scale) < 1e-12 and 0.9 < scale[0] <= 1.0
    assert np.allclose(m[floored], MASS_FLOOR * np.median(raw) * scale[0], rtol=1e-12)
    assert 0.0 < floored.mean() < 0.1          # a few crowded vertices, not the garment
