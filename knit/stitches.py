"""Stitch library: each stitch type a template of bonding points in its cell.

Cell coordinates (DESIGN.md part 3): a along the course (0..1 across the
loop's wale, from its left foot to its right foot), b along the wale (0 at
the loop's feet on its band's lower ring, 1 at the upper ring: one course
spacing c), g across the thickness (0 inner layer, toward the body; 1 outer).
The outer side is the technical face: knit legs show there as V's.

The plain knit loop (paper Fig. 3), left half from the foot up, then the
crown, then the right half mirrored about a = 1/2 (16 bonding points):

    P0  foot: the sinker arc between two loops, at the back
    P1  entry: the leg crosses the flank of the head of the course below,
        BEHIND it (a knit loop is pulled through from the back)
    Q1  inside that head, on the way to the front
    P2  neck: the leg crosses the shoulder of the head below IN FRONT of it
    L   the leg, in front
    P3  flank of the own head, one course up, in front: the loop above enters behind it
    Q3  on the way to the back
    P4  shoulder, at the back: the loop above's neck passes in front of it
    top the crown, at the back

so the template reaches b ~ 1.6 into the next course and consecutive courses
interlock: seen from the front, each leg of the loop above crosses this
loop's head twice, once behind it and once in front (tests check it). The
course spacing splits as c = h1 + h2 (paper Fig. 3): h1 = (b(P4) - b(P3)) c
is the head, the interlocking zone where it wraps the legs of the loop above
(2.6 mm at the default gauge), h2 = c - h1 the free leg (3.0 mm)
(`LoopShape.h1`, `.h2`). The point positions were fitted numerically (see
`LoopShape`); plain knit uses l = 31.5 mm of yarn a loop (l/c 5.6, l/w 4.3).

Purl is the knit loop mirrored across the thickness (g -> 1 - g). Which way
a head faces is decided by the loop that passes through it, so the head
points (P3..top) take their depth from the stitch above (knit: head at the
back; purl: head at the front) and the lower points (P0..L) from the stitch
itself: knit over purl, purl over knit (garter, seed, ribs) interlock too.

Tuck and miss: the loop below a tuck or a miss is not knitted off; it is
held, elongated by one course (its head points move up by one course, more
for a column of several; its leg gets one more point) and is caught by the
next knitted course. A miss floats straight across its cell just above the
feet, on the held loop's head side (behind a knit wale). A tuck's loop is
taken up but not knitted: it rises on the held loop's head side, behind
everything (g_deep), elongated into the course above, whose loop covers its
crown: held over two courses.

Cable (2/2 cross, `<<<<` or `>>>>`): the four loops of the group keep their
feet in their own wales and their heads go to the crossed positions (the
loops at positions 0,1 to 2,3 and back), so the course above knits into the
swapped order. The crossing is a map of each pair's two wale columns over the
cable course (`cable_shear`), the heads of the course below (which reach into
it) moving with it: the pair that passes in front (left cross: the pair
travelling left; right cross: travelling right) is lifted in front of the
fabric and the other pushed a little behind it; each pair widens while the
pairs cross, and each loop is turned about its wale; the crossing loops carry
three times the template's points so that the yarn follows the map. Two
wales of travel within one course of cells leaves the map's yarns 0.25-0.4 d
apart, so every point of the cross's loops then gets an offset fitted for
clearance (`cross_offsets`, scripts/fit_cable.py): at rest the cross keeps
0.93 d, like every other stitch, for crosses on purl or knit ground, every
2nd to 6th course, left and right by turns, side by side. LIMITATION: a
loop that is crossed and crossed again in the very next course (no plain
course between two crosses of the same columns) has a context the fit has
not seen; it keeps the map alone, and its yarns come closer than 0.9 d.
"""
from __future__ import annotations

import enum
import functools
import json
from dataclasses import dataclass, replace
from pathlib import Path
from typing import NamedTuple

import numpy as np

# Per-point offsets of the cable cross's loops, fitted for yarn clearance by
# scripts/fit_cable.py (see `cross_offsets`).
CROSS_FIT = Path(__file__).resolve().parent.parent / "assets" / "stitches" / "cable_cross.json"


class Stitch(enum.IntEnum):
    """Stitch types; the values are the `stitch` codes of the yarn npz."""
    KNIT = 0
    PURL = 1
    TUCK = 2
    MISS = 3
    CABLE = 4


