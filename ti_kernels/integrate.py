"""Time integration kernels: velocity Verlet (paper eq. 5-6) and two Euler variants.

Velocity Verlet per substep (driver: `knit.integrator.Integrator`):
  1. `advance_positions`:  x += v dt + a dt^2/2 (eq. 5); v_pred = v + a dt
  2. (body collision may correct x here)
  3. `gather_forces_update_velocities`: a_new = F(x, v_pred)/m + g, then
     v = (v + (a + a_new) dt/2) (eq. 6) * exp(-c_air dt), a = a_new
`verlet_substeps` runs 1-3 for several substeps in one launch, with the
collision as a fused `ti.func` instead of a Python hook.

The velocity half is fused into the force gather: a separate kernel costs a
pass over v and a plus a launch; at 40k particles on this 2-core machine that
measured 1-2 % (best of 20 runs) to 5-10 % (median), and the fused form needs
no a_new scratch field. It is race-free because the gather reads only the
neighbours' x and v_pred, and writes only its own particle's v and a.

Dashpots depend on velocity, and v(t+dt) is not known while a(t+dt) is being
computed, so they see the first-order prediction v_pred = v(t) + a(t) dt,
stored by step 1 so both ends of a spring see the same value (this keeps the
pair forces equal and opposite: momentum is conserved). Explicit dashpots
limit dt: see `knit.particles.stable_dt`.

Air drag is the exact solution of v' = -c v over dt, applied after the
Verlet update (operator splitting), so it never limits dt.
"""
import functools

import taichi as ti

from ti_kernels.springs import load3, pair_accelerations, particle_acceleration, store3, vec3


@ti.func
def drift(i, x, v, a, inv_mass, dt, v_pred):
    """Particle i: x += v dt + a dt^2/2 (paper eq. 5) unless fixed; v_pred = v + a dt."""
    if inv_mass[i] > 0.0:
        store3(x, i, load3(x, i) + v[i] * dt + a[i] * (0.5 * dt * dt))
    store3(v_pred, i, v[i] + a[i] * dt)


@ti.func
def kick(i, a_new, dt, decay, v, a):
    """Particle i: v = (v + (a + a_new) dt/2) (paper eq. 6) * decay; a = a_new."""
    v[i] = (v[i] + (a[i] + a_new) * (0.5 * dt)) * decay
    a[i] = a_new


@ti.func
def kick_visit(g, pairs, x, v_pred, inv_mass, adj_offset, adj_other, adj_kr, adj_k,
               gravity, damping, dt, decay, v, a):
    """Visit g of the kick loop over range(n - pairs): the pair g, g + pairs while
    g < pairs (ti_kernels.springs.pair_accelerations), else particle g + pairs."""
    if g < pairs:
        ap, aq = pair_accelerations(g, g + pairs, x, v_pred, inv_mass, adj_offset, adj_other,
                                    adj_kr, adj_k, gravity, damping)
        kick(g, ap, dt, decay, v, a)
        kick(g + pairs, aq, dt, decay, v, a)
    else:
        i = g + pairs
        kick(i, particle_acceleration(i, x, v_pred, inv_mass, adj_offset, adj_other,
                                      adj_kr, adj_k, gravity, damping), dt, decay, v, a)


@ti.kernel
def advance_positions(x: ti.template(), v: ti.template(), a: ti.template(),
                      inv_mass: ti.template(), n: ti.i32, dt: ti.f32,
                      # outputs: x (in place), v_pred
                      v_pred: ti.template()):
    """Verlet drift of the first n particles; fixed ones (inv_mass 0) keep x bit for bit."""
    for i in range(n):
        drift(i, x, v, a, inv_mass, dt, v_pred)


@ti.kernel
def gather_forces_update_velocities(x: ti.template(), v_pred: ti.template(),
                                    inv_mass: ti.template(), adj_offset: ti.template(),
                                    adj_other: ti.template(), adj_kr: ti.template(),
                                    adj_k: ti.template(), n: ti.i32, gravity: vec3,
                                    damping: ti.f32, dt: ti.f32, decay: ti.f32,
                                    # outputs: v, a (in place)
                                    v: ti.template(), a: ti.template()):
    """Forces at the new positions, then the Verlet kick and air decay (decay = exp(-c dt))."""
    for i in range(n):
        kick(i, particle_acceleration(i, x, v_pred, inv_mass, adj_offset, adj_other,
                                      adj_kr, adj_k, gravity, damping), dt, decay, v, a)


