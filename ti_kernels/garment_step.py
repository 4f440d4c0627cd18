"""The garment's substep: velocity Verlet (paper eq. 5-6) with body collision
fused into the drift loop, several substeps per launch (a parallel loop costs
about 50 us of thread wake-up on these machines, whatever its size).

    per substep u:  alpha = (s0 + u + 1) / S        (fraction of the frame)
      drift:  x += v dt + a dt^2/2 ; v_pred = v + a dt ; collide with the contact planes at alpha
      kick:   a_new = F(x, v_pred)/m + g ; v = (v + (a + a_new) dt/2) decay ; a = a_new
"""
import taichi as ti

from ti_kernels.collision import collide_particle
from ti_kernels.integrate import drift, kick, kick_visit
from ti_kernels.self_collision import repulsion_force
from ti_kernels.springs import (LANES, block_forces, load3, pair_row_accelerations,
                               particle_acceleration, row_acceleration, store3, vec3)


@ti.kernel
def garment_substeps(inv_mass: ti.template(), adj_offset: ti.template(),
                     adj_other: ti.template(), adj_kr: ti.template(), adj_k: ti.template(),
                     n: ti.i32, pairs: ti.i32, gravity: vec3, damping: ti.f32, dt: ti.f32,
                     decay: ti.f32,
                     plane0: ti.template(), plane1: ti.template(), plane_v: ti.template(),
                     margin: ti.f32, friction: ti.f32, s0: ti.i32, inv_total: ti.f32,
                     steps: ti.template(),
                     # outputs: x, v, a, v_pred (in place)
                     x: ti.template(), v: ti.template(), a: ti.template(), v_pred: ti.template()):
    """Full physics: every particle; the first `pairs` pair with the next `pairs`
    (the cuboid's inner and outer layer, ti_kernels.integrate.kick_visit)."""
    for u in ti.static(range(steps)):
        alpha = (s0 + u + 1) * inv_total
        for i in range(n):
            drift_collide(i, alpha, x, v, a, inv_mass, dt, plane0, plane1, plane_v, margin,
                          friction, v_pred)
        for g in range(n - pairs):
            kick_visit(g, pairs, x, v_pred, inv_mass, adj_offset, adj_other, adj_kr, adj_k,
                       gravity, damping, dt, decay, v, a)


@ti.func
def drift_collide(i, alpha, x, v, a, inv_mass, dt, plane0: ti.template(),
                  plane1: ti.template(), plane_v: ti.template(), margin, friction, v_pred):
    """Particle i's drift (ti_kernels.integrate.drift), then its body collision at
    frame fraction alpha (ti_kernels.collision.collide_particle)."""
    drift(i, x, v, a, inv_mass, dt, v_pred)
    if inv_mass[i] > 0.0:
        collide_particle(i, alpha, x, v, v_pred, plane0, plane1, plane_v, margin, friction)


@ti.kernel
def blocked_substeps(inv_mass: ti.template(),
                     blk_start: ti.template(), blk_first: ti.template(), blk_last: ti.template(),
                     blk_offset: ti.template(), ell_kr: ti.template(), blk_k: ti.template(),
                     irr_pair: ti.template(), irr_single: ti.template(),
                     irr_offset: ti.template(), irr_other: ti.template(),
                     irr_kr: ti.template(), irr_k: ti.template(),
                     n: ti.i32, pairs: ti.i32, n_blocks: ti.i32, n_pair: ti.i32,
                     n_single: ti.i32, gravity: vec3, damping: ti.f32, dt: ti.f32,
                     decay: ti.f32,
                     plane0: ti.template(), plane1: ti.template(), plane_v: ti.template(),
                     margin: ti.f32, friction: ti.f32, s0: ti.i32, inv_total: ti.f32,
                     steps: ti.template(),
                     halo: ti.template(),
                     # outputs: xs, v, a, v_preds (in place); x, v_pred where halo[i]
                     xs: ti.template(), v: ti.template(), a: ti.template(),
                     v_preds: ti.template(), x: ti.template(), v_pred: ti.template()):
    """`garment_substeps` on SoA positions and predicted velocities (xs, v_preds,
    ti.Layout.SOA), with the particles of the blocks (knit.particles.Blocks)
    visited a block at a time (ti_kernels.springs.block_forces); those outside
    the blocks as there, by pair where both of a pair are outside (irr_pair),
    else one by one (irr_single), their rows read from the copies in visit
    order (irr_offset, irr_other, irr_kr, irr_k), and their neighbours' x and
    v_pred from padded vec4 copies (x, v_pred) that the drift loop writes for
    those particles only (halo[i] = 1: 33 % of the default sweater's).

    Measured on the default sweater's substep (alternating rounds of 40
    substeps from one saved state, AMD EPYC, 2 cores), against
    garment_substeps: 0.82x with the blocks reading SoA copies of the padded
    fields (24 rounds); the same with the rest on SoA fields too 1.00x (a
    neighbour's gather then touches three cache lines, not one). Blocks and
    the rest are two loops: one loop over both cost more."""
    for u in ti.static(range(steps)):
        alpha = (s0 + u + 1) * inv_total
        for i in range(n):
            drift_collide(i, alpha, xs, v, a, inv_mass, dt, plane0, plane1, plane_v, margin,
                          friction, v_preds)
            if halo[i]:
                store3(x, i, xs[i])
                store3(v_pred, i, v_preds[i])
        for t in range(n_blocks):
            fx, fy, fz = block_forces(t, xs, v_preds, blk_start, blk_offset, ell_kr, blk_k,
                                      damping)
            b = blk_start[t]
            for l in range(blk_first[t], blk_last[t]):      # the block's own lanes
                i = b + l
                acc = vec3(0.0, 0.0, 0.0)
                w = inv_mass[i]
                if w > 0.0:
                    acc = gravity + w * vec3(fx[l], fy[l], fz[l])
                kick(i, acc, dt, decay, v, a)
        for t in range(n_pair + n_single):
            if t < n_pair:
                p = irr_pair[t]
                ap, aq = pair_row_accelerations(p, p + pairs, irr_offset[2 * t],
                                                irr_offset[2 * t + 1], irr_offset[2 * t + 1],
                                                irr_offset[2 * t + 2], x, v_pred, inv_mass,
                                                irr_other, irr_kr, irr_k, gravity, damping)
                kick(p, ap, dt, decay, v, a)
                kick(p + pairs, aq, dt, decay, v, a)
            else:
                i = irr_single[t - n_pair]
                r = n_pair + t
                kick(i, row_acceleration(i, irr_offset[r], irr_offset[r + 1], x, v_pred,
                                         inv_mass, irr_other, irr_kr, irr_k, gravity, damping),
                     dt, decay, v, a)


