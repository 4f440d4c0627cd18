"""Generic mass-spring particle system: builder, Taichi data layer, time-step bounds.

The cuboid particle system of the paper (Fig. 2-3) is built on this by
`knit.cuboid`; nothing here knows about knitting beyond the spring kinds.

Newton-style split: a `ParticleSystemBuilder` collects particles and springs
(its `add_*` methods return indices), `finalize()` uploads them once into a
`ParticleModel` of Taichi fields allocated at a fixed capacity, and
`ParticleModel.refill()` rewrites those same fields for a new topology
(the remesher), because Taichi never frees fields it has allocated.

Forces are gathered per particle over a CSR list of its incident springs
(each spring stored twice, once from each end; short rows padded, see
ROW_MIN), so the force kernel writes only its own particle: no atomics, no
colouring.
"""
from __future__ import annotations

import enum
import math
from dataclasses import dataclass

import numpy as np
import taichi as ti

from ti_kernels.springs import LANES, ROW_MIN, SLOTS
from ti_kernels.upload import download, upload

MIN_RUN = 8      # alike rows a block needs (a shorter run is visited particle by particle)


class SpringType(enum.IntEnum):
    """Spring kinds of the cuboid particle system (paper Fig. 2-3)."""
    STRETCH_COURSE = 0       # along a course, same layer, rest w
    STRETCH_WALE = 1         # along a wale, same layer, rest c
    SHEAR = 2                # cell diagonal, same layer
    VOLUMETRIC = 3           # inner to outer particle of one vertex, rest t
    VOLUMETRIC_DIAGONAL = 4  # inner to a neighbour's outer particle
    BENDING = 5              # skip-one along a course or wale, same layer


@dataclass
class ParticleArrays:
    """Host (numpy) copy of a topology and its initial state, float64 unless noted."""
    x: np.ndarray            # (N, 3) m, positions
    v: np.ndarray            # (N, 3) m/s, velocities
    mass: np.ndarray         # (N,) kg
    fixed: np.ndarray        # (N,) bool, fixed particles never move
    inv_mass: np.ndarray     # (N,) 1/kg, 0 where fixed
    spring_ij: np.ndarray    # (M, 2) int32, particle indices
    spring_rest: np.ndarray  # (M,) m
    spring_k: np.ndarray     # (M,) N/m
    spring_kind: np.ndarray  # (M,) int32, SpringType values
    adj_offset: np.ndarray   # (N+1,) int32, CSR row starts of each particle's springs
    adj_other: np.ndarray    # (L,) int32, the spring's other particle; L = 2M + padding
    adj_rest: np.ndarray     # (L,) m
    adj_k: np.ndarray        # (L,) N/m, 0 on padding entries
    pairs: int = 0           # particles g and g + pairs (g < pairs) are paired (build_csr)


# Every CSR row holds at least this many entries: shorter rows, empty ones too,
# get zero-stiffness self entries (other = i, rest 0, k 0: exactly zero force).
# The force gather sums the first ROW_MIN entries of a row in a loop of fixed
# length (ti_kernels.springs.row_force), which LLVM vectorises with no scalar
# remainder; it relies on this padding. A paired particle's row (ParticleSystemBuilder.
# pair_layers) holds ROW_MIN + 1 or more: its pair spring comes last.
# (ROW_MIN itself is defined beside the gather, in ti_kernels.springs.)


