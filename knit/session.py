"""A simulation with a picture: the frame loop shared by export and the window."""
from __future__ import annotations

import time

import numpy as np

from knit.config import Scene
from knit.render import Renderer
from knit.sim import KnitSim


def garment_colors(sim: KnitSim, base) -> np.ndarray:
    """Per-vertex garment colour: the yarn colour, every other course a shade
    darker so the knitted courses read at a distance. (V,3) float32. An
    adaptive mesh is coarser than a course where the knit is smooth: its
    vertices sampling the stripes would mottle the surface, so it takes the
    stripes' mean shade."""
    base = np.asarray(base, np.float32)
    if sim.mesh is not None:
        return np.tile(base * np.float32(0.93), (sim.vertex_count, 1))
    shade = np.where(sim.garment.course % 2 == 0, 1.0, 0.86).astype(np.float32)
    return base[None, :] * shade[:, None]


DEFAULT_YARN_BUDGET = 600_000     # triangles of yarn tube per frame


class Session:
    """A simulation, its yarn geometry (unless the view is `surface`) and a renderer."""

    def __init__(self, scene: Scene, clip, *, size, show_window: bool, substeps=None,
                 view: str = "both", chart=None, yarn_budget: int = DEFAULT_YARN_BUDGET,
                 remesh: bool = False, sim: KnitSim | None = None):
        """`sim`: draw this simulation (built elsewhere, e.g. by a benchmark)
        instead of building one from scene, clip, substeps and remesh."""
        self.sim = sim if sim is not None else KnitSim(scene, clip, substeps=substeps,
                                                       remesh=remesh)
        self.scene, self.yarn_budget = scene, yarn_budget
        self.vertex_capacity = self.sim.model.capacity_particles // 2   # the garment's slots
        # `mesh`: the simulation mesh's edges, drawn by knit.demo_ui.ViewPainter
        self.paint_view, self._painter = (view, None) if view == "mesh" else (None, None)
        view = "surface" if view == "mesh" else view
        body_V, body_F = self.sim.avatar.rest_mesh()
        g = self.sim.garment
        self.yarn = None
        self.chart_name = chart.name if chart is not None else scene.pattern
        if view not in ("surface", "layers"):
            self.yarn = self._yarn(chart)
        from knit.render import hidden_body_faces
        self.renderer = Renderer(scene.render, body_F, len(body_V), g.faces, self.vertex_capacity,
                                 garment_colors(self.sim, scene.render.garment_color),
                                 size=size, show_window=show_window,
                                 title=f"knitsim - {scene.name}", view=view, yarn=self.yarn,
                                 face_capacity=self.sim.face_capacity,
                                 hidden_body=hidden_body_faces(body_V, body_F, g))
        self.renderer.bind_body(self.sim.avatar)     # skinned on the device, back faces culled
        self.sim.remesh_hooks.append(self._remeshed)
        if self.sim.mesh is not None:       # remeshed at start-up: the yarn from the lattice at rest
            self._remeshed(self.sim, self.sim.lattice_rest_x)
        self._render_ms = 0.0
        self._rendered = 0
        self._layers_drawn = None      # the layers' version the layers view's colours show
        self.budget = None             # knit.budget.FrameBudget under --budget-ms
        self.budget_note = ""          # why the budget stopped, for the panel

    def _yarn(self, chart=None):
        """YarnGeometry for a chart (default: the scene's), with the body and
        surface slots reserved at the front of its buffers."""
        from knit.chart import pattern_chart
        from knit.yarn import YarnGeometry
        body_V, body_F = self.sim.avatar.rest_mesh()
        g = self.sim.garment
        chart = chart if chart is not None else pattern_chart(self.scene.pattern)
        return YarnGeometry(g, chart, self.scene.gauge, budget_triangles=self.yarn_budget,
                            base_color=self.scene.render.garment_color,
                            vertex_offset=len(body_V) + self.vertex_capacity,
                            index_offset=3 * (len(body_F) + self.sim.face_capacity))

    def attach_yarn(self, pattern: str | None = None):
        """Knit the garment from another chart (a name in assets/patterns/; default
        the scene's), or build the yarn a surface-only session lacks: the
        renderer moves to the new geometry's buffers, its body and surface
        slots refilled. Taichi never frees fields, so each switch keeps the old
        buffers allocated: a user action, not a per-frame one."""
        from knit.chart import pattern_chart
        chart = pattern_chart(pattern) if pattern else None
        yarn = self._yarn(chart)
        self.renderer.attach_yarn(yarn)
        self.yarn = yarn
        self.chart_name = pattern or self.scene.pattern
        self._reembed(yarn)

    def _reembed(self, yarn):
        """A yarn built on the lattice, the sim on an adaptive mesh: embed it
        there from the lattice at rest (the chart's points, knit.loops)."""
        if self.sim.mesh is not None:
            yarn.remesh(self.sim.remesher, self.sim.mesh, self.sim.rest_x, self.sim.lattice_rest_x)

    def _remeshed(self, sim, x_old):
        """The sim remeshed (knit.sim.KnitSim.remesh_now): the yarn re-embedded
        where it was in x_old, the renderer on the new faces."""
        if self.yarn is not None:
            self.yarn.remesh(sim.remesher, sim.mesh, sim.model.positions(), x_old)
        self.renderer.set_mesh(sim.faces, sim.vertex_count,
                               garment_colors(sim, self.scene.render.garment_color))
        self._layers_drawn = None

    def advance(self):
        t0 = time.perf_counter()
        self.sim.step()
        if self.budget is not None:           # the controller sees the whole step
            self.budget.after_step((time.perf_counter() - t0) * 1e3)

    def start_budget(self, front, budget_ms: float, log=print):
        """--budget-ms: the frame-budget controller picks the layer proportions
        and remeshing level from `front` (knit.budget) now and adapts them in
        `advance`. A simulation still on the loop lattice at rest moves onto
        the adaptive mesh first where the front's pick for the budget is a
        remeshed run (knit.budget.wants_adaptive_mesh); the mesh is chosen
        once, here."""
        from knit.budget import FrameBudget, wants_adaptive_mesh
        if self.sim.frame == 0 and wants_adaptive_mesh(front, self.sim, budget_ms):
            try:
                self.sim.start_remesh()
            except ValueError as e:            # beyond the lattice's fields: stay on it
                log(f"budget {budget_ms:g} ms/frame: the front's pick is remeshed, but {e}; "
                    f"staying on the loop lattice")
            else:
                log(f"budget {budget_ms:g} ms/frame: the front's pick is remeshed; "
                    f"simulating on the adaptive mesh")
                self._remeshed(self.sim, self.sim.lattice_rest_x)
        self.budget = FrameBudget(self.sim, front, budget_ms, log=log)

    def stop_budget(self, why: str):
        """The user set the proportions by hand: the controller lets go."""
        if self.budget is not None:
            self.budget, self.budget_note = None, f"budget off: {why}"

    def budget_lines(self) -> list:
        """The panel's readout of the controller (none without --budget-ms)."""
        if self.budget is not None:
            return self.budget.panel_lines()
        return [self.budget_note] if self.budget_note else []

    def _layer_colors(self):
        """The layers view: recolour the garment when the layers were re-divided."""
        from knit.render import LAYER_COLORS
        h = self.sim.layers
        if self.renderer.view == "layers" and self._layers_drawn != h.version:
            self.renderer.set_garment_colors(LAYER_COLORS[h.labels])
            self._layers_drawn = h.version

    def draw(self):
        t0 = time.perf_counter()
        self._layer_colors()
        cam = self.renderer.camera.curr_position
        cam = (float(cam[0]), float(cam[1]), float(cam[2]))
        if self.paint_view is not None:
            from knit.demo_ui import ViewPainter
            self._painter = self._painter or ViewPainter(self)
            self._painter.draw(self.paint_view, cam)
        else:
            self.renderer.update_posed(self.sim.pose, self.sim.root, self.sim.model.x,
                                       camera_pos=cam)
            self.renderer.draw()
        self._render_ms += (time.perf_counter() - t0) * 1e3
        self._rendered += 1

    def render_frame(self) -> np.ndarray:
        """Draw the current state headless and return it as (H,W,3) uint8."""
        self.draw()
        t0 = time.perf_counter()
        img = self.renderer.capture()
        self._render_ms += (time.perf_counter() - t0) * 1e3
        return img

    def render_ms(self) -> float:
        return self._render_ms / max(self._rendered, 1)

    def run_window(self, max_frames=None, screenshot=None, log_json=None, view=None):
        """The live window (knit/demo_ui.py: posing, orbit, panel, keys, log).
        With `screenshot`, the last frame drawn is saved there as PNG; with
        `log_json`, the per-frame record is written there on exit."""
        from knit.demo_ui import LiveDemo
        self.sim.warm_up()                    # no compile pause in the first frames
        if self.sim.mesh is not None and self.sim.remesh_worker is None:
            from knit.remesh_worker import RemeshWorker
            self.sim.remesh_worker = RemeshWorker(self.sim)   # remeshes off the frame loop
        demo = LiveDemo(self, view=view or self.paint_view or self.renderer.view, log_json=log_json,
                        screenshot=screenshot)
        try:
            demo.run(max_frames)
        finally:
            if self.sim.remesh_worker is not None:
                self.sim.remesh_worker.close()
                self.sim.remesh_worker = None
        return demo

    def close(self):
        self.renderer.close()
