"""The frame-budget controller (issue 7 part 7): `--budget-ms B` on demo and export.

Where its numbers come from
    `bench --suite accuracy` measures the speed-accuracy front: every candidate
    setting (layer ratios x remeshing level) stepped in lockstep with the
    reference, its ms per frame and RMS error. The front is kept as *relative*
    cost (a candidate's ms / the reference's ms, one run on one machine), with
    the reference's ns per particle-substep beside it: cost ratios between
    settings carry over to another garment, absolute ms do not. Saved to
    `cache_dir()/front-<arch>.json` by every `bench --suite accuracy`, or read
    from `--front FILE` (a bench.json or such a front file).

The pick (`pick`)
    the least-error candidate whose predicted ms per frame is within the
    budget (ties: the cheaper); none within: the cheapest, with a warning.

Online (`BudgetController`): predicted ms of candidate c = s * k[c]
    k[c]  c's relative cost: the front's until c has run here, then learned
          on its first frames of each visit as measured ms / s (s held over
          from the candidate before: the load cannot have changed in a switch),
          within a factor `trust` of the front's; a bigger surprise is taken
          to be the scene's or the machine's, and moves s instead
    s     ms per unit of relative cost on this scene, pose and machine load
          now: the running candidate's rolling-median ms / its k (at a move
          down, the median of the last few frames: a sudden rise). Before any
          frame, a prior from the front's ns per particle-substep times this
          garment's particles x substeps; the settle frames (full physics for
          every candidate) measure the full-physics candidate and replace it.
    Down (fast): the smoothed ms (a rolling median) runs over B by more than
    `over` -> the pick among the cheaper candidates, after `dwell_down` frames
    on the current one.
    Up (slow): a less wrong candidate predicted within B * (1 - under) at the
    75th percentile of s over the last `up_horizon` frames (a gait's dear
    half counts), after `dwell_up` frames.
    The dead band between B (1 - under) and B (1 + over), the learned k of
    a candidate that ran over (it is not predicted cheap again until the
    scale falls) and the dwell times keep it from oscillating; every switch
    is a re-division (knit.hybrid: `set_ratios`), so they are counted.

Pure Python (no Taichi): `FrameBudget` drives any object with `set_ratios`,
`frame`, `scene.simulation.settle_frames`, `particle_count` and `substeps`.
"""
from __future__ import annotations

import dataclasses
import json
import math
import statistics
import time
from collections import deque
from pathlib import Path

import numpy as np

FRONT_KIND = "knitsim speed-accuracy front"
FRONT_VERSION = 1
REFERENCE_NAME = "reference"      # bench_accuracy's reference run: not a candidate
FULL = (1.0, 0.0, 0.0)
SETTLE = ("settle", "full physics")   # the key the settle frames are measured under


class FrontError(ValueError):
    """A front file that cannot be used; str() is the one-line reason."""


def parse_budget_ms(text: str) -> float:
    """--budget-ms: a finite number of milliseconds > 0 (ValueError otherwise)."""
    try:
        v = float(text)
    except (TypeError, ValueError):
        raise ValueError(f"expected a number of milliseconds per frame, got {text!r}") from None
    if not math.isfinite(v) or v <= 0:
        raise ValueError(f"must be a number of milliseconds > 0, got {text!r}")
    return v


# ================================================================ the front

@dataclasses.dataclass(frozen=True, kw_only=True)
class Candidate:
    """One point of the measured front."""
    name: str
    ratios: tuple                  # tight, floating, loose shares (sum 1)
    remesh: object = False         # False: remeshing off; else its level (coarseness)
    cost: float                    # ms per frame / the reference's ms per frame (same run)
    rms_error_mm: float            # RMS distance to the reference's material points, mm
    ms_per_frame: float = math.nan  # as measured by the bench (its scene and machine)

    @property
    def key(self) -> tuple:
        return (tuple(round(float(r), 6) for r in self.ratios), self.remesh)

    def label(self) -> str:
        ratios = "/".join(f"{r:.2f}" for r in self.ratios)
        remesh = ("remesh off" if self.remesh is False
                  else "remesh on" if self.remesh is True else f"remeshed x{self.remesh:g}")
        return f"ratios {ratios}, {remesh}"


