"""The garment surface, built from the body by ease allowance (paper Fig. 4-5).

A bottom-up crew-neck yoke sweater, knit the way a real one is: a body tube
from the hem (hip) to the underarm, two sleeve tubes from the cuff (wrist) to
the underarm, then all three joined on one round (the join ring) and a yoke
that decreases to the neck. Each course is a ring of loops; each ring holds
round(girth / wale_spacing) loops, so the lattice keeps the gauge everywhere
and shaping happens by increases and decreases, as in knitting. The underarm
loops of body and sleeve are grafted (merged).

Garment rings at the characteristic rings (hip, waist, bust; wrist, elbow,
upper arm; neck) are the body's cross-section, fitted by a polynomial
(paper eq. 2, `fit_cross_section`), offset outward until the girth is the
body's plus the ring's ease; between characteristic rings the offset distance
is interpolated. The result is a general triangle mesh with material
coordinates, since adaptive remeshing changes it later.

Material coordinates per vertex: `piece` (Piece), `course` (ring index within
the piece) and `wale` (loop index along the ring, fractional where a ring
holds fewer loops), and `uv = (wale * w, course * c)` in metres.
"""
from __future__ import annotations

import enum
from dataclasses import dataclass, field

import numpy as np

from knit.avatar import Avatar, Bone, polygon_perimeter, sdf_numpy, vertex_normals
from knit.config import Scene


class Piece(enum.IntEnum):
    BODY = 0
    SLEEVE_L = 1
    SLEEVE_R = 2
    YOKE = 3


@dataclass
class Band:
    """Cells between two rings, in a material parameter space (t, course):
    t in [0,1) around the ring (the loft parameter), course lower -> upper.

    lower, upper   ring indices into Garment.rings
    t_lower        (n_lower,) float64, parameter of each lower-ring vertex
    t_upper        (n_upper,) float64, parameter of each upper-ring vertex
    faces          (start, stop): the band's triangles are Garment.faces[start:stop]
    """
    lower: int
    upper: int
    t_lower: np.ndarray
    t_upper: np.ndarray
    faces: tuple


@dataclass
class Garment:
    """The rest garment: inner surface positions and its lattice.

    vertices  (V,3) float64 m, the inner layer (toward the body) at rest
    normals   (V,3) float32, outward unit normals
    faces     (F,3) int32, counter-clockwise seen from outside
    piece     (V,) int8 Piece;  course (V,) int32;  wale (V,) float64 loops
    uv        (V,2) float64 m, material coordinates (wale * w, course * c)
    rings     list of (n_r,) int32 vertex ids, one closed course each, in knitting order
    ring_piece list of Piece per ring
    bands     list of Band: the strips of cells between a lower and an upper ring;
              the loops of a band hang from its lower ring's vertices, one each
    characteristic  name -> dict(ring index, body_girth m, ease m, center, e1, e2)
    """
    vertices: np.ndarray
    normals: np.ndarray
    faces: np.ndarray
    piece: np.ndarray
    course: np.ndarray
    wale: np.ndarray
    uv: np.ndarray
    rings: list
    ring_piece: list
    bands: list = field(default_factory=list)
    characteristic: dict = field(default_factory=dict)

    @property
    def vertex_count(self) -> int:
        return len(self.vertices)

    @property
    def loop_count(self) -> int:
        """One loop per cell: a band holds as many loops as its lower ring has
        vertices (the loop hangs in the cell above its vertex)."""
        return int(sum(len(self.rings[b.lower]) for b in self.bands))

    def ring_girth(self, r: int) -> float:
        """Perimeter of ring r, m."""
        return polygon_perimeter(self.vertices[self.rings[r]])


# ---------------------------------------------------------------- pure curve math

def fit_cross_section(points2d: np.ndarray, degree: int = 8):
    """Paper eq. 2: y = sum_i p_i x^i, fitted separately to the front and the
    back half of a closed cross-section (x lateral, y depth; a closed curve is
    no single graph). Returns (p_front, p_back, x_min, x_max)."""
    x, y = points2d[:, 0], points2d[:, 1]
    front, back = y >= 0.0, y < 0.0
    pf = np.polynomial.polynomial.polyfit(x[front], y[front], degree)
    pb = np.polynomial.polynomial.polyfit(x[back], y[back], degree)
    return pf, pb, float(x.min()), float(x.max())


