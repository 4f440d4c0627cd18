"""The frame-budget controller (knit.budget, issue 7 part 7): the pick against
a brute-force search, the online loop against a synthetic cost model (it
meets the budget, does not oscillate, switches rarely), the command-line
errors, and one short real export that picks and records a choice."""
import itertools
import json
import math
import os
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from knit.budget import (SETTLE, BudgetController, Candidate, FrameBudget, Front, FrontError,
                         Tuning, bench_picks, build_ratios, front_from_json, parse_budget_ms,
                         pick, resolve_front)

ROOT = Path(__file__).resolve().parent.parent
PREVIEW = ROOT / "assets" / "scenes" / "preview.toml"

# the quick bench's front on this project's 2-core machines (bench --suite accuracy
# --quick): relative cost = ms / the reference's ms, RMS error in mm
FRONT = [("floating only 0/1/0", (0.0, 1.0, 0.0), 0.342, 5.73),
         ("hybrid 0.1/0.8/0.1", (0.1, 0.8, 0.1), 0.386, 5.69),
         ("hybrid 0.2/0.6/0.2", (0.2, 0.6, 0.2), 0.448, 5.50),
         ("hybrid 0.35/0.30/0.35", (0.35, 0.30, 0.35), 0.542, 4.87),
         ("full, automatic step", (1.0, 0.0, 0.0), 0.562, 0.68),
         ("hybrid 0.5/0/0.5", (0.5, 0.0, 0.5), 0.643, 0.65)]
REF_MS = 100.0


def candidates(rows=FRONT):
    return [Candidate(name=n, ratios=r, cost=c, rms_error_mm=e, ms_per_frame=c * REF_MS)
            for n, r, c, e in rows]


def front(rows=FRONT) -> Front:
    return Front(candidates=candidates(rows),
                 reference={"ms_per_frame": REF_MS, "particles": 1000, "substeps": 200,
                            "step_factor": 2.0, "ns_per_particle_substep": 500.0})


# ------------------------------------------------------------------ the pick

def brute_force(cands, pred, budget):
    """Every candidate checked: the least error among those within budget
    (ties: cheaper); else the cheapest."""
    best = None
    for c in cands:
        if pred(c) <= budget and (best is None or (c.rms_error_mm, pred(c))
                                  < (best.rms_error_mm, pred(best))):
            best = c
    if best is not None:
        return best, True
    return min(cands, key=lambda c: (pred(c), c.rms_error_mm)), False


def test_pick_is_the_least_error_within_budget_by_brute_force():
    rng = np.random.default_rng(7)
    for trial in range(300):
        n = int(rng.integers(1, 10))
        rows = [(f"c{i}", (1.0, 0.0, 0.0), float(rng.uniform(0.05, 1.0)),
                 float(rng.choice([rng.uniform(0, 10), 1.0])))      # some equal errors
                for i in range(n)]
        cands = [Candidate(name=n_, ratios=(0.2, 0.6, 0.2) if i % 2 else (0.5, 0.0, 0.5),
                           cost=c, rms_error_mm=e) for i, (n_, _, c, e) in enumerate(rows)]
        scale = float(rng.uniform(10, 200))
        pred = lambda c: scale * c.cost
        for budget in rng.uniform(0.0, 1.2 * scale, 8):
            got, within = pick(cands, pred, budget)
            want, want_within = brute_force(cands, pred, budget)
            assert (got.name, within) == (want.name, want_within), (trial, budget)


def test_pick_on_the_measured_front_by_hand():
    cands = candidates()
    pred = lambda c: c.cost * REF_MS
    table = {30.0: ("floating only 0/1/0", False),     # below the cheapest (34.2 ms)
             35.0: ("floating only 0/1/0", True),
             50.0: ("hybrid 0.2/0.6/0.2", True),       # 0.35/0.30/0.35 needs 54.2
             55.0: ("hybrid 0.35/0.30/0.35", True),
             60.0: ("full, automatic step", True),
             1e4: ("hybrid 0.5/0/0.5", True)}
    for budget, (name, within) in table.items():
        c, w = pick(cands, pred, budget)
        assert (c.name, w) == (name, within), budget


