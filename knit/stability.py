"""`stability [--quick] --out DIR`: where each integrator's time step fails.

For explicit Euler, symplectic Euler and velocity Verlet (knit.integrator),
the largest stable step is found by bisection:

  - against spring stiffness, on one free spring between two particles, where
    the theory is exact: omega^2 = k / (m/2), stable iff omega dt < 2, and the
    Gershgorin bound `stable_dt` = sqrt(2 m / k) equals 2/omega;
  - against the shortest edge, on a small closed tube of the paper's cuboid
    kind (knit.cuboid.build_cuboid, default material) in which two cells are
    narrowed to width h, as a remesher refines a strip. Lumped masses are
    raw (area x density / 2, no floor) so the map shows the physics; the
    garment floors masses at 0.7 x the median (knit.cuboid.MASS_FLOOR),
    which caps how far its step can fall.

Each result sits next to the Gershgorin bound (a lower bound for any mesh)
and the exact linear bound 2/omega_max, omega_max^2 = the largest eigenvalue
of M^-1 K at rest (numpy). Explicit Euler is unstable for every dt > 0 on an
undamped oscillation (|1 + i omega dt| > 1); its "measured" limit is only the
largest dt surviving the finite horizon, shrinking like 1/T: it is reported,
not hidden, next to that finite-horizon closed form.
"""
from __future__ import annotations

import json
import math
import os
from pathlib import Path

import numpy as np

from knit.energy import total_energy
from knit.export import atomic_write
from knit.integrator import Integrator, Method
from knit.particles import ParticleModel, ParticleSystemBuilder, SpringType, stable_dt

NAMES = {"explicit_euler": Method.EXPLICIT_EULER, "symplectic_euler": Method.SYMPLECTIC_EULER,
         "verlet": Method.VELOCITY_VERLET}
HORIZON_STEPS = 40       # T = HORIZON_STEPS x dt_theory (~13 periods of the fastest mode)
GROWTH = 10.0            # energy factor that counts as blow-up
WARMUP = 0.25            # fraction of T whose peak energy is the reference
AMPLITUDE = 0.01         # random start displacement, x shortest rest length
REL_TOL = 0.005          # bisection stops when hi/lo < 1 + REL_TOL
NO_GRAVITY = (0.0, 0.0, 0.0)

CRITERION = (
    f"Start at rest from the rest shape plus a seeded random displacement of "
    f"{AMPLITUDE:g} x the shortest rest length; no gravity, no damping. Run for "
    f"T = {HORIZON_STEPS} x dt_theory (simulated time, fixed per system). Unstable if any "
    f"position or velocity becomes NaN/inf, or the total energy at some step exceeds "
    f"{GROWTH:g} x the largest energy seen during the first {WARMUP:g} T (the reference "
    f"holds the bounded swing a stable method shows: symplectic Euler started from rest "
    f"reaches E0 / (1 - dt/dt_max), so only growth counts). dt_max_measured: bisection in "
    f"log dt to {REL_TOL:.1%} between a stable and an unstable step. Explicit Euler is "
    f"unstable for every dt > 0 (theory 0); its measured value is the largest dt surviving "
    f"T and shrinks like 1/T.")


# -- systems -------------------------------------------------------------------------

def two_particle_spring(k: float, mass: float) -> ParticleSystemBuilder:
    """One free spring of stiffness k N/m between two particles of `mass` kg."""
    b = ParticleSystemBuilder()
    b.add_particles([[0.0, 0.0, 0.0], [0.0074, 0.0, 0.0]], mass)
    b.add_spring(0, 1, 0.0074, k, SpringType.STRETCH_COURSE)
    return b