def eval_cross_section(fit, n: int = 512) -> np.ndarray:
    """Sample the fitted curve (eq. 2) as a closed polygon, counter-clockwise in
    (x, y): +x side, front (+y), -x side, back. Cosine spacing in x keeps the
    sides (steep slope) well sampled."""
    pf, pb, x0, x1 = fit
    t = 0.5 - 0.5 * np.cos(np.linspace(0.0, np.pi, n // 2, endpoint=False))
    xf = x1 - (x1 - x0) * t                      # +x to -x along the front
    xb = x0 + (x1 - x0) * t                      # -x to +x along the back
    yf = np.polynomial.polynomial.polyval(xf, pf)
    yb = np.polynomial.polynomial.polyval(xb, pb)
    return np.concatenate([np.stack([xf, yf], 1), np.stack([xb, yb], 1)])


def offset_curve(p: np.ndarray, d: float) -> np.ndarray:
    """Closed 2-D polygon moved by d along its outward normal (p counter-clockwise)."""
    tangent = np.roll(p, -1, axis=0) - np.roll(p, 1, axis=0)
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True) + 1e-12
    normal = np.stack([tangent[:, 1], -tangent[:, 0]], axis=1)
    return p + d * normal


def offset_for_girth(p: np.ndarray, girth: float) -> float:
    """Offset distance that makes the curve's perimeter `girth`, by bisection
    (for a convex curve it is (girth - L) / 2 pi; a concave notch shrinks faster)."""
    lo, hi = -0.02, 0.2
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        if polygon_perimeter(offset_curve(p, mid)) < girth:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


def resample_closed(p: np.ndarray, n: int, start: int = 0) -> np.ndarray:
    """n points evenly spaced by arc length along a closed polygon, from p[start]."""
    p = np.roll(p, -start, axis=0)
    q = np.vstack([p, p[:1]])
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(q, axis=0), axis=1))])
    t = np.linspace(0.0, s[-1], n, endpoint=False)
    return np.stack([np.interp(t, s, q[:, k]) for k in range(p.shape[1])], axis=1)


def loft(ring_a: np.ndarray, ring_b: np.ndarray, ta: np.ndarray, tb: np.ndarray) -> list:
    """Triangulate the band between two closed rings of vertex ids, ring_a below
    ring_b, both running the same way round; ta, tb (in [0,1), increasing) say
    where each vertex lies around its ring. Advances on whichever ring is
    behind: equal counts give quads split in two, unequal counts give the
    triangles of an increase or a decrease."""
    na, nb = len(ring_a), len(ring_b)
    ta0 = ta[0]
    ta = (ta - ta0) % 1.0
    tb = (tb - ta0) % 1.0
    j0 = int(np.argmin(np.abs((tb + 0.5) % 1.0 - 0.5)))   # ring_b vertex nearest ring_a[0]
    rb = np.roll(ring_b, -j0)
    tb = np.roll(tb, -j0)
    tb0 = ((tb[0] + 0.5) % 1.0) - 0.5
    tbu = tb0 + (tb - tb[0]) % 1.0
    ta_next = np.append(ta[1:], 1.0)
    tb_next = np.append(tbu[1:], 1.0 + tb0)
    tris = []
    i = j = 0
    while i < na or j < nb:
        a0, a1 = ring_a[i % na], ring_a[(i + 1) % na]
        b0, b1 = rb[j % nb], rb[(j + 1) % nb]
        if j >= nb or (i < na and ta_next[i] <= tb_next[j]):
            tris.append((a0, a1, b0))
            i += 1
        else:
            tris.append((a0, b1, b0))
            j += 1
    return tris

def orient_outward(tris: np.ndarray, V: np.ndarray, outward: np.ndarray) -> np.ndarray:
    """Flip a band of triangles if most face away from `outward` (per-face vectors)."""
    n = np.cross(V[tris[:, 1]] - V[tris[:, 0]], V[tris[:, 2]] - V[tris[:, 0]])
    if np.sum(np.einsum("ij,ij->i", n, outward) < 0) > len(tris) // 2:
        tris = tris[:, [0, 2, 1]]
    return tris


