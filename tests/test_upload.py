"""ti_kernels.upload: one launch writes what each field's from_numpy would, bit for bit."""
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
    for f, a in zip(fields, arrays):
        got = f.to_numpy()
        assert got.shape == a.shape and got.dtype == a.dtype
        np.testing.assert_array_equal(got.view(np.uint32), a.view(np.uint32))


def test_the_same_fields_again_reuse_the_kernel_and_bad_input_is_refused(ti_cpu):
    import taichi as ti
    from ti_kernels import upload as up
    f, g = ti.field(ti.f32, shape=8), ti.Vector.field(3, ti.i32, shape=4)
    up.upload([(f, np.arange(8)), (g, np.ones((4, 3)))])    # converted as from_numpy would
    before = len(up._scatter._primal.compiled_kernels)
    up.upload([(f, np.full(8, 2.5)), (g, np.zeros((4, 3)))])
    assert len(up._scatter._primal.compiled_kernels) == before
    np.testing.assert_array_equal(f.to_numpy(), np.full(8, 2.5, np.float32))
    with pytest.raises(ValueError, match="shape"):
        up.upload([(f, np.zeros(7))])
    with pytest.raises(TypeError, match="32-bit"):
        up.upload([(ti.field(ti.u8, shape=3), np.zeros(3))])
