"""Scene files: TOML read into keyword-only dataclasses (SI units throughout).

A scene may give only some keys; the rest take the defaults below. An unknown
key, a wrong type or an impossible value raises `SceneError`, whose message
names the file and the dotted key, e.g.
``sweater.toml: gauge.wale_spacing: must be > 0, got -0.01``.
"""
from __future__ import annotations

import dataclasses
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

ASSETS = Path(__file__).resolve().parent.parent / "assets"
DEFAULT_SCENE = ASSETS / "scenes" / "sweater.toml"


class SceneError(ValueError):
    """A bad scene file; str() is the one-line message for the user."""


@dataclass(kw_only=True)
class Mannequin:
    """Body measurements. Lengths and girths in m."""
    height: float = 1.75            # m, floor to crown
    neck_girth: float = 0.38        # m, around the neck base
    bust_girth: float = 0.96        # m, around the fullest part of the chest
    waist_girth: float = 0.80       # m, natural waist
    hip_girth: float = 1.00         # m, fullest part of the hips
    shoulder_width: float = 0.40    # m, between the shoulder joints
    arm_length: float = 0.58        # m, shoulder joint to wrist
    upper_arm_girth: float = 0.30   # m, just below the armpit
    elbow_girth: float = 0.26       # m
    wrist_girth: float = 0.17       # m


@dataclass(kw_only=True)
class Gauge:
    """Knit gauge. Munden's relaxed plain knit gives course/wale about 0.76.

    Default: bulky (Craft Yarn Council weight 5), 13.5 stitches per 10 cm.
    """
    wale_spacing: float = 0.0074    # m, w: distance between wales (stitch width)
    course_spacing: float = 0.0056  # m, c = h1 + h2: distance between courses
    thickness: float = 0.0040       # m, t: loop thickness, between the two layers
    yarn_diameter: float = 0.0020   # m, d


@dataclass(kw_only=True)
class Ease:
    """Ease allowance per characteristic ring: garment girth minus body girth, m.

    Wearing ease plus design ease. Craft Yarn Council sweater bust ease:
    2.5-5 cm close fitting, 5-10 cm standard, 10-15 cm loose, > 15 cm oversized.
    """
    neck: float = 0.06
    bust: float = 0.08
    waist: float = 0.18
    hip: float = 0.08
    upper_arm: float = 0.06
    elbow: float = 0.06
    wrist: float = 0.04


@dataclass(kw_only=True)
class Material:
    """Cuboid particle system material. Stiffness in N/m per spring, as a
    spring of rest length equal to its lattice spacing sees it."""
    stretch_course: float = 40.0    # N/m, stretch springs along a course (rest w)
    stretch_wale: float = 50.0      # N/m, stretch springs along a wale (rest c)
    shear: float = 8.0              # N/m, cell diagonals on each layer
    volumetric: float = 20.0        # N/m, between the layers (straight and diagonal)
    bending: float = 1.5            # N/m, skip-one springs on each layer
    damping: float = 0.0003         # N s/m, dashpot along every spring
    air_damping: float = 0.5        # 1/s, velocity decay rate
    friction: float = 0.4           # Coulomb coefficient against the body
    areal_density: float = 0.45     # kg/m^2, fabric mass per area (bulky knit)


@dataclass(kw_only=True)
class Simulation:
    """Time stepping."""
    fps: float = 30.0               # frames per simulated second
    substeps: int = 0               # per frame; 0 = automatic from the stability bound
    safety: float = 0.9             # fraction of the stability bound dt may use
    gravity: float = 9.81           # m/s^2
    collision_margin: float = 0.001  # m, inner layer kept this far outside the body
    settle_frames: int = 20         # frames the garment settles in the first pose


@dataclass(kw_only=True)
class Layers:
    """The hybrid model's layers (paper section 2.3, DESIGN.md parts 5, 6 and 8)."""
    ratios: list = field(default_factory=lambda: [0.35, 0.30, 0.35])  # tight, floating, loose
                                    # shares of the vertices; sum 1; [1, 0, 0] = full physics
    weight: float = 0.5             # a in sigma = a G/G_max + (1 - a) D/D_max
    redivide_every: int = 30        # frames K between re-divisions
    hysteresis: float = 0.02        # share of the vertex ranks a label must move past its
                                    # boundary before it changes (no flicker)
    window: int = 60                # frames, sliding window of the online dynamic data
    min_island: int = 16            # vertices; smaller patches of one layer are absorbed
    near_rigid_iterations: int = 12  # Jacobi sweeps of the floating solve per frame
    guide_weight: float = 0.3       # pull toward the body-driven guide, relative to the
                                    # vertex's summed edge stiffness
    self_collision: bool = True     # particle repulsion within the loose layer
    self_collision_stiffness: float = 5.0  # N/m, penalty per pair
    calibration_frames: int = 0     # full-physics frames gathered; 0 = settle + one clip


