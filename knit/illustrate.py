"""`illustrate --out DIR`: one labelled PNG for each idea of the paper's figures.

Every figure is drawn from the project's own data, computed here by the same
functions the simulation uses (nothing is a drawing):

  fig1_framework   the hybrid framework as a flow chart: our stages and modules,
                   with the counts of the scene (paper Fig. 1)
  fig2_cuboid      a patch of the garment's cuboid particle system from
                   `knit.cuboid.build_cuboid`, front, left and rotated, springs
                   coloured by SpringType (Fig. 2)
  fig3_plain_knit  the plain-knit loop template (`knit.stitches`) in its cell:
                   the 8 particles p[i+m, j+n, k+l], the bonding points, the
                   cardinal spline, h1 + h2 = c, w, t (Fig. 3)
  fig3b_bonding    a swatch (`knit.loops.swatch`, `place_loops`): bonding points
                   interpolated from the particles at rest and deformed
  fig3c_stitches   knit, purl, tuck, miss and cable, each in the loops around it
  fig4_rings       the characteristic rings on the mannequin and their
                   cross-sections, body and garment, the ease marked (Fig. 4)
  fig5_newton      a garment marker projected to the fitted waist section
                   (eq. 2) and the discretized-Newton iterates of `knit.gap` (Fig. 5)
  fig6_remesh      split, flip and collapse by `knit.remesh.remesh` on a small
                   grid, each forced by its own tension field, before and after (Fig. 6)
  fig7_layers      the sweater coloured by layer at 0.35 / 0.30 / 0.35 after a
                   few frames of `KnitSim` (Fig. 7)

Each builder is `fig_*(ctx) -> (matplotlib Figure, title)`; the title is the
figure's suptitle and every figure has a legend (tests/test_illustrate.py).
Matplotlib runs on the Agg backend; PNGs are written at 100 dpi, atomically.
"""
from __future__ import annotations

import os
from functools import cached_property
from pathlib import Path

import numpy as np

DPI = 100
MAX_BYTES = 300_000
PREVIEW_SCENE = "assets/scenes/preview.toml"
PAPER_RATIOS = (0.35, 0.30, 0.35)


def _plt():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


# ============================================================== shared data

class Context:
    """The scene and what the figures share, built on first use."""

    def __init__(self, scene_path: str | None = None, frames: int = 30):
        from knit.config import load_scene
        self.scene = load_scene(scene_path or PREVIEW_SCENE)
        self.frames = int(frames)

    @cached_property
    def avatar(self):
        from knit.avatar import Avatar
        return Avatar(self.scene.mannequin)

    @cached_property
    def garment(self):
        from knit.garment import build_garment
        return build_garment(self.scene, self.avatar)

    @cached_property
    def springs(self):
        """ParticleArrays of the garment's cuboid system (numpy only)."""
        from knit.cuboid import build_cuboid
        return build_cuboid(self.garment, self.scene).arrays()

    @cached_property
    def shape(self):
        from knit.stitches import LoopShape
        return LoopShape.from_gauge(self.scene.gauge)

    @cached_property
    def sim(self):
        """A KnitSim at the paper's proportions, advanced `frames` frames (needs Taichi)."""
        from knit.sim import KnitSim
        sim = KnitSim(self.scene, None, ratios=PAPER_RATIOS)
        for _ in range(self.frames):
            sim.step()
        return sim


# ============================================================== drawing helpers

def _view(yaw_deg: float, pitch_deg: float = 0.0) -> np.ndarray:
    """(3, 3) rows: screen right, screen up, towards the viewer, for a camera
    turned yaw about +y from the front (+z) and pitched down by pitch."""
    y, p = np.radians(yaw_deg), np.radians(pitch_deg)
    fwd = np.array([np.sin(y) * np.cos(p), np.sin(p), np.cos(y) * np.cos(p)])   # to the viewer
    right = np.cross([0.0, 1.0, 0.0], fwd)
    right /= np.linalg.norm(right)
    up = np.cross(fwd, right)
    return np.stack([right, up, fwd])


def _shaded_mesh(ax, meshes, view: np.ndarray, light=(0.4, 0.6, 0.7)):
    """Painter's-algorithm render of [(V (n,3), F (m,3), colours (m,3) or (3,))]
    projected by `view` (see _view), every face Lambert-shaded, far faces first."""
    from matplotlib.collections import PolyCollection
    light = np.asarray(light, np.float64) / np.linalg.norm(light)
    polys, cols, depth = [], [], []
    for V, F, col in meshes:
        P = np.asarray(V, np.float64) @ view.T
        tri = P[F]
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        n /= np.linalg.norm(n, axis=1, keepdims=True) + 1e-30
        shade = 0.35 + 0.65 * np.abs(n @ light)
        c = np.broadcast_to(np.asarray(col, np.float64), (len(F), 3)) * shade[:, None]
        polys.append(tri[:, :, :2])
        cols.append(np.clip(c, 0, 1))
        depth.append(tri[:, :, 2].mean(axis=1))
    polys, cols, depth = np.concatenate(polys), np.concatenate(cols), np.concatenate(depth)
    order = np.argsort(depth)
    ax.add_collection(PolyCollection(polys[order], facecolors=cols[order], edgecolors="none",
                                     antialiased=False))
    allp = polys.reshape(-1, 2)
    ax.set_xlim(allp[:, 0].min() - 0.02, allp[:, 0].max() + 0.02)
    ax.set_ylim(allp[:, 1].min() - 0.02, allp[:, 1].max() + 0.02)
    ax.set_aspect("equal")


def _finish(fig, title: str):
    fig.suptitle(title, fontsize=13, fontweight="bold")
    return fig, title


# ============================================================== Fig. 1: framework