# Knit-like stitches pass their loop through the loop below from the back.
_SIDE = {Stitch.KNIT: 1, Stitch.PURL: -1, Stitch.CABLE: 1, Stitch.TUCK: 1, Stitch.MISS: 1}


@dataclass(frozen=True)
class LoopShape:
    """Dimensionless template parameters: (a, b) in cell units, g in layer
    units, for the left half of a knit loop whose head a knit loop catches
    (purl mirrors g); named by the points of the module docstring.

    Fitted numerically for the default gauge (w 7.4 mm, c 5.6 mm, t 4 mm,
    d 2 mm), which is close to a jammed plain knit (w ~ 3.7 d): minimise the
    overlap of the yarns (spline samples closer than 1.05 d, periodic swatches
    of stockinette, garter, 1x1 rib and seed) plus a penalty pulling the loop
    length to Munden's l/c ~ 5.35, by L-BFGS from a hand-made start. Result:
    at least 0.92 d between non-neighbouring yarn parts at rest for every
    knit/purl composition, l/c 5.6, l/w 4.3. The depths reach a little past
    the layers (g from 0.04 to 0.99 here, tuck loops at g_deep): the yarn is
    2.5 d thick where the particle layers are 2 d apart.
    """
    g0: float = 0.3881
    a1: float = 0.1122
    b1: float = 0.0831
    g1: float = 0.3041
    aq1: float = 0.3556
    bq1: float = 0.2401
    gq1: float = 0.3985
    a2: float = 0.3585
    b2: float = 0.6374
    g2: float = 0.7623
    al: float = 0.3435
    bl: float = 0.7039
    gl: float = 0.8030
    a3: float = 0.1930
    b3: float = 1.0835
    g3: float = 0.9908
    aq3: float = 0.1277
    bq3: float = 1.5149
    gq3: float = 0.4003
    a4: float = 0.3138
    b4: float = 1.5483
    g4: float = 0.0542
    b_top: float = 1.5904
    g_top: float = 0.0453
    tension: float = 0.0875  # cardinal spline tension these points are meant for (0 = Catmull-Rom)
    b_float: float = 0.3    # height of a miss float over its feet
    g_deep: float = -0.45   # tuck loops: behind everything
    cable_depth: float = 0.8  # a cable's front pair is lifted, its back pair pushed, by this much
    c: float = 0.0056       # m, course spacing (to report h1, h2)

    @classmethod
    def from_gauge(cls, gauge) -> "LoopShape":
        """The shape for a gauge: the in-cell positions are kept; the depths
        keep their distance in yarn diameters (scaled by (d/t) / (d/t)_default
        about the mid-layer)."""
        ref = cls()
        k = (float(gauge.yarn_diameter) / float(gauge.thickness)) / (0.002 / 0.004)
        k = max(0.25, min(k, 2.0))
        names = ("g0", "g1", "gq1", "g2", "gl", "g3", "gq3", "g4", "g_top", "g_deep")
        return replace(ref, c=float(gauge.course_spacing), cable_depth=ref.cable_depth * k,
                       **{n: 0.5 + (getattr(ref, n) - 0.5) * k for n in names})

    @property
    def h1(self) -> float:
        """Head height, m: the interlocking zone between the points where the
        loop above enters (P3) and leaves (P4) this loop's head."""
        return (self.b4 - self.b3) * self.c

    @property
    def h2(self) -> float:
        """Leg height, m: the rest of the course spacing (c = h1 + h2)."""
        return self.c - self.h1


class StitchContext(NamedTuple):
    """What a loop's template depends on, read from the chart around it.

    stitch   the loop's own stitch
    above    +1 if the loop that catches this loop's head is knit-like, -1 purl
    held     courses this loop is held for (tucks / misses above it)
    sub      position 0..3 in a cable group (0 otherwise)
    travel   wales the head moves sideways (cable: +2 / -2; else 0)
    depth    cable crossing: +1 lifted to the front, -1 pushed back, 0 none
    below    +1 if the loop under a tuck or miss (the held loop) is knit-like, -1 purl
    travel_above, depth_above   the same for a cable crossed in the course above,
             whose shear this loop's head (reaching into that course) follows
    """
    stitch: Stitch
    above: int = 1
    held: int = 0
    sub: int = 0
    travel: int = 0
    depth: int = 0
    below: int = 1
    travel_above: int = 0
    depth_above: int = 0
    sub_above: int = 0


