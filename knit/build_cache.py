"""The avatar and the rest garment a KnitSim starts from, built once per
process for each mannequin and lattice, not once per simulation.

Both are pure functions of the scene (numpy only: the avatar's round cones
and skinning weights, the garment's rings by ray casting) and take most of a
build on the CPU (about 4.7 of 7.5 s for the preview sweater, AMD EPYC).
A process that builds several simulations of one scene (the accuracy bench's
lockstep variants, the frame budget's first front, the tests) builds them
once. The avatar is shared, its arrays made read-only (a writer raises, it
cannot change another simulation's body); each simulation gets its own deep
copy of the garment. The least recently used entries go past MAX_ENTRIES.

Both are kept on disk too (`build-<kind>-<key>.pkl` in $KNITSIM_BUILD_CACHE,
else `knit.layers.cache_dir()`, beside the layers' calibrations), so a new
process starts from them (the preview sweater 5 s sooner, the default one
9 s, AMD EPYC: every command after the first, and the tests' subprocesses).
The key hashes the inputs (the measurements; GARMENT_INPUTS of the scene),
the source of the modules that build them (SOURCES), numpy's and Python's
versions and DISK_VERSION: an edit to a builder is a new key, never a stale
body. A file that does not load is built again and rewritten; a cache that
cannot be written is skipped. Unpickled bit for bit, so a loaded build is
the build.
"""
from __future__ import annotations

import copy
import hashlib
import os
import pickle
import sys
from collections import OrderedDict
from pathlib import Path

import numpy as np

MAX_ENTRIES = 4          # per kind: the scaling sweep's large lattices do not pile up
DISK_VERSION = 1         # bump when what a build holds changes outside the hashed sources
SOURCES = ("avatar.py", "garment.py", "config.py")     # in knit/: what the builds depend on
GARMENT_INPUTS = ("mannequin", "gauge", "ease")        # what build_garment reads of a scene
MAX_DISK_FILES = 32      # builds kept on disk; the least recently used go (the scaling sweep's)

_avatars: OrderedDict = OrderedDict()     # repr(mannequin) -> Avatar
_garments: OrderedDict = OrderedDict()    # (scene key, avatar key) -> Garment


def _remember(cache: OrderedDict, key, make):
    if key in cache:
        cache.move_to_end(key)
        return cache[key]
    value = make()
    cache[key] = value
    while len(cache) > MAX_ENTRIES:
        cache.popitem(last=False)
    return value


def _source_digest() -> str:
    h = hashlib.sha256()
    for name in SOURCES:
        h.update((Path(__file__).parent / name).read_bytes())
    return h.hexdigest()


def disk_path(kind: str, key) -> Path:
    """Where the build of `kind` ("avatar" or "garment") for `key` is kept."""
    from knit.layers import cache_dir
    folder = Path(os.environ["KNITSIM_BUILD_CACHE"]) if os.environ.get("KNITSIM_BUILD_CACHE") \
        else cache_dir()
    payload = repr((DISK_VERSION, kind, key, _source_digest(), np.__version__,
                    sys.version_info[:2]))
    return folder / f"build-{kind}-{hashlib.sha256(payload.encode()).hexdigest()[:20]}.pkl"


def _on_disk(kind: str, key, make):
    """make(), or the copy of it kept on disk; a build is written atomically
    (knit.export.atomic_write: concurrent processes never see half a file)."""
    path = disk_path(kind, key)
    try:
        with open(path, "rb") as f:
            value = pickle.load(f)
        os.utime(path)       # recently used
        return value
    except Exception:        # absent, unreadable, truncated or from another class layout
        pass
    value = make()
    from knit.export import atomic_write
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        atomic_write(path, lambda p: p.write_bytes(pickle.dumps(value, pickle.HIGHEST_PROTOCOL)))
        _prune(path.parent)
    except OSError:
        pass
    return value


def _prune(folder: Path) -> None:
    """Keep the MAX_DISK_FILES most recently used builds in folder."""
    def used(p):
        try:
            return p.stat().st_mtime
        except OSError:      # another process pruned it
            return 0.0
    files = sorted(folder.glob("build-*.pkl"), key=used, reverse=True)
    for p in files[MAX_DISK_FILES:]:
        try:
            p.unlink()
        except OSError:
            pass


def _freeze(obj):
    for value in vars(obj).values():
        if isinstance(value, np.ndarray):
            value.setflags(write=False)
    return obj


def avatar(mannequin):
    """The knit.avatar.Avatar of these measurements (shared, read-only arrays)."""
    from knit.avatar import Avatar
    key = repr(mannequin)
    return _remember(_avatars, key, lambda: _freeze(_on_disk("avatar", key,
                                                             lambda: Avatar(mannequin))))


def garment(scene, av):
    """A copy of knit.garment.build_garment(scene, av). The key is what the
    build reads of the scene (GARMENT_INPUTS: not its path, layers, material,
    simulation, render or remesh) and the avatar's measurements."""
    from knit.garment import build_garment
    key = tuple(repr(getattr(scene, name)) for name in GARMENT_INPUTS) + (repr(av.m),)
    return copy.deepcopy(_remember(_garments, key,
                                   lambda: _on_disk("garment", key, lambda: build_garment(scene, av))))


def clear() -> None:
    """Forget the builds kept in this process (those on disk stay)."""
    _avatars.clear()
    _garments.clear()
