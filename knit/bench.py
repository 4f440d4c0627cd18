"""`bench --suite core`: our two-layer particle system against Taichi's own
cloth demo (`examples/ggui_examples/mass_spring_3d_ggui.py`, shipped in the
taichi wheel), per particle-substep, in the same run on the same device,
alternating the two for ROUNDS rounds (the machines are shared and noisy:
single times wander, ratios measured side by side hold).

The peer is the demo's own source, executed unmodified except for two lines:
its device (ours instead of the Vulkan device it would pick) and its grid size
`n` (so n*n matches our particle count). Its `substep()` kernel is timed.

Both sides are timed the same way: best of three batches, each batch as many
substeps on each side (ours: `frames // 3` frames; the peer: that many frames'
worth of our substeps). On these noisy machines a short batch catches a quiet
moment more easily than a long one: timed in batches a tenth as long, our own
frame measured 0.96x (median of 6 alternating pairs, the default sweater), so
batches of unequal length would bias the ratio.
"""
from __future__ import annotations

import json
import os
import platform
import re
import subprocess
import sys
import time
from pathlib import Path

import numpy as np


def _timed(fn, repeats: int) -> float:
    """Seconds per call, best of three batches (machines here are shared and noisy)."""
    import taichi as ti
    best = float("inf")
    for _ in range(3):
        ti.sync()
        t0 = time.perf_counter()
        for _ in range(repeats):
            fn()
        ti.sync()
        best = min(best, (time.perf_counter() - t0) / repeats)
    return best


def machine() -> dict:
    return {"platform": platform.platform(), "processor": platform.processor() or platform.machine(),
            "cpus": os.cpu_count(), "python": platform.python_version()}


ROUNDS = 3   # core and peer measured alternately; the ratio is the median of the rounds