def stitch_context(chart, course: int, wale: int, n_wales: int, closed: bool = True) -> StitchContext:
    """The context of the loop at (course, wale) of a band holding n_wales loops.
    A cable group that the end of the ring cuts short is knitted plain."""
    cell = _cell(chart, course, wale, n_wales)
    held, above = 0, 1
    for up in range(1, 4):
        st = _cell(chart, course + up, wale, n_wales).stitch
        if st in (Stitch.TUCK, Stitch.MISS):
            held += 1
            continue
        above = _SIDE[st]
        break
    below = 1
    if cell.stitch in (Stitch.TUCK, Stitch.MISS):
        held = 0
        for down in range(1, 4):                     # the held loop: first knitted stitch below
            st = _cell(chart, course - down, wale, n_wales).stitch
            if st not in (Stitch.TUCK, Stitch.MISS):
                below = _SIDE[st]
                break
    travel, depth = _cable_motion(cell)
    up = _cell(chart, course + 1, wale, n_wales)
    travel_up, depth_up = _cable_motion(up) if cell.stitch in (Stitch.KNIT, Stitch.PURL, Stitch.CABLE) \
        else (0, 0)
    return StitchContext(Stitch(cell.stitch), above, held, int(cell.sub), travel, depth, below,
                         travel_up, depth_up, int(up.sub) if travel_up else 0)


def _cable_motion(cell):
    """(travel in wales, depth +1 front / -1 back) of a cable cell, (0, 0) otherwise."""
    from knit.chart import Cross
    if cell.stitch != Stitch.CABLE:
        return 0, 0
    travel = 2 if cell.sub < 2 else -2
    moving_left = travel < 0
    front = moving_left if cell.cross == Cross.LEFT else not moving_left
    return travel, (1 if front else -1)


def _cell(chart, course, wale, n_wales):
    """Chart cell, with cable groups cut by the ring's end knitted plain."""
    from knit.chart import Cell
    cell = chart.cell(course, wale)
    if cell.stitch == Stitch.CABLE:
        start = wale - cell.sub
        if start < 0 or start + 4 > n_wales:
            return Cell(Stitch.KNIT)
    return cell


# ------------------------------------------------------------ templates

def _mirror_half(half: list, top: list) -> np.ndarray:
    """Left half (foot first) + crown -> the whole loop, the right half
    mirrored about a = 1/2 and reversed (the foot of the next loop closes it)."""
    right = [(1.0 - a, b, g) for a, b, g in half[1:][::-1]]
    return np.asarray(half + top + right, np.float64)


def _depth(g: float, side: int) -> float:
    return g if side > 0 else 1.0 - g


def knit_template(own: int, above: int, held: int, s: LoopShape) -> np.ndarray:
    """Knit (own = +1) or purl (-1) loop whose head is caught by a knit-like
    (above = +1) or purl-like (-1) loop `held` courses higher."""
    lo = lambda g: _depth(g, own)
    hi = lambda g: _depth(g, above)
    H = float(held)
    half = [(0.0, 0.0, lo(s.g0)), (s.a1, s.b1, lo(s.g1)), (s.aq1, s.bq1, lo(s.gq1)),
            (s.a2, s.b2, lo(s.g2)), (s.al, s.bl, lo(s.gl))]
    if held:                              # a held loop's leg runs straight up to the same head
        half.append((s.al, s.bl + H, lo(s.gl)))
    half += [(s.a3, s.b3 + H, hi(s.g3)), (s.aq3, s.bq3 + H, hi(s.gq3)), (s.a4, s.b4 + H, hi(s.g4))]
    return _mirror_half(half, [(0.5, s.b_top + H, hi(s.g_top))])


def miss_template(below: int, s: LoopShape) -> np.ndarray:
    """A straight float across the cell, a little above the feet, on the held
    loop's head side (behind a knit wale, in front of a purl wale)."""
    f = lambda g: _depth(g, below)
    return np.array([(0.0, 0.0, f(s.g0)), (0.3, s.b_float, f(s.g1)), (0.7, s.b_float, f(s.g1))],
                    np.float64)


def tuck_template(below: int, s: LoopShape) -> np.ndarray:
    """The tuck loop: from its feet out to the held loop's head side (the
    back of a knit wale), up past the held loop into the course above, its
    crown tucked under that course's loop."""
    f = lambda g: _depth(g, below)
    half = [(0.0, 0.0, f(s.g0)), (0.2, 0.35, f(s.g_deep)), (0.25, 1.0, f(s.g_deep)),
            (0.33, 1.45, f(s.g_deep))]
    return _mirror_half(half, [(0.5, 1.6, f(s.g_deep))])


