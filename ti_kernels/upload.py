"""Many numpy arrays into many fields, or many fields into numpy, in one launch.

A field's own `from_numpy` / `to_numpy` is a template kernel instantiated per
field, so a new simulation compiled one kernel for each field it filled or
read (about 60 ms each on a cold cache, AMD EPYC: 2.6 s of a coarse
simulation's 5.6 s start). Here the arrays travel as one buffer of 32-bit
words, and one kernel, compiled once for the whole set of fields, writes
(`upload`) or reads (`download`) every field from it with bit casts: the
values arrive bit for bit. Fields of 32-bit types only (f32, i32, u32),
scalar, vector or matrix, any shape.

The kernel (`_copy`, one instance per set of fields and direction) is ONE
parallel loop over the elements of all its fields, each element finding its
field by a chain of range tests (22 fields of a refill's
sizes, cold cache, opt_level 0, AMD EPYC: 22 from_numpy 1.6-2.0 s, the upload
as a loop per field 0.97 s, as one loop 0.63 s; 22 to_numpy 1.7-1.9 s, the
download as a loop per field 0.93-1.06 s, as one loop 0.52-0.68 s).

An array may have fewer rows (along the first axis) than its field: those
rows are written, the rest of the field is left as it is; `download` reads
the first `rows` rows the same way. The row counts are launch arguments, so
another count reuses the kernel.
"""

import numpy as np
import taichi as ti

_NUMPY = {ti.f32: np.float32, ti.i32: np.int32, ti.u32: np.uint32}


@ti.func
def _unravel(l, shape: ti.template()):
    """The multi-index of row-major element l of a field of `shape`."""
    nd = ti.static(len(shape))
    I = ti.Vector.zero(ti.i32, nd)
    r = l
    for d in ti.static(range(nd)):
        axis = ti.static(nd - 1 - d)
        if ti.static(axis == 0):
            I[0] = r
        else:
            I[axis] = r % shape[axis]
            r //= shape[axis]
    return I


@ti.func
def _write(f: ti.template(), I, n: ti.template(), m: ti.template(), words: ti.template(), j):
    """f[I] from words[j:] (n, m: the element's shape, n = 0 scalar, m = 0 vector)."""
    if ti.static(n == 0):
        f[I] = ti.bit_cast(words[j], f.dtype)
    elif ti.static(m == 0):
        for c in ti.static(range(n)):
            f[I][c] = ti.bit_cast(words[j + c], f.dtype)
    else:
        for r in ti.static(range(n)):
            for c in ti.static(range(m)):
                f[I][r, c] = ti.bit_cast(words[j + r * m + c], f.dtype)


@ti.func
def _read(f: ti.template(), I, n: ti.template(), m: ti.template(), words: ti.template(), j):
    """words[j:] from f[I]."""
    v = f[I]                      # the element once, then its components
    if ti.static(n == 0):
        words[j] = ti.bit_cast(v, ti.u32)
    elif ti.static(m == 0):
        for c in ti.static(range(n)):
            words[j + c] = ti.bit_cast(v[c], ti.u32)
    else:
        for r in ti.static(range(n)):
            for c in ti.static(range(m)):
                words[j + r * m + c] = ti.bit_cast(v[r, c], ti.u32)


@ti.kernel
def _copy(fields: ti.template(), layout: ti.template(), total: ti.i32,
          words: ti.types.ndarray(dtype=ti.u32, ndim=1),
          bounds: ti.types.ndarray(dtype=ti.i32, ndim=1),
          wstart: ti.types.ndarray(dtype=ti.i64, ndim=1), to_words: ti.template()):
    """fields[k][I] from words[wstart[k] + (e - bounds[k]) x size] for the
    elements e in [bounds[k], bounds[k + 1]) (layout[k] = (n, m, shape)), or
    with to_words the words from the fields."""
    for e in range(total):
        for k in ti.static(range(len(fields))):
            f = ti.static(fields[k])
            n, m, shape = ti.static(layout[k])
            if bounds[k] <= e < bounds[k + 1]:
                l = e - bounds[k]
                j = wstart[k] + ti.cast(l, ti.i64) * ti.static(max(1, n) * max(1, m))
                if ti.static(to_words):
                    _read(f, _unravel(l, shape), n, m, words, j)
                else:
                    _write(f, _unravel(l, shape), n, m, words, j)


def _element(f):
    """(n, m) of a field's element: (0, 0) scalar, (n, 0) vector, (n, m) matrix."""
    if not isinstance(f, ti.lang.matrix.MatrixField):
        return 0, 0
    return (f.n, 0) if f.ndim == 1 else (f.n, f.m)


def _plan(fields, rows):
    """(layout, element bounds, word starts, row shapes) of the fields' first rows."""
    layout, bounds, wstart, shapes, e, w = [], [0], [], [], 0, 0
    for f, r in zip(fields, rows):
        if f.dtype not in _NUMPY:
            raise TypeError(f"upload: {f.dtype} fields are not supported (32-bit types only)")
        n, m = _element(f)
        el = () if n == 0 else ((n,) if m == 0 else (n, m))
        shape = tuple(int(d) for d in f.shape)
        if not 0 <= r <= shape[0]:
            raise ValueError(f"upload: {r} rows for a field of {shape[0]}")
        count = r * int(np.prod(shape[1:], dtype=np.int64))
        layout.append((n, m, shape))
        wstart.append(w)
        shapes.append((r,) + shape[1:] + el)
        e += count
        w += count * max(1, n) * max(1, m)
        bounds.append(e)
    if e >= 2 ** 31:
        raise ValueError(f"upload: {e} elements in one launch (at most 2^31 - 1)")
    return (tuple(layout), np.asarray(bounds, np.int32), np.asarray(wstart, np.int64),
            shapes, w)


def upload(pairs) -> None:
    """field.from_numpy(array) for each (field, array) of pairs, in one launch.
    Each array must have the field's shape (then its element's), or fewer rows
    along the first axis (the field's other rows are kept), and is converted
    to the field's type as from_numpy would."""
    pairs = list(pairs)
    if not pairs:
        return
    fields = [f for f, _ in pairs]
    rows = [len(a) if np.ndim(a) else 0 for _, a in pairs]
    layout, bounds, wstart, shapes, _ = _plan(fields, rows)
    chunks = []
    for (f, a), want in zip(pairs, shapes):
        a = np.ascontiguousarray(a, dtype=_NUMPY[f.dtype])
        if a.shape != want:
            raise ValueError(f"upload: array of shape {a.shape} for a field of "
                             f"{tuple(f.shape) + want[len(f.shape):]}")
        chunks.append(a.reshape(-1).view(np.uint32))
    _copy(tuple(fields), layout, int(bounds[-1]), np.concatenate(chunks), bounds, wstart, False)


def download(fields, rows=None) -> list:
    """[field.to_numpy() for field in fields], in one launch; with rows (an int
    for all, or one per field) only the first rows rows of each."""
    fields = list(fields)
    if rows is None:
        rows = [int(f.shape[0]) for f in fields]
    elif np.ndim(rows) == 0:
        rows = [int(rows)] * len(fields)
    layout, bounds, wstart, shapes, size = _plan(fields, rows)
    words = np.empty(size, np.uint32)
    if fields:
        _copy(tuple(fields), layout, int(bounds[-1]), words, bounds, wstart, True)
    return [words[w0:w0 + int(np.prod(s, dtype=np.int64))].view(_NUMPY[f.dtype]).reshape(s)
            for f, w0, s in zip(fields, wstart, shapes)]
