"""The command line: `python main.py [demo|export|info|bench] ...`.

Exit codes: 0 success; 2 bad input (one line on stderr,
`knitsim: error: <file or option>: <what is wrong>`, nothing written);
1 internal error (set KNITSIM_DEBUG=1 for the traceback).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

os.environ.setdefault("TI_SKIP_VERSION_CHECK", "ON")


from knit.taichi_setup import quiet_stdout as _quiet_stdout  # noqa: E402

with _quiet_stdout():
    import taichi  # noqa: F401,E402

ROOT = Path(__file__).resolve().parent.parent


class UsageError(ValueError):
    """Bad command-line input; str() is the one-line message."""


class _Parser(argparse.ArgumentParser):
    def error(self, message):
        raise UsageError(message)


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WxH, e.g. 960x540, got '{text}'") from None
    if not (60 <= w <= 7680 and 60 <= h <= 4320):
        raise argparse.ArgumentTypeError(f"size {w}x{h} out of range (60-7680 x 60-4320)")
    if w % 2 or h % 2:
        raise argparse.ArgumentTypeError(f"size {w}x{h}: width and height must be even (H.264)")
    return w, h


def _whole_number(minimum: int):
    """argparse type: an int >= minimum, with a one-line message otherwise."""
    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a whole number, got '{text}'") from None
        if v < minimum:
            raise argparse.ArgumentTypeError(f"must be >= {minimum}, got {v}")
        return v
    return parse


_positive_int = _whole_number(1)
_non_negative_int = _whole_number(0)


def _positive_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got '{text}'") from None
    if not (v > 0 and v < 1000):
        raise argparse.ArgumentTypeError(f"must be in (0, 1000), got {text}")
    return v


def _budget_ms(text: str) -> float:
    from knit.budget import parse_budget_ms
    try:
        return parse_budget_ms(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def _ratios(text: str) -> tuple[float, float, float]:
    """--ratios T,F,L: three non-negative shares summing to 1 (within 1e-6)."""
    from knit.config import ratios_problem
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected three numbers tight,floating,loose such as 0.35,0.30,0.35, got {text!r}")
    problem = ratios_problem(values)
    if problem:
        raise argparse.ArgumentTypeError(f"{problem} ({text!r})")
    return tuple(values)


def make_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="knitsim", description="Real-time knitwear simulation on a moving mannequin.")
    sub = p.add_subparsers(dest="command", parser_class=_Parser)
    p.set_defaults(command="demo")

    def common(sp):
        sp.add_argument("--scene", help="scene TOML file (default assets/scenes/sweater.toml)")
        sp.add_argument("--motion", help="motion clip name or TOML file (default: the scene's)")
        sp.add_argument("--arch", default="auto", choices=["auto", "cpu", "cuda", "vulkan"],
                        help="Taichi compute device; auto: CUDA if present, else CPU")
        sp.add_argument("--substeps", type=_positive_int, help="override the automatic substeps")

    def layered(sp):
        sp.add_argument("--ratios", type=_ratios, metavar="T,F,L",
                        help="shares of the tight, floating and loose layers, summing to 1 "
                             "(default: the scene's, 0.35,0.30,0.35; 1,0,0 is full physics)")

    def knit(sp):
        sp.add_argument("--pattern", help="stitch chart: a name in assets/patterns/ or a file "
                                          "(default: the scene's)")

    def look(sp):
        sp.add_argument("--view", default="both",
                        choices=["yarn", "surface", "both", "layers", "mesh"],
                        help="draw the yarn tubes, the garment surface, both (default), "
                             "the surface coloured by layer (tight blue, floating amber, loose "
                             "red), or the simulation mesh's edges (the adaptive one with --remesh)")
        sp.add_argument("--yarn-budget", type=_positive_int, default=600_000,
                        help="triangles of yarn tube per frame (level of detail)")

    def remeshed(sp):
        sp.add_argument("--remesh", action="store_true",
                        help="simulate on the adaptive mesh (knit/adaptive.py), remeshed after "
                             "the calibration pass and every [remesh] every frames (the same "
                             "as the scene's [remesh] enabled = true)")

    def budgeted(sp):
        sp.add_argument("--budget-ms", type=_budget_ms, metavar="B",
                        help="simulation ms per frame to meet: the layer proportions (and "
                             "remeshing) are chosen from the measured speed-accuracy front "
                             "for the least error within B, and adapted as frames get dearer")
        sp.add_argument("--front", metavar="FILE",
                        help="with --budget-ms: the front to choose from (a bench --suite "
                             "accuracy bench.json; default: the last one measured, cached)")

    def video(sp, default_out):
        sp.add_argument("--frames", type=_positive_int, default=None,
                        help="frames to simulate (export: 90; window: until closed)")
        sp.add_argument("--out", default=default_out, help="output .mp4, .gif or folder (png)")
        sp.add_argument("--size", type=_size, help="picture size WxH (default: the scene's)")
        sp.add_argument("--fps", type=_positive_float, help="video frame rate (default: the scene's)")

    d = sub.add_parser("demo", help="live window with a display, else a headless video")
    common(d)
    layered(d)
    knit(d)
    look(d)
    video(d, "out/demo.mp4")
    budgeted(d)
    remeshed(d)
    d.add_argument("--max-frames", dest="frames", type=_positive_int,
                   help="window: quit after N frames (the same as --frames)")
    d.add_argument("--headless", action="store_true", help="export a video even with a display")
    d.add_argument("--screenshot", help="window: save the last frame to this PNG")
    d.add_argument("--log-json", help="window: write a per-frame record (timings, pose, "
                                      "layers) to this JSON file on exit")
    e = sub.add_parser("export", help="render a headless video or image sequence")
    common(e)
    layered(e)
    knit(e)
    look(e)
    video(e, "out/export.mp4")
    budgeted(e)
    remeshed(e)
    m = sub.add_parser("mesh", help="export the yarn, garment surface or body mesh of a frame")
    common(m)
    layered(m)
    knit(m)
    m.add_argument("--what", default="yarn", choices=["yarn", "surface", "body"])
    m.add_argument("--out", required=True, help="output .obj, .ply or .glb")
    m.add_argument("--frame", type=_non_negative_int, default=0,
                   help="frame to export (0: the garment at rest on the body)")
    y = sub.add_parser("yarn", help="export the yarn centrelines of a frame as .npz")
    common(y)
    layered(y)
    knit(y)
    y.add_argument("--out", required=True, help="output .npz")
    y.add_argument("--frame", type=_non_negative_int, default=0,
                   help="frame to export (0: the garment at rest on the body)")
    i = sub.add_parser("info", help="counts and time step of a scene")
    common(i)
    layered(i)
    i.add_argument("--json", action="store_true", help="print JSON")
    i.add_argument("--remesh", action="store_true",
                   help="remesh the garment adaptively after the calibration pass and "
                        "report it (vertices, largest F, smallest angle, mass change, ms)")
    b = sub.add_parser("bench", help="measure speed")
    common(b)
    layered(b)
    b.add_argument("--suite", default="core", choices=["core", "layers", "accuracy"],
                   help="core: full physics against Taichi's cloth demo; layers: the "
                        "hybrid frame against full physics on the same mesh; accuracy: "
                        "speed against accuracy (reference, ratios, scaling, peers)")
    b.add_argument("--quick", action="store_true",
                   help="accuracy: the preview garment and a short clip (under 90 s)")
    b.add_argument("--out", default="out/bench", help="folder for bench.json")
    b.add_argument("--frames", type=_positive_int, default=30,
                   help="frames to time (core: pairs of one frame and the peer)")
    b.add_argument("--remesh", action="store_true",
                   help="core: full physics on the adaptive mesh; layers: the hybrid on the "
                        "adaptive mesh against full physics on the loop lattice")
    from knit import stability
    stability.add_parser(sub)
    from knit import illustrate
    illustrate.add_parser(sub)
    return p


# Taichi's compiled-kernel cache (~/.cache/taichi). Its default 100 MB fills up
# (a bench, the tests and the demo use different kernels, ~2,000 files) and
# its LRU cleaning then evicts the demo's kernels: a later start compiles them
# again mid-run, a 2-6 s stall at the layers' takeover and at the first loose
# vertex, against about 1 s when they load from the cache.
OFFLINE_CACHE_BYTES = 1 << 30


def opt_level() -> int:
    """Taichi's opt_level: $KNITSIM_OPT_LEVEL, else Taichi's default, 1.

    The tests run at 0 (tests/conftest.py sets it, for their subprocesses too):
    a new simulation compiles its kernels for its own fields (a template kernel
    is instantiated per field), and at 0 in about half the time (preview
    sweater at full physics, cold cache: first frame 4.2-5.1 s against
    9.1-9.3 s). The command line keeps 1: `bench --suite core` measured ours
    at 101.5 ns per particle-substep at 0 against 66.4 ns at 1, one run each
    on a loaded machine (AMD EPYC, 2 cores), where 6 alternating frame-time
    rounds in one process had given 0.91x."""
    value = os.environ.get("KNITSIM_OPT_LEVEL", "1")
    if value not in ("0", "1", "2", "3"):
        raise UsageError(f"KNITSIM_OPT_LEVEL: {value!r} is not 0, 1, 2 or 3")
    return int(value)


def substep_unroll() -> int:
    """Substeps per launch of a frame's substep kernel: $KNITSIM_UNROLL, else
    knit.sim.UNROLL (2). The tests run 1 (tests/conftest.py): a new simulation
    compiles its substep kernel for its own fields, and with 1 it compiles one
    kernel of one step instead of two (2 steps, and 1 for an odd remainder),
    2.5-3.5 s less per full-physics simulation on a cold cache; the frames are
    the same bit for bit (tests/test_padded.py)."""
    from knit.sim import UNROLL
    value = os.environ.get("KNITSIM_UNROLL", str(UNROLL))
    if value not in ("1", "2", "4"):
        raise UsageError(f"KNITSIM_UNROLL: {value!r} is not 1, 2 or 4")
    return int(value)


def init_taichi(arch: str):
    """ti.init on the requested device; auto never picks the software Vulkan
    device for compute (it is slower than the CPU here). Taichi's own banner is
    dropped, so stdout carries only our output (`info --json | jq` works)."""
    if arch == "cuda" and not _has_cuda():
        raise UsageError("--arch: cuda is not available on this machine (no NVIDIA device)")
    level = opt_level()
    substep_unroll()                    # a bad value is an error before Taichi starts
    with _quiet_stdout():
        import taichi as ti
        from knit.taichi_setup import short_debug_info
        short_debug_info()
        if arch == "auto":
            chosen = ti.cuda if _has_cuda() else ti.cpu
        else:
            chosen = {"cpu": ti.cpu, "cuda": ti.cuda, "vulkan": ti.vulkan}[arch]
        ti.init(arch=chosen, default_fp=ti.f32, offline_cache=True, log_level=ti.WARN,
                random_seed=0, offline_cache_max_size_of_files=OFFLINE_CACHE_BYTES,
                opt_level=level)
    actual = ti.lang.impl.current_cfg().arch
    if arch in ("cuda", "vulkan") and actual != chosen:
        raise UsageError(f"--arch: {arch} is not available on this machine")
    return actual


def _has_cuda() -> bool:
    """An NVIDIA device node exists (the Linux taichi wheels are built with CUDA).
    Asking Taichi's core instead makes it print a libcuda warning at exit."""
    return os.path.exists("/dev/nvidia0") or os.path.exists("/dev/nvidiactl")