@dataclasses.dataclass(kw_only=True)
class Front:
    candidates: list
    reference: dict                # ms_per_frame, particles, substeps, step_factor, ns_per_particle_substep
    info: dict = dataclasses.field(default_factory=dict)   # scene, clip, arch, quick, measured
    source: str = ""

    def full_physics(self, remesh=False):
        """The full-physics candidate at the automatic step (on the lattice, or
        remeshed at level `remesh`), if measured."""
        return next((c for c in self.candidates if c.key == (FULL, remesh)), None)

    def to_json(self) -> dict:
        return {"kind": FRONT_KIND, "version": FRONT_VERSION, **self.info,
                "reference": self.reference,
                "candidates": [{"name": c.name, "ratios": list(c.ratios), "remesh": c.remesh,
                                "cost": c.cost, "rms_error_mm": c.rms_error_mm,
                                "ms_per_frame": c.ms_per_frame} for c in self.candidates]}


def front_from_bench(result: dict) -> Front:
    """The front of a `bench --suite accuracy` result (bench.json): every run
    but the reference (full physics at twice the step is not a setting the
    controller chooses), cost relative to the reference of the same run."""
    try:
        ref = result["reference"]
        ref_ms = float(ref["ms_per_frame"])
        cands = [Candidate(name=str(r["name"]), ratios=tuple(float(x) for x in r["ratios"]),
                           remesh=level_of(r.get("remesh", False), r.get("remesh_coarseness")),
                           cost=float(r["ms_per_frame"]) / ref_ms,
                           rms_error_mm=float(r["rms_error_mm"]),
                           ms_per_frame=float(r["ms_per_frame"]))
                 for r in result["runs"] if "ms_per_frame" in r and r["name"] != REFERENCE_NAME]
        reference = {"ms_per_frame": ref_ms, "particles": int(ref["particles"]),
                     "substeps": int(ref["substeps"]),
                     "step_factor": float(ref.get("step_factor", 2)),
                     "ns_per_particle_substep": ref_ms * 1e6 / (int(ref["particles"])
                                                                * int(ref["substeps"]))}
    except (KeyError, TypeError, ValueError, ZeroDivisionError) as e:
        raise FrontError(f"not a bench --suite accuracy result ({type(e).__name__}: {e})") from None
    info = {"scene": result.get("scene"), "clip": result.get("clip"), "quick": result.get("quick"),
            "arch": result.get("machine", {}).get("arch"), "loops": ref.get("loops"),
            "measured": result.get("measured") or time.strftime("%Y-%m-%d %H:%M:%S")}
    return _checked(Front(candidates=cands, reference=reference, info=info))


def front_from_json(d: dict) -> Front:
    """A front file (Front.to_json) or a bench.json of the accuracy suite."""
    if not isinstance(d, dict):
        raise FrontError("not a JSON object")
    if d.get("kind") != FRONT_KIND:
        if "runs" in d and "reference" in d:
            return front_from_bench(d)
        raise FrontError("neither a front file nor a bench --suite accuracy bench.json")
    if d.get("version") != FRONT_VERSION:
        raise FrontError(f"front version {d.get('version')!r}, expected {FRONT_VERSION}")
    try:
        cands = [Candidate(name=str(c["name"]), ratios=tuple(float(x) for x in c["ratios"]),
                           remesh=c.get("remesh", False), cost=float(c["cost"]),
                           rms_error_mm=float(c["rms_error_mm"]),
                           ms_per_frame=float(c.get("ms_per_frame", math.nan)))
                 for c in d["candidates"]]
        reference = dict(d["reference"])
        float(reference["ns_per_particle_substep"]), float(reference["step_factor"])
    except (KeyError, TypeError, ValueError) as e:
        raise FrontError(f"malformed front ({type(e).__name__}: {e})") from None
    info = {k: v for k, v in d.items() if k not in ("kind", "version", "reference", "candidates")}
    return _checked(Front(candidates=cands, reference=reference, info=info))