def _smooth(u):
    u = np.clip(u, 0.0, 1.0)
    return u * u * (3.0 - 2.0 * u)


def _pchip(x, xs, ys):
    """Monotone cubic Hermite interpolation through (xs, ys), constant outside."""
    xs = np.asarray(xs, np.float64); ys = np.asarray(ys, np.float64)
    h = np.diff(xs); dl = np.diff(ys) / h
    m = np.zeros_like(ys)
    for i in range(1, len(xs) - 1):
        if dl[i - 1] * dl[i] > 0:
            w1, w2 = 2 * h[i] + h[i - 1], h[i] + 2 * h[i - 1]
            m[i] = (w1 + w2) / (w1 / dl[i - 1] + w2 / dl[i])
    x = np.clip(np.asarray(x, np.float64), xs[0], xs[-1])
    i = np.clip(np.searchsorted(xs, x) - 1, 0, len(h) - 1)
    t = (x - xs[i]) / h[i]
    t2, t3 = t * t, t * t * t
    return ((2 * t3 - 3 * t2 + 1) * ys[i] + (t3 - 2 * t2 + t) * h[i] * m[i]
            + (-2 * t3 + 3 * t2) * ys[i + 1] + (t3 - t2) * h[i] * m[i + 1])


# The 2/2 cross as profiles over the height u (courses) above the cable course's
# feet, monotone cubic through the knots (fitted numerically, see `cable_shear`):
# (knots u, values) for the travel fraction f, the pair's widening k, the twist
# of each loop about its wale (one leg in front of the other, layer units), and
# the depth offset of the front and of the back pair (in units of cable_depth).
_CROSS_TRAVEL = ((0.0, 0.3, 0.6, 0.85, 1.0), (0.0, 0.21, 0.21, 0.863, 1.0))
_CROSS_WIDEN = ((0.0, 0.3, 0.6, 0.85, 1.0), (1.0, 1.501, 1.553, 1.293, 1.0))
_CROSS_TWIST = ((0.0, 0.1, 0.5, 0.85, 1.05), (0.0, 0.041, 0.213, 0.304, 0.0))
_CROSS_EVEN = ((0.5, 0.7, 0.85, 1.0), (0.0, -0.035, -0.035, 0.0))
_CROSS_FRONT = ((-0.4, 0.0, 0.2, 0.8, 1.05), (0.0, 1.454, 1.600, 1.749, 0.0))
_CROSS_BACK = ((-0.4, 0.0, 0.2, 0.8, 1.05), (0.0, 0.510, 0.424, 0.424, 0.0))
_CROSS_DENSIFY = 3        # template points per knit-template segment in a crossing loop


def cable_shear(pts, travel, depth, b0, s, sub=0):
    """The cable cross as a map of a pair's two wale columns over one course.

    A point at height u = b - b0 above the crossing course's feet, at r wales
    from its pair's centre (loops `sub` 0,1 or 2,3), goes to the pair's centre
    moved travel * f(u) wales, at k(u) * r from it (the pair widens while the
    pairs cross: they are at different depths there); the front pair (depth
    +1) is lifted and the back pair pushed by the `_CROSS_FRONT` / `_CROSS_BACK`
    offsets, which begin in the legs of the course below (u from -0.4) so that
    the interlocking of the cable loop with the head below it keeps its depth
    order, and each loop is turned about its wale (`_CROSS_TWIST`: one leg a
    little in front of the other) so that its two slanted legs clear each
    other. At u <= 0 only the depth offset applies; at u >= 1.05 the point has
    moved travel wales and is back at its depth."""
    out = np.array(pts, np.float64)
    if travel == 0:
        return out
    u = out[:, 1] - b0
    pair = 0 if travel > 0 else 1
    r = sub - (2 * pair + 1) + out[:, 0]
    wave = np.sin(2 * np.pi * r)                 # + left, - right leg of each loop
    r = r - _pchip(u, *_CROSS_EVEN) * wave
    out[:, 0] = 2 * pair + 1 + travel * _pchip(u, *_CROSS_TRAVEL) + _pchip(u, *_CROSS_WIDEN) * r - sub
    lift = _pchip(u, *(_CROSS_FRONT if depth > 0 else _CROSS_BACK))
    twist = _pchip(u, *_CROSS_TWIST) * (u >= 0)
    out[:, 2] += depth * s.cable_depth * lift + np.sign(travel) * twist * wave
    return out