def _load(args):
    """Scene, clip and (where the command knits) the chart, all checked before
    any simulation starts."""
    from knit.config import load_scene
    from knit.motion import load_clip
    scene = load_scene(args.scene)
    clip = load_clip(args.motion or scene.motion)
    if getattr(args, "pattern", None):
        scene.pattern = args.pattern
    if getattr(args, "budget_ms", None) and getattr(args, "ratios", None):
        raise UsageError("--budget-ms: it chooses the layer proportions; leave out --ratios")
    if getattr(args, "ratios", None):
        scene.layers.ratios = list(args.ratios)
    if getattr(args, "remesh", False):          # --remesh: as the scene's [remesh] enabled
        scene.remesh.enabled = True
    if hasattr(args, "pattern"):
        from knit.chart import pattern_chart
        args.chart = pattern_chart(scene.pattern)
    return scene, clip


def _has_display() -> bool:
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def cmd_info(args) -> int:
    scene, clip = _load(args)
    init_taichi(args.arch)
    from knit.sim import KnitSim
    # --remesh: the sim remeshes itself after the calibration pass; info says how
    sim = KnitSim(scene, clip, substeps=args.substeps, remesh=scene.remesh.enabled)
    info = sim.info()
    if args.json:
        print(json.dumps(info))
    else:
        for k, v in info.items():
            print(f"{k:>10}: {v}")
    return 0


