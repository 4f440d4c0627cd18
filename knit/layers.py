"""Region factor and the three layers of the hybrid model (paper section 2.3).

Per garment vertex i, two dynamic quantities gathered over a motion (the
paper's "knitwear-body dynamic data"):

  G_i  dynamic gap, m: the signed distance of the vertex's inner particle to
       the body proxy, averaged over the frames (negative inside).
  D_i  detail complexity, m: how far the vertex leaves the smoothed surface of
       its one-ring, d_i(t) = |n_i . (mean_{j in N(i)} x_j - x_i)| (the normal
       part of the umbrella Laplacian: about |H| h^2 for mean curvature H and
       edge length h, so it is large in folds and zero on any plane), with n_i
       the cuboid's own normal (inner to outer particle). D_i is its mean over
       the frames plus its standard deviation: detail, and its variation over
       the motion (a fold that comes and goes counts as much as one that stays).

Both are exponential moving averages in Taichi fields (`ti_kernels.layers`):
rate 1/k on the k-th calibration frame is the exact running mean; rate
1/window afterwards is the live demo's sliding window, where mouse-driven
motion has no clip to calibrate on.

Region factor (paper): sigma_i = a G_i / G_max + (1 - a) D_i / D_max.
Division: the vertices sorted by sigma, the lowest share `tight`, the next
`floating`, the highest `loose` (tight: close to the body, few folds;
loose: far from it, rich in folds). Sigma is first diffused over the mesh
a few times so the layers come in patches, then patches smaller than
`min_island` vertices are absorbed by their neighbours (no islands of a few
cells). On a re-division a vertex keeps its previous layer unless its rank
has moved past the boundary by more than `hysteresis` (a share of the ranks),
so steady motion does not make labels flicker.
"""
from __future__ import annotations

import hashlib
import json
import os
from dataclasses import asdict
from pathlib import Path

import numpy as np

TIGHT, FLOATING, LOOSE = 0, 1, 2
NAMES = ("tight", "floating", "loose")
DIFFUSE_ITERS = 2        # sigma smoothing sweeps before the quantile split