def fig_framework(ctx: Context):
    """The hybrid framework (paper Fig. 1) as our pipeline: stage, module, counts."""
    plt = _plt()
    from matplotlib.patches import FancyBboxPatch, Patch
    g, arr, sc = ctx.garment, ctx.springs, ctx.scene
    r = sc.layers.ratios
    kinds = {"build": "#dbe8f7", "geometric": "#fbe7c6", "physical": "#f7d4d4", "data": "#dff0d8"}
    boxes = {   # name: (x, y, text, kind)
        "avatar": (0.10, 0.88, "mannequin + motion clip\nknit/avatar.py, knit/motion.py\n"
                               f"{ctx.avatar.bone_count} bones, round-cone proxy", "build"),
        "garment": (0.34, 0.88, "garment by ease (Fig. 4)\nknit/garment.py build_garment\n"
                                f"{g.vertex_count} vertices, {len(g.rings)} courses", "build"),
        "cuboid": (0.58, 0.88, "cuboid particle system (Fig. 2)\nknit/cuboid.py build_cuboid\n"
                               f"{len(arr.x)} particles, {len(arr.spring_ij)} springs", "build"),
        "prelim": (0.84, 0.88, "preliminary simulation\nknit/hybrid.py calibrate\n"
                               "full physics over the clip", "physical"),
        "gap": (0.84, 0.66, "dynamic gap G (Fig. 5)\nknit/gap.py discretized Newton,\n"
                            "proxy signed distance", "data"),
        "detail": (0.34, 0.66, "detail complexity D\nknit/layers.py detail_complexity", "data"),
        "sigma": (0.58, 0.66, "region factor sigma = a G/Gmax\n+ (1-a) D/Dmax, divide\n"
                              f"knit/layers.py (a = {sc.layers.weight:g})", "data"),
        "tight": (0.10, 0.44, f"tight layer {r[0]:.2f}\nclose to the body", "physical"),
        "loose": (0.34, 0.44, f"loose layer {r[2]:.2f}\nfar from the body, folds", "physical"),
        "float": (0.58, 0.44, f"floating layer {r[1]:.2f}\nsmooth, few folds", "geometric"),
        "remesh": (0.84, 0.44, "adaptive remeshing (Fig. 6)\nknit/remesh.py split/flip/collapse\n"
                               "F_ij = u^T R u <= 1 (eq. 4)", "geometric"),
        "verlet": (0.22, 0.22, "particle system: velocity Verlet\n(eq. 5-6) + body collision\n"
                               "ti_kernels/garment_step.py", "physical"),
        "rigid": (0.58, 0.22, "near-rigid deformation\nedge lengths kept\n"
                              "ti_kernels/near_rigid.py", "geometric"),
        "yarn": (0.84, 0.22, "bonding points -> yarn (Fig. 3)\nknit/loops.py, knit/yarn.py\n"
                             f"{g.loop_count} loops, cardinal splines", "geometric"),
        "render": (0.58, 0.02, "picture: GGUI window / video\nknit/render.py, knit/session.py",
                   "build"),
    }
    arrows = [("avatar", "garment"), ("garment", "cuboid"), ("cuboid", "prelim"),
              ("prelim", "gap"), ("prelim", "detail"), ("gap", "sigma"), ("detail", "sigma"),
              ("sigma", "tight"), ("sigma", "float"), ("sigma", "loose"), ("sigma", "remesh"),
              ("tight", "verlet"), ("loose", "verlet"), ("float", "rigid"), ("verlet", "rigid"),
              ("rigid", "yarn"), ("yarn", "render"), ("remesh", "yarn")]
    fig, ax = plt.subplots(figsize=(12, 6.6))
    ax.set_xlim(-0.02, 0.97), ax.set_ylim(-0.05, 0.95)
    ax.axis("off")
    bw, bh = 0.215, 0.12
    for x, y, text, kind in boxes.values():
        ax.add_patch(FancyBboxPatch((x - bw / 2, y - bh / 2), bw, bh,
                                    boxstyle="round,pad=0.006", fc=kinds[kind], ec="0.3"))
        ax.text(x, y, text, ha="center", va="center", fontsize=8.2)
    ports = {("prelim", "detail"): ((-0.6, -1), (0, 1)), ("sigma", "tight"): ((0, -1), (0, 1))}
    for a, b in arrows:
        pa, pb = np.array(boxes[a][:2]), np.array(boxes[b][:2])
        if (a, b) in ports:        # long diagonals: from a side's middle to a side's middle
            (sa, sb), half = ports[(a, b)], np.array([bw / 2 + 0.01, bh / 2 + 0.01])
            start, end = pa + np.array(sa) * half, pb + np.array(sb) * half
        else:                      # leave and enter each box through its border
            d = pb - pa
            t = min(0.5 * (bw + 0.02) / max(abs(d[0]), 1e-9), 0.5 * (bh + 0.02) / max(abs(d[1]), 1e-9))
            start, end = pa + t * d, pb - t * d
        ax.annotate("", xy=tuple(end), xytext=tuple(start),
                    arrowprops=dict(arrowstyle="-|>", color="0.35", lw=1.2, shrinkA=0, shrinkB=0))
    ax.text(0.22, 0.04, "every frame: pose -> substeps (tight + loose)\n-> near-rigid (floating)"
                        " -> bonding points -> picture", ha="center", fontsize=8.5, style="italic")
    ax.legend(handles=[Patch(fc=c, ec="0.3", label=k) for k, c in
                       (("construction", kinds["build"]), ("physical model", kinds["physical"]),
                        ("geometric model", kinds["geometric"]), ("dynamic data", kinds["data"]))],
              loc="lower right", fontsize=8.5, frameon=True)
    fig.subplots_adjust(left=0.01, right=0.99, bottom=0.01, top=0.93)
    return _finish(fig, f"Fig. 1  The hybrid framework as knitsim runs it ({sc.name} scene)")


# ============================================================== Fig. 2: cuboid system

def _spring_style():
    from knit.particles import SpringType as S
    return {S.STRETCH_COURSE: ("tab:blue", 1.8), S.STRETCH_WALE: ("tab:green", 1.8),
            S.SHEAR: ("tab:orange", 0.9), S.BENDING: ("tab:purple", 0.9),
            S.VOLUMETRIC: ("tab:red", 1.6), S.VOLUMETRIC_DIAGONAL: ("0.55", 0.6)}


def cuboid_patch(ctx: Context, wales: int = 4, courses: int = 3):
    """A small patch of the real garment's cuboid system: body-piece vertices
    within about `wales` loops of the front centre line and `courses` courses
    above the waist. Returns (vertex ids (n,), particle ids (2n,), spring
    indices into ctx.springs)."""
    from knit.garment import Piece
    g, arr = ctx.garment, ctx.springs
    w = ctx.scene.gauge.wale_spacing
    c0 = g.characteristic["waist"]["ring"]
    V = g.vertices
    sel = ((g.piece == Piece.BODY) & (g.course >= c0) & (g.course <= c0 + courses)
           & (V[:, 2] > 0) & (np.abs(V[:, 0]) <= (wales / 2 + 0.05) * w))
    ids = np.nonzero(sel)[0]
    nv = g.vertex_count
    part = np.zeros(2 * nv, bool)
    part[ids] = part[ids + nv] = True
    ij = arr.spring_ij
    springs = np.nonzero(part[ij[:, 0]] & part[ij[:, 1]])[0]
    return ids, np.concatenate([ids, ids + nv]), springs


def fig_cuboid(ctx: Context):
    """Paper Fig. 2: front, left and rotated views of a real patch."""
    plt = _plt()
    from matplotlib.lines import Line2D
    from knit.particles import SpringType
    arr = ctx.springs
    ids, parts, springs = cuboid_patch(ctx)
    x = arr.x
    centre = x[parts].mean(axis=0)
    style = _spring_style()
    # the left view shows two wale columns (one column of cells): all of them overlap
    w = ctx.scene.gauge.wale_spacing
    column = (x[:, 0] > centre[0] - 0.3 * w) & (x[:, 0] < centre[0] + 1.3 * w)
    views = (("(a) front view", _view(0.0), None),
             ("(b) left view, one column of cells\n(outer layer left, body right)", _view(90.0), column),
             ("(c) rotated view", _view(35.0, 25.0), None))
    fig, axes = plt.subplots(1, 3, figsize=(11.5, 4.9), gridspec_kw={"width_ratios": [2, 0.9, 1.7]})
    kinds = arr.spring_kind[springs]
    for ax, (name, view, keep) in zip(axes, views):
        P = (x - centre) @ view.T * 1e3                      # mm, screen coordinates
        sel = springs if keep is None else springs[keep[arr.spring_ij[springs]].all(axis=1)]
        order = np.argsort(P[arr.spring_ij[sel]].mean(axis=1)[:, 2])
        for s in sel[order]:
            i, j = arr.spring_ij[s]
            col, lw = style[SpringType(arr.spring_kind[s])]
            ax.plot(*P[[i, j], :2].T, color=col, lw=lw, alpha=0.85, zorder=2)
        inner, outer = parts[:len(ids)], parts[len(ids):]
        if keep is not None:
            inner, outer = inner[keep[inner]], outer[keep[outer]]
        ax.scatter(*P[inner, :2].T, s=28, c="white", edgecolors="k", zorder=3)
        ax.scatter(*P[outer, :2].T, s=28, c="red", edgecolors="k", zorder=3)
        ax.set_title(name, fontsize=10)
        ax.set_aspect("equal")
        ax.set_xlabel("mm")
        ax.grid(alpha=0.2)
    gz = ctx.scene.gauge
    handles = [Line2D([], [], color=style[k][0], lw=2,
                      label=f"{k.name.lower().replace('_', ' ')} ({int(np.sum(kinds == k))})")
               for k in SpringType]
    handles += [Line2D([], [], marker="o", ls="", mfc="white", mec="k",
                       label="inner particle p[i,j,k] (toward the body)"),
                Line2D([], [], marker="o", ls="", mfc="red", mec="k",
                       label=f"outer particle p[i,j,k+1], t = {gz.thickness * 1e3:g} mm out")]
    fig.legend(handles=handles, loc="lower center", ncol=4, fontsize=8.5)
    fig.text(0.5, 0.9, f"{len(ids)} vertices of the sweater's front above the waist "
             f"(w = {gz.wale_spacing * 1e3:g} mm, c = {gz.course_spacing * 1e3:g} mm), "
             f"{len(springs)} springs among their {len(parts)} particles", ha="center", fontsize=9)
    fig.subplots_adjust(bottom=0.22, top=0.8, wspace=0.22, left=0.04, right=0.98)
    return _finish(fig, "Fig. 2  The cuboid particle system (springs by type)")