def cmd_export(args, default_out: str) -> int:
    from knit.export import FrameWriter, check_output, output_kind
    scene, clip = _load(args)
    out = Path(args.out)
    output_kind(out)
    check_output(out, create_parent=(out.parent == Path("out")))   # our own output folder
    size = args.size or (scene.render.width, scene.render.height)
    if args.fps:
        scene.simulation.fps = args.fps       # one video frame is one simulated frame
    fps = scene.simulation.fps
    front = _front_file(args)
    arch = init_taichi(args.arch)
    from tqdm import tqdm
    from knit.session import Session
    front = _budget_front(args, front, scene, arch.name)
    session = Session(scene, clip, size=size, show_window=False, substeps=args.substeps,
                      view=args.view, chart=args.chart, yarn_budget=args.yarn_budget,
                      remesh=scene.remesh.enabled)
    if front is not None:
        session.start_budget(front, args.budget_ms, log=tqdm.write)
    session.sim.warm_up()          # compiled now: the per-frame figures hold no compile
    t0 = time.perf_counter()
    try:
        with FrameWriter(out, fps, size) as writer:
            for _ in tqdm(range(args.frames or 90), desc="knitsim export", unit="frame",
                          disable=os.environ.get("KNITSIM_PROGRESS") == "0"):
                session.advance()
                writer.write(session.render_frame())
    finally:
        session.close()
    wall = time.perf_counter() - t0
    t = session.sim.times.per_frame()
    print(f"wrote {out} ({writer.count} frames, {size[0]}x{size[1]}, {fps:g} fps)")
    print(f"simulation: {t['physics']:.1f} ms/frame physics ({session.sim.substeps} substeps, "
          f"{session.sim.particle_count} particles), {t['collision']:.1f} ms/frame contacts, "
          f"{session.render_ms():.1f} ms/frame render, "
          f"{writer.count / wall:.1f} frames/s overall")
    if session.budget is not None:
        print(session.budget.summary())
    if session.sim.mesh is not None:
        r = session.sim.remesh_record()
        print(f"remesh: {r['vertices_uniform']} -> {r['vertices_adaptive']} vertices "
              f"({r['substeps']} substeps); {r['remeshes']} remeshes between frames, "
              f"{r['remesh_ms_avg']:.0f} ms each, {100 * r['share']:.1f} % of the frame time")
    return 0


