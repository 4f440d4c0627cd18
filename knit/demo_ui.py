"""The live demo: from the mouse to `sim.pose_offset`, and the panel around it.

One frame of the window, top-down (`LiveDemo.frame`):

    events  -> keys (pause, reset, clip, view, lesson, presets, help, quit)
    mouse   -> right button: orbit (`OrbitCamera`); left button on the body: a ray
               from the cursor (`cursor_ray`) against the collision proxy
               (`pick_primitive`, ray vs round cones) picks a bone, and
               `PoseDrag` turns its joint so the grabbed point follows the
               cursor, within JOINT_LIMITS
    easing  -> `PoseDrag.update`: each angle of the offset follows its target
               on a critically damped spring; on release the target is zero,
               so the pose eases back to the clip
    sim     -> `sim.pose_offset = drag.offset`, `sim.step()`
    picture -> `ViewPainter` (one or two scene calls, see VIEWS), `Panel` (imgui)
    log     -> `FrameLog` (the `--log-json` record), screenshot, recording

The pure parts (camera rays, ray vs round cone, rotations, drag, easing,
proxy tessellation) are numpy and tested in tests/test_demo_ui.py.

GGUI (taichi 1.7.4) reports no mouse-wheel events to Python, so the wheel
cannot zoom; W/S (and Up/Down) zoom, A/D (Left/Right) orbit, and the panel has
a distance slider. Every scene.mesh/particles/lines call costs GGUI about
0.32 MB per frame that it never frees (measured on Mesa's software Vulkan, on
the cpu and vulkan archs alike): each view draws in at most two calls.
"""
from __future__ import annotations

import json
import math
import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from knit.avatar import BONE_COUNT, BONE_PARENT, JOINT_LIMITS, Bone, clamp_pose, euler_xyz

# ======================================================================= camera

class OrbitCamera:
    """A camera on a sphere around `target`: yaw about +y (0: on the +z side,
    in front of the mannequin), pitch up from the horizon, both rad; distance m."""

    PITCH_LIMIT = math.radians(85.0)

    def __init__(self, target, distance: float, yaw: float = 0.0, pitch: float = 0.0,
                 fov: float = 40.0):
        self.target = np.asarray(target, np.float64)
        self.distance, self.yaw, self.pitch, self.fov = float(distance), yaw, pitch, float(fov)

    @classmethod
    def framing(cls, lo, hi, fov: float, aspect: float, margin: float = 1.08):
        """The front view that fits the box [lo, hi] (m), centred on it: the
        distance at which the box's front face fills the picture's height or
        width (whichever binds), times `margin`, plus half the box's depth."""
        lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
        half = 0.5 * (hi - lo)
        tan_v = math.tan(math.radians(fov) / 2.0)
        d = max(half[1] / tan_v, half[0] / (tan_v * aspect)) * margin + half[2]
        return cls(0.5 * (lo + hi), d, 0.0, 0.0, fov)

    @property
    def eye(self) -> np.ndarray:
        cp = math.cos(self.pitch)
        return self.target + self.distance * np.array(
            [cp * math.sin(self.yaw), math.sin(self.pitch), cp * math.cos(self.yaw)])

    def orbit(self, d_yaw: float, d_pitch: float):
        self.yaw = (self.yaw + d_yaw) % (2 * math.pi)
        self.pitch = float(np.clip(self.pitch + d_pitch, -self.PITCH_LIMIT, self.PITCH_LIMIT))

    def zoom(self, factor: float, lo: float = 0.3, hi: float = 12.0):
        """Distance times factor (< 1 moves closer), kept within [lo, hi] m."""
        self.distance = float(np.clip(self.distance * factor, lo, hi))

    def apply(self, camera):
        """Set a ti.ui.Camera to this view."""
        camera.position(*self.eye)
        camera.lookat(*self.target)
        camera.up(0.0, 1.0, 0.0)
        camera.fov(self.fov)


def cursor_ray(cursor, eye, target, fov: float, aspect: float, up=(0.0, 1.0, 0.0)):
    """(origin (3,), unit direction (3,)) of the ray through a cursor position
    (x, y) in [0, 1]^2, y up (GGUI's get_cursor_pos), for a perspective camera
    with vertical field of view `fov` (degrees, as GGUI's Camera.fov)."""
    eye, target = np.asarray(eye, np.float64), np.asarray(target, np.float64)
    f = target - eye
    f /= np.linalg.norm(f)
    r = np.cross(f, up)
    r /= np.linalg.norm(r)
    u = np.cross(r, f)
    t = math.tan(math.radians(fov) / 2.0)
    x, y = 2.0 * cursor[0] - 1.0, 2.0 * cursor[1] - 1.0
    d = f + x * t * aspect * r + y * t * u
    return eye, d / np.linalg.norm(d)


# ============================================================ ray vs round cones