# ============================================================== Fig. 3: the loop in its cell

PLAIN_NAMES = ["P0", "P1", "Q1", "P2", "L", "P3", "Q3", "P4"]


def plain_names() -> list[str]:
    """Labels of the 16 bonding points of knit_template(1, 1, 0), in yarn order."""
    return PLAIN_NAMES + ["top"] + [n + "'" for n in PLAIN_NAMES[1:][::-1]]


def _cell_coords(abg, gauge) -> np.ndarray:
    """Template (a, b, g) -> mm in the cell: a w, b c, g t."""
    abg = np.asarray(abg, np.float64)
    return abg * np.array([gauge.wale_spacing, gauge.course_spacing, gauge.thickness]) * 1e3


def _spline(points, shape, samples: int = 10):
    from knit.yarn import cardinal_segments
    return cardinal_segments(points, False, samples, shape.tension)


def fig_plain_knit(ctx: Context):
    """Paper Fig. 3: the plain-knit loop's bonding points in its cell of 8 particles."""
    plt = _plt()
    from matplotlib.lines import Line2D
    from knit.stitches import knit_template
    gz, s = ctx.scene.gauge, ctx.shape
    T = knit_template(1, 1, 0, s)
    P = _cell_coords(T, gz)
    names = plain_names()
    w, c, t = (v * 1e3 for v in (gz.wale_spacing, gz.course_spacing, gz.thickness))
    fig, (ax, ay) = plt.subplots(1, 2, figsize=(12.5, 6.4), gridspec_kw={"width_ratios": [1.6, 1]})
    S = 10                                     # spline samples per segment
    for dy in (-1, 0, 1):                      # three courses of three loops, one yarn each
        course = np.concatenate([P + [dx * w, dy * c, 0] for dx in (-1, 0, 1)])
        yarn = _spline(course, s, S)
        main = np.zeros(len(yarn) - 1, bool)
        if dy == 0:                            # the loop of the cell, up to the next loop's foot
            main[len(P) * S:2 * len(P) * S] = True
        mid = 0.5 * (yarn[:-1] + yarn[1:])
        for in_front, col, z in ((False, "0.85", 1), (True, "0.65", 2.5)):   # back, then front
            hide = main | ((mid[:, 2] > 0.5 * t) != in_front)
            xs = np.where(np.append(hide, True) & np.insert(hide, 0, True), np.nan, yarn[:, 0])
            ax.plot(xs, yarn[:, 1], color=col, lw=3, zorder=z, solid_capstyle="round")
    curve = _spline(np.vstack([P, P[:1] + [w, 0, 0]]), s, S)
    front = curve[:, 2] > 0.5 * t
    for ax_, X, Y in ((ax, 0, 1), (ay, 2, 1)):
        seg = np.stack([curve[:-1], curve[1:]], axis=1)
        for k, (p, q) in enumerate(seg):
            ax_.plot([p[X], q[X]], [p[Y], q[Y]], color="tab:blue" if front[k] else "tab:cyan",
                     lw=4 if front[k] else 3, solid_capstyle="round", zorder=2 + front[k])
        ax_.scatter(P[:, X], P[:, Y], s=30, c="0.45", edgecolors="k", zorder=5)
    # the cell: particles p[i+m, j+n, k+l]
    for m in (0, 1):
        for n in (0, 1):
            ax.scatter(m * w, n * c, s=90, c="k", zorder=6)
            ax.annotate(f"p[i+{m},j+{n},k]\np[i+{m},j+{n},k+1]", (m * w, n * c), fontsize=7.5,
                        xytext=(6 if m else -70, -22 if n == 0 else 6), textcoords="offset points",
                        bbox=dict(fc="white", ec="none", alpha=0.8, pad=0.5), zorder=8)
            for l_ in (0, 1):
                ay.scatter(l_ * t, n * c, s=90, c="white" if l_ == 0 else "red", edgecolors="k",
                           zorder=6)
    ax.plot([0, w, w, 0, 0], [0, 0, c, c, 0], "k-", lw=1.2, zorder=4)
    ay.plot([0, t, t, 0, 0], [0, 0, c, c, 0], "k-", lw=1.2, zorder=4)
    for k, (p, name) in enumerate(zip(P, names)):
        if k <= 8:
            ax.annotate(name, p[:2], xytext=(-16 if p[0] < w / 2 else 5, 3),
                        textcoords="offset points", fontsize=8, color="0.15", zorder=7)
    for k in (0, 1, 3, 5, 7, 8):
        ay.annotate(names[k], P[k, [2, 1]], xytext=(5, 2), textcoords="offset points", fontsize=8)
    # gauge: w, c = h1 + h2, t
    b3, b4 = s.b3 * c, s.b4 * c
    xr = w * 1.22
    for y0, y1, label, col, x_ in ((b3, b4, f"h1 = {s.h1 * 1e3:.1f} mm (head)", "tab:red", xr),
                                   (b4 - c, b3, f"h2 = {s.h2 * 1e3:.1f} mm (legs)", "tab:green", xr),
                                   (0, c, f"c = h1 + h2\n= {c:.1f} mm", "k", xr + 0.5 * w)):
        ax.annotate("", (x_, y0), (x_, y1), arrowprops=dict(arrowstyle="<->", color=col))
        ax.text(x_ + 0.3, (y0 + y1) / 2, label, va="center", fontsize=8.5, color=col)
    ax.annotate("", (0, -0.55 * c), (w, -0.55 * c), arrowprops=dict(arrowstyle="<->"))
    ax.text(w / 2, -0.7 * c, f"w = {w:.1f} mm", ha="center", va="top", fontsize=8.5)
    ay.annotate("", (0, -0.3 * c), (t, -0.3 * c), arrowprops=dict(arrowstyle="<->"))
    ay.text(t / 2, -0.38 * c, f"t = {t:.1f} mm", ha="center", va="top", fontsize=8.5)
    ax.set_xlim(-0.9 * w, 2.3 * w), ax.set_ylim(-1.0 * c, 2.4 * c)
    ay.set_xlim(-0.8 * t, 1.8 * t), ay.set_ylim(-1.0 * c, 2.4 * c)
    ax.set_title("(a) front: wale a (along the course) x course b")
    ay.set_title("(b) side: thickness g (body left) x course b")
    for a_ in (ax, ay):
        a_.set_aspect("equal"), a_.set_xlabel("mm"), a_.grid(alpha=0.2)
    handles = [Line2D([], [], color="tab:blue", lw=4, label="yarn, front half (g > 1/2)"),
               Line2D([], [], color="tab:cyan", lw=3, label="yarn, back half"),
               Line2D([], [], color="0.65", lw=3, label="neighbouring loops, front"),
               Line2D([], [], color="0.85", lw=3, label="neighbouring loops, back"),
               Line2D([], [], marker="o", ls="", mfc="0.45", mec="k", label="bonding point BP"),
               Line2D([], [], marker="o", ls="", mfc="k", mec="k", ms=9,
                      label="particles (front view: inner and outer)"),
               Line2D([], [], marker="o", ls="", mfc="white", mec="k", ms=9, label="inner particle k"),
               Line2D([], [], marker="o", ls="", mfc="red", mec="k", ms=9, label="outer particle k+1")]
    fig.legend(handles=handles, loc="lower center", ncol=4, fontsize=8.5)
    fig.text(0.5, 0.89, "BP = sum_mnl w_mnl(a,b,g) p[i+m, j+n, k+l] (trilinear); "
             f"{len(P)} bonding points, cardinal spline tension {s.tension:g}; the head reaches "
             "into the course above and interlocks", ha="center", fontsize=9)
    fig.subplots_adjust(bottom=0.17, top=0.84, wspace=0.12)
    return _finish(fig, "Fig. 3  The plain-knit loop in its cell")