DEFAULT_MAX_EDGE = 0.03            # m, remesh.max_edge = 0's coarsest edge (if over one loop)


def remesh_max_edge(scene) -> float:
    """m, the coarsest edge remeshing may make: the scene's remesh.max_edge, or
    (0, the default) DEFAULT_MAX_EDGE but never under one loop (a cell's
    diagonal): a coarse gauge needs no [remesh] section of its own."""
    g = scene.gauge
    return scene.remesh.max_edge or max(DEFAULT_MAX_EDGE, math.hypot(g.wale_spacing, g.course_spacing))


@dataclass(kw_only=True)
class Remesh:
    """Adaptive remeshing (DESIGN.md part 7, paper Fig. 6; knit.adaptive).
    The finest edge is always one loop (a cell's diagonal, from the gauge)."""
    enabled: bool = False           # remesh the simulation mesh (--remesh turns it on)
    every: int = 30                 # frames K between remeshes
    max_edge: float = 0.0           # m, the coarsest edge (at least one loop); 0: automatic,
                                    # DEFAULT_MAX_EDGE or one loop, whichever is longer
    refine_angle: float = 0.3       # rad, the normal turn one edge may span (curvature)
    velocity_weight: float = 5.0    # s, 1 / the velocity difference per metre one edge may span
                                    # (10 refined the walking sweater to 33 % of the lattice)
    loose_scale: float = 1.5        # tension multiplier on the loose layer (>= 1 refines)
    floating_scale: float = 0.5     # tension multiplier on the floating layer (<= 1 coarsens)
    max_aspect: float = 2.5         # longest / shortest edge the field may ask for
    min_angle: float = 12.0         # degrees, no collapse makes a smaller angle
    max_share: float = 0.15         # share of the frame time remeshing may take on average
    coarseness: float = 1.0         # >= 1: the edges the motion asks for this many times
                                    # longer (the finest: this many loops; the curvature
                                    # term kept); the frame-budget controller switches it


@dataclass(kw_only=True)
class Render:
    """Picture."""
    width: int = 960                # px
    height: int = 540               # px
    camera_position: list = field(default_factory=lambda: [0.0, 1.2, 2.0])   # m
    camera_lookat: list = field(default_factory=lambda: [0.0, 1.12, 0.0])    # m
    fov: float = 40.0               # degrees, vertical
    background: list = field(default_factory=lambda: [0.93, 0.93, 0.95])
    garment_color: list = field(default_factory=lambda: [0.70, 0.18, 0.22])
    body_color: list = field(default_factory=lambda: [0.86, 0.78, 0.70])


@dataclass(kw_only=True)
class Scene:
    """A whole scene file."""
    name: str = "sweater"
    motion: str = "walk"            # clip name in assets/motions/
    pattern: str = "stockinette"    # stitch chart: name in assets/patterns/ or a file
    mannequin: Mannequin = field(default_factory=Mannequin)
    gauge: Gauge = field(default_factory=Gauge)
    ease: Ease = field(default_factory=Ease)
    material: Material = field(default_factory=Material)
    simulation: Simulation = field(default_factory=Simulation)
    layers: Layers = field(default_factory=Layers)
    remesh: Remesh = field(default_factory=Remesh)
    render: Render = field(default_factory=Render)
    path: str = ""                  # where it was read from (not a TOML key)


_SECTIONS = {"mannequin": Mannequin, "gauge": Gauge, "ease": Ease,
             "material": Material, "simulation": Simulation, "layers": Layers, "remesh": Remesh,
             "render": Render}

# Keys that may be zero; every other number must be > 0.
_MAY_BE_ZERO = {"ease.neck", "ease.bust", "ease.waist", "ease.hip", "ease.upper_arm",
                "ease.elbow", "ease.wrist", "material.shear", "material.bending",
                "material.damping", "material.air_damping", "material.friction",
                "simulation.substeps", "simulation.gravity", "simulation.collision_margin",
                "simulation.settle_frames", "render.fov", "layers.weight",
                "layers.hysteresis", "layers.min_island", "layers.near_rigid_iterations",
                "layers.self_collision_stiffness", "layers.calibration_frames",
                "remesh.velocity_weight", "remesh.max_edge"}
