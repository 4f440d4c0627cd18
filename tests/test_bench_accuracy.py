"""`bench --suite accuracy --quick`: the files, the bench.json schema of issue 7
part 8, and relations that must hold whatever the machine's speed (never a
timing against a threshold). One quick run per module, on the coarse sweater."""
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from knit.bench_accuracy import loglog_slope, pareto_front, pearson

ROOT = Path(__file__).resolve().parent.parent
RUN_KEYS = {"name", "ratios", "remesh", "loops", "particles", "ms_per_frame", "stage_ms",
            "speedup", "rms_error_mm", "max_error_mm", "penetration_pct", "wrinkle_corr"}


@pytest.fixture(scope="module")
def quick(tmp_path_factory, coarse_scene):
    """One quick run on the coarse sweater (tests/conftest.py; about 1,400 loops,
    the preview's half): none of the relations below depends on the lattice,
    and it takes 100 s on a cold cache, the preview's default 133 s."""
    out = tmp_path_factory.mktemp("bench_accuracy")
    env = dict(os.environ, KNITSIM_PROGRESS="0", KNITSIM_CACHE=str(out / "cache"))
    r = subprocess.run([sys.executable, str(ROOT / "main.py"), "bench", "--suite", "accuracy",
                        "--quick", "--arch", "cpu", "--scene", str(coarse_scene),
                        "--out", str(out / "bench")],
                       capture_output=True, text=True, env=env,
                       timeout=1500)     # a hang guard
    assert r.returncode == 0, r.stderr[-2000:]
    return out / "bench", json.loads((out / "bench" / "bench.json").read_text()), r.stdout


def test_files_written(quick):
    folder, _, stdout = quick
    for name in ("bench.json", "speed_accuracy.png", "table1.md", "scaling.png"):
        assert (folder / name).stat().st_size > 0, name
    assert not list(folder.glob(".*partial*"))
    assert "reference" in stdout and "scaling slope" in stdout


def test_schema(quick):
    _, d, _ = quick
    for key in ("machine", "reference", "runs", "scaling", "peers", "core"):
        assert key in d
    assert {"ms_per_frame", "substeps", "automatic_substeps"} <= set(d["reference"])
    for r in d["runs"]:
        assert RUN_KEYS <= set(r), RUN_KEYS - set(r)
        assert isinstance(r["remesh"], bool)
        assert len(r["ratios"]) == 3 and abs(sum(r["ratios"]) - 1) < 1e-6
        assert {"physics", "collision", "near_rigid", "layers", "guard", "pose", "yarn"} <= set(r["stage_ms"])
        assert "ms_per_frame" not in r or r["stage_ms"]["collision"] > 0    # contacts every frame
    ratios = {(tuple(r["ratios"]), r["remesh"]) for r in d["runs"]}
    for want in ((0.35, 0.30, 0.35), (0.0, 1.0, 0.0), (1.0, 0.0, 0.0)):   # --quick's three
        assert (want, False) in ratios and (want, True) in ratios     # lattice and remeshed
    assert len(d["runs"]) == 1 + 3 * 2 + 2          # the reference, x2: 0/1/0 and full only
    lattice = d["reference"]["vertices"]
    for r in d["runs"]:
        if r["remesh"] and "ms_per_frame" in r:     # on the adaptive mesh, remeshed in the window
            assert r["vertices"] != lattice and r["remeshes"] >= 1
            assert r["stage_ms"]["remesh"] > 0 and 0 < r["remesh_share"] < 1
        elif "ms_per_frame" in r:
            assert r["vertices"] == lattice and r["stage_ms"]["remesh"] == 0
    assert d["peers"][0]["particles"] > 0 and d["core"]["ns_per_particle_substep"] > 0
    # the render stage: one picture of the default view, the same for every run
    rd = d["render"]
    assert rd["ms_per_frame"] > 0 and rd["frames"] >= 3
    # the yarn stage times what the picture draws (the same level of detail: from the
    # default camera the preview's yarn is under a pixel wide at 480x270, no tube)
    assert rd["yarn_triangles"] == d["reference"]["yarn"]["triangles"]
    assert 0.05 < rd["drawn_share"] < 0.95                  # something drawn, not all of it
    for r in d["runs"]:
        if "ms_per_frame" in r:
            assert r["stage_ms"]["render"] == rd["ms_per_frame"]
    # the coarser remeshing level (the controller's other level): fewer vertices
    by = {(tuple(r["ratios"]), r.get("remesh_coarseness")): r for r in d["runs"] if r["remesh"]}
    assert ((1.0, 0.0, 0.0), 2.0) in by                   # --quick: 0/1/0 and full physics
    for (want, level), coarse in by.items():
        fine = by[(want, 1.0)]
        if level == 2.0 and "ms_per_frame" in fine and "ms_per_frame" in coarse:
            assert coarse["vertices"] < fine["vertices"]


