"""knit.build_cache: the memo is the function (the same arrays as a fresh
build), shared where it says and copied where it says."""
import numpy as np
import pytest

from knit import build_cache
from knit.avatar import Avatar
from knit.config import load_scene
from knit.garment import build_garment


@pytest.fixture
def scene(coarse_scene):
    return load_scene(coarse_scene)


def test_the_cached_builds_equal_fresh_ones(scene):
    build_cache.clear()
    av = build_cache.avatar(scene.mannequin)
    fresh = Avatar(scene.mannequin)
    np.testing.assert_array_equal(av.mesh_v, fresh.mesh_v)
    np.testing.assert_array_equal(av.skin_weights, fresh.skin_weights)
    g, want = build_cache.garment(scene, av), build_garment(scene, fresh)
    for name in ("vertices", "normals", "faces", "uv", "course", "wale"):
        np.testing.assert_array_equal(getattr(g, name), getattr(want, name))
    assert [list(r) for r in g.rings] == [list(r) for r in want.rings]


def test_the_avatar_is_shared_read_only_and_each_garment_is_a_copy(scene):
    build_cache.clear()
    av = build_cache.avatar(scene.mannequin)
    assert build_cache.avatar(scene.mannequin) is av
    with pytest.raises(ValueError):                 # a writer cannot move another sim's body
        av.mesh_v[0, 0] = 1.0
    a, b = build_cache.garment(scene, av), build_cache.garment(scene, av)
    assert a is not b
    a.vertices[0] += 1.0                            # one simulation's garment ...
    assert not np.array_equal(a.vertices[0], b.vertices[0])     # ... is not the next one's
    scene.layers.ratios = [0.2, 0.6, 0.2]            # the proportions do not rebuild the garment
    c = build_cache.garment(scene, av)
    np.testing.assert_array_equal(c.vertices, b.vertices)


def test_another_lattice_is_another_entry_and_old_ones_go(scene, monkeypatch):
    build_cache.clear()
    monkeypatch.setattr(build_cache, "MAX_ENTRIES", 1)
    av = build_cache.avatar(scene.mannequin)
    g = build_cache.garment(scene, av)
    scene.gauge.wale_spacing *= 1.25                # a coarser lattice: fewer loops
    h = build_cache.garment(scene, av)
    assert len(h.vertices) < len(g.vertices)
    assert len(build_cache._garments) == 1          # the first one dropped