def fig_bonding(ctx: Context):
    """The loop model on a swatch: bonding points follow the particles."""
    plt = _plt()
    from matplotlib.lines import Line2D
    from knit.chart import plain_chart
    from knit.loops import layer_point, place_loops, swatch
    from knit.yarn import centrelines
    gz, s = ctx.scene.gauge, ctx.shape
    sw = swatch(gz, 4, 3)
    pl = place_loops(sw, plain_chart(), gz, s)
    X0 = sw.particles(gz.thickness)
    nv = len(sw.vertices)
    # a deformation: stretched along the course, sheared, bulged out of the plane
    u = X0[:, 0] / X0[:, 0].max()
    v = X0[:, 1] / X0[:, 1].max()
    X1 = X0.copy()
    xm = 0.5 * X0[:, 0].max()
    X1[:, 0] = xm + (X0[:, 0] - xm) * (0.8 + 0.5 * v)          # wider at the top
    X1[:, 1] = X0[:, 1] * (1.0 - 0.12 * np.sin(np.pi * u))     # courses sag in the middle
    X1[:, 2] += 0.6 * gz.wale_spacing * np.sin(np.pi * u) * np.sin(np.pi * v)
    fig, axes = plt.subplots(1, 2, figsize=(13, 5.4))
    for ax, X, name in ((axes[0], X0, "(a) at rest"),
                        (axes[1], X1, "(b) particles moved: widened at the top, sagging, bulged")):
        bp = layer_point(X, pl.bp_tri, pl.bp_bary, pl.bp_g, nv)
        pts, (_, starts) = centrelines(bp, pl, 8, s.tension)
        for f in sw.faces:
            q = X[list(f) + [f[0]]] * 1e3
            ax.plot(q[:, 0], q[:, 1], color="0.75", lw=0.7, zorder=1)
        for y in range(len(starts) - 1):
            q = pts[starts[y]:starts[y + 1]] * 1e3
            ax.plot(q[:, 0], q[:, 1], lw=3, color=f"C{y % 10}", alpha=0.85, zorder=2)
        ax.scatter(*(bp[:, :2] * 1e3).T, s=10, c="0.2", zorder=4)
        ax.scatter(*(X[nv:, :2] * 1e3).T, s=90, c="red", edgecolors="k", zorder=3)
        ax.scatter(*(X[:nv, :2] * 1e3).T, s=36, c="white", edgecolors="k", zorder=3)
        ax.set_title(name), ax.set_aspect("equal"), ax.set_xlabel("mm"), ax.grid(alpha=0.2)
    handles = [Line2D([], [], color="C0", lw=3, label="one yarn per course (cardinal spline)"),
               Line2D([], [], marker="o", ls="", mfc="0.2", mec="0.2", ms=4,
                      label=f"bonding points ({pl.bp_count}, {pl.loop_count} loops)"),
               Line2D([], [], marker="o", ls="", mfc="white", mec="k", label="inner particles"),
               Line2D([], [], marker="o", ls="", mfc="red", mec="k", ms=9,
                      label="outer particles (behind the inner ones here)"),
               Line2D([], [], color="0.75", lw=0.7, label="particle mesh (cells)")]
    fig.legend(handles=handles, loc="lower center", ncol=5, fontsize=8.5)
    fig.text(0.5, 0.925, "knit.loops.place_loops puts each loop's template into the cells once; "
             "each frame every bonding point is re-interpolated from its cell's particles "
             "(knit.loops.layer_point, the kernel's numpy twin)", ha="center", fontsize=9)
    fig.subplots_adjust(bottom=0.14, top=0.86, left=0.04, right=0.98, wspace=0.12)
    return _finish(fig, "Fig. 3b  Bonding points follow the particles (a stockinette swatch)")


STITCH_CHARTS = (   # (name, chart text top-down, (course, wale) of the loop shown, wales)
    ("knit", "kkk\nkkk\nkkk", (1, 1), 3),
    ("purl", "ppp\nppp\nppp", (1, 1), 3),
    ("tuck", "kkk\nktk\nkkk", (1, 1), 3),
    ("miss", "kkk\nkmk\nkkk", (1, 1), 3),
    ("cable (2/2 left cross)", "kkkkkk\nk<<<<k\nkkkkkk", (1, 1), 6),
)


def stitch_swatch(chart_text: str, shape):
    """Every loop's template of a small chart, placed in its cell: list of
    (course, wale, points (K,3) in cell units (a + wale, b + course, g))."""
    from knit.chart import parse_chart
    from knit.stitches import stitch_context, template
    chart = parse_chart(chart_text)
    out = []
    for course in range(chart.height):
        for wale in range(chart.width):
            ctx = stitch_context(chart, course, wale, chart.width, closed=False)
            T = template(ctx, shape) + [wale, course, 0.0]
            out.append((course, wale, T))
    return out


