"""The layers' dynamic data, sampled per frame (definitions: knit.layers).

Fields (allocated by knit.sim.KnitSim):
  dyn_G, dyn_D, dyn_D2  (V,) f32: moving averages of the gap (m), the detail
                        d (m) and d^2 (m^2) of each garment vertex
  vadj_offset (V+1,) i32, vadj_nbr (2E,) i32: the garment's one-ring CSR
"""
import taichi as ti

from ti_kernels.collision import closest_primitive


@ti.func
def umbrella_detail(i, V, x, vadj_offset, vadj_nbr):
    """|n_i . (mean of the one-ring - x_i)| on the inner layer, m; n_i from the
    vertex's inner particle to its outer one."""
    n = x[V + i] - x[i]
    n = n / ti.max(n.norm(), 1e-12)
    c = ti.Vector([0.0, 0.0, 0.0])
    deg = vadj_offset[i + 1] - vadj_offset[i]
    for e in range(vadj_offset[i], vadj_offset[i + 1]):
        c += x[vadj_nbr[e]]
    out = 0.0
    if deg > 0:
        out = ti.abs(n.dot(c / deg - x[i]))
    return out


@ti.kernel
def sample_dynamic_data(x: ti.template(), V: ti.i32, vadj_offset: ti.template(),
                        vadj_nbr: ti.template(), cap_a: ti.template(), cap_b: ti.template(),
                        cap_ra: ti.template(), cap_rb: ti.template(), n_caps: ti.i32,
                        rate: ti.f32,
                        # outputs (moving averages, in place)
                        dyn_G: ti.template(), dyn_D: ti.template(), dyn_D2: ti.template()):
    """One frame into the moving averages: avg += rate (value - avg)."""
    for i in range(V):
        g, _k = closest_primitive(x[i], cap_a, cap_b, cap_ra, cap_rb, n_caps)
        d = umbrella_detail(i, V, x, vadj_offset, vadj_nbr)
        dyn_G[i] += rate * (g - dyn_G[i])
        dyn_D[i] += rate * (d - dyn_D[i])
        dyn_D2[i] += rate * (d * d - dyn_D2[i])
