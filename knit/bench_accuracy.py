"""`bench --suite accuracy`: speed against accuracy (issue 7).

    reference  full physics (ratios 1,0,0) on the uniform loop lattice at
               REF_STEP_FACTOR times the automatic substeps, on the same clip
    variants   the paper's stratification ratios and full physics at the
               automatic step, each on the reference's mesh (vertex to vertex)
               and on the adaptive mesh (`remesh: true`: knit.adaptive,
               remeshed after the calibration and on the scene's schedule;
               compared at the lattice's vertices, each located in the
               current adaptive mesh by its material coordinates)

All simulations are built first, then stepped in lockstep, frame by frame
(reference, then each variant, in turn), so every one of them sees the same
machine load at the same moment: on a shared machine single times wander,
times measured side by side hold. ms per frame is the median over the
timed frames (after the settle frames, which include the JIT compile);
speedup is the reference's median over the variant's, both from this run.

Accuracy, every frame, against the reference's frame:
  error        distance of each vertex's inner particle (its material point)
               to the reference's, mm: RMS over vertices and frames, and max
  penetration  share of vertices whose inner particle is more than 1 mm inside
               the body (the avatar's signed distance), mean over frames, %
  wrinkles     Pearson correlation over vertices of the detail complexity
               (knit.layers.detail_complexity: the normal part of the
               umbrella Laplacian, ~|H| h^2) with the reference's, mean over frames

A remeshed run's stage_ms["remesh"] is the MEAN over the timed frames of
the remeshes between frames (a median would be zero: one frame in K
remeshes), and its ms_per_frame the median of its frames without their
remesh plus that mean (on the lattice, the plain median); the remeshes'
share of the frame time is remesh_share (knit.sim.StageTimes).

Scaling: the gauge (wale and course spacing, scaled together) varied so the
loop count spans a range; full physics and the default hybrid, ms per frame
only, and the log-log slope of ms per frame against loops.
"""
from __future__ import annotations

import dataclasses
import json
import math
import os
import time
from pathlib import Path

import numpy as np

REF_STEP_FACTOR = 2             # the reference's substeps over the automatic ones
QUICK_SETTLE = 14               # --quick: settle frames at most (the preview's are 20)
INSIDE_MM = 1.0                 # a vertex deeper than this inside the body counts as penetrating
VARIANTS = (                    # (name, ratios tight/floating/loose)
    ("hybrid 0.35/0.30/0.35", (0.35, 0.30, 0.35)),
    ("hybrid 0.2/0.6/0.2", (0.2, 0.6, 0.2)),
    ("hybrid 0.1/0.8/0.1", (0.1, 0.8, 0.1)),
    ("hybrid 0.5/0/0.5", (0.5, 0.0, 0.5)),
    ("floating only 0/1/0", (0.0, 1.0, 0.0)),
    ("full, automatic step", (1.0, 0.0, 0.0)),
)
DEFAULT_HYBRID, FLOATING_ONLY, FULL_AUTO = VARIANTS[0][0], VARIANTS[4][0], VARIANTS[5][0]
REFERENCE = "reference"
REMESHED = ", remeshed"          # the name suffix of a variant's run on the adaptive mesh
COARSE = 2.0                     # the coarser remeshing level also measured (RemeshParams.coarseness)
COARSE_VARIANTS = (DEFAULT_HYBRID, FLOATING_ONLY, FULL_AUTO)   # ... for these variants
                                                      # (0/1/0: the budget's cheapest pick)


@dataclasses.dataclass(kw_only=True)
class Plan:
    """What one run measures."""
    clip_frames: int              # frames after the settle frames (timed and compared)
    scaling_loops: tuple          # target loop counts of the extra lattice resolutions
    scaling_frames: int           # timed frames per resolution (after 2 warm-up frames)
    scaling_calibration: int      # hybrid calibration frames at a scaling resolution
    yarn_repeats: int             # yarn-geometry updates per timed batch
    peer_pairs: int               # core/peer pairs (knit.bench.measure_pairs)
    quick: bool
    variants: tuple = tuple(name for name, _ in VARIANTS)   # run on the lattice and remeshed
    coarse_variants: tuple = COARSE_VARIANTS   # the variants also remeshed at COARSE
    render_frames: int = 10       # pictures timed by time_render


def make_plan(scene, clip, quick: bool) -> Plan:
    if quick:
        # every simulation compiles its own kernels (Taichi instantiates them per
        # field): on a cold cache a simulation's build and first frame are ~15 s
        # on 2 cores, so --quick runs the three the budget picks among most
        # (the default hybrid, the cheapest 0/1/0, full physics): 9 simulations, not 15
        return Plan(clip_frames=15, scaling_loops=(900,), scaling_frames=2,
                    scaling_calibration=4, yarn_repeats=5, peer_pairs=6, quick=True,
                    variants=(DEFAULT_HYBRID, FLOATING_ONLY, FULL_AUTO),
                    coarse_variants=(FLOATING_ONLY, FULL_AUTO),
                    render_frames=3)
    one_clip = int(math.ceil(clip.duration * scene.simulation.fps))
    return Plan(clip_frames=one_clip, scaling_loops=(5000, 10000, 40000, 80000),
                scaling_frames=5, scaling_calibration=8, yarn_repeats=20, peer_pairs=24,
                quick=False)