def ring_stations(stations: list, spacing: float):
    """Ring parameters from station to station (s, name), piecewise uniform so a
    ring falls exactly on every named (characteristic) station.
    Returns (s (R,), {ring index: name})."""
    s_all, names = [stations[0][0]], {}
    if stations[0][1]:
        names[0] = stations[0][1]
    for (s0, _), (s1, n1) in zip(stations[:-1], stations[1:]):
        k = max(1, int(round(abs(s1 - s0) / spacing)))
        s_all.extend(s0 + (s1 - s0) * np.arange(1, k + 1) / k)
        if n1:
            names[len(s_all) - 1] = n1
    return np.array(s_all), names


# ---------------------------------------------------------------- construction

@dataclass
class _Section:
    """One garment ring before it gets vertex ids: a plane frame and a curve."""
    center: np.ndarray   # (3,) m
    e1: np.ndarray       # (3,) in-plane axis: curve 'y' (depth, or toward the underarm)
    e2: np.ndarray       # (3,) in-plane axis: curve 'x' (lateral)
    body2d: np.ndarray   # (K,2) m, body cross-section in (e2, e1) coordinates


class GarmentBuilder:
    """Builds the rest garment ring by ring; see the module docstring."""

    def __init__(self, scene: Scene, avatar: Avatar):
        self.scene, self.avatar = scene, avatar
        self.w, self.c = scene.gauge.wale_spacing, scene.gauge.course_spacing
        self.pos, self.piece, self.course, self.wale = [], [], [], []
        self.rings, self.ring_piece, self.faces, self.bands = [], [], [], []
        self.char = {}
        self.merge = {}          # vertex id -> the id it is grafted onto

    # -- small pieces
    def section(self, center, e1, e2, prims, n=256) -> _Section:
        pts = self.avatar.cross_section(center, e1, e2, prims, n=n)
        rel = pts - center
        return _Section(center, e1, e2, np.stack([rel @ e2, rel @ e1], axis=1))

    def garment_curve(self, sec: _Section, offset: float) -> np.ndarray:
        """The body curve fitted by eq. 2 and offset outward, (K,2)."""
        return offset_curve(eval_cross_section(fit_cross_section(sec.body2d)), offset)

    def station_offset(self, sec: _Section, ring_ease: float) -> float:
        curve = eval_cross_section(fit_cross_section(sec.body2d))
        return offset_for_girth(curve, polygon_perimeter(sec.body2d) + ring_ease)

    def add_ring(self, sec: _Section, curve2d: np.ndarray, piece: Piece, course: int, start_dir,
                 clockwise: bool = False):
        """Resample the curve at the gauge and add it as a ring, starting at the
        point furthest along start_dir; returns (ids, t). Torso rings run
        clockwise in (x lateral, y depth) so that, seen from above, they go
        front -> left -> back -> right (angle atan2(x, z) increasing)."""
        n = max(8, int(round(polygon_perimeter(curve2d) / self.w)))
        start = int(np.argmax(curve2d @ np.asarray(start_dir)))
        pts2 = resample_closed(curve2d, n, start)
        if clockwise:
            pts2 = np.roll(pts2[::-1], 1, axis=0)
        pts3 = sec.center + pts2[:, :1] * sec.e2 + pts2[:, 1:] * sec.e1
        return self.add_points(pts3, piece, course), np.arange(n) / n

    def add_points(self, pts3, piece, course) -> np.ndarray:
        start, n = len(self.pos), len(pts3)
        self.pos.extend(np.asarray(pts3, dtype=np.float64))
        self.piece.extend([int(piece)] * n)
        self.course.extend([course] * n)
        self.wale.extend(np.arange(n, dtype=np.float64))
        ids = np.arange(start, start + n, dtype=np.int32)
        self.rings.append(ids)
        self.ring_piece.append(piece)
        return ids

    def add_band(self, ids_a, ids_b, ta, tb, outward_of, lower=None, upper=None):
        """Loft two rings (by default the last two added) and orient the band so
        normals point away from the body."""
        ta, tb = _monotone(ta), _monotone(tb)
        tris = np.array(loft(ids_a, ids_b, ta, tb), dtype=np.int64)
        V = np.asarray(self.pos)
        cen = V[tris].mean(axis=1)
        start = sum(len(f) for f in self.faces)
        self.faces.append(orient_outward(tris, V, cen - outward_of(cen)))
        lower = len(self.rings) - 2 if lower is None else lower
        upper = len(self.rings) - 1 if upper is None else upper
        self.bands.append(Band(lower, upper, ta, tb, (start, start + len(tris))))

    def mark(self, name, sec: _Section, ring_ease: float, prims):
        self.char[name] = dict(ring=len(self.rings) - 1, ease=ring_ease, center=sec.center,
                               e1=sec.e1, e2=sec.e2, prims=np.asarray(prims),
                               body_girth=polygon_perimeter(sec.body2d))

    # -- the three parts
    def body(self):
        """Body tube: hem at the hip ring up to the underarm."""
        av, ease = self.avatar, self.scene.ease
        ez, ex = np.array([0.0, 0.0, 1.0]), np.array([1.0, 0.0, 0.0])
        rings = av.rings()
        torso = av.torso_proxy_ids
        y = {k: float(rings[k].center[1]) for k in ("hip", "waist", "bust")}
        y_top = av.y_armpit - 0.5 * self.c
        center_of = lambda yy: np.array([0.0, yy, 0.0])
        offs = {k: self.station_offset(self.section(center_of(y[k]), ez, ex, torso), getattr(ease, k))
                for k in y}
        stations = [(y["hip"], "hip"), (y["waist"], "waist"), (y["bust"], "bust"), (y_top, None)]
        ys, names = ring_stations(stations, self.c)
        yk = [y["hip"], y["waist"], y["bust"]]
        dk = [offs["hip"], offs["waist"], offs["bust"]]
        prev = None
        axis = lambda p: np.stack([np.zeros(len(p)), p[:, 1], np.zeros(len(p))], axis=1)
        for k, yy in enumerate(ys):
            sec = self.section(center_of(yy), ez, ex, torso)
            ids, t = self.add_ring(sec, self.garment_curve(sec, float(np.interp(yy, yk, dk))),
                                   Piece.BODY, k, start_dir=(0.0, 1.0), clockwise=True)
            if k in names:
                self.mark(names[k], sec, getattr(ease, names[k]), torso)
            if prev is not None:
                self.add_band(prev[0], ids, prev[1], t, axis)
            prev = (ids, t)
        self.body_top = prev[0]
        self.offset_bust = offs["bust"]

    def sleeve(self, side: str):
        """Sleeve tube, cuff at the wrist up to the underarm. Rings start at the
        underarm point (e1 points toward the torso)."""
        av, ease, c = self.avatar, self.scene.ease, self.c
        upper, fore = (Bone.UPPERARM_L, Bone.FOREARM_L) if side == "l" else (Bone.UPPERARM_R, Bone.FOREARM_R)
        piece = Piece.SLEEVE_L if side == "l" else Piece.SLEEVE_R
        sign = 1.0 if side == "l" else -1.0
        S = av.joint_rest[upper]
        W = av.bone_tip[fore]
        L = float(np.linalg.norm(W - S))
        d = (W - S) / L
        toward = np.array([-sign, 0.0, 0.0])
        e1 = toward - (toward @ d) * d
        e1 /= np.linalg.norm(e1)
        e2 = np.array([0.0, 0.0, 1.0])                 # front
        e2 -= (e2 @ d) * d + (e2 @ e1) * e1
        e2 /= np.linalg.norm(e2)
        prims = np.where(np.isin(av.proxy_bone, [int(upper), int(fore)]))[0]
        sec_at = lambda s: self.section(S + s * d, e1, e2, prims, n=128)
        # the sleeve top is where the ring's underarm point comes down to the
        # armpit height (the point descends monotonically along the arm): bisection
        def underarm_y(s):
            sec = sec_at(s)
            return (sec.center + (sec.body2d[:, 1].max() + self.station_offset(sec, ease.upper_arm)) * e1)[1]
        lo, hi = 0.0, 0.5 * L
        for _ in range(14):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if underarm_y(mid) > av.y_armpit else (lo, mid)
        s_top = hi
        s_elbow = float((av.joint_rest[fore] - S) @ d)
        # the upper-arm ring sits just below the armpit: never on the grafted top ring
        s_ua = max(s_top + 2 * c, float((av.rings()[f"upper_arm_{side}"].center - S) @ d))
        st = [(L, "wrist"), (s_elbow, "elbow"), (s_ua, "upper_arm")]
        offs = [self.station_offset(sec_at(s), getattr(ease, nm)) for s, nm in st]
        stations = st + ([(s_top, None)] if s_ua > s_top + 0.5 * c else [])
        ss, names = ring_stations(stations, c)
        prev = None
        axis = lambda p: S + np.outer((p - S) @ d, d)
        for k, s in enumerate(ss):
            sec = sec_at(s)
            dd = float(np.interp(s, [x[0] for x in st][::-1], offs[::-1]))
            ids, t = self.add_ring(sec, self.garment_curve(sec, dd), piece, k, start_dir=(0.0, 1.0))
            if k in names:
                self.mark(f"{names[k]}_{side}", sec, getattr(ease, names[k]), prims)
            if prev is not None:
                self.add_band(prev[0], ids, prev[1], t, axis)
            prev = (ids, t)
        return prev[0]

    def graft(self, top_body: np.ndarray, top_sleeve: np.ndarray, side: str, g: int):
        """Kitchener-graft g underarm loops of the sleeve onto the body's.
        Returns the sleeve's top-ring ids left for the yoke, front end first,
        and the body's seam (front end, back end) ids."""
        V = np.asarray(self.pos)
        sign = 1.0 if side == "l" else -1.0
        nb = len(top_body)
        side_i = int(np.argmax(sign * V[top_body, 0]))
        body_seam = top_body[(side_i - g // 2 + np.arange(g)) % nb]
        if V[body_seam[0], 2] < V[body_seam[-1], 2]:
            body_seam = body_seam[::-1]                   # front to back
        ns = len(top_sleeve)
        sl_idx = (np.arange(g) - g // 2) % ns             # centred on the underarm point
        sl_seam = top_sleeve[sl_idx]
        if V[sl_seam[0], 2] < V[sl_seam[-1], 2]:
            sl_idx, sl_seam = sl_idx[::-1], sl_seam[::-1]
        for a, bb in zip(body_seam, sl_seam):
            mid = 0.5 * (V[a] + V[bb])
            self.pos[a] = mid
            self.merge[int(bb)] = int(a)
        # the rest of the sleeve ring, from next to the seam's front end over the top
        step = 1 if ((sl_idx[0] - sl_idx[1]) % ns) == 1 else -1
        i0 = (sl_idx[0] + step) % ns
        rest = [top_sleeve[(i0 + step * k) % ns] for k in range(ns - g)]
        return np.array(rest, dtype=np.int32), int(body_seam[0]), int(body_seam[-1])

    def yoke(self, join: np.ndarray):
        """The yoke from the join ring to the neck ring (the neck's section
        offset to neck girth + ease). Join and neck rings are put in
        correspondence by arc length between four anchors (front, left, back,
        right: the points nearest those directions), so the long arc over each
        sleeve top maps onto the shoulder side of the neck. Intermediate rings
        interpolate the two, pushed out of the body; each holds
        round(girth / w) loops, so the yoke decreases like a knitted one."""
        av, ease = self.avatar, self.scene.ease
        nk = av.rings()["neck"]
        ez, ex = np.array([0.0, 0.0, 1.0]), np.array([1.0, 0.0, 0.0])
        neck_ids = av.limb_proxy_ids["neck"]
        neck_sec = self.section(nk.center, ez, ex, neck_ids)
        neck_curve = self.garment_curve(neck_sec, self.station_offset(neck_sec, ease.neck))
        neck3 = neck_sec.center + neck_curve[::-1, :1] * ex + neck_curve[::-1, 1:] * ez
        neck3 = resample_closed(neck3, max(8, int(round(polygon_perimeter(neck_curve) / self.w))),
                                int(np.argmax(neck3[:, 2])))
        P0 = np.asarray(self.pos)[join]
        s0, sn = anchor_param(P0), anchor_param(neck3)
        M = 720
        grid = np.arange(M) * 4.0 / M
        R0, Rn = sample_by_param(P0, s0, grid), sample_by_param(neck3, sn, grid)
        proxy = self._proxy()
        clear0 = self.offset_bust
        clear1 = (polygon_perimeter(neck_curve) - polygon_perimeter(neck_sec.body2d)) / (2 * np.pi)
        taus = np.linspace(0.0, 1.0, 41)
        # The straight surface between the rings, shrink-wrapped from a centre
        # inside the chest: each point moves out along its own ray from the
        # centre until it clears the body. Rays from one centre never cross,
        # so the yoke cannot fold (a gradient push would pull points under a
        # shoulder whose centre they have passed).
        lin = np.array([(1 - tau) * R0 + tau * Rn for tau in taus])          # (T, M, 3) m
        centre = np.array([0.0, 0.5 * (P0[:, 1].min() + nk.center[1]) - 0.04, 0.0])
        ids = np.concatenate([av.torso_proxy_ids, neck_ids, av.limb_proxy_ids["clavicle_l"],
                              av.limb_proxy_ids["clavicle_r"], av.limb_proxy_ids["arm_l"],
                              av.limb_proxy_ids["arm_r"]])
        upper_body = tuple(x[ids] for x in proxy)
        surf = lin.copy()
        for k, tau in enumerate(taus[1:-1], start=1):
            surf[k] = _wrap_from(centre, lin[k], upper_body, (1 - tau) * clear0 + tau * clear1)
        s_mean = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(surf, axis=0), axis=2).mean(1))])
        J = max(2, int(round(s_mean[-1] / self.c)))
        prev_ids, prev_t = join, s0 / 4.0
        below = np.array([0.0, nk.center[1] - 0.25, 0.0])
        outward_of = lambda p: np.broadcast_to(below, p.shape)
        for r in range(1, J + 1):
            if r == J:
                pts, t = neck3, sn / 4.0
            else:
                tau = float(np.interp(r / J * s_mean[-1], s_mean, taus))
                k = min(max(int(np.searchsorted(taus, tau)), 1), len(taus) - 1)
                f = (tau - taus[k - 1]) / (taus[k] - taus[k - 1])
                P = (1 - f) * surf[k - 1] + f * surf[k]
                P = smooth_ring(P, upper_body, (1 - tau) * clear0 + tau * clear1)
                n = max(len(neck3), int(round(polygon_perimeter(P) / self.w)))
                pts, t = resample_closed_param(P, grid / 4.0, n)
            ids = self.add_points(pts, Piece.YOKE, r)
            self.add_band(prev_ids, ids, prev_t, t, outward_of)
            prev_ids, prev_t = ids, t
        self.neck_ring = prev_ids
        self.mark("neck", neck_sec, ease.neck, neck_ids)

    def smooth_yoke(self, iters: int = 8):
        """Laplacian smoothing of the yoke's inner rings, kept outside the body:
        irons out the folds where the pushed-out interpolation crowds."""
        V = np.asarray(self.pos)
        F = np.concatenate(self.faces)
        move = (np.asarray(self.piece) == Piece.YOKE)
        move[self.neck_ring] = False
        nbr_sum = np.zeros_like(V)
        deg = np.zeros(len(V))
        he = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
        he = np.unique(np.sort(he, axis=1), axis=0)
        for np_ in range(iters):
            nbr_sum[:] = 0.0
            deg[:] = 0.0
            for u, v in ((0, 1), (1, 0)):
                np.add.at(nbr_sum, he[:, u], V[he[:, v]])
                np.add.at(deg, he[:, u], 1.0)
            target = nbr_sum / np.maximum(deg, 1)[:, None]
            V[move] = 0.5 * V[move] + 0.5 * target[move]
            V[move] = _push_out(V[move], *self._proxy(), self.offset_bust * 0.5)
        # The push out converges on creases (the shoulder tops): even the
        # loops of each inner ring out again along the ring, as a knitter's
        # loops share a course evenly.
        for r, ids in enumerate(self.rings):
            if self.ring_piece[r] == Piece.YOKE and move[ids].all():
                for _ in range(4):
                    V[ids] = _push_out(respace_ring(V[ids]), *self._proxy(), self.offset_bust * 0.5)
        self.pos = list(V)

    def _proxy(self):
        av = self.avatar
        return av.proxy_a, av.proxy_b, av.proxy_ra, av.proxy_rb

    def finish(self) -> Garment:
        """Apply the grafts, drop the merged vertices, compute normals and uv."""
        V = np.asarray(self.pos)
        n = len(V)
        remap = np.arange(n)
        for src, dst in self.merge.items():
            remap[src] = dst
        keep = np.ones(n, dtype=bool)
        keep[list(self.merge)] = False
        new_id = -np.ones(n, dtype=np.int64)
        new_id[keep] = np.arange(keep.sum())
        final = new_id[remap]
        F = final[np.concatenate(self.faces)].astype(np.int32)
        # grafting is one-to-one between body and sleeve loops: no face collapses
        assert np.all((F[:, 0] != F[:, 1]) & (F[:, 1] != F[:, 2]) & (F[:, 0] != F[:, 2]))
        rings = [final[ids].astype(np.int32) for ids in self.rings]
        Vk = V[keep]
        Vk = _push_out(Vk, *self._proxy(), self.scene.gauge.thickness * 0.5)
        F = _consistent_winding(Vk, F, *self._proxy())
        piece = np.asarray(self.piece, dtype=np.int8)[keep]
        course = np.asarray(self.course, dtype=np.int32)[keep]
        wale = np.asarray(self.wale)[keep]
        uv = np.stack([wale * self.w, course * self.c], axis=1)
        char = {k: dict(v) for k, v in self.char.items()}
        return Garment(Vk, vertex_normals(Vk, F), F, piece, course, wale, uv, rings,
                       list(self.ring_piece), list(self.bands), char)