def _checked(front: Front) -> Front:
    if not front.candidates:
        raise FrontError("holds no measured candidate")
    seen = set()                       # one candidate per setting (the first measured)
    front.candidates = [c for c in front.candidates if not (c.key in seen or seen.add(c.key))]
    from knit.config import ratios_problem     # what set_ratios will accept
    for c in front.candidates:
        problem = ratios_problem(list(c.ratios))
        if problem:
            raise FrontError(f"candidate {c.name!r}: ratios {problem}")
        if not (math.isfinite(c.cost) and c.cost > 0 and math.isfinite(c.rms_error_mm)
                and c.rms_error_mm >= 0):
            raise FrontError(f"candidate {c.name!r}: cost and error must be finite, cost > 0")
    ns = float(front.reference.get("ns_per_particle_substep", math.nan))
    if not (math.isfinite(ns) and ns > 0):
        raise FrontError("reference: ns_per_particle_substep must be > 0")
    return front


def load_front(path) -> Front:
    path = Path(path)
    try:
        d = json.loads(path.read_text())
    except FileNotFoundError:
        raise FrontError(f"{path}: no such file") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise FrontError(f"{path}: cannot read it as JSON ({e})") from None
    try:
        front = front_from_json(d)
    except FrontError as e:
        raise FrontError(f"{path}: {e}") from None
    front.source = str(path)
    return front


def cached_front_path(arch: str) -> Path:
    """Per compute device: relative costs on a GPU are not those on a CPU."""
    from knit.layers import cache_dir
    return cache_dir() / f"front-{arch}.json"


def save_front(front: Front, path: Path) -> Path | None:
    """Written atomically; a cache that cannot be written is skipped (None)."""
    from knit.export import atomic_write
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        atomic_write(path, lambda p: p.write_text(json.dumps(front.to_json(), indent=2)))
    except OSError:
        return None
    return path


def resolve_front(path, arch: str, *, measure=None, log=print) -> Front:
    """--front FILE, else the cached front of this device, else `measure()`
    (a quick front, saved to the cache), else FrontError."""
    if path:
        return load_front(path)
    cached = cached_front_path(arch)
    if cached.exists():
        try:
            return load_front(cached)
        except FrontError as e:
            log(f"knitsim: budget: ignoring the cached front ({e})")
    if measure is None:
        raise FrontError(f"no measured front in {cached}; run `python main.py bench --suite "
                         f"accuracy --quick` first, or pass --front bench.json")
    log(f"knitsim: budget: no measured speed-accuracy front in {cached.parent}; measuring a "
        f"quick one (the lockstep runs of `bench --suite accuracy --quick`, once per device)")
    front = measure()
    saved = save_front(front, cached)
    front.source = str(saved) if saved else "measured now (cache not writable)"
    return front


def level_of(remesh, coarseness=1.0):
    """A candidate's remeshing level from a run's record: False on the loop
    lattice; True on the adaptive mesh at coarseness 1; else the coarseness."""
    if not remesh:
        return False
    c = float(coarseness if coarseness is not None else 1.0)
    return True if c == 1.0 else c


def level_coarseness(level) -> float:
    """A level (level_of) as a number to order by: 0 the loop lattice (False),
    1 the adaptive mesh (True), else its coarseness."""
    return 0.0 if level is False else 1.0 if level is True else float(level)


def remesh_level(sim):
    """The remeshing level a simulation runs at (level_of): False on the loop
    lattice, True or its coarseness on an adaptive mesh (`sim.mesh`,
    `sim.remesh_coarseness`, knit.sim.KnitSim)."""
    if getattr(sim, "mesh", None) is None:
        return False
    return level_of(True, getattr(sim, "remesh_coarseness", 1.0))


