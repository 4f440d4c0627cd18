"""Self-collision of the garment's loose layer: particle repulsion at the fabric thickness.

Once per frame, `SelfCollision.build_pairs` finds candidate pairs with a
spatial hash (Teschner et al. 2003) built in kernels: each active particle's
cell key (cell size = search radius) is hashed to a bucket, buckets are
filled by a counting sort (atomic counts, a prefix sum, a scatter), and each
particle scans the 27 cells around its own (9 rows of 3 cells that lie in
consecutive buckets), keeping its `max_pairs` nearest active partners within
the radius. Pairs closer than `min_rest_distance` in the rest shape are mesh
neighbours already held by springs, not a fold touching itself, so they are
skipped (take a few stitch spacings, so that fabric merely bunching in its
own plane, a job for its springs, does not repel itself). The lists are then
symmetrised (j kept in i's list iff i is in j's), so each pair is evaluated
from both ends with bit-identical opposite forces: momentum is conserved up
to the rounding of the per-particle sums, as in the CSR spring gather
(ti_kernels/springs.py).

Each substep, `repulsion_force` sums a penalty k (thickness - d) along the
pair's normal plus a dashpot on the approaching normal velocity, over the
fixed lists. Because the lists are fixed for the frame, the search radius
must exceed the thickness by the largest relative approach of two particles
over a frame (e.g. radius = thickness + 2 v_max frame_dt); a contact that
starts deeper than that is missed until the next frame. Particles repel only
particles: a particle can slip through the middle of another sheet's lattice
cell unless the thickness exceeds half the cell's diagonal.

Stability: each pair adds stiffness k along its normal (the transverse,
geometric term k (t - d) / d softens, it does not stiffen), and a particle has
at most max_pairs pairs, so the penalty adds up to `extra_stiffness(k,
max_pairs)` = max_pairs k to the particle's stiffness sum in the Gershgorin
bound of knit.particles.stable_dt (and max_pairs damping to its damping sum).
The caller must add both there, or the substep the springs allow may blow up
at the first deep contact.

Cost (45k particles, 22.5k active, a garment tube with a rolled cuff, radius
6 mm, one CPU thread): build_pairs 4.2 ms, 80 % of it the neighbour scan; a
repulsion pass 0.12 ms. A dense cloud with ~16 neighbours each: 21 ms / 1.5 ms.
Rows of 3 cells in consecutive buckets cut the scan by a quarter (cloud by half)
against 27 separate bucket look-ups.
"""
import numpy as np
import taichi as ti

vec3 = ti.types.vector(3, ti.f32)

SCAN_BLOCK = 1024   # buckets per serial run of the prefix sum; blocks run in parallel


def extra_stiffness(k: float, max_pairs: int) -> float:
    """N/m, the most the penalty adds to one particle's stiffness sum (Gershgorin)."""
    return float(max_pairs) * float(k)


# ---- pure math -------------------------------------------------------------------------

@ti.func
def cell_of(p, inv_cell):
    """Integer 3D cell key of position p (m); cell edge 1 / inv_cell m."""
    return ti.cast(ti.floor(p * inv_cell), ti.i32)


@ti.func
def cell_bucket(c, mask):
    """Hash bucket of cell key c: a hash of (y, z) (Teschner et al. 2003's prime
    XOR, then the murmur3 finaliser so the low bits the power-of-two mask keeps
    depend on every bit), plus x. Cells along x land in consecutive buckets, so
    the three cells of a row around a particle are one contiguous scan."""
    h = (ti.cast(c[1], ti.u32) * ti.u32(19349663)) ^ (ti.cast(c[2], ti.u32) * ti.u32(83492791))
    h ^= h >> ti.u32(16)
    h *= ti.u32(0x85EBCA6B)
    h ^= h >> ti.u32(13)
    return ti.cast((h + ti.cast(c[0], ti.u32)) & ti.cast(mask, ti.u32), ti.i32)


@ti.func
def nearer(d2a, ja, d2b, jb):
    """(d2a, ja) before (d2b, jb): by distance, ties by index, so the lists are deterministic."""
    return d2a < d2b or (d2a == d2b and ja < jb)