def anchor_param(P: np.ndarray) -> np.ndarray:
    """A parameter s in [0, 4) along a closed curve around the vertical axis:
    integer values at the points nearest the front (+z), left (+x), back and
    right, arc length in between. P[0] must be the front anchor."""
    phi = np.arctan2(P[:, 0], P[:, 2]) % (2 * np.pi)
    n = len(P)
    anchors = [0]
    for k in (1, 2, 3):
        d = np.abs(((phi - k * np.pi / 2) + np.pi) % (2 * np.pi) - np.pi)
        anchors.append(int(np.argmin(d)))
    anchors.append(n)
    seg = np.linalg.norm(np.roll(P, -1, axis=0) - P, axis=1)
    arc = np.concatenate([[0.0], np.cumsum(seg)])
    s = np.zeros(n)
    for k in range(4):
        i0, i1 = anchors[k], anchors[k + 1]
        if i1 <= i0:
            raise ValueError("anchor_param: the curve does not wind once around the axis")
        s[i0:i1] = k + (arc[i0:i1] - arc[i0]) / (arc[i1] - arc[i0])
    return s


def sample_by_param(P: np.ndarray, s: np.ndarray, grid: np.ndarray) -> np.ndarray:
    """Positions of a closed curve at parameters `grid` (s increasing in [0,4))."""
    se = np.concatenate([s, [4.0]])
    Pe = np.concatenate([P, P[:1]])
    return np.stack([np.interp(grid, se, Pe[:, k]) for k in range(3)], axis=1)