def narrowed_tube(h: float, *, around: int = 8, rings: int = 3, scene=None
                  ) -> ParticleSystemBuilder:
    """Cuboid particle system (paper Fig. 2-3) on a closed tube: `around`
    cells per course of arc width w, except two adjacent cells of width h (m),
    `rings` courses c apart. Masses raw: vertex area x density / 2 per layer."""
    from knit.config import Scene
    from knit.cuboid import build_cuboid, vertex_areas
    from knit.garment import Garment
    scene = scene or Scene()
    w, c = scene.gauge.wale_spacing, scene.gauge.course_spacing
    arcs = np.array([h, h] + [w] * (around - 2))
    radius = arcs.sum() / (2 * np.pi)
    theta = np.concatenate([[0.0], np.cumsum(arcs)[:-1]]) / radius
    ring = np.stack([radius * np.cos(theta), np.zeros(around), radius * np.sin(theta)], axis=1)
    V = np.concatenate([ring + [0.0, r * c, 0.0] for r in range(rings)])
    N = np.tile(ring / radius, (rings, 1)).astype(np.float32)
    faces = []
    for r in range(rings - 1):
        for a in range(around):
            p, q = r * around + a, r * around + (a + 1) % around
            faces += [[p, p + around, q], [q, p + around, q + around]]  # outward CCW
    F = np.array(faces, np.int32)
    nv = len(V)
    g = Garment(vertices=V, normals=N, faces=F, piece=np.zeros(nv, np.int8),
                course=np.repeat(np.arange(rings), around).astype(np.int32),
                wale=np.tile(np.arange(around), rings).astype(np.float64),
                uv=np.zeros((nv, 2)), rings=[np.arange(r * around, (r + 1) * around, dtype=np.int32)
                                             for r in range(rings)], ring_piece=[0] * rings)
    h_arr = build_cuboid(g, scene).arrays()
    mass = 0.5 * scene.material.areal_density * vertex_areas(V, F)
    b = ParticleSystemBuilder()
    b.add_particles(h_arr.x, np.concatenate([mass, mass]))
    b.add_springs(h_arr.spring_ij[:, 0], h_arr.spring_ij[:, 1], h_arr.spring_rest,
                  h_arr.spring_k, h_arr.spring_kind)
    return b


def chain(masses, ks, rest: float = 0.005) -> ParticleSystemBuilder:
    """Free 1-D chain along x: particle masses (n,) kg, link stiffnesses (n-1,) N/m."""
    b = ParticleSystemBuilder()
    n = len(masses)
    b.add_particles(np.stack([np.arange(n) * rest, np.zeros(n), np.zeros(n)], axis=1), masses)
    b.add_springs(np.arange(n - 1), np.arange(1, n), rest, ks, SpringType.STRETCH_COURSE)
    return b


# -- theory ----------------------------------------------------------------------------

def theory_dt(arrays) -> float:
    """Gershgorin bound of knit.particles.stable_dt: min_i sqrt(2 m_i / sum_j k_ij)."""
    return stable_dt(arrays.mass, arrays.spring_ij, arrays.spring_k, fixed=arrays.fixed)


def exact_dt(arrays) -> float:
    """2 / omega_max with omega_max^2 the top eigenvalue of M^-1 K, K linearised at
    the rest shape (block k n n^T per spring); free particles only."""
    n = len(arrays.mass)
    K = np.zeros((3 * n, 3 * n))
    x = arrays.x
    for (i, j), k in zip(arrays.spring_ij, arrays.spring_k):
        d = x[j] - x[i]
        block = k * np.outer(d, d) / (d @ d)
        for a, b_, s in ((i, i, 1), (j, j, 1), (i, j, -1), (j, i, -1)):
            K[3 * a:3 * a + 3, 3 * b_:3 * b_ + 3] += s * block
    free = np.repeat(~arrays.fixed, 3)
    s = 1.0 / np.sqrt(np.repeat(arrays.mass, 3))[free]
    w2 = np.linalg.eigvalsh(s[:, None] * K[np.ix_(free, free)] * s[None, :]).max()
    return 2.0 / math.sqrt(w2) if w2 > 0 else math.inf


def euler_horizon_dt(omega: float, horizon: float) -> float:
    """Explicit Euler's largest dt surviving the criterion on one mode: energy grows
    by (1 + omega^2 dt^2) a step, so (1 - WARMUP) T/dt ln(1 + omega^2 dt^2) = ln GROWTH."""
    lo, hi = 1e-12, 2.0 / omega
    f = lambda dt: (1 - WARMUP) * horizon / dt * math.log1p((omega * dt) ** 2) - math.log(GROWTH)
    for _ in range(200):
        mid = math.sqrt(lo * hi)
        lo, hi = (mid, hi) if f(mid) < 0 else (lo, mid)
    return lo


# -- measurement ------------------------------------------------------------------------

