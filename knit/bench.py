"""`bench --suite core`: our two-layer particle system against Taichi's own
cloth demo (`examples/ggui_examples/mass_spring_3d_ggui.py`, shipped in the
taichi wheel), per particle-substep, in the same run on the same device.

The peer is the demo's own source, executed unmodified except for two lines:
its device (ours instead of the Vulkan device it would pick) and its grid size
`n` (so n*n matches our particle count). Its `substep()` kernel is timed, in a
child process (it calls ti.init itself) kept alive for the whole run
(`PeerProcess`): it builds the demo once and then times batches on request.

The two are timed in pairs, one right after the other: one frame of ours, then
a batch of the peer's substeps that lasts about as long (set by two untimed
pairs first), the order swapped every other pair. Each side's
time is its fastest over the pairs, and the reported ratio is our fastest
frame over the peer's fastest batch: timing noise on a shared machine only
ever adds time, so the minimum is the estimate of a program's own cost that
noise disturbs least (Chen and Revels 2016, "Robust benchmarking in noisy
environments"; the rounds this replaces took each side's best of three
batches too). The median of the pairs' own ratios is reported beside it
(`ratio_pairs_median`): ours reads about 12 MB a substep against the peer's
1 MB, so a neighbour's load slows ours more, and that median says how much
on the day.

Why pairs: these machines' speed wanders on a scale of seconds (the peer
alone, batches of 219 substeps back to back for 40 s: 47 to 138 ns per
particle-substep). A pair takes about a second, so its two halves see nearly
the same machine, and both sides get as many chances at a quiet moment. The
rounds this replaces (ten frames of ours, then the peer in a fresh process,
20-30 s later) saw different machines: their ratios spread from 0.72 to 1.15
within one run.
"""
from __future__ import annotations

import json
import os
import platform
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def machine() -> dict:
    return {"platform": platform.platform(), "processor": platform.processor() or platform.machine(),
            "cpus": os.cpu_count(), "python": platform.python_version()}


