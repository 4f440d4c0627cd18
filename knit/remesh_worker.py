"""Remeshing off the frame loop, for the live window (issue 6; issue 5, part 5).

A remesh between frames stalled the window for 0.5-1.0 s on the default
sweater: the remesher (GIL-bound Python and small numpy arrays) and the
springs' build. A thread cannot take it off the loop: taichi holds the GIL
while its kernels run (measured: a pure-Python thread advanced 0.3 % as fast
during a kernel as beside an idle main thread). So a worker process does it:
started with the window, it builds its own knit.adaptive.GarmentRemesher
(numpy only: it never starts taichi) and, for each job, remeshes a snapshot of
the frame (mesh, both layers' inner positions and velocities, labels, the
remeshing level) and builds the new mesh's springs. The window's frames go
on; when the result comes back, KnitSim applies it between two frames
(`KnitSim._apply_remesh`: the snapshot's new shape plus the displacement
since, interpolated, so no particle jumps), which costs the main loop only
the refill, the layers' remap and the yarn's re-embedding.

Export and the benchmarks keep the synchronous remesh: when a result lands
depends on the machine's timing, and their frames must not.
"""
from __future__ import annotations

import multiprocessing as mp
import time


def _serve(conn, garment, params, density, scene):
    """The worker's loop: one (job, params, mesh, x, v, labels) in, one
    (job, (result, builder, CPU ms) or the exception) out; None stops it."""
    from knit.taichi_setup import quiet_stdout
    with quiet_stdout():         # taichi's banner: the spring builder's module imports taichi
        from knit.adaptive import GarmentRemesher, build_adaptive_cuboid
        import knit.cuboid  # noqa: F401
    remesher = GarmentRemesher(garment, params, density)
    conn.send(("ready", None))
    while True:
        msg = conn.recv()
        if msg is None:
            return
        job, params, mesh, x, v, labels = msg
        t0 = time.process_time()               # CPU time: what the remesh takes from the frames
        try:
            remesher.params = params
            res = remesher.remesh(mesh, x, v, labels)
            builder = build_adaptive_cuboid(remesher, garment, res.mesh, scene)
            conn.send((job, (res, builder, (time.process_time() - t0) * 1e3)))
        except Exception as e:        # reported to the window, which remeshes in line from then on
            conn.send((job, e))


class RemeshWorker:
    """One worker process for a KnitSim on an adaptive mesh."""

    def __init__(self, sim):
        ctx = mp.get_context("spawn")           # never fork a process that runs taichi
        self._conn, child = ctx.Pipe()
        self._proc = ctx.Process(target=_serve, name="knitsim-remesh", daemon=True,
                                 args=(child, sim.garment, sim.remesher.params,
                                       sim.scene.material.areal_density, sim.scene))
        self._proc.start()
        child.close()
        self.ready = False
        self.busy = None                        # the job in flight, or None
        self.dead = False                       # the process ended (an error): remesh in line

    def submit(self, job, params, mesh, x, v, labels) -> bool:
        """Send a job unless one is in flight or the worker is still starting."""
        if self.busy is not None or not self._ready():
            return False
        try:
            self._conn.send((job, params, mesh, x, v, labels))
        except (BrokenPipeError, OSError):
            self.dead = True
            return False
        self.busy = job
        return True

    def poll(self):
        """(job, result) when the job in flight has finished, else None."""
        if self.busy is None:
            return None
        got = self._recv()
        if got is not None:
            self.busy = None
        return got

    def _ready(self) -> bool:
        if not self.ready:
            got = self._recv()
            self.ready = got is not None and got[0] == "ready"
        return self.ready

    def _recv(self):
        try:
            return self._conn.recv() if self._conn.poll() else None
        except (EOFError, OSError):
            self.dead = True
            return None

    def close(self):
        try:
            self._conn.send(None)
        except (BrokenPipeError, OSError):
            pass
        self._proc.join(timeout=2.0)
        if self._proc.is_alive():
            self._proc.terminate()
