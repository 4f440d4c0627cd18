"""Stability map (issue 8 part 1): measured step limits against closed forms.

References:
  2-particle spring: omega^2 = k / (m/2); Verlet and symplectic Euler are
    stable iff omega dt < 2, so dt_max = 2/omega = sqrt(2m/k) exactly.
  1-D chain: dt_max = 2/omega_max, omega_max^2 = top eigenvalue of M^-1 K
    (K the weighted path Laplacian); Gershgorin sqrt(2 m_i / sum k) is a lower bound.
  Explicit Euler: energy x (1 + omega^2 dt^2) per step, unstable for any dt;
    surviving (1 - W) T of growth below 10x needs dt ~ ln 10 / ((1 - W) T omega^2).
Tolerances: 10 % (the issue's), though bisection resolves 0.5 %.
"""
import json
import math

import numpy as np
import pytest

from knit import stability as st


@pytest.fixture(scope="module")
def bench(ti_cpu):
    return st.Bench(64, 1024)


def test_two_particle_spring_matches_two_over_omega(bench):
    m, k = 0.01, 200.0
    omega = math.sqrt(k / (m / 2))
    bench.load(st.two_particle_spring(k, m))
    th = st.theory_dt(bench.model.host)
    assert th == pytest.approx(2 / omega, rel=1e-9)      # Gershgorin is exact here
    horizon = st.HORIZON_STEPS * th
    for name in ("verlet", "symplectic_euler"):
        assert bench.dt_max(name, th, horizon) == pytest.approx(2 / omega, rel=0.10)


def test_chain_matches_eigenvalues_and_exceeds_gershgorin(bench):
    masses = np.array([2e-3, 2e-3, 5e-4, 2e-3, 2e-3, 2e-3])   # one light particle: a short edge
    ks = np.array([40.0, 40.0, 60.0, 40.0, 40.0])
    bench.load(st.chain(masses, ks))
    n = len(masses)
    L = np.zeros((n, n))
    for i, k in enumerate(ks):
        L[[i, i + 1], [i, i + 1]] += k
        L[i, i + 1] -= k
        L[i + 1, i] -= k
    s = 1 / np.sqrt(masses)
    omega_max = math.sqrt(np.linalg.eigvalsh(s[:, None] * L * s[None, :]).max())
    exact, th = 2 / omega_max, st.theory_dt(bench.model.host)
    assert th <= exact
    assert st.exact_dt(bench.model.host) == pytest.approx(exact, rel=1e-6)
    for name in ("verlet", "symplectic_euler"):
        measured = bench.dt_max(name, th, st.HORIZON_STEPS * th)
        assert measured >= 0.9 * th
        assert measured == pytest.approx(exact, rel=0.10)


@pytest.mark.parametrize("method", ["explicit_euler", "symplectic_euler"])
def test_fused_euler_run_equals_step_by_step_bit_for_bit(bench, method):
    """Integrator.run's Euler (all 11 steps in one serial launch, ti_kernels.
    integrate.euler_substeps) against Integrator.step called 11 times (two
    launches a step): the same arithmetic, so the same state to the last bit."""
    bench.load(st.chain(np.array([2e-3, 1e-3, 5e-4, 2e-3]), np.array([40.0, 60.0, 30.0])))
    m, integ = bench.model, bench.integrators[method]
    dt = 0.5 * st.theory_dt(m.host)
    states = []
    for stepwise in (True, False):
        m.set_state(bench.x0, bench.v0 + 0.1)
        if stepwise:
            for _ in range(11):
                integ.step(m, dt, gravity=st.NO_GRAVITY)
        else:
            integ.run(m, dt, 11, gravity=st.NO_GRAVITY)          # one launch
        states.append((m.positions().copy(), m.velocities().copy()))
    assert not np.array_equal(states[0][0], bench.x0)            # it moved
    np.testing.assert_array_equal(states[0][0], states[1][0])
    np.testing.assert_array_equal(states[0][1], states[1][1])