def test_bench_picks_lie_on_the_front_and_below_the_cheapest_warns():
    picks = bench_picks(front())
    assert len(picks) >= 3
    budgets = [p["budget_ms"] for p in picks]
    assert budgets == sorted(budgets)
    assert not picks[0]["within_budget"] and picks[0]["name"] == "floating only 0/1/0"
    assert all(p["within_budget"] for p in picks[1:])
    assert picks[-1]["name"] == "hybrid 0.5/0/0.5"            # above the dearest: the best
    for p in picks:
        want, _ = brute_force(candidates(), lambda c: c.cost * REF_MS, p["budget_ms"])
        assert p["name"] == want.name
        assert p["predicted_ms"] == pytest.approx(want.cost * REF_MS)


# ------------------------------------------------------------------ online, synthetic

class FakeSim:
    """What FrameBudget drives: set_ratios, frame, the settle frames, sizes.
    Its cost: base_ms * true relative cost of its ratios * load(frame) * noise;
    the settle frames run full physics whatever the ratios."""

    def __init__(self, true_cost, load, settle=20, base_ms=100.0, noise=0.05, seed=0):
        self.true_cost, self.load, self.base_ms = true_cost, load, base_ms
        self.scene = SimpleNamespace(simulation=SimpleNamespace(settle_frames=settle))
        self.frame, self.particle_count, self.substeps = 0, 1000, 100
        self.ratios, self.set_calls = None, 0
        self.rng = np.random.default_rng(seed)
        self.noise = noise

    def set_ratios(self, ratios):
        self.ratios = tuple(ratios)
        self.set_calls += 1

    def step(self) -> float:
        """One frame; its ms."""
        self.frame += 1
        key = (1.0, 0.0, 0.0) if self.frame <= self.scene.simulation.settle_frames else self.ratios
        ms = self.base_ms * self.true_cost[key] * self.load(self.frame)
        return ms * (1.0 + self.noise * self.rng.standard_normal())


def run_loop(sim, budget_ms, frames, tuning=None):
    """(FrameBudget, [(frame, true ms of the choice after the frame)])."""
    logs = []
    fb = FrameBudget(sim, front(), budget_ms, tuning=tuning, log=logs.append)
    trace = []
    for _ in range(frames):
        fb.after_step(sim.step())
        if sim.frame > sim.scene.simulation.settle_frames:
            trace.append((sim.frame, sim.base_ms * sim.true_cost[sim.ratios] * sim.load(sim.frame)))
    return fb, trace, logs


def true_costs(**override):
    cost = {r: c for _, r, c, _ in FRONT}
    cost.update({tuple(map(float, k.split("_"))): v for k, v in override.items()})
    return cost


def reversals(costs) -> int:
    """Direction changes in a sequence of chosen costs (down then up, ...)."""
    steps = [np.sign(b - a) for a, b in zip(costs, costs[1:]) if b != a]
    return sum(1 for a, b in zip(steps, steps[1:]) if a != b)


def chosen_costs(fb):
    return [e["cost"] for e in fb.events]


def test_frames_getting_dearer_move_it_down_the_front_until_it_meets_the_budget():
    # fast motion from frame 120 to 300: frames 1.5x dearer (promotions), then stay so
    load = lambda f: 1.0 + 0.5 * min(max((f - 120) / 180, 0.0), 1.0)
    sim = FakeSim(true_costs(), load)
    fb, trace, _ = run_loop(sim, 60.0, 600)
    # at load 1 the best within 60 ms is full physics (56.2 ms); at 1.5 it is
    # 0.1/0.8/0.1 (57.9 ms; 0.2/0.6/0.2 would take 67.2)
    assert fb.events[0]["name"] == "full, automatic step"       # the prior is right here
    assert all(e["frame"] > 120 for e in fb.events[1:])           # nothing until it is dearer
    assert fb.current.name == "hybrid 0.1/0.8/0.1"
    assert max(ms for f, ms in trace if f > 400) <= 60.0
    costs = chosen_costs(fb)
    assert costs == sorted(costs, reverse=True)                  # only ever down
    assert fb.controller.switches <= 5
    # and the budget is met on most frames, the switches' lag included
    assert np.mean([ms <= 60.0 * 1.03 for _, ms in trace]) > 0.9