def run_core(scene, clip, *, frames: int = 30, arch: str = "cpu", substeps=None,
             remesh: bool = False) -> dict:
    """Our frame's physics against the peer's substeps, `frames` pairs (measure_pairs).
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
    pairs = measure_pairs(sim, arch, frames, desc="bench core vs peer")
    core = {"particles": sim.particle_count, "springs": sim.spring_count,
            "vertices": sim.vertex_count, "loops": sim.garment.loop_count,
            "substeps": sim.substeps, "dt": sim.dt, **pairs["core"],
            "springs_per_particle": 2.0 * sim.spring_count / sim.particle_count,
            "penetration_mm": sim.penetration() * 1e3, "settle_frames": settle,
            "frames_simulated": frames_done}
    if sim.mesh is not None:
        core["remesh"] = sim.remesh_record()
    yarn = run_yarn(sim, scene)
    return {"machine": machine(), "arch": arch, "core": core, "yarn": yarn,
            "peer": pairs["peer"], "ratio_core_over_peer": pairs["ratio"],
            "ratio_pairs_median": pairs["ratio_pairs_median"], "rounds": pairs["rounds"]}


WARM_PAIRS = 2      # untimed pairs before measure_pairs' timed ones


def measure_pairs(sim, arch: str, pairs: int, desc: str = "core vs peer") -> dict:
    """`pairs` pairs of one frame of `sim` (settled and compiled) and a batch of
    the peer's substeps at the same particle count that lasts about as long
    (the batch's substeps set by WARM_PAIRS untimed pairs), one right after
    the other, the order swapped every other pair. Returns
      core: particles, substeps, ms_per_frame and ns_per_particle_substep of
            our fastest frame (per particle-substep: each frame over the
            particles and substeps it began with), their medians (_median), pairs;
      peer: the demo's record (load_peer's) with its fastest batch's
            ms_per_substep, ms_per_frame, ns_per_particle_substep, and the
            median ns (ns_per_particle_substep_median);
      ratio: core over peer per particle-substep, fastest over fastest;
      ratio_pairs_median: the median of the pairs' own ratios;
      rounds: per pair, its ratio, our frame's ms and ns per particle-substep,
            the peer's batch's ms and ns."""
    import taichi as ti
    from tqdm import tqdm
    n_p, n_sub = sim.particle_count, sim.substeps
    quiet = os.environ.get("KNITSIM_PROGRESS") == "0"

    def ours() -> tuple:
        """(seconds, particles, substeps) of one frame; the counts are those it
        began with (a remesh under --remesh changes them)."""
        n, s = sim.particle_count, sim.substeps
        ti.sync()
        t0 = time.perf_counter()
        sim.step()
        ti.sync()
        return time.perf_counter() - t0, n, s

    frames, t_peer = [], []
    with PeerProcess(n_p, arch) as peer:
        # two untimed pairs set the peer's batch to last as long as our frame, so
        # neither side's batches are likelier to fall in a quiet moment
        warm = [(ours()[0], peer.time(n_sub)) for _ in range(WARM_PAIRS)]
        k = int(np.clip(round(n_sub * np.median([o / q for o, q in warm])), 1, 4 * n_sub))
        for r in tqdm(range(max(1, pairs)), desc=desc, unit="pair", disable=quiet):
            if r % 2 == 0:
                frames.append(ours())
                t_peer.append(peer.time(k))
            else:
                t_peer.append(peer.time(k))
                frames.append(ours())
        record = peer.record
    t_ours = [f[0] for f in frames]
    o_ns = np.array([t * 1e9 / (n * s) for t, n, s in frames])
    p_ns = np.array(t_peer) * 1e9 / (record["particles"] * k)
    pair_ratios = o_ns / p_ns
    fast = int(np.argmin(o_ns))
    core = {"particles": int(frames[fast][1]), "substeps": int(frames[fast][2]),
            "ms_per_frame": float(t_ours[fast]) * 1e3,
            "ns_per_particle_substep": float(o_ns[fast]),
            "ms_per_frame_median": float(np.median(t_ours)) * 1e3,
            "ns_per_particle_substep_median": float(np.median(o_ns)), "pairs": len(t_ours)}
    best = float(p_ns.min())
    peer_rec = dict(record, substeps_per_batch=k,
                    ms_per_substep=best * record["particles"] * 1e-6,
                    ms_per_frame=best * record["particles"] * 1e-6 * record["substeps"],
                    ns_per_particle_substep=best,
                    ns_per_particle_substep_median=float(np.median(p_ns)))
    rounds = [{"ratio": float(q), "core_ms_per_frame": t * 1e3, "core_ns_per_particle_substep":
               float(a), "peer_ms_per_batch": tp * 1e3, "peer_ns_per_particle_substep": float(b)}
              for q, t, a, tp, b in zip(pair_ratios, t_ours, o_ns, t_peer, p_ns)]
    return {"core": core, "peer": peer_rec, "ratio": float(o_ns.min() / best),
            "ratio_pairs_median": float(np.median(pair_ratios)), "rounds": rounds}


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


PEER_READY, PEER_TIME = "KNITSIM_PEER_READY ", "KNITSIM_PEER_TIME "


def load_peer(particles: int, arch: str) -> tuple[dict, dict]:
    """Taichi's cloth demo at n*n ~= particles, built and stepped 5 substeps:
    (its namespace, its record: name, source, n, particles, springs,
    springs_per_particle, substeps per its own 1/60 s frame). Runs its ti.init:
    call it in a process of its own (PeerProcess)."""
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
    offsets = [tuple(int(c) for c in o) for o in ns["spring_offsets"]]
    # springs the demo evaluates (each from both ends): grid pairs at those offsets
    pairs = sum(max(n - abs(di), 0) * max(n - abs(dj), 0) for di, dj in offsets) // 2
    return ns, {"name": "taichi mass_spring_3d_ggui", "source": str(peer_source()), "n": n,
                "particles": n * n, "springs": pairs, "springs_per_particle": len(offsets),
                "substeps": int(ns["substeps"])}


def serve_peer(particles: int, arch: str) -> None:
    """The child of PeerProcess: load_peer, print its record, then for each line
    k on stdin time k substeps (synchronised) and print the seconds."""
    import taichi as ti
    ns, record = load_peer(particles, arch)
    print(PEER_READY + json.dumps(record), flush=True)
    for line in sys.stdin:
        k = int(line)
        ti.sync()
        t0 = time.perf_counter()
        for _ in range(k):
            ns["substep"]()
        ti.sync()
        print(PEER_TIME + repr(time.perf_counter() - t0), flush=True)


class PeerProcess:
    """Taichi's cloth demo in a child process (serve_peer), alive for a `with`
    block: `record` is its record, `time(k)` the seconds of k of its substeps.
    Between requests it waits on its stdin and uses no CPU."""

    def __init__(self, particles: int, arch: str):
        code = ("import os, sys; os.environ.setdefault('TI_SKIP_VERSION_CHECK', 'ON'); "
                f"sys.path.insert(0, {str(Path(__file__).resolve().parent.parent)!r}); "
                f"from knit.bench import serve_peer; serve_peer({int(particles)}, {arch!r})")
        self._err = tempfile.TemporaryFile(mode="w+")
        self._proc = subprocess.Popen([sys.executable, "-c", code], stdin=subprocess.PIPE,
                                      stdout=subprocess.PIPE, stderr=self._err, text=True)
        try:
            self.record = json.loads(self._reply(PEER_READY))
        except BaseException:
            self.close()
            raise

    def _reply(self, prefix: str) -> str:
        for line in self._proc.stdout:              # Taichi's banner may come first
            if line.startswith(prefix):
                return line[len(prefix):]
        self._proc.wait()
        self._err.seek(0)
        last = self._err.read().strip().splitlines()[-1:]
        raise RuntimeError(f"peer benchmark failed: {last}")

    def time(self, substeps: int) -> float:
        self._proc.stdin.write(f"{int(substeps)}\n")
        self._proc.stdin.flush()
        return float(self._reply(PEER_TIME))

    def close(self):
        """End the child (its stdin closed, it returns) and drop its stderr file."""
        try:
            self._proc.stdin.close()
            self._proc.wait(timeout=60)
        except (OSError, subprocess.TimeoutExpired):
            self._proc.kill()
            self._proc.wait()
        self._proc.stdout.close()
        self._err.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