# ---------------------------------------------------------------- measures (pure functions)

def pearson(a: np.ndarray, b: np.ndarray) -> float:
    """Correlation of two (n,) arrays; nan where either is constant."""
    a = np.asarray(a, np.float64) - np.mean(a)
    b = np.asarray(b, np.float64) - np.mean(b)
    den = math.sqrt(float(a @ a) * float(b @ b))
    return float(a @ b) / den if den > 0 else float("nan")


def pareto_front(ms: list, err: list) -> list:
    """Indices of the points no other point dominates (at most as slow and at
    most as wrong, and better in one), both minimised; sorted by ms."""
    pts = list(zip(ms, err))
    front = [i for i, (t, e) in enumerate(pts)
             if not any(t2 <= t and e2 <= e and (t2 < t or e2 < e) for t2, e2 in pts)]
    return sorted(front, key=lambda i: pts[i][0])


def loglog_slope(x, y) -> float:
    """Least-squares slope of log y against log x (cost ~ x^slope)."""
    return float(np.polyfit(np.log(np.asarray(x, float)), np.log(np.asarray(y, float)), 1)[0])


def scaled_gauge(scene, loops_now: int, loops_target: int):
    """The scene with wale and course spacing scaled by one factor so the
    lattice holds about loops_target loops (loops ~ 1/(w c)); the yarn
    diameter shrinks with them where it would no longer fit."""
    s = math.sqrt(loops_now / loops_target)
    g = scene.gauge
    w, c = g.wale_spacing * s, g.course_spacing * s
    gauge = dataclasses.replace(g, wale_spacing=w, course_spacing=c,
                                yarn_diameter=min(g.yarn_diameter, 0.9 * min(w, c)))
    return dataclasses.replace(scene, gauge=gauge)


class Accuracy:
    """Running error of one simulation against the reference, frame by frame."""

    def __init__(self):
        self.sq_sum, self.count, self.max_mm = 0.0, 0, 0.0
        self.penetration, self.wrinkle = [], []

    def add(self, ref: dict, state: dict):
        d_mm = np.linalg.norm(state["x"] - ref["x"], axis=1) * 1e3
        self.sq_sum += float(d_mm @ d_mm)
        self.count += len(d_mm)
        self.max_mm = max(self.max_mm, float(d_mm.max(initial=0.0)))
        self.penetration.append(state["inside"])
        r = pearson(state["detail"], ref["detail"])
        if math.isfinite(r):
            self.wrinkle.append(r)

    def result(self) -> dict:
        return {"rms_error_mm": math.sqrt(self.sq_sum / max(self.count, 1)),
                "max_error_mm": self.max_mm,
                "penetration_pct": 100.0 * float(np.mean(self.penetration)) if self.penetration else 0.0,
                "wrinkle_corr": float(np.mean(self.wrinkle)) if self.wrinkle else float("nan")}


def lattice_points(sim) -> tuple[np.ndarray, np.ndarray]:
    """(inner, outer) (V,3) m at the loop lattice's vertices: the particles
    themselves, or on an adaptive mesh each lattice vertex located in its
    current mesh by its material coordinates (barycentric in its face; the
    located faces are kept until the next remesh)."""
    x = sim.model.positions().astype(np.float64)
    V = sim.vertex_count
    if sim.mesh is None:
        return x[:V], x[V:2 * V]
    from knit.adaptive import embed, embedded_positions
    cache = getattr(sim, "_bench_lattice_embedding", None)
    if cache is None or cache[0] is not sim.mesh:
        Vl = sim.garment.vertex_count
        chart, u = np.zeros(Vl, np.int64), np.zeros((Vl, 2))
        for ci, c in reversed(list(enumerate(sim.remesher.uniform.charts))):
            chart[c.vertex], u[c.vertex] = ci, c.u        # a seam vertex: any of its copies
        cache = sim._bench_lattice_embedding = (sim.mesh, embed(sim.mesh, x[:V], chart, u))
    emb = cache[1]
    return embedded_positions(sim.mesh, x[:V], emb), embedded_positions(sim.mesh, x[V:2 * V], emb)


_SDF_FIELDS = {}                  # (points, P) -> Taichi fields of body_distance


