"""Taichi fields handed on from a collected simulation to the next of the same shapes.

Why: a Taichi kernel's `ti.template()` argument is keyed by the field passed
(taichi 1.7.4: its SNode), so every new set of fields compiles every kernel it
is passed to again: about 13 s per KnitSim on 2 cores with a cold cache (the
substep kernels 4-7 s each, 0.12 s per field's first upload). Taichi never
frees a field either. A process that builds simulations one after another
(the bench, the stability map, the tests) therefore reuses them: the fields a
`KnitSim` allocates while it is being built (`owned_by`) are recorded by the
line that allocated them, and when the simulation is garbage-collected they
go to a free list. The next simulation that allocates, at the same line, the
same kind and shape gets that field back, zeroed, with its kernels compiled.

A field goes back into use only when nothing outside Taichi still refers to
it (`_unreferenced`): an object that outlived its simulation and kept one of
its fields (a renderer, a yarn) keeps it to itself.

Outside `owned_by`, `field`, `vector` and `matrix` are `ti.field`,
`ti.Vector.field` and `ti.Matrix.field`.
"""
from __future__ import annotations

import gc
import sys
import weakref
from contextlib import contextmanager

import taichi as ti

_free: dict[tuple, list] = {}     # key -> fields of collected owners, most recent last
_owners: list[dict] = []          # the owners being built: {"fields": [(key, field)], "seen": {site: n}}
_state = {"program": None, "baseline": None, "hits": 0, "misses": 0}


def _program():
    """The Taichi program now (a new ti.init makes every earlier field invalid)."""
    return ti.lang.impl.get_runtime().prog


def _site() -> str:
    """file:line of the call to field / vector / matrix."""
    f = sys._getframe(3)
    return f"{f.f_code.co_filename}:{f.f_lineno}"


def _allocate(kind: str, make, args: tuple, kwargs: dict):
    if not _owners:
        return make()
    owner = _owners[-1]
    site = _site()
    n = owner["seen"].get(site, 0)
    owner["seen"][site] = n + 1
    key = (site, n, kind, args, tuple(sorted(kwargs.items())))
    f = _take(owner, key)
    if f is None:
        _state["misses"] += 1
        f = make()
    else:
        _state["hits"] += 1
        f.fill(0)
    owner["fields"].append((key, f))
    return f


def _take(owner, key):
    """A free field for key that nobody holds, or None. At the owner's first
    allocation: collect (simulations in reference cycles are finalized then)
    and find which free fields nobody holds, in one scan of the heap."""
    if owner["usable"] is None:
        gc.collect()
        free = [f for pool in _free.values() for f in pool]
        owner["usable"] = {id(f) for f, extra in zip(free, _untracked(free, _free.values()))
                           if extra <= _baseline()} if free else set()
    pool = _free.get(key, [])
    for i in range(len(pool) - 1, -1, -1):
        if id(pool[i]) in owner["usable"]:
            return pool.pop(i)
    return None


def _untracked(objs: list, lists) -> list:
    """For each of objs, the references to it that neither a tuple (Taichi's
    argument caches) nor one of lists holds, nor objs itself; a huge number
    where anything else the collector tracks holds it. A running function's
    local variable is not among the collector's referrers: it shows only in
    the reference count."""
    index = {id(o): i for i, o in enumerate(objs)}
    allowed = {id(p) for p in lists} | {id(objs)}
    held = [0] * len(objs)
    for r in gc.get_referrers(*objs):
        ok = type(r) is tuple or id(r) in allowed
        for i in (index.get(id(x)) for x in gc.get_referents(r)):
            if i is not None:
                held[i] += 1 if ok else 1 << 30
    return [sys.getrefcount(o) - h if h < 1 << 30 else h for o, h in zip(objs, held)]


def _baseline() -> int:
    """`_untracked` of an object held only by one list (it depends on the
    interpreter only: measured once)."""
    if _state.get("baseline") is None:
        probe = [object()]
        _state["baseline"] = _untracked(probe, [])[0]
    return _state["baseline"]


def _release(fields: list) -> None:
    if _state["program"] is not _program():
        return
    for key, f in fields:
        _free.setdefault(key, []).append(f)


@contextmanager
def owned_by(owner):
    """Fields allocated (through this module) inside the block belong to owner:
    they go to the free list when owner is garbage-collected. Nested blocks
    give their fields to the innermost owner."""
    if _state["program"] is not _program():
        _free.clear()
        _state["program"] = _program()
    record = {"fields": [], "seen": {}, "usable": None}
    _owners.append(record)
    try:
        yield
    finally:
        _owners.pop()
        weakref.finalize(owner, _release, record["fields"]).atexit = False


def field(dtype, shape, **kwargs):
    """ti.field(dtype, shape=shape, **kwargs), reused inside `owned_by`."""
    return _allocate("field", lambda: ti.field(dtype, shape=shape, **kwargs),
                     (dtype, _shape(shape)), kwargs)


def vector(n: int, dtype, shape, **kwargs):
    """ti.Vector.field(n, dtype, shape=shape, **kwargs), reused inside `owned_by`."""
    return _allocate("vector", lambda: ti.Vector.field(n, dtype, shape=shape, **kwargs),
                     (n, dtype, _shape(shape)), kwargs)


def matrix(n: int, m: int, dtype, shape, **kwargs):
    """ti.Matrix.field(n, m, dtype, shape=shape, **kwargs), reused inside `owned_by`."""
    return _allocate("matrix", lambda: ti.Matrix.field(n, m, dtype, shape=shape, **kwargs),
                     (n, m, dtype, _shape(shape)), kwargs)


def _shape(shape) -> tuple:
    return tuple(int(s) for s in shape) if isinstance(shape, (tuple, list)) else (int(shape),)


def stats() -> dict:
    """Allocations served from the free list (hits) and made new (misses)."""
    return {"hits": _state["hits"], "misses": _state["misses"],
            "free": sum(len(p) for p in _free.values())}