_VECTORS = {"render.camera_position", "render.camera_lookat", "render.background",
            "render.garment_color", "render.body_color", "layers.ratios"}


def _as_float(x) -> float:
    """float(x), an integer too large for a float counting as inf (not finite)."""
    try:
        return float(x)
    except OverflowError:
        return math.inf


def _shown(value) -> str:
    """repr(value), shortened: a TOML integer may have thousands of digits."""
    try:
        text = repr(value)
    except ValueError:                       # int beyond sys.get_int_max_str_digits()
        return "a huge integer"
    return text if len(text) <= 60 else text[:57] + "..."


def _key(k: str) -> str:
    """A TOML key as the message shows it: quoted where it is not plain text
    (a quoted key may hold a newline)."""
    return k if k.isprintable() and k.strip() == k and k else repr(k)


def _check_value(where: str, key: str, default, value):
    """Type and range check of one leaf value; returns it converted."""
    if key in _VECTORS:
        if (not isinstance(value, list) or len(value) != 3
                or not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in value)):
            raise SceneError(f"{where}: {key}: expected a list of 3 numbers, got {value!r}")
        if not all(math.isfinite(_as_float(x)) for x in value):
            raise SceneError(f"{where}: {key}: must be finite, got {_shown(value)}")
        value = [float(x) for x in value]
        if key.endswith("color") or key.endswith("background"):
            if not all(0.0 <= x <= 1.0 for x in value):
                raise SceneError(f"{where}: {key}: colour components must be in [0, 1]")
        return value
    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise SceneError(f"{where}: {key}: expected true or false, got {value!r}")
        return value
    if isinstance(default, str):
        if not isinstance(value, str) or not value or not value.isprintable():
            raise SceneError(f"{where}: {key}: expected a non-empty one-line string, "
                             f"got {_shown(value)}")
        return value
    if isinstance(default, bool) or isinstance(value, bool):
        raise SceneError(f"{where}: {key}: expected a number, got {value!r}")
    if isinstance(default, int):
        if not isinstance(value, int):
            raise SceneError(f"{where}: {key}: expected an integer, got {value!r}")
    elif not isinstance(value, (int, float)):
        raise SceneError(f"{where}: {key}: expected a number, got {value!r}")
    if not math.isfinite(_as_float(value)):
        raise SceneError(f"{where}: {key}: must be finite, got {_shown(value)}")
    if key in _MAY_BE_ZERO:
        if value < 0:
            raise SceneError(f"{where}: {key}: must be >= 0, got {value!r}")
    elif value <= 0:
        raise SceneError(f"{where}: {key}: must be > 0, got {value!r}")
    if key == "remesh.coarseness" and value < 1:
        raise SceneError(f"{where}: {key}: must be >= 1 (1: edges down to one loop), got {value!r}")
    return type(default)(value)


def ratios_problem(ratios) -> str:
    """'' if (tight, floating, loose) are three non-negative shares summing to 1
    (within 1e-6), else what is wrong."""
    if len(ratios) != 3:
        return f"expected three numbers tight,floating,loose, got {len(ratios)}"
    if not all(math.isfinite(r) for r in ratios):
        return "must be finite"
    if min(ratios) < 0:
        return f"must be non-negative, got {','.join(f'{r:g}' for r in ratios)}"
    if abs(sum(ratios) - 1.0) > 1e-6:
        return f"must sum to 1, got {sum(ratios):.6g}"
    return ""