def applicable(candidates, sim) -> list:
    """The candidates this simulation can run: those measured on the mesh it
    runs on. On the loop lattice, the lattice's. On an adaptive mesh, the
    remeshed runs: at every level measured where the simulation can switch
    its remeshing level (a `set_remesh` method, knit.sim.KnitSim), else at
    its own. The mesh itself (lattice or adaptive) is chosen at start-up
    (--remesh): nothing carries a remeshed garment back to the lattice. A
    front without remeshed runs gives a remeshed simulation the lattice's,
    their relative costs rescaled online."""
    level = remesh_level(sim)
    if level is False:
        same = [c for c in candidates if c.remesh is False]
    elif hasattr(sim, "set_remesh"):
        same = [c for c in candidates if c.remesh is not False]
    else:
        same = [c for c in candidates if c.remesh == level]
    return same or [dataclasses.replace(c, remesh=level, name=f"{c.name} (lattice's cost)")
                    for c in candidates if c.remesh is False]


def wants_adaptive_mesh(front: Front, sim, budget_ms: float) -> bool:
    """Whether a simulation on the loop lattice should move onto the adaptive
    mesh before the controller starts: the pick among every candidate of the
    front (the lattice's and the remeshed ones, at the prior scale of
    prior_scale_ms) is a remeshed run."""
    if remesh_level(sim) is not False or not any(c.remesh is not False
                                                  for c in front.candidates):
        return False
    s = prior_scale_ms(front, sim)
    best, _ = pick(front.candidates, lambda c: s * c.cost, budget_ms)
    return best.remesh is not False


def build_ratios(candidates, default) -> tuple:
    """Ratios to build the simulation with: ones that split into layers (so the
    calibration is there for any later division) with a loose layer when any
    candidate has one (its self-collision sets the substeps, knit.sim)."""
    def ok(r):
        return sum(x > 0 for x in r) > 1 and (r[2] > 0 or not any(c.ratios[2] > 0 for c in candidates))
    for r in [tuple(default)] + [tuple(c.ratios) for c in candidates]:
        if ok(r):
            return r
    return (0.35, 0.30, 0.35)


# ================================================================ the pick

def pick(candidates, predicted_ms, budget_ms: float):
    """(candidate, within): the least-error candidate whose predicted ms is
    within budget_ms, ties to the cheaper; none within: the cheapest (ties to
    the less wrong) and within False. `predicted_ms(c)` -> ms."""
    cands = list(candidates)
    if not cands:
        raise ValueError("no candidates")
    scored = [(float(predicted_ms(c)), c) for c in cands]
    within = [(p, c) for p, c in scored if p <= budget_ms]
    if within:
        return min(within, key=lambda pc: (pc[1].rms_error_mm, pc[0]))[1], True
    return min(scored, key=lambda pc: (pc[0], pc[1].rms_error_mm))[1], False


def bench_picks(front: Front, budgets=None) -> list:
    """The pick for a few budgets on the bench's own run (predicted ms = cost x
    the reference's ms: the measured ms): between each pair of neighbours on
    the front, above the dearest and below the cheapest. For bench.json's
    "budget" and the marks on speed_accuracy.png."""
    ref_ms = float(front.reference["ms_per_frame"])
    pred = lambda c: c.cost * ref_ms
    if budgets is None:
        budgets = default_budgets(front)
    out = []
    for b in budgets:
        c, within = pick(front.candidates, pred, b)
        out.append({"budget_ms": float(b), "name": c.name, "ratios": list(c.ratios),
                    "remesh": c.remesh, "predicted_ms": pred(c), "rms_error_mm": c.rms_error_mm,
                    "within_budget": within})
    return out


def default_budgets(front: Front, most: int = 5) -> list:
    ref_ms = float(front.reference["ms_per_frame"])
    ms = sorted(c.cost * ref_ms for c in pareto(front.candidates))
    mids = [math.sqrt(a * b) for a, b in zip(ms, ms[1:]) if b > 1.02 * a]
    if len(mids) > most - 2:       # keep an even spread of them
        step = (len(mids) - 1) / max(most - 3, 1)
        mids = [mids[round(i * step)] for i in range(most - 2)]
    return sorted({_round2(b) for b in [0.8 * ms[0], *mids, 1.25 * ms[-1]]})