def ray_round_cones(o, d, a, b, ra, rb) -> np.ndarray:
    """Distance t >= 0 along a ray o + t d (d unit) to its first entry into
    each round cone (the hull of spheres (a, ra) and (b, rb)); inf on a miss
    or where the ray starts inside. a, b (P, 3), ra, rb (P,); returns (P,).

    The side is the cone tangent to both spheres; where the ray meets the
    infinite cone at an axial coordinate between the two tangent circles the
    side is hit, else the nearer sphere hit counts. A ray that misses the
    infinite tangent cone misses both spheres (they lie inside it), so the
    quadratic's discriminant decides the miss. After Inigo Quilez's
    round-cone intersector (iquilezles.org, "intersectors"), vectorised.
    """
    o, d = np.asarray(o, np.float64), np.asarray(d, np.float64)
    a, b = np.atleast_2d(np.asarray(a, np.float64)), np.atleast_2d(np.asarray(b, np.float64))
    ra, rb = np.atleast_1d(np.asarray(ra, np.float64)), np.atleast_1d(np.asarray(rb, np.float64))
    ba, oa, ob = b - a, o - a, o - b
    rr = ra - rb
    m0 = np.einsum("pi,pi->p", ba, ba)
    m1 = np.einsum("pi,pi->p", ba, oa)
    m2 = ba @ d
    m3 = oa @ d
    m5 = np.einsum("pi,pi->p", oa, oa)
    m6 = ob @ d
    m7 = np.einsum("pi,pi->p", ob, ob)
    inside = (np.sqrt(m5) < ra) | (np.sqrt(m7) < rb)
    t = np.full(len(a), np.inf)

    def sphere(mo_d, mo_o, r):          # first entry into a sphere, inf if none
        h = mo_d * mo_d - mo_o + r * r
        s = -mo_d - np.sqrt(np.maximum(h, 0.0))
        return np.where((h >= 0.0) & (s >= 0.0), s, np.inf)

    ta, tb = sphere(m3, m5, ra), sphere(m6, m7, rb)
    # One sphere inside the other (no tangent cone): the larger sphere alone.
    nested = m0 <= rr * rr
    t = np.where(nested, np.where(ra >= rb, ta, tb), t)
    cone = ~nested
    d2 = np.where(cone, m0 - rr * rr, 1.0)
    k2 = d2 - m2 * m2
    k1 = d2 * m3 - m1 * m2 + m2 * rr * ra
    k0 = d2 * m5 - m1 * m1 + 2.0 * m1 * rr * ra - m0 * ra * ra
    h = k1 * k1 - k0 * k2
    hit = cone & (h >= 0.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        ts = (-np.sqrt(np.maximum(h, 0.0)) - k1) / k2
    y = m1 - ra * rr + ts * m2
    side = hit & (np.abs(k2) > 1e-12) & (y > 0.0) & (y < d2) & (ts >= 0.0)
    caps = np.minimum(ta, tb)
    t = np.where(cone, np.where(side, ts, np.where(hit, caps, np.inf)), t)
    return np.where(inside, np.inf, t)


def pick_primitive(o, d, a, b, ra, rb) -> tuple[int, float]:
    """(index of the nearest round cone the ray enters, its t); (-1, inf) on a miss."""
    t = ray_round_cones(o, d, a, b, ra, rb)
    i = int(np.argmin(t))
    return (i, float(t[i])) if np.isfinite(t[i]) else (-1, math.inf)


def round_cone_mesh(a, b, ra, rb, n_around: int = 12, n_rows: int = 6):
    """Triangle mesh of round cones. a, b (P, 3), ra, rb (P,). Returns
    vertices (P*K, 3), normals (P*K, 3), faces (P*2*(R-1)*n_around, 3) int32,
    K = R * n_around with R = 2 n_rows + 2 rings per cone.

    Rings by the polar angle of their normal from -axis: on sphere a up to the
    tangent circle (angle pi/2 + alpha, sin alpha = (ra - rb) / |b - a|), then
    on sphere b from that circle to the top: the two rings at the tangent
    circle bound the cone's side."""
    a, b = np.atleast_2d(a).astype(np.float64), np.atleast_2d(b).astype(np.float64)
    ra, rb = np.atleast_1d(ra).astype(np.float64), np.atleast_1d(rb).astype(np.float64)
    P = len(a)
    axis = b - a
    length = np.linalg.norm(axis, axis=1)
    e3 = axis / np.maximum(length, 1e-12)[:, None]
    helper = np.where(np.abs(e3[:, [0]]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
    e1 = np.cross(e3, helper)
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    e2 = np.cross(e3, e1)
    alpha = np.arcsin(np.clip((ra - rb) / np.maximum(length, 1e-12), -1.0, 1.0))
    s = np.linspace(0.0, 1.0, n_rows + 1)
    rows_a = s[None, :] * (0.5 * np.pi + alpha[:, None])                      # (P, n+1)
    rows_b = (0.5 * np.pi + alpha[:, None]) + s[None, :] * (0.5 * np.pi - alpha[:, None])
    polar = np.concatenate([rows_a, rows_b], axis=1)                          # (P, R)
    on_b = np.concatenate([np.zeros(n_rows + 1), np.ones(n_rows + 1)]).astype(bool)
    phi = 2 * np.pi * np.arange(n_around) / n_around
    sin_p, cos_p = np.sin(polar)[:, :, None], np.cos(polar)[:, :, None]      # (P, R, 1)
    radial = np.cos(phi)[None, None, :, None] * e1[:, None, None, :] + \
        np.sin(phi)[None, None, :, None] * e2[:, None, None, :]               # (P, 1, A, 3)
    n = sin_p[..., None] * radial - cos_p[..., None] * e3[:, None, None, :]   # (P, R, A, 3)
    centre = np.where(on_b[None, :, None], b[:, None, :], a[:, None, :])      # (P, R, 3)
    r = np.where(on_b[None, :], rb[:, None], ra[:, None])                     # (P, R)
    v = centre[:, :, None, :] + r[:, :, None, None] * n
    R, A = polar.shape[1], n_around
    i, j = np.meshgrid(np.arange(R - 1), np.arange(A), indexing="ij")
    q0, q1 = i * A + j, i * A + (j + 1) % A
    q2, q3 = (i + 1) * A + j, (i + 1) * A + (j + 1) % A
    quad = np.stack([np.stack([q0, q2, q1], -1), np.stack([q1, q2, q3], -1)], axis=2).reshape(-1, 3)
    faces = (quad[None, :, :] + (R * A) * np.arange(P)[:, None, None]).reshape(-1, 3)
    return v.reshape(-1, 3), n.reshape(-1, 3), faces.astype(np.int32)


# ==================================================================== rotations

def euler_from_matrix(R) -> np.ndarray:
    """Inverse of avatar.euler_xyz: R = Rx(a) Ry(b) Rz(c) -> (a, b, c) rad,
    b in [-pi/2, pi/2]."""
    R = np.asarray(R, np.float64)
    b = math.asin(float(np.clip(R[0, 2], -1.0, 1.0)))
    a = math.atan2(-R[1, 2], R[2, 2])
    c = math.atan2(-R[0, 1], R[0, 0])
    return np.array([a, b, c])


def axis_angle(axis, angle: float) -> np.ndarray:
    """(3, 3) rotation by `angle` rad about a unit axis (Rodrigues)."""
    x, y, z = axis
    K = np.array([[0, -z, y], [z, 0, -x], [-y, x, 0]], np.float64)
    return np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * (K @ K)


def rotation_between(u, v, max_angle: float = math.pi) -> tuple[np.ndarray, float]:
    """(unit axis, angle) of the shortest rotation taking direction u to
    direction v, the angle capped at max_angle; (0-axis, 0) when parallel."""
    u, v = np.asarray(u, np.float64), np.asarray(v, np.float64)
    c = np.cross(u, v)
    s = np.linalg.norm(c)
    if s < 1e-12:
        return np.zeros(3), 0.0
    return c / s, min(math.atan2(s, float(np.dot(u, v))), max_angle)


def wrap_angle(x):
    return (np.asarray(x) + np.pi) % (2 * np.pi) - np.pi


# ======================================================================== easing

def critically_damped(x, v, target, omega: float, dt: float):
    """One exact step of x'' = -2 omega x' - omega^2 (x - target): the
    critically damped spring, stable for any dt and, started at rest, never
    overshooting. Returns (x, v) after dt s (arrays broadcast)."""
    c1 = x - target
    c2 = v + omega * c1
    e = math.exp(-omega * dt)
    return target + (c1 + c2 * dt) * e, (v - omega * c2 * dt) * e


MAX_JOINT_SPEED = 4.0     # rad/s: the fastest a dragged joint turns (a quarter turn in 0.4 s)


def follow(x, v, target, omega: float, dt: float, max_rate: float = MAX_JOINT_SPEED):
    """`critically_damped`, slew-limited: each joint's angles (the last axis,
    3 Euler angles) move at most max_rate * dt rad per step, and its angular
    velocity is clipped to max_rate rad/s. A mouse flung across the window
    asks for a 2.6 rad turn within a frame or two; followed unlimited, a
    wrist then sweeps at over 20 m/s, faster than any knit fabric keeps up
    with (the soak's bound is 20 m/s). Returns (x, v) after dt s."""
    x = np.asarray(x, np.float64)
    x1, v1 = critically_damped(x, np.asarray(v, np.float64), target, omega, dt)
    step = x1 - x
    norm = np.linalg.norm(step, axis=-1, keepdims=True)
    limit = max_rate * dt
    x1 = x + step * np.minimum(1.0, limit / np.maximum(norm, 1e-300))
    speed = np.linalg.norm(v1, axis=-1, keepdims=True)
    v1 = v1 * np.minimum(1.0, max_rate / np.maximum(speed, 1e-300))
    return x1, v1


# ============================================================= drag-to-pose

TORSO = (Bone.PELVIS, Bone.SPINE, Bone.CHEST)


def driven_joints(bone: int) -> tuple[tuple[int, ...], tuple[float, ...], int]:
    """(joints a drag on `bone` turns, their shares of the rotation, the joint
    the lever to the grabbed point starts from). The torso (any of its three
    segments) bends and twists the spine: SPINE and CHEST take half each,
    levered from the hips, so the whole back curves and the legs stay put;
    the head turns the neck and the head half each; a limb turns its own joint."""
    if bone in TORSO:
        return (int(Bone.SPINE), int(Bone.CHEST)), (0.5, 0.5), int(Bone.PELVIS)
    if bone == Bone.HEAD:
        return (int(Bone.NECK), int(Bone.HEAD)), (0.5, 0.5), int(Bone.NECK)
    return (int(bone),), (1.0,), int(bone)


@dataclass
class _Grab:
    joints: tuple
    shares: tuple
    pivot: np.ndarray          # (3,) m, world, the lever's start
    point: np.ndarray          # (3,) m, world, the grabbed point on the proxy
    normal: np.ndarray         # (3,) the drag plane's normal (the view direction)
    pose0: np.ndarray          # (15, 3) rad, the pose at the press
    offset0: np.ndarray        # (15, 3) rad, the offset at the press
    parent_rot: list           # per joint, (3, 3) world rotation of its parent at the press


class PoseDrag:
    """Left-button posing. `press` grabs a point of a bone, `move` sets the
    driven joints' target angles so that, rotated about the joint, the grabbed
    point lies on the cursor's ray in the plane through it facing the camera,
    `release` lets go; `update(dt)` moves `offset` (15, 3) rad towards the
    target on critically damped springs (`follow` 1/s while held, `ease`
    1/s back to zero after release). The offset is added to the clip pose
    (sim.pose_offset), so a playing clip carries on under the drag."""

    def __init__(self, avatar, follow: float = 12.0, ease: float = 4.0,
                 max_angle: float = math.radians(150.0)):
        self.avatar, self.follow, self.ease, self.max_angle = avatar, follow, ease, max_angle
        self.offset = np.zeros((BONE_COUNT, 3))
        self.velocity = np.zeros((BONE_COUNT, 3))
        self.target = np.zeros((BONE_COUNT, 3))
        self.grab: _Grab | None = None

    @property
    def active(self) -> bool:
        return self.grab is not None

    def press(self, bone: int, point, view_dir, pose, root) -> None:
        joints, shares, lever = driven_joints(int(bone))
        mats = self.avatar.skinning_matrices(pose, root)
        jp = self.avatar.joint_positions(pose, root)
        self.grab = _Grab(joints, shares, jp[lever].copy(), np.asarray(point, np.float64),
                          np.asarray(view_dir, np.float64), clamp_pose(pose),
                          self.offset.copy(), [mats[BONE_PARENT[j]][:3, :3].copy() for j in joints])
        self.target = self.offset.copy()
        self.target[[j for j in range(BONE_COUNT) if j not in joints]] = 0.0

    def move(self, ray_o, ray_d) -> None:
        g = self.grab
        if g is None:
            return
        denom = float(np.dot(ray_d, g.normal))
        if abs(denom) < 1e-6:
            return
        q = ray_o + ray_d * (float(np.dot(g.point - ray_o, g.normal)) / denom)
        axis, angle = rotation_between(g.point - g.pivot, q - g.pivot, self.max_angle)
        for j, share, wp in zip(g.joints, g.shares, g.parent_rot):
            turn = axis_angle(axis, share * angle)
            local = wp.T @ turn @ wp @ euler_xyz(g.pose0[j])     # new local rotation
            want = np.clip(euler_from_matrix(local), JOINT_LIMITS[j, :, 0], JOINT_LIMITS[j, :, 1])
            self.target[j] = g.offset0[j] + wrap_angle(want - g.pose0[j])

    def release(self) -> None:
        self.grab = None
        self.target[:] = 0.0

    def update(self, dt: float) -> np.ndarray:
        omega = np.full((BONE_COUNT, 1), self.ease)
        if self.grab is not None:
            omega[list(self.grab.joints)] = self.follow
        for j in range(BONE_COUNT):
            self.offset[j], self.velocity[j] = follow(
                self.offset[j], self.velocity[j], self.target[j], float(omega[j, 0]), dt)
        return self.offset

    def reset(self) -> None:
        self.grab = None
        self.offset[:] = self.velocity[:] = self.target[:] = 0.0


# ====================================================================== the log

def rss_mb() -> float:
    """Resident set size of this process, MB (Linux)."""
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 1e6
    except OSError:
        return float("nan")


LOG_EVERY = 30              # frames between the --log-json file's (atomic) rewrites


class FrameLog:
    """The `--log-json` record: {"frames": [{"frame", "sim_ms", "stages_ms",
    "render_ms", "fps", "pose", "layers", "rss_mb"}]}; sim_ms is the whole
    step, stages_ms its split (knit.sim.StageTimes: pose, collision, physics,
    near_rigid, layers, guard, remesh); pose is the 15x3 joint angles (rad)
    flattened, layers the vertex count per layer (tight, floating, loose) or
    null where the simulation has no layers."""

    def __init__(self):
        self.frames: list[dict] = []

    def add(self, frame: int, sim_ms: float, render_ms: float, fps: float, pose, layers,
            stages=None):
        self.frames.append({
            "frame": int(frame), "sim_ms": round(float(sim_ms), 3),
            "stages_ms": {k: round(float(v), 3) for k, v in (stages or {}).items()},
            "render_ms": round(float(render_ms), 3), "fps": round(float(fps), 2),
            "pose": [round(float(v), 6) for v in np.asarray(pose).ravel()],
            "layers": None if layers is None else [int(n) for n in layers],
            "rss_mb": round(rss_mb(), 2)})

    def write(self, path) -> None:
        from knit.export import atomic_write
        text = json.dumps({"frames": self.frames})
        atomic_write(Path(path), lambda p: Path(p).write_text(text))


def layer_counts(sim):
    """(tight, floating, loose) vertex counts, or None without layers."""
    lv = getattr(sim, "layer_of_vertex", None)
    if lv is None:
        return None
    return np.bincount(np.asarray(lv, np.int64).ravel(), minlength=3)[:3]


PRESETS = {"1": (0.35, 0.30, 0.35), "2": (0.2, 0.6, 0.2), "3": (0.1, 0.8, 0.1)}
VIEWS = ("both", "yarn", "surface", "layers", "particles", "springs", "mesh", "proxy")
LESSON_VIEWS = ("body", "bonding", "adaptive")   # views only the lesson uses (`v` does not cycle them)
HELP = ("left drag on the body: pose (torso bends/twists the spine)",
        "right drag: orbit    W/S or Up/Down: zoom    A/D or Left/Right: orbit",
        "space: pause    r: reset    m: next clip    v: next view",
        "n: lesson, the model stage by stage (n again: next stage)",
        "1/2/3: layer presets    h: this help    Esc: quit",
        "(GGUI reports no mouse wheel: zoom with W/S or the panel)")


@dataclass(frozen=True)
class LessonStage:
    """One step of the lesson: a name, the view that shows it, and a caption
    ({particles}, {springs}, {loops}, {bonding}, {ratios} filled from the sim)."""
    name: str
    view: str
    caption: str


# The model stage by stage, in the order data flows (DESIGN.md, "One frame").
LESSON = (
    LessonStage("body", "body",
                "A procedural mannequin: 15 bones, a skinned mesh over a collision proxy of round "
                "cones. Its characteristic rings (neck, bust, waist, hip, upper arm, elbow, wrist) "
                "fix the garment's girths. Drag it with the left mouse button."),
    LessonStage("garment surface", "surface",
                "The garment surface, lofted through garment rings: each is the body's "
                "cross-section (fitted by eq. 2) moved out until its girth is the body's plus "
                "the ease (paper Fig. 4). One course per ring, one loop per cell at the gauge."),
    LessonStage("particles", "particles",
                "The cuboid particle system (paper Fig. 2): two particles per garment vertex, "
                "inner and outer, one loop thickness t apart: {particles} particles."),
    LessonStage("springs", "springs",
                "Springs between them: stretch along courses and wales (drawn here), shear, "
                "bending and volumetric ones ({springs} in all), integrated by velocity Verlet "
                "(eq. 5-6) with collision against the body."),
    LessonStage("bonding points", "bonding",
                "Each loop is a template of bonding points in its cell of 8 particles (Fig. 3); "
                "every frame BP = sum w_mnl p[i+m, j+n, k+l] moves them with the particles: "
                "{bonding} bonding points for {loops} loops."),
    LessonStage("yarn", "yarn",
                "The yarn: a cardinal spline through the bonding points, one yarn per course, "
                "drawn as a tube of the yarn's diameter (nearest loops first, by a triangle "
                "budget)."),
    LessonStage("layers", "layers",
                "The hybrid model: the region factor sigma = a G/Gmax + (1-a) D/Dmax (dynamic gap, "
                "detail) splits the garment into tight (blue) and loose (red) layers, simulated "
                "by the particles, and a floating layer (amber), near-rigid. Now {ratios}."),
    LessonStage("adaptive mesh", "adaptive",
                "Adaptive remeshing (Fig. 6, knit/adaptive.py): a tension field R from curvature, "
                "velocity and layer; edges with F = u^T R u > 1 (eq. 4) split, flips keep the "
                "triangles well shaped, edges that stay under 1 collapse: fine in folds, coarse "
                "where smooth. {adaptive}"),
)


def next_lesson(index):
    """The stage after `index` (None: not in the lesson); None after the last."""
    if index is None:
        return 0
    return index + 1 if index + 1 < len(LESSON) else None


def lesson_caption(index: int, sim, yarn=None, width: int = 78) -> list[str]:
    """The on-screen lines of stage `index`: a heading, then the caption
    filled from the simulation (and its YarnGeometry, if any) and wrapped to
    `width` characters."""
    import textwrap
    stage = LESSON[index]
    pl = getattr(yarn, "placement", None)
    layers = getattr(sim, "layers", None)
    ratios = getattr(layers, "ratios", None)
    text = stage.caption.format(
        adaptive=adaptive_caption(getattr(sim, "lesson_adaptive", None), sim),
        particles=sim.particle_count, springs=getattr(sim.model, "spring_count", "?"),
        loops=sim.garment.loop_count, bonding=pl.bp_count if pl is not None else "the",
        ratios=("tight / floating / loose " + " / ".join(f"{r:.2f}" for r in ratios))
        if ratios is not None else "full physics")
    head = f"lesson {index + 1}/{len(LESSON)}: {stage.name}   (n: next stage)"
    return [head] + textwrap.wrap(text, width)


def adaptive_caption(adaptive, sim) -> str:
    """The adaptive-mesh stage's figures: the mesh the remesher built from the
    garment's shape when the stage opened (LessonMesh), or how to see it."""
    if getattr(sim, "mesh", None) is not None:          # the simulation itself is remeshed
        n, V = sim.mesh.vertex_count, sim.garment.vertex_count
        return (f"The simulation runs on this adaptive mesh (--remesh): {n} vertices for the "
                f"loop lattice's {V} ({100 * n / V:.0f} %).")
    if adaptive is None:
        return "(The mesh is built when this stage opens.)"
    n, V = adaptive.vertex_count, sim.vertex_count
    return (f"Built from the garment's shape when this stage opened, in {adaptive.ms / 1e3:.1f} s: "
            f"{n} vertices for the loop lattice's {V} ({100 * n / V:.0f} %), max F "
            f"{adaptive.max_F:.2f}, smallest angle {adaptive.min_angle:.0f} deg; drawn over the "
            f"moving garment (each vertex rides on the lattice it was cut from).")


class LessonMesh:
    """The lesson's adaptive mesh: knit.adaptive's remesh of the garment as it
    is now, kept as the sparse map from the lattice's vertices to its own
    (RemeshResult.transfer), so each frame it follows the simulation:
    x_adaptive = transfer @ x_lattice (the layer the surface is drawn
    from). Its edges go into a
    line index field, its vertices into a position field, both allocated once."""

    def __init__(self, sim):
        import taichi as ti
        from knit.adaptive import remesh_current
        t0 = time.perf_counter()
        _, res = remesh_current(sim)
        self.transfer = res.transfer.tocsr()
        faces = np.asarray(res.mesh.faces, np.int64)
        edges = np.unique(np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]],
                                                  faces[:, [2, 0]]]), axis=1), axis=0)
        self.vertex_count, self.edge_count = res.mesh.vertex_count, len(edges)
        self.max_F = float(max(res.max_F, res.max_F_locked))
        self.min_angle = float(res.min_angle_deg)
        self.x = ti.Vector.field(3, ti.f32, shape=self.vertex_count)
        self.lines = ti.field(ti.i32, shape=edges.size)
        self.lines.from_numpy(edges.astype(np.int32).ravel())
        self.ms = (time.perf_counter() - t0) * 1e3

    def follow(self, sim, layer: int = 0, lift: float = 0.5) -> None:
        """Move the mesh's vertices with one of the lattice's layers (0 inner,
        1 outer: the one the surface is drawn from), lifted `lift` loop
        thicknesses outward (along outer - inner) so the lines are not buried
        in the surface they are drawn on."""
        V = sim.vertex_count
        x = sim.model.positions()[:2 * V].astype(np.float64)
        inner, outer = x[:V], x[V:]
        p = (outer if layer else inner) + lift * (outer - inner)
        self.x.from_numpy((self.transfer @ p).astype(np.float32))