def fig_stitches(ctx: Context):
    """Each stitch type's loop among the loops around it (front view, depth coloured)."""
    plt = _plt()
    from matplotlib.collections import LineCollection
    from matplotlib.lines import Line2D
    gz, s = ctx.scene.gauge, ctx.shape
    fig, axes = plt.subplots(1, 5, figsize=(15, 4.4), gridspec_kw={"width_ratios": [3, 3, 3, 3, 5.2]})
    w, c = gz.wale_spacing * 1e3, gz.course_spacing * 1e3
    for ax, (name, text, (c0, w0), nw) in zip(axes, STITCH_CHARTS):
        loops = stitch_swatch(text, s)
        for course in sorted({lp[0] for lp in loops}):     # one yarn per course, wale order
            row = [lp for lp in loops if lp[0] == course]
            pts = np.concatenate([lp[2] for lp in row])
            shown_bp = np.concatenate([np.full(len(lp[2]), course == c0 and (
                lp[1] == w0 if nw == 3 else 1 <= lp[1] <= 4)) for lp in row])
            P = _cell_coords(pts, gz)
            curve = _spline(P, s, 8)
            seg_shown = np.repeat(shown_bp[:-1], 8)          # a segment belongs to its first point
            front = curve[:-1, 2] + curve[1:, 2] > gz.thickness * 1e3
            segs = np.stack([curve[:-1, :2], curve[1:, :2]], axis=1)
            for shown, infront, (col, lw, z) in (            # one collection per style, not
                    (True, True, ("tab:blue", 3.5, 4)),      # a Line2D per segment (6 s)
                    (True, False, ("tab:cyan", 2.5, 3)),
                    (False, True, ("0.55", 2.2, 2)),
                    (False, False, ("0.82", 1.8, 1))):
                pick = (seg_shown == shown) & (front == infront)
                if pick.any():
                    ax.add_collection(LineCollection(segs[pick], colors=col, linewidths=lw,
                                                     zorder=z, capstyle="round"))
            ax.scatter(P[shown_bp, 0], P[shown_bp, 1], s=9, c="k", zorder=5)
        for k in range(nw + 1):
            ax.axvline(k * w, color="0.9", lw=0.8, zorder=0)
        for k in range(4):
            ax.axhline(k * c, color="0.9", lw=0.8, zorder=0)
        ax.set_xlim(-0.3 * w, (nw + 0.3) * w), ax.set_ylim(-0.5 * c, 4.0 * c)
        ax.set_aspect("equal"), ax.set_title(name), ax.set_xticks([]), ax.set_yticks([])
    handles = [Line2D([], [], color="tab:blue", lw=3.5, label="the stitch, yarn in front"),
               Line2D([], [], color="tab:cyan", lw=2.5, label="the stitch, yarn behind"),
               Line2D([], [], color="0.55", lw=2.2, label="neighbouring loops, in front"),
               Line2D([], [], color="0.82", lw=1.8, label="neighbouring loops, behind"),
               Line2D([], [], marker="o", ls="", mfc="k", mec="k", ms=4, label="bonding points"),
               Line2D([], [], color="0.9", lw=0.8, label="cells (w x c)")]
    fig.legend(handles=handles, loc="lower center", ncol=6, fontsize=8.5)
    fig.text(0.5, 0.86, "Templates from knit.stitches, each in the context the chart gives it "
             "(tuck and miss hold the loop below; the cable's heads swap wales), seen from the "
             "front (technical face)", ha="center", fontsize=9)
    fig.subplots_adjust(bottom=0.12, top=0.86, wspace=0.08, left=0.02, right=0.98)
    return _finish(fig, "Stitch types: knit, purl, tuck, miss and cable loops")


# ============================================================== Fig. 4: rings and ease

def _plane_coords(points, ch):
    rel = np.asarray(points, np.float64) - ch["center"]
    return np.stack([rel @ ch["e2"], rel @ ch["e1"]], axis=1)