def _front_file(args):
    """--front, read and checked before any simulation (a bad one exits 2)."""
    if not getattr(args, "budget_ms", None):
        if getattr(args, "front", None):
            raise UsageError("--front: applies with --budget-ms only")
        return None
    if not args.front:
        return None
    from knit.budget import FrontError, load_front
    try:
        return load_front(args.front)
    except FrontError as e:
        raise UsageError(f"--front: {e}") from None


def _budget_front(args, front, scene, arch: str):
    """With --budget-ms: the front (--front, the cached one, or a quick one
    measured now), and the ratios the simulation is built with."""
    if not getattr(args, "budget_ms", None):
        return None
    from knit import budget
    if front is None:
        front = budget.resolve_front(None, arch, log=lambda m: print(m, file=sys.stderr),
                                     measure=lambda: budget.measure_quick_front(arch))
    scene.layers.ratios = list(budget.build_ratios(front.candidates, scene.layers.ratios))
    return front


def cmd_demo(args) -> int:
    if args.headless or not _has_display():
        if not args.headless:
            print("knitsim: no display found; rendering the demo headless")
        if args.screenshot or args.log_json:
            print("knitsim: --screenshot and --log-json apply to the window only; ignored")
        return cmd_export(args, "out/demo.mp4")
    scene, clip = _load(args)
    size = args.size or (scene.render.width, scene.render.height)
    from knit.export import check_file_output
    for flag, value, suffix in (("--screenshot", args.screenshot, ".png"),
                                ("--log-json", args.log_json, ".json")):
        if value:
            path = Path(value)
            if path.suffix.lower() != suffix:
                raise UsageError(f"{flag}: {path}: must be a {suffix} file")
            check_file_output(path, create_parent=(path.parent == Path("out")))
    front = _front_file(args)
    arch = init_taichi(args.arch)
    from knit.session import Session
    front = _budget_front(args, front, scene, arch.name)
    session = Session(scene, clip, size=size, show_window=True, substeps=args.substeps,
                      view=args.view, chart=args.chart, yarn_budget=args.yarn_budget,
                      remesh=scene.remesh.enabled)
    if front is not None:
        session.start_budget(front, args.budget_ms)
    try:
        session.run_window(max_frames=args.frames, screenshot=args.screenshot,
                           log_json=args.log_json)
    finally:
        session.close()
    return 0