def test_it_moves_back_up_when_the_motion_calms_and_does_not_oscillate():
    # 1.6x dearer from frame 100 to 300, then cheap again
    load = lambda f: 1.6 if 100 <= f < 300 else 1.0
    sim = FakeSim(true_costs(), load)
    fb, trace, _ = run_loop(sim, 68.0, 700)
    assert fb.events[0]["name"] == "hybrid 0.5/0/0.5"   # 64.3 ms: the best within 68
    # at 1.6x only 0.1/0.8/0.1 (61.8 ms) and 0/1/0 fit: it gets there in under 2 s
    assert max(ms for f, ms in trace if 160 <= f < 300) <= 68.0
    # back up to one of the two within 68 ms with sub-mm error: full physics
    # (56.2 ms) or 0.5/0/0.5 (64.3 ms, within budget but not with the 10 %
    # headroom a move up asks for: reached only if the scale reads low)
    assert fb.current.name in ("full, automatic step", "hybrid 0.5/0/0.5")
    assert reversals(chosen_costs(fb)) == 1                     # down, then up, once
    assert fb.controller.switches <= 5
    assert max(ms for f, ms in trace if f > 450) <= 68.0


def test_a_front_that_flatters_a_candidate_does_not_make_it_oscillate():
    # 0.35/0.30/0.35 is truly dearer (62 ms) than the front says (54.2 ms):
    # picked first, it runs over; its cost is learned and it is not tried again
    rows = [row if row[1] != (1.0, 0.0, 0.0) else row[:2] + (0.60, row[3]) for row in FRONT]
    sim = FakeSim(true_costs(**{"0.35_0.3_0.35": 0.62, "1.0_0.0_0.0": 0.60}), lambda f: 1.0)
    logs = []
    fb = FrameBudget(sim, front(rows), 56.0, log=logs.append)
    trace = []
    for _ in range(800):
        fb.after_step(sim.step())
        trace.append((sim.frame, 100.0 * sim.true_cost[sim.ratios]))
    names = [e["name"] for e in fb.events]
    assert names[0] == "hybrid 0.35/0.30/0.35"
    assert names.count("hybrid 0.35/0.30/0.35") == 1
    assert fb.current.name == "hybrid 0.2/0.6/0.2" and fb.controller.switches == 1
    assert max(ms for f, ms in trace if f > 100) <= 56.0


def test_a_periodic_gait_with_noise_does_not_make_it_chatter():
    # a walk cycle: +-12 % each second, 10 % noise per frame, for 30 s
    load = lambda f: 1.0 + 0.12 * math.sin(2 * math.pi * f / 30)
    sim = FakeSim(true_costs(), load, noise=0.10, seed=3)
    fb, trace, _ = run_loop(sim, 60.0, 900)
    assert fb.controller.switches <= 3
    assert reversals(chosen_costs(fb)) == 0                 # never back up
    assert np.mean([ms for f, ms in trace if f > 300]) <= 60.0


def test_settle_frames_that_flatter_the_clip_send_it_down_not_up():
    # the clip's frames cost 2.5x what the settle frames promised (a loaded
    # machine, a dearer pose): a surprise that big is the scale's, not the
    # candidate's, so it goes straight down to the cheapest (85 ms, still over)
    # instead of taking every other candidate for cheaper in turn
    sim = FakeSim(true_costs(), lambda f: 1.0 if f <= 20 else 2.5)
    fb, trace, logs = run_loop(sim, 60.0, 300)
    costs = chosen_costs(fb)
    assert costs == sorted(costs, reverse=True)                  # only ever down
    assert fb.current.name == "floating only 0/1/0" and fb.controller.switches <= 3
    assert sum("warning" in m for m in logs) == 1


def test_below_the_cheapest_it_runs_the_cheapest_with_a_warning():
    sim = FakeSim(true_costs(), lambda f: 1.0)
    fb, _, logs = run_loop(sim, 5.0, 60)
    assert fb.current.name == "floating only 0/1/0"
    assert fb.controller.unreachable
    warnings = [m for m in logs if "warning" in m]
    assert len(warnings) == 1 and "below the cheapest" in warnings[0]


