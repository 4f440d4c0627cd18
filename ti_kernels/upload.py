"""Many numpy arrays into many fields in one kernel launch.

A field's own `from_numpy` is a template kernel instantiated per field, so a
new simulation compiles one kernel for each field it fills (about 60 ms each
on a cold cache, AMD EPYC: 2.6 s of a coarse simulation's 5.6 s start). Here
the arrays travel as one buffer of 32-bit words, and one kernel, compiled once
for the whole set, writes every field from it (bit casts: the values arrive
bit for bit). Fields of 32-bit types only (f32, i32, u32), scalar, vector or
matrix, any shape.
"""

import numpy as np
import taichi as ti

_NUMPY = {ti.f32: np.float32, ti.i32: np.int32, ti.u32: np.uint32}


@ti.kernel
def _scatter(dsts: ti.template(), layout: ti.template(),
             words: ti.types.ndarray(dtype=ti.u32, ndim=1),
             start: ti.types.ndarray(dtype=ti.i64, ndim=1)):
    """dsts[k][I] from words[start[k] + the row-major offset of I], each field's
    elements (n, m) row-major within (layout[k] = (n, m, strides), n = 0: scalar)."""
    for k in ti.static(range(len(dsts))):
        f = ti.static(dsts[k])
        n, m, strides = ti.static(layout[k])
        for I in ti.grouped(f):
            j = start[k]
            for d in ti.static(range(len(strides))):
                j += ti.cast(I[d], ti.i64) * strides[d]
            if ti.static(n == 0):
                f[I] = ti.bit_cast(words[j], f.dtype)
            elif ti.static(m == 0):
                for c in ti.static(range(n)):
                    f[I][c] = ti.bit_cast(words[j + c], f.dtype)
            else:
                for r in ti.static(range(n)):
                    for c in ti.static(range(m)):
                        f[I][r, c] = ti.bit_cast(words[j + r * m + c], f.dtype)


def _element(f):
    """(n, m) of a field's element: (0, 0) scalar, (n, 0) vector, (n, m) matrix."""
    if not isinstance(f, ti.lang.matrix.MatrixField):
        return 0, 0
    return (f.n, 0) if f.ndim == 1 else (f.n, f.m)


def upload(pairs) -> None:
    """field.from_numpy(array) for each (field, array) of pairs, in one launch.
    Each array must have the field's shape (then its element's) and is
    converted to the field's type as from_numpy would."""
    pairs = list(pairs)
    fields, layout, chunks, start, at = [], [], [], [], 0
    for f, a in pairs:
        if f.dtype not in _NUMPY:
            raise TypeError(f"upload: {f.dtype} fields are not supported (32-bit types only)")
        n, m = _element(f)
        el = () if n == 0 else ((n,) if m == 0 else (n, m))
        want = tuple(f.shape) + el
        a = np.ascontiguousarray(a, dtype=_NUMPY[f.dtype])
        if a.shape != want:
            raise ValueError(f"upload: array of shape {a.shape} for a field of {want}")
        size = max(1, n) * max(1, m)
        strides, s = [], size
        for d in reversed(f.shape):
            strides.append(s)
            s *= int(d)
        fields.append(f)
        layout.append((n, m, tuple(reversed(strides))))
        chunks.append(a.reshape(-1).view(np.uint32))
        start.append(at)
        at += a.size
    if fields:
        _scatter(tuple(fields), tuple(layout), np.concatenate(chunks),
                 np.asarray(start, np.int64))
