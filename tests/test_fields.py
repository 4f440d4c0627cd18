"""ti_kernels.fields: the fields of a collected owner go to the next owner that
allocates them at the same line, zeroed; never while anything else holds them."""
import gc

import numpy as np
import taichi as ti

from ti_kernels import fields


class Owner:
    def __init__(self, n=8, m=3):
        with fields.owned_by(self):
            self.a = fields.field(ti.f32, shape=n)
            self.b = fields.vector(3, ti.f32, shape=n, layout=ti.Layout.SOA)
            self.c = fields.matrix(2, 2, ti.i32, shape=(m, 2))
            self.d = fields.field(ti.f32, shape=n)        # same kind and shape as a, its own line

    def write(self, value):
        self.a.fill(value), self.b.fill(value), self.c.fill(int(value)), self.d.fill(-value)


@ti.kernel
def add_one(f: ti.template()):
    for i in f:
        f[i] += 1.0


def test_a_collected_owners_fields_go_to_the_next_zeroed(ti_cpu):
    first = Owner()
    first.write(5.0)
    add_one(first.a)
    ids = {k: id(getattr(first, k)) for k in "abcd"}
    del first
    gc.collect()
    second = Owner()
    assert {k: id(getattr(second, k)) for k in "abcd"} == ids      # each line gets its own back
    for k in "abcd":
        assert not np.any(getattr(second, k).to_numpy()), k          # zeroed
    assert second.b.to_numpy().shape == (8, 3)


def test_a_field_anything_else_holds_is_not_handed_on(ti_cpu):
    first = Owner(n=5)
    first.write(2.0)
    kept = first.a                      # a local variable (not among the collector's referrers)
    holder = type("Renderer", (), {})()  # an object that outlived the owner
    holder.b = first.b
    d_id = id(first.d)
    del first
    gc.collect()
    second = Owner(n=5)
    assert second.a is not kept and second.b is not holder.b
    assert id(second.d) == d_id                      # the one nobody holds is handed on
    second.write(7.0)
    np.testing.assert_array_equal(kept.to_numpy(), np.full(5, 2.0, np.float32))
    del kept, second
    gc.collect()
    third = Owner(n=5)                  # now nothing holds it: handed on
    assert not np.any(third.a.to_numpy())


def test_another_shape_or_a_live_owner_gets_new_fields(ti_cpu):
    first = Owner(n=6)
    other = Owner(n=7)                  # first is alive, and the shapes differ
    assert other.a is not first.a and other.a.shape == (7,)
    same = Owner(n=6)                   # first is alive: nothing to reuse
    assert same.a is not first.a
    plain = fields.field(ti.i32, shape=4)  # outside owned_by: ti.field
    assert plain.shape == (4,) and not np.any(plain.to_numpy())


def test_a_second_simulation_on_reused_fields_equals_the_first(ti_cpu, coarse_scene):
    """The fields (and kernels) of a collected KnitSim serve the next one of the
    same scene: its frames are the first one's, bit for bit."""
    from knit.config import load_scene
    from knit.sim import KnitSim
    scene = load_scene(coarse_scene)

    def frames(sim):
        out = []
        for _ in range(2):
            sim.step()
            out.append(sim.model.x.to_numpy()[:sim.particle_count].copy())
        return out

    sim = KnitSim(scene, "walk", ratios=(0.2, 0.5, 0.3))
    first, x_id = frames(sim), id(sim.model.x)
    del sim
    before = fields.stats()["hits"]
    sim = KnitSim(scene, "walk", ratios=(0.2, 0.5, 0.3))
    assert id(sim.model.x) == x_id and fields.stats()["hits"] > before
    for a, b in zip(first, frames(sim)):
        np.testing.assert_array_equal(a, b)