@ti.kernel
def hybrid_substeps(inv_mass: ti.template(), adj_offset: ti.template(),
                    adj_other: ti.template(), adj_kr: ti.template(), adj_k: ti.template(),
                    floating: ti.template(), n: ti.i32,
                    x_start: ti.template(), x_goal: ti.template(),
                    gravity: vec3, damping: ti.f32, dt: ti.f32, decay: ti.f32,
                    plane0: ti.template(), plane1: ti.template(), plane_v: ti.template(),
                    margin: ti.f32, friction: ti.f32, s0: ti.i32, inv_total: ti.f32,
                    steps: ti.template(), self_collide: ti.template(),
                    pair_count: ti.template(), pair_other: ti.template(),
                    sc_thickness: ti.f32, sc_k: ti.f32,
                    active: ti.template(), use_list: ti.template(), serial: ti.template(),
                    # outputs: x, v, a, v_pred (in place)
                    x: ti.template(), v: ti.template(), a: ti.template(), v_pred: ti.template()):
    """`garment_substeps` for the physical layers only: particles with
    floating[i] == 0 (tight and loose) as there; the floating ones a spring
    ties to a physical one (floating[i] == 1) slide from x_start to their guide
    x_goal over the frame, a moving boundary (their velocity the slide's, for
    the dashpots); no floating particle gets forces, and those with
    floating[i] == 2 are left alone: no spring of a physical particle reads
    them, and the near-rigid solve after the substeps starts every floating
    particle at its guide (ti_kernels.near_rigid). Sliding them too cost
    about 1.6 ns a particle and substep (the sweater at 0/1/0: physics 74 ->
    58 ms a frame without, by the flag).

    Which particles the loops visit (static `use_list`): False, all n, by the
    flag; True, the n ids in `active` (the physical ones and those with
    floating[i] == 1, knit.hybrid.HybridLayers._set_order). Both give bit for
    bit the same (fast-math off; tests/test_layers.py; with it on, the two
    compile to a different instruction order: 2e-6 m after a frame). Looping
    over ids costs more per physical particle than the plain loop, so the list
    pays only where few particles are physical; `serial` (static) runs the
    loops on the calling thread, for lists so short that waking the worker
    threads costs more (knit.sim's LIST_SHARE and SERIAL_BELOW say when).
    With `self_collide` (static), particles with self-collision pairs this
    frame (the loose layer's) add the pairs' repulsion (ti_kernels.self_collision).
    The kick visits particles one by one: garment_substeps' pair visit of the
    two layers, tried here by the flag, measured 0.99x with self-collision
    (24 alternating rounds, the default sweater at 0.35/0.30/0.35)."""
    for u in ti.static(range(steps)):
        alpha = (s0 + u + 1) * inv_total
        ti.loop_config(serialize=serial)
        for k in range(n):
            i = k
            if ti.static(use_list):
                i = active[k]
            if floating[i] == 0:
                drift(i, x, v, a, inv_mass, dt, v_pred)
                if inv_mass[i] > 0.0:
                    collide_particle(i, alpha, x, v, v_pred, plane0, plane1, plane_v, margin,
                                     friction)
            elif floating[i] == 1:      # v = v_pred = the slide's velocity (predict_guides)
                x[i] = x_start[i] + alpha * (x_goal[i] - x_start[i])
        ti.loop_config(serialize=serial)
        for k in range(n):
            i = k
            if ti.static(use_list):
                i = active[k]
            if floating[i] == 0:
                acc = particle_acceleration(i, x, v_pred, inv_mass, adj_offset, adj_other,
                                            adj_kr, adj_k, gravity, damping)
                if ti.static(self_collide):
                    if pair_count[i] > 0:
                        acc += inv_mass[i] * repulsion_force(i, x, v_pred, pair_count,
                                                             pair_other, sc_thickness, sc_k, 0.0)
                kick(i, acc, dt, decay, v, a)


@ti.kernel
def copy_in(x: ti.template(), n: ti.i32,
            # outputs
            x_work: ti.template()):
    """x_work[i] = x[i] for the first n particles: the model's positions into the
    working copy the substeps run on (padded vec4, ti_kernels.springs.store3, or SoA)."""
    for i in range(n):
        store3(x_work, i, x[i])


@ti.kernel
def copy_out(x_work: ti.template(), v_pred_work: ti.template(), n: ti.i32,
             # outputs
             x: ti.template(), v_pred: ti.template()):
    """x[i], v_pred[i] = the working copies' (their first three components)."""
    for i in range(n):
        x[i] = load3(x_work, i)
        v_pred[i] = load3(v_pred_work, i)