class Bench:
    """One ParticleModel at fixed capacity, refilled per system (Taichi specialises
    kernels per field, so one set of fields means one compile)."""

    def __init__(self, capacity_particles: int, capacity_springs: int):
        self.model = ParticleModel(capacity_particles, capacity_springs)
        self.integrators = {name: Integrator(m) for name, m in NAMES.items()}
        self.builder = None

    def load(self, builder: ParticleSystemBuilder, seed: int = 0) -> None:
        self.builder = builder
        self.model.refill(builder)
        h = self.model.host
        rng = np.random.default_rng(seed)
        self.x0 = h.x + AMPLITUDE * h.spring_rest.min() * rng.uniform(-1, 1, h.x.shape)
        self.v0 = np.zeros_like(h.x)

    def run(self, method: str, dt: float, horizon: float, record: bool = False):
        """Simulate from the start state for `horizon` s. Returns (stable, times, energies)."""
        m, integ = self.model, self.integrators[method]
        m.set_state(self.x0, self.v0)
        steps = max(1, math.ceil(horizon / dt))
        every = 1 if record or steps <= 400 else steps // 400
        warm = max(1, int(WARMUP * steps))
        e_ref = total_energy(m)
        times, energies = [0.0], [e_ref]
        done = 0
        while done < steps:
            chunk = min(every, steps - done)
            integ.run(m, dt, chunk, gravity=NO_GRAVITY)
            done += chunk
            v = m.velocities()
            e = total_energy(m, v=v)
            times.append(done * dt), energies.append(e)
            if not math.isfinite(e) or not np.all(np.isfinite(v)):
                return False, times, energies
            if done <= warm:
                e_ref = max(e_ref, e)
            elif e > GROWTH * e_ref:
                return False, times, energies
        return True, times, energies

    def dt_max(self, method: str, guess: float, horizon: float) -> float:
        """Largest stable dt: bracket around `guess`, then bisect in log dt."""
        lo, hi = guess / 2, guess * 2
        for _ in range(30):
            if self.run(method, lo, horizon)[0]:
                break
            hi, lo = lo, lo / 2
        else:
            return 0.0
        for _ in range(30):
            if not self.run(method, hi, horizon)[0]:
                break
            lo, hi = hi, hi * 2
        while hi / lo > 1 + REL_TOL:
            mid = math.sqrt(lo * hi)
            lo, hi = (mid, hi) if self.run(method, mid, horizon)[0] else (lo, mid)
        return lo


def measure(bench: Bench, builder: ParticleSystemBuilder) -> dict:
    """All three integrators' limits on one system, with its bounds."""
    bench.load(builder)
    a = bench.model.host
    th, ex = theory_dt(a), exact_dt(a)
    horizon = HORIZON_STEPS * th
    ee_guess = euler_horizon_dt(2.0 / ex, horizon)
    out = {"dt_theory": th, "dt_exact": ex, "horizon": horizon,
           "dt_euler_horizon_theory": ee_guess, "edge": float(a.spring_rest.min())}
    for name in NAMES:
        out[name] = bench.dt_max(name, ee_guess if name == "explicit_euler" else th, horizon)
    return out


def energy_series(bench: Bench, builder: ParticleSystemBuilder, periods: int = 400) -> dict:
    """Energy over time at 0.5 and 0.9 of the bound: Verlet, and explicit Euler at 0.5."""
    bench.load(builder, seed=1)
    th = theory_dt(bench.model.host)
    duration = periods * th
    runs = {}
    for name, frac in (("verlet", 0.5), ("verlet", 0.9), ("explicit_euler", 0.5)):
        ok, t, e = bench.run(name, frac * th, duration, record=True) if name == "verlet" else \
            _run_until_blowup(bench, name, frac * th, duration)
        e = np.asarray(e)
        runs[f"{name}_{frac}"] = {
            "method": name, "fraction_of_bound": frac, "dt": frac * th, "stable": bool(ok),
            "t": [float(v) for v in t], "energy": [float(v) if math.isfinite(v) else None for v in e],
            "max_relative_drift": float(np.nanmax(np.abs(e[np.isfinite(e)] / e[0] - 1)))}
    return {"system": "narrowed tube, h = w", "dt_theory": th, "duration": duration, "runs": runs}


def _run_until_blowup(bench, name, dt, duration):
    """Record explicit Euler step by step until its energy passes 1e6 x E0."""
    m, integ = bench.model, bench.integrators[name]
    m.set_state(bench.x0, bench.v0)
    t, e = [0.0], [total_energy(m)]
    for s in range(1, math.ceil(duration / dt) + 1):
        integ.step(m, dt, gravity=NO_GRAVITY)
        t.append(s * dt), e.append(total_energy(m))
        if not math.isfinite(e[-1]) or e[-1] > 1e6 * e[0]:
            return False, t, e
    return True, t, e