@ti.func
def pair_force(xi, xj, vi, vj, thickness, k, damping):
    """Force (N) on i from j: k (t - d) n plus damping (-v_rel.n) n while approaching.

    n = (x_i - x_j) / d. Swapping i and j flips d and the relative velocity
    exactly in floating point, so the scalar is bit-identical and the force
    exactly opposite. Coincident particles (d < 1e-10 m) have no normal: zero force.
    """
    f = vec3(0.0, 0.0, 0.0)
    d = xi - xj
    d2 = d.dot(d)
    if d2 < thickness * thickness and d2 > 1e-20:
        inv_d = 1.0 / ti.sqrt(d2)
        n = d * inv_d
        vn = (vi - vj).dot(n)                              # < 0: approaching
        f = (k * (thickness - d2 * inv_d) - damping * ti.min(vn, 0.0)) * n
    return f


@ti.func
def repulsion_force(i, x, v, pair_count, pair_other, thickness, k, damping):
    """Sum of the pair forces (N) on particle i over its symmetric pair list.

    Call it inside a substep kernel next to the spring gather; pairs come from
    SelfCollision.build_pairs (pair_count (N,), pair_other (N, max_pairs)).
    """
    f = vec3(0.0, 0.0, 0.0)
    xi, vi = x[i], v[i]
    for s in range(pair_count[i]):
        j = pair_other[i, s]
        f += pair_force(xi, x[j], vi, v[j], thickness, k, damping)
    return f


@ti.func
def insert_nearest(i, j, d2, count: ti.template(), other: ti.template(),
                   dist2: ti.template()):
    """Insert j at squared distance d2 into i's ascending nearest list, dropping the farthest."""
    cap = other.shape[1]
    c = count[i]
    if c < cap or nearer(d2, j, dist2[i, cap - 1], other[i, cap - 1]):
        s = ti.min(c, cap - 1)
        while s > 0:
            if not nearer(d2, j, dist2[i, s - 1], other[i, s - 1]):
                break
            dist2[i, s] = dist2[i, s - 1]
            other[i, s] = other[i, s - 1]
            s -= 1
        dist2[i, s] = d2
        other[i, s] = j
        count[i] = ti.min(c + 1, cap)


# ---- kernels: the hash grid ------------------------------------------------------------

@ti.kernel
def count_cells(x: ti.template(), active: ti.template(), n: ti.i32, inv_cell: ti.f32,
                # outputs
                cell_count: ti.template(), cell: ti.template(), bucket: ti.template(),
                slot: ti.template()):
    """Cell and bucket of each active particle and its slot in the bucket (atomic
    count). The cell is stored, not recomputed later: under fast math another
    kernel may round x / r differently at a cell boundary and lose the particle."""
    for b in cell_count:
        cell_count[b] = 0
    mask = cell_count.shape[0] - 1
    for i in range(n):
        if active[i] != 0:
            c = cell_of(x[i], inv_cell)
            b = cell_bucket(c, mask)
            cell[i] = c
            bucket[i] = b
            slot[i] = ti.atomic_add(cell_count[b], 1)


