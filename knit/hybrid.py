"""The hybrid model's per-frame machinery: layers in Taichi fields, the
calibration pass, online dynamic data and re-division (paper section 2.3).

One frame of a hybrid `KnitSim` (DESIGN.md "One frame"):

    pose -> proxy -> contact planes (all particles)
      -> predict_guides            floating: where the body carries them
      -> hybrid_substeps           tight + loose: Verlet + collision; floating slide
      -> solve_near_rigid, finish_floating      floating: near-rigid, collision
      -> sample_dynamic_data       G, D moving averages (sliding window)
      -> every K frames: divide    region factor -> labels, with hysteresis

Fields, allocated once for the model's capacity (never re-created):
  order     (N,) i32      physical particle ids (ascending), then floating ones
  floating  (N,) i32      the substep kernel's flag: 0 physical, 1 floating and tied
                          by a spring to a physical particle (it slides to its guide
                          in the substeps), 2 the other floating ones (left alone)
  active_ids (N,) i32     physical ids and the floating ids tied to them by a spring
                          (ascending; the first n_active): the substeps' list
  x_start   (N,) vec3 m   floating particles at the frame start
  x_goal    (N,) vec3 m   their guides at the frame end
  x_tmp     (N,) vec3 m   Jacobi scratch
  x_drift   (N,) vec3 m   floating: last frame's displacement beyond the bones' move
  ref_len   (L,) f32 m    CSR edge lengths at the last division
  dyn_G, dyn_D, dyn_D2 (V,) f32   dynamic data (see knit.layers)
"""
from __future__ import annotations

import os
import sys

import numpy as np
import taichi as ti

from knit import layers as L
from knit.particles import padded
from ti_kernels.layers import sample_dynamic_data
from ti_kernels.self_collision import SelfCollision, extra_stiffness
from ti_kernels.upload import download, upload
from ti_kernels.near_rigid import (capture_reference_lengths, edge_residual,
                                   finish_floating, predict_guides, solve_near_rigid,
                                   vertex_residual)

GUIDE_BLEND = 0.02     # m, distance scale of the guide's blend between bones
DRIFT_CARRY = 0.9      # share of the last frame's non-rigid displacement the guide predicts
SC_MAX_PAIRS = 8       # self-collision partners per particle
PROMOTE_RESIDUAL = 0.2  # a floating vertex whose springs deviate more than this from
                        # their reference lengths (relative) is promoted to physics...
PROMOTE_FRAMES = 30     # ...for this many frames, then demoted back (issue 8, part 2)


def self_collision_thickness(gauge) -> float:
    """m, the loose layer's repulsion distance: the fabric thickness, but at
    least 0.55 of a cell's diagonal, or a particle could slip through the
    middle of another sheet's cell (particles repel only particles)."""
    return max(gauge.thickness, 0.55 * float(np.hypot(gauge.wale_spacing, gauge.course_spacing)))


def splits(ratios) -> bool:
    """True when the ratios give more than one non-empty layer (a division is needed)."""
    return sum(r > 0 for r in ratios) > 1


def single_layer(ratios) -> int:
    """The one layer of unsplit ratios (TIGHT for full physics)."""
    return int(np.argmax(ratios))


def _head(field, values: np.ndarray):
    """(field, values in the head of an i32 array of the field's capacity, zeros
    after): a pair for ti_kernels.upload."""
    return field, padded(values, field.shape[0], np.int32)


