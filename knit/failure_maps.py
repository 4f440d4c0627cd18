"""Where the hybrid's approximations fail (issue 8, parts 2 and 3), measured on
real runs of the preview garment, for the `stability` command.

near_rigid_map: the floating layer's error (99th percentile and largest
  relative deviation of its springs from their reference lengths) and the
  strain of the whole garment, against the speed of the arm raise (the clip
  time-scaled 1x to 4x), with and without the promotion of failing floating
  vertices to physics.
collision_map: penetration (share of vertices more than 1 mm inside the body,
  and the deepest) against the arm raise's speed and the substeps (the
  automatic count times 1, 2, ...), full physics, swept contact planes.
"""
from __future__ import annotations

import math
import os
from dataclasses import replace

import numpy as np

SPEEDS = (1.0, 2.0, 3.0, 4.0)
SUBSTEP_FACTORS = (1, 2)


def _fast_clip(name: str, speed: float):
    from knit.motion import load_clip
    c = load_clip(name)
    return replace(c, name=f"{name}x{speed:g}", duration=c.duration / speed,
                   times=c.times / speed)


def _frames(sim, loops: float) -> int:
    return sim.scene.simulation.settle_frames + int(math.ceil(loops * sim.clip.duration
                                                              * sim.scene.simulation.fps))


def near_rigid_map(scene, *, speeds=SPEEDS, clip="arm_raise", loops: float = 1.0,
                   progress=None) -> dict:
    from knit.sim import KnitSim
    out = {"clip": clip, "speeds": list(speeds), "ratios": list(scene.layers.ratios)}
    for promote in (False, True):
        rows = {"dev_p99": [], "dev_max": [], "garment_strain_p99": [], "promotions": []}
        for speed in speeds:
            sim = KnitSim(scene, _fast_clip(clip, speed))
            sim.layers.promote = promote
            h = sim.model.host
            p99, dmax, strain = 0.0, 0.0, 0.0
            for f in range(_frames(sim, loops)):
                sim.step()
                if f < sim.scene.simulation.settle_frames or not sim.layers.n_float:
                    continue
                d = sim.layers.edge_deviation()
                p99, dmax = max(p99, float(np.percentile(d, 99))), max(dmax, float(d.max()))
                x = sim.model.positions()
                l = np.linalg.norm(x[h.spring_ij[:, 0]] - x[h.spring_ij[:, 1]], axis=1)
                strain = max(strain, float(np.percentile(np.abs(l / h.spring_rest - 1), 99)))
            rows["dev_p99"].append(p99)
            rows["dev_max"].append(dmax)
            rows["garment_strain_p99"].append(strain)
            rows["promotions"].append(int(sim.layers.promotions))
            if progress:
                progress.update(1)
        out["with_promotion" if promote else "without_promotion"] = rows
    return out


def collision_map(scene, *, speeds=SPEEDS, factors=SUBSTEP_FACTORS, clip="arm_raise",
                  loops: float = 1.0, progress=None) -> dict:
    from knit.sim import KnitSim
    base = KnitSim(scene, clip, ratios=(1.0, 0.0, 0.0)).substeps
    out = {"clip": clip, "speeds": list(speeds), "substeps": [base * f for f in factors],
           "share_over_1mm": [], "deepest_mm": []}
    for f_sub in factors:
        share_row, deep_row = [], []
        for speed in speeds:
            sim = KnitSim(scene, _fast_clip(clip, speed), substeps=base * f_sub,
                          ratios=(1.0, 0.0, 0.0))
            share, deepest = 0.0, 0.0
            for _ in range(_frames(sim, loops)):
                sim.step()
                d, _ = sim.avatar.sdf(sim.model.positions(), sim.pose, sim.root)
                share = max(share, float(np.mean(d < -1e-3)))
                deepest = max(deepest, float(-d.min()) * 1e3)
            share_row.append(share)
            deep_row.append(deepest)
            if progress:
                progress.update(1)
        out["share_over_1mm"].append(share_row)
        out["deepest_mm"].append(deep_row)
    return out


def runs(speeds=SPEEDS, factors=SUBSTEP_FACTORS) -> int:
    """Simulations the two maps run (for a progress bar)."""
    return 2 * len(speeds) + len(speeds) * len(factors)


def plot(near: dict, coll: dict, path) -> None:
    """The two maps side by side, written atomically to path (PNG)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from knit.export import atomic_write
    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4.2), dpi=100)
    s = near["speeds"]
    for key, color, label in (("without_promotion", "C0", "no promotion"),
                              ("with_promotion", "C1", "promotion to physics")):
        a.plot(s, np.array(near[key]["dev_p99"]) * 100, "o-", color=color,
               label=f"floating edges p99, {label}")
        a.plot(s, np.array(near[key]["dev_max"]) * 100, "v--", color=color, alpha=0.6,
               label=f"floating edges max, {label}")
    a.plot(s, np.array(near["with_promotion"]["garment_strain_p99"]) * 100, "s:", color="grey",
           label="whole garment strain p99")
    a.set_xlabel(f"{near['clip']} speed (x the clip's)")
    a.set_ylabel("deviation from reference length (%)")
    a.set_title("Near-rigid floating layer: error against speed and strain")
    a.legend(fontsize=8)
    a.grid(alpha=0.3)
    for row, n in zip(coll["share_over_1mm"], coll["substeps"]):
        b.plot(coll["speeds"], np.array(row) * 100, "o-", label=f"{n} substeps/frame")
    b.axhline(0.1, color="red", lw=1, ls="--", label="limit 0.1 %")
    b.set_xlabel(f"{coll['clip']} speed (x the clip's)")
    b.set_ylabel("vertices > 1 mm inside the body (%)")
    b.set_title("Swept collision: penetration against speed and substeps")
    b.legend(fontsize=8)
    b.grid(alpha=0.3)
    fig.tight_layout()
    atomic_write(path, lambda p: fig.savefig(p))
    plt.close(fig)


def quiet() -> bool:
    return os.environ.get("KNITSIM_PROGRESS") == "0"