def test_the_settle_frames_calibrate_the_scale():
    # the prior says 2x too cheap (a 2x slower machine than the front's):
    # the settle frames measure full physics and the pick after them is right
    sim = FakeSim(true_costs(), lambda f: 1.0, base_ms=200.0, noise=0.0)
    fb, _, _ = run_loop(sim, 100.0, 30)
    assert fb.events[0]["name"] == "hybrid 0.5/0/0.5"           # prior: 64 ms predicted
    assert fb.controller.s == pytest.approx(200.0, rel=1e-6)    # ms per unit cost, measured
    assert fb.current.name == "hybrid 0.2/0.6/0.2"              # 89.6 ms within 100
    assert fb.events[-1]["frame"] == 20 and "settled" in fb.events[-1]["reason"]


def test_a_reset_measures_afresh():
    sim = FakeSim(true_costs(), lambda f: 1.0, noise=0.0)
    fb, _, _ = run_loop(sim, 58.0, 80)
    sim.frame = 0                                               # the demo's `r`
    for _ in range(40):
        fb.after_step(sim.step())
    assert fb.controller.measuring != SETTLE and fb.current.name == "full, automatic step"


def test_a_remeshed_simulation_chooses_among_the_remeshed_runs():
    """--remesh --budget-ms: the front's remeshed runs are the candidates (their
    costs measured on the adaptive mesh), named so in the record; a front
    without remeshed runs falls back to the lattice's."""
    from dataclasses import replace as dc_replace
    from knit.budget import applicable
    lattice = candidates()
    remeshed = [dc_replace(c, remesh=True, cost=0.4 * c.cost, rms_error_mm=c.rms_error_mm + 1.0)
                for c in lattice]
    fr = Front(candidates=lattice + remeshed, reference=front().reference)
    plain, adaptive = FakeSim(true_costs(), lambda f: 1.0), FakeSim(true_costs(), lambda f: 1.0)
    adaptive.mesh = object()
    assert all(c.remesh is False for c in applicable(fr.candidates, plain))
    assert all(c.remesh is True for c in applicable(fr.candidates, adaptive))
    assert len(applicable(lattice, adaptive)) == len(lattice)          # no remeshed runs: fallback
    fb = FrameBudget(adaptive, fr, 1e9, log=lambda *_: None)
    assert fb.current.remesh is True and fb.events[0]["remesh"] is True
    # the least error among the remeshed runs, with a budget that allows them all
    assert fb.current.rms_error_mm == min(c.rms_error_mm for c in remeshed)


class LevelSim(FakeSim):
    """A FakeSim on an adaptive mesh that can switch its remeshing level: its
    true cost is the ratios' times level_cost[coarseness]."""

    def __init__(self, level_cost, *args, **kw):
        super().__init__(*args, **kw)
        self.mesh, self.remesh_coarseness, self.level_cost = object(), 1.0, level_cost
        self.levels = []

    def set_remesh(self, level):
        assert level is not False                    # never asked back to the lattice
        self.remesh_coarseness = 1.0 if level is True else float(level)
        self.levels.append(self.remesh_coarseness)

    def step(self) -> float:
        return super().step() * self.level_cost[self.remesh_coarseness]