def test_reference_and_full_auto_errors(quick):
    _, d, _ = quick
    runs = {r["name"]: r for r in d["runs"]}
    ref, auto = runs["reference"], runs["full, automatic step"]
    assert ref["rms_error_mm"] == 0 and ref["max_error_mm"] == 0 and ref["speedup"] == 1
    assert ref["wrinkle_corr"] == pytest.approx(1.0)
    assert d["reference"]["substeps"] == 2 * d["reference"]["automatic_substeps"] == 2 * auto["substeps"]
    # the same model at twice the step: a small but nonzero difference
    assert 0 < auto["rms_error_mm"] < 10
    assert auto["max_error_mm"] >= auto["rms_error_mm"]


def test_relations(quick):
    _, d, _ = quick
    ref_ms = d["reference"]["ms_per_frame"]
    for r in d["runs"]:
        assert r["speedup"] == pytest.approx(ref_ms / r["ms_per_frame"], rel=1e-9)
        assert 0 <= r["penetration_pct"] <= 100
        assert -1 <= r["wrinkle_corr"] <= 1
        assert 0 <= r["particles"] <= r["particles_total"] and r["particles_total"] > 0
        if r["ratios"][1] < 1:          # some physics; floating only may promote none
            assert r["particles"] > 0
    ok = [r for r in d["runs"] if "ms_per_frame" in r]
    front = [r for r in ok if r["pareto"]]
    assert front and sorted(d["pareto"]) == sorted(r["name"] for r in front)
    for f in front:                                  # nothing dominates a front point
        assert not any(o["ms_per_frame"] <= f["ms_per_frame"] and o["rms_error_mm"] <= f["rms_error_mm"]
                       and (o["ms_per_frame"] < f["ms_per_frame"] or o["rms_error_mm"] < f["rms_error_mm"])
                       for o in ok)
    for o in ok:                                     # and every other point is dominated
        if not o["pareto"]:
            assert any(f["ms_per_frame"] <= o["ms_per_frame"] and f["rms_error_mm"] <= o["rms_error_mm"]
                       for f in front)


def test_scaling(quick):
    _, d, _ = quick
    for kind in ("full", "hybrid"):
        pts = [p for p in d["scaling"] if p["model"] == kind]
        assert len({p["loops"] for p in pts}) >= 2
        assert math.isfinite(d["scaling_fit"][kind]["slope"])


def test_table1_lists_every_ratio(quick):
    folder, d, _ = quick
    text = (folder / "table1.md").read_text()
    for r in d["runs"]:
        assert "/".join(f"{x:g}" for x in r["ratios"]) in text