def resample_closed_param(P: np.ndarray, param: np.ndarray, n: int):
    """n points evenly spaced by arc length along a closed polygon from P[0],
    with the polygon's per-point parameter (increasing in [0,1)) interpolated."""
    q = np.vstack([P, P[:1]])
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(q, axis=0), axis=1))])
    t = np.linspace(0.0, arc[-1], n, endpoint=False)
    pe = np.concatenate([param, [1.0 + param[0]]])
    pts = np.stack([np.interp(t, arc, q[:, k]) for k in range(3)], axis=1)
    return pts, np.interp(t, arc, pe) % 1.0


def respace_ring(P: np.ndarray) -> np.ndarray:
    """A closed ring's points moved along it to even spacing by arc length,
    P[0] kept, the order kept: (n,3) -> (n,3)."""
    q = np.vstack([P, P[:1]])
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(q, axis=0), axis=1))])
    t = np.linspace(0.0, arc[-1], len(P), endpoint=False)
    return np.stack([np.interp(t, arc, q[:, k]) for k in range(3)], axis=1)


def smooth_ring(P: np.ndarray, proxy, clearance: float, length: float = 0.03,
                iters: int = 4) -> np.ndarray:
    """Iron the zigzags out of a densely sampled closed ring (M,3): a moving
    average over about `length` m of the ring, then out of the body to
    `clearance`, `iters` times. The ray-wrapped yoke folds where rays graze a
    shoulder; a fold left in a ring would count towards its girth (so its
    loop count) and crowd its loops into the fold."""
    seg = polygon_perimeter(P) / len(P)
    half = max(1, int(round(0.5 * length / seg)))
    w = np.ones(2 * half + 1) / (2 * half + 1)
    for _ in range(iters):
        ext = np.vstack([P[-half:], P, P[:half]])
        P = np.stack([np.convolve(ext[:, k], w, mode="valid") for k in range(3)], axis=1)
        P = _push_out(P, *proxy, clearance)
    return P