def test_a_remeshed_simulation_switches_its_remeshing_level_to_meet_the_budget():
    """Levels True (coarseness 1) and 2.0 on the front: a budget only the coarse
    level meets sends it there (set_remesh(2.0)); the lattice's runs are never
    candidates on the adaptive mesh; when the load falls it comes back up to
    the finer, less wrong level."""
    from dataclasses import replace as dc_replace
    from knit.budget import applicable
    lattice = candidates()
    fine = [dc_replace(c, remesh=True, cost=0.5 * c.cost, rms_error_mm=c.rms_error_mm + 1.0)
            for c in lattice]
    coarse = [dc_replace(c, remesh=2.0, cost=0.25 * c.cost, rms_error_mm=c.rms_error_mm + 2.0)
              for c in lattice]
    fr = Front(candidates=lattice + fine + coarse, reference=front().reference)
    load = lambda f: 1.0 if f < 300 else 0.5
    sim = LevelSim({1.0: 0.5, 2.0: 0.25}, true_costs(), load, noise=0.02)
    assert {c.remesh for c in applicable(fr.candidates, sim)} == {True, 2.0}
    budget = 0.4 * 0.562 * 100.0            # under every fine run's cost, over the coarse full run's
    fb = FrameBudget(sim, fr, budget, log=lambda *_: None)
    for _ in range(300):
        fb.after_step(sim.step())
    assert fb.current.remesh == 2.0 and sim.remesh_coarseness == 2.0
    assert sim.base_ms * sim.true_cost[sim.ratios] * sim.level_cost[2.0] <= budget * 1.03
    for _ in range(400):                    # half the load: the finer level fits again
        fb.after_step(sim.step())
    assert fb.current.remesh is True and sim.remesh_coarseness == 1.0
    assert fb.controller.switches <= 6 and 2.0 in sim.levels
    plain = FakeSim(true_costs(), lambda f: 1.0)
    plain.set_remesh = lambda level: pytest.fail("a lattice simulation is never switched")
    fb = FrameBudget(plain, fr, budget, log=lambda *_: None)
    assert fb.current.remesh is False


def test_the_settle_frames_are_costed_at_the_level_the_start_moves_to():
    """A start whose pick is on the coarse level (x2) settles there, in full
    physics: the scale is measured against the coarse level's full-physics
    run, not the finer one's (which would halve it here and pick a run twice
    over the budget after the settle frames)."""
    from dataclasses import replace as dc_replace
    lattice = candidates()
    fine = [dc_replace(c, remesh=True, cost=0.5 * c.cost) for c in lattice]
    coarse = [dc_replace(c, remesh=2.0, cost=0.25 * c.cost, rms_error_mm=c.rms_error_mm + 2.0)
              for c in lattice]
    fr = Front(candidates=lattice + fine + coarse, reference=front().reference)
    sim = LevelSim({1.0: 0.5, 2.0: 0.25}, true_costs(), lambda f: 1.0, noise=0.0)
    cheapest = min(c.cost for c in lattice)
    budget = 0.3 * cheapest * 100.0          # only the coarse level's cheapest fits
    fb = FrameBudget(sim, fr, budget, log=lambda *_: None)
    assert fb.current.remesh == 2.0 and sim.remesh_coarseness == 2.0
    for _ in range(60):
        fb.after_step(sim.step())
        if sim.frame > sim.scene.simulation.settle_frames:
            true_ms = sim.base_ms * sim.true_cost[sim.ratios] * sim.level_cost[sim.remesh_coarseness]
            assert true_ms <= budget, f"frame {sim.frame}: {fb.current.name}"
    assert fb.controller.s == pytest.approx(sim.base_ms, rel=1e-6)
    assert fb.controller.switches == 0


def test_settle_frames_do_not_send_it_to_a_finer_level():
    """Settle frames cheaper than the clip (the garment at rest, its adaptive
    mesh coarser) would have it move to the finer level after them; it stays
    on the level the start chose (or coarser) and leaves a move up to the
    frames in motion: no level switch at the settle."""
    from dataclasses import replace as dc_replace
    lattice = candidates()
    fine = [dc_replace(c, remesh=True, cost=0.5 * c.cost) for c in lattice]
    coarse = [dc_replace(c, remesh=2.0, cost=0.25 * c.cost, rms_error_mm=c.rms_error_mm + 2.0)
              for c in lattice]
    fr = Front(candidates=lattice + fine + coarse, reference=front().reference)
    settle = 20
    sim = LevelSim({1.0: 0.5, 2.0: 0.25}, true_costs(), lambda f: 0.2 if f <= settle else 1.0,
                   noise=0.0)
    cheapest = min(c.cost for c in lattice)
    budget = 0.3 * cheapest * 100.0          # only the coarse level's cheapest fits in motion
    fb = FrameBudget(sim, fr, budget, log=lambda *_: None)
    assert sim.levels == [2.0]
    for _ in range(settle + 1):
        fb.after_step(sim.step())
    assert set(sim.levels) == {2.0} and fb.current.remesh == 2.0, (sim.levels, fb.current.name)