def build_csr(n: int, spring_ij: np.ndarray, rest: np.ndarray, k: np.ndarray,
              pairs: int = 0):
    """Per-particle incident-spring lists, each sorted by neighbour index.

    Returns (offset (n+1,), other (L,), rest (L,), k (L,)) with L = 2M + padding:
    each spring appears once from each end; rows are padded to ROW_MIN entries.
    Sorting by neighbour keeps a particle's reads close together in memory.
    With `pairs` P > 0, particles g and g + P (g < P) are paired: the spring
    between them (one is required) is the last entry of both rows, and their
    rows are padded to ROW_MIN + 1 (ti_kernels.springs.pair_accelerations).
    """
    P = int(pairs)
    if P < 0 or 2 * P > n:
        raise ValueError(f"build_csr: {P} pairs need {2 * P} particles, have {n}")
    owner = np.concatenate([spring_ij[:, 0], spring_ij[:, 1]]).astype(np.int64)
    other = np.concatenate([spring_ij[:, 1], spring_ij[:, 0]]).astype(np.int64)
    rest = np.concatenate([rest, rest])
    k = np.concatenate([k, k])
    partner = np.full(n, -1, np.int64)
    partner[:P], partner[P:2 * P] = np.arange(P, 2 * P), np.arange(P)
    is_pair = (partner[owner] == other)
    if P:
        first = np.zeros(len(owner), bool)      # one pair entry per row, the first found
        cand = np.flatnonzero(is_pair)
        _, at = np.unique(owner[cand], return_index=True)
        first[cand[at]] = True
        is_pair = first
        missing = np.setdiff1d(np.arange(2 * P), owner[is_pair])
        if len(missing):
            g = int(missing[0]) % P
            raise ValueError(f"build_csr: pair {g}, {g + P} has no spring between them")
    degree = np.bincount(owner, minlength=n)
    need = np.where(partner >= 0, ROW_MIN + 1, ROW_MIN)
    pad = np.repeat(np.arange(n), np.maximum(need - degree, 0))
    owner = np.concatenate([owner, pad])
    other = np.concatenate([other, pad])
    rest = np.concatenate([rest, np.zeros(len(pad))])
    k = np.concatenate([k, np.zeros(len(pad))])
    is_pair = np.concatenate([is_pair, np.zeros(len(pad), bool)])
    order = np.lexsort((other, is_pair, owner))
    offset = np.zeros(n + 1, np.int32)
    np.cumsum(np.bincount(owner, minlength=n), out=offset[1:])
    return offset, other[order].astype(np.int32), rest[order], k[order]


@dataclass
class Blocks:
    """Runs of LANES consecutive particles whose CSR rows are alike, for the
    force kernel that visits a block's particles together
    (ti_kernels.springs.block_forces). Rows of SLOTS entries are alike when
    entry s of each is a spring to the particle at the same offset
    (other - self) and of the same stiffness for every s: on the loop lattice,
    where a course's particles are numbered in order, most stretches of a
    course are (runs break at a course's ends and where it increases or
    decreases). A run of L >= LANES alike particles becomes L // LANES blocks,
    plus one ending at the run's end when L is not a multiple (it overlaps
    the one before: its first `first` lanes belong to that one and are not
    kicked twice). A shorter run of MIN_RUN or more becomes one block whose
    lanes outside the run (their neighbours at the run's offsets, all in
    range) are computed but not kicked: lanes [first, last) are the block's.
    On the default sweater 83 % of the particles are in blocks (74 % with
    whole runs of LANES only; the substep measured the same within the noise
    for MIN_RUN 6, 8, 11 and 16: 0.85-0.87x the unblocked one, 30 alternating
    rounds in a busy hour).

    start   (R,) int32: the block's first particle
    first   (R,) int32: its first lane to kick (0 but in a run's last block)
    last    (R,) int32: past its last lane to kick (LANES but in a short run's)
    offset  (R, SLOTS) int32: entry s's neighbour is particle start + l + offset[s]
    k       (R, SLOTS) float64: entry s's stiffness (N/m), the same in every lane
    pair    (Q,) int32: particles g < pairs outside every block whose partner
            g + pairs is outside too: visited as a pair (pair_row_accelerations)
    single  (S,) int32: every other particle outside the blocks
    """
    start: np.ndarray
    first: np.ndarray
    last: np.ndarray
    offset: np.ndarray
    k: np.ndarray
    pair: np.ndarray
    single: np.ndarray

    @property
    def covered(self) -> int:
        """Particles in blocks."""
        return int(np.sum(self.last - self.first))