# -- the map -----------------------------------------------------------------------------

def run_stability(quick: bool, out_dir: Path, progress: bool = True) -> dict:
    """Measure the map, write stability.json and stability.png into out_dir (atomically)."""
    from tqdm import tqdm
    from knit.config import Scene
    scene = Scene()
    w, c = scene.gauge.wale_spacing, scene.gauge.course_spacing
    mass = 0.5 * scene.material.areal_density * w * c
    ks = [10.0, 100.0, 1000.0] if quick else [1.0, 3.0, 10.0, 30.0, 100.0, 300.0, 1000.0, 3000.0, 1e4]
    hs = [w * f for f in ((1.0, 0.3, 0.1) if quick else (1.0, 0.5, 0.25, 0.1, 0.05, 0.025))]
    systems = [two_particle_spring(k, mass) for k in ks] + [narrowed_tube(h, scene=scene) for h in hs]
    bench = Bench(max(s.particle_count for s in systems), max(s.spring_count for s in systems))
    results = []
    for s in tqdm(systems + [None], desc="stability map", unit="system", disable=not progress):
        results.append(measure(bench, s) if s is not None else
                       energy_series(bench, systems[len(ks)], periods=200 if quick else 800))
    energy = results.pop()
    stiff, edge = results[:len(ks)], results[len(ks):]
    data = {"integrators": {}, "energy": energy, "criterion": CRITERION,
            "stiffness_system": f"two particles of {mass:.3g} kg, one spring; theory exact",
            "edge_system": "closed cuboid tube (8 x 3 vertices, two layers), two cells narrowed "
                           "to h; default material; raw lumped masses (no floor)",
            "horizon_steps_at_bound": HORIZON_STEPS, "quick": bool(quick)}
    for name in NAMES:
        euler = name == "explicit_euler"
        data["integrators"][name] = {
            "stiffness": ks,
            "dt_max_measured": [r[name] for r in stiff],
            "dt_max_theory": [0.0 if euler else r["dt_theory"] for r in stiff],
            "dt_max_exact": [0.0 if euler else r["dt_exact"] for r in stiff],
            "edge": [r["edge"] for r in edge],
            "narrow_cell_width": hs,
            "dt_max_measured_edge": [r[name] for r in edge],
            "dt_max_theory_edge": [0.0 if euler else r["dt_theory"] for r in edge],
            "dt_max_exact_edge": [0.0 if euler else r["dt_exact"] for r in edge],
        }
        if euler:
            data["integrators"][name]["dt_max_horizon_theory"] = [r["dt_euler_horizon_theory"] for r in stiff]
            data["integrators"][name]["dt_max_horizon_theory_edge"] = [r["dt_euler_horizon_theory"] for r in edge]
            data["integrators"][name]["note"] = ("unstable for every dt > 0; measured = largest dt "
                                                 "surviving the horizon, shrinks like 1/T")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    atomic_write(out_dir / "stability.json", lambda p: p.write_text(json.dumps(data, indent=2)))
    atomic_write(out_dir / "stability.png", lambda p: plot(data, p))
    return data