def pareto(candidates) -> list:
    """Candidates no other is at most as dear and as wrong as (and better in one)."""
    cs = list(candidates)
    return [c for c in cs if not any(o.cost <= c.cost and o.rms_error_mm <= c.rms_error_mm
                                     and (o.cost < c.cost or o.rms_error_mm < c.rms_error_mm)
                                     for o in cs)]


def _round2(x: float) -> float:
    """Two significant figures."""
    if x <= 0:
        return x
    return float(f"{x:.2g}")


# ================================================================ online

@dataclasses.dataclass(kw_only=True)
class Tuning:
    """The controller's constants (frames at the scene's fps)."""
    window: int = 15         # frames in the rolling median of the measured ms (robust to
                             # the odd slow frame: a re-division, a compile, the machine)
    warmup: int = 2          # frames after a switch left out (re-division, first compile)
    min_samples: int = 5     # measured frames before the median is used
    learn: int = 30          # measured frames a visit learns its candidate's k from
    trust: float = 1.25      # a candidate's k may leave the front's by this factor; a
                             # bigger surprise is the scene or the machine: it goes to s
    recent: int = 5          # frames of the level "now" that rescale s at a move down
                             # (the window's median lags a sudden change by half its length)
    jump: float = 0.08       # ... when it differs from the window's median by more than this
    over: float = 0.03       # the median over budget by more than this share: move down
    under: float = 0.10      # move up only to a candidate predicted this far under budget
    dwell_down: int = 17     # frames on a candidate before a move down (warmup + window)
    dwell_up: int = 60       # ... before a move up: down fast, up slowly
    up_horizon: int = 60     # frames of scale history; a move up must fit its 75th percentile