class HybridLayers:
    """Layers of one KnitSim: labels, the floating solve and the dynamic data."""

    def __init__(self, sim, ratios):
        self.sim = sim
        self.cfg = sim.scene.layers
        self.ratios = tuple(float(r) for r in ratios)
        g, m = sim.garment, sim.model
        self.V = g.vertex_count
        V = max(self.V, 1)
        n, e = m.capacity_particles, m.capacity_entries
        self.order = ti.field(ti.i32, shape=n)
        self.floating = ti.field(ti.i32, shape=n)
        self.active_ids = ti.field(ti.i32, shape=n)     # (N,) i32, see _set_order
        self.n_active = 0
        self.x_start = ti.Vector.field(3, ti.f32, shape=n)
        self.x_goal = ti.Vector.field(3, ti.f32, shape=n)
        self.x_tmp = ti.Vector.field(3, ti.f32, shape=n)
        self.x_drift = ti.Vector.field(3, ti.f32, shape=n)
        self.ref_len = ti.field(ti.f32, shape=e)
        V = max(n // 2, 1)              # vertices the model can hold (an adaptive mesh's capacity)
        self.dyn_G = ti.field(ti.f32, shape=V)
        self.dyn_D = ti.field(ti.f32, shape=V)
        self.dyn_D2 = ti.field(ti.f32, shape=V)
        self.offset, self.nbr = L.vertex_adjacency(g.faces, self.V)
        self.vadj_offset = ti.field(ti.i32, shape=V + 1)
        self.vadj_nbr = ti.field(ti.i32, shape=max(len(self.nbr) * V // max(self.V, 1), 1))
        self.version = 0
        self.promote = True                              # issue 8 part 2 (tests turn it off)
        self.promoted_until = np.zeros(self.V, np.int64)  # frame a promotion ends; 0: none
        self.promotions = 0                              # vertices promoted so far
        self.vres = ti.field(ti.f32, shape=V)            # (V,) near-rigid residual per vertex
        self.n_phys = sim.particle_count
        self.n_float = 0
        self.calibration_path = None
        # self-collision of the loose layer (allocated once, used while there is one)
        self.sc = SelfCollision(n, SC_MAX_PAIRS) if self.cfg.self_collision else None
        self.loose = ti.field(ti.i32, shape=n)       # (N,) 1 for a loose particle
        self.rest_x = ti.Vector.field(3, ti.f32, shape=n)
        rest = np.zeros((n, 3), np.float32)
        rest[:len(sim.rest_x)] = sim.rest_x
        upload([(self.vadj_offset, np.pad(self.offset, (0, V + 1 - len(self.offset)), mode="edge")),
                (self.vadj_nbr, np.pad(self.nbr, (0, self.vadj_nbr.shape[0] - len(self.nbr)))),
                (self.rest_x, rest)])                     # one launch
        gauge = sim.scene.gauge
        self.sc_thickness = self_collision_thickness(gauge)
        self.sc_radius = 2.5 * self.sc_thickness         # pairs are kept for a frame
        self.sc_exclude = 3.0 * max(gauge.wale_spacing, gauge.course_spacing)
        self._set_order(np.full(self.V, single_layer(self.ratios), np.int8))
        self.base_labels = self.labels.copy()     # the division's labels, before promotions
        self.active = self.uses_layers()

    def remap(self, transfer):
        """Carry the layers onto a remeshed simulation (knit.adaptive): the
        sim's model already refilled. transfer (V', V) sparse, each new vertex
        a convex combination of the old: the dynamic data interpolated, each
        label the heaviest old vertex's (the nearest in material space), the
        one-ring and rest fields refilled in place (never re-created)."""
        sim = self.sim
        heavy = np.asarray(transfer.argmax(axis=1)).ravel()
        base, labels = self.base_labels[heavy], self.labels[heavy]
        V_new = int(transfer.shape[0])
        offset, nbr = L.vertex_adjacency(sim.faces, V_new)
        if V_new + 1 > self.vadj_offset.shape[0] or len(nbr) > self.vadj_nbr.shape[0]:
            raise ValueError("remap: the new mesh exceeds the lattice's one-ring capacity")
        dyn = (self.dyn_G, self.dyn_D, self.dyn_D2)
        upload([*((f, padded(transfer @ a.astype(np.float64), f.shape[0], np.float32))
                  for f, a in zip(dyn, download(dyn, rows=self.V))),
                (self.vadj_offset, padded(offset, self.vadj_offset.shape[0], np.int32,
                                          fill=offset[-1])),
                (self.vadj_nbr, padded(nbr, self.vadj_nbr.shape[0], np.int32)),
                (self.rest_x, padded(sim.rest_x, self.rest_x.shape[0], np.float32))])
        self.V, self.offset, self.nbr = V_new, offset, nbr
        self.promoted_until = np.zeros(self.V, np.int64)
        self.x_drift.fill(0.0)
        self.labels = np.full(self.V, -1, np.int8)    # every label counts as changed
        self.base_labels = base.astype(np.int8)
        self.set_labels(labels)

    def uses_layers(self) -> bool:
        """Whether frames need the hybrid path (else: plain full physics)."""
        return splits(self.ratios) or bool(np.any(self.labels != L.TIGHT))

    @property
    def self_colliding(self) -> bool:
        """Self-collision is on and there is a loose layer."""
        return self.sc is not None and self.n_loose > 0

    def extra_stiffness(self) -> float:
        """N/m the self-collision penalty may add to a particle (for the dt bound)."""
        if self.sc is None or self.ratios[2] <= 0:
            return 0.0
        return extra_stiffness(self.cfg.self_collision_stiffness, SC_MAX_PAIRS)

    # ---- labels -> fields
    def _set_order(self, labels: np.ndarray):
        V = self.V
        lab_p = np.concatenate([labels, labels])          # inner = i, outer = V + i
        is_flo = lab_p == L.FLOATING
        phys, flo = np.flatnonzero(~is_flo), np.flatnonzero(is_flo)
        # the substeps' particles: the physical ones and the floating ones a
        # spring ties to them (ascending ids), ti_kernels.garment_step.hybrid_substeps
        ij = self.sim.model.host.spring_ij
        tied = np.zeros(len(lab_p), bool)
        tied[ij[is_flo[ij[:, 0]] != is_flo[ij[:, 1]]].ravel()] = True
        act = np.flatnonzero(~is_flo | tied)
        self.n_active = len(act)
        loose = lab_p == L.LOOSE
        upload([_head(self.order, np.concatenate([phys, flo])), _head(self.active_ids, act),
                _head(self.floating, np.where(is_flo, np.where(tied, 1, 2), 0)),
                _head(self.loose, loose)])                # one launch
        self.n_loose = int(loose.sum())
        self.n_phys, self.n_float = len(phys), len(flo)
        self.labels = labels.astype(np.int8)
        self.version += 1
        assert len(lab_p) == 2 * V

    def set_labels(self, labels: np.ndarray, *, recapture: bool = True):
        """Install labels: order, reference lengths of the current shape (unless
        only floating vertices were promoted: the rest keep theirs), and
        accelerations for particles that become physical."""
        m = self.sim.model
        labels = np.asarray(labels, np.int8)
        changed = np.concatenate([labels != self.labels] * 2)
        to_physics = bool(np.any((self.labels == L.FLOATING) & (labels != L.FLOATING)))
        self._set_order(labels)
        if recapture:
            capture_reference_lengths(m.x, m.particle_count, m.adj_offset, m.adj_other,
                                      self.ref_len)
        if changed.any():                   # newly floating particles have no drift yet
            drift, = download([self.x_drift], rows=len(changed))
            drift[changed] = 0.0
            upload([(self.x_drift, drift)])
        if to_physics:                  # their a(t) is stale: recompute it
            m.a_source = None

    # ---- dynamic data
    def dynamic_data(self):
        """(G, D) per vertex, m: the gap and the detail (mean + standard deviation)."""
        G, D, D2 = download((self.dyn_G, self.dyn_D, self.dyn_D2), rows=self.V)  # fields may
        Dm = D.astype(np.float64)                                                # be longer
        var = np.maximum(D2 - Dm * Dm, 0.0)
        return G.astype(np.float64), Dm + np.sqrt(var)

    def sample(self, rate: float, V: int | None = None):
        """One frame into the dynamic data's moving averages (the first V
        vertices; default all)."""
        s, p = self.sim, self.sim.proxy
        sample_dynamic_data(s.model.x, self.V if V is None else V, self.vadj_offset,
                            self.vadj_nbr, p.a1, p.b1, p.ra, p.rb, p.n, rate,
                            self.dyn_G, self.dyn_D, self.dyn_D2)

    def sigma(self) -> np.ndarray:
        G, D = self.dynamic_data()
        return L.region_factor(G, D, self.cfg.weight)

    def divide(self, *, hysteresis: bool = True):
        labels = L.divide(self.sigma(), self.ratios, self.offset, self.nbr,
                          previous=self.base_labels if hysteresis and self.version > 1 else None,
                          hysteresis=self.cfg.hysteresis if hysteresis else 0.0,
                          min_island=self.cfg.min_island)
        self.base_labels = labels
        self.set_labels(self._effective(labels))

    def _effective(self, base: np.ndarray) -> np.ndarray:
        """The division's labels with the current promotions (to LOOSE: physics)."""
        out = base.copy()
        out[(self.promoted_until > 0) & (base == L.FLOATING)] = L.LOOSE
        return out

    def promote_failing(self):
        """Issue 8 part 2: floating vertices whose near-rigid residual passes
        PROMOTE_RESIDUAL (fast motion, strain the guide does not predict) are
        promoted to physics with their floating one-ring for PROMOTE_FRAMES
        frames, then demoted back to the division's layer."""
        if not (self.promote and self.n_float):
            expired = (self.promoted_until > 0) & (self.promoted_until <= self.sim.frame)
        else:
            self._vertex_residual(self.n_phys, self.n_float, self.V)
            hot = self.vres.to_numpy()[:self.V] > PROMOTE_RESIDUAL
            expired = (self.promoted_until > 0) & (self.promoted_until <= self.sim.frame)
            if hot.any():
                grow = np.zeros(self.V, bool)           # the one-ring, so no specks
                src = np.repeat(np.arange(self.V), np.diff(self.offset))
                grow[self.nbr[hot[src]]] = True
                new = (hot | grow) & (self.labels == L.FLOATING)
                self.promoted_until[new] = self.sim.frame + PROMOTE_FRAMES
                self.promotions += int(new.sum())
                expired &= ~new
                if not expired.any():
                    self.set_labels(self._effective(self.base_labels), recapture=False)
                    return
        if expired.any():
            self.promoted_until[expired] = 0
            self.set_labels(self._effective(self.base_labels))     # demoted: new references

    @property
    def promoted_count(self) -> int:
        return int(np.sum(self.promoted_until > 0))

    def counts(self) -> dict:
        return L.counts(self.labels)

    # ---- calibration: full physics over the clip, cached on disk
    def calibration_frames(self) -> int:
        sim = self.sim
        if self.cfg.calibration_frames:
            return self.cfg.calibration_frames
        return sim.scene.simulation.settle_frames + int(np.ceil(sim.clip.duration / sim.frame_dt))

    def calibrate(self, progress: bool = True):
        """Fill the dynamic data from the cache, or by a full-physics run over
        the clip (then cached); leaves the simulation reset."""
        sim = self.sim
        frames = self.calibration_frames()
        key = L.calibration_key(sim.scene, sim.clip, frames, self.V, sim.substeps, sim.rest_x)
        cached = L.load_calibration(key, self.V)
        if cached is None:
            from tqdm import tqdm
            quiet = not progress or os.environ.get("KNITSIM_PROGRESS") == "0"
            was = self.active
            self.active = False
            self.dyn_G.fill(0.0), self.dyn_D.fill(0.0), self.dyn_D2.fill(0.0)
            for k in tqdm(range(frames), desc="calibrating layers (full physics)",
                          unit="frame", disable=quiet, file=sys.stderr):
                sim.step()
                self.sample(1.0 / (k + 1))
            self.active = was
            G, D, D2 = download((self.dyn_G, self.dyn_D, self.dyn_D2), rows=self.V)
            self.calibration_path = L.save_calibration(key, G, D, D2)
            sim.reset()
        else:
            dyn = (self.dyn_G, self.dyn_D, self.dyn_D2)
            upload([(f, padded(a, f.shape[0], np.float32)) for f, a in zip(dyn, cached)])
            self.calibration_path = L.cache_dir() / f"calibration-{key}.npz"

    # ---- per frame (called by KnitSim.step)
    def begin_frame(self):
        if self.self_colliding:
            self._find_pairs(self.sim.model.particle_count)
        self._predict(self.n_phys, self.n_float)

    def end_frame(self):
        if self.n_float:
            self._place_floating(self.n_phys, self.n_float)

    # the frame's kernels, for n_phys physical then n_float floating particles of
    # `order` (warm_up launches each with none)
    def _find_pairs(self, n: int):
        self.sc.build_pairs(self.sim.model.x, self.loose, n, self.sc_radius, self.rest_x,
                            self.sc_exclude)

    def _predict(self, n_phys: int, n_float: int):
        s, m, p = self.sim, self.sim.model, self.sim.proxy
        predict_guides(self.order, n_phys, n_float, m.x, p.a0, p.b0, p.a1, p.ra, p.rb,
                       p.move_r, p.move_t, p.n, GUIDE_BLEND, s.frame_dt, self.x_drift,
                       DRIFT_CARRY, self.x_start, self.x_goal, m.v, m.v_pred)

    def _place_floating(self, n_phys: int, n_float: int):
        """The near-rigid solve, then body collision and the frame's velocity."""
        s, m, p = self.sim, self.sim.model, self.sim.proxy
        solve_near_rigid(self.order, n_phys, n_float, m.adj_offset, m.adj_other, m.adj_k,
                         self.ref_len, self.x_goal, self.cfg.guide_weight,
                         self.cfg.near_rigid_iterations, m.x, self.x_tmp)
        finish_floating(self.order, n_phys, n_float, m.inv_mass, self.x_start, self.x_goal,
                        s.frame_dt, DRIFT_CARRY, p.a1, p.b1, p.ra, p.rb, p.n,
                        s.scene.simulation.collision_margin, m.x, m.v, m.v_pred, self.x_drift)

    def _vertex_residual(self, n_phys: int, n_float: int, V: int):
        m = self.sim.model
        vertex_residual(self.order, n_phys, n_float, V, m.x, m.adj_offset, m.adj_other,
                        m.adj_k, self.ref_len, self.vres)

    def warm_up(self):
        """Compile the kernels of a hybrid frame now, each called once with
        nothing to do (zero particles: no field changes). On the CPU even a
        kernel in Taichi's offline cache is compiled again by LLVM when first
        launched in a process (0.1-0.5 s each); without this the live demo
        paused about 1 s at its first hybrid frame and again at its first
        self-colliding one (5-6 s each with a cold cache)."""
        if self.sc is not None:           # the pair search: its hash tables are its own scratch
            n0 = self.sc.particle_count
            self._find_pairs(0)
            self.sc.particle_count = n0
        self._predict(0, 0)
        self._place_floating(0, 0)
        self._vertex_residual(0, 0, 0)
        self.sample(0.0, V=0)
        self.sim.warm_up_substeps()

    def after_frame(self):
        """Online dynamic data, promotions, and the periodic re-division."""
        self.sample(1.0 / max(self.cfg.window, 1))
        self.promote_failing()
        if self.sim.frame % self.cfg.redivide_every == 0:
            self.divide()

    def edge_deviation(self) -> np.ndarray:
        """|l - r| / r of every spring with both ends floating (numpy, for tests and charts)."""
        m = self.sim.model
        x = m.positions().astype(np.float64)
        n = len(x)
        off = m.adj_offset.to_numpy()[:n + 1]
        other = m.adj_other.to_numpy()[:off[-1]]
        k = m.adj_k.to_numpy()[:off[-1]]
        ref = self.ref_len.to_numpy()[:off[-1]].astype(np.float64)
        own = np.repeat(np.arange(n), np.diff(off))
        fl = np.concatenate([self.labels == L.FLOATING] * 2)
        s = (k > 0) & fl[own] & fl[other] & (ref > 0)
        length = np.linalg.norm(x[own[s]] - x[other[s]], axis=1)
        return np.abs(length - ref[s]) / ref[s]

    def residual(self) -> float:
        """Largest relative deviation of a floating edge from its reference length."""
        m = self.sim.model
        return float(edge_residual(self.order, self.n_phys, self.n_float, m.x, m.adj_offset,
                                   m.adj_other, m.adj_k, self.ref_len))