@ti.kernel
def prefix_sum(count: ti.template(),
               # outputs
               block_sum: ti.template(), start: ti.template()):
    """Exclusive prefix sum: start[b] = sum count[:b], start[T] = total. Serial runs of
    SCAN_BLOCK buckets in parallel, a serial pass over the block sums, then offsets added."""
    size = count.shape[0]
    for blk in range(block_sum.shape[0]):
        s = 0
        for b in range(blk * SCAN_BLOCK, ti.min((blk + 1) * SCAN_BLOCK, size)):
            start[b] = s
            s += count[b]
        block_sum[blk] = s
    for _ in range(1):                       # one iteration: its inner loop runs serially
        s = 0
        for blk in range(block_sum.shape[0]):
            t = block_sum[blk]
            block_sum[blk] = s
            s += t
        start[size] = s
    for b in range(size):
        start[b] += block_sum[b // SCAN_BLOCK]


@ti.kernel
def sort_particles(x: ti.template(), rest_x: ti.template(), active: ti.template(), n: ti.i32,
                   cell: ti.template(), bucket: ti.template(), slot: ti.template(),
                   start: ti.template(),
                   # outputs
                   sorted_id: ti.template(), sorted_x: ti.template(),
                   sorted_rest: ti.template(), sorted_cell: ti.template()):
    """The counting sort's scatter: ids, positions, rest positions and cells grouped
    by bucket, so a bucket scan reads contiguous memory instead of chasing ids."""
    for i in range(n):
        if active[i] != 0:
            e = start[bucket[i]] + slot[i]
            sorted_id[e] = i
            sorted_x[e] = x[i]
            sorted_rest[e] = rest_x[i]
            sorted_cell[e] = cell[i]


# ---- kernels: the pair lists -----------------------------------------------------------

@ti.kernel
def find_nearest(x: ti.template(), active: ti.template(), rest_x: ti.template(), n: ti.i32,
                 radius: ti.f32, min_rest_distance: ti.f32, cell: ti.template(),
                 start: ti.template(), sorted_id: ti.template(), sorted_x: ti.template(),
                 sorted_rest: ti.template(), sorted_cell: ti.template(),
                 # outputs
                 cand_count: ti.template(), cand_other: ti.template(),
                 cand_dist2: ti.template()):
    """Each active particle's nearest active partners within radius, not rest neighbours.

    A bucket can hold several cells (hash collisions, and two rows may share
    buckets), so a partner counts only from the row it is really in: each
    partner is seen once.
    """
    r2 = radius * radius
    m2 = min_rest_distance * min_rest_distance
    mask = start.shape[0] - 2
    for i in range(n):
        cand_count[i] = 0
        if active[i] != 0:
            xi, ri, ci = x[i], rest_x[i], cell[i]
            for q in range(9):                   # the 9 rows of 3 cells along x around i
                row = ci + ti.Vector([0, q % 3 - 1, q // 3 - 1])
                b0 = cell_bucket(row - ti.Vector([1, 0, 0]), mask)
                for seg in range(2):             # the 3 buckets, split in 2 if they wrap
                    lo = b0 if seg == 0 else 0
                    hi = ti.min(b0 + 3, mask + 1) if seg == 0 else ti.max(b0 + 2 - mask, 0)
                    for e in range(start[lo], start[hi]):
                        d = sorted_x[e] - xi
                        d2 = d.dot(d)
                        cj = sorted_cell[e]
                        # same row: another row's cell sharing these buckets would
                        # be scanned twice; along x, within radius means within the 3 cells
                        if d2 < r2 and cj[1] == row[1] and cj[2] == row[2]:
                            j = sorted_id[e]
                            dr = sorted_rest[e] - ri
                            if j != i and dr.dot(dr) >= m2:
                                insert_nearest(i, j, d2, cand_count, cand_other, cand_dist2)


@ti.kernel
def keep_mutual(cand_count: ti.template(), cand_other: ti.template(), n: ti.i32,
                # outputs
                pair_count: ti.template(), pair_other: ti.template()):
    """j stays in i's list iff i is in j's: the lists become symmetric. Runs over
    the whole capacity so rows past n from an earlier, larger build are emptied."""
    for i in range(pair_count.shape[0]):
        c = 0
        if i < n:
            for s in range(cand_count[i]):
                j = cand_other[i, s]
                mutual = False
                for t in range(cand_count[j]):
                    if cand_other[j, t] == i:
                        mutual = True
                if mutual:
                    pair_other[i, c] = j
                    c += 1
        pair_count[i] = c


# ---- kernels: forces -------------------------------------------------------------------

@ti.kernel
def gather_repulsion(x: ti.template(), v: ti.template(), n: ti.i32,
                     pair_count: ti.template(), pair_other: ti.template(), thickness: ti.f32,
                     k: ti.f32, damping: ti.f32,
                     # outputs
                     force: ti.template()):
    """force = repulsion on each of the first n particles (N)."""
    for i in range(n):
        force[i] = repulsion_force(i, x, v, pair_count, pair_other, thickness, k, damping)


@ti.kernel
def apply_repulsion(x: ti.template(), inv_mass: ti.template(), active: ti.template(),
                    n: ti.i32, pair_count: ti.template(), pair_other: ti.template(),
                    thickness: ti.f32, k: ti.f32, damping: ti.f32, dt: ti.f32,
                    # outputs
                    force: ti.template(), v: ti.template()):
    """v += dt inv_mass F_repulsion for active particles. Forces are gathered
    into `force` first and applied in a second loop, because the dashpot reads
    the partners' velocities that the kick writes."""
    for i in range(n):
        force[i] = repulsion_force(i, x, v, pair_count, pair_other, thickness, k, damping)
    for i in range(n):
        if active[i] != 0:
            v[i] += dt * inv_mass[i] * force[i]


# ---- the owner of the fields -----------------------------------------------------------

class SelfCollision:
    """Hash grid and per-particle pair lists, allocated once at a capacity
    (Taichi never frees fields). `build_pairs` once per frame; the substep
    reads `pair_count` / `pair_other` through `repulsion_force`."""

    def __init__(self, capacity_particles: int, max_pairs: int = 8,
                 table_size: int | None = None):
        n = int(capacity_particles)
        if n < 1 or max_pairs < 1:
            raise ValueError("SelfCollision: capacity and max_pairs must be >= 1")
        t = table_size or 1 << max(2, (2 * n - 1).bit_length())
        if t < 4 or t & (t - 1):        # >= 4: a row's 3 consecutive buckets are distinct
            raise ValueError(f"SelfCollision: table_size must be a power of two >= 4, got {t}")
        self.capacity, self.max_pairs, self.table_size = n, int(max_pairs), t
        # hash grid
        self.cell_count = ti.field(ti.i32, shape=t)          # (T,) i32, active particles per bucket
        self.cell_start = ti.field(ti.i32, shape=t + 1)      # (T+1,) i32, bucket starts in sorted_id
        self.block_sum = ti.field(ti.i32, shape=-(-t // SCAN_BLOCK))  # (T/B,) i32, scan scratch
        self.cell = ti.Vector.field(3, ti.i32, shape=n)      # (N,) ivec3, cell key (cell = radius)
        self.bucket = ti.field(ti.i32, shape=n)              # (N,) i32, bucket of each particle
        self.slot = ti.field(ti.i32, shape=n)                # (N,) i32, its rank in the bucket
        self.sorted_id = ti.field(ti.i32, shape=n)           # (N,) i32, particle ids by bucket
        self.sorted_x = ti.Vector.field(3, ti.f32, shape=n)  # (N,) vec3 f32, m, x by bucket
        self.sorted_rest = ti.Vector.field(3, ti.f32, shape=n)  # (N,) vec3 f32, m, rest_x by bucket
        self.sorted_cell = ti.Vector.field(3, ti.i32, shape=n)  # (N,) ivec3, cell by bucket
        # nearest lists before symmetrising, ascending distance
        self.cand_count = ti.field(ti.i32, shape=n)          # (N,) i32, entries used
        self.cand_other = ti.field(ti.i32, shape=(n, max_pairs))   # (N, K) i32, partner id
        self.cand_dist2 = ti.field(ti.f32, shape=(n, max_pairs))   # (N, K) f32, m^2
        # the result: symmetric pair lists
        self.pair_count = ti.field(ti.i32, shape=n)          # (N,) i32, pairs of each particle
        self.pair_other = ti.field(ti.i32, shape=(n, max_pairs))   # (N, K) i32, partner id
        self.force = ti.Vector.field(3, ti.f32, shape=n)     # (N,) vec3 f32, N, apply() scratch
        self.particle_count = 0

    def build_pairs(self, x, active, n: int, radius: float, rest_x,
                    min_rest_distance: float) -> None:
        """Pair lists of the first n particles at positions x (m): each active
        particle's max_pairs nearest active partners within radius (m) whose
        rest distance (rest_x, m) is >= min_rest_distance (m), kept only when mutual."""
        if not 0 <= n <= self.capacity:
            raise ValueError(f"build_pairs: n = {n} outside [0, {self.capacity}]")
        if not radius > 0:
            raise ValueError(f"build_pairs: radius must be > 0, got {radius}")
        count_cells(x, active, n, 1.0 / radius, self.cell_count, self.cell, self.bucket,
                    self.slot)
        prefix_sum(self.cell_count, self.block_sum, self.cell_start)
        sort_particles(x, rest_x, active, n, self.cell, self.bucket, self.slot, self.cell_start,
                       self.sorted_id, self.sorted_x, self.sorted_rest, self.sorted_cell)
        find_nearest(x, active, rest_x, n, radius, min_rest_distance, self.cell,
                     self.cell_start, self.sorted_id, self.sorted_x, self.sorted_rest,
                     self.sorted_cell, self.cand_count, self.cand_other, self.cand_dist2)
        keep_mutual(self.cand_count, self.cand_other, n, self.pair_count, self.pair_other)
        self.particle_count = n

    def apply(self, x, v, inv_mass, active, thickness: float, k: float, damping: float,
              dt: float) -> None:
        """v += dt inv_mass F_repulsion over the last build's particles (standalone use)."""
        apply_repulsion(x, inv_mass, active, self.particle_count, self.pair_count,
                        self.pair_other, thickness, k, damping, dt, self.force, v)

    def pairs_numpy(self) -> np.ndarray:
        """(P, 2) int64, the symmetric pair set of the last build, i < j, sorted."""
        n = self.particle_count
        count = self.pair_count.to_numpy()[:n]
        other = self.pair_other.to_numpy()[:n]
        used = np.arange(self.max_pairs)[None, :] < count[:, None]
        i = np.broadcast_to(np.arange(n)[:, None], used.shape)[used]
        j = other[used].astype(np.int64)
        ij = np.stack([i, j], axis=1)[i < j]
        return ij[np.lexsort((ij[:, 1], ij[:, 0]))]