def run_core(scene, clip, *, frames: int = 30, arch: str = "cpu", substeps=None,
             remesh: bool = False) -> dict:
    """Our frame's physics and the peer's substep, measured alternately (the
    peer in a fresh process each round, since it re-initialises Taichi), so
    both see the same machine load; the reported ratio is the median round's.
    remesh: full physics on the adaptive mesh (knit.adaptive)."""
    from tqdm import tqdm
    from knit.sim import KnitSim
    sim = KnitSim(scene, clip, substeps=substeps, ratios=(1.0, 0.0, 0.0),   # full physics
                  remesh=remesh)
    settle = scene.simulation.settle_frames
    quiet = os.environ.get("KNITSIM_PROGRESS") == "0"
    for _ in tqdm(range(max(2, frames)), desc="bench core (settle + compile)", unit="frame",
                  disable=quiet):
        sim.step()                          # compile, then let the garment settle
    frames_done = sim.frame
    n_p, n_sub = sim.particle_count, sim.substeps
    rounds, per_batch = [], max(1, frames // 3)
    for _ in tqdm(range(ROUNDS), desc="bench core vs peer", unit="round", disable=quiet):
        t_frame = _timed(sim.step, per_batch)
        peer = run_peer_process(n_p, arch, repeats=per_batch * n_sub)   # as many substeps
        ours = t_frame * 1e9 / (n_p * n_sub)
        rounds.append((ours / peer["ns_per_particle_substep"], t_frame, peer))
    ratio, t_frame, peer = sorted(rounds, key=lambda r: r[0])[len(rounds) // 2]
    core = {"particles": n_p, "springs": sim.spring_count, "vertices": sim.vertex_count,
            "loops": sim.garment.loop_count, "substeps": n_sub, "dt": sim.dt,
            "ms_per_frame": t_frame * 1e3,
            "ns_per_particle_substep": t_frame * 1e9 / (n_p * n_sub),
            "springs_per_particle": 2.0 * sim.spring_count / n_p,
            "penetration_mm": sim.penetration() * 1e3, "settle_frames": settle,
            "frames_per_batch": per_batch,
            "frames_simulated": frames_done}
    if sim.mesh is not None:
        core["remesh"] = sim.remesh_record()
    yarn = run_yarn(sim, scene)
    return {"machine": machine(), "arch": arch, "core": core, "yarn": yarn, "peer": peer,
            "ratio_core_over_peer": ratio,
            "rounds": [{"ratio": r, "core_ms_per_frame": t * 1e3,
                        "peer_ns_per_particle_substep": p["ns_per_particle_substep"]}
                       for r, t, p in rounds]}


def run_layers(scene, clip, *, frames: int = 30, arch: str = "cpu", substeps=None,
               remesh: bool = False) -> dict:
    """The hybrid frame against full physics on the same mesh and clip (issue 4's
    speed target): two simulations, settled, then stepped alternately frame by
    frame so both see the same machine load; the ratio is the median of the
    per-frame ratios. remesh: the hybrid on the adaptive mesh, remeshed on its
    schedule, against full physics on the loop lattice (issue 5's speed
    figure; the hybrid's frame times include its remeshes)."""
    from tqdm import tqdm
    from knit.sim import KnitSim, StageTimes
    quiet = os.environ.get("KNITSIM_PROGRESS") == "0"
    ratios = tuple(scene.layers.ratios)
    full = KnitSim(scene, clip, substeps=substeps, ratios=(1.0, 0.0, 0.0))
    hyb = KnitSim(scene, clip, substeps=substeps, ratios=ratios, remesh=remesh)
    settle = max(2, scene.simulation.settle_frames)
    for _ in tqdm(range(settle), desc="bench layers (settle + compile)", unit="frame",
                  disable=quiet):
        full.step()
        hyb.step()
    hyb.layers.warm_up()               # the hybrid frame's kernels compiled before timing
    full.times, hyb.times = StageTimes(), StageTimes()
    t_full, t_hyb = [], []
    for _ in tqdm(range(max(1, frames)), desc="bench layers (full vs hybrid)", unit="frame",
                  disable=quiet):
        for sim, times in ((full, t_full), (hyb, t_hyb)):
            t0 = time.perf_counter()
            sim.step()
            times.append(time.perf_counter() - t0)
    t_full, t_hyb = np.array(t_full), np.array(t_hyb)
    record = lambda sim, t: {"ms_per_frame": float(np.median(t) * 1e3),
                             "stages_ms": sim.times.per_frame(), "substeps": sim.substeps,
                             "layers": sim.layers.counts(), "particles": sim.particle_count}
    extra = {"remesh": hyb.remesh_record()} if hyb.mesh is not None else {}
    return {"machine": machine(), "arch": arch, "ratios": list(ratios), **extra,
            "vertices": full.vertex_count, "loops": full.garment.loop_count,
            "frames": int(max(1, frames)), "full": record(full, t_full),
            "hybrid": dict(record(hyb, t_hyb), physical_particles=int(hyb.layers.n_phys),
                           self_collision=bool(hyb.layers.self_colliding)),
            "ratio_hybrid_over_full": float(np.median(t_hyb / t_full))}


def run_peer_process(particles: int, arch: str, repeats: int = 200) -> dict:
    """run_peer in a child process (it calls ti.init itself); returns its record.
    repeats: substeps per timed batch (give the number ours runs per batch)."""
    code = ("import json, os, sys; os.environ.setdefault('TI_SKIP_VERSION_CHECK', 'ON'); "
            f"sys.path.insert(0, {str(Path(__file__).resolve().parent.parent)!r}); "
            "from knit.bench import run_peer; "
            f"print('KNITSIM_PEER ' + json.dumps(run_peer({int(particles)}, {arch!r}, "
            f"{int(repeats)})))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600)
    for line in r.stdout.splitlines():
        if line.startswith("KNITSIM_PEER "):
            return json.loads(line[len("KNITSIM_PEER "):])
    raise RuntimeError(f"peer benchmark failed: {r.stderr.strip().splitlines()[-1:]}")


def run_yarn(sim, scene) -> dict:
    """The yarn-geometry stage on the simulated garment: bonding points,
    splines and tubes at the default level of detail, from the default camera."""
    from knit.chart import pattern_chart
    from knit.session import DEFAULT_YARN_BUDGET
    from knit.yarn import YarnGeometry, time_update
    yg = YarnGeometry(sim.garment, pattern_chart(scene.pattern), scene.gauge,
                      budget_triangles=DEFAULT_YARN_BUDGET, base_color=scene.render.garment_color)
    if sim.mesh is not None:           # on the adaptive mesh: embedded from the lattice at rest
        yg.remesh(sim.remesher, sim.mesh, sim.rest_x, sim.lattice_rest_x)
    out = time_update(yg, sim.model.x, camera_pos=tuple(scene.render.camera_position))
    out["pattern"] = scene.pattern
    return out


def peer_source() -> Path:
    import taichi
    return Path(taichi.__file__).parent / "examples" / "ggui_examples" / "mass_spring_3d_ggui.py"


def run_peer(particles: int, arch: str, repeats: int = 200) -> dict:
    """Taichi's cloth demo at n*n ~= particles. Re-initialises Taichi: run it in
    its own process (run_peer_process)."""
    src = peer_source().read_text()
    n = int(round(np.sqrt(particles)))
    src, k1 = re.subn(r"^arch = .*$", f"arch = ti.{arch}", src, count=1, flags=re.M)
    src, k2 = re.subn(r"^n = \d+$", f"n = {n}", src, count=1, flags=re.M)
    if k1 != 1 or k2 != 1:
        raise RuntimeError(f"{peer_source()}: unexpected layout, cannot set arch and n")
    ns: dict = {"__name__": "knitsim_peer"}
    exec(compile(src, str(peer_source()), "exec"), ns)     # runs its ti.init and setup
    ns["initialize_mass_points"]()
    for _ in range(5):
        ns["substep"]()
    t = _timed(ns["substep"], repeats)
    offsets = [tuple(int(c) for c in o) for o in ns["spring_offsets"]]
    # springs the demo evaluates (each from both ends): grid pairs at those offsets
    pairs = sum(max(n - abs(di), 0) * max(n - abs(dj), 0) for di, dj in offsets) // 2
    substeps = int(ns["substeps"])                    # the demo's own per 1/60 s frame
    return {"name": "taichi mass_spring_3d_ggui", "source": str(peer_source()), "n": n,
            "substeps_per_batch": int(repeats),
            "particles": n * n, "springs": pairs, "springs_per_particle": len(offsets),
            "substeps": substeps, "ms_per_frame": t * 1e3 * substeps,
            "ms_per_substep": t * 1e3, "ns_per_particle_substep": t * 1e9 / (n * n)}