def body_distance(sim, points: np.ndarray) -> np.ndarray:
    """(N,) m, the signed distance of points (N,3) m to the body proxy in the
    simulation's current pose (Avatar.sdf's union of round cones, in the
    Taichi kernel: numpy's took 0.9 ms per round cone for the preview's 3,257
    points, 8 s of the quick suite). The fields are shared by every
    simulation of one lattice, so the kernel compiles once."""
    from ti_kernels.body_sdf import eval_sdf, proxy_fields, upload_proxy
    import taichi as ti
    a, b, ra, rb = sim.avatar.proxy_world(sim.pose, sim.root)
    key = (len(points), len(ra))
    if key not in _SDF_FIELDS:
        _SDF_FIELDS[key] = (ti.Vector.field(3, ti.f32, shape=len(points)),
                            ti.field(ti.f32, shape=len(points)),
                            ti.Vector.field(3, ti.f32, shape=len(points)), proxy_fields(len(ra)))
    pts, out_d, out_n, prox = _SDF_FIELDS[key]
    n_caps = upload_proxy(prox, a, b, ra, rb)
    pts.from_numpy(np.asarray(points, np.float32))
    eval_sdf(pts, len(points), *prox, n_caps, out_d, out_n)
    return out_d.to_numpy().astype(np.float64)


def frame_state(sim, offset, nbr) -> dict:
    """Material points (inner particles, (V,3) m, V the lattice's), detail
    complexity (V,) m and the share of vertices more than INSIDE_MM inside
    the body, of this frame."""
    from knit.layers import detail_complexity
    inner, outer = lattice_points(sim)
    d = body_distance(sim, inner)
    return {"x": inner, "detail": detail_complexity(inner, outer - inner, offset, nbr),
            "inside": float(np.mean(d < -INSIDE_MM * 1e-3))}


# ---------------------------------------------------------------- the lockstep run

def _quiet() -> bool:
    return os.environ.get("KNITSIM_PROGRESS") == "0"


def _mesh_record(sim) -> dict:
    """remesh: on the adaptive mesh or not; remesh_coarseness: its level."""
    if sim.mesh is None:
        return {"remesh": False}
    return {"remesh": True, "remesh_coarseness": float(sim.remesh_coarseness)}


def _record(name, sim, ratios, times_s, stage_ms, acc: Accuracy, substeps) -> dict:
    physical = int(sim.layers.n_phys) if sim.layers.active else int(sim.particle_count)
    t = sim.times
    remesh = {"remeshes": int(t.remeshes), "remesh_ms_per_frame": t.remesh / max(t.frames, 1),
              "remesh_share": float(t.remesh_share()),
              "startup_remesh_ms": float(sim.remesh_ms)} if sim.mesh is not None else {}
    return {"name": name, "ratios": [float(r) for r in ratios], **_mesh_record(sim),
            "vertices": int(sim.vertex_count), **remesh,
            "loops": int(sim.garment.loop_count), "particles": physical,
            "particles_total": int(sim.particle_count), "substeps": int(substeps),
            "layers": sim.layers.counts(),
            "ms_per_frame": float(np.median(times_s) * 1e3) + stage_ms["remesh"],
            "ms_per_frame_mean": float(np.mean(times_s) * 1e3) + stage_ms["remesh"],
            "stage_ms": stage_ms, **acc.result()}


