"""Runtime guard: every frame is checked before anything reads it (issue 8).

After a frame's physics, one pass (ti_kernels.guard.frame_health) looks for
  - a NaN or inf position or velocity;
  - extreme strain: a spring longer than MAX_STRAIN times its rest length
    (knitwear stretches to perhaps 2x, and a fast limb can pin a patch at
    4-5x for a frame, measured at 3x the arm raise's speed; 10x is a blow-up);
  - energy growth: kinetic energy above ENERGY_GROWTH times the last good
    frame's, and above what the whole garment would have at ENERGY_FLOOR_SPEED
    (the body cannot pump energy that fast); or a particle faster than
    MAX_SPEED.
On a failure the frame is rolled back to the snapshot taken at its start,
the step is halved (the substeps doubled) and the frame is run again, at most
MAX_HALVINGS times; the first recovery prints one warning. After
COOLDOWN_FRAMES good frames the original step is tried again. A frame that
still fails after the last halving raises SimulationError: nothing invalid is
ever drawn or exported.
"""
from __future__ import annotations

import sys
from dataclasses import dataclass

import numpy as np
import taichi as ti

from ti_kernels.guard import copy_state, frame_health
from ti_kernels.upload import download

MAX_HALVINGS = 4
MAX_STRAIN = 10.0           # l / rest
MAX_SPEED = 50.0            # m/s
ENERGY_GROWTH = 10.0        # x the last good frame's kinetic energy
ENERGY_FLOOR_SPEED = 1.0    # m/s: energy growth below this garment-wide speed is fine
COOLDOWN_FRAMES = 60


class SimulationError(RuntimeError):
    """The guard could not recover a frame (one line, for the command line)."""


@dataclass
class Health:
    bad: bool
    max_speed: float        # m/s
    max_strain: float       # l / rest
    energy: float           # J, kinetic

    def problem(self, last_energy: float, floor_energy: float) -> str:
        """'' if the frame is fine, else what is wrong."""
        if self.bad:
            return "NaN or inf in the state"
        if self.max_strain > MAX_STRAIN:
            return f"a spring stretched {self.max_strain:.1f}x its rest length"
        if self.max_speed > MAX_SPEED:
            return f"a particle at {self.max_speed:.0f} m/s"
        if self.energy > ENERGY_GROWTH * max(last_energy, floor_energy):
            return (f"kinetic energy grew {self.energy / max(last_energy, 1e-30):.0f}x "
                    "in one frame")
        return ""


class Guard:
    """Snapshot, check and recovery state of one KnitSim."""

    def __init__(self, model, total_mass: float):
        n = model.capacity_particles
        self.x = ti.Vector.field(3, ti.f32, shape=n)
        self.v = ti.Vector.field(3, ti.f32, shape=n)
        self.a = ti.Vector.field(3, ti.f32, shape=n)
        self.model = model
        self.floor_energy = 0.5 * total_mass * ENERGY_FLOOR_SPEED ** 2
        self.last_energy = 0.0
        self.recoveries = 0          # frames that needed a rollback
        self.halvings = 0            # of the current step (0: the original)
        self.good_frames = 0         # since the last halving
        self.warned = False
        self.last_problem = ""

    def save(self):
        m = self.model
        copy_state(m.particle_count, m.x, m.v, m.a, self.x, self.v, self.a)

    def restore(self):
        m = self.model
        copy_state(m.particle_count, self.x, self.v, self.a, m.x, m.v, m.a)

    def check(self) -> str:
        m = self.model
        h = frame_health(m.x, m.v, m.inv_mass, m.particle_count, m.spring_ij, m.spring_rest,
                         m.spring_count)
        health = Health(bool(h[0] > 0.5), float(h[1]), float(h[2]), float(h[3]))
        problem = health.problem(self.last_energy, self.floor_energy)
        if not problem:
            self.last_energy = health.energy
        return problem

    def warn(self, problem: str, frame: int, substeps: int):
        self.last_problem = problem
        if not self.warned:
            print(f"knitsim: warning: frame {frame}: {problem}; rolled back and halved the "
                  f"step ({substeps} substeps); warning once", file=sys.stderr)
            self.warned = True

    def snapshot_numpy(self):
        """(x, v) of the snapshot, for tests."""
        return tuple(download((self.x, self.v), rows=self.model.particle_count))


def total_mass(mass: np.ndarray) -> float:
    return float(np.sum(mass))