def test_build_ratios_splits_with_a_loose_layer():
    cands = candidates()
    assert build_ratios(cands, (0.35, 0.30, 0.35)) == (0.35, 0.30, 0.35)
    assert build_ratios(cands, (1.0, 0.0, 0.0)) == (0.1, 0.8, 0.1)   # the first that splits
    assert build_ratios(cands, (0.5, 0.5, 0.0))[2] > 0


# ------------------------------------------------------------------ the front file

def test_front_round_trip_and_bench_json(tmp_path):
    f = front()
    again = front_from_json(json.loads(json.dumps(f.to_json())))
    assert [c.key for c in again.candidates] == [c.key for c in f.candidates]
    bench = {"reference": {"ms_per_frame": 80.0, "particles": 100, "substeps": 10,
                           "step_factor": 2},
             "runs": [{"name": "reference", "ratios": [1, 0, 0], "remesh": False,
                       "ms_per_frame": 80.0, "rms_error_mm": 0.0},
                      {"name": "h", "ratios": [0.2, 0.6, 0.2], "remesh": False,
                       "ms_per_frame": 20.0, "rms_error_mm": 5.0},
                      {"name": "broken", "ratios": [0.1, 0.8, 0.1], "error": "unstable"}]}
    f2 = front_from_json(bench)
    assert [c.name for c in f2.candidates] == ["h"] and f2.candidates[0].cost == 0.25
    assert f2.reference["ns_per_particle_substep"] == pytest.approx(80.0 * 1e6 / 1000)


def test_resolve_front_prefers_the_cache_and_measures_when_there_is_none(tmp_path, monkeypatch):
    monkeypatch.setenv("KNITSIM_CACHE", str(tmp_path / "cache"))
    measured = []

    def measure():
        measured.append(1)
        return front()
    f = resolve_front(None, "x64", measure=measure, log=lambda m: None)
    assert measured == [1] and (tmp_path / "cache" / "front-x64.json").exists()
    f2 = resolve_front(None, "x64", measure=measure, log=lambda m: None)
    assert measured == [1] and len(f2.candidates) == len(f.candidates)   # from the cache
    with pytest.raises(FrontError, match="bench --suite accuracy"):
        resolve_front(None, "cuda", measure=None, log=lambda m: None)


@pytest.mark.parametrize("text", ["0", "-3", "abc", "nan", "inf", ""])
def test_parse_budget_ms_refuses(text):
    with pytest.raises(ValueError):
        parse_budget_ms(text)


# ------------------------------------------------------------------ the command line

def _front_file(tmp_path) -> Path:
    p = tmp_path / "front.json"
    p.write_text(json.dumps(front().to_json()))
    return p


@pytest.mark.parametrize("argv, needle", [
    (["export", "--budget-ms", "0"], "--budget-ms"),
    (["export", "--budget-ms", "-5"], "must be a number of milliseconds > 0"),
    (["export", "--budget-ms", "fast"], "expected a number of milliseconds"),
    (["demo", "--budget-ms", "nan"], "--budget-ms"),
    (["export", "--budget-ms", "30", "--ratios", "1,0,0"], "leave out --ratios"),
    (["export", "--budget-ms", "30", "--front", "{tmp}/none.json"], "no such file"),
    (["export", "--budget-ms", "30", "--front", "{tmp}/bad.json"], "--front"),
    (["export", "--front", "{tmp}/front.json"], "applies with --budget-ms only"),
])
def test_bad_budget_input_exits_2_with_one_line(tmp_path, capsys, argv, needle):
    from knit.cli import main
    _front_file(tmp_path)
    (tmp_path / "bad.json").write_text('{"runs": []}')
    out = tmp_path / "x.gif"
    argv = [a.format(tmp=tmp_path) for a in argv] + ["--scene", str(PREVIEW), "--out", str(out)]
    code = main(argv)
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert code == 2, err
    assert len(lines) == 1 and lines[0].startswith("knitsim: error: "), err
    assert needle.format(tmp=tmp_path) in lines[0], lines[0]
    assert not out.exists()


# ------------------------------------------------------------------ one real run

