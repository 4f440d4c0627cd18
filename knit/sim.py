"""The simulation object: one frame, as data flows (DESIGN.md).

    clip time -> avatar pose -> proxy endpoints (frame start, frame end)
      -> contact planes (once per frame, nearest primitives at frame start and end)
      -> substeps: Verlet drift -> planes lerped, collision -> springs + Verlet kick
    render reads: skinned body vertices, the particles' outer layer

The first `settle_frames` frames blend the pose from the rest pose (where the
garment was built) into the clip, so the garment starts on the body without
interpenetration and follows from there. They run in full physics: the hybrid
layers take over after them, the floating layer keeping the settled shape
(with the rest shape it would hang 2 cm above the sagged fabric around it).
"""
from __future__ import annotations

import math
import sys
import time
from dataclasses import dataclass

import numpy as np
import taichi as ti

from knit import build_cache
from knit.avatar import clamp_pose
from knit.cli import substep_unroll
from knit.config import Scene
from knit.cuboid import build_cuboid
from knit.garment import Garment
from knit.guard import MAX_HALVINGS, COOLDOWN_FRAMES, Guard, SimulationError
from knit.hybrid import SC_MAX_PAIRS, HybridLayers, single_layer, splits
from knit.integrator import Integrator
from knit.motion import Clip, load_clip
from knit.particles import ParticleModel, stable_dt, substeps_for
from ti_kernels.collision import N_PLANES, bounding_balls, max_penetration, select_contacts
from ti_kernels.garment_step import (blocked_substeps, copy_in, copy_out, garment_substeps,
                                    hybrid_substeps)
from ti_kernels.self_collision import extra_stiffness
from ti_kernels.upload import upload

# Substeps per kernel launch. 2, not 4: a new simulation's first frame compiles
# its substep kernel for its own fields (Taichi instantiates a template kernel
# per field), 7 s at 2 against 18 s at 4 for the blocked kernel (preview
# sweater, cold cache, AMD EPYC 2 cores), while a frame of the default sweater
# runs 1.05x and 0.90x the time of 4 in two runs of alternating rounds (1: 1.23x).
# $KNITSIM_UNROLL overrides it (knit.cli.substep_unroll: the tests run 1).
UNROLL = 2
# With remeshing, every field is allocated for this many times the loop
# lattice's particles, springs and faces: the finest edge is one loop, but a
# refined fold or a split seam can ask for a little more than the lattice.
REMESH_HEADROOM = 1.3
RECENT_FRAMES = 15       # frames whose median ms sets the remesh interval
# The hybrid substeps (ti_kernels.garment_step.hybrid_substeps) loop over the
# active list (the physical particles and the floating ones tied to them) when
# it holds under LIST_SHARE of the particles or under SERIAL_BELOW particles,
# else over every particle by the floating flag; a list under SERIAL_BELOW runs
# on the calling thread. Measured (physics ms a frame, 2 shared cores, against
# the flag loop): the sweater at 0/1/0 with 866 active of 45,076 particles
# 0.65 as a list, 0.47 serial; remeshed (592 of 8,984) 0.97 and 0.52; the
# preview at 0.1/0.8/0.1 (2,742 of 6,566) 1.01 and 0.86, at 0.2/0.6/0.2
# (4,154) 1.06 and 0.95; the sweater at 0.1/0.8/0.1 (13,644 of 45,076) 1.09
# and 1.33, at the default 0.35/0.30/0.35 (37,746) 1.11 and 1.51.
LIST_SHARE = 0.1
SERIAL_BELOW = 3000


def smoothstep(x: float) -> float:
    x = min(max(x, 0.0), 1.0)
    return x * x * (3.0 - 2.0 * x)


@dataclass
class StageTimes:
    """Wall-clock ms spent per stage, accumulated over frames."""
    pose: float = 0.0
    physics: float = 0.0          # substeps (tight + loose layers, or everything), their
                                  # collision projection included (fused in the substep kernel)
    collision: float = 0.0        # contact generation, once a frame (select_contacts)
    near_rigid: float = 0.0       # guides and the floating layer's solve
    layers: float = 0.0           # dynamic data and re-division
    guard: float = 0.0            # snapshot and health check
    remesh: float = 0.0           # the scheduled remeshes between frames (knit.adaptive)
    remeshes: int = 0
    frames: int = 0

    STAGES = ("pose", "collision", "physics", "near_rigid", "layers", "guard", "remesh")

    def snapshot(self) -> dict:
        """ms accumulated so far per stage (a frame's: the difference of two)."""
        return {k: getattr(self, k) for k in self.STAGES}

    def per_frame(self) -> dict:
        n = max(self.frames, 1)
        return {k: v / n for k, v in self.snapshot().items()}

    def frame_ms(self) -> float:
        """Average ms of a frame, remeshes included."""
        return sum(self.per_frame().values())

    def remesh_share(self) -> float:
        """Share of the frame time spent remeshing, on average."""
        total = self.frame_ms() * max(self.frames, 1)
        return self.remesh / total if total > 0 else 0.0