def fig_rings(ctx: Context):
    """Paper Fig. 4: characteristic rings on the mannequin, cross-sections, ease."""
    plt = _plt()
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch
    av, g = ctx.avatar, ctx.garment
    V, F = av.rest_mesh()
    fig = plt.figure(figsize=(13.5, 7.2))
    gs = fig.add_gridspec(2, 4, width_ratios=[1.7, 1, 1, 1])
    ax = fig.add_subplot(gs[:, 0])
    _shaded_mesh(ax, [(V, F, (0.82, 0.78, 0.72))], _view(0.0))
    ch = g.characteristic
    for name, d in ch.items():
        ring = g.vertices[g.rings[d["ring"]]]
        body = av.rings()[name].points
        for pts, col, lw in ((body, "tab:red", 3.2), (ring, "tab:blue", 1.4)):
            q = np.vstack([pts, pts[:1]])
            front = q[:, 2] >= d["center"][2] - 1e-9 if name in ("hip", "waist", "bust", "neck") \
                else np.ones(len(q), bool)
            ax.plot(np.where(front, q[:, 0], np.nan), q[:, 1], color=col, lw=lw)
        if not name.endswith("_r"):
            ease = g.ring_girth(d["ring"]) - d["body_girth"]
            x = ring[:, 0].max() + 0.02
            y = d["center"][1]
            ax.annotate(f"{name.replace('_l', '')}: +{ease * 100:.1f} cm", (x, y), fontsize=7.5,
                        xytext=(x + 0.05 + (0.06 if name in ("elbow_l", "wrist_l") else 0), y),
                        va="center", arrowprops=dict(arrowstyle="-", color="0.5", lw=0.6))
    ax.set_xlim(-0.62, 0.9)
    ax.set_title("(a) the rings on the mannequin\n(ease = garment girth - body girth)", fontsize=10)
    ax.set_xticks([]), ax.set_yticks([])
    for k, name in enumerate(("neck", "bust", "waist", "hip", "upper_arm_l", "elbow_l")):
        a = fig.add_subplot(gs[k // 3, 1 + k % 3])
        d = ch[name]
        body = _plane_coords(av.rings()[name].points, d) * 100
        gar = _plane_coords(g.vertices[g.rings[d["ring"]]], d) * 100
        a.fill(gar[:, 0], gar[:, 1], color="tab:blue", alpha=0.18)
        a.fill(body[:, 0], body[:, 1], color="white")
        a.fill(body[:, 0], body[:, 1], color="tab:red", alpha=0.25)
        for P, col in ((body, "tab:red"), (gar, "tab:blue")):
            q = np.vstack([P, P[:1]])
            a.plot(q[:, 0], q[:, 1], color=col, lw=1.5)
        a.plot(gar[:, 0], gar[:, 1], ".", color="tab:blue", ms=3)
        eb, eg = d["body_girth"], g.ring_girth(d["ring"])
        a.set_title(f"{name}: {eb * 100:.1f} -> {eg * 100:.1f} cm\nease {100 * (eg - eb):.1f} cm "
                    f"(scene {100 * d['ease']:.0f})", fontsize=9)
        a.set_aspect("equal"), a.grid(alpha=0.2), a.tick_params(labelsize=7)
        a.set_xlabel("cm (lateral)" if k >= 3 else "", fontsize=7)
    handles = [Line2D([], [], color="tab:red", lw=1.6, label="body ring (cross-section of the proxy)"),
               Line2D([], [], color="tab:blue", lw=1.6, marker=".", label="garment ring (its vertices)"),
               Patch(fc="tab:blue", alpha=0.18, label="ease allowance")]
    fig.legend(handles=handles, loc="lower center", ncol=3, fontsize=9)
    fig.text(0.62, 0.925, "each garment ring is the fitted body section (eq. 2) offset outward "
             "until its girth is the body's plus the ring's ease; the surface is lofted through "
             "them", ha="center", fontsize=8.5)
    fig.subplots_adjust(bottom=0.1, top=0.84, wspace=0.3, hspace=0.4, left=0.02, right=0.98)
    return _finish(fig, "Fig. 4  Characteristic rings, cross-sections and ease")


# ============================================================== Fig. 5: Newton projection

def newton_example(ctx: Context, ring: str = "waist", marker_index: int | None = None):
    """The gap of one garment marker at `ring` to the fitted body section by
    knit.gap.newton_gap, from the code's start (nearest curve sample) and from
    a poor start (x = 0, the centre front). Returns a dict."""
    from knit.gap import FittedSection, nearest_sample, newton_gap
    sec = FittedSection.from_ring(ctx.avatar.rings()[ring])
    d = ctx.garment.characteristic[ring]
    markers, _ = sec.to_plane(ctx.garment.vertices[ctx.garment.rings[d["ring"]]])
    if marker_index is None:       # a front marker at about 60 % of the half-width
        front = np.nonzero(markers[:, 1] > 0)[0]
        marker_index = int(front[np.argmin(np.abs(markers[front, 0] - 0.6 * sec.x_max))])
    X = markers[marker_index]
    poly = sec.p_front if X[1] >= 0 else sec.p_back
    dom = (sec.x_min, sec.x_max)
    starts = {"nearest sample (the code's start)": nearest_sample(X[None], poly, *dom),
              "poor start: x0 = 0 (centre front)": np.array([0.0])}
    runs = {}
    for name, x0 in starts.items():
        dist, xs, it, iterates = newton_gap(X[None], poly, x0, domain=dom)
        runs[name] = dict(distance=float(dist[0]), x=float(xs[0]), iterations=int(it[0]),
                          iterates=iterates[:, 0])
    gaps, iters = sec.gap2d(markers)
    return dict(section=sec, markers=markers, marker=X, poly=poly, runs=runs, gaps=gaps,
                iterations=iters, index=marker_index, ring=ring)


def fig_newton(ctx: Context):
    """Paper Fig. 5: markers projected to the body cross-section; Newton iterates."""
    plt = _plt()
    from numpy.polynomial import polynomial as Pn
    ex = newton_example(ctx)
    sec, M, X, poly = ex["section"], ex["markers"] * 100, ex["marker"], ex["poly"]
    body = sec.curve(400) * 100
    fig, (a0, a1, a2) = plt.subplots(1, 3, figsize=(15, 5.4),
                                     gridspec_kw={"width_ratios": [1.35, 1, 1]})
    half = len(body) // 2
    a0.plot(body[:half, 0], body[:half, 1], color="tab:red", lw=2, label="fitted body section, front (eq. 2)")
    a0.plot(body[half:, 0], body[half:, 1], color="darkred", lw=2, label="fitted body section, back")
    raw = (ctx.avatar.rings()[ex["ring"]].points - sec.center)
    a0.plot(raw @ sec.e2 * 100, raw @ sec.e1 * 100, ".", color="0.4", ms=2.5,
            label="body ring points (fitted)")
    a0.plot(M[:, 0], M[:, 1], "o", color="tab:blue", ms=4, label="garment markers (projected to the plane)")
    for m, gap in zip(M, ex["gaps"]):
        xs = _closest_on(sec, m / 100) * 100
        a0.plot([m[0], xs[0]], [m[1], xs[1]], color="tab:green", lw=0.8)
    a0.plot([], [], color="tab:green", lw=0.8, label="gap (closest point)")
    a0.plot(*(X * 100), "*", color="k", ms=14, label="the marker of (b), (c)")
    a0.set_aspect("equal"), a0.grid(alpha=0.2), a0.set_xlabel("cm (lateral x)"), a0.set_ylabel("cm (depth y)")
    a0.set_title(f"(a) {ex['ring']}: {len(M)} markers, gap {ex['gaps'].min() * 100:.1f}"
                 f"-{ex['gaps'].max() * 100:.1f} cm")
    a0.legend(fontsize=7.5, loc="center")
    runs = ex["runs"]
    cols = ("tab:purple", "tab:orange")
    xs_all = np.concatenate([r["iterates"] for r in runs.values()] + [[X[0]]])
    lo, hi = xs_all.min() - 0.01, xs_all.max() + 0.01
    xb = np.linspace(lo, hi, 300)
    a1.plot(xb * 100, Pn.polyval(xb, poly) * 100, color="tab:red", lw=2, label="body section f(x)")
    a1.plot(*(X * 100), "*", color="k", ms=14, label="marker X")
    for (name, r), col in zip(runs.items(), cols):
        it = r["iterates"]
        pts = np.stack([it, Pn.polyval(it, poly)], 1) * 100
        a1.plot(pts[:, 0], pts[:, 1], "o-", color=col, ms=6, lw=0.8, label=name)
        for k, p in enumerate(pts[:5]):
            a1.plot([X[0] * 100, p[0]], [X[1] * 100, p[1]], color=col, lw=0.7, alpha=0.45)
            a1.annotate(f"x{k}", p, xytext=(-4, -14 if k % 2 else 7), textcoords="offset points",
                        fontsize=8, color=col)
        err = np.abs(it - r["x"])
        k = np.arange(len(it))
        a2.semilogy(k, np.maximum(err, 1e-12) * 1000, "o-", color=col,
                    label=f"{name}: {r['iterations']} updates")
    r0 = next(iter(runs.values()))
    a1.set_title(f"(b) iterates x_k on the section: gap {r0['distance'] * 1000:.1f} mm")
    a1.set_xlabel("x (cm)"), a1.set_ylabel("y (cm, stretched)"), a1.grid(alpha=0.2)
    a1.legend(fontsize=7.5, loc="upper left")
    a1.set_ylim(None, X[1] * 100 + 0.6 * (X[1] * 100 - a1.get_ylim()[0]))
    a2.axhline(1e-8 * 1000, color="0.5", ls=":", label="tolerance 1e-8 m")
    a2.set_title("(c) convergence |x_k - x*|")
    a2.set_xlabel("Newton update k"), a2.set_ylabel("mm (log)"), a2.grid(alpha=0.3, which="both")
    a2.legend(fontsize=7.5)
    fig.text(0.5, 0.885, "x <- x - g'/g'' with g' ~ (g(x+h) - g(x-h)) / 2h and g'' ~ (g(x+h) - "
             "2g(x) + g(x-h)) / h^2, h = 1e-5 m (knit.gap.newton_gap, the iterates it returns)",
             ha="center", fontsize=9)
    fig.subplots_adjust(top=0.82, bottom=0.11, wspace=0.25, left=0.05, right=0.98)
    return _finish(fig, "Fig. 5  A marker projected to the body cross-section (Newton iterates)")


def _closest_on(sec, X2):
    """The closest point of the section's graphs to one plane point (the one of gap2d)."""
    from numpy.polynomial import polynomial as Pn
    from knit.gap import nearest_sample, newton_gap
    best = None
    for poly in (sec.p_front, sec.p_back):
        x0 = nearest_sample(X2[None], poly, sec.x_min, sec.x_max)
        d, x, _, _ = newton_gap(X2[None], poly, x0, domain=(sec.x_min, sec.x_max))
        if best is None or d[0] < best[0]:
            best = (d[0], np.array([x[0], Pn.polyval(x[0], poly)]))
    return best[1]


# ============================================================== Fig. 6: remeshing

def remesh_grid(nx: int, ny: int, h: float):
    """Flat nx x ny grid of h-squares, each cut along (0,0)-(1,1): a RemeshMesh."""
    from knit.remesh import RemeshMesh
    gx, gy = np.meshgrid(np.arange(nx + 1) * h, np.arange(ny + 1) * h, indexing="xy")
    u = np.stack([gx.ravel(), gy.ravel()], axis=1)
    idx = np.arange((nx + 1) * (ny + 1)).reshape(ny + 1, nx + 1)
    a, b = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel()
    c, d = idx[1:, 1:].ravel(), idx[1:, :-1].ravel()
    faces = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    return RemeshMesh(np.concatenate([u, np.zeros((len(u), 1))], axis=1), u, None, faces)


def remesh_cases(h: float = 0.01):
    """The three operations, each forced by its tension field R (1/m^2) on a
    small grid. Returns [(name, before, R, after, report, note)]."""
    from knit.remesh import clamp_tensor, remesh, tension_field
    cases = []
    # split: a bump (curvature) in the middle of the grid; elsewhere R keeps the
    # diagonals at F ~ 0.9 (no split, and no collapse either: 0.9 > 1 - margin)
    m = remesh_grid(8, 6, h)
    c = m.u.mean(axis=0)
    r2 = np.sum((m.u - c) ** 2, axis=1)
    m.x[:, 2] = 1.6 * h * np.exp(-r2 / (2 * (1.3 * h) ** 2))
    R = tension_field(m, curvature_weight=4.0, velocity_weight=0.0, min_edge=0.3 * h,
                      max_edge=1.05 * np.sqrt(2) * h)
    cases.append(("split", m, R, *remesh(m, R),
                  "curvature of a bump: R_i = w^2 (grad n)^T grad n (tension_field)"))
    # flip: an anisotropic R that makes the other diagonal of each cell shorter
    m = remesh_grid(6, 4, h)
    q = np.array([[1.0, -1.0], [1.0, 1.0]]) / np.sqrt(2)          # columns: e1 (1,1), e2 (1,-1)
    M = q @ np.diag([0.45, 0.2]) @ q.T / h ** 2
    R = clamp_tensor(np.tile(M, (m.vertex_count, 1, 1)), 0.0, np.inf)
    cases.append(("flip", m, R, *remesh(m, R),
                  "anisotropic R: long along (1,1), so (1,-1) diagonals are Delaunay"))
    # collapse: a smooth region asks for edges three cells long
    m = remesh_grid(8, 6, h)
    R = tension_field(m, curvature_weight=0.0, velocity_weight=0.0, min_edge=0.3 * h,
                      max_edge=3.0 * h)
    cases.append(("collapse", m, R, *remesh(m, R),
                  "flat and still: R = I / (3h)^2, every F far below 1"))
    return cases


def _edge_F(mesh, R):
    from knit.remesh import edge_metric
    e = mesh.edges()
    return e, edge_metric(R[e[:, 0]], R[e[:, 1]], mesh.u[e[:, 1]] - mesh.u[e[:, 0]])


def fig_remesh(ctx: Context):
    """Paper Fig. 6: split, flip and collapse, before and after."""
    plt = _plt()
    from matplotlib.collections import LineCollection
    from matplotlib.lines import Line2D
    h = 0.01
    cases = remesh_cases(h)
    fig, axes = plt.subplots(2, 3, figsize=(14, 7.6))
    cmap = plt.get_cmap("viridis")
    for col, (name, before, R, after, rep, note) in enumerate(cases):
        top, bot = axes[0, col], axes[1, col]
        e, F = _edge_F(before, R)
        segs = before.u[e] * 100
        big = F > 1.0
        top.add_collection(LineCollection(segs[~big], colors=cmap(np.clip(F[~big], 0, 1)), lw=1.3))
        top.add_collection(LineCollection(segs[big], colors="tab:red", lw=2.4))
        if name == "split":
            top.tricontourf(before.u[:, 0] * 100, before.u[:, 1] * 100, before.x[:, 2] * 100,
                            levels=8, cmap="Greys", alpha=0.35, zorder=0)
        ea = set(map(tuple, after.edges()))
        eb = set(map(tuple, e))
        e2, F2 = _edge_F(after, rep.R)
        bot.add_collection(LineCollection(after.u[e2] * 100, colors=cmap(np.clip(F2, 0, 1)), lw=1.3))
        if name == "flip":
            gone = np.array([k for k in eb if k not in ea])
            new = np.array([k for k in ea if k not in eb])
            if len(gone):
                top.add_collection(LineCollection(before.u[gone] * 100, colors="tab:orange", lw=2.6,
                                                  linestyles="--"))
            if len(new):
                bot.add_collection(LineCollection(after.u[new] * 100, colors="tab:orange", lw=2.6))
        if name == "split":
            fresh = np.nonzero(rep.origin_kind != 0)[0]
            bot.plot(*(after.u[fresh] * 100).T, "o", color="tab:red", ms=4)
        if name == "collapse":
            kept = set(int(v) for v in rep.origin_vertices[rep.origin_kind == 0, 0])
            gone_v = np.array([i for i in range(before.vertex_count) if i not in kept], np.int64)
            top.plot(*(before.u[gone_v] * 100).T, "x", color="tab:red", ms=6, mew=1.6)
        top.plot(*(before.u * 100).T, ".", color="k", ms=3)
        bot.plot(*(after.u * 100).T, ".", color="k", ms=3)
        top.set_title(f"({'abc'[col]}) {name}: before, {len(before.faces)} triangles\n{note}",
                      fontsize=9)
        bot.set_title(f"after: {len(after.faces)} triangles; {rep.splits} splits, {rep.flips} flips, "
                      f"{rep.collapses} collapses; max F {rep.max_F:.2f}", fontsize=9)
        for a in (top, bot):
            a.set_aspect("equal"), a.autoscale_view(), a.tick_params(labelsize=7)
            a.set_xlabel("material u (cm)", fontsize=8)
    sm = plt.cm.ScalarMappable(cmap=cmap, norm=plt.Normalize(0, 1))
    fig.colorbar(sm, cax=fig.add_axes([0.925, 0.2, 0.012, 0.6]),
                 label="F_ij = u_ij^T (R_i + R_j)/2 u_ij (eq. 4)")
    handles = [Line2D([], [], color="tab:red", lw=2.4, label="edge with F > 1: must be split"),
               Line2D([], [], color="tab:red", marker="o", ls="", ms=4, label="vertex made by a split"),
               Line2D([], [], color="tab:orange", lw=2.6, ls="--", label="edge flipped away"),
               Line2D([], [], color="tab:orange", lw=2.6, label="edge flipped in"),
               Line2D([], [], color="tab:red", marker="x", ls="", mew=1.6, label="vertex merged away"),
               Line2D([], [], color=cmap(0.6), lw=1.3, label="edge with F <= 1")]
    fig.legend(handles=handles, loc="lower center", ncol=6, fontsize=8.5)
    fig.subplots_adjust(bottom=0.12, top=0.86, hspace=0.35, wspace=0.15, left=0.04, right=0.91)
    return _finish(fig, "Fig. 6  Adaptive remeshing: split, flip and collapse (knit/remesh.py)")


# ============================================================== Fig. 6b: the adaptive sweater

def fig_adaptive(ctx: Context):
    """Paper Fig. 6 on the real garment: the loop lattice and the mesh
    knit.adaptive makes of it from the current shape, faces coloured by layer."""
    plt = _plt()
    from matplotlib.collections import PolyCollection
    from matplotlib.patches import Patch
    from knit.adaptive import remesh_current
    from knit.layers import NAMES
    from knit.render import LAYER_COLORS
    sim = ctx.sim
    V = sim.vertex_count
    x = sim.model.positions().astype(np.float64)
    labels = np.asarray(sim.layers.labels, np.int64)
    remesher, res = remesh_current(sim)
    T = res.transfer.tocsr()
    outer = T @ x[V:]                                   # the adaptive mesh on the outer layer
    # each new vertex takes the layer of the lattice vertex that weighs most in it
    # (as HybridLayers.remap)
    new_label = labels[np.asarray(T.argmax(axis=1)).ravel()]
    F_new = np.asarray(res.mesh.faces, np.int64)
    face_lab = lambda lab, F: np.array([np.bincount(lab[f], minlength=3).argmax() for f in F])
    body = (sim.body_vertices(), sim.avatar.rest_mesh()[1], (0.8, 0.76, 0.7))
    panels = (("(a) loop lattice, front", x[V:], sim.garment.faces, labels, 0.0),
              ("(b) adaptive, front", outer, F_new, new_label, 0.0),
              ("(c) adaptive, back", outer, F_new, new_label, 180.0))
    fig, axes = plt.subplots(1, 3, figsize=(14, 4.4))
    for ax, (name, X, F, lab, yaw) in zip(axes, panels):
        view = _view(yaw, 8.0)
        _shaded_mesh(ax, [body, (X, F, 0.25 + 0.75 * LAYER_COLORS[face_lab(lab, F)])], view)
        P = X @ view.T                                  # edges of the faces turned to the viewer
        tri = P[F]
        facing = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])[:, 2] > 0
        dense = len(F) > 8000            # hairlines: smoothed and light, or a dense mesh goes black
        ax.add_collection(PolyCollection(tri[facing][:, :, :2], facecolors="none",
                                         edgecolors=(0.1, 0.1, 0.12, 0.3 if dense else 0.45),
                                         linewidths=0.3, antialiased=dense))
        ax.set_title(f"{name}: {len(X)} vertices", fontsize=10)
        ax.set_xticks([]), ax.set_yticks([])
        ax.set_ylim(0.8, 1.5)
    handles = [Patch(fc=0.25 + 0.75 * LAYER_COLORS[k], label=f"{NAMES[k]} (tension x "
                     f"{remesher.params.layer_scale[k]:g})") for k in range(3)]
    handles.append(Patch(fc=(0.8, 0.76, 0.7), label="body"))
    fig.legend(handles=handles, loc="lower center", ncol=4, fontsize=9)
    fig.text(0.5, 0.915, f"frame {sim.frame} of '{sim.clip.name}': {res.mesh.vertex_count} of {V} "
             f"vertices ({res.mesh.vertex_count / V:.0%}); every edge F <= {max(res.max_F, res.max_F_locked):.2f}, "
             f"smallest angle {res.min_angle_deg:.0f} deg; {res.splits} splits, {res.flips} flips, "
             f"{res.collapses} collapses in {res.ms / 1e3:.1f} s.\nSeams (back, underarms, join "
             "round) stay at the lattice: locked, shared by two charts", ha="center", va="top",
             fontsize=9)
    fig.subplots_adjust(bottom=0.1, top=0.8, wspace=0.05, left=0.01, right=0.99)
    return _finish(fig, "Fig. 6b  The sweater's adaptive mesh (knit/adaptive.py): "
                        "loose and curved refined, floating and smooth coarsened")