SMALL_SCENE = """# the preview sweater, settled in 4 frames, calibrated over 6
name = "budget-test"
motion = "walk"
[gauge]
wale_spacing = 0.020
course_spacing = 0.0152
thickness = 0.006
yarn_diameter = 0.004
[simulation]
settle_frames = 4
[layers]
calibration_frames = 6
"""


def test_the_summary_of_a_choice_never_measured_says_so():
    """An export shorter than the settle frames ends with no measured frame:
    the summary says so instead of printing nan."""
    from knit.budget import measured_text
    assert "nan" not in measured_text(math.nan, 0) and "not measured" in measured_text(math.nan, 0)
    assert measured_text(12.34, 5) == "measured 12.3 ms/frame (median of its last 5 frames)"


def test_export_with_a_budget_picks_and_records_its_choice(tmp_path):
    scene = tmp_path / "small.toml"
    scene.write_text(SMALL_SCENE)
    env = dict(os.environ, KNITSIM_PROGRESS="0", KNITSIM_CACHE=str(tmp_path / "cache"),
               TI_SKIP_VERSION_CHECK="ON")
    env.pop("DISPLAY", None)
    out = tmp_path / "clip.gif"
    r = subprocess.run([sys.executable, str(ROOT / "main.py"), "export", "--scene", str(scene),
                        "--arch", "cpu", "--frames", "12", "--size", "96x64", "--out", str(out),
                        "--budget-ms", "100000", "--front", str(_front_file(tmp_path))],
                       capture_output=True, text=True, env=env, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    lines = [ln for ln in r.stdout.splitlines() if ln.startswith("budget 100000 ms/frame")]
    # a budget nothing reaches: the least-error candidate, from the start and after settling
    assert "frame 0: ratios 0.50/0.00/0.50, remesh off" in lines[0], r.stdout
    assert "ended on ratios 0.50/0.00/0.50, remesh off, measured" in lines[-1], r.stdout
    assert "0 switch(es)" in lines[-1] and str(tmp_path / "front.json") in lines[-1]
    measured = float(lines[-1].split("measured ")[1].split(" ms")[0])
    assert 0 < measured < 100000
    assert out.exists()


def test_a_budget_on_the_lattice_starts_on_the_adaptive_mesh_when_its_pick_is_remeshed(tmp_path):
    """Without --remesh: where the front's least-error run within the budget is
    a remeshed one, the export moves onto the adaptive mesh before its first
    frame and the controller then chooses among the remeshed runs (levels 1
    and x2 here); where it is the lattice's, it stays (the test above)."""
    from dataclasses import replace as dc_replace
    lattice = candidates()
    fine = [dc_replace(c, name=c.name + ", remeshed", remesh=True, rms_error_mm=c.rms_error_mm - 0.5)
            for c in lattice]
    coarse = [dc_replace(c, name=c.name + ", remeshed x2", remesh=2.0, cost=0.5 * c.cost,
                         rms_error_mm=c.rms_error_mm + 0.5) for c in lattice]
    f = tmp_path / "front.json"
    f.write_text(json.dumps(Front(candidates=lattice + fine + coarse,
                                  reference=front().reference).to_json()))
    scene = tmp_path / "small.toml"
    scene.write_text(SMALL_SCENE)
    env = dict(os.environ, KNITSIM_PROGRESS="0", KNITSIM_CACHE=str(tmp_path / "cache"),
               TI_SKIP_VERSION_CHECK="ON")
    env.pop("DISPLAY", None)
    r = subprocess.run([sys.executable, str(ROOT / "main.py"), "export", "--scene", str(scene),
                        "--arch", "cpu", "--frames", "10", "--size", "96x64",
                        "--out", str(tmp_path / "clip.gif"), "--budget-ms", "100000",
                        "--front", str(f)], capture_output=True, text=True, env=env, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    out = r.stdout + r.stderr
    assert "the front's pick is remeshed; simulating on the adaptive mesh" in out, out
    lines = [ln for ln in r.stdout.splitlines() if ln.startswith("budget 100000 ms/frame")]
    assert "ratios 0.50/0.00/0.50, remesh on" in lines[-1], r.stdout     # the least error
    assert any(ln.startswith("remesh: ") for ln in r.stdout.splitlines())  # it ran remeshed