@functools.lru_cache(maxsize=None)  # one kernel (and one compile) per constrain func
def make_verlet_substeps(constrain=None):
    """Build the whole-substep kernel, optionally calling `constrain` right after the drift.

    `constrain` is a `@ti.func (i, dt, x, v, v_pred)` run for each free particle
    after its drift (e.g. body collision: project x[i] out, edit v[i] and
    v_pred[i]); fusing it saves a pass and a launch per substep.
    """
    fused = constrain is not None

    @ti.kernel
    def verlet_substeps(inv_mass: ti.template(), adj_offset: ti.template(),
                        adj_other: ti.template(), adj_kr: ti.template(),
                        adj_k: ti.template(), n: ti.i32, pairs: ti.i32, gravity: vec3,
                        damping: ti.f32, dt: ti.f32, decay: ti.f32, steps: ti.template(),
                        # outputs: x, v, a, v_pred (in place)
                        x: ti.template(), v: ti.template(), a: ti.template(),
                        v_pred: ti.template()):
        """`steps` whole Verlet substeps in one launch; top-level loops run in order.
        The first `pairs` particles pair with the next `pairs` (kick_visit)."""
        for _ in ti.static(range(steps)):
            for i in range(n):
                drift(i, x, v, a, inv_mass, dt, v_pred)
                if ti.static(fused):
                    if inv_mass[i] > 0.0:
                        constrain(i, dt, x, v, v_pred)
            for g in range(n - pairs):
                kick_visit(g, pairs, x, v_pred, inv_mass, adj_offset, adj_other, adj_kr, adj_k,
                           gravity, damping, dt, decay, v, a)
    return verlet_substeps


# Same as advance_positions then gather_forces_update_velocities, `steps` times.
verlet_substeps = make_verlet_substeps()


@ti.kernel
def air_damping(n: ti.i32, rate: ti.f32, dt: ti.f32,
                # outputs: v (in place)
                v: ti.template()):
    """v *= exp(-rate dt): exact for v' = -rate v (rate in 1/s)."""
    decay = ti.exp(-rate * dt)
    for i in range(n):
        v[i] *= decay


@ti.func
def explicit_euler_update(i, a, dt, x, v):
    """x += v dt, v += a dt, both from the old state (a from the forces at x, v)."""
    x[i] += v[i] * dt
    v[i] += a[i] * dt


@ti.func
def symplectic_euler_update(i, a, dt, x, v):
    """v += a dt, then x += v_new dt (semi-implicit Euler)."""
    v[i] += a[i] * dt
    x[i] += v[i] * dt


@ti.kernel
def explicit_euler_step(a: ti.template(), inv_mass: ti.template(), n: ti.i32, dt: ti.f32,
                        # outputs: x, v (in place)
                        x: ti.template(), v: ti.template()):
    """x += v dt, v += a dt, both from the old state (a from gather_forces at x, v)."""
    for i in range(n):
        if inv_mass[i] > 0.0:
            explicit_euler_update(i, a, dt, x, v)


@ti.kernel
def symplectic_euler_step(a: ti.template(), inv_mass: ti.template(), n: ti.i32, dt: ti.f32,
                          # outputs: x, v (in place)
                          x: ti.template(), v: ti.template()):
    """v += a dt, then x += v_new dt (semi-implicit Euler)."""
    for i in range(n):
        if inv_mass[i] > 0.0:
            symplectic_euler_update(i, a, dt, x, v)


@ti.kernel
def euler_substeps(inv_mass: ti.template(), adj_offset: ti.template(), adj_other: ti.template(),
                   adj_kr: ti.template(), adj_k: ti.template(), n: ti.i32, gravity: vec3,
                   damping: ti.f32, dt: ti.f32, steps: ti.i32, symplectic: ti.template(),
                   # outputs: x, v, a (in place)
                   x: ti.template(), v: ti.template(), a: ti.template()):
    """`steps` explicit (or symplectic) Euler steps in one launch, each
    gather_forces then explicit_euler_step (symplectic_euler_step): the same
    arithmetic as those two kernels called in turn, on one thread. For the
    stability study, whose dt bisections step systems of a few hundred
    particles thousands of times: there a launch costs more than the step."""
    ti.loop_config(serialize=True)
    for _ in range(steps):
        for i in range(n):
            a[i] = particle_acceleration(i, x, v, inv_mass, adj_offset, adj_other, adj_kr,
                                         adj_k, gravity, damping)
        for i in range(n):
            if inv_mass[i] > 0.0:
                if ti.static(symplectic):
                    symplectic_euler_update(i, a, dt, x, v)
                else:
                    explicit_euler_update(i, a, dt, x, v)