class Proxy:
    """The body's round-cone proxy in Taichi fields, at frame start and end.

    a0, b0, a1, b1  (P,) vec3 f32 m   endpoints at the frame's start / end
    ra, rb          (P,) f32 m        radii
    move_r, move_t  (P,) mat3 / vec3  each primitive's rigid move over the frame
                                      (frame-start world -> frame-end world, m)
    The substep kernels lerp between start and end (bone motion interpolated
    across substeps); `a1, b1` are the proxy "now" between frames.
    """

    def __init__(self, n: int):
        self.n = n
        vec = lambda: ti.Vector.field(3, ti.f32, shape=n)
        self.a0, self.b0, self.a1, self.b1 = vec(), vec(), vec(), vec()
        self.ra = ti.field(ti.f32, shape=n)
        self.rb = ti.field(ti.f32, shape=n)
        self.move_r = ti.Matrix.field(3, 3, ti.f32, shape=n)
        self.move_t = ti.Vector.field(3, ti.f32, shape=n)
        self.bound = ti.Vector.field(4, ti.f32, shape=n)   # (P,) vec4: ball centre m, radius m
        self._end = None

    def begin_frame(self, a1, b1, ra, rb, bone_mats):
        """Set the frame-end endpoints and bone matrices (P,4,4) of each
        primitive; the frame start is the previous end."""
        a1 = np.asarray(a1, np.float32)
        b1 = np.asarray(b1, np.float32)
        bone_mats = np.asarray(bone_mats, np.float64)
        if self._end is None:
            self._end = (a1, b1, bone_mats)
            self._radii = np.maximum(np.asarray(ra, np.float64), np.asarray(rb, np.float64))
        a0, b0, m0 = self._end
        move = bone_mats @ np.linalg.inv(m0)                  # (P,4,4) start -> end
        upload([(self.a0, a0), (self.b0, b0), (self.a1, a1), (self.b1, b1),    # one launch
                (self.ra, ra), (self.rb, rb), (self.move_r, move[:, :3, :3].astype(np.float32)),
                (self.move_t, move[:, :3, 3].astype(np.float32)),
                (self.bound, bounding_balls(a0, b0, a1, b1, self._radii))])
        self._end = (a1, b1, bone_mats)

    def reset(self):
        self._end = None