# ===================================================================== the views

def _layer_colors() -> np.ndarray:
    """(3, 3) colours of tight, floating, loose: the renderer's where it has them."""
    from knit import render
    return getattr(render, "LAYER_COLORS", np.array(
        [[0.20, 0.45, 0.85], [0.95, 0.75, 0.20], [0.80, 0.22, 0.25]], np.float32))


class ViewPainter:
    """Draws a session in one of VIEWS through its Renderer's buffers.

    `both`/`yarn` are the Renderer's own single call; `surface` and `layers`
    are one call on the body-and-surface prefix of the same buffers (`layers`
    recolours the garment by `sim.layer_of_vertex`, grey where the sim has
    none); `particles`, `springs`, `mesh` (the simulation mesh as wireframe)
    and `proxy` (the round cones) are the body (or the proxy) plus one
    particles/lines/wireframe call: at most two calls in every view. The
    lesson's `body` is the body alone and `bonding` the body plus the yarn's
    bonding points as particles (computed, tubes skipped).
    A yarn view on a session built without yarn builds the yarn first."""

    def __init__(self, session):
        self.session = session
        r, sim = session.renderer, session.sim
        self.r, self.sim = r, sim
        self.n_body, self.n_garment = r.n_body, r.n_garment
        self.n_body_faces = len(r.body_faces)
        self.colors0 = r.colors.to_numpy()[: r.n_body + r.n_garment]   # body + garment colours
        self.current = None
        self.note = ""
        self._springs = self._proxy = None
        self._layer_staging = None

    # ---- switching
    def select(self, view: str, camera_pos):
        if view in ("both", "yarn", "bonding") and self.r.yarn is None:
            self.session.attach_yarn()
            self.colors0 = self.r.colors.to_numpy()[: self.n_body + self.n_garment]
        if view == self.current:
            return
        if self.current == "layers":
            self._set_garment_colors(self.colors0[self.n_body:])
        self.r.view = view if view in ("both", "yarn") else "surface"
        keep = np.ones(len(self.r.garment_faces), bool)
        if view == "yarn":
            self.r.yarn.relevel(camera_pos, x_field=self.sim.model.x, focal_px=self.r.focal_px)
            cov = self.r.yarn.covered_vertices()
            keep = ~cov[self.r.garment_faces - self.n_body].all(axis=1)
        self.r.set_surface_faces(keep)
        self.current = view

    def _set_garment_colors(self, col):
        import taichi as ti
        from ti_kernels import render_buffers as rb
        if self._layer_staging is None:
            self._layer_staging = ti.Vector.field(3, ti.f32, shape=self.n_garment)
        full = np.full((self.n_garment, 3), 0.6, np.float32)     # slots past the mesh's: unused
        full[:len(col)] = col                                     # (an adaptive mesh has fewer)
        self._layer_staging.from_numpy(full)
        rb.copy_positions(self._layer_staging, 0, self.n_garment, self.n_body, self.r.colors)
        self.r.changed()

    # ---- drawing
    def draw(self, view: str, camera_pos):
        if view == "adaptive" and getattr(self.sim, "mesh", None) is not None:
            view = "mesh"                      # remeshed already: the simulation's own mesh
        self.select(view, camera_pos)
        r, sim = self.r, self.sim
        self.note = ""
        if view in ("both", "yarn"):
            r.update_posed(sim.pose, sim.root, sim.model.x, camera_pos=camera_pos)
            r.draw()
            return
        yarn, r.yarn = r.yarn, None         # the surface only: skip the tube update
        try:
            r.update_posed(sim.pose, sim.root, sim.model.x)
        finally:
            r.yarn = yarn
        if view == "layers":
            lv = getattr(sim, "layer_of_vertex", None)
            if lv is None:
                self.note = "layers: not computed by this simulation"
                col = np.full((self.n_garment, 3), 0.6, np.float32)
            else:
                col = _layer_colors()[np.clip(np.asarray(lv, np.int64), 0, 2)]
            self._set_garment_colors(col)
        r.lights(r.camera.curr_position)
        s = r.scene
        nb, nf, off = 3 * self.n_body_faces, r.surface_index_count, r.surface_offset
        if view in ("surface", "layers"):
            r.mesh(nf - off, index_offset=off)
        elif view == "body":
            r.mesh(nb)
        elif view == "bonding":                # the yarn's bonding points, without the tubes
            y = r.yarn
            y.compute_points(sim.model.x)
            r.mesh(nb)
            s.particles(y.bp, radius=0.45 * sim.scene.gauge.yarn_diameter, color=(0.1, 0.35, 0.8),
                        index_count=y.n_bp)
        elif view == "particles":
            r.mesh(nb)
            s.particles(sim.model.x, radius=0.3 * sim.scene.gauge.wale_spacing,
                        color=(0.85, 0.25, 0.3), index_count=sim.particle_count)
        elif view == "springs":
            idx, n = self._spring_lines()
            r.mesh(nb)
            s.lines(sim.model.x, width=1.0, indices=idx, color=(0.9, 0.3, 0.3), index_count=n)
        elif view == "adaptive":               # the lesson: the remesher's mesh, riding along
            mesh = self.adaptive_mesh()
            mesh.follow(sim, r.surface_layer)
            r.mesh(nf - off, index_offset=off)
            s.lines(mesh.x, width=1.0, indices=mesh.lines, color=(0.08, 0.08, 0.1),
                    index_count=2 * mesh.edge_count)
        elif view == "mesh":
            r.mesh(nb)
            r.mesh(nf - nb, index_offset=nb, color=(0.1, 0.1, 0.1), wireframe=True)
        elif view == "proxy":
            v, n, c, f = self._proxy_fields()
            s.mesh(v, indices=f, normals=n, per_vertex_color=c, two_sided=True)
            r.mesh(nf - nb, index_offset=nb, color=(0.1, 0.1, 0.1), wireframe=True)
        r.canvas.scene(s)

    def adaptive_mesh(self) -> LessonMesh:
        """The lesson's adaptive mesh, built on first use (seconds: a terminal
        line says so); `sim.lesson_adaptive` keeps it for the caption."""
        m = getattr(self.sim, "lesson_adaptive", None)
        if m is None:
            print("knitsim: lesson: remeshing the garment's current shape ...", flush=True)
            m = self.sim.lesson_adaptive = LessonMesh(self.sim)
        return m

    def _spring_lines(self):
        """The outer layer's stretch springs as a line index field (built once)."""
        if self._springs is None:
            import taichi as ti
            from knit.particles import SpringType
            h = self.sim.model.host
            V = self.sim.vertex_count
            kind = h.spring_kind
            sel = ((kind == SpringType.STRETCH_COURSE) | (kind == SpringType.STRETCH_WALE)) & \
                (h.spring_ij.min(axis=1) >= V)
            ij = h.spring_ij[sel].astype(np.int32).ravel()
            f = ti.field(ti.i32, shape=max(len(ij), 2))
            f.from_numpy(np.pad(ij, (0, max(2 - len(ij), 0))))
            self._springs = (f, len(ij))
        return self._springs

    def _proxy_fields(self):
        """The proxy in the current pose as a mesh (fields allocated once)."""
        import taichi as ti
        av = self.sim.avatar
        v, n, f = round_cone_mesh(*av.proxy_world(self.sim.pose, self.sim.root))
        if self._proxy is None:
            col = np.repeat(np.array([[0.55, 0.62, 0.75] if b in TORSO else [0.75, 0.68, 0.55]
                                      for b in av.proxy_bone], np.float32), len(v) // av.proxy_count, 0)
            fields = [ti.Vector.field(3, ti.f32, shape=len(v)) for _ in range(3)]
            fields[2].from_numpy(col)
            idx = ti.field(ti.i32, shape=f.size)
            idx.from_numpy(f.ravel())
            self._proxy = (*fields, idx)
        self._proxy[0].from_numpy(v.astype(np.float32))
        self._proxy[1].from_numpy(n.astype(np.float32))
        return self._proxy


# ===================================================================== the window

PANEL_W = 0.27          # of the window's width, from the left edge: no picking there


class LiveDemo:
    """The window's frame loop: input, posing, simulation, picture, panel, log."""

    def __init__(self, session, *, view: str = "both", log_json=None, screenshot=None,
                 record_dir: Path = Path("out")):
        import taichi as ti
        self.ti = ti
        self.session, self.sim, self.r = session, session.sim, session.renderer
        self.win = self.r.window
        self.gui = self.win.get_gui()
        w, h = self.win.get_window_shape()
        self.aspect = w / h
        body = self.sim.avatar.rest_mesh()[0]
        self.camera = OrbitCamera.framing(body.min(0), body.max(0), self.r.cfg.fov, self.aspect)
        self.drag = PoseDrag(self.sim.avatar)
        self.painter = ViewPainter(session)
        self.view = view
        self.log_json, self.screenshot, self.record_dir = log_json, screenshot, Path(record_dir)
        self.log = FrameLog()
        from knit.motion import available_clips
        from knit.chart import available_patterns
        self.clips = available_clips()
        self.charts = available_patterns()
        self.paused = self.help = False
        self.lesson = None                 # index into LESSON while the lesson runs
        self._view_before_lesson = view
        self.frames = 0
        self.fps = 0.0
        self._lmb = self._rmb = False
        self._lmb_in_panel = False
        self._last_cursor = None
        self._writer = None
        self.record_path = None
        # panel values: (current, applied); sliders apply when the mouse is released
        layers = getattr(self.sim, "layers", None)
        self.ratios = list(getattr(layers, "ratios", PRESETS["1"]))
        self.ratio_error = ""
        self.stiffness = 1.0
        self.substeps = int(self.sim.substeps)
        self._pending: set[str] = set()
        self.last_sim_ms = self.last_render_ms = 0.0
        self.last_stages = {}                       # ms per stage of the last step

    # ---- the loop
    def run(self, max_frames=None):
        t_prev = time.perf_counter()
        try:
            while self.win.running and (max_frames is None or self.frames < max_frames):
                sim_ms, render_ms = self.frame(last=max_frames is not None
                                               and self.frames + 1 >= max_frames)
                now = time.perf_counter()
                dt = now - t_prev
                t_prev = now
                inst = 1.0 / max(dt, 1e-6)
                self.fps = inst if self.frames <= 1 else 0.9 * self.fps + 0.1 * inst
                self.log.add(self.frames, sim_ms, render_ms, inst, self.sim.pose,
                             layer_counts(self.sim), stages=self.last_stages)
                if self.log_json is not None and self.frames % LOG_EVERY == 0:
                    self.log.write(self.log_json)     # as it goes: a run can be watched
        finally:
            self.stop_recording()
            if self.log_json is not None:
                self.log.write(self.log_json)

    def frame(self, last: bool = False):
        self.handle_keys()
        self.handle_mouse()
        t = self.sim.times
        before = t.snapshot()
        if not self.paused:
            self.sim.pose_offset[:] = self.drag.update(self.sim.frame_dt)
            self.session.advance()                 # the step, and --budget-ms's controller
        after = t.snapshot()                       # every stage of the step, remeshes too
        self.last_stages = {k: after[k] - before[k] for k in after}
        sim_ms = sum(self.last_stages.values())
        t0 = time.perf_counter()
        self.camera.apply(self.r.camera)
        self.painter.draw(self.view, tuple(self.camera.eye))
        self.panel()
        if self._writer is not None:
            self._writer.write(self.r.capture())
        self.frames += 1
        if (last or not self.win.running) and self.screenshot is not None:
            self.win.save_image(str(self.screenshot))      # before show(): the frame just drawn
        self.win.show()
        render_ms = (time.perf_counter() - t0) * 1e3
        self.last_sim_ms, self.last_render_ms = sim_ms, render_ms
        return sim_ms, render_ms

    # ---- keys
    def handle_keys(self):
        ti, win = self.ti, self.win
        for e in win.get_events(ti.ui.PRESS):
            k = e.key
            if k == ti.ui.ESCAPE:
                win.running = False
            elif k == " ":
                self.paused = not self.paused
            elif k == "r":
                self.reset()
            elif k == "m":
                self.next_clip()
            elif k == "v":
                self.next_view()
            elif k == "n":
                self.next_lesson_stage()
            elif k in PRESETS:
                self.ratios = list(PRESETS[k])
                self.apply_ratios()
            elif k == "h":
                self.help = not self.help
        zoom = (win.is_pressed("w") or win.is_pressed(ti.ui.UP)) - \
            (win.is_pressed("s") or win.is_pressed(ti.ui.DOWN))
        turn = (win.is_pressed("d") or win.is_pressed(ti.ui.RIGHT)) - \
            (win.is_pressed("a") or win.is_pressed(ti.ui.LEFT))
        if zoom:
            self.camera.zoom(0.97 ** zoom)
        if turn:
            self.camera.orbit(0.04 * turn, 0.0)

    def next_view(self):
        """`v`: the next of VIEWS (leaves the lesson)."""
        self.lesson = None
        i = VIEWS.index(self.view) if self.view in VIEWS else -1
        self.view = VIEWS[(i + 1) % len(VIEWS)]

    def next_lesson_stage(self):
        """`n`: the lesson's next stage (its view and caption); after the last,
        back to the view the lesson started from."""
        if self.lesson is None:
            self._view_before_lesson = self.view
        self.lesson = next_lesson(self.lesson)
        self.view = LESSON[self.lesson].view if self.lesson is not None else self._view_before_lesson

    def reset(self):
        self.sim.reset()
        self.drag.reset()
        self.sim.pose_offset[:] = 0.0

    def next_clip(self):
        name = self.sim.clip.name
        i = self.clips.index(name) if name in self.clips else -1
        self.sim.set_clip(self.clips[(i + 1) % len(self.clips)])

    # ---- mouse
    def handle_mouse(self):
        ti, win = self.ti, self.win
        cur = tuple(win.get_cursor_pos())
        lmb, rmb = win.is_pressed(ti.ui.LMB), win.is_pressed(ti.ui.RMB)
        if rmb and self._rmb and self._last_cursor is not None:
            dx, dy = cur[0] - self._last_cursor[0], cur[1] - self._last_cursor[1]
            self.camera.orbit(-3.0 * dx, -2.0 * dy)
        if lmb and not self._lmb:                                  # press
            self._lmb_in_panel = cur[0] < PANEL_W
            if not self._lmb_in_panel:
                o, d = self.ray(cur)
                prim, t = pick_primitive(o, d, *self.sim.avatar.proxy_world(self.sim.pose,
                                                                             self.sim.root))
                if prim >= 0:
                    self.drag.press(int(self.sim.avatar.proxy_bone[prim]), o + t * d, d,
                                    self.sim.pose, self.sim.root)
        elif lmb and self.drag.active:                             # drag
            self.drag.move(*self.ray(cur))
        elif not lmb and self._lmb:                                # release
            if self.drag.active:
                self.drag.release()
        if not lmb and self._pending:
            self.apply_pending()
        self._lmb, self._rmb, self._last_cursor = lmb, rmb, cur

    def ray(self, cursor):
        return cursor_ray(cursor, self.camera.eye, self.camera.target, self.camera.fov, self.aspect)

    # ---- panel
    def panel(self):
        sim, g = self.sim, self.gui
        with g.sub_window("knitsim", 0.0, 0.0, PANEL_W, 1.0) as w:
            w.text(f"{self.fps:5.1f} fps")
            w.text(f"sim {self.last_sim_ms:6.1f} ms  render {self.last_render_ms:6.1f} ms")
            w.text(f"{sim.particle_count} particles, {sim.garment.loop_count} loops")
            w.text(f"clip {sim.clip.name}  t {sim.clip_t:5.2f} s" + ("  (paused)" if self.paused else ""))
            sim.clip_playing = w.checkbox("play clip", sim.clip_playing)
            self.paused = w.checkbox("pause all (space)", self.paused)
            if w.button("next clip (m)"):
                self.next_clip()
            w.text(f"view: {self.view}")
            if w.button("next view (v)"):
                self.next_view()
            if w.button("lesson: next stage (n)"):
                self.next_lesson_stage()
            if self.painter.note:
                w.text(self.painter.note)
            w.text("layers: tight / floating / loose")
            for line in self.session.budget_lines():
                w.text(line)
            if self.session.budget is not None and "ratios" not in self._pending:
                self.ratios = list(sim.layers.ratios)        # the sliders show its choice
            if not hasattr(sim, "set_ratios"):
                w.text("(layers not in this build)")
            for i, name in enumerate(("tight", "floating", "loose")):
                self._slider(w, name, i)
            if self.ratio_error:
                w.text(self.ratio_error)
            counts = layer_counts(sim)
            if counts is not None:
                w.text("vertices " + " / ".join(str(int(c)) for c in counts))
            grav = w.slider_float("gravity m/s2", -sim.gravity[1], 0.0, 20.0)
            sim.gravity = (0.0, -grav, 0.0)
            mat = sim.scene.material
            mat.damping = 1e-3 * w.slider_float("damping mN s/m", 1e3 * mat.damping, 0.0, 3.0)
            new = w.slider_float("stiffness x", self.stiffness, 0.25, 4.0)
            if new != self.stiffness:
                self.stiffness = new
                self._pending.add("stiffness")
            new = w.slider_int("substeps", self.substeps, 4, max(400, 2 * self.sim.substeps))
            if new != self.substeps:
                self.substeps = new
                self._pending.add("substeps")
            w.text(f"stable from {math.ceil(sim.frame_dt / sim.dt_bound)} substeps")
            chart = self.session.chart_name
            w.text(f"chart: {chart}")
            if w.button("next chart"):
                i = self.charts.index(chart) if chart in self.charts else -1
                self.session.attach_yarn(self.charts[(i + 1) % len(self.charts)])
                self.painter.current = None
            self.camera.distance = w.slider_float("distance m", self.camera.distance, 0.3, 12.0)
            if w.button("reset (r)"):
                self.reset()
            rec = w.checkbox("record mp4", self._writer is not None)
            if rec and self._writer is None:
                self.start_recording()
            elif not rec and self._writer is not None:
                self.stop_recording()
            if self.record_path is not None:
                w.text(("recording " if self._writer else "wrote ") + str(self.record_path))
            w.text("h: help")
        if self.help:
            with g.sub_window("help", 0.3, 0.05, 0.65, 0.3) as w:
                for line in HELP:
                    w.text(line)
        if self.lesson is not None:                     # the caption, bottom right, sized to fit
            W, H = self.win.get_window_shape()
            lines = lesson_caption(self.lesson, self.sim, self.r.yarn,
                                   width=max(40, int(0.68 * W / 7.6)))
            h = min(0.45, (19 * len(lines) + 34) / H)
            with g.sub_window("lesson", 0.3, 0.99 - h, 0.68, h) as w:
                for line in lines:
                    w.text(line)

    def _slider(self, w, name, i):
        new = w.slider_float(name, self.ratios[i], 0.0, 1.0)
        if abs(new - self.ratios[i]) > 1e-6:      # a move, not GGUI's f32 round trip
            self.ratios[i] = new
            self._pending.add("ratios")

    def apply_pending(self):
        if "ratios" in self._pending:
            self.apply_ratios()
        if "stiffness" in self._pending and hasattr(self.sim, "set_stiffness_scale"):
            self.sim.set_stiffness_scale(self.stiffness)
            self.substeps = int(self.sim.substeps)
        if "substeps" in self._pending:
            self.sim.substeps = int(self.substeps)
            self.sim.dt = self.sim.frame_dt / self.sim.substeps
        self._pending.clear()

    def apply_ratios(self):
        self.session.stop_budget("proportions set by hand")
        total = sum(self.ratios)
        self.ratios = [v / total for v in self.ratios] if total > 0 else list(PRESETS["1"])
        if hasattr(self.sim, "set_ratios"):
            try:
                self.sim.set_ratios(tuple(self.ratios))
                self.ratio_error = ""
            except ValueError as e:             # proportions the layer model refuses
                self.ratio_error = str(e)

    # ---- recording
    def start_recording(self):
        from knit.export import FrameWriter
        self.record_dir.mkdir(parents=True, exist_ok=True)
        self.record_path = self.record_dir / time.strftime("live_%Y%m%d_%H%M%S.mp4")
        self._writer = FrameWriter(self.record_path, self.sim.scene.simulation.fps, self.r.size)
        self._writer.__enter__()

    def stop_recording(self):
        if self._writer is not None:
            w, self._writer = self._writer, None
            w.__exit__(None, None, None)