def run_variants(scene, clip, plan: Plan) -> tuple[dict, list, dict]:
    """(reference record, run records with the reference first, the full-auto sim
    and a yarn geometry for later stages)."""
    from tqdm import tqdm
    from knit.layers import vertex_adjacency
    from knit.guard import SimulationError
    from knit.sim import KnitSim, StageTimes
    from knit.render import focal_px
    from knit.yarn import time_update
    STAGES = StageTimes.STAGES                     # the columns of _stage_totals
    variants = [(name, ratios) for name, ratios in VARIANTS if name in plan.variants]
    builds = tqdm(total=2 * len(variants) + len(plan.coarse_variants) + 1, unit="sim",
                  desc="bench accuracy (build + calibrate)", disable=_quiet())
    sims = []
    for name, ratios in variants:
        sims.append((name, ratios, KnitSim(scene, clip, ratios=ratios)))
        builds.update()
    full_auto = next(sim for name, _, sim in sims if name == FULL_AUTO)
    for name, ratios in variants:                     # the same on the adaptive mesh
        sims.append((name + REMESHED, ratios,
                     KnitSim(scene, clip, ratios=ratios, remesh=True)))
        builds.update()
    coarse = dataclasses.replace(scene, remesh=dataclasses.replace(
        scene.remesh, coarseness=COARSE * scene.remesh.coarseness))
    for name, ratios in variants:                     # ... and remeshed coarser
        if name in plan.coarse_variants:
            sims.append((f"{name}{REMESHED} x{COARSE:g}", ratios,
                         KnitSim(coarse, clip, ratios=ratios, remesh=True)))
            builds.update()
    ref = KnitSim(scene, clip, substeps=REF_STEP_FACTOR * full_auto.substeps,
                  ratios=(1.0, 0.0, 0.0))
    builds.update()
    builds.close()
    sims.insert(0, (REFERENCE, (1.0, 0.0, 0.0), ref))
    offset, nbr = vertex_adjacency(ref.garment.faces, ref.vertex_count)
    settle = scene.simulation.settle_frames
    total = settle + plan.clip_frames
    acc = {name: Accuracy() for name, _, _ in sims}
    acc_clip = {name: Accuracy() for name, _, _ in sims}     # the frames after the settle only
    times = {name: [] for name, _, _ in sims}
    stage_rows = {name: [] for name, _, _ in sims}            # per timed frame, ms per stage
    failed = {}
    for frame in tqdm(range(1, total + 1), desc="bench accuracy (lockstep frames)",
                      unit="frame", disable=_quiet()):
        if frame == settle + 1:                    # the timed window starts
            for _, _, sim in sims:
                sim.times = StageTimes()
        states = {}
        for name, _, sim in sims:
            if name in failed:
                continue
            before = _stage_totals(sim.times)
            t0 = time.perf_counter()
            try:
                sim.step()
            except SimulationError as e:           # recorded, the others go on
                failed[name] = f"frame {frame}: {e}"
                continue
            if frame > settle:
                times[name].append(time.perf_counter() - t0)
                stage_rows[name].append(_stage_totals(sim.times) - before)
            states[name] = frame_state(sim, offset, nbr)
        if REFERENCE in states:
            for name, state in states.items():
                acc[name].add(states[REFERENCE], state)
                if frame > settle:
                    acc_clip[name].add(states[REFERENCE], state)
    yg = yarn_geometry(ref, scene)                 # one for all: the same lattice
    yg_adaptive = None                             # one for the remeshed runs, embedded in each
    yarn = {}
    records = []
    for name, ratios, sim in sims:
        rows = np.array(stage_rows[name]).reshape(-1, len(STAGES))
        stage = {k: float(np.median(rows[:, i])) for i, k in enumerate(STAGES)}
        if sim.mesh is not None and len(rows):     # the remeshes' mean, not their median (zero)
            stage["remesh"] = float(np.mean(rows[:, STAGES.index("remesh")]))
        if name in failed:
            rec = {"name": name, "ratios": list(ratios), **_mesh_record(sim),
                   "error": failed[name]}
            records.append(rec)
            continue
        y_geom = yg
        if sim.mesh is not None:
            yg_adaptive = yg_adaptive or yarn_geometry(ref, scene)
            yg_adaptive.embed_at_rest(sim)
            y_geom = yg_adaptive
        y = time_update(y_geom, sim.model.x, camera_pos=tuple(scene.render.camera_position),
                        repeats=plan.yarn_repeats,       # yarn geometry on the final state,
                        focal_px=focal_px(scene.render.height, scene.render.fov))  # as drawn
        yarn = y if name == REFERENCE else yarn
        stage["yarn"] = float(y["ms_per_frame"])
        stage["render"] = None                 # rasterising: measured once, after (time_render)
        t_frames = np.asarray(times[name]) - rows[:, STAGES.index("remesh")] * 1e-3   # s, without remeshes
        records.append(_record(name, sim, ratios, t_frames, stage, acc[name], sim.substeps))
        records[-1]["after_settle"] = acc_clip[name].result()   # the clip frames alone
        records[-1]["stage_ms_mean"] = {k: float(np.mean(rows[:, i])) for i, k in enumerate(STAGES)}
        records[-1]["guard_recoveries"] = int(sim.guard.recoveries)
    ref_ms = records[0]["ms_per_frame"]
    for r in records:
        if "ms_per_frame" in r:
            r["speedup"] = ref_ms / r["ms_per_frame"]
            r["ms_per_frame_with_yarn"] = r["ms_per_frame"] + r["stage_ms"]["yarn"]
    reference = {"name": REFERENCE, "ratios": [1.0, 0.0, 0.0], "remesh": False,
                 "substeps": int(ref.substeps), "automatic_substeps": int(full_auto.substeps),
                 "step_factor": REF_STEP_FACTOR, "dt": float(ref.dt), "loops": int(ref.garment.loop_count),
                 "vertices": int(ref.vertex_count), "particles": int(ref.particle_count),
                 "ms_per_frame": ref_ms, "frames": total, "settle_frames": settle,
                 "timed_frames": plan.clip_frames, "clip": clip_name(clip, scene),
                 "yarn": yarn}
    return reference, records, {"full_auto": full_auto, "sims": sims}


def _stage_totals(times) -> np.ndarray:
    """The accumulated ms of each of StageTimes.STAGES, so a frame's share is a difference."""
    return np.array(list(times.snapshot().values()), np.float64)


def yarn_geometry(sim, scene):
    """The yarn-geometry stage of knit.bench.run_yarn (default level of detail and
    camera), built once; time_update times it on any simulation of this lattice."""
    from knit.chart import pattern_chart
    from knit.session import DEFAULT_YARN_BUDGET
    from knit.yarn import YarnGeometry
    return YarnGeometry(sim.garment, pattern_chart(scene.pattern), scene.gauge,
                        budget_triangles=DEFAULT_YARN_BUDGET, base_color=scene.render.garment_color)


