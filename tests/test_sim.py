"""The garment on the moving body: collision over whole clips, the step bound."""
import math

import numpy as np
import pytest

from knit.config import ASSETS, load_scene
from knit.motion import available_clips, load_clip
from knit.particles import substeps_for

PREVIEW = ASSETS / "scenes" / "preview.toml"


@pytest.fixture(scope="module")
def sim(ti_cpu):
    from knit.sim import KnitSim
    return KnitSim(load_scene(PREVIEW), "walk")


def test_counts_and_step_bound(sim):
    info = sim.info()
    assert info["particles"] == 2 * info["vertices"]
    assert info["bones"] >= 12
    # substeps follow the stability bound: dt <= safety * dt_bound
    s = sim.scene.simulation
    assert sim.substeps == substeps_for(1.0 / s.fps, sim.dt_bound, s.safety)
    assert sim.dt <= s.safety * sim.dt_bound * (1 + 1e-9)
    assert sim.dt * sim.substeps == pytest.approx(1.0 / s.fps)


def test_frame_zero_is_the_rest_garment(sim):
    sim.reset()
    x = sim.model.positions()
    assert np.allclose(x, sim.rest_x, atol=1e-6)


@pytest.mark.parametrize("clip", ["arm_raise", "walk", "twist", "bow"])
def test_nothing_deeper_than_1mm_inside_the_body_over_a_whole_clip(sim, clip):
    assert clip in available_clips()
    sim.clip = load_clip(clip)
    sim.reset()
    frames = sim.scene.simulation.settle_frames + int(math.ceil(sim.clip.duration * sim.scene.simulation.fps))
    worst = 0.0
    for _ in range(frames):
        sim.step()
        worst = max(worst, sim.penetration())
        assert np.isfinite(sim.model.positions()).all()
    assert worst <= 1e-3, f"{clip}: {worst * 1e3:.2f} mm inside the body"


@pytest.fixture(scope="module")
def full_sim(ti_cpu):
    from knit.sim import KnitSim
    return KnitSim(load_scene(PREVIEW), "walk", ratios=(1.0, 0.0, 0.0))


@pytest.mark.parametrize("clip", ["walk", "arm_raise"])
def test_swept_collision_holds_at_three_times_the_clips_speed(full_sim, clip):
    """Issue 8: at 3x speed at most 0.1 % of the vertices more than 1 mm inside
    the body, and no limb tunnels through the fabric (a limb that passes
    between a vertex's two particles stretches its volumetric spring several
    times over: with planes recomputed at the frame's end that happened to 7.9x
    in the 3x walk)."""
    from dataclasses import replace
    from knit.particles import SpringType
    sim = full_sim
    c = load_clip(clip)
    sim.set_clip(replace(c, duration=c.duration / 3, times=c.times / 3))
    sim.reset()
    h = sim.model.host
    vol = h.spring_kind == SpringType.VOLUMETRIC
    ij, rest = h.spring_ij[vol], h.spring_rest[vol]
    frames = sim.scene.simulation.settle_frames + 2 * int(math.ceil(sim.clip.duration * 30))
    worst_share, worst_strain = 0.0, 0.0
    for _ in range(frames):
        sim.step()
        x = sim.model.positions()
        d, _ = sim.avatar.sdf(x, sim.pose, sim.root)
        worst_share = max(worst_share, float(np.mean(d < -1e-3)))
        worst_strain = max(worst_strain, float(np.max(
            np.linalg.norm(x[ij[:, 0]] - x[ij[:, 1]], axis=1) / rest)))
    assert worst_share <= 0.001
    assert worst_strain < 2.0
    assert sim.guard.recoveries == 0
