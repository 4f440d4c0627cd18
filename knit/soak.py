"""`stability --soak`: a long run of seeded random, mouse-like posing (issue 8 part 5).

One soak frame, top-down:

    MousePoser.update(dt, sim.pose)  -> sim.pose_offset (15, 3) rad
    sim.step()                       (the runtime guard, where present, inside)
    frame_stats(model)               -> finite?, max speed, max stretch, energy
    render window only: Session.render_frame() (headless, surface view: one
                        GGUI mesh call), then the process's RSS

Checks, each against a stated bound (SOAK_BOUNDS):
  - no NaN or inf in any particle's position or velocity, any frame;
  - no explosion: max particle speed <= MAX_SPEED m/s, max spring length
    <= MAX_STRETCH x rest, and the peak mechanical energy (kinetic + elastic)
    of the last quarter <= ENERGY_GROWTH x that of the first quarter after
    the settle frames (the body pumps energy in; only secular growth counts);
  - memory: RSS growth over the rendered frames <= MEMORY_LIMIT_MB beyond
    what a bare GGUI loop making the same mesh call as many times grows.
    Taichi 1.7.4's GGUI on software Vulkan never frees about 0.3 MB per
    scene.mesh call per frame (README, demo section); that upstream leak is
    measured here, beside ours, in a subprocess, and reported, not hidden.
"""
from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import time

import numpy as np

from knit.avatar import BONE_COUNT, JOINT_LIMITS
from knit.demo_ui import MAX_JOINT_SPEED, driven_joints, follow, rss_mb

MAX_SPEED = 20.0          # m/s; a posed wrist peaks near 9 m/s (2.6 rad x 12/s / e x 0.75 m)
MAX_STRETCH = 10.0        # l / rest of the worst spring: the runtime guard's blow-up limit
                          # (a pinched graft spring reaches 4-7x under extreme posing)
FABRIC_STRETCH = 2.0      # l / rest of the 99.9th-percentile spring: knitwear stretches to
                          # perhaps 2x
ENERGY_GROWTH = 10.0      # last-quarter peak energy / first-quarter peak
MEMORY_LIMIT_MB = 50.0    # RSS growth over the rendered frames, beyond GGUI's own
RENDER_FRAMES = 3000
WARMUP_FRAMES = 100       # rendered before the RSS reference (kernels compile, GGUI sets up)
SERIES_POINTS = 2000      # at most this many points per chart series

SOAK_BOUNDS = {"max_speed_m_s": MAX_SPEED, "max_stretch": MAX_STRETCH,
               "stretch_p999": FABRIC_STRETCH,
               "energy_growth": ENERGY_GROWTH, "memory_excess_mb": MEMORY_LIMIT_MB}


def smoothstep(x: float) -> float:
    x = min(max(x, 0.0), 1.0)
    return x * x * (3.0 - 2.0 * x)


class MousePoser:
    """A seeded stand-in for a user posing the mannequin with the mouse.

    A gesture grabs a random bone, whose driven joints (demo_ui.driven_joints:
    the torso bends the spine, the head the neck, a limb its own joint) then
    follow a cursor-like target: from the pose at the press through one to
    three random poses within JOINT_LIMITS, smoothstep between waypoints
    (HOLD_LEG s each); then it lets go, and an idle gap follows. The offset
    chases its target on critically damped springs, FOLLOW 1/s while held and
    EASE 1/s back to zero after the release, no joint turning faster than
    demo_ui.MAX_JOINT_SPEED: knit.demo_ui.PoseDrag's easing (demo_ui.follow)
    and its target rule (offset at the press + wanted angle - pose at the press).
    """

    FOLLOW, EASE = 12.0, 4.0          # 1/s, PoseDrag's defaults
    HOLD_LEG = (0.3, 1.5)             # s per waypoint of a drag
    IDLE = (0.2, 2.0)                 # s between drags

    def __init__(self, seed: int):
        self.rng = np.random.default_rng(seed)
        self.offset = np.zeros((BONE_COUNT, 3))      # rad, what sim.pose_offset gets
        self.velocity = np.zeros((BONE_COUNT, 3))    # rad/s
        self.target = np.zeros((BONE_COUNT, 3))      # rad
        self.t = 0.0
        self.joints: tuple = ()
        self.legs: list = []                         # (t_start, t_end, from (J,3), to (J,3))
        self.idle_until = self.rng.uniform(*self.IDLE)
        self.gestures = 0

    def _press(self, pose):
        bone = int(self.rng.integers(BONE_COUNT))
        self.joints = driven_joints(bone)[0]
        j = list(self.joints)
        lo, hi = JOINT_LIMITS[j, :, 0], JOINT_LIMITS[j, :, 1]
        pose0, base = np.asarray(pose)[j].copy(), self.offset[j].copy()
        points = [pose0] + [self.rng.uniform(lo, hi) for _ in range(int(self.rng.integers(1, 4)))]
        t0, self.legs = self.t, []
        for a, b in zip(points[:-1], points[1:]):
            t1 = t0 + self.rng.uniform(*self.HOLD_LEG)
            self.legs.append((t0, t1, base + a - pose0, base + b - pose0))
            t0 = t1
        self.gestures += 1

    def update(self, dt: float, pose) -> np.ndarray:
        """Advance dt s; `pose` (15, 3) rad is the pose shown now (clip + offset)."""
        self.t += dt
        if not self.legs and self.t >= self.idle_until:
            self._press(pose)
        self.target[:] = 0.0
        held = np.zeros(BONE_COUNT, bool)
        if self.legs:
            while self.legs and self.t > self.legs[0][1]:
                self.legs.pop(0)
            if self.legs:
                t0, t1, a, b = self.legs[0]
                s = smoothstep((self.t - t0) / (t1 - t0))
                self.target[list(self.joints)] = (1 - s) * a + s * b
                held[list(self.joints)] = True
            else:                                     # released: ease back to the clip
                self.idle_until = self.t + self.rng.uniform(*self.IDLE)
        for rows, omega in ((held, self.FOLLOW), (~held, self.EASE)):
            self.offset[rows], self.velocity[rows] = follow(
                self.offset[rows], self.velocity[rows], self.target[rows], omega, dt)
        return self.offset