def _check_relations(where: str, s: Scene) -> None:
    """Cross-key constraints a single value cannot show."""
    if s.simulation.safety > 1.0:
        raise SceneError(f"{where}: simulation.safety: must be <= 1, got {s.simulation.safety}")
    if s.material.friction > 2.0:
        raise SceneError(f"{where}: material.friction: must be <= 2, got {s.material.friction}")
    if s.gauge.yarn_diameter > min(s.gauge.wale_spacing, s.gauge.course_spacing):
        raise SceneError(f"{where}: gauge.yarn_diameter: larger than the loop spacing")
    if not (0.5 <= s.mannequin.height <= 2.5):
        raise SceneError(f"{where}: mannequin.height: must be between 0.5 and 2.5 m")
    m = s.mannequin
    if not (m.wrist_girth < m.elbow_girth <= m.upper_arm_girth < m.bust_girth):
        raise SceneError(f"{where}: mannequin: girths must satisfy wrist < elbow <= upper_arm < bust")
    if m.neck_girth >= m.bust_girth or m.waist_girth > 1.5 * m.bust_girth:
        raise SceneError(f"{where}: mannequin: neck and waist girths out of proportion to the bust")
    if not (60 <= s.render.width <= 7680 and 60 <= s.render.height <= 4320):
        raise SceneError(f"{where}: render: width and height must be 60-7680 by 60-4320 px")
    if s.render.width % 2 or s.render.height % 2:
        raise SceneError(f"{where}: render: width and height must be even (H.264 video)")
    problem = ratios_problem(s.layers.ratios)
    if problem:
        raise SceneError(f"{where}: layers.ratios: {problem}")
    if s.layers.weight > 1.0:
        raise SceneError(f"{where}: layers.weight: must be <= 1, got {s.layers.weight}")
    if s.layers.hysteresis >= 0.5:
        raise SceneError(f"{where}: layers.hysteresis: must be < 0.5, got {s.layers.hysteresis}")
    r, g = s.remesh, s.gauge
    loop = math.hypot(g.wale_spacing, g.course_spacing)
    if r.max_edge and r.max_edge < loop:
        raise SceneError(f"{where}: remesh.max_edge: must be at least one loop "
                         f"({loop:.4g} m, a cell's diagonal), got {r.max_edge}")
    if r.refine_angle > math.pi / 2:
        raise SceneError(f"{where}: remesh.refine_angle: must be <= pi/2 rad, got {r.refine_angle}")
    if r.loose_scale < 1.0:
        raise SceneError(f"{where}: remesh.loose_scale: must be >= 1, got {r.loose_scale}")
    if r.floating_scale > 1.0:
        raise SceneError(f"{where}: remesh.floating_scale: must be <= 1, got {r.floating_scale}")
    if r.max_aspect < 1.0:
        raise SceneError(f"{where}: remesh.max_aspect: must be >= 1, got {r.max_aspect}")
    if r.min_angle > 30.0:
        raise SceneError(f"{where}: remesh.min_angle: must be <= 30 degrees, got {r.min_angle}")
    if r.max_share > 1.0:
        raise SceneError(f"{where}: remesh.max_share: must be <= 1, got {r.max_share}")
    if not (5.0 <= s.render.fov <= 120.0):
        raise SceneError(f"{where}: render.fov: must be between 5 and 120 degrees")


def scene_from_dict(data: dict, where: str = "<scene>") -> Scene:
    """Validate a parsed TOML table into a Scene; raises SceneError."""
    kwargs = {}
    for key, value in data.items():
        if key in _SECTIONS:
            if not isinstance(value, dict):
                raise SceneError(f"{where}: {key}: expected a table [{key}]")
            cls = _SECTIONS[key]
            defaults = cls()
            names = {f.name for f in dataclasses.fields(cls)}
            sub = {}
            for k, v in value.items():
                if k not in names:
                    raise SceneError(f"{where}: {key}.{_key(k)}: unknown key")
                sub[k] = _check_value(where, f"{key}.{k}", getattr(defaults, k), v)
            kwargs[key] = cls(**sub)
        elif key in ("name", "motion", "pattern"):
            kwargs[key] = _check_value(where, key, "", value)
        else:
            raise SceneError(f"{where}: {_key(key)}: unknown key")
    scene = Scene(**kwargs, path=where)
    _check_relations(where, scene)
    return scene


def load_scene(path: str | Path | None = None) -> Scene:
    """Read a scene TOML file; raises SceneError with a one-line message."""
    p = Path(path) if path is not None else DEFAULT_SCENE
    where = str(path) if path is not None else str(DEFAULT_SCENE.name)
    try:
        raw = p.read_bytes()
    except FileNotFoundError:
        raise SceneError(f"{where}: no such file") from None
    except IsADirectoryError:
        raise SceneError(f"{where}: is a directory, not a scene file") from None
    except PermissionError:
        raise SceneError(f"{where}: permission denied") from None
    except OSError as e:                     # e.g. a path through a file (not a folder)
        raise SceneError(f"{where}: cannot read ({e.strerror})") from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError:
        raise SceneError(f"{where}: not a UTF-8 text file") from None
    try:
        data = tomllib.loads(text)
    except RecursionError:
        raise SceneError(f"{where}: TOML syntax: nested too deeply") from None
    except ValueError as e:                  # TOMLDecodeError, or an integer of > 4300 digits
        raise SceneError(f"{where}: TOML syntax: {e}") from None
    return scene_from_dict(data, where)