def clip_name(clip, scene) -> str:
    return str(getattr(clip, "name", None) or scene.motion)


# ---------------------------------------------------------------- scaling, peers, core

def run_scaling(scene, clip, plan: Plan, base: list) -> list:
    """ms per frame against loops for full physics and the default hybrid. `base`:
    points already measured on the scene's own lattice (from the lockstep run)."""
    from tqdm import tqdm
    from knit.sim import KnitSim
    points = list(base)
    loops_now = base[0]["loops"]
    hybrid_ratios = tuple(scene.layers.ratios)
    for target in tqdm(plan.scaling_loops, desc="bench accuracy (scaling)", unit="lattice",
                       disable=_quiet()):
        s = scaled_gauge(scene, loops_now, target)
        s = dataclasses.replace(s, layers=dataclasses.replace(
            s.layers, calibration_frames=plan.scaling_calibration))
        pair = [("full", (1.0, 0.0, 0.0)), ("hybrid", hybrid_ratios)]
        sims = [(kind, KnitSim(s, clip, ratios=r)) for kind, r in pair]
        for _ in range(2):                             # warm-up (and the first JIT)
            for _, sim in sims:
                sim.step()
        t = {kind: [] for kind, _ in sims}
        for _ in range(plan.scaling_frames):           # alternately, as in the lockstep
            for kind, sim in sims:
                t0 = time.perf_counter()
                sim.step()
                t[kind].append(time.perf_counter() - t0)
        for kind, sim in sims:
            points.append({"model": kind, "ratios": [float(r) for r in sim.layers.ratios],
                           "loops": int(sim.garment.loop_count), "vertices": int(sim.vertex_count),
                           "particles": int(sim.layers.n_phys if sim.layers.active
                                            else sim.particle_count),
                           "substeps": int(sim.substeps),
                           "wale_spacing": s.gauge.wale_spacing,
                           "course_spacing": s.gauge.course_spacing,
                           "ms_per_frame": float(np.median(t[kind]) * 1e3),
                           "guard_recoveries": int(sim.guard.recoveries)})
        del sims
    for p in points:
        p["ns_per_particle_substep"] = p["ms_per_frame"] * 1e6 / (p["particles"] * p["substeps"])
    return sorted(points, key=lambda p: (p["model"], p["loops"]))


def scaling_fits(points: list) -> dict:
    out = {}
    for kind in ("full", "hybrid"):
        pts = [p for p in points if p["model"] == kind]
        if len(pts) >= 2:
            out[kind] = {"slope": loglog_slope([p["loops"] for p in pts],
                                               [p["ms_per_frame"] for p in pts]),
                         "slope_per_substep": loglog_slope(
                             [p["loops"] for p in pts],
                             [p["ms_per_frame"] / p["substeps"] for p in pts])}
    return out


def run_core_light(full_auto, plan: Plan, arch: str) -> tuple[list, dict]:
    """run_core's measurement on the lockstep run's full-physics simulation
    (already settled and compiled): plan.peer_pairs pairs of one of its frames
    and a batch of Taichi's cloth demo lasting as long (knit.bench.measure_pairs)."""
    from knit.bench import measure_pairs
    m = measure_pairs(full_auto, arch, plan.peer_pairs, desc="accuracy: core vs peer")
    core = {"particles": int(full_auto.particle_count), "springs": int(full_auto.spring_count),
            "substeps": int(full_auto.substeps), "loops": int(full_auto.garment.loop_count),
            **m["core"],
            "peer_ns_per_particle_substep": m["peer"]["ns_per_particle_substep"],
            "ratio_core_over_peer": m["ratio"], "ratio_pairs_median": m["ratio_pairs_median"],
            "method": f"{m['core']['pairs']} pairs of one frame of full physics at the "
                      f"automatic step and a batch of the peer lasting as long, one after the "
                      f"other; fastest over fastest (knit.bench.measure_pairs)",
            "rounds": m["rounds"]}
    peers = [dict(m["peer"], our_ns_per_particle_substep=core["ns_per_particle_substep"],
                  ratio_ours_over_peer=m["ratio"])]
    return peers, core


# ---------------------------------------------------------------- the whole suite

