"""Mechanical energy of a ParticleModel (J), in float64 numpy from its fields.

For tests and the runtime guard (a blow-up shows as energy growing without a
source). Fixed particles are kinematic: they carry neither kinetic nor
gravitational energy. Dashpots and air drag have no potential.
"""
import numpy as np


def kinetic_energy(model, v=None) -> float:
    """sum_i m_i |v_i|^2 / 2 over free particles (v: the model's velocities, read
    from its field unless given)."""
    v = (model.velocities() if v is None else v).astype(np.float64)
    m = np.where(model.host.fixed, 0.0, model.host.mass)
    return float(0.5 * np.sum(m * np.einsum("ij,ij->i", v, v)))


def spring_energy(model, x=None) -> float:
    """sum_s k_s (|x_i - x_j| - rest_s)^2 / 2 (x: the model's positions unless given)."""
    x = (model.positions() if x is None else x).astype(np.float64)
    h = model.host
    length = np.linalg.norm(x[h.spring_ij[:, 0]] - x[h.spring_ij[:, 1]], axis=1)
    return float(0.5 * np.sum(h.spring_k * (length - h.spring_rest) ** 2))


def gravity_energy(model, gravity, x=None) -> float:
    """-sum_i m_i g . x_i over free particles (zero at the origin)."""
    x = (model.positions() if x is None else x).astype(np.float64)
    m = np.where(model.host.fixed, 0.0, model.host.mass)
    return float(-np.sum(m * (x @ np.asarray(gravity, np.float64))))


def total_energy(model, gravity=(0.0, 0.0, 0.0), x=None, v=None) -> float:
    """Kinetic + spring + gravitational energy, with the positions and velocities
    read once (or given: x, v (N,3) m, m/s)."""
    x = model.positions() if x is None else x
    v = model.velocities() if v is None else v
    return kinetic_energy(model, v) + spring_energy(model, x) + gravity_energy(model, gravity, x)