class KnitSim:
    """A garment on a moving mannequin. Build once; `step()` per frame."""

    def __init__(self, scene: Scene, clip: Clip | str | None = None, *, substeps: int | None = None,
                 ratios=None, calibrate: bool = True, remesh: bool = False):
        self.scene = scene
        self.mesh = None          # knit.adaptive.AdaptiveMesh once remeshed; None: the loop lattice
        self.remesher = None
        self.remesh_hooks = []    # f(sim, x_old (2V_old,3)) after each remesh (yarn, renderer)
        self.mesh_version = 0     # bumped at each remesh and reset (a worker's result is for one)
        self.remesh_worker = None # knit.remesh_worker.RemeshWorker: remesh off the frame loop
        self._worker_snapshot = None  # (V,3) the inner layer its job in flight was made from
        self.next_remesh = None   # frame of the next scheduled remesh; None: no schedule
        self._recent_ms = []      # ms of the last RECENT_FRAMES frames, remeshes left out
        self.unroll = substep_unroll()   # substeps per launch of the substep kernels
        self.avatar = build_cache.avatar(scene.mannequin)      # once per process (shared)
        self.clip = clip if isinstance(clip, Clip) else load_clip(clip or scene.motion)
        self.garment: Garment = build_cache.garment(scene, self.avatar)   # a copy
        self.builder = build_cuboid(self.garment, scene)
        arrays = self.builder.arrays()
        head = REMESH_HEADROOM if remesh else 1.0
        self.model = ParticleModel(2 * int(head * self.garment.vertex_count),
                                   int(head * len(arrays.spring_ij)))
        self.face_capacity = int(head * len(self.garment.faces))     # the renderer's garment slots
        self.model.refill(self.builder)
        self.rest_x = arrays.x.copy()
        self.frame_dt = 1.0 / scene.simulation.fps
        lay = scene.layers
        r = lay.ratios if ratios is None else ratios
        extra = (extra_stiffness(lay.self_collision_stiffness, SC_MAX_PAIRS)
                 if lay.self_collision and r[2] > 0 else 0.0)
        self.dt_bound = stable_dt(arrays.mass, arrays.spring_ij, arrays.spring_k,
                                  damping=scene.material.damping, extra_k=extra)
        self.substeps = substeps or scene.simulation.substeps or substeps_for(
            self.frame_dt, self.dt_bound, scene.simulation.safety)
        self.dt = self.frame_dt / self.substeps
        self.base_substeps = self.substeps       # the guard halves the step from this
        self.guard = Guard(self.model, float(np.sum(arrays.mass)))
        self.proxy = Proxy(len(self.avatar.proxy_bone))
        # contact planes per particle and frame, (N, N_PLANES): vec4 (normal, offset m) at
        # the frame start and end, and the body's velocity there (vec3 m/s)
        cap = (self.model.capacity_particles, N_PLANES)
        self.plane0 = ti.Vector.field(4, ti.f32, shape=cap)
        self.plane1 = ti.Vector.field(4, ti.f32, shape=cap)
        self.plane_v = ti.Vector.field(3, ti.f32, shape=cap)
        self.integrator = Integrator()
        # full physics runs its substeps on working copies of x and v_pred, copied in
        # and out around a frame's substeps (_working): blocked (the default), on
        # SoA fields, (N,) vec3 (m, m/s), visiting the particles of alike CSR rows
        # a block at a time (knit.particles.Blocks, ti_kernels.garment_step.
        # blocked_substeps), the rest one by one, their neighbours read from the
        # padded copies; not blocked, one by one on the padded copies, (N,) vec4
        # (4th component 0: 16-byte particles for the gathers, ti_kernels.springs.
        # load3), or with padded False on the model's own vec3 fields. Blocked on the
        # CPU only: a block is one thread's serial loop of 16 particles, which
        # vectorises on a CPU core but would take 16x the parallelism from a GPU
        self.blocked = ti.lang.impl.current_cfg().arch in (ti.x64, ti.arm64)
        self.padded = True
        self.x4 = ti.Vector.field(4, ti.f32, shape=self.model.capacity_particles)
        self.v_pred4 = ti.Vector.field(4, ti.f32, shape=self.model.capacity_particles)
        self.xs = ti.Vector.field(3, ti.f32, shape=self.model.capacity_particles,
                                  layout=ti.Layout.SOA)
        self.v_preds = ti.Vector.field(3, ti.f32, shape=self.model.capacity_particles,
                                       layout=ti.Layout.SOA)
        self.gravity = (0.0, -scene.simulation.gravity, 0.0)
        self.times = StageTimes()
        self.pose_offset = np.zeros((self.avatar.bone_count, 3))  # rad, added to the clip pose
        self.layers = None
        self.reset()
        self.layers = HybridLayers(self, scene.layers.ratios if ratios is None else ratios)
        if splits(self.layers.ratios):
            if calibrate:
                self.layers.calibrate()
            self.layers.divide(hysteresis=False)
        elif self.layers.active:
            self.layers.set_labels(self.layers.labels)
        self._explicit_substeps = substeps or scene.simulation.substeps
        # remesh=True moves the physics onto the adaptive mesh (start_remesh) and
        # remeshes every [remesh] every frames; the command line passes the
        # scene's [remesh] enabled (or --remesh) here
        if remesh:
            self.start_remesh()

    # ---- adaptive remeshing (issue 5; knit.adaptive)
    def start_remesh(self, progress: bool = True):
        """Move the simulation from the loop lattice onto an adaptive mesh, at
        start-up (after the calibration, the garment at rest): remesh, refill
        the particle model in place (its fields were allocated for the
        lattice, the largest mesh allowed), the stability bound and substeps
        again, the layers' labels and dynamic data carried over, then reset."""
        import os
        import sys
        from knit.adaptive import GarmentRemesher, build_adaptive_cuboid, params_from_scene
        quiet = not progress or os.environ.get("KNITSIM_PROGRESS") == "0"
        if not quiet:
            print("remeshing the garment adaptively ...", end="", file=sys.stderr, flush=True)
        t0 = time.perf_counter()
        V = self.garment.vertex_count
        from ti_kernels.embedding import scan_grid
        self.remesher = GarmentRemesher(self.garment, params_from_scene(self.scene),
                                        self.scene.material.areal_density, scan=scan_grid)
        x = self.model.positions()[:V].astype(np.float64)
        v = self.model.velocities()[:V].astype(np.float64)
        labels = self.layers.labels if self.layers is not None else None
        self.lattice_rest_x = self.rest_x.copy()        # (2V,3) m: where the yarn is first embedded
        self.lattice_mass = float(np.sum(self.builder.arrays().mass))
        res = self.remesher.first(x, v, labels)
        builder = build_adaptive_cuboid(self.remesher, self.garment, res.mesh, self.scene)
        arrays = builder.arrays()
        if (len(arrays.x) > self.model.capacity_particles
                or len(arrays.spring_ij) > self.model.capacity_springs):
            raise ValueError("remesh: the adaptive mesh exceeds the lattice's capacity")
        self.mesh, self.builder, self.remesh_result = res.mesh, builder, res
        self.mesh_version += 1
        self.model.refill(builder)
        self.rest_x = arrays.x.copy()
        self._refresh_bound(arrays)
        if self.layers is not None:
            self.layers.remap(res.transfer)
        self.remesh_ms = (time.perf_counter() - t0) * 1e3
        self.reset()
        self.next_remesh = self.scene.simulation.settle_frames + max(self.scene.remesh.every, 1)
        if not quiet:
            print(f" {V} -> {res.mesh.vertex_count} vertices, {self.substeps} substeps "
                  f"({self.remesh_ms / 1e3:.1f} s)", file=sys.stderr)
        return res

    def remesh_now(self):
        """Remesh between frames from the current state (issue 5, part 5): the
        inner layer's shape and velocity drive the tension field; both layers
        are carried by the transfer (a new vertex's inner position the
        remesher's curvature-corrected one, its thickness vector and both
        velocities interpolated); the model refilled in place, the bound and
        substeps again, the layers remapped, then the hooks (the yarn
        re-embedded where it was, the renderer's faces)."""
        from knit.adaptive import build_adaptive_cuboid
        t0 = time.perf_counter()
        V = self.vertex_count
        x_old, v_old = self.model.positions().astype(np.float64), self.model.velocities().astype(np.float64)
        labels = self.layers.labels if self.layers is not None else None
        res = self.remesher.remesh(self.mesh, x_old[:V], v_old[:V], labels)
        builder = build_adaptive_cuboid(self.remesher, self.garment, res.mesh, self.scene)
        return self._apply_remesh(res, builder, x_old[:V], t0)

    def _apply_remesh(self, res, builder, x_snap: np.ndarray, t0: float):
        """Move onto res.mesh with its springs (builder), remeshed from the
        inner layer x_snap (V,3): the current one (remesh_now) or a few frames
        old (knit.remesh_worker): the new inner layer is the remesher's shape
        plus the displacement since then, interpolated (exactly the
        remesher's shape for the current one). None, the mesh kept, when the
        new one exceeds the fields' capacity."""
        V = self.vertex_count
        x_old, v_old = self.model.positions().astype(np.float64), self.model.velocities().astype(np.float64)
        T = res.transfer
        arrays = builder.arrays()
        if (len(arrays.x) > self.model.capacity_particles
                or len(arrays.spring_ij) > self.model.capacity_springs
                or len(res.mesh.faces) > self.face_capacity):
            self.last_remesh_ms = (time.perf_counter() - t0) * 1e3   # beyond capacity: keep this mesh
            self.times.remesh += self.last_remesh_ms
            return None
        self.mesh, self.builder, self.remesh_result = res.mesh, builder, res
        self.mesh_version += 1
        self.model.refill(builder)
        self.rest_x = arrays.x.copy()
        inner = res.x + T @ (x_old[:V] - x_snap)
        x = np.concatenate([inner, inner + T @ (x_old[V:2 * V] - x_old[:V])])
        v = np.concatenate([T @ v_old[:V], T @ v_old[V:2 * V]])
        self.model.set_state(x=x, v=v)
        halvings = self.guard.halvings
        self._refresh_bound(arrays)
        if halvings:                            # a halved step stays halved for its cooldown
            self.guard.halvings = halvings
            self._set_substeps(self.base_substeps << halvings)
        if self.layers is not None:
            self.layers.remap(T)
        for hook in self.remesh_hooks:
            hook(self, x_old)
        ms = (time.perf_counter() - t0) * 1e3
        self.times.remesh += ms
        self.times.remeshes += 1
        self.last_remesh_ms = ms
        return res

    @property
    def remesh_coarseness(self) -> float | None:
        """The remeshing level now (knit.adaptive.RemeshParams.coarseness: 1 the
        scene's field, 2 every edge twice as long); None on the loop lattice."""
        return None if self.mesh is None else float(self.remesher.params.coarseness)

    def set_remesh(self, level):
        """Switch the remeshing level online (the frame-budget controller):
        `level` True for coarseness 1, or a coarseness >= 1. The garment is
        remeshed now at the new level, from the current state (remesh_now: the
        state carried over, the layers remapped, the yarn re-embedded), and the
        schedule starts again from this frame. Only between adaptive meshes: a
        simulation on the loop lattice (remesh=False) stays on it, and `level`
        False cannot take a remeshed one back (ValueError for both)."""
        import dataclasses
        if level is False or level is None:
            if self.mesh is None:
                return None
            raise ValueError("set_remesh: a remeshed simulation cannot go back to the loop lattice")
        if self.mesh is None:
            raise ValueError("set_remesh: this simulation runs on the loop lattice (start it "
                             "with remesh=True, --remesh, to switch remeshing levels)")
        c = 1.0 if level is True else float(level)
        if not (math.isfinite(c) and c >= 1.0):
            raise ValueError(f"set_remesh: coarseness must be >= 1, got {level!r}")
        if c == self.remesh_coarseness:
            return None
        old = self.remesher.params
        self.remesher.params = dataclasses.replace(old, coarseness=c)
        res = self.remesh_now()
        if res is None:                          # beyond capacity: keep the level it has
            self.remesher.params = old
            return None
        self.next_remesh = self.frame + max(self.scene.remesh.every, 1)
        return res

    def recent_frame_ms(self) -> float:
        """Median ms of the last frames (a JIT compile or a slow frame does not
        move it), remeshes left out."""
        return float(np.median(self._recent_ms)) if self._recent_ms else 0.0

    def _schedule_remesh(self, frame_ms: float):
        """Every [remesh] every frames, the interval stretched so that a
        remesh costs at most max_share of the frame time over its interval
        (frames at the recent median); in line, or in `remesh_worker` when
        the live window started one (`_remesh_in_worker`)."""
        self._recent_ms = (self._recent_ms + [frame_ms])[-RECENT_FRAMES:]
        if self.next_remesh is None:
            return
        w = self.remesh_worker
        if w is not None and w.dead:            # it failed: remesh in line from now on
            self._drop_worker("it stopped")
            w = None
        if w is not None:
            self._remesh_in_worker(w)
            return
        if self.frame < self.next_remesh:
            return
        self.remesh_now()
        self._next_remesh_after(self.last_remesh_ms)

    def _next_remesh_after(self, cost_ms: float):
        r = self.scene.remesh
        need = cost_ms * (1.0 - r.max_share) / (r.max_share * max(self.recent_frame_ms(), 1e-3))
        self.next_remesh = self.frame + max(r.every, int(math.ceil(need)))

    def _remesh_in_worker(self, w):
        """The schedule with a worker: a finished job applied (if it was made
        for the current mesh and state: no in-line remesh or reset since), a
        due one sent with a snapshot of this frame; the interval holds the
        worker's CPU ms and the apply's together to the scene's share."""
        got = w.poll()
        if got is not None:
            job, result = got
            if isinstance(result, Exception):
                self._drop_worker(f"{type(result).__name__}: {result}")
                return
            res, builder, worker_ms = result
            if job == self.mesh_version:            # not remeshed in line meanwhile
                self._apply_remesh(res, builder, self._worker_snapshot, time.perf_counter())
            self._next_remesh_after(worker_ms + self.last_remesh_ms)
        if self.frame >= self.next_remesh and w.busy is None:
            V = self.vertex_count
            x = self.model.positions()[:V].astype(np.float64)
            v = self.model.velocities()[:V].astype(np.float64)
            labels = self.layers.labels.copy() if self.layers is not None else None
            if w.submit(self.mesh_version, self.remesher.params, self.mesh, x, v, labels):
                self._worker_snapshot = x

    def _drop_worker(self, why: str):
        print(f"knitsim: warning: the remesh worker failed ({why}); remeshing between frames",
              file=sys.stderr)
        self.remesh_worker.close()
        self.remesh_worker = None

    def _refresh_bound(self, arrays):
        """dt bound and substeps of the model's springs (an explicit substep
        count is kept)."""
        lay = self.scene.layers
        r = self.layers.ratios if self.layers is not None else lay.ratios
        extra = (extra_stiffness(lay.self_collision_stiffness, SC_MAX_PAIRS)
                 if lay.self_collision and r[2] > 0 else 0.0)
        self.dt_bound = stable_dt(arrays.mass, arrays.spring_ij, arrays.spring_k,
                                  damping=self.scene.material.damping, extra_k=extra)
        self.substeps = self._explicit_substeps or substeps_for(
            self.frame_dt, self.dt_bound, self.scene.simulation.safety)
        self.dt = self.frame_dt / self.substeps
        self.base_substeps = self.substeps
        self.guard.halvings = self.guard.good_frames = 0

    @property
    def faces(self) -> np.ndarray:
        """(F,3) the simulation mesh's triangles (outward): the adaptive mesh's
        once remeshed, else the loop lattice's."""
        return self.garment.faces if self.mesh is None else self.mesh.faces

    # ---- counts
    @property
    def vertex_count(self) -> int:
        return self.garment.vertex_count if self.mesh is None else self.mesh.vertex_count

    @property
    def particle_count(self) -> int:
        return self.model.particle_count

    @property
    def spring_count(self) -> int:
        return self.model.spring_count

    # ---- time line
    def pose_at(self, frame: int, clip_t: float | None = None):
        """(pose (15,3) rad, root (3,) m) of a frame: rest blended into the clip
        over the settle frames, then the clip from its start (or at `clip_t` s
        into the clip, when the clip's own clock is given), plus `pose_offset`
        (the live demo's mouse posing), clamped to the joint limits."""
        settle = self.scene.simulation.settle_frames
        if frame < settle:
            w = smoothstep(frame / max(settle, 1))
            pose, root = w * self.clip.pose(0.0), w * self.clip.root(0.0)
        else:
            t = (frame - settle) * self.frame_dt if clip_t is None else clip_t
            pose, root = self.clip.pose(t), self.clip.root(t)
        if np.any(self.pose_offset):
            pose = clamp_pose(pose + self.pose_offset)
        return pose, root

    def set_clip(self, clip: Clip | str):
        """Play another motion clip from its start (the garment carries on)."""
        self.clip = clip if isinstance(clip, Clip) else load_clip(clip)
        self.clip_t = 0.0

    def reset(self):
        self.frame = 0
        self.clip_t = 0.0            # s into the clip after the settle frames
        self.clip_playing = True     # False: the clip holds its pose, physics runs on
        self.guard.last_energy = 0.0
        if self.guard.halvings:      # a reset starts again at the step of the bound
            self.guard.halvings = self.guard.good_frames = 0
            self._set_substeps(self.base_substeps)
        self.model.set_state(x=self.rest_x, v=np.zeros_like(self.rest_x))
        self.model.a_source = None
        self.mesh_version += 1       # a remesh in a worker was made from the state before
        self.proxy.reset()
        self.pose, self.root = self.pose_at(0)
        self.proxy.begin_frame(*self.proxy_state())
        if self.layers is not None and self.layers.active:
            self.layers.promoted_until[:] = 0
            self.layers.x_drift.fill(0.0)                     # no motion carried over
            self.layers.set_labels(self.layers.base_labels)   # reference shape: the rest state

    def proxy_state(self):
        """(a, b, ra, rb, bone matrix per primitive) of the proxy in the current pose."""
        av = self.avatar
        mats = av.skinning_matrices(self.pose, self.root)[av.proxy_bone]
        return (*av.proxy_world(self.pose, self.root), mats)

    # ---- one frame
    def step(self):
        """Advance one frame: pose, then the physics substeps (and, in the hybrid,
        the floating layer), checked by the runtime guard (knit.guard): a bad
        frame is rolled back and run again at half the step, up to
        MAX_HALVINGS times, else SimulationError."""
        t0 = time.perf_counter()
        self.frame += 1
        if self.frame > self.scene.simulation.settle_frames and self.clip_playing:
            self.clip_t += self.frame_dt
        self.pose, self.root = self.pose_at(self.frame, self.clip_t)
        self.proxy.begin_frame(*self.proxy_state())
        # the garment settles onto the body in full physics; the layers take over
        # after the settle frames, the floating layer keeping the settled shape
        settle = self.scene.simulation.settle_frames
        hybrid = self.layers is not None and self.layers.active and self.frame > settle
        g = self.guard
        t_phys = t_rigid = t_guard = t_contacts = 0.0
        rolled_back = False
        t1 = time.perf_counter()
        g.save()
        t_guard += time.perf_counter() - t1
        while True:
            ta = time.perf_counter()
            t_contacts += self.substep_all(hybrid)
            ti.sync()
            tb = time.perf_counter()
            if hybrid:
                self.layers.end_frame()
                ti.sync()
            tc = time.perf_counter()
            problem = g.check()
            td = time.perf_counter()
            t_phys += tb - ta
            t_rigid += tc - tb
            t_guard += td - tc
            if not problem:
                break
            g.restore()
            if g.halvings >= MAX_HALVINGS:
                raise SimulationError(f"frame {self.frame}: {problem}, still after halving "
                                      f"the step {MAX_HALVINGS} times")
            if not rolled_back:
                g.recoveries += 1
                rolled_back = True
            g.halvings += 1
            g.good_frames = 0
            self._set_substeps(self.base_substeps << g.halvings)
            g.warn(problem, self.frame, self.substeps)
        if g.halvings:
            g.good_frames += 1
            if g.good_frames >= COOLDOWN_FRAMES:      # try the original step again
                g.halvings = 0
                self._set_substeps(self.base_substeps)
        t4 = time.perf_counter()
        if hybrid:
            self.layers.after_frame()
            ti.sync()
        elif self.layers is not None and self.layers.active and self.frame == settle:
            self.layers.x_drift.fill(0.0)
            self.layers.set_labels(self.layers.labels)        # references: the settled shape
        t5 = time.perf_counter()
        self.times.pose += (t1 - t0) * 1e3
        self.times.physics += (t_phys - t_contacts) * 1e3
        self.times.collision += t_contacts * 1e3
        self.times.near_rigid += t_rigid * 1e3
        self.times.guard += t_guard * 1e3
        self.times.layers += (t5 - t4) * 1e3
        self.times.frames += 1
        self._schedule_remesh((time.perf_counter() - t0) * 1e3)

    def _set_substeps(self, substeps: int):
        self.substeps = int(substeps)
        self.dt = self.frame_dt / self.substeps

    def substep_all(self, hybrid: bool | None = None) -> float:
        """All substeps of one frame, self.unroll per launch; returns the seconds of
        its contact generation (the `collision` stage)."""
        m, mat = self.model, self.scene.material
        if m.a_source != (self.gravity, mat.damping):
            self.integrator.refresh_accelerations(m, self.gravity, mat.damping)
        decay = math.exp(-mat.air_damping * self.dt)
        t0 = time.perf_counter()
        self._contacts(m.particle_count)
        ti.sync()
        t_contacts = time.perf_counter() - t0
        if hybrid is None:
            hybrid = self.layers is not None and self.layers.active
        if hybrid:
            self._hybrid_substeps(decay)
            return t_contacts
        n = m.particle_count
        x, v_pred = self._working()
        if x is not m.x:
            copy_in(m.x, n, x)              # v_pred needs no copy: the first drift writes it
        self._run_substeps(self._full_launch(n, decay))
        if x is not m.x:
            copy_out(x, v_pred, n, m.x, m.v_pred)
        return t_contacts

    def _hybrid_substeps(self, decay: float):
        """The physical layers' substeps; the floating layer slides to its guides."""
        h = self.layers
        h.begin_frame()
        use_list, serial, n = self._hybrid_loop()
        self._run_substeps(self._hybrid_launch(n, decay, h.self_colliding, use_list, serial))

    # ---- the substep kernels' launches (warm_up launches each with no particle)
    def _run_substeps(self, launch):
        """launch(s0, steps) over the frame's substeps, self.unroll per launch."""
        s, u = 0, self.unroll
        while s < self.substeps:
            steps = u if self.substeps - s >= u else 1
            launch(s, steps)
            s += steps

    def _launch_steps(self) -> list:
        """The substeps per launch `_run_substeps` uses: self.unroll, and 1 for the remainder."""
        return sorted({self.unroll} | ({1} if self.substeps % self.unroll else set()))

    def _contacts(self, n: int):
        m, p, sim = self.model, self.proxy, self.scene.simulation
        select_contacts(m.x, m.v, n, p.a0, p.b0, p.a1, p.b1, p.ra, p.rb, p.move_r, p.move_t,
                        p.bound, p.n, sim.collision_margin, self.frame_dt,
                        self.plane0, self.plane1, self.plane_v)

    def _working(self):
        """(x, v_pred) the full-physics substeps run on: the SoA copies when
        blocked, else the padded copies or the model's own fields."""
        m = self.model
        if self.blocked:
            return self.xs, self.v_preds
        return (self.x4, self.v_pred4) if self.padded else (m.x, m.v_pred)

    def _full_launch(self, n: int, decay: float):
        m, mat, sim = self.model, self.scene.material, self.scene.simulation

        pairs = m.pairs if n == m.particle_count else 0     # warm_up launches with n = 0

        if self.blocked:                 # the rest's neighbours are read from the padded copies
            b = m.blocks
            counts = (len(b.start), len(b.pair), len(b.single)) if n else (0, 0, 0)

            def launch(s0, steps):
                blocked_substeps(m.inv_mass, m.blk_start, m.blk_first, m.blk_last, m.blk_offset,
                                 m.ell_kr, m.blk_k, m.irr_pair, m.irr_single, m.irr_offset,
                                 m.irr_other, m.irr_kr, m.irr_k, n, pairs, *counts,
                                 self.gravity, mat.damping, self.dt, decay,
                                 self.plane0, self.plane1, self.plane_v, sim.collision_margin,
                                 mat.friction, s0, 1.0 / self.substeps, steps, m.halo,
                                 self.xs, m.v, m.a, self.v_preds, self.x4, self.v_pred4)
            return launch

        x, v_pred = self._working()

        def launch(s0, steps):
            garment_substeps(m.inv_mass, m.adj_offset, m.adj_other, m.adj_kr, m.adj_k,
                             n, pairs, self.gravity, mat.damping, self.dt, decay,
                             self.plane0, self.plane1, self.plane_v, sim.collision_margin,
                             mat.friction, s0, 1.0 / self.substeps, steps,
                             x, m.v, m.a, v_pred)
        return launch

    def _hybrid_loop(self) -> tuple[bool, bool, int]:
        """(use_list, serial, n): the hybrid substeps' loop, over the active list
        or by the flag, on the calling thread or not (LIST_SHARE, SERIAL_BELOW),
        and how many particles it visits."""
        m, h = self.model, self.layers
        use_list = h.n_active < max(LIST_SHARE * m.particle_count, SERIAL_BELOW)
        n = h.n_active if use_list else m.particle_count
        return use_list, use_list and n < SERIAL_BELOW, n

    def _hybrid_launch(self, n: int, decay: float, collide: bool, use_list: bool, serial: bool):
        m, mat, sim, h = self.model, self.scene.material, self.scene.simulation, self.layers
        sc = h.sc if h.sc is not None else self._no_pairs()

        def launch(s0, steps):
            hybrid_substeps(m.inv_mass, m.adj_offset, m.adj_other, m.adj_kr, m.adj_k,
                            h.floating, n, h.x_start, h.x_goal,
                            self.gravity, mat.damping, self.dt, decay,
                            self.plane0, self.plane1, self.plane_v, sim.collision_margin,
                            mat.friction, s0, 1.0 / self.substeps, steps,
                            collide, sc.pair_count, sc.pair_other, h.sc_thickness,
                            self.scene.layers.self_collision_stiffness,
                            h.active_ids, use_list, serial,
                            m.x, m.v, m.a, m.v_pred)
        return launch

    def warm_up(self):
        """Compile a frame's kernels before the first frame, each launched with
        no particle (nothing moves): the contact generation and the
        full-physics substeps, then the hybrid's (HybridLayers.warm_up). A
        window then opens without its first frames pausing (on the CPU a
        cached kernel is still compiled by LLVM when a process first runs it)."""
        self._contacts(0)
        m = self.model
        for x, v_pred in ((self.x4, self.v_pred4), (self.xs, self.v_preds)):
            copy_in(m.x, 0, x)
            copy_out(x, v_pred, 0, m.x, m.v_pred)
        launch = self._full_launch(0, 1.0)
        for k in self._launch_steps():
            launch(0, k)
        if self.layers is not None:
            self.layers.warm_up()

    def warm_up_substeps(self):
        """`hybrid_substeps` compiled for the loop this frame would take (flag
        or list, serial or not), with and without self-collision, for the
        unrolled launch and the single remainder one; launched with n = 0, so
        nothing moves (HybridLayers.warm_up)."""
        use_list, serial, _ = self._hybrid_loop()
        for collide in {False, self.layers.sc is not None}:
            launch = self._hybrid_launch(0, 1.0, collide, use_list, serial)
            for k in self._launch_steps():
                launch(0, k)

    def _no_pairs(self):
        """Stand-in pair lists when self-collision is off (never read: the
        kernel's self_collide flag is static)."""
        if not hasattr(self, "_empty_sc"):
            class _Empty:
                pair_count = ti.field(ti.i32, shape=1)
                pair_other = ti.field(ti.i32, shape=(1, 1))
            self._empty_sc = _Empty()
        return self._empty_sc

    # ---- layers
    @property
    def layer_of_vertex(self) -> np.ndarray:
        """(V,) int8: 0 tight, 1 floating, 2 loose (knit.layers)."""
        return self.layers.labels

    def set_ratios(self, ratios):
        """Divide again in new proportions (tight, floating, loose), from the
        dynamic data gathered so far (calibrating first if there is none)."""
        from knit.config import ratios_problem
        problem = ratios_problem(list(ratios))
        if problem:
            raise ValueError(f"ratios: {problem}")
        h = self.layers
        h.ratios = tuple(float(r) for r in ratios)
        if splits(h.ratios):
            if not np.any(h.dyn_D.to_numpy()):
                h.calibrate()
            h.divide(hysteresis=False)
        else:
            h.base_labels = np.full(h.V, single_layer(h.ratios), np.int8)
            h.promoted_until[:] = 0
            h.set_labels(h.base_labels)
        h.active = h.uses_layers()

    # ---- read-outs
    def body_vertices(self) -> np.ndarray:
        return self.avatar.skin(self.pose, self.root)

    def penetration(self) -> float:
        """Deepest particle inside the body proxy now, m."""
        p = self.proxy
        return float(max_penetration(self.model.x, self.model.particle_count,
                                     p.a1, p.b1, p.ra, p.rb, p.n))

    def info(self) -> dict:
        return {"loops": int(self.garment.loop_count), "vertices": int(self.vertex_count),
                "particles": int(self.particle_count), "springs": int(self.spring_count),
                "dt": float(self.dt), "substeps": int(self.substeps),
                "bones": int(self.avatar.bone_count),
                "ratios": list(self.layers.ratios), "layers": self.layers.counts(),
                **({"remesh": self.remesh_record()} if self.mesh is not None else {})}

    def remesh_record(self) -> dict:
        """The adaptive mesh now against the loop lattice (info --json --remesh):
        the last remesh's quality, the start-up remesh's ms, and the scheduled
        remeshes so far (count, average ms, share of the frame time)."""
        res, t = self.remesh_result, self.times
        m1 = float(np.sum(self.builder.arrays().mass))
        return {"vertices_uniform": int(self.garment.vertex_count),
                "vertices_adaptive": int(self.vertex_count),
                "max_F": float(max(res.max_F, res.max_F_locked)),
                "min_angle_deg": float(res.min_angle_deg),
                "mass_change_rel": (m1 - self.lattice_mass) / self.lattice_mass,
                "coarseness": float(self.remesh_coarseness),
                "ms": float(self.remesh_ms), "substeps": int(self.substeps),
                "remeshes": int(t.remeshes), "remesh_ms_avg": t.remesh / max(t.remeshes, 1),
                "share": float(t.remesh_share())}

    def set_stiffness_scale(self, s: float):
        """Scale the stretch and shear stiffness to `s` times the scene's (the
        demo panel's slider): springs rebuilt and refilled in place, the
        particles keep their state, and dt and the substeps follow the new
        stability bound (an explicit --substeps is replaced by it)."""
        import dataclasses
        if not hasattr(self, "_material0"):
            self._material0 = dataclasses.replace(self.scene.material)
        m0, mat = self._material0, self.scene.material
        mat.stretch_course, mat.stretch_wale, mat.shear = (
            s * m0.stretch_course, s * m0.stretch_wale, s * m0.shear)
        x, v = self.model.positions(), self.model.velocities()
        if self.remesher is None:
            self.builder = build_cuboid(self.garment, self.scene)
        else:
            from knit.adaptive import build_adaptive_cuboid
            self.remesher._moduli = self.remesher._mode_target = self.remesher._rates = None
            self.builder = build_adaptive_cuboid(self.remesher, self.garment, self.mesh, self.scene)
        self.model.refill(self.builder)
        self.model.set_state(x=x, v=v)
        arrays = self.builder.arrays()
        lay, layers, extra = getattr(self.scene, "layers", None), getattr(self, "layers", None), {}
        if layers is not None and lay.self_collision and layers.ratios[2] > 0:
            from knit.hybrid import SC_MAX_PAIRS
            from ti_kernels.self_collision import extra_stiffness
            extra = {"extra_k": extra_stiffness(lay.self_collision_stiffness, SC_MAX_PAIRS)}
        self.dt_bound = stable_dt(arrays.mass, arrays.spring_ij, arrays.spring_k,
                                  damping=mat.damping, **extra)
        self.substeps = substeps_for(self.frame_dt, self.dt_bound, self.scene.simulation.safety)
        self.dt = self.frame_dt / self.substeps
        self.base_substeps = self.substeps
        self.guard.halvings = 0