def test_explicit_euler_fails_for_any_step(bench):
    m, k = 0.01, 200.0
    omega = math.sqrt(k / (m / 2))
    bench.load(st.two_particle_spring(k, m))
    th = st.theory_dt(bench.model.host)
    limits = []
    for steps in (20, 80):
        horizon = steps * th
        measured = bench.dt_max("explicit_euler", st.euler_horizon_dt(omega, horizon), horizon)
        approx = math.log(st.GROWTH) / ((1 - st.WARMUP) * horizon * omega ** 2)
        assert measured == pytest.approx(approx, rel=0.10)
        limits.append(measured)
    assert limits[1] < limits[0] / 3          # 4x the horizon, ~1/4 the step: no true limit
    assert not bench.run("explicit_euler", 0.25 * th, 80 * th)[0]   # Verlet's safe step blows up
    assert bench.run("verlet", 0.9 * th, 80 * th)[0]


def test_quick_map_writes_files_and_agrees_with_theory(ti_cpu, tmp_path):
    import matplotlib.image
    data = st.run_stability(quick=True, out_dir=tmp_path, progress=False)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["stability.json", "stability.png"]
    on_disk = json.loads((tmp_path / "stability.json").read_text())
    assert set(on_disk) >= {"integrators", "energy", "criterion"}
    keys = {"stiffness", "dt_max_measured", "dt_max_theory", "edge", "dt_max_measured_edge",
            "dt_max_theory_edge"}
    assert set(on_disk["integrators"]) == {"explicit_euler", "symplectic_euler", "verlet"}
    for r in on_disk["integrators"].values():
        assert keys <= set(r)
        assert len(r["stiffness"]) == len(r["dt_max_measured"]) == len(r["dt_max_theory"])
        assert len(r["edge"]) == len(r["dt_max_measured_edge"]) == len(r["dt_max_theory_edge"])
    for name in ("verlet", "symplectic_euler"):
        r = data["integrators"][name]
        np.testing.assert_allclose(r["dt_max_measured"], r["dt_max_theory"], rtol=0.10)
        np.testing.assert_allclose(r["dt_max_measured_edge"], r["dt_max_exact_edge"], rtol=0.10)
        assert np.all(np.array(r["dt_max_measured_edge"]) >= 0.9 * np.array(r["dt_max_theory_edge"]))
        assert np.all(np.diff(r["dt_max_measured_edge"]) < 0)   # shorter edge, smaller step
    ee = data["integrators"]["explicit_euler"]
    assert np.all(np.array(ee["dt_max_measured"]) < 0.1 * np.array(data["integrators"]["verlet"]["dt_max_theory"]))
    runs = data["energy"]["runs"]
    assert runs["verlet_0.5"]["stable"] and runs["verlet_0.9"]["stable"]
    assert runs["verlet_0.5"]["max_relative_drift"] < 0.1
    assert not runs["explicit_euler_0.5"]["stable"]
    img = matplotlib.image.imread(tmp_path / "stability.png")
    assert img.shape[0] > 200 and img.shape[1] > 600
    assert img[..., :3].std() > 0.05                 # not blank


# -- the soak (issue 8 part 5): its machinery on ~50 frames; the 10,000-frame run is
# `python main.py stability --soak`, not a unit test.

def test_mouse_poser_is_seeded_smooth_within_limits_and_eases_back():
    from knit.avatar import JOINT_LIMITS, clamp_pose
    from knit.soak import MousePoser
    dt, rest = 1 / 30, np.zeros((15, 3))
    a, b = MousePoser(7), MousePoser(7)
    offsets = []
    for _ in range(900):
        pose, before, n = clamp_pose(rest + a.offset), a.offset.copy(), a.gestures
        offsets.append(a.update(dt, pose).copy())
        b.update(dt, clamp_pose(rest + b.offset))
        if a.gestures > n:                                # a press: every waypoint a pose
            j = list(a.joints)                            # within the joint limits
            for _, _, _, x1 in a.legs:
                want = x1 - before[j] + pose[j]
                assert np.all(want >= JOINT_LIMITS[j, :, 0]) and np.all(want <= JOINT_LIMITS[j, :, 1])
    offsets = np.array(offsets)
    np.testing.assert_array_equal(offsets[-1], b.offset)           # same seed, same drags
    assert a.gestures >= 5
    step = np.abs(np.diff(offsets, axis=0)).max()
    assert step < 12.0 * dt * (JOINT_LIMITS[..., 1] - JOINT_LIMITS[..., 0]).max()  # no jumps
    assert np.abs(offsets).max() > 0.3                              # it does pose
    a.legs, a.idle_until = [], math.inf                             # let go for good
    for _ in range(150):                                            # 5 s at EASE = 4/s
        a.update(dt, rest)
    assert np.abs(a.offset).max() < 1e-3