# ============================================================== Fig. 7: layers

def fig_layers(ctx: Context):
    """Paper Fig. 7: the sweater coloured by layer at the paper's proportions."""
    plt = _plt()
    from matplotlib.patches import Patch
    from knit.layers import NAMES
    from knit.render import LAYER_COLORS
    sim = ctx.sim
    x = sim.model.positions().astype(np.float64)
    V = sim.vertex_count
    labels = np.asarray(sim.layers.labels, np.int64)
    face_lab = np.array([np.bincount(labels[f], minlength=3).argmax() for f in sim.garment.faces])
    body_F = sim.avatar.rest_mesh()[1]
    body = (sim.body_vertices(), body_F, (0.8, 0.76, 0.7))
    garment = (x[V:], sim.garment.faces, LAYER_COLORS[face_lab])
    fig, axes = plt.subplots(1, 3, figsize=(14, 5.4), gridspec_kw={"width_ratios": [1, 1, 0.75]})
    for ax, (name, yaw) in zip(axes, (("(a) front", 0.0), ("(b) back", 180.0))):
        _shaded_mesh(ax, [body, garment], _view(yaw, 8.0))
        ax.set_title(name), ax.set_xticks([]), ax.set_yticks([])
        ax.set_ylim(0.8, 1.5)
    counts = np.bincount(labels, minlength=3)
    sigma = sim.layers.sigma()
    bins = np.linspace(0.0, float(sigma.max()) + 1e-9, 40)
    axes[2].hist([sigma[labels == k] for k in range(3)], bins=bins, stacked=True,
                 color=[LAYER_COLORS[k] for k in range(3)])
    axes[2].set_title("(c) region factor sigma_i by layer")
    axes[2].set_xlabel("sigma = a G/Gmax + (1-a) D/Dmax", fontsize=9)
    axes[2].set_ylabel("vertices", fontsize=9)
    axes[2].grid(alpha=0.2)
    handles = [Patch(fc=LAYER_COLORS[k], label=f"{NAMES[k]}: {counts[k]} vertices "
                     f"({counts[k] / V:.0%}, asked {sim.layers.ratios[k]:.2f})") for k in range(3)]
    handles.append(Patch(fc=(0.8, 0.76, 0.7), label="body"))
    fig.legend(handles=handles, loc="lower center", ncol=4, fontsize=9)
    fig.text(0.5, 0.9, f"frame {sim.frame} of '{sim.clip.name}'; tight and loose: particle system "
             "(Verlet); floating: near-rigid. Layers by sorted sigma (smoothed, small islands "
             "absorbed, so the shares are close to, not exactly, those asked)", ha="center", fontsize=9)
    fig.subplots_adjust(bottom=0.17, top=0.84, wspace=0.16, left=0.01, right=0.98)
    return _finish(fig, f"Fig. 7  The sweater by layer at {'/'.join(f'{r:.2f}' for r in PAPER_RATIOS)}")