def _monotone(t: np.ndarray) -> np.ndarray:
    """Ring parameters in [0,1) made non-decreasing from t[0] once round, so a
    slightly wavy angle parameter cannot fold the loft."""
    u = t[0] + np.maximum.accumulate((t - t[0]) % 1.0)
    return u % 1.0


def _consistent_winding(V, F, a, b, ra, rb) -> np.ndarray:
    """One orientation over the whole mesh (bands of different pieces meet with
    rings running either way), facing away from the body: a breadth-first walk
    over faces flips any neighbour that runs a shared edge the same way."""
    F = F.copy()
    nf = len(F)
    he = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
    face = np.tile(np.arange(nf), 3)
    key = np.sort(he, axis=1)
    _, inv = np.unique(key, axis=0, return_inverse=True)
    inv = inv.ravel()
    order = np.argsort(inv, kind="stable")
    pairs = {}
    for e, f in zip(inv[order], face[order]):
        pairs.setdefault(int(e), []).append(int(f))
    nbrs = [[] for _ in range(nf)]
    for fs in pairs.values():
        if len(fs) == 2:
            nbrs[fs[0]].append(fs[1])
            nbrs[fs[1]].append(fs[0])
    done = np.zeros(nf, bool)

    def directed(f):
        t = F[f]
        return {(int(t[0]), int(t[1])), (int(t[1]), int(t[2])), (int(t[2]), int(t[0]))}

    for seed in range(nf):
        if done[seed]:
            continue
        done[seed] = True
        queue = [seed]
        while queue:
            f = queue.pop()
            df = directed(f)
            for g in nbrs[f]:
                if done[g]:
                    continue
                if df & directed(g):
                    F[g] = F[g, [0, 2, 1]]
                done[g] = True
                queue.append(g)
    cen = V[F].mean(axis=1)
    _, n_body = sdf_numpy(cen, a, b, ra, rb)
    fn = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    if np.sum(np.einsum("ij,ij->i", fn, n_body) < 0) > nf // 2:
        F = F[:, [0, 2, 1]]
    return F


