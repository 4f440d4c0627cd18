"""The runtime guard's kernels: one pass over the state after each frame, and
the snapshot the frame rolls back to (knit.sim.KnitSim.step).

  frame_health -> (bad, max speed m/s, max strain l/rest, kinetic energy J)
      bad = 1 if any position or velocity of the first n particles is NaN or inf
  copy_state: x, v, a of the first n particles into (or back from) a snapshot
"""
import taichi as ti


@ti.func
def finite3(p):
    """All three components finite (NaN fails both comparisons; inf fails the bound)."""
    return (ti.abs(p[0]) < 1e30) and (ti.abs(p[1]) < 1e30) and (ti.abs(p[2]) < 1e30)


@ti.kernel
def frame_health(x: ti.template(), v: ti.template(), inv_mass: ti.template(), n: ti.i32,
                 spring_ij: ti.template(), spring_rest: ti.template(), m: ti.i32) -> ti.math.vec4:
    bad = 0
    speed = 0.0
    energy = 0.0
    for i in range(n):
        if not (finite3(x[i]) and finite3(v[i])):
            ti.atomic_max(bad, 1)
        else:
            s2 = v[i].dot(v[i])
            ti.atomic_max(speed, s2)
            if inv_mass[i] > 0.0:
                energy += 0.5 * s2 / inv_mass[i]
    strain = 0.0
    for e in range(m):
        a, b = spring_ij[e][0], spring_ij[e][1]
        if finite3(x[a]) and finite3(x[b]):
            ti.atomic_max(strain, (x[a] - x[b]).norm() / spring_rest[e])
    return ti.math.vec4(ti.cast(bad, ti.f32), ti.sqrt(speed), strain, energy)


@ti.kernel
def copy_state(n: ti.i32, x: ti.template(), v: ti.template(), a: ti.template(),
               # outputs
               x_out: ti.template(), v_out: ti.template(), a_out: ti.template()):
    for i in range(n):
        x_out[i] = x[i]
        v_out[i] = v[i]
        a_out[i] = a[i]