# ============================================================== the registry

FIGURES = (
    ("fig1_framework", fig_framework),
    ("fig2_cuboid", fig_cuboid),
    ("fig3_plain_knit", fig_plain_knit),
    ("fig3b_bonding", fig_bonding),
    ("fig3c_stitches", fig_stitches),
    ("fig4_rings", fig_rings),
    ("fig5_newton", fig_newton),
    ("fig6_remesh", fig_remesh),
    ("fig6b_adaptive", fig_adaptive),
    ("fig7_layers", fig_layers),
)
NEEDS_TAICHI = {"fig6b_adaptive", "fig7_layers"}


def save_figure(fig, path: Path, dpi: int = DPI) -> int:
    """Write fig as PNG atomically; returns the file's size in bytes."""
    from knit.export import atomic_write
    plt = _plt()
    try:
        atomic_write(Path(path), lambda p: fig.savefig(p, format="png", dpi=dpi))
    finally:
        plt.close(fig)
    return Path(path).stat().st_size


def write_all(out: Path, ctx: Context, names=None, progress: bool = True) -> list[tuple[str, Path, int]]:
    """Build and save the figures (all, or those named); returns (name, path, bytes)."""
    from tqdm import tqdm
    todo = [(n, f) for n, f in FIGURES if names is None or n in names]
    done = []
    for name, build in tqdm(todo, desc="knitsim illustrate", unit="figure", disable=not progress):
        fig, _ = build(ctx)
        path = Path(out) / f"{name}.png"
        size = save_figure(fig, path)
        if size > MAX_BYTES:                       # keep every PNG small: retry coarser
            fig, _ = build(ctx)
            size = save_figure(fig, path, dpi=int(DPI * 0.75))
        done.append((name, path, size))
    return done


# ============================================================== command line

def add_parser(subparsers):
    """Register `illustrate --out DIR` on an argparse subparsers object."""
    s = subparsers.add_parser("illustrate", help="write the model's figures (PNG) for teaching")
    s.add_argument("--out", default="out/figures", help="folder for the PNGs (created)")
    s.add_argument("--scene", help=f"scene TOML (default {PREVIEW_SCENE})")
    s.add_argument("--frames", type=int, default=30,
                   help="frames simulated before the layers figure (default 30)")
    s.add_argument("--only", nargs="+", choices=[n for n, _ in FIGURES], metavar="NAME",
                   help="only these figures: " + ", ".join(n for n, _ in FIGURES))
    return s


def check_out_dir(out: Path) -> None:
    """Create the output folder or raise OutputError (one line)."""
    from knit.export import OutputError
    if out.exists() and not out.is_dir():
        raise OutputError(f"{out}: exists and is not a folder")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise OutputError(f"{out}: cannot create folder ({e.strerror})") from None
    if not os.access(out, os.W_OK):
        raise OutputError(f"{out}: no permission to write in this folder")


def cmd(args) -> int:
    from knit.cli import UsageError
    if args.frames < 0:
        raise UsageError(f"--frames: must be >= 0, got {args.frames}")
    out = Path(args.out)
    check_out_dir(out)
    ctx = Context(args.scene, frames=args.frames)
    names = set(args.only) if args.only else None
    if names is None or names & NEEDS_TAICHI:
        from knit.cli import init_taichi
        init_taichi("cpu")
    done = write_all(out, ctx, names, progress=os.environ.get("KNITSIM_PROGRESS") != "0")
    for name, path, size in done:
        print(f"wrote {path} ({size // 1024} KB)")
    return 0