def frame_stats(model, gravity) -> dict:
    """Health of the particle state now, numpy float64: finite, max speed m/s,
    max spring length / rest, kinetic + elastic energy J, gravity energy J."""
    x = model.positions().astype(np.float64)
    v = model.velocities().astype(np.float64)
    h = model.host
    finite = bool(np.all(np.isfinite(x)) and np.all(np.isfinite(v)))
    speed2 = np.einsum("ij,ij->i", v, v)
    length = np.linalg.norm(x[h.spring_ij[:, 0]] - x[h.spring_ij[:, 1]], axis=1)
    m = np.where(h.fixed, 0.0, h.mass)
    return {"finite": finite,
            "max_speed": float(np.sqrt(speed2.max())) if finite else math.inf,
            "max_stretch": float((length / h.spring_rest).max()) if finite else math.inf,
            "stretch_p999": (float(np.percentile(length / h.spring_rest, 99.9)) if finite
                             else math.inf),
            "energy": float(0.5 * np.sum(m * speed2)
                            + 0.5 * np.sum(h.spring_k * (length - h.spring_rest) ** 2)),
            "gravity_energy": float(-np.sum(m * (x @ np.asarray(gravity, np.float64))))}


# A bare GGUI loop: the same window size, mesh size and calls per frame as the
# surface view's Renderer.draw + capture, and nothing else. argv: W H V I frames warmup.
_GGUI_BASELINE = r"""
import json, os, sys, numpy as np, taichi as ti
W, H, V, I, frames, warmup = map(int, sys.argv[1:7])
ti.init(arch=ti.cpu, log_level=ti.WARN)
rng = np.random.default_rng(0)
vert = ti.Vector.field(3, ti.f32, V); vert.from_numpy(rng.random((V, 3), np.float32))
nrm = ti.Vector.field(3, ti.f32, V); nrm.from_numpy(np.tile([0.0, 0.0, 1.0], (V, 1)).astype(np.float32))
col = ti.Vector.field(3, ti.f32, V); col.from_numpy(rng.random((V, 3), np.float32))
idx = ti.field(ti.i32, I); idx.from_numpy(rng.integers(0, V, I).astype(np.int32))
w = ti.ui.Window("ggui baseline", (W, H), show_window=False, vsync=False)
c, s = w.get_canvas(), w.get_scene()
cam = ti.ui.Camera(); cam.position(0.5, 0.5, 3.0); cam.lookat(0.5, 0.5, 0.0)
rss = lambda: int(open("/proc/self/statm").read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 1e6
for f in range(warmup + frames + 1):
    if f == warmup:
        r0 = rss()
    c.set_background_color((0.9, 0.9, 0.9)); s.set_camera(cam); s.ambient_light((0.3, 0.3, 0.3))
    s.point_light(pos=(1.0, 2.0, 3.0), color=(0.8, 0.8, 0.8))
    s.mesh(vert, indices=idx, normals=nrm, per_vertex_color=col, two_sided=True)
    c.scene(s); w.get_image_buffer_as_numpy()
print(json.dumps({"growth_mb": rss() - r0, "frames": frames}))
"""