def quick_scene(scene, plan: Plan):
    """The scene as --quick runs it (within 90 s on 2 cores): a shorter
    settle, the calibration over the settle + 10 frames (not a whole clip),
    and a remesh within the few timed frames."""
    r = dataclasses.replace
    scene = r(scene, simulation=r(scene.simulation, settle_frames=min(
        scene.simulation.settle_frames, QUICK_SETTLE)))
    if not scene.layers.calibration_frames:
        scene = r(scene, layers=r(scene.layers,
                                  calibration_frames=scene.simulation.settle_frames + 10))
    return r(scene, remesh=r(scene.remesh, every=min(scene.remesh.every,
                                                     max(plan.clip_frames // 2, 1))))


def run(scene, clip, *, quick: bool, arch: str) -> dict:
    from knit.bench import machine
    plan = make_plan(scene, clip, quick)
    if quick:
        scene = quick_scene(scene, plan)
    t_start = time.perf_counter()
    reference, runs, live = run_variants(scene, clip, plan)
    ok = [r for r in runs if "ms_per_frame" in r]
    front = pareto_front([r["ms_per_frame"] for r in ok], [r["rms_error_mm"] for r in ok])
    for i, r in enumerate(ok):
        r["pareto"] = i in front
    default = tuple(float(x) for x in scene.layers.ratios)
    base = []
    for r in ok:
        if r["remesh"]:
            continue                               # scaling: on the loop lattice
        if r["name"] == FULL_AUTO:
            base.append({"model": "full", "ratios": r["ratios"], "loops": r["loops"],
                         "particles": r["particles"], "substeps": r["substeps"],
                         "wale_spacing": scene.gauge.wale_spacing,
                         "course_spacing": scene.gauge.course_spacing,
                         "ms_per_frame": r["ms_per_frame"]})
        elif tuple(r["ratios"]) == default:
            base.append({"model": "hybrid", "ratios": r["ratios"], "loops": r["loops"],
                         "particles": r["particles"], "substeps": r["substeps"],
                         "wale_spacing": scene.gauge.wale_spacing,
                         "course_spacing": scene.gauge.course_spacing,
                         "ms_per_frame": r["ms_per_frame"]})
    peers, core = run_core_light(live["full_auto"], plan, arch)
    render = time_render(live["full_auto"], scene, plan.render_frames)
    del live
    for r in ok:
        r["stage_ms"]["render"] = render["ms_per_frame"]      # the same picture for every run
    scaling = run_scaling(scene, clip, plan, base)
    return {"machine": dict(machine(), arch=arch), "suite": "accuracy", "quick": quick,
            "scene": scene.name, "clip": clip_name(clip, scene),
            "method": ("all runs built first, then stepped in lockstep frame by frame "
                       "(reference, then each variant) so they share the machine's load; "
                       "ms_per_frame and stage_ms = medians over the frames after the settle "
                       "frames (stage_ms_mean: means); "
                       "speedup = reference ms_per_frame / run ms_per_frame, this run; "
                       "errors over every frame (settle included), vertex to vertex on the "
                       "same lattice (a remeshed run's at the lattice's vertices located in "
                       "its adaptive mesh); remesh: true runs simulate on the adaptive mesh, "
                       "remeshed after the calibration and every [remesh] every frames, their "
                       "stage_ms remesh the mean over the timed frames"),
            "reference": reference, "runs": runs, "pareto": [ok[i]["name"] for i in front],
            "scaling": scaling, "scaling_fit": scaling_fits(scaling),
            "peers": peers, "core": core, "render": render,
            "wall_s": time.perf_counter() - t_start}


def time_render(sim, scene, frames: int) -> dict:
    """The render stage: rasterising and reading back one picture (GGUI,
    headless) of the default view (body, garment surface and yarn at the
    default level of detail) at the scene's size, of a simulation on the loop
    lattice in its current state, the geometry uploaded once and drawn
    `frames` times (ms per frame, the median; the first draw, which builds
    the pipeline, left out).
    Measured once: what is drawn does not depend on the layer ratios, and the
    yarn geometry that feeds it is its own stage (stage_ms.yarn)."""
    from knit.session import Session
    size = (int(scene.render.width), int(scene.render.height))
    s = Session(scene, None, size=size, show_window=False, view="both", sim=sim)
    try:
        r = s.renderer
        cam = r.camera.curr_position
        r.update_posed(s.sim.pose, s.sim.root, s.sim.model.x,
                 camera_pos=(float(cam[0]), float(cam[1]), float(cam[2])))
        times = []
        for i in range(max(1, frames) + 1):
            t0 = time.perf_counter()
            r.draw()
            img = r.capture()
            if i:
                times.append(time.perf_counter() - t0)
        drawn = float(np.mean(np.abs(img.astype(np.float64) / 255.0
                                     - np.array(scene.render.background)).sum(axis=2) > 0.1))
        tri = int(s.yarn.triangle_count)
    finally:
        s.close()
    return {"ms_per_frame": float(np.median(times) * 1e3), "frames": len(times),
            "size": list(size), "view": "both", "yarn_triangles": tri,
            "drawn_share": drawn}


def write_outputs(result: dict, out: Path) -> list:
    """bench.json, speed_accuracy.png, table1.md and scaling.png, each atomically."""
    from knit.export import atomic_write
    atomic_write(out / "bench.json", lambda p: p.write_text(json.dumps(result, indent=2)))
    atomic_write(out / "table1.md", lambda p: p.write_text(table1(result)))
    plot_speed_accuracy(result, out / "speed_accuracy.png")
    plot_scaling(result, out / "scaling.png")
    return [out / n for n in ("bench.json", "speed_accuracy.png", "table1.md", "scaling.png")]


def table1(result: dict) -> str:
    """The paper's Table 1 redone: time per frame and speedup per stratification ratio."""
    ref = result["reference"]
    full = next((r for r in result["runs"] if r["name"] == FULL_AUTO), None)
    lines = [f"# Table 1, redone ({result['scene']}, clip {result['clip']}, "
             f"{ref['loops']} loops, {ref['timed_frames']} timed frames)", "",
             f"Reference: full physics at {ref['substeps']} substeps ({ref['step_factor']}x the "
             f"automatic {ref['automatic_substeps']}). Each ratio on the loop lattice and "
             "remeshed (the adaptive mesh, remeshed every [remesh] every frames: its remesh "
             "column the mean ms a frame, left out of the median ms/frame). "
             "Physics: the substeps, their collision projection included (fused into the substep kernel); collision: the contact generation once a frame. Rasterising excluded from ms/frame; yarn geometry in its own column.", "",
             *([f"Render (rasterising and read-back of the default view, "
                f"{'x'.join(str(v) for v in result['render']['size'])}, measured once: the same "
                f"picture for every run): {result['render']['ms_per_frame']:.1f} ms a frame.", ""]
               if result.get("render") else []),
             "| ratios tight/floating/loose | mesh | vertices | physical particles | substeps | "
             "ms/frame | physics | collision | near-rigid | remesh | yarn | speedup vs reference | "
             "speedup vs full (auto step) | RMS error mm | RMS after settle mm | max error mm | "
             "penetration % | wrinkle corr |",
             "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in result["runs"]:
        if "ms_per_frame" not in r:
            lines.append(f"| {'/'.join(f'{x:g}' for x in r['ratios'])} | "
                         f"{_mesh_label(r)} | failed: {r['error']} |"
                         + " |" * 15)
            continue
        s = r["stage_ms"]
        vs_full = full["ms_per_frame"] / r["ms_per_frame"] if full else float("nan")
        label = "/".join(f"{x:g}" for x in r["ratios"]) + (" (reference)" if r["name"] == REFERENCE else "")
        mesh = _mesh_label(r)
        lines.append(f"| {label} | {mesh} | {r['vertices']} | {r['particles']} | {r['substeps']} | "
                     f"{r['ms_per_frame']:.1f} | {s['physics']:.1f} | {s['collision']:.1f} | "
                     f"{s['near_rigid']:.1f} | "
                     f"{s['remesh']:.1f} | {s['yarn']:.1f} | "
                     f"{r['speedup']:.2f}x | {vs_full:.2f}x | {r['rms_error_mm']:.2f} | "
                     f"{r['after_settle']['rms_error_mm']:.2f} | "
                     f"{r['max_error_mm']:.1f} | {r['penetration_pct']:.2f} | "
                     f"{r['wrinkle_corr']:.3f} |")
    return "\n".join(lines) + "\n"


def _plt():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def _plain_ticks(ax, x: bool = False):
    """Log axes labelled 20, 50, 100 instead of 2x10^1."""
    from matplotlib.ticker import FuncFormatter
    fmt = FuncFormatter(lambda v, _: f"{v:g}")
    lead = lambda v: round(v / 10 ** math.floor(math.log10(v))) if v > 0 else 0
    minor = FuncFormatter(lambda v, _: f"{v:g}" if lead(v) in (2, 5) else "")
    axes = (ax.yaxis, ax.xaxis) if x else (ax.yaxis,)
    for a in axes:
        a.set_major_formatter(fmt)
        a.set_minor_formatter(minor)


def _mesh_label(r: dict) -> str:
    """lattice, adaptive, or adaptive xC at a coarser remeshing level."""
    if not r.get("remesh"):
        return "lattice"
    c = float(r.get("remesh_coarseness", 1.0))
    return "adaptive" if c == 1.0 else f"adaptive x{c:g}"


def plot_speed_accuracy(result: dict, path: Path) -> None:
    from knit.export import atomic_write
    plt = _plt()
    ok = [r for r in result["runs"] if "ms_per_frame" in r]
    fig, ax = plt.subplots(figsize=(7.5, 5), dpi=110)
    for r in ok:
        on = r.get("pareto")
        ax.scatter(r["rms_error_mm"], r["ms_per_frame"], s=55 if on else 35,
                   c="tab:red" if on else "tab:gray", zorder=3, edgecolors="k", linewidths=0.5,
                   marker="^" if r.get("remesh") else "o")
        ax.annotate(r["name"], (r["rms_error_mm"], r["ms_per_frame"]), textcoords="offset points",
                    xytext=(6, 4), fontsize=8)
    front = sorted((r for r in ok if r.get("pareto")), key=lambda r: r["rms_error_mm"])
    if len(front) > 1:
        ax.step([r["rms_error_mm"] for r in front], [r["ms_per_frame"] for r in front],
                where="post", color="tab:red", lw=1.2, label="Pareto front", zorder=2)
    _mark_budget_picks(ax, result.get("budget", []))
    ax.set_yscale("log")
    _plain_ticks(ax)
    ax.set_xlabel("RMS error of the material points against the reference, mm")
    ax.set_ylabel("ms per frame (simulation, median; remeshed: + remesh mean)")
    ref = result["reference"]
    ax.set_title(f"Speed against accuracy: {result['scene']}, {ref['loops']} loops\n"
                 f"(circles: on the loop lattice; triangles: remeshed, on the adaptive mesh)",
                 fontsize=9)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    atomic_write(path, lambda p: fig.savefig(p))
    plt.close(fig)


def _mark_budget_picks(ax, picks: list) -> None:
    """The frame-budget controller's pick (knit.budget) for a few budgets: each
    budget a dotted line, its pick ringed on the point it chose."""
    for i, b in enumerate(picks):
        ax.axhline(b["budget_ms"], color="tab:green", lw=0.8, ls=":", zorder=1,
                   label="--budget-ms B (dotted) and its pick (ringed)" if i == 0 else None)
        ax.annotate(f"B={b['budget_ms']:g}" + ("" if b["within_budget"] else " (none within)"),
                    (1.0, b["budget_ms"]), xycoords=("axes fraction", "data"),
                    xytext=(-3, 2), textcoords="offset points", ha="right", fontsize=7,
                    color="tab:green")
        ax.scatter(b["rms_error_mm"], b["predicted_ms"], s=150, facecolors="none",
                   edgecolors="tab:green", linewidths=1.4, zorder=4)


def plot_scaling(result: dict, path: Path) -> None:
    from knit.export import atomic_write
    plt = _plt()
    fig, ax = plt.subplots(figsize=(7, 5), dpi=110)
    fits = result.get("scaling_fit", {})
    for kind, colour in (("full", "tab:blue"), ("hybrid", "tab:orange")):
        pts = [p for p in result["scaling"] if p["model"] == kind]
        if not pts:
            continue
        x = np.array([p["loops"] for p in pts], float)
        y = np.array([p["ms_per_frame"] for p in pts], float)
        slope = fits.get(kind, {}).get("slope")
        label = f"{kind}" + (f": slope {slope:.2f}" if slope is not None else "")
        ax.loglog(x, y, "o", color=colour, label=label)
        if slope is not None:
            k, b = np.polyfit(np.log(x), np.log(y), 1)
            xs = np.geomspace(x.min(), x.max(), 20)
            ax.loglog(xs, np.exp(b) * xs ** k, "-", color=colour, lw=1)
    _plain_ticks(ax, x=True)
    ax.set_xlabel("loops (gauge varied)")
    ax.set_ylabel("ms per frame (simulation, median)")
    ax.set_title(f"Scaling with loop count ({result['scene']} garment)", fontsize=10)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=9)
    fig.tight_layout()
    atomic_write(path, lambda p: fig.savefig(p))
    plt.close(fig)


def summary(result: dict) -> list:
    """Lines for stdout."""
    ref = result["reference"]
    out = [f"reference: full physics, {ref['substeps']} substeps ({ref['step_factor']}x auto), "
           f"{ref['loops']} loops, {ref['ms_per_frame']:.1f} ms/frame; each ratio on the lattice "
           f"and remeshed (the adaptive mesh)"]
    for r in result["runs"]:
        if "ms_per_frame" not in r:
            out.append(f"  {r['name']:<24} failed: {r['error']}")
            continue
        rem = (f"  [{r['vertices']} vertices, remesh {r['remesh_ms_per_frame']:.1f} ms/frame, "
               f"{100 * r['remesh_share']:.1f} %]" if r["remesh"] else "")
        out.append(f"  {r['name']:<34} {r['ms_per_frame']:8.1f} ms/frame  x{r['speedup']:5.2f}  "
                   f"RMS {r['rms_error_mm']:6.2f} mm  max {r['max_error_mm']:6.1f} mm  "
                   f"pen {r['penetration_pct']:5.2f} %  wrinkle r {r['wrinkle_corr']:.3f}  "
                   f"(clip frames RMS {r['after_settle']['rms_error_mm']:.2f} mm)"
                   f"{'  (front)' if r.get('pareto') else ''}{rem}")
    fits = result["scaling_fit"]
    out.append("scaling slope (ms/frame vs loops): " + ", ".join(
        f"{k} {v['slope']:.2f} ({v['slope_per_substep']:.2f} per substep)" for k, v in fits.items()))
    c = result["core"]
    out.append(f"core: {c['ns_per_particle_substep']:.2f} ns/particle-substep, peer (taichi cloth "
               f"demo, {result['peers'][0]['particles']} particles) "
               f"{c['peer_ns_per_particle_substep']:.2f}: ratio {c['ratio_core_over_peer']:.2f}")
    return out