def vertex_adjacency(faces: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """One-ring CSR of a triangle mesh: (offset (n+1,) int32, neighbour (2E,) int32)."""
    f = np.asarray(faces, np.int64)
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    e = np.unique(np.sort(e, axis=1), axis=0)
    src = np.concatenate([e[:, 0], e[:, 1]])
    dst = np.concatenate([e[:, 1], e[:, 0]])
    order = np.lexsort((dst, src))
    offset = np.zeros(n + 1, np.int32)
    np.cumsum(np.bincount(src, minlength=n), out=offset[1:])
    return offset, dst[order].astype(np.int32)


def neighbour_mean(values: np.ndarray, offset: np.ndarray, nbr: np.ndarray) -> np.ndarray:
    """Mean over each vertex's one-ring of values (n,) or (n, k); isolated vertices keep theirs."""
    deg = np.diff(offset)
    sums = np.add.reduceat(values[nbr], offset[:-1].clip(max=len(nbr) - 1), axis=0)
    sums[deg == 0] = 0
    out = values.astype(np.float64).copy()
    has = deg > 0
    out[has] = sums[has] / (deg[has, None] if values.ndim > 1 else deg[has])
    return out


def detail_complexity(x: np.ndarray, normals: np.ndarray, offset: np.ndarray,
                      nbr: np.ndarray) -> np.ndarray:
    """d_i = |n_i . (mean of the one-ring - x_i)|, m (see the module docstring)."""
    n = normals / np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
    return np.abs(np.einsum("ij,ij->i", neighbour_mean(x, offset, nbr) - x, n))


def region_factor(G: np.ndarray, D: np.ndarray, a: float) -> np.ndarray:
    """sigma = a G/G_max + (1 - a) D/D_max (paper); negative gaps (inside) count as 0."""
    G = np.maximum(np.asarray(G, np.float64), 0.0)
    D = np.maximum(np.asarray(D, np.float64), 0.0)
    g = G / G.max() if G.max() > 0 else G
    d = D / D.max() if D.max() > 0 else D
    return a * g + (1.0 - a) * d


def _components(labels: np.ndarray, offset: np.ndarray, nbr: np.ndarray) -> np.ndarray:
    """Connected components of equal labels over the mesh: (n,) component id."""
    from scipy.sparse import csr_matrix
    from scipy.sparse.csgraph import connected_components
    n = len(labels)
    src = np.repeat(np.arange(n), np.diff(offset))
    same = labels[src] == labels[nbr]
    g = csr_matrix((np.ones(same.sum()), (src[same], nbr[same])), shape=(n, n))
    return connected_components(g, directed=False)[1]


def absorb_islands(labels: np.ndarray, offset: np.ndarray, nbr: np.ndarray,
                   min_island: int, max_rounds: int = 4) -> np.ndarray:
    """Relabel every patch of fewer than min_island vertices with the label
    most common on its border."""
    labels = labels.copy()
    if min_island <= 1:
        return labels
    src = np.repeat(np.arange(len(labels)), np.diff(offset))
    for _ in range(max_rounds):
        comp = _components(labels, offset, nbr)
        size = np.bincount(comp)
        small = size[comp] < min_island
        if not small.any():
            break
        border = small[src] & (comp[src] != comp[nbr])
        votes = np.zeros((comp.max() + 1, 3))
        np.add.at(votes, (comp[src[border]], labels[nbr[border]]), 1.0)
        best = votes.argmax(axis=1)
        change = small & (votes[comp].sum(axis=1) > 0)
        labels[change] = best[comp[change]]
    return labels


def _split(s: np.ndarray, b1: float, b2: float) -> tuple[np.ndarray, np.ndarray]:
    """(labels by quantile of s, rank in (0, 1))."""
    n = len(s)
    rank = np.empty(n)
    rank[np.argsort(s, kind="stable")] = (np.arange(n) + 0.5) / n
    labels = np.where(rank < b1, TIGHT, np.where(rank < b2, FLOATING, LOOSE)).astype(np.int8)
    return labels, rank


ISLAND_ROUNDS = 4        # sigma corrections of small patches before the final absorption


def divide(sigma: np.ndarray, ratios, offset: np.ndarray, nbr: np.ndarray, *,
           previous: np.ndarray | None = None, hysteresis: float = 0.0,
           min_island: int = 1) -> np.ndarray:
    """(n,) int8 labels TIGHT / FLOATING / LOOSE from the region factor (see
    the module docstring). ratios: (tight, floating, loose) shares summing to 1.

    A fresh division removes islands in sigma, not in the labels, so the
    quantile split keeps the proportions: a patch smaller than min_island
    takes the mean sigma of its border and the split is redone
    (ISLAND_ROUNDS times). A re-division (`previous` given) splits the plain
    sigma and keeps a previous label within the hysteresis band, and drops
    changes that would form a patch smaller than min_island. Either way,
    what islands remain are then absorbed in the labels."""
    s = np.asarray(sigma, np.float64).copy()
    for _ in range(DIFFUSE_ITERS):
        s = 0.5 * s + 0.5 * neighbour_mean(s, offset, nbr)
    b1 = ratios[0]
    b2 = ratios[0] + ratios[1]
    src = np.repeat(np.arange(len(s)), np.diff(offset))
    again = previous is not None and hysteresis > 0
    for _ in range(ISLAND_ROUNDS if min_island > 1 and not again else 0):
        labels, _ = _split(s, b1, b2)
        comp = _components(labels, offset, nbr)
        small = np.bincount(comp)[comp] < min_island
        if not small.any():
            break
        border = small[src] & (comp[src] != comp[nbr])
        total = np.bincount(comp[src[border]], weights=s[nbr[border]], minlength=comp.max() + 1)
        count = np.bincount(comp[src[border]], minlength=comp.max() + 1)
        has = small & (count[comp] > 0)
        s[has] = total[comp[has]] / count[comp[has]]
    labels, rank = _split(s, b1, b2)
    if again:
        prev = np.asarray(previous, np.int8)
        lo = np.array([0.0, b1, b2])[prev]           # the previous layer's rank interval
        hi = np.array([b1, b2, 1.0])[prev]
        empty = np.array([b1 <= 0, b2 <= b1, b2 >= 1.0])[prev]
        keep = (rank > lo - hysteresis) & (rank < hi + hysteresis) & ~empty
        labels = np.where(keep, prev, labels).astype(np.int8)
        if min_island > 1:          # a change must be a patch of its own, not a speck
            changed = labels != prev
            comp = _components(np.where(changed, labels, 3 + prev), offset, nbr)
            speck = changed & (np.bincount(comp)[comp] < min_island)
            labels = np.where(speck, prev, labels).astype(np.int8)
    return absorb_islands(labels, offset, nbr, min_island).astype(np.int8)


def counts(labels: np.ndarray) -> dict:
    """{"tight": n, "floating": n, "loose": n} vertex counts."""
    c = np.bincount(np.asarray(labels, np.int64), minlength=3)
    return {name: int(c[k]) for k, name in enumerate(NAMES)}


# ---- the calibration cache

CACHE_VERSION = 2      # 2: particle masses floored at 0.7 x the median (knit.cuboid.MASS_FLOOR)


def cache_dir() -> Path:
    """KNITSIM_CACHE, else $XDG_CACHE_HOME/knitsim, else ~/.cache/knitsim."""
    if os.environ.get("KNITSIM_CACHE"):
        return Path(os.environ["KNITSIM_CACHE"])
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "knitsim"


def calibration_key(scene, clip, frames: int, vertex_count: int, substeps: int,
                    rest_x: np.ndarray | None = None) -> str:
    """Hash of everything the calibration depends on: the scene (but not its
    render, layer or remesh settings, which do not change the full-physics
    run on the uniform lattice),
    the clip's keys, the frame count, the mesh size and, where given, the
    rest particle positions (P,3) (so a change to the garment builder is a
    new key)."""
    d = asdict(scene)
    for k in ("render", "layers", "remesh", "path", "name", "pattern"):
        d.pop(k, None)
    payload = {"v": CACHE_VERSION, "scene": d, "frames": frames, "V": vertex_count,
               "substeps": substeps,
               "rest": (None if rest_x is None else hashlib.sha256(
                   np.ascontiguousarray(np.round(np.asarray(rest_x, np.float64), 7)).tobytes()).hexdigest()),
               "clip": [clip.duration, np.round(clip.times, 9).tolist(),
                        np.round(clip.poses, 9).tolist(), np.round(clip.roots, 9).tolist()]}
    return hashlib.sha256(json.dumps(payload, sort_keys=True).encode()).hexdigest()[:20]


def load_calibration(key: str, vertex_count: int):
    """(G, D_mean, D_sq) float32 arrays from the cache, or None."""
    path = cache_dir() / f"calibration-{key}.npz"
    try:
        with np.load(path) as z:
            arrays = tuple(np.asarray(z[k], np.float32) for k in ("G", "D", "D2"))
    except (OSError, KeyError, ValueError):
        return None
    if any(a.shape != (vertex_count,) or not np.all(np.isfinite(a)) for a in arrays):
        return None
    return arrays


def save_calibration(key: str, G, D, D2) -> Path | None:
    """Write the cache atomically; a cache that cannot be written is skipped."""
    from knit.export import atomic_write
    path = cache_dir() / f"calibration-{key}.npz"
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        atomic_write(path, lambda p: np.savez(p, G=G, D=D, D2=D2))
    except OSError:
        return None
    return path