def ggui_baseline(size, vertices: int, indices: int, frames: int, warmup: int) -> dict:
    """RSS growth (MB) of a bare GGUI loop over `frames` frames after `warmup`,
    one scene.mesh call a frame, in a fresh process (nothing else in it grows)."""
    env = dict(os.environ, TI_SKIP_VERSION_CHECK="ON")
    r = subprocess.run([sys.executable, "-c", _GGUI_BASELINE, str(size[0]), str(size[1]),
                        str(vertices), str(indices), str(frames), str(warmup)],
                       env=env, capture_output=True, text=True, timeout=3600)
    if r.returncode != 0:
        return {"growth_mb": None, "error": (r.stderr.strip().splitlines() or ["?"])[-1]}
    return json.loads(r.stdout.strip().splitlines()[-1])


def _series(values: np.ndarray, points: int, reduce=np.max) -> list:
    """Bucketed down to at most `points` values (each bucket's reduce)."""
    n = len(values)
    every = max(1, math.ceil(n / points))
    out = []
    for i in range(0, n, every):
        chunk = values[i:i + every]
        v = float(reduce(chunk)) if np.any(np.isfinite(chunk)) else math.nan
        out.append(v if math.isfinite(v) else None)        # JSON has no NaN
    return out


def run_soak(scene, *, frames: int = 10_000, render_frames: int = RENDER_FRAMES,
             warmup: int = WARMUP_FRAMES, seed: int = 0, size=(320, 180),
             baseline: bool = True, progress: bool = True) -> dict:
    """Simulate `frames` frames of MousePoser posing; render (headless, surface
    view) frames 1 .. warmup + render_frames and measure RSS over the last
    render_frames of them. A frame the simulation cannot recover (the runtime
    guard's SimulationError, or NaN where there is no guard) is recorded as a
    failure and the garment is reset, as a user would press `r`, so the run,
    and its memory measurement, go on. Returns the "soak" record of stability.json."""
    from tqdm import tqdm
    from knit.session import Session
    render_frames = max(0, min(render_frames, frames - warmup))
    t_start = time.perf_counter()
    session = Session(scene, scene.motion, size=size, show_window=False, view="surface")
    sim = session.sim
    poser = MousePoser(seed)
    body_prev = sim.body_vertices()
    names = ("max_speed", "max_stretch", "stretch_p999", "energy", "body_speed", "rss_mb")
    rec = {k: np.full(frames, np.nan) for k in names}
    failures, rss_marks = [], {}
    bar = tqdm(range(1, frames + 1), desc="stability soak", unit="frame", disable=not progress,
               file=sys.stderr)
    try:
        for f in bar:
            sim.pose_offset = poser.update(sim.frame_dt, sim.pose).copy()
            problem = ""
            try:
                sim.step()
            except Exception as e:            # the guard's SimulationError, or worse
                problem = f"{type(e).__name__}: {e}"
            stats = frame_stats(sim.model, sim.gravity) if not problem else None
            if stats is not None and not stats["finite"]:
                problem = "NaN or inf in the particle state"
            if problem:
                failures.append({"frame": f, "problem": problem, "nonfinite": "NaN" in problem})
                _reset(sim, poser)
            else:
                for k in ("max_speed", "max_stretch", "stretch_p999", "energy"):
                    rec[k][f - 1] = stats[k]
            body = sim.body_vertices()
            if not problem:                   # a reset jumps the body: no speed
                rec["body_speed"][f - 1] = np.linalg.norm(body - body_prev, axis=1).max() / sim.frame_dt
            body_prev = body
            if f <= warmup + render_frames:
                session.render_frame()
            rec["rss_mb"][f - 1] = rss_marks[f] = rss_mb()
            if progress and f % 50 == 0:
                bar.set_postfix(speed=f"{np.nanmax(rec['max_speed'][:f]):.2f}",
                                failures=len(failures), rss=f"{rss_marks[f]:.0f}MB")
    finally:
        bar.close()
        mesh = (session.renderer.n_body + session.renderer.n_garment,
                3 * session.renderer.n_prefix_faces)
        session.close()
    base = (ggui_baseline(size, *mesh, render_frames, warmup)
            if baseline and render_frames > 0 else {"growth_mb": None, "error": "not measured"})
    return _record(scene, sim, poser, rec, failures, seed=seed, size=size, warmup=warmup,
                   render_frames=render_frames, rss_marks=rss_marks, base=base,
                   wall=time.perf_counter() - t_start)