def test_budget_picks_and_the_saved_front(quick):
    """bench.json's "budget": each the least-error run within its budget (the
    cheapest where none is), checked by brute force; the front saved for
    --budget-ms holds every run but the reference."""
    from knit.budget import load_front
    folder, d, stdout = quick
    runs = [r for r in d["runs"] if "ms_per_frame" in r and r["name"] != "reference"]
    assert len(d["budget"]) >= 3 and not d["budget"][0]["within_budget"]
    for b in d["budget"]:
        fit = [r for r in runs if r["ms_per_frame"] <= b["budget_ms"]]
        want = (min(fit, key=lambda r: (r["rms_error_mm"], r["ms_per_frame"])) if fit
                else min(runs, key=lambda r: r["ms_per_frame"]))
        assert (b["name"], b["within_budget"]) == (want["name"], bool(fit))
        assert b["predicted_ms"] == pytest.approx(want["ms_per_frame"])
    saved = list((folder.parent / "cache").glob("front-*.json"))
    assert len(saved) == 1 and str(saved[0]) in stdout
    front = load_front(saved[0])
    assert {c.name for c in front.candidates} == {r["name"] for r in runs}
    assert {c.remesh for c in front.candidates} == {False, True, 2.0}      # the three levels
    for c in front.candidates:
        r = next(r for r in runs if r["name"] == c.name)
        assert c.cost == pytest.approx(r["ms_per_frame"] / d["reference"]["ms_per_frame"])


def test_the_full_plan_runs_every_ratio_on_both_meshes_and_quick_a_subset():
    """The paper's ratios (0.35/0.30/0.35, 0.2/0.6/0.2, 0.1/0.8/0.1), 0.5/0/0.5,
    floating only and full physics: all in the full run; --quick's are among them."""
    from types import SimpleNamespace
    from knit.bench_accuracy import COARSE_VARIANTS, VARIANTS, make_plan
    ratios = dict(VARIANTS)
    assert set(ratios.values()) == {(0.35, 0.30, 0.35), (0.2, 0.6, 0.2), (0.1, 0.8, 0.1),
                                    (0.5, 0.0, 0.5), (0.0, 1.0, 0.0), (1.0, 0.0, 0.0)}
    full = make_plan(SimpleNamespace(simulation=SimpleNamespace(fps=30)),
                     SimpleNamespace(duration=1.0), quick=False)
    quick = make_plan(None, None, quick=True)
    assert set(full.variants) == set(ratios) and set(full.coarse_variants) == set(COARSE_VARIANTS)
    assert set(quick.variants) < set(full.variants)
    assert set(quick.coarse_variants) <= set(quick.variants)
    assert all(sum(ratios[v]) == pytest.approx(1) for v in ratios)


def test_measures_by_closed_form():
    assert pearson([1, 2, 3], [2, 4, 6]) == pytest.approx(1.0)
    assert pearson([1, 2, 3], [3, 2, 1]) == pytest.approx(-1.0)
    assert math.isnan(pearson([1, 1, 1], [1, 2, 3]))
    assert loglog_slope([1, 10, 100], [5, 50, 500]) == pytest.approx(1.0)
    assert loglog_slope([1, 2, 4], [1, 4, 16]) == pytest.approx(2.0)
    # (ms, err): (3, 3) is dominated by (2, 2); ties dominate neither way
    assert pareto_front([1, 2, 3, 5], [5, 2, 3, 0]) == [0, 1, 3]
    assert pareto_front([1, 1], [2, 2]) == [0, 1]


def test_output_folder_error_exits_2(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    env = dict(os.environ, KNITSIM_PROGRESS="0")
    r = subprocess.run([sys.executable, str(ROOT / "main.py"), "bench", "--suite", "accuracy",
                        "--quick", "--out", str(blocker)], capture_output=True, text=True, env=env)
    assert r.returncode == 2 and "not a folder" in r.stderr


def test_body_distance_is_the_avatars_signed_distance(ti_cpu):
    """The penetration measure's distances (the Taichi kernel) against the
    avatar's numpy union of round cones, points near and inside the body."""
    from knit.bench_accuracy import body_distance
    from knit.config import load_scene
    from knit.sim import KnitSim
    sim = KnitSim(load_scene(ROOT / "assets" / "scenes" / "preview.toml"), "walk",
                  ratios=(1.0, 0.0, 0.0))
    for _ in range(4):
        sim.step()
    rng = np.random.default_rng(1)
    pts = sim.model.positions()[:sim.vertex_count] + rng.normal(0, 0.02, (sim.vertex_count, 3))
    want, _ = sim.avatar.sdf(pts, sim.pose, sim.root)
    got = body_distance(sim, pts)
    assert (want < 0).mean() > 0.1                          # some points inside
    assert np.abs(got - want).max() < 1e-6
