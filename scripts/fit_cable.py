"""Fit the 2/2 cable cross's point offsets for yarn clearance.

    python scripts/fit_cable.py [--out assets/stitches/cable_cross.json] [--rounds 8]

The cross map (`knit.stitches.cable_shear`) moves a pair of loops two wales
within one course; alone, it leaves parts of the travelling loops 0.25-0.4
yarn diameters apart. This moves every bonding point of the cross's loops
(the loops of the cable course and the heads of the course below, which reach
into it: the "cable family" of contexts) by an offset per context and point,
minimising

    sum over yarn-sample pairs closer than 1.0 d, not neighbours along the yarn,
        of ((1.0 d - distance) / d)^2
    + LAM_SMALL * sum |offset / d|^2             (stay near the map)
    + LAM_SMOOTH * sum |second difference of offset along the loop / d|^2
    + a steep penalty above g = G_LIM and below G_MIN (the cable stays near the fabric)

with the cable loops' heads (template b >= 1.05, in the course above) pinned
to the map, at the crossed wales, so that the course above catches plain heads.

by L-BFGS, with the close pairs re-found each round. The yarn samples are the
cardinal spline (knit.yarn.cardinal_segments, 6 samples a segment)
through the bonding points of a periodic flat swatch at the default gauge
(a -> (wale + a) w, b -> (course + b) c, g -> g t), so they are linear in the
offsets and the gradient is exact. The charts fitted together: left and right
crosses on purl and knit ground, crossed every 6th, 4th, 3rd and 2nd course,
left and right by turns every 4th and 2nd course, and two crosses side by
side (each way round); an offset is shared by every loop of its context in
all of them. A loop that is crossed and also
under a cross in the very next course has a context of its own that this
does not fit (it keeps the map alone).

Takes about 15 minutes on 2 cores. Writes the JSON that knit.stitches reads
(`cross_offsets`), atomically.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
import scipy.sparse as sp
from scipy.optimize import minimize
from scipy.spatial import cKDTree

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from knit.chart import parse_chart                                    # noqa: E402
from knit.config import Gauge                                          # noqa: E402
from knit.loops import band_courses, place_loops, swatch               # noqa: E402
from knit.yarn import cardinal_segments                                # noqa: E402
import knit.stitches                                                   # noqa: E402
from knit.stitches import CROSS_FIT, LoopShape, Stitch, in_cross, stitch_context, template  # noqa: E402

knit.stitches.cross_offsets = dict     # fit from the map alone, not from a previous fit

GAUGE = Gauge()
W, C, T, D = GAUGE.wale_spacing, GAUGE.course_spacing, GAUGE.thickness, GAUGE.yarn_diameter
SCALE = np.array([W, C, T])
SAMPLES = 6
TARGET = 1.0 * D        # clearance the overlap term asks for (the tests ask 0.9 d)
CUTOFF = 1.5 * D        # pairs looked at in a round
LAM_SMALL, LAM_SMOOTH = 0.02, 1.0
G_LIM = 1.6      # no further out than 0.6 t beyond the outer layer (soft: the front pair,
                 # which must pass over the back pair, ends up to 0.83 t out; the map, 1.57 t)
G_MIN = LoopShape().g_deep       # nor deeper behind than a tuck loop

CHARTS = {f"{side} every {p} on {ground}": parse_chart(
              "\n".join([f"{g}kkkk{g}"] * (p - 1) + [f"{g}{x * 4}{g}"]))
          for side, x in (("left", "<"), ("right", ">"))
          for ground, g in (("purl", "p"), ("knit", "k"))
          for p in (6, 4, 3, 2) if ground == "purl" or p == 6}
CHARTS.update({f"left and right by turns every {p}": parse_chart(
                   "\n".join(([f"pkkkkp"] * (p - 1) + ["p>>>>p"] + ["pkkkkp"] * (p - 1) + ["p<<<<p"])))
               for p in (4, 2)})
CHARTS.update({f"side by side {pair}": parse_chart("\n".join(["kkkkkkkkkk"] * 3 + [f"k{pair}k"]))
               for pair in ("<<<<>>>>", ">>>><<<<", "<<<<<<<<", ">>>>>>>>")})


class FlatSwatch:
    """A chart on a periodic flat swatch: yarn samples = S @ bonding points + shift."""

    def __init__(self, chart, shape, table):
        n_w, n_c = 2 * chart.width, 2 * chart.height + 4
        sw = swatch(GAUGE, n_w, n_c, closed=True)
        pl = place_loops(sw, chart, GAUGE, shape)
        courses = band_courses(sw)
        ctxs = [stitch_context(chart, int(courses[j]), k, n_w, True)
                for j in range(len(sw.bands)) for k in range(n_w)]
        self.pl, self.period = pl, n_w * W
        abg = pl.bp_abg.astype(np.float64)
        self.base = np.stack([abg[:, 0] * W, (pl.loop_course[pl.loop_id] + abg[:, 1]) * C,
                              abg[:, 2] * T], axis=1)
        self.var = np.full(len(abg), -1)            # bonding point -> row of the offset table
        for li, ctx in enumerate(ctxs):
            if ctx in table:
                o, k = table[ctx]
                a, b = pl.loop_start[li], pl.loop_start[li + 1]
                if b - a == k:
                    self.var[a:b] = o + np.arange(k)
        self._sampling()

    def _sampling(self):
        """S and shift from cardinal_segments, which is linear: each closed
        course as an open spline through its points extended by one point
        before (the last, a period back) and two after (the first two, a
        period on), whose segments 1..n are the periodic yarn; sampled on the
        identity plus a column of the period shifts."""
        pl, blocks, yarn_of = self.pl, [], []
        for y in range(pl.yarn_count):
            a, b = int(pl.yarn_start[y]), int(pl.yarn_start[y + 1])
            n = b - a
            ext = np.zeros((n + 3, n + 1))
            ext[np.arange(n + 3), np.r_[n - 1, np.arange(n), 0, 1]] = 1.0
            ext[:, n] = np.r_[-1.0, np.zeros(n), 1.0, 1.0]
            c = cardinal_segments(ext, False, SAMPLES, pl.shape.tension)[SAMPLES:(n + 1) * SAMPLES]
            blocks.append((a, n, c))
            yarn_of += [y] * len(c)
        r = sum(len(c) for _, _, c in blocks)
        self.S = sp.lil_matrix((r, len(self.base)))
        self.shift = np.zeros((r, 3))
        row = 0
        for a, n, c in blocks:
            self.S[row:row + len(c), a:a + n] = c[:, :n]
            self.shift[row:row + len(c), 0] = c[:, n] * self.period   # a course wraps round
            row += len(c)
        self.S = self.S.tocsr()
        self.yarn_of = np.asarray(yarn_of)
        self.ystart = np.searchsorted(self.yarn_of, np.arange(pl.yarn_count + 1))

    def samples(self, offsets):
        B = self.base.copy()
        m = self.var >= 0
        B[m] += offsets[self.var[m]] * SCALE
        return self.S @ B + self.shift

    def delta(self, P, i, j):
        d = P[i] - P[j]
        d[:, 0] -= self.period * np.round(d[:, 0] / self.period)
        return d

    def pairs(self, P, cutoff):
        """Sample pairs closer than cutoff that are not within 2 d along one yarn."""
        Q = P.copy()
        Q[:, 0] %= self.period
        Q[:, 1:] += 5.0
        pr = cKDTree(Q, boxsize=[self.period, 10.0, 10.0]).query_pairs(cutoff, output_type="ndarray")
        i, j = pr[:, 0], pr[:, 1]
        arc, lap = np.zeros(len(P)), np.zeros(self.pl.yarn_count)
        for y in range(self.pl.yarn_count):
            a, b = self.ystart[y], self.ystart[y + 1]
            seg = np.linalg.norm(np.diff(np.vstack([P[a:b], P[a:a + 1] + [self.period, 0, 0]]),
                                         axis=0), axis=1)
            arc[a:b] = np.concatenate([[0.0], np.cumsum(seg[:-1])])
            lap[y] = seg.sum()
        da = np.abs(arc[i] - arc[j])
        da = np.minimum(da, lap[self.yarn_of[i]] - da)
        far = (self.yarn_of[i] != self.yarn_of[j]) | (da >= 2 * D)
        return i[far], j[far]

    def clearance(self, offsets) -> float:
        """Smallest distance between non-neighbouring yarn samples, in d."""
        P = self.samples(offsets)
        i, j = self.pairs(P, CUTOFF)
        return float(np.linalg.norm(self.delta(P, i, j), axis=1).min() / D) if len(i) else 1.5


def fit(rounds: int, iterations: int = 120):
    shape = LoopShape.from_gauge(GAUGE)
    family = set()
    for chart in CHARTS.values():
        for course in range(chart.height):
            for wale in range(2 * chart.width):
                ctx = stitch_context(chart, course, wale, 2 * chart.width, True)
                if in_cross(ctx):
                    family.add(ctx)
    family = sorted(family, key=repr)
    table, n = {}, 0
    for ctx in family:
        k = len(template(ctx, shape, fitted=False))
        table[ctx] = (n, k)
        n += k
    swatches = {name: FlatSwatch(chart, shape, table) for name, chart in CHARTS.items()}
    base = np.concatenate([template(ctx, shape, fitted=False) for ctx in family])
    g_base = base[:, 2]
    # a cable loop's head (b >= 1.05, in the course above, where the map is
    # plain again) stays where the map puts it, at the crossed wale, so that
    # the course above catches it as a plain head
    cable = np.concatenate([np.full(table[ctx][1], ctx.stitch == Stitch.CABLE) for ctx in family])
    pinned = cable & (base[:, 1] >= 1.05)
    rows, cols, vals, r = [], [], [], 0                 # second differences along each loop
    for o, k in table.values():
        for p in range(1, k - 1):
            rows += [r] * 3
            cols += [o + p - 1, o + p, o + p + 1]
            vals += [1.0, -2.0, 1.0]
            r += 1
    L = sp.csr_matrix((vals, (rows, cols)), shape=(r, n))
    print(f"{len(family)} contexts, {n} points, {len(swatches)} charts", flush=True)

    x = np.zeros(n * 3)
    bounds = [(0.0, 0.0) if p else (None, None) for p in np.repeat(pinned, 3)]
    for rnd in range(rounds):
        t0 = time.time()
        pairs = [(sw, sw.pairs(sw.samples(x.reshape(n, 3)), CUTOFF)) for sw in swatches.values()]

        def energy(xf):
            off = xf.reshape(n, 3)
            E, g = 0.0, np.zeros((n, 3))
            for sw, (i, j) in pairs:
                P = sw.samples(off)
                dv = sw.delta(P, i, j)
                dist = np.linalg.norm(dv, axis=1)
                h = np.maximum(0.0, TARGET - dist)
                E += (h * h).sum() / D**2
                gp = (-2.0 * h / np.maximum(dist, 1e-12) / D**2)[:, None] * dv
                gP = np.zeros_like(P)
                np.add.at(gP, i, gp)
                np.add.at(gP, j, -gp)
                gB = sw.S.T @ gP
                m = sw.var >= 0
                np.add.at(g, sw.var[m], gB[m] * SCALE)
            om = off * SCALE / D
            E += LAM_SMALL * (om * om).sum()
            g += LAM_SMALL * 2.0 * om * SCALE / D
            Lo = L @ om
            E += LAM_SMOOTH * (Lo * Lo).sum()
            g += LAM_SMOOTH * 2.0 * (L.T @ Lo) * SCALE / D
            over = np.maximum(0.0, g_base + off[:, 2] - G_LIM)
            under = np.maximum(0.0, G_MIN - g_base - off[:, 2])
            E += 10.0 * ((over * over).sum() + (under * under).sum())
            g[:, 2] += 20.0 * (over - under)
            g[pinned] = 0.0
            return E, g.ravel()

        x = minimize(energy, x, jac=True, method="L-BFGS-B", bounds=bounds,
                     options={"maxiter": iterations}).x
        cl = {name: sw.clearance(x.reshape(n, 3)) for name, sw in swatches.items()}
        print(f"round {rnd + 1}/{rounds} ({time.time() - t0:.0f} s): clearance "
              f"{min(cl.values()):.3f} d (worst of {len(cl)} charts)", flush=True)
    off = x.reshape(n, 3)
    return family, table, off, cl


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=CROSS_FIT)
    ap.add_argument("--rounds", type=int, default=8)
    args = ap.parse_args(argv)
    if args.rounds < 1:
        ap.error("--rounds: must be >= 1")
    family, table, off, cl = fit(args.rounds)
    entries = []
    for ctx in family:
        o, k = table[ctx]
        c = ctx._asdict()
        c["stitch"] = int(c["stitch"])
        entries.append({"context": {key: int(v) for key, v in c.items()},
                        "points": np.round(off[o:o + k], 5).tolist()})
    data = {"about": "offsets (a, b, g) in cell units added to knit.stitches.template's points "
                     "of each context; written by scripts/fit_cable.py",
            "gauge": {"wale_spacing": W, "course_spacing": C, "thickness": T, "yarn_diameter": D},
            "flat_clearance_d": {name: round(v, 4) for name, v in cl.items()},
            "offsets": entries}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    tmp = args.out.with_suffix(".tmp")
    tmp.write_text(json.dumps(data, indent=1) + "\n")
    os.replace(tmp, args.out)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