def plot(data: dict, path: Path) -> None:
    """Three panels: dt_max vs k, dt_max vs shortest edge, Verlet energy over time."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(1, 3, figsize=(15, 4.5))
    colors = {"explicit_euler": "tab:red", "symplectic_euler": "tab:blue", "verlet": "tab:green"}
    marks = {"explicit_euler": "v", "symplectic_euler": "s", "verlet": "o"}
    ig = data["integrators"]
    for panel, xs, suffix, label in ((ax[0], "stiffness", "", "spring stiffness k (N/m)"),
                                     (ax[1], "edge", "_edge", "shortest spring (m)")):
        v = ig["verlet"]
        panel.plot(v[xs], v["dt_max_theory" + suffix], "k-", label="theory sqrt(2m/sum k)")
        panel.plot(v[xs], v["dt_max_exact" + suffix], "k:", label="exact 2/omega_max")
        e = ig["explicit_euler"]
        panel.plot(e[xs], e["dt_max_horizon_theory" + suffix], "--", color="tab:red", alpha=0.6,
                   label="explicit Euler, horizon closed form")
        for name, r in ig.items():
            panel.plot(r[xs], r["dt_max_measured" + suffix], marks[name], color=colors[name],
                       mfc="none", ms=8, label=f"{name} measured")
        panel.set_xscale("log"), panel.set_yscale("log")
        panel.set_xlabel(label), panel.set_ylabel("largest stable dt (s)")
        panel.grid(True, which="both", alpha=0.3)
    ax[0].legend(fontsize=7)
    ax[0].set_title("dt_max vs stiffness (2 particles)")
    ax[1].set_title("dt_max vs shortest edge (cuboid tube)")
    en = data["energy"]
    for key, r in en["runs"].items():
        e = np.array([np.nan if x is None else x for x in r["energy"]])
        ax[2].plot(r["t"], e / e[0], label=f"{key} (dt = {r['fraction_of_bound']} x bound)",
                   color=colors[r["method"]], alpha=1.0 if r["fraction_of_bound"] == 0.9 else 0.6)
    ax[2].set_yscale("log"), ax[2].set_ylim(0.5, 1e3)
    ax[2].set_xlabel("time (s)"), ax[2].set_ylabel("E / E0")
    ax[2].set_title("energy over time"), ax[2].legend(fontsize=7)
    ax[2].grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, format="png", dpi=90)
    plt.close(fig)


# -- command line -----------------------------------------------------------------------

PREVIEW_SCENE = "assets/scenes/preview.toml"


def add_parser(subparsers):
    """Register `stability [--quick] [--soak [--soak-frames N]] [--no-map] --out DIR`."""
    from knit.cli import _non_negative_int, _positive_int
    s = subparsers.add_parser("stability", help="map the integrators' largest stable time step; "
                                                "--soak: a long random-posing run")
    s.add_argument("--quick", action="store_true", help="fewer points (under a minute)")
    s.add_argument("--out", default="out/stability", help="folder for stability.json and .png")
    s.add_argument("--soak", action="store_true",
                   help="also soak: N frames of seeded random mouse-like posing on a small "
                        "garment (stability.json 'soak', stability_soak.png)")
    s.add_argument("--soak-frames", type=_positive_int, default=10_000,
                   help="frames of the soak (default 10000; the first 3100 are rendered)")
    s.add_argument("--soak-scene", default=PREVIEW_SCENE,
                   help=f"scene of the soak (default {PREVIEW_SCENE})")
    s.add_argument("--seed", type=_non_negative_int, default=0, help="seed of the soak's posing")
    s.add_argument("--failure", action="store_true",
                   help="also chart where the hybrid fails: the near-rigid layer's error and "
                        "the collision's penetration against the clip's speed and the "
                        "substeps (stability.json 'near_rigid', 'collision'; "
                        "stability_failure.png; several minutes, --quick: speeds 1x and 3x)")
    s.add_argument("--no-map", action="store_true",
                   help="skip the map (with --soak: keep the map already in stability.json)")
    return s


def cmd(args) -> int:
    from knit.cli import UsageError, init_taichi
    from knit.export import OutputError
    if args.no_map and not (args.soak or args.failure):
        raise UsageError("--no-map: nothing to do without --soak or --failure")
    scene = None
    if args.soak:
        from knit.config import load_scene
        scene = load_scene(args.soak_scene)            # SceneError before anything runs
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise OutputError(f"{out}: exists and is not a folder")
    if not out.parent.is_dir() and out.parent != Path("out"):
        raise OutputError(f"{out}: folder {out.parent} does not exist")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise OutputError(f"{out}: cannot create folder ({e.strerror})") from None
    if not os.access(out, os.W_OK):
        raise OutputError(f"{out}: folder is not writable")
    init_taichi("cpu")
    progress = os.environ.get("KNITSIM_PROGRESS") != "0"
    if not args.no_map:
        data = run_stability(args.quick, out, progress=progress)
        for name, r in data["integrators"].items():
            ratio = [m / t for m, t in zip(r["dt_max_measured"], r["dt_max_theory"]) if t > 0]
            tail = (f"measured/theory {min(ratio):.3f}-{max(ratio):.3f}" if ratio
                    else "unstable for any dt (finite-horizon limit only)")
            print(f"{name}: {tail}")
        print(f"-> {out / 'stability.json'}, {out / 'stability.png'}")
    if args.failure:
        run_failure_stage(out, quick=args.quick, progress=progress)
        print(f"-> {out / 'stability.json'} (near_rigid, collision), "
              f"{out / 'stability_failure.png'}")
    if args.soak:
        soak = run_soak_stage(scene, out, frames=args.soak_frames, seed=args.seed,
                              progress=progress)
        print(soak_summary(soak))
        print(f"-> {out / 'stability.json'} (soak), {out / 'stability_soak.png'}")
    return 0


def merge_into_json(path: Path, **entries) -> dict:
    """Set entries in the JSON object at path (its other keys kept; a missing or
    unreadable file starts empty), written atomically; returns the object."""
    try:
        data = json.loads(path.read_text())
        data = data if isinstance(data, dict) else {}
    except (OSError, ValueError):
        data = {}
    data.update(entries)
    atomic_write(path, lambda p: p.write_text(json.dumps(data, indent=2)))
    return data


def run_failure_stage(out_dir: Path, *, quick: bool, progress: bool = True) -> dict:
    """knit.failure_maps on the preview garment, into stability.json (the rest
    of the file kept) and stability_failure.png."""
    from tqdm import tqdm
    from knit import failure_maps as fm
    from knit.config import load_scene
    scene = load_scene(PREVIEW_SCENE)
    speeds = (1.0, 3.0) if quick else fm.SPEEDS
    with tqdm(total=fm.runs(speeds), desc="stability failure maps", unit="run",
              disable=not progress) as bar:
        near = fm.near_rigid_map(scene, speeds=speeds, progress=bar)
        coll = fm.collision_map(scene, speeds=speeds, progress=bar)
    data = merge_into_json(Path(out_dir) / "stability.json", near_rigid=near, collision=coll)
    fm.plot(near, coll, Path(out_dir) / "stability_failure.png")
    for speed, a, b in zip(speeds, near["without_promotion"]["dev_p99"],
                           near["with_promotion"]["dev_p99"]):
        print(f"near-rigid at {speed:g}x: floating edges p99 {a * 100:.1f} % without "
              f"promotion, {b * 100:.1f} % with")
    for n, row in zip(coll["substeps"], coll["share_over_1mm"]):
        print(f"collision, {n} substeps: vertices > 1 mm inside "
              + ", ".join(f"{s * 100:.3f} % at {v:g}x" for v, s in zip(speeds, row)))
    return data


def run_soak_stage(scene, out_dir: Path, *, frames: int, seed: int = 0, progress: bool = True,
                   **kwargs) -> dict:
    """Run the soak (knit.soak) and write it into out_dir/stability.json under
    "soak" (the rest of the file kept) and out_dir/stability_soak.png."""
    from knit.soak import plot_soak, run_soak
    soak = run_soak(scene, frames=frames, seed=seed, progress=progress, **kwargs)
    merge_into_json(Path(out_dir) / "stability.json", soak=soak)
    atomic_write(Path(out_dir) / "stability_soak.png", lambda p: plot_soak(soak, p))
    return soak


def soak_summary(soak: dict) -> str:
    """Two lines for the terminal: the figures against their bounds, and the verdict."""
    r, m, b = soak["results"], soak["memory"], soak["bounds"]
    fmt = lambda v, f: "n/a" if v is None else format(v, f)
    failed = [k for k, ok in soak["checks"].items() if not ok]
    return (f"soak: {soak['frames']} frames, {r['gestures']} drags, {r['failed_frames']} failed "
            f"frames (first {r['first_failure_frame']}); max speed "
            f"{fmt(r['max_speed_m_s'], '.2f')} m/s (bound {b['max_speed_m_s']:g}, body "
            f"{fmt(r['max_body_speed_m_s'], '.2f')}), max stretch {fmt(r['max_stretch'], '.3f')} "
            f"(bound {b['max_stretch']:g}), 99.9th-percentile stretch "
            f"{fmt(r.get('stretch_p999'), '.3f')} (bound {b.get('stretch_p999', 2):g}), energy growth {fmt(r['energy_growth'], '.2f')} (bound "
            f"{b['energy_growth']:g}), guard recoveries {r['guard_recoveries']}\n"
            f"soak memory: RSS +{fmt(m['rss_growth_mb'], '.1f')} MB over {m['rendered_frames']} "
            f"rendered frames, bare GGUI +{fmt(m['ggui_baseline_growth_mb'], '.1f')} MB, excess "
            f"{fmt(m['excess_over_ggui_mb'], '.1f')} MB (limit {b['memory_excess_mb']:g}); "
            + ("passed" if not failed else f"FAILED: {', '.join(failed)}"
               + (f" (first: {r['failures'][0]['problem']})" if r["failures"] else "")))