MESH_FORMATS = (".obj", ".ply", ".glb")


def _frame_state(args, scene, clip, tubes: bool):
    """The simulation advanced to --frame, and the yarn geometry on it (with
    tubes for every loop when `tubes`, else only the centrelines)."""
    init_taichi(args.arch)
    from knit.sim import KnitSim
    from knit.yarn import YarnGeometry
    from tqdm import tqdm
    sim = KnitSim(scene, clip, substeps=args.substeps, remesh=scene.remesh.enabled)
    # every loop tessellated (160 triangles a loop: the coarsest level and
    # upgrades), with no camera to cull by: an export is not a frame budget
    budget = 160 * sim.garment.loop_count if tubes else 1
    yg = YarnGeometry(sim.garment, args.chart, scene.gauge, budget_triangles=budget,
                      base_color=scene.render.garment_color)
    if sim.mesh is not None:           # on the adaptive mesh: embedded at rest, re-embedded at remeshes
        yg.remesh(sim.remesher, sim.mesh, sim.rest_x, sim.lattice_rest_x)
        sim.remesh_hooks.append(lambda s, x_old: yg.remesh(s.remesher, s.mesh, s.model.positions(), x_old))
    for _ in tqdm(range(args.frame), desc="knitsim simulate", unit="frame",
                  disable=os.environ.get("KNITSIM_PROGRESS") == "0" or args.frame == 0):
        sim.step()
    yg.update(sim.model.x)
    return sim, yg