class BudgetController:
    """Chooses among `candidates` to meet `budget_ms`, from measured frames.
    `observe(ms)` per frame returns the candidate to switch to, or None."""

    def __init__(self, candidates, budget_ms: float, *, scale_ms: float,
                 tuning: Tuning | None = None):
        self.candidates = list(candidates)
        if not self.candidates:
            raise ValueError("no candidates")
        self.budget_ms = float(budget_ms)
        self.t = tuning or Tuning()
        self.k = {c.key: c.cost for c in self.candidates}
        self.k_front = dict(self.k)
        self.measured = set()              # keys whose k was measured here
        self.s = float(scale_ms)           # ms per unit of relative cost
        self.s_measured = False            # s still the prior
        self.s_hist = deque(maxlen=self.t.up_horizon)
        self.current, self.within = pick(self.candidates, self.predict, self.budget_ms)
        self.switches = 0
        self.reason = "start: predicted from the front"
        self.unreachable = not self.within     # the cheapest is over budget
        self.last_ms = math.nan                # the rolling median now
        self._visit(self.current.key)

    def set_settle_cost(self, cost: float):
        """The relative cost the settle frames (full physics) are measured
        against; without it the settle frames teach the controller nothing."""
        self.k[SETTLE] = self.k_front[SETTLE] = float(cost)

    # ---- predictions
    def predict(self, c) -> float:
        return self.s * self.k[c.key]

    def predicted_ms(self) -> float:
        return self.predict(self.current)

    # ---- per frame
    def _visit(self, key):
        self.measuring = key
        self.frames = 0                    # frames observed in this visit
        self.window = deque(maxlen=self.t.window)
        self.recent = deque(maxlen=self.t.recent)
        self.learned = []                  # this visit's samples while it learns k
        self.learning = self.s_measured    # first candidate ever: k from the front
        self.s_held = self.s               # the scale when the visit began

    def restart(self):
        """The simulation was reset: measure afresh (k and s are kept)."""
        self._visit(self.measuring)

    def observe(self, ms: float, *, settling: bool = False):
        """One frame's measured ms of the simulation. `settling`: the frame ran
        full physics whatever the choice (the settle frames)."""
        key = SETTLE if settling and SETTLE in self.k else self.current.key
        if settling and key != SETTLE:
            return None                     # nothing to learn without a full-physics cost
        if key != self.measuring:
            self._visit(key)
        self.frames += 1
        if self.frames <= self.t.warmup or not (math.isfinite(ms) and ms > 0):
            return None
        self.window.append(float(ms))
        self.recent.append(float(ms))
        if len(self.window) < self.t.min_samples:
            return None
        m = statistics.median(self.window)
        self.last_ms = m
        if self.learning:                  # against the scale of the candidate before
            self.learned.append(float(ms))
            r = statistics.median(self.learned) / (self.s_held * self.k_front[key])
            own = min(max(r, 1.0 / self.t.trust), self.t.trust)
            self.k[key] = self.k_front[key] * own
            self.s = self.s_held * r / own
            if len(self.learned) >= self.t.learn:
                self.learning = False
                self.measured.add(key)
                self._fix_gauge()
        else:
            self.s = m / self.k[key]
            self.s_measured = True
            self.measured.add(key)
        self.s_hist.append(self.s)
        if settling:
            return None
        return self._decide(m)

    def _fix_gauge(self):
        """Only the products s k are measured: a chain of learned k drifts by its
        noise, s the other way, and the candidates not run yet (still at the
        front's k) would be mispredicted by that drift. Rescale so the measured
        k deviate from the front's by a factor of 1 on (geometric) average:
        the products stay, and an unmeasured candidate is predicted to deviate
        as the measured ones do."""
        logs = [math.log(self.k[c] / self.k_front[c]) for c in self.measured]
        g = math.exp(sum(logs) / len(logs))
        for c in self.measured:
            self.k[c] /= g
        self.s *= g
        self.s_hist = deque((x * g for x in self.s_hist), maxlen=self.t.up_horizon)
        self.s_held *= g

    def settled(self):
        """The settle frames are over: the pick with the measured scale (no
        dwell), on the current remeshing level or a coarser one. The settle
        frames ran on the garment at rest, whose adaptive mesh the velocity
        term leaves coarser than in motion, so they flatter the finer levels
        (the default sweater: 0/1/0 on level 1 predicted 24 ms from them,
        measured 46, and back 17 frames later, an in-line remesh each way);
        a finer level is left to the slow move up, measured in motion."""
        level = level_coarseness(self.current.remesh)
        allowed = [c for c in self.candidates if level_coarseness(c.remesh) >= level]
        best, within = pick(allowed, self.predict, self.budget_ms)
        self.unreachable = not within
        return self._switch(best, "settled: the scale measured on the settle frames")

    def _decide(self, m: float):
        t, b = self.t, self.budget_ms
        now = statistics.median(self.recent)
        if m > b * (1 + t.over) and now > b and self.frames >= t.dwell_down:
            # (the last few frames over budget too: not a burst of slow frames
            # that is over.) After a sudden rise, the scale at the level of the
            # last few frames: the next candidate's cost is learned against it,
            # and the lagging median would overrate it
            jump = now / m
            if jump > 1 + t.jump:
                self.s *= jump
                self.s_held *= jump
            # cheaper by the relative costs (the level m may be a noisy peak)
            k_now = self.k[self.current.key]
            cheaper = [c for c in self.candidates if self.k[c.key] < k_now]
            best, within = pick(cheaper, self.predict, b) if cheaper else (None, False)
            self.unreachable = not within
            # none within budget: the cheapest, if it is clearly cheaper (a
            # cost a few % under the current one's is noise, not a saving)
            if best is not None and (within or self.k[best.key] < k_now * (1 - t.under)):
                return self._switch(best, f"over budget ({m:.1f} ms)")
            return None
        if self.frames >= t.dwell_up and not self.learning and self.s_hist:
            s_up = float(np.percentile(self.s_hist, 75))
            better = [c for c in self.candidates
                      if c.rms_error_mm < self.current.rms_error_mm
                      and s_up * self.k[c.key] <= b * (1 - t.under)]
            if better:
                return self._switch(min(better, key=lambda c: (c.rms_error_mm, self.k[c.key])),
                                    f"under budget ({m:.1f} ms)")
        return None

    def _switch(self, c, reason: str):
        if c.key == self.current.key:
            return None
        self.current, self.reason = c, reason
        self.switches += 1
        self._visit(c.key)
        return c