def _wrap_from(centre, P, proxy, clearance):
    """Points moved out along the rays from `centre` (inside the body) through
    them, to at least `clearance` beyond the body's outermost crossing."""
    from knit.avatar import _cast_outermost
    d = P - centre
    L = np.linalg.norm(d, axis=1)
    d /= L[:, None]
    origins = np.broadcast_to(centre, P.shape).copy()
    t_out = _cast_outermost(origins, d, proxy, t_max=float(L.max()) + 0.1)
    return centre + d * np.maximum(L, t_out + clearance)[:, None]


def _push_out(P, a, b, ra, rb, clearance, iters=30):
    """Move points along the body SDF gradient until at least `clearance` outside."""
    P = P.copy()
    for _ in range(iters):
        d, n = sdf_numpy(P, a, b, ra, rb)
        deficit = np.maximum(0.0, clearance - d)
        if deficit.max() < 1e-6:
            break
        P += n * deficit[:, None]
    return P


def build_garment(scene: Scene, avatar: Avatar | None = None) -> Garment:
    """The rest garment for a scene (see the module docstring)."""
    avatar = avatar or Avatar(scene.mannequin)
    gb = GarmentBuilder(scene, avatar)
    gb.body()
    top_l = gb.sleeve("l")
    top_r = gb.sleeve("r")
    g = max(2, int(round(0.08 * len(gb.body_top))))     # 8 % of the body loops on hold per underarm
    rest_l, fl, bl = gb.graft(gb.body_top, top_l, "l", g)
    rest_r, fr, br = gb.graft(gb.body_top, top_r, "r", g)
    join = _join_ring(np.asarray(gb.pos), gb.body_top, gb.merge, (rest_l, fl, bl), (rest_r, fr, br))
    gb.rings.append(join)
    gb.ring_piece.append(Piece.YOKE)
    gb.yoke(join)
    gb.smooth_yoke()
    return gb.finish()


def _join_ring(V, body_top, merged, left, right) -> np.ndarray:
    """The join round: body front -> left sleeve over the top -> body back ->
    right sleeve -> body front, in the body's running direction."""
    rest_l, fl, bl = left
    rest_r, fr, br = right
    seam_inner = set(merged.values()) - {fl, bl, fr, br}
    order = []
    for v in body_top:
        v = int(v)
        if v in seam_inner:
            continue
        order.append(v)
        if v == fl:
            order.extend(int(x) for x in rest_l)
        elif v == br:
            order.extend(int(x) for x in rest_r[::-1])
    return np.array(order, dtype=np.int32)