def find_blocks(offset: np.ndarray, other: np.ndarray, k: np.ndarray, pairs: int = 0) -> Blocks:
    """The Blocks of a CSR (build_csr's offset, other, k) of len(offset) - 1 particles."""
    n = len(offset) - 1
    length = np.diff(offset)
    full = length == SLOTS
    rel = np.zeros((n, SLOTS), np.int64)
    rows = np.flatnonzero(full)
    stiff = np.zeros((n, SLOTS))
    rel[rows] = other[offset[rows, None] + np.arange(SLOTS)] - rows[:, None]
    stiff[rows] = k[offset[rows, None] + np.arange(SLOTS)]
    same = np.zeros(n, bool)                  # particle i's row is like i - 1's
    same[1:] = (full[1:] & full[:-1] & np.all(rel[1:] == rel[:-1], axis=1)
                & np.all(stiff[1:] == stiff[:-1], axis=1))
    heads = np.flatnonzero(~same)             # each run's first particle
    lens = np.diff(np.append(heads, n))
    keep = full[heads] & (lens >= MIN_RUN)
    start, first, last, like = [], [], [], []
    for h, L in zip(heads[keep].tolist(), lens[keep].tolist()):
        if L >= LANES:                        # whole blocks, the last overlapping
            s0 = list(range(h, h + L - LANES + 1, LANES))
            if L % LANES:
                s0.append(h + L - LANES)
            start += s0
            first += [0] * (L // LANES) + ([LANES - L % LANES] if L % LANES else [])
            last += [LANES] * len(s0)
            like += [h] * len(s0)
            continue
        # a short run: one block with lanes of other particles beside it, read
        # (with the run's offsets, so every neighbour index must be in range) but
        # not kicked
        for s0 in (h, h + L - LANES):
            lo, hi = s0 + rel[h].min(), s0 + LANES - 1 + rel[h].max()
            if s0 >= 0 and s0 + LANES <= n and lo >= 0 and hi < n:
                start.append(s0)
                first.append(h - s0)
                last.append(h - s0 + L)
                like.append(h)
                break
    start = np.asarray(start, np.int32)
    first = np.asarray(first, np.int32)
    last = np.asarray(last, np.int32)
    like = np.asarray(like, np.int64)
    inside = np.zeros(n, bool)
    for s0, f, e in zip(start.tolist(), first.tolist(), last.tolist()):
        inside[s0 + f:s0 + e] = True
    P = int(pairs)
    g = np.arange(P)
    pair = g[~inside[g] & ~inside[g + P]]
    rest = np.ones(n, bool)
    rest[inside] = False
    rest[pair] = rest[pair + P] = False
    return Blocks(start=start, first=first, last=last,
                  offset=rel[like].astype(np.int32).reshape(-1, SLOTS),
                  k=stiff[like].reshape(-1, SLOTS),
                  pair=pair.astype(np.int32), single=np.flatnonzero(rest).astype(np.int32))


class ParticleSystemBuilder:
    """Collects particles and springs; `finalize()` makes a ParticleModel."""

    def __init__(self):
        self._px, self._pmass, self._pfixed = [], [], []            # per-particle chunks
        self._si, self._sj, self._srest, self._sk, self._skind = [], [], [], [], []
        self.particle_count = 0
        self.spring_count = 0
        self.pairs = 0

    def pair_layers(self, count: int) -> None:
        """Pair particle g with g + count for g < count (the cuboid's inner and
        outer particle of a vertex): a spring must join each pair; the force
        kernel evaluates it once for both (build_csr, ti_kernels.springs)."""
        if count < 0:
            raise ValueError("pair_layers: count must be >= 0")
        self.pairs = int(count)

    def add_particle(self, x, mass: float, fixed: bool = False) -> int:
        """One particle at x (3,) m of mass kg; returns its index."""
        return int(self.add_particles(np.reshape(x, (1, 3)), mass, fixed)[0])

    def add_particles(self, x, mass, fixed=False) -> np.ndarray:
        """Particles at x (N, 3) m; mass kg and fixed scalars or (N,). Returns indices."""
        x = np.asarray(x, np.float64).reshape(-1, 3)
        n = len(x)
        mass = np.broadcast_to(np.asarray(mass, np.float64), (n,)).copy()
        fixed = np.broadcast_to(np.asarray(fixed, bool), (n,)).copy()
        if not np.all(np.isfinite(x)):
            raise ValueError("add_particles: positions must be finite")
        if not np.all(np.isfinite(mass) & (mass > 0)):
            raise ValueError("add_particles: mass must be finite and > 0 (fixed particles too)")
        self._px.append(x), self._pmass.append(mass), self._pfixed.append(fixed)
        first = self.particle_count
        self.particle_count += n
        return np.arange(first, self.particle_count)

    def add_spring(self, i: int, j: int, rest: float, k: float, kind: SpringType) -> int:
        """One spring between particles i and j: rest m, stiffness k N/m. Returns its index."""
        return int(self.add_springs([i], [j], rest, k, kind)[0])

    def add_springs(self, i, j, rest, k, kind) -> np.ndarray:
        """Springs i[m]-j[m] (M,); rest m, k N/m and kind scalars or (M,). Returns indices."""
        i = np.asarray(i, np.int64).ravel()
        j = np.asarray(j, np.int64).ravel()
        m = len(i)
        if len(j) != m:
            raise ValueError(f"add_springs: i and j differ in length ({m} vs {len(j)})")
        rest = np.broadcast_to(np.asarray(rest, np.float64), (m,)).copy()
        k = np.broadcast_to(np.asarray(k, np.float64), (m,)).copy()
        kind = np.broadcast_to(np.asarray(kind, np.int64), (m,)).astype(np.int32)
        n = self.particle_count
        if m and (i.min() < 0 or j.min() < 0 or i.max() >= n or j.max() >= n):
            raise ValueError(f"add_springs: particle index out of range [0, {n})")
        if np.any(i == j):
            raise ValueError("add_springs: a spring joins a particle to itself")
        if not np.all(np.isfinite(rest) & (rest > 0)):
            raise ValueError("add_springs: rest length must be finite and > 0")
        if not np.all(np.isfinite(k) & (k >= 0)):
            raise ValueError("add_springs: stiffness must be finite and >= 0")
        if not np.all(np.isin(kind, [t.value for t in SpringType])):
            raise ValueError("add_springs: kind must be a SpringType")
        for store, a in zip((self._si, self._sj, self._srest, self._sk, self._skind),
                            (i, j, rest, k, kind)):
            store.append(a)
        first = self.spring_count
        self.spring_count += m
        return np.arange(first, self.spring_count)

    def arrays(self) -> ParticleArrays:
        """Everything added so far as numpy arrays, with the CSR built."""
        cat = lambda chunks, shape, dt: (np.concatenate(chunks).astype(dt) if chunks
                                         else np.zeros(shape, dt))
        x = cat(self._px, (0, 3), np.float64)
        mass = cat(self._pmass, (0,), np.float64)
        fixed = cat(self._pfixed, (0,), bool)
        ij = np.stack([cat(self._si, (0,), np.int32), cat(self._sj, (0,), np.int32)], axis=1)
        rest = cat(self._srest, (0,), np.float64)
        k = cat(self._sk, (0,), np.float64)
        offset, other, adj_rest, adj_k = build_csr(len(x), ij, rest, k, self.pairs)
        return ParticleArrays(
            x=x, v=np.zeros_like(x), mass=mass, fixed=fixed,
            inv_mass=np.where(fixed, 0.0, 1.0 / mass), spring_ij=ij, spring_rest=rest,
            spring_k=k, spring_kind=cat(self._skind, (0,), np.int32), adj_offset=offset,
            adj_other=other, adj_rest=adj_rest, adj_k=adj_k, pairs=self.pairs)

    def finalize(self, capacity_particles: int | None = None,
                 capacity_springs: int | None = None) -> "ParticleModel":
        """Allocate fields (at least the current counts) and upload. Needs ti.init first."""
        model = ParticleModel(max(capacity_particles or 0, self.particle_count, 1),
                              max(capacity_springs or 0, self.spring_count, 1))
        model.refill(self)
        return model


def padded(a: np.ndarray, length: int, dtype, fill=0) -> np.ndarray:
    """a as dtype in the head of an array of `length` rows (a field's
    capacity), `fill` after."""
    out = np.full((length,) + a.shape[1:], fill, dtype)
    out[:len(a)] = a
    return out


class ParticleModel:
    """Taichi fields of one particle system, allocated once at capacity.

    Kernels loop over the first `particle_count` particles; entries beyond the
    counts are padding (zero mass, empty CSR rows). `host` holds the numpy
    topology of the last refill (tests, energy, drawing).
    """

    def __init__(self, capacity_particles: int, capacity_springs: int):
        n, m = capacity_particles, capacity_springs
        self.capacity_particles, self.capacity_springs = n, m
        e = 2 * m + (ROW_MIN + 1) * n  # CSR entries: both ends of each spring, plus padding
        self.capacity_entries = e
        self.x = ti.Vector.field(3, ti.f32, shape=n)        # (N,) vec3 f32, m, positions
        self.v = ti.Vector.field(3, ti.f32, shape=n)        # (N,) vec3 f32, m/s, velocities
        self.a = ti.Vector.field(3, ti.f32, shape=n)        # (N,) vec3 f32, m/s^2, a(t) for Verlet
        self.v_pred = ti.Vector.field(3, ti.f32, shape=n)   # (N,) vec3 f32, m/s, v + a dt (dashpots)
        self.inv_mass = ti.field(ti.f32, shape=n)           # (N,) f32, 1/kg, 0 = fixed
        self.adj_offset = ti.field(ti.i32, shape=n + 1)     # (N+1,) i32, CSR row start per particle
        self.adj_other = ti.field(ti.i32, shape=e)          # (L,) i32, other end of each spring
        self.adj_kr = ti.field(ti.f32, shape=e)             # (L,) f32, N, stiffness x rest length
        self.adj_k = ti.field(ti.f32, shape=e)              # (L,) f32, N/m, stiffness (0 = pad)
        self.spring_ij = ti.Vector.field(2, ti.i32, shape=m)  # (M,) vec2 i32, the two particles
        self.spring_rest = ti.field(ti.f32, shape=m)        # (M,) f32, m
        self.spring_k = ti.field(ti.f32, shape=m)           # (M,) f32, N/m
        self.spring_kind = ti.field(ti.i32, shape=m)        # (M,) i32, SpringType
        # the force kernel's blocks of alike rows (Blocks; at most n / 8: a run of
        # L >= LANES particles makes ceil(L / LANES) <= L / 8 blocks)
        cb = n // 8 + 1
        self.blk_start = ti.field(ti.i32, shape=cb)          # (R,) i32, first particle
        self.blk_first = ti.field(ti.i32, shape=cb)          # (R,) i32, first lane kicked
        self.blk_last = ti.field(ti.i32, shape=cb)           # (R,) i32, past the last one
        self.blk_offset = ti.field(ti.i32, shape=(cb, SLOTS))  # (R, SLOTS) i32, neighbour - self
        blk = (cb, SLOTS, LANES)
        self.ell_kr = ti.field(ti.f32, shape=blk)   # (R, SLOTS, LANES) f32, N: k x rest
        self.blk_k = ti.field(ti.f32, shape=(cb, SLOTS))  # (R, SLOTS) f32, N/m: entry s's k
        self.irr_pair = ti.field(ti.i32, shape=n)   # (Q,) i32, pairs outside the blocks
        self.irr_single = ti.field(ti.i32, shape=n)  # (S,) i32, the other particles outside
        self.halo = ti.field(ti.u8, shape=n)   # (N,) u8, 1: outside the blocks or beside one
        # the rows of the particles outside the blocks, copied in visit order (pair
        # g's rows, then g + pairs's, for each of irr_pair; then irr_single's), so
        # the visits read them as one stream: (2Q + S + 1,) i32 row starts, then
        # (L,) i32 neighbours, f32 k x rest (N), f32 k (N/m)
        self.irr_offset = ti.field(ti.i32, shape=n + 1)
        self.irr_other = ti.field(ti.i32, shape=e)
        self.irr_kr = ti.field(ti.f32, shape=e)
        self.irr_k = ti.field(ti.f32, shape=e)
        self.blocks: Blocks | None = None
        self.particle_count = 0
        self.spring_count = 0
        self.host: ParticleArrays | None = None
        self.a_source = None  # (gravity, damping) a was computed with; None = stale

    def refill(self, builder: ParticleSystemBuilder) -> None:
        """Rewrite every field for the builder's topology and initial state."""
        h = builder.arrays()
        n, m = len(h.x), len(h.spring_ij)
        if n > self.capacity_particles or m > self.capacity_springs:
            raise ValueError(f"refill: {n} particles / {m} springs exceed capacity "
                             f"{self.capacity_particles} / {self.capacity_springs}")
        cn, cm = self.capacity_particles, self.capacity_springs
        ce, used = self.capacity_entries, len(h.adj_other)
        zeros3 = np.zeros((cn, 3), np.float32)
        upload([(self.x, padded(h.x, cn, np.float32)), (self.v, padded(h.v, cn, np.float32)),
                (self.a, zeros3), (self.v_pred, zeros3),
                (self.inv_mass, padded(h.inv_mass, cn, np.float32)),
                (self.adj_offset, padded(h.adj_offset, cn + 1, np.int32, fill=used)),
                (self.adj_other, padded(h.adj_other, ce, np.int32)),
                (self.adj_kr, padded(h.adj_k * h.adj_rest, ce, np.float32)),
                (self.adj_k, padded(h.adj_k, ce, np.float32)),
                (self.spring_ij, padded(h.spring_ij, cm, np.int32)),
                (self.spring_rest, padded(h.spring_rest, cm, np.float32, fill=1)),
                (self.spring_k, padded(h.spring_k, cm, np.float32)),
                (self.spring_kind, padded(h.spring_kind, cm, np.int32)),
                *self._block_arrays(h)])             # one launch (ti_kernels.upload)
        self.particle_count, self.spring_count, self.host = n, m, h
        self.a_source = None

    def _block_arrays(self, h: ParticleArrays) -> list:
        """The blocks of h's CSR (find_blocks) with their lanes' k x rest and k, the
        rest's rows copied in visit order, as (field, array) pairs; the halo is
        written here (u8)."""
        b = find_blocks(h.adj_offset, h.adj_other, h.adj_k, h.pairs)
        cn, cb = self.capacity_particles, self.blk_start.shape[0]
        lanes = b.start[:, None] + np.arange(LANES)                   # (R, LANES): every lane read
        entry = h.adj_offset[lanes][:, None, :] + np.arange(SLOTS)[None, :, None]
        kr = h.adj_k * h.adj_rest
        rows = np.concatenate([np.stack([b.pair, b.pair + h.pairs], 1).ravel(), b.single])
        length = np.diff(h.adj_offset)[rows]
        start = np.zeros(len(rows) + 1, np.int64)
        np.cumsum(length, out=start[1:])
        src = np.repeat(h.adj_offset[rows], length) + np.arange(start[-1]) - np.repeat(
            start[:-1], length)                                         # CSR entry of each copy
        ce = self.capacity_entries
        halo = np.zeros(cn, np.uint8)
        halo[rows] = 1
        halo[h.adj_other[src]] = 1
        self.halo.from_numpy(halo)
        self.blocks = b
        return [(self.blk_start, padded(b.start, cb, np.int32)),
                (self.blk_first, padded(b.first, cb, np.int32)),
                (self.blk_last, padded(b.last, cb, np.int32)),
                (self.blk_offset, padded(b.offset, cb, np.int32)),
                (self.ell_kr, padded(kr[entry].astype(np.float32), cb, np.float32)),
                (self.blk_k, padded(b.k, cb, np.float32)),
                (self.irr_offset, padded(start, cn + 1, np.int32, fill=start[-1])),
                (self.irr_other, padded(h.adj_other[src], ce, np.int32)),
                (self.irr_kr, padded(kr[src], ce, np.float32)),
                (self.irr_k, padded(h.adj_k[src], ce, np.float32)),
                (self.irr_pair, padded(b.pair, cn, np.int32)),
                (self.irr_single, padded(b.single, cn, np.int32))]

    @property
    def pairs(self) -> int:
        """Particles g and g + pairs (g < pairs) are paired (build_csr); 0 before a refill."""
        return self.host.pairs if self.host is not None else 0

    def scale_stiffness(self, factor: float) -> None:
        """Every spring `factor` times stiffer, rest lengths kept: the CSR's k and
        k x rest together (the force gather reads both). The step is not
        recomputed here: that is the caller's (knit.particles.stable_dt)."""
        f = np.float32(factor)
        fields = (self.adj_k, self.adj_kr, self.blk_k, self.ell_kr, self.irr_k, self.irr_kr)
        upload([(field, a * f) for field, a in zip(fields, download(fields))])  # a launch each way
        self.a_source = None

    def set_state(self, x=None, v=None) -> None:
        """Overwrite positions (N, 3) m and/or velocities (N, 3) m/s from numpy:
        the first N = particle_count rows, in one launch (ti_kernels.upload); a
        single row is broadcast."""
        n = self.particle_count
        upload([(field, np.broadcast_to(np.asarray(value, np.float32).reshape(-1, 3), (n, 3)))
                for field, value in ((self.x, x), (self.v, v)) if value is not None])
        self.a_source = None

    def positions(self) -> np.ndarray:
        """(N, 3) float32 m, a copy of x."""
        return self.x.to_numpy()[:self.particle_count]

    def velocities(self) -> np.ndarray:
        """(N, 3) float32 m/s, a copy of v."""
        return self.v.to_numpy()[:self.particle_count]

    def accelerations(self) -> np.ndarray:
        """(N, 3) float32 m/s^2, a copy of a."""
        return self.a.to_numpy()[:self.particle_count]


def stable_dt(mass, spring_ij, k, *, fixed=None, damping=0.0, extra_k=0.0) -> float:
    """Largest dt (s) for which velocity Verlet stays stable, from a Gershgorin bound.

    Undamped: min_i sqrt(2 m_i / sum_j k_ij). Why: Gershgorin on M^-1 K (K is
    bounded by the weighted graph Laplacian for any stretch) gives
    omega_max^2 <= max_i 2 sum_j k_ij / m_i, and leapfrog/Verlet needs
    omega dt < 2. Fixed particles are skipped (they do not move).

    With dashpots (damping N s/m, scalar or (M,)), evaluated explicitly at the
    predicted velocity, one mode x'' = -w^2 x - g x' is stable iff
    (w dt / 2)^2 + g dt <= 1 (checked numerically on the 3x3 step matrix);
    bounding w^2 and g = 2 sum_j c_ij / m_i by Gershgorin likewise gives the
    root returned. Exact per mode when c is proportional to k; otherwise a
    safe estimate.

    extra_k (N/m) is added to every particle's stiffness sum: contact
    penalties that may switch on during a step (self-collision).
    """
    mass = np.asarray(mass, np.float64)
    ij = np.asarray(spring_ij, np.int64).reshape(-1, 2)
    n = len(mass)
    free = np.ones(n, bool) if fixed is None else ~np.asarray(fixed, bool)
    k = np.broadcast_to(np.asarray(k, np.float64), (len(ij),))
    c = np.broadcast_to(np.asarray(damping, np.float64), (len(ij),))
    ksum = np.bincount(ij.ravel(), weights=np.repeat(k, 2), minlength=n) + float(extra_k)
    csum = np.bincount(ij.ravel(), weights=np.repeat(c, 2), minlength=n)
    if not np.any(free):
        return math.inf
    w2 = np.max(2.0 * ksum[free] / mass[free])   # 1/s^2, omega_max^2 bound
    g = np.max(2.0 * csum[free] / mass[free])    # 1/s, damping-rate bound
    if w2 <= 0 and g <= 0:
        return math.inf
    return float(2.0 / (g + math.sqrt(g * g + w2)))  # root of (w2/4) dt^2 + g dt = 1


def substeps_for(frame_dt: float, dt_bound: float, safety: float = 0.9) -> int:
    """Fewest equal substeps per frame with substep dt <= safety * dt_bound."""
    if not (frame_dt > 0 and safety > 0):
        raise ValueError("substeps_for: frame_dt and safety must be > 0")
    if not dt_bound > 0:
        raise ValueError(f"substeps_for: stability bound must be > 0, got {dt_bound}")
    return max(1, math.ceil(frame_dt / (safety * dt_bound) - 1e-9))