def cmd_mesh(args) -> int:
    from knit.export import OutputError, atomic_write, check_output
    out = Path(args.out)
    if out.suffix.lower() not in MESH_FORMATS:
        raise OutputError(f"{out}: unknown mesh format '{out.suffix}' (use .obj, .ply or .glb)")
    check_output(out, create_parent=(out.parent == Path("out")))
    scene, clip = _load(args)
    import trimesh
    sim, yg = _frame_state(args, scene, clip, tubes=args.what == "yarn")
    if args.what == "yarn":
        m = yg.mesh_numpy()
        mesh = trimesh.Trimesh(m["vertices"], m["faces"], vertex_normals=m["normals"],
                               vertex_colors=(np.clip(m["colors"], 0, 1) * 255).astype(np.uint8),
                               process=False)
    elif args.what == "surface":
        x = sim.model.positions()
        mesh = trimesh.Trimesh(x[sim.vertex_count:], sim.faces, process=False)   # the current mesh
    else:
        mesh = trimesh.Trimesh(sim.body_vertices(), sim.avatar.rest_mesh()[1], process=False)
    atomic_write(out, lambda p: mesh.export(str(p), file_type=out.suffix.lower()[1:]))
    print(f"wrote {out} ({args.what}, frame {args.frame}: {len(mesh.vertices)} vertices, "
          f"{len(mesh.faces)} triangles)")
    return 0


def cmd_yarn(args) -> int:
    from knit.export import OutputError, atomic_write, check_output
    out = Path(args.out)
    if out.suffix.lower() != ".npz":
        raise OutputError(f"{out}: the yarn export is an .npz file")
    check_output(out, create_parent=(out.parent == Path("out")))
    scene, clip = _load(args)
    sim, yg = _frame_state(args, scene, clip, tubes=False)
    data = yg.points_numpy()

    def write(p):
        with open(p, "wb") as f:
            np.savez(f, **data)
    atomic_write(out, write)
    print(f"wrote {out} (frame {args.frame}: {len(data['yarn_start']) - 1} yarns, "
          f"{len(data['points'])} points)")
    return 0


def cmd_bench(args) -> int:
    from knit.export import OutputError
    if args.suite == "accuracy" and args.quick and not args.scene:
        args.scene = str(ROOT / "assets" / "scenes" / "preview.toml")   # the smaller garment
    scene, clip = _load(args)
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise OutputError(f"{out}: exists and is not a folder")
    actual = init_taichi(args.arch)
    out.mkdir(parents=True, exist_ok=True)
    if args.suite == "layers":
        return _bench_layers(args, scene, clip, out, actual.name)
    if args.suite == "accuracy":
        return _bench_accuracy(args, scene, clip, out, actual.name)
    from knit.bench import run_core
    result = run_core(scene, clip, frames=args.frames, arch=actual.name, substeps=args.substeps,
                      remesh=scene.remesh.enabled)
    from knit.export import atomic_write
    atomic_write(out / "bench.json", lambda p: p.write_text(json.dumps(result, indent=2)))
    c, p = result["core"], result["peer"]
    print(f"core: {c['particles']} particles, {c['springs']} springs, {c['substeps']} substeps/frame, "
          f"fastest frame {c['ms_per_frame']:.1f} ms, {c['ns_per_particle_substep']:.2f} "
          f"ns/particle-substep (median {c['ms_per_frame_median']:.1f} ms, "
          f"{c['ns_per_particle_substep_median']:.2f} ns)")
    y = result["yarn"]
    print(f"yarn geometry ({y['pattern']}, {y.get('loops_drawn', '?')} loops drawn): "
          f"{y['ms_per_frame']:.1f} ms/frame")
    print(f"peer (taichi mass_spring_3d_ggui, {p['particles']} particles): "
          f"fastest {p['ns_per_particle_substep']:.2f} ns/particle-substep "
          f"(median {p['ns_per_particle_substep_median']:.2f})")
    q = np.quantile([r["ratio"] for r in result["rounds"]], [0.25, 0.5, 0.75])
    print(f"ratio core/peer: {result['ratio_core_over_peer']:.2f} (fastest over fastest in "
          f"{len(result['rounds'])} pairs; the pairs' own ratios: median {q[1]:.2f}, quartiles "
          f"{q[0]:.2f}-{q[2]:.2f})  -> {out / 'bench.json'}")
    return 0


