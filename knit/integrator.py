"""Python driver of one particle-system substep: calls the kernels in order.

    positions -> [after_positions(dt): the caller's body collision] -> forces -> velocities

Velocity Verlet (paper eq. 5-6) is the default; explicit and symplectic Euler
use the same force gather and exist for the integrator stability study.
"""
from __future__ import annotations

import enum
import math
from typing import Callable

from knit.particles import ParticleModel
from ti_kernels.integrate import (advance_positions, air_damping, euler_substeps,
                                  explicit_euler_step, gather_forces_update_velocities,
                                  make_verlet_substeps, symplectic_euler_step)
from ti_kernels.springs import gather_forces


class Method(enum.Enum):
    VELOCITY_VERLET = "velocity_verlet"    # paper eq. 5-6; stable for omega dt < 2
    SYMPLECTIC_EULER = "symplectic_euler"  # stable for omega dt < 2, first order
    EXPLICIT_EULER = "explicit_euler"      # unstable for any undamped oscillation


# Substeps per kernel launch in run(). On these VMs a kernel call costs ~15 us of
# Python and each parallel loop ~50 us of thread wake-up, whatever its size.
UNROLL = 4


class Integrator:
    """Steps a ParticleModel. Keeps no state of its own: a(t) lives in model.a.

    Verlet needs a(t) at the start of a step; it is recomputed whenever
    `model.a_source` is stale (after refill or set_state, or when gravity or
    damping changed). Code that writes model.x or model.v directly between
    steps must set `model.a_source = None`.

    Body collision, two ways:
    - `step(..., after_positions=f)`: a Python callable f(dt) run after the
      drift, before the forces (Verlet), or after the whole update (Euler).
      Costs its own kernel launch and pass. If it changes model.v it must
      apply the same change to model.v_pred, which the Verlet dashpots read.
    - `Integrator(constrain=g)`: a `@ti.func g(i, dt, x, v, v_pred)` fused into
      the drift loop of one-launch substeps (`step` without a hook, `run`).
    """

    def __init__(self, method: Method = Method.VELOCITY_VERLET, constrain=None):
        self.method = Method(method)
        if constrain is not None and self.method is not Method.VELOCITY_VERLET:
            raise ValueError("constrain is fused into Verlet only; use after_positions")
        self._substeps = make_verlet_substeps(constrain)

    def step(self, model: ParticleModel, dt: float, gravity=(0.0, -9.81, 0.0),
             damping: float = 0.0, air_damping: float = 0.0,
             after_positions: Callable[[float], None] | None = None) -> None:
        """Advance by dt s. gravity (3,) m/s^2; damping N s/m per spring; air_damping 1/s."""
        g = tuple(float(c) for c in gravity)
        if self.method is Method.VELOCITY_VERLET:
            self._verlet(model, dt, g, float(damping), float(air_damping), after_positions)
        else:
            self._euler(model, dt, g, float(damping), float(air_damping), after_positions)

    def run(self, model: ParticleModel, dt: float, substeps: int, gravity=(0.0, -9.81, 0.0),
            damping: float = 0.0, air_damping: float = 0.0) -> None:
        """`substeps` steps of dt with no hook: Verlet UNROLL substeps per launch;
        Euler all in one serial launch (`_euler_fused`), or with air damping one
        step at a time."""
        g, damping = tuple(float(c) for c in gravity), float(damping)
        if self.method is not Method.VELOCITY_VERLET:
            if air_damping > 0.0:
                for _ in range(substeps):
                    self.step(model, dt, g, damping, air_damping)
            else:
                self._euler_fused(model, dt, g, damping, substeps)
            return
        left = substeps
        while left > 0:
            chunk = UNROLL if left >= UNROLL else 1
            self._verlet_fused(model, dt, g, damping, float(air_damping), chunk)
            left -= chunk

    def refresh_accelerations(self, model: ParticleModel, gravity, damping: float) -> None:
        """a = F(x, v)/m + g at the current state, so the next Verlet step starts consistent."""
        m = model
        gather_forces(m.x, m.v, m.inv_mass, m.adj_offset, m.adj_other, m.adj_kr, m.adj_k,
                      m.particle_count, gravity, damping, m.a)
        m.a_source = (tuple(gravity), damping)

    def _verlet(self, m, dt, g, damping, air, after_positions):
        if after_positions is None:
            self._verlet_fused(m, dt, g, damping, air, 1)
            return
        if m.a_source != (g, damping):
            self.refresh_accelerations(m, g, damping)
        advance_positions(m.x, m.v, m.a, m.inv_mass, m.particle_count, dt, m.v_pred)
        after_positions(dt)
        gather_forces_update_velocities(m.x, m.v_pred, m.inv_mass, m.adj_offset, m.adj_other,
                                        m.adj_kr, m.adj_k, m.particle_count, g, damping,
                                        dt, math.exp(-air * dt), m.v, m.a)

    def _verlet_fused(self, m, dt, g, damping, air, steps):
        if m.a_source != (g, damping):
            self.refresh_accelerations(m, g, damping)
        self._substeps(m.inv_mass, m.adj_offset, m.adj_other, m.adj_kr, m.adj_k,
                       m.particle_count, m.pairs, g, damping, dt, math.exp(-air * dt), steps,
                       m.x, m.v, m.a, m.v_pred)

    def _euler_fused(self, m, dt, g, damping, steps):
        """`steps` Euler steps in one launch on one thread: `_euler`'s kernels,
        fused (the stability study's small systems; ti_kernels.integrate.euler_substeps)."""
        euler_substeps(m.inv_mass, m.adj_offset, m.adj_other, m.adj_kr, m.adj_k,
                       m.particle_count, g, damping, dt, steps,
                       self.method is Method.SYMPLECTIC_EULER, m.x, m.v, m.a)
        m.a_source = None  # a belongs to the old state

    def _euler(self, m, dt, g, damping, air, after_positions):
        gather_forces(m.x, m.v, m.inv_mass, m.adj_offset, m.adj_other, m.adj_kr, m.adj_k,
                      m.particle_count, g, damping, m.a)
        kernel = (explicit_euler_step if self.method is Method.EXPLICIT_EULER
                  else symplectic_euler_step)
        kernel(m.a, m.inv_mass, m.particle_count, dt, m.x, m.v)
        if air > 0.0:
            air_damping(m.particle_count, air, dt, m.v)
        if after_positions is not None:
            after_positions(dt)
        m.a_source = None  # a belongs to the old state