# ================================================================ on a simulation

def prior_scale_ms(front: Front, sim) -> float:
    """ms per unit of relative cost before any frame: the reference's cost
    per particle-substep times this garment's particles and the reference's
    substeps (step_factor x this one's)."""
    r = front.reference
    # relative costs are against the reference on the loop lattice, remeshed runs too:
    # a remeshed simulation's lattice has 2 particles per garment vertex
    garment = getattr(sim, "garment", None)
    particles = (2 * garment.vertex_count if remesh_level(sim) and garment is not None
                 else sim.particle_count)
    return (float(r["ns_per_particle_substep"]) * 1e-6 * particles * sim.substeps
            * float(r["step_factor"]))


def measured_text(ms: float, frames: int) -> str:
    """The summary's words for the current choice's measured median (FrameBudget.measured_ms)."""
    if frames == 0:
        return "not measured (no frame after the settle frames and the choice's first)"
    return f"measured {ms:.1f} ms/frame (median of its last {frames} frames)"


class FrameBudget:
    """The controller on a live simulation: `after_step(ms)` per frame (the
    wall time of `sim.step()`), its choices applied with `sim.set_ratios`
    and, on an adaptive mesh, `sim.set_remesh` (the remeshing level);
    `events` is the record."""

    def __init__(self, sim, front: Front, budget_ms: float, *, tuning: Tuning | None = None,
                 log=print):
        self.sim, self.front, self.log = sim, front, log
        cands = applicable(front.candidates, sim)
        self.controller = BudgetController(cands, budget_ms, scale_ms=prior_scale_ms(front, sim),
                                           tuning=tuning)
        # the settle frames run full physics at the level the start's pick
        # moves the garment to (below): that level's full-physics cost
        fulls = [c for c in cands if c.key[0] == FULL]
        level = self.controller.current.remesh
        full = (next((c for c in fulls if c.remesh == level), None)
                or (fulls[0] if fulls else front.full_physics()))
        if full is not None:
            self.controller.set_settle_cost(full.cost)
        self.events = []
        self.switch_ms = []                # wall time of each re-division, ms
        self.frame_ms = []                 # (frame, ms) of every step seen
        self._last_frame = sim.frame
        # a level to switch to only where the simulation can switch its remeshing level
        self._remesh_levels = (hasattr(sim, "set_remesh") and remesh_level(sim) is not False
                               and len({c.remesh for c in cands}) > 1)
        self._apply(self.controller.current, self.controller.reason)
        if self.controller.unreachable and not sim.scene.simulation.settle_frames:
            self._warn()                   # else after the settle frames have measured it

    @property
    def budget_ms(self) -> float:
        return self.controller.budget_ms

    @property
    def current(self) -> Candidate:
        return self.controller.current

    def after_step(self, ms: float):
        sim, c = self.sim, self.controller
        settle = sim.scene.simulation.settle_frames
        if sim.frame < self._last_frame:
            c.restart()
        self._last_frame = sim.frame
        self.frame_ms.append((int(sim.frame), float(ms)))
        was_unreachable = c.unreachable and sim.frame > settle
        choice = c.observe(ms, settling=sim.frame <= settle)
        if sim.frame == settle:
            choice = c.settled()
        if choice is not None:
            self._apply(choice, c.reason)
        if c.unreachable and not was_unreachable and sim.frame >= settle:
            self._warn()

    def _apply(self, cand: Candidate, reason: str):
        t0 = time.perf_counter()
        self.sim.set_ratios(cand.ratios)
        if self._remesh_levels:
            self.sim.set_remesh(cand.remesh)
        ms = (time.perf_counter() - t0) * 1e3
        if self.events:
            self.switch_ms.append(ms)
        c = self.controller
        self.events.append({"frame": int(self.sim.frame), "name": cand.name,
                            "ratios": list(cand.ratios), "remesh": cand.remesh,
                            "cost": cand.cost, "predicted_ms": c.predict(cand),
                            "measured_ms": c.last_ms, "rms_error_mm": cand.rms_error_mm,
                            "reason": reason, "switch_ms": ms})
        self.log(self.describe(self.events[-1]))

    def _warn(self):
        c = self.controller
        self.log(f"knitsim: warning: --budget-ms {c.budget_ms:g}: below the cheapest candidate "
                 f"({c.current.label()}, predicted {c.predicted_ms():.1f} ms/frame); running it")

    def describe(self, e: dict) -> str:
        m = e["measured_ms"]
        measured = f", measured {m:.1f}" if math.isfinite(m) else ""
        cand = Candidate(name=e["name"], ratios=tuple(e["ratios"]), remesh=e["remesh"],
                         cost=e["cost"], rms_error_mm=e["rms_error_mm"])
        return (f"budget {self.budget_ms:g} ms/frame, frame {e['frame']}: {cand.label()} "
                f"(predicted {e['predicted_ms']:.1f} ms{measured}; RMS {e['rms_error_mm']:.2f} mm "
                f"on the front) - {e['reason']}")

    def measured_ms(self) -> tuple:
        """(median ms, frames) of the current choice: the frames since it was
        applied (after the settle frames, the first one left out), nan if none."""
        start = max(self.events[-1]["frame"], self.sim.scene.simulation.settle_frames) + 1
        ms = [m for f, m in self.frame_ms if f > start]
        return (statistics.median(ms) if ms else math.nan), len(ms)

    def summary(self) -> str:
        c = self.controller
        return (f"budget {self.budget_ms:g} ms/frame: ended on {c.current.label()}, "
                f"{measured_text(*self.measured_ms())}, "
                f"predicted {c.predicted_ms():.1f}; "
                f"{c.switches} switch(es)"
                + (f", re-division {max(self.switch_ms):.0f} ms at most" if self.switch_ms else "")
                + f"; front: {self.front.source or 'given'}")

    def panel_lines(self) -> list:
        """The demo panel's readout."""
        c = self.controller
        m = c.last_ms
        lines = [f"budget {self.budget_ms:g} ms: {'/'.join(f'{r:.2f}' for r in c.current.ratios)}"
                 + ("" if c.current.remesh is False else (" remeshed" if c.current.remesh is True else f" remeshed x{c.current.remesh:g}")),
                 f"  {m:.0f} ms (pred {c.predicted_ms():.0f}), {c.switches} switch"
                 + ("" if c.switches == 1 else "es")
                 if math.isfinite(m) else f"  predicted {c.predicted_ms():.0f} ms"]
        if c.unreachable:
            lines.append("  cheapest setting is over budget")
        return lines


# ================================================================ a quick front, measured now

def measure_quick_front(arch: str) -> Front:
    """The lockstep runs of `bench --suite accuracy --quick` (the preview
    garment, settle + 15 frames; no scaling, peers or render): about a minute."""
    from knit import bench_accuracy as ba
    from knit.config import load_scene
    from knit.motion import load_clip
    root = Path(__file__).resolve().parent.parent
    scene = load_scene(str(root / "assets" / "scenes" / "preview.toml"))
    clip = load_clip(scene.motion)
    plan = ba.make_plan(scene, clip, True)
    scene = ba.quick_scene(scene, plan)             # as bench_accuracy.run does for --quick
    reference, runs, live = ba.run_variants(scene, clip, plan)
    del live
    return front_from_bench({"reference": reference, "runs": runs, "scene": scene.name,
                             "clip": ba.clip_name(clip, scene), "quick": True,
                             "machine": {"arch": arch}})