def _bench_accuracy(args, scene, clip, out: Path, arch: str) -> int:
    from knit import bench_accuracy
    from knit import budget
    result = bench_accuracy.run(scene, clip, quick=args.quick, arch=arch)
    front = budget.front_from_bench(result)          # saved for demo/export --budget-ms
    result["budget"] = budget.bench_picks(front)
    written = bench_accuracy.write_outputs(result, out)
    for line in bench_accuracy.summary(result):
        print(line)
    saved = budget.save_front(front, budget.cached_front_path(arch))
    print("budget picks: " + "; ".join(f"{b['budget_ms']:g} ms -> {b['name']}"
                                         + ("" if b["within_budget"] else " (over)")
                                         for b in result["budget"]))
    print(f"front for --budget-ms: {saved or 'not saved (cache not writable)'}")
    print("wrote " + ", ".join(str(p) for p in written))
    return 0


def _bench_layers(args, scene, clip, out: Path, arch: str) -> int:
    from knit.bench import run_layers
    from knit.export import atomic_write
    r = run_layers(scene, clip, frames=args.frames, arch=arch, substeps=args.substeps,
                   remesh=scene.remesh.enabled)
    atomic_write(out / "bench_layers.json", lambda p: p.write_text(json.dumps(r, indent=2)))
    f, h = r["full"], r["hybrid"]
    st = h["stages_ms"]
    lay = h["layers"]
    print(f"full physics: {f['particles']} particles, {f['substeps']} substeps, "
          f"{f['ms_per_frame']:.1f} ms/frame")
    print(f"hybrid {','.join(f'{x:g}' for x in r['ratios'])} (tight {lay['tight']}, floating "
          f"{lay['floating']}, loose {lay['loose']} vertices; {h['physical_particles']} physical "
          f"particles, {h['substeps']} substeps): {h['ms_per_frame']:.1f} ms/frame = physics "
          f"{st['physics']:.1f} + collision {st['collision']:.1f} + near-rigid "
          f"{st['near_rigid']:.1f} + layers {st['layers']:.1f} "
          f"+ pose {st['pose']:.1f}")
    if "remesh" in r:
        m = r["remesh"]
        print(f"hybrid on the adaptive mesh: {m['vertices_adaptive']} of {m['vertices_uniform']} "
              f"vertices; {m['remeshes']} remeshes between frames, {m['remesh_ms_avg']:.0f} ms "
              f"each, {100 * m['share']:.1f} % of its frame time")
    print(f"ratio hybrid/full: {r['ratio_hybrid_over_full']:.2f}  -> {out / 'bench_layers.json'}")
    return 0


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    from knit.chart import ChartError
    from knit.config import SceneError
    from knit.export import OutputError
    from knit.guard import SimulationError
    from knit.motion import MotionError
    try:
        parser = make_parser()
        if not argv or argv[0].startswith("-") and argv[0] not in ("-h", "--help"):
            argv = ["demo"] + argv
        args = parser.parse_args(argv)
        if args.command == "info":
            return cmd_info(args)
        if args.command == "export":
            return cmd_export(args, "out/export.mp4")
        if args.command == "bench":
            return cmd_bench(args)
        if args.command == "stability":
            from knit.stability import cmd as cmd_stability
            return cmd_stability(args)
        if args.command == "illustrate":
            from knit.illustrate import cmd as cmd_illustrate
            return cmd_illustrate(args)
        if args.command == "mesh":
            return cmd_mesh(args)
        if args.command == "yarn":
            return cmd_yarn(args)
        return cmd_demo(args)
    except (UsageError, SceneError, MotionError, OutputError, ChartError) as e:
        print(f"knitsim: error: {e}", file=sys.stderr)
        return 2
    except SimulationError as e:           # the runtime guard gave up: nothing was written
        print(f"knitsim: error: simulation unstable: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("knitsim: interrupted", file=sys.stderr)
        return 130
    except Exception as e:  # noqa: BLE001 - the last line of defence
        if os.environ.get("KNITSIM_DEBUG"):
            raise
        print(f"knitsim: internal error: {type(e).__name__}: {e} (KNITSIM_DEBUG=1 for details)",
              file=sys.stderr)
        return 1
