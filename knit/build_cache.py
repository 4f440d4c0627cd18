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
"""
from __future__ import annotations

import copy
import dataclasses
from collections import OrderedDict

import numpy as np

MAX_ENTRIES = 4          # per kind: the scaling sweep's large lattices do not pile up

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


def _freeze(obj):
    for value in vars(obj).values():
        if isinstance(value, np.ndarray):
            value.setflags(write=False)
    return obj


def avatar(mannequin):
    """The knit.avatar.Avatar of these measurements (shared, read-only arrays)."""
    from knit.avatar import Avatar
    return _remember(_avatars, repr(mannequin), lambda: _freeze(Avatar(mannequin)))


def garment(scene, av):
    """A copy of knit.garment.build_garment(scene, av). The key is the scene
    without its [layers] (the proportions do not change the rest garment)."""
    from knit.config import Layers
    from knit.garment import build_garment
    key = (repr(dataclasses.replace(scene, layers=Layers())), repr(av.m))
    return copy.deepcopy(_remember(_garments, key, lambda: build_garment(scene, av)))


def clear() -> None:
    _avatars.clear()
    _garments.clear()