def test_soak_stage_writes_its_record_and_chart(ti_cpu, tmp_path, monkeypatch):
    import matplotlib.image
    from knit.config import scene_from_dict
    from knit.soak import MAX_SPEED, MAX_STRETCH, SERIES_POINTS
    monkeypatch.setenv("KNITSIM_CACHE", str(tmp_path / "cache"))
    scene = scene_from_dict({"gauge": {"wale_spacing": 0.03, "course_spacing": 0.0228,
                                       "thickness": 0.008, "yarn_diameter": 0.004},
                             "layers": {"calibration_frames": 10}}, "coarse")
    (tmp_path / "stability.json").write_text(json.dumps({"integrators": {"kept": True}}))
    soak = st.run_soak_stage(scene, tmp_path, frames=50, seed=3, progress=False,
                             render_frames=30, warmup=10)
    on_disk = json.loads((tmp_path / "stability.json").read_text())
    assert on_disk["integrators"] == {"kept": True}                 # the map is kept
    assert on_disk["soak"]["results"] == soak["results"]
    assert set(soak) >= {"scene", "seed", "frames", "bounds", "results", "memory", "checks",
                         "passed", "series"}
    r, m, c = soak["results"], soak["memory"], soak["checks"]
    assert soak["frames"] == r["frames"] == 50 and soak["seed"] == 3
    assert r["nonfinite_frames"] == 0                                # the guard lets none through
    assert c["max_speed"] == (r["max_speed_m_s"] <= MAX_SPEED)
    assert c["max_stretch"] == (r["max_stretch"] <= MAX_STRETCH)
    assert c["no_failed_frames"] == (r["failed_frames"] == 0)
    assert soak["passed"] == all(c.values())
    assert m["rendered_frames"] == 30 and m["mesh_calls_per_frame"] == 1
    assert m["ggui_baseline_growth_mb"] is not None, m.get("ggui_baseline_error")
    assert m["excess_over_ggui_mb"] == pytest.approx(m["rss_growth_mb"] - m["ggui_baseline_growth_mb"])
    assert c["memory"] == (m["excess_over_ggui_mb"] <= m["limit_excess_mb"])
    s = soak["series"]
    assert 0 < len(s["frame"]) <= SERIES_POINTS
    assert len(s["energy_j"]) == len(s["max_speed_m_s"]) == len(s["rss_mb"]) == len(s["frame"])
    assert r["max_speed_m_s"] == pytest.approx(max(v for v in s["max_speed_m_s"] if v is not None))
    json.dumps(soak, allow_nan=False)                                # valid JSON: no NaN
    img = matplotlib.image.imread(tmp_path / "stability_soak.png")
    assert img.shape[0] > 300 and img[..., :3].std() > 0.05
    assert sorted(p.name for p in tmp_path.iterdir() if not p.name.startswith(".")) == [
        "cache", "stability.json", "stability_soak.png"]


def test_failure_maps_parse_and_refuse_no_map_alone(tmp_path):
    """`stability --failure` is wired in; `--no-map` alone has nothing to do
    (exit 2). The maps themselves run minutes (knit.failure_maps): not here."""
    from knit.cli import main, make_parser
    args = make_parser().parse_args(["stability", "--failure", "--no-map", "--out", str(tmp_path)])
    assert args.failure and args.no_map
    assert main(["stability", "--no-map", "--out", str(tmp_path)]) == 2
