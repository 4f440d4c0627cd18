"""ti_kernels.upload: one launch writes what each field's from_numpy would, and
reads what its to_numpy would, bit for bit."""
import numpy as np
import pytest


def test_every_kind_of_field_gets_its_array_bit_for_bit(ti_cpu):
    import taichi as ti
    from ti_kernels.upload import upload
    rng = np.random.default_rng(7)
    fields = [ti.field(ti.f32, shape=37), ti.field(ti.i32, shape=(5, 4)),
              ti.field(ti.u32, shape=(3, 2, 6)), ti.Vector.field(3, ti.f32, shape=11),
              ti.Vector.field(2, ti.i32, shape=(4, 3)), ti.Matrix.field(3, 3, ti.f32, shape=6),
              ti.Matrix.field(2, 4, ti.f32, shape=(2, 3))]
    arrays = []
    for f in fields:
        el = () if not hasattr(f, "n") else ((f.n,) if f.ndim == 1 else (f.n, f.m))
        shape = tuple(f.shape) + el
        bits = rng.integers(0, 2**32, size=shape, dtype=np.uint64).astype(np.uint32)
        if f.dtype == ti.f32:
            bits[..., 0] = np.float32(np.nan).view(np.uint32) + 5   # a NaN payload arrives too
            a = (rng.standard_normal(shape) * 1e3).astype(np.float32)
            a.reshape(-1)[:3] = bits.reshape(-1)[:3].view(np.float32)
        else:
            a = bits.view(np.int32) if f.dtype == ti.i32 else bits
        arrays.append(a)
    upload(zip(fields, arrays))
    from ti_kernels.upload import download
    back = download(fields)
    for f, a, b in zip(fields, arrays, back):
        got = f.to_numpy()
        assert got.shape == a.shape and got.dtype == a.dtype
        np.testing.assert_array_equal(got.view(np.uint32), a.view(np.uint32))
        assert b.shape == a.shape and b.dtype == a.dtype       # and back, payloads too
        np.testing.assert_array_equal(b.view(np.uint32), a.view(np.uint32))


def test_the_same_fields_again_reuse_the_kernel_and_bad_input_is_refused(ti_cpu):
    import taichi as ti
    from ti_kernels import upload as up
    f, g = ti.field(ti.f32, shape=8), ti.Vector.field(3, ti.i32, shape=4)
    up.upload([(f, np.arange(8)), (g, np.ones((4, 3)))])    # converted as from_numpy would
    before = len(up._copy._primal.compiled_kernels)
    up.upload([(f, np.full(8, 2.5)), (g, np.zeros((4, 3)))])
    assert len(up._copy._primal.compiled_kernels) == before
    np.testing.assert_array_equal(f.to_numpy(), np.full(8, 2.5, np.float32))
    with pytest.raises(ValueError, match="shape"):
        up.upload([(g, np.zeros((4, 2)))])                  # a wrong element
    with pytest.raises(TypeError, match="32-bit"):
        up.upload([(ti.field(ti.u8, shape=3), np.zeros(3))])


def test_fewer_rows_write_only_those_and_download_reads_back(ti_cpu):
    """An array with fewer rows than its field writes those rows and keeps the
    rest; download returns what to_numpy would (all rows, or the first
    `rows`), in one launch whatever the row counts."""
    import taichi as ti
    from ti_kernels import upload as up
    rng = np.random.default_rng(3)
    f, g = ti.Vector.field(3, ti.f32, shape=9), ti.Matrix.field(2, 3, ti.i32, shape=(5, 2))
    a = rng.standard_normal((9, 3)).astype(np.float32)
    b = rng.integers(-2**31, 2**31, size=(5, 2, 2, 3), dtype=np.int64).astype(np.int32)
    up.upload([(f, a), (g, b)])
    up.upload([(f, a[:4] + 1), (g, b[:2] * 0)])          # the first rows only
    want_f, want_g = a.copy(), b.copy()
    want_f[:4] += 1
    want_g[:2] = 0
    np.testing.assert_array_equal(f.to_numpy(), want_f)
    np.testing.assert_array_equal(g.to_numpy(), want_g)
    got = up.download([f, g])
    assert [x.dtype for x in got] == [np.float32, np.int32]
    np.testing.assert_array_equal(got[0], want_f)
    np.testing.assert_array_equal(got[1], want_g)
    before = len(up._copy._primal.compiled_kernels)
    head = up.download([f, g], rows=[3, 1])
    assert len(up._copy._primal.compiled_kernels) == before     # another count, the same kernel
    np.testing.assert_array_equal(head[0], want_f[:3])
    np.testing.assert_array_equal(head[1], want_g[:1])
    with pytest.raises(ValueError, match="rows"):
        up.upload([(f, np.zeros((10, 3)))])
    with pytest.raises(ValueError, match="rows"):
        up.download([f], rows=10)
