"""Contact planes: conservative, moving with the body, carrying its velocity."""
import math
from pathlib import Path

import numpy as np
import pytest

PREVIEW = Path(__file__).resolve().parent.parent / "assets" / "scenes" / "preview.toml"


def _rot_y(angle):
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]], np.float32)


@pytest.fixture(scope="module")
def fields(ti_cpu):
    ti = ti_cpu
    vec = lambda n: ti.Vector.field(3, ti.f32, shape=n)
    f = dict(x=vec(1), v=vec(1), a0=vec(1), b0=vec(1), a1=vec(1), b1=vec(1),
             ra=ti.field(ti.f32, shape=1), rb=ti.field(ti.f32, shape=1),
             mr=ti.Matrix.field(3, 3, ti.f32, shape=1), mt=vec(1),
             p0=ti.Vector.field(4, ti.f32, shape=(1, 2)), p1=ti.Vector.field(4, ti.f32, shape=(1, 2)),
             pv=ti.Vector.field(3, ti.f32, shape=(1, 2)), bd=ti.Vector.field(4, ti.f32, shape=1))
    return f


def _select(f, x, move_r, move_t, a1=None, b1=None, frame_dt=1 / 30):
    from ti_kernels.collision import bounding_balls, select_contacts
    a = np.array([[0.0, 0.0, 0.0]], np.float32)
    b = np.array([[0.0, 1.0, 0.0]], np.float32)      # a vertical cylinder of radius 0.1
    f["x"].from_numpy(np.array([x], np.float32))
    f["v"].from_numpy(np.zeros((1, 3), np.float32))
    f["a0"].from_numpy(a), f["b0"].from_numpy(b)
    f["a1"].from_numpy(a if a1 is None else a1), f["b1"].from_numpy(b if b1 is None else b1)
    f["ra"].from_numpy(np.array([0.1], np.float32)), f["rb"].from_numpy(np.array([0.1], np.float32))
    f["mr"].from_numpy(move_r[None]), f["mt"].from_numpy(np.asarray(move_t, np.float32)[None])
    f["bd"].from_numpy(bounding_balls(a, b, f["a1"].to_numpy(), f["b1"].to_numpy(), [0.1]))
    select_contacts(f["x"], f["v"], 1, f["a0"], f["b0"], f["a1"], f["b1"], f["ra"], f["rb"],
                    f["mr"], f["mt"], f["bd"], 1, 0.001, frame_dt, f["p0"], f["p1"], f["pv"])
    return f["p0"].to_numpy()[0, 0], f["p1"].to_numpy()[0, 0], f["pv"].to_numpy()[0, 0]


def test_a_limb_spinning_about_its_axis_moves_its_surface(fields):
    # rotating by omega dt about the cylinder's own axis: surface speed omega r, tangential
    omega, dt = 3.0, 1 / 30
    p0, p1, vel = _select(fields, [0.1005, 0.5, 0.0], _rot_y(omega * dt), [0, 0, 0], frame_dt=dt)
    # the chord of the frame's rotation: |v| = 2 r sin(theta/2) / dt, its normal
    # part -r (1 - cos theta) / dt, theta = omega dt
    theta, r = omega * dt, 0.1
    assert np.linalg.norm(vel) == pytest.approx(2 * r * math.sin(theta / 2) / dt, rel=1e-3)
    assert vel[0] == pytest.approx(-r * (1 - math.cos(theta)) / dt, rel=1e-2)
    # the plane is the tangent plane x = 0.1 (normal +x), unchanged by the spin
    assert p0[:3] == pytest.approx([1, 0, 0], abs=1e-5) and p0[3] == pytest.approx(0.1, abs=1e-5)


def test_a_translating_limb_carries_its_plane_and_velocity(fields):
    dt = 1 / 30
    shift = np.array([0.01, 0.0, 0.0], np.float32)
    a1 = np.array([[0.0, 0.0, 0.0]], np.float32) + shift
    b1 = np.array([[0.0, 1.0, 0.0]], np.float32) + shift
    p0, p1, vel = _select(fields, [0.105, 0.5, 0.0], np.eye(3, dtype=np.float32), shift,
                          a1=a1, b1=b1, frame_dt=dt)
    assert p1[3] - p0[3] == pytest.approx(0.01, abs=1e-5)        # the plane moved 1 cm
    assert vel == pytest.approx(shift / dt, abs=1e-3)


def test_far_particles_get_no_plane(fields):
    p0, p1, vel = _select(fields, [0.5, 0.5, 0.0], np.eye(3, dtype=np.float32), [0, 0, 0])
    assert p0[3] < -1e8 and not np.any(p0[:3])


def test_bounding_balls_skip_only_what_cannot_be_nearest(ti_cpu):
    """The culled contact search gives bit for bit the planes of the full search
    (every primitive's distances evaluated: balls of infinite radius), for the
    preview sweater's particles on the walking mannequin, mid-stride."""
    from knit.config import load_scene
    from knit.sim import KnitSim
    from ti_kernels.collision import bounding_balls, select_contacts
    ti = ti_cpu
    sim = KnitSim(load_scene(PREVIEW), "walk", ratios=(1.0, 0.0, 0.0))
    for _ in range(3):
        sim.step()
    p, m, n = sim.proxy, sim.model, sim.model.particle_count
    rng = np.random.default_rng(0)
    x = m.positions() + rng.normal(0, 0.03, (n, 3)).astype(np.float32)   # near and far
    m.set_state(x=x)
    culled = bounding_balls(p.a0.to_numpy(), p.b0.to_numpy(), p.a1.to_numpy(), p.b1.to_numpy(),
                            np.maximum(p.ra.to_numpy(), p.rb.to_numpy()))
    a0, a1 = p.a0.to_numpy(), p.a1.to_numpy()
    inside = np.linalg.norm(a0 - culled[:, :3], axis=1) <= culled[:, 3]
    assert inside.all() and (np.linalg.norm(a1 - culled[:, :3], axis=1) <= culled[:, 3]).all()
    everything = culled.copy()
    everything[:, 3] = 1e30
    out = []
    for balls in (culled, everything):
        p.bound.from_numpy(balls)
        select_contacts(m.x, m.v, n, p.a0, p.b0, p.a1, p.b1, p.ra, p.rb, p.move_r, p.move_t,
                        p.bound, p.n, sim.scene.simulation.collision_margin, sim.frame_dt,
                        sim.plane0, sim.plane1, sim.plane_v)
        out.append([f.to_numpy()[:n].copy() for f in (sim.plane0, sim.plane1, sim.plane_v)])
    has_plane = out[1][0][:, :, 3] > -1e8
    assert has_plane.mean() > 0.3            # the test sees real contacts ...
    assert (~has_plane).any()                # ... and particles out of reach
    for a, b in zip(*out):
        assert np.array_equal(a, b)
