"""The runtime guard (issue 8, part 4): a frame that blows up is rolled back,
run again at half the step (up to four times), warned about once, and never
left in the state; a frame that cannot be saved raises SimulationError."""
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent
PREVIEW = ROOT / "assets" / "scenes" / "preview.toml"


@pytest.fixture(scope="module")
def built(ti_cpu):
    from knit.config import load_scene
    from knit.sim import KnitSim
    return KnitSim(load_scene(PREVIEW), ratios=(1.0, 0.0, 0.0))


@pytest.fixture()
def sim(built):
    """The module's simulation as new: every field refilled from its builder
    (the springs' stiffness, x, v), reset (which also restores the bound's
    step), the guard's record cleared, then 6 ordinary frames. A simulation
    per test would compile its kernels again, 5-6 s each."""
    s = built
    s.model.refill(s.builder)
    s.reset()
    s.guard.recoveries, s.guard.warned, s.guard.last_problem = 0, False, ""
    for _ in range(6):
        s.step()
    assert s.guard.recoveries == 0                      # ordinary frames pass the checks
    return s


def scale_stiffness(sim, factor):
    """The fault: every spring factor times stiffer, the step left as it was
    (what a stiffness slider would do without the bound recomputed)."""
    sim.model.scale_stiffness(factor)


def test_a_stiffness_spike_is_rolled_back_and_recovered_at_a_smaller_step(sim, capsys):
    from knit.guard import COOLDOWN_FRAMES
    base = sim.substeps
    # 30x stiffer: 5.5x the frequency; the Gershgorin bound behind the step is
    # 1.5-1.7x conservative, so 2 or 3 halvings (4x or 8x) make it stable again
    scale_stiffness(sim, 30.0)
    sim.step()
    assert sim.guard.recoveries == 1
    assert sim.substeps in (base * 4, base * 8)
    held = sim.substeps
    x = sim.model.positions()
    assert np.isfinite(x).all() and np.isfinite(sim.model.velocities()).all()
    assert sim.guard.check() == ""
    for _ in range(3):
        sim.step()
    assert sim.guard.recoveries == 1 and sim.substeps == held      # the step holds
    err = capsys.readouterr().err
    assert err.count("knitsim: warning:") == 1 and "halved the step" in err
    # the fault goes away: after the cooldown the original step comes back
    scale_stiffness(sim, 1.0 / 30.0)
    for _ in range(COOLDOWN_FRAMES):
        sim.step()
    assert sim.substeps == base
    assert capsys.readouterr().err.count("warning") == 0             # once only


def test_an_unrecoverable_frame_raises_and_leaves_the_last_good_state(sim):
    from knit.guard import SimulationError
    good = sim.model.positions().copy()
    scale_stiffness(sim, 1e5)                # needs a 300x smaller step: 16x is not enough
    with pytest.raises(SimulationError, match="halving the step 4 times"):
        sim.step()
    np.testing.assert_array_equal(sim.model.positions(), good)


def test_a_nan_is_caught_before_anyone_reads_it(sim):
    """A NaN velocity injected into one particle: the frame is rolled back, and
    since the snapshot itself is bad, no step size can fix it."""
    from knit.guard import SimulationError
    v = sim.model.v.to_numpy()
    v[3] = np.nan
    sim.model.v.from_numpy(v)
    with pytest.raises(SimulationError, match="NaN"):
        sim.step()


def test_health_checks_name_the_problem():
    from knit.guard import Health
    assert Health(True, 0, 1, 0).problem(1.0, 1.0).startswith("NaN")
    assert "stretched" in Health(False, 0.1, 12.0, 0.0).problem(1.0, 1.0)
    assert "m/s" in Health(False, 80.0, 1.0, 0.0).problem(1.0, 1.0)
    assert "energy" in Health(False, 1.0, 1.0, 20.0).problem(1.0, 1.0)
    assert Health(False, 1.0, 1.5, 5.0).problem(1.0, 1.0) == ""
    assert Health(False, 1.0, 1.5, 5.0).problem(0.0, 1.0) == ""      # below the floor