def _reset(sim, poser):
    """Start the garment over after an unrecoverable frame (the demo's `r`)."""
    sim.reset()
    poser.offset[:] = poser.velocity[:] = poser.target[:] = 0.0
    poser.legs = []
    sim.pose_offset = poser.offset.copy()
    guard = getattr(sim, "guard", None)
    if guard is not None and getattr(guard, "halvings", 0) and hasattr(sim, "base_substeps"):
        guard.halvings = 0
        sim._set_substeps(sim.base_substeps)


def _record(scene, sim, poser, rec, failures, *, seed, size, warmup, render_frames, rss_marks,
            base, wall):
    """The soak's JSON record: what ran, the figures, the checks, the series."""
    frames = len(rec["energy"])
    settle = scene.simulation.settle_frames
    ok = np.isfinite(rec["energy"])
    e = rec["energy"][settle:][ok[settle:]]
    q = max(1, len(e) // 4)
    e_first, e_last = (float(e[:q].max()), float(e[-q:].max())) if len(e) else (0.0, 0.0)
    r0, r1 = rss_marks.get(warmup), rss_marks.get(warmup + render_frames)
    growth = r1 - r0 if r0 is not None and r1 is not None and render_frames else None
    ggui = base.get("growth_mb")
    excess = None if growth is None or ggui is None else growth - ggui
    guard = getattr(sim, "guard", None)
    peak = lambda k: float(np.nanmax(rec[k])) if ok.any() else None
    results = {
        "frames": frames, "failed_frames": len(failures),
        "failures": failures[:20], "first_failure_frame": failures[0]["frame"] if failures else None,
        "nonfinite_frames": sum(x["nonfinite"] for x in failures),
        "max_speed_m_s": peak("max_speed"),
        "max_speed_frame": int(np.nanargmax(rec["max_speed"]) + 1) if ok.any() else None,
        "max_stretch": peak("max_stretch"),
        "max_body_speed_m_s": peak("body_speed"),
        "frames_over_speed_bound": int(np.sum(rec["max_speed"][ok] > MAX_SPEED)),
        "frames_over_stretch_bound": int(np.sum(rec["max_stretch"][ok] > MAX_STRETCH)),
        "stretch_p999": peak("stretch_p999"),
        "frames_over_fabric_stretch": int(np.sum(rec["stretch_p999"][ok] > FABRIC_STRETCH)),
        "energy_peak_first_quarter_j": e_first, "energy_peak_last_quarter_j": e_last,
        "energy_growth": e_last / e_first if e_first > 0 else None,
        "gestures": poser.gestures,
        "guard_recoveries": int(getattr(guard, "recoveries", 0)) if guard is not None else None,
    }
    last = rss_marks.get(frames)
    memory = {
        "rendered_frames": int(render_frames), "warmup_frames": int(warmup),
        "view": "surface", "mesh_calls_per_frame": 1, "size": list(size),
        "rss_growth_mb": growth, "ggui_baseline_growth_mb": ggui,
        "ggui_baseline_mb_per_frame": ggui / render_frames if ggui is not None and render_frames else None,
        "excess_over_ggui_mb": excess, "limit_excess_mb": MEMORY_LIMIT_MB,
        "rss_growth_unrendered_frames_mb": (last - r1 if r1 is not None and last is not None
                                            and frames > warmup + render_frames else None),
        "rss_start_mb": rss_marks.get(1), "rss_end_mb": last,
        "note": ("RSS (Linux /proc/self/statm) from the end of the warm-up to the last rendered "
                 "frame, against a bare GGUI loop in a fresh process making the same scene.mesh "
                 "call (same window size, vertex and index counts) as many times; taichi 1.7.4's "
                 "GGUI on software Vulkan never frees memory per mesh call per frame, so the "
                 "absolute growth includes that upstream leak and only the excess is bounded"),
    }
    if base.get("error"):
        memory["ggui_baseline_error"] = base["error"]
    checks = {
        "finite": results["nonfinite_frames"] == 0,
        "no_failed_frames": not failures,
        "max_speed": ok.any() and results["max_speed_m_s"] <= MAX_SPEED,
        "max_stretch": ok.any() and results["max_stretch"] <= MAX_STRETCH,
        "stretch_p999": ok.any() and results["stretch_p999"] <= FABRIC_STRETCH,
        "energy_growth": results["energy_growth"] is not None and results["energy_growth"] <= ENERGY_GROWTH,
        "memory": excess is not None and excess <= MEMORY_LIMIT_MB,
    }
    frame_no = np.arange(1, frames + 1, dtype=np.float64)
    return {
        "scene": scene.path or scene.name, "motion": scene.motion, "seed": int(seed),
        "frames": int(frames), "particles": int(sim.particle_count), "springs": int(sim.spring_count),
        "substeps": int(getattr(sim, "base_substeps", sim.substeps)),
        "ratios": list(sim.layers.ratios) if getattr(sim, "layers", None) is not None else None,
        "posing": {"kind": "MousePoser: random bone, its driven joints (demo_ui.driven_joints) "
                           "dragged through 1-3 random poses within JOINT_LIMITS, smoothstep "
                           "between waypoints, critically damped following, released and eased "
                           "back to the clip; idle gaps between drags",
                   "follow_per_s": MousePoser.FOLLOW, "ease_per_s": MousePoser.EASE,
                   "max_joint_speed_rad_s": MAX_JOINT_SPEED,
                   "leg_s": list(MousePoser.HOLD_LEG), "idle_s": list(MousePoser.IDLE)},
        "bounds": dict(SOAK_BOUNDS),
        "on_failure": "frame recorded as failed, garment reset (the demo's r), soak goes on",
        "results": results, "memory": memory, "checks": checks,
        "passed": bool(all(checks.values())), "wall_s": wall,
        "series": {"frame": _series(frame_no, SERIES_POINTS),
                   "energy_j": _series(rec["energy"], SERIES_POINTS, reduce=np.nanmax),
                   "max_speed_m_s": _series(rec["max_speed"], SERIES_POINTS, reduce=np.nanmax),
                   "max_stretch": _series(rec["max_stretch"], SERIES_POINTS, reduce=np.nanmax),
                   "body_speed_m_s": _series(rec["body_speed"], SERIES_POINTS, reduce=np.nanmax),
                   "rss_mb": _series(rec["rss_mb"], SERIES_POINTS, reduce=lambda a: a[-1]),
                   "failures": [x["frame"] for x in failures]},
    }


def plot_soak(soak: dict, path) -> None:
    """Three stacked panels over frames: energy, max speed (and the body's), RSS."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    s, mem = soak["series"], soak["memory"]
    fig, ax = plt.subplots(3, 1, figsize=(11, 8), sharex=True)
    ax[0].plot(s["frame"], s["energy_j"], color="tab:purple", lw=0.8)
    ax[0].set_ylabel("kinetic + elastic (J)"), ax[0].set_yscale("log")
    for f in s["failures"]:
        for a in ax[:2]:
            a.axvline(f, color="k", lw=0.5, alpha=0.4)
    ax[0].set_title(f"soak: {soak['frames']} frames of mouse-like posing, "
                    f"{soak['scene']}, seed {soak['seed']} - "
                    f"{'passed' if soak['passed'] else 'FAILED'}; "
                    f"{soak['results']['failed_frames']} failed frames (vertical lines, reset)",
                    fontsize=9)
    ax[1].plot(s["frame"], s["max_speed_m_s"], color="tab:red", lw=0.8, label="garment max speed")
    ax[1].plot(s["frame"], s["body_speed_m_s"], color="tab:gray", lw=0.8, label="body max speed")
    ax[1].axhline(soak["bounds"]["max_speed_m_s"], color="k", ls="--", lw=0.8, label="bound")
    ax[1].set_ylabel("speed (m/s)"), ax[1].legend(fontsize=8, loc="upper right")
    ax[2].plot(s["frame"], s["rss_mb"], color="tab:blue", lw=0.8, label="RSS")
    w, r = mem["warmup_frames"], mem["rendered_frames"]
    if r:
        ax[2].axvspan(w, w + r, color="tab:blue", alpha=0.08, label="rendered frames")
    g = mem["ggui_baseline_growth_mb"]
    ax[2].set_title(f"RSS growth over {r} rendered frames: {_mb(mem['rss_growth_mb'])}; bare GGUI, "
                    f"same mesh call: {_mb(g)}; excess {_mb(mem['excess_over_ggui_mb'])} "
                    f"(limit {mem['limit_excess_mb']:g} MB)", fontsize=9)
    ax[2].set_ylabel("RSS (MB)"), ax[2].set_xlabel("frame"), ax[2].legend(fontsize=8)
    for a in ax:
        a.grid(True, alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, format="png", dpi=90)
    plt.close(fig)


def _mb(v) -> str:
    return "not measured" if v is None else f"{v:.1f} MB"