def _densify(pts, n, tension):
    """The loop with n-1 more points on its cardinal spline in each segment but
    the first and the last (which join the neighbouring loops), so that the
    cross's map bends the yarn between the template's points too."""
    if n <= 1:
        return pts
    P = np.vstack([pts[:1], pts, pts[-1:] + (pts[-1:] - pts[-2:-1])])
    out = [pts[0]]
    kk = 0.5 * (1.0 - tension)
    for i in range(1, len(pts)):
        p0, p1, p2, p3 = P[i - 1], P[i], P[i + 1], P[min(i + 2, len(P) - 1)]
        if i == 1 or i == len(pts) - 1:
            out.append(pts[i]); continue
        for j in range(1, n):
            v = j / n
            v2, v3 = v * v, v * v * v
            out.append((2 * v3 - 3 * v2 + 1) * p1 + (v3 - 2 * v2 + v) * kk * (p2 - p0)
                       + (-2 * v3 + 3 * v2) * p2 + (v3 - v2) * kk * (p3 - p1))
        out.append(pts[i])
    return np.asarray(out)


def cable_template(ctx: StitchContext, s: LoopShape) -> np.ndarray:
    """A knit loop of a 2/2 cross: feet in its own wale, head at the crossed
    position (`travel` wales over), mapped across its course (`cable_shear`)."""
    base = _densify(knit_template(1, ctx.above, ctx.held, s), _CROSS_DENSIFY, s.tension)
    return cable_shear(base, ctx.travel, ctx.depth, 0.0, s, ctx.sub)


def in_cross(ctx: StitchContext) -> bool:
    """A loop of a 2/2 cross: a cable loop, or a head reaching into a cable course."""
    return bool(ctx.travel or ctx.travel_above)


@functools.lru_cache(maxsize=1)
def cross_offsets() -> dict:
    """The fitted offsets of the 2/2 cross: StitchContext -> (K, 3) in cell
    units (a, b, g), added to `template`'s points of that context.

    The map (`cable_shear`) moves two wales within one course, and alone it
    leaves the travelling loops 0.25-0.4 d apart. scripts/fit_cable.py moves
    every point of the cross's loops (the four cable loops and the four heads
    of the course below, which reach into the cable course) to minimise the
    overlap of yarn samples closer than 1.0 d, plus a small pull to the map
    and a smoothness term along each loop, jointly over crosses on purl and
    knit ground, every 2nd to 6th course, left and right by turns and side
    by side (a periodic flat swatch at the default gauge). Applied in cell
    units at any gauge; a context the fit has not seen (a cross whose loop is
    also held, or crossed again in the very next course) keeps the map alone."""
    data = json.loads(CROSS_FIT.read_text())
    out = {}
    for entry in data["offsets"]:
        c = dict(entry["context"])
        ctx = StitchContext(Stitch(c.pop("stitch")), **{k: int(v) for k, v in c.items()})
        out[ctx] = np.asarray(entry["points"], np.float64)
    return out


def template(ctx: StitchContext, shape: LoopShape | None = None, fitted: bool = True) -> np.ndarray:
    """Bonding points (K,3) of one loop in cell coordinates (a, b, g), in
    yarn order; the next loop of the course starts at a = 1 with its foot.
    fitted=False leaves out the cross's fitted offsets (`cross_offsets`)."""
    s = shape or LoopShape()
    if ctx.stitch == Stitch.MISS:
        return miss_template(ctx.below, s)
    if ctx.stitch == Stitch.TUCK:
        return tuck_template(ctx.below, s)
    if ctx.stitch == Stitch.CABLE:
        out = cable_template(ctx, s)
    else:
        out = knit_template(_SIDE[ctx.stitch], ctx.above, ctx.held, s)
    if ctx.travel_above:                  # the head reaches into a crossing course: follow its shear
        out = _densify(out, _CROSS_DENSIFY, s.tension)
        head = out[:, 1] > 1.0 + _CROSS_FRONT[0][0]
        out[head] = cable_shear(out[head], ctx.travel_above, ctx.depth_above, 1.0, s, ctx.sub_above)
    if fitted and in_cross(ctx):
        off = cross_offsets().get(ctx)
        if off is not None and off.shape == out.shape:
            out = out + off
    return out
