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


def test_a_build_kept_on_disk_is_the_build_and_a_new_process_loads_it(scene, tmp_path,
                                                                      monkeypatch):
    """The second process (here: a cleared memo) unpickles what the first built,
    bit for bit, without building again."""
    import knit.avatar
    import knit.garment
    monkeypatch.setenv("KNITSIM_BUILD_CACHE", str(tmp_path))
    build_cache.clear()
    av = build_cache.avatar(scene.mannequin)
    g = build_cache.garment(scene, av)
    assert build_cache.disk_path("avatar", repr(scene.mannequin)).is_file()
    assert len(list(tmp_path.glob("build-garment-*.pkl"))) == 1
    assert not list(tmp_path.glob(".*partial*"))

    def refuse(*a, **k):
        raise AssertionError("built again")
    build_cache.clear()
    monkeypatch.setattr(knit.avatar.Avatar, "__init__", refuse)    # unpickling does not call it
    monkeypatch.setattr(knit.garment, "build_garment", refuse)
    av2 = build_cache.avatar(scene.mannequin)
    g2 = build_cache.garment(scene, av2)
    np.testing.assert_array_equal(av2.mesh_v, av.mesh_v)
    np.testing.assert_array_equal(av2.proxy_ra, av.proxy_ra)
    with pytest.raises(ValueError):                 # read-only as a built one
        av2.mesh_v[0, 0] = 1.0
    for name in ("vertices", "normals", "faces", "uv", "course", "wale", "piece"):
        np.testing.assert_array_equal(getattr(g2, name), getattr(g, name))
    assert [list(r) for r in g2.rings] == [list(r) for r in g.rings]


def test_a_damaged_file_is_built_again_and_another_source_is_another_file(scene, tmp_path,
                                                                          monkeypatch):
    monkeypatch.setenv("KNITSIM_BUILD_CACHE", str(tmp_path))
    build_cache.clear()
    fresh = build_cache.avatar(scene.mannequin)
    path = build_cache.disk_path("avatar", repr(scene.mannequin))
    path.write_bytes(path.read_bytes()[:100])       # cut short (a full disk, a killed writer)
    build_cache.clear()
    av = build_cache.avatar(scene.mannequin)
    np.testing.assert_array_equal(av.mesh_v, fresh.mesh_v)
    assert path.stat().st_size > 1000               # written whole again
    monkeypatch.setattr(build_cache, "_source_digest", lambda: "an edited builder")
    assert build_cache.disk_path("avatar", repr(scene.mannequin)) != path
    monkeypatch.delenv("KNITSIM_BUILD_CACHE")        # unset: beside the calibrations
    monkeypatch.setenv("KNITSIM_CACHE", str(tmp_path / "calibrations"))
    assert build_cache.disk_path("avatar", "k").parent == tmp_path / "calibrations"


def test_a_cache_that_cannot_be_written_is_skipped(scene, tmp_path, monkeypatch):
    blocker = tmp_path / "a-file"
    blocker.write_text("not a folder")
    monkeypatch.setenv("KNITSIM_BUILD_CACHE", str(blocker / "cache"))
    build_cache.clear()
    av = build_cache.avatar(scene.mannequin)
    np.testing.assert_array_equal(av.mesh_v, Avatar(scene.mannequin).mesh_v)


def test_the_garment_reads_only_its_key_of_the_scene(scene):
    """GARMENT_INPUTS is the key: build_garment reads nothing else of a scene
    (else two scenes differing there would share one garment on disk)."""
    read = set()

    class Recorder:
        def __getattr__(self, name):
            read.add(name)
            return getattr(scene, name)
    build_garment(Recorder(), Avatar(scene.mannequin))
    assert read and read <= set(build_cache.GARMENT_INPUTS), read - set(build_cache.GARMENT_INPUTS)


def test_the_disk_keeps_the_most_recently_used_builds(scene, tmp_path, monkeypatch):
    import os
    monkeypatch.setenv("KNITSIM_BUILD_CACHE", str(tmp_path))
    monkeypatch.setattr(build_cache, "MAX_DISK_FILES", 2)
    for i, name in enumerate(("a", "b", "c")):      # c written last, a used after b
        p = tmp_path / f"build-old-{name}.pkl"
        p.write_bytes(b"x")
        os.utime(p, (1000 + i, 1000 + (3 - i if name == "a" else i)))
    build_cache.clear()
    build_cache.avatar(scene.mannequin)             # a new build: the folder is pruned to 2
    left = sorted(p.name for p in tmp_path.glob("build-*.pkl"))
    assert left == sorted([build_cache.disk_path("avatar", repr(scene.mannequin)).name,
                           "build-old-a.pkl"])
