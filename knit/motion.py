"""Motion clips: keyframed joint angles read from TOML, played as smooth loops.

A clip file (``assets/motions/NAME.toml``)::

    duration = 1.2              # s, length of one loop, > 0
    description = "..."         # optional, free text

    [[key]]                     # one table per keyframe
    t = 0.0                     # s, 0 <= t < duration, strictly increasing
    thigh_l = [-15, 0, 0]       # degrees, intrinsic XYZ Euler relative to rest
    upperarm_r = [-12, 0, 0]    # bone names: lowercase of knit.avatar.Bone
    root = [0, -0.01, 0]        # optional, m, offset of the pelvis joint

A bone missing from a key is at rest (0, 0, 0) there; a missing root is zero.
The clip loops: between keys, and from the last key round to the first, each
angle follows a periodic Catmull-Rom spline (cubic Hermite with tangents from
the neighbouring keys), so pose(t) is C1 and pose(0) == pose(duration). Poses
are clamped to the joint limits after interpolation.

A bad file raises MotionError with a one-line message ``FILE: KEY: what is wrong``.
"""
from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from knit.avatar import BONE_COUNT, Bone, clamp_pose

MOTIONS = Path(__file__).resolve().parent.parent / "assets" / "motions"
_BONES = {b.name.lower(): int(b) for b in Bone}
_TOP_KEYS = {"duration", "description", "key"}


class MotionError(ValueError):
    """A bad motion file; str() is the one-line message for the user."""


def available_clips() -> list[str]:
    """Names of the clips in assets/motions/, sorted."""
    return sorted(p.stem for p in MOTIONS.glob("*.toml"))


@dataclass
class Clip:
    """A looping motion. times (K,) s; poses (K, 15, 3) rad; roots (K, 3) m."""
    name: str
    duration: float
    times: np.ndarray
    poses: np.ndarray
    roots: np.ndarray

    def pose(self, t: float) -> np.ndarray:
        """(15, 3) rad joint angles at time t (s), looping, clamped to limits."""
        return clamp_pose(self._spline(self.poses, t))

    def root(self, t: float) -> np.ndarray:
        """(3,) m pelvis offset at time t (s), looping."""
        return self._spline(self.roots, t)

    def _spline(self, values: np.ndarray, t: float) -> np.ndarray:
        """Periodic Catmull-Rom through (times, values) at t mod duration."""
        n, T = len(self.times), self.duration
        if n == 1:
            return values[0].copy()
        t = float(t) % T
        # Segment i runs from key i to key i+1 (the last one wraps round to key 0).
        i = (np.searchsorted(self.times, t, side="right") - 1) % n
        t0, t1 = self.times[i], self.times[(i + 1) % n]
        if t < self.times[0]:
            t0 -= T
        elif i == n - 1:
            t1 += T
        tan0, tan1 = self._tangent(values, i), self._tangent(values, (i + 1) % n)
        h = t1 - t0
        s = (t - t0) / h
        h00, h10 = 2 * s**3 - 3 * s**2 + 1, s**3 - 2 * s**2 + s
        h01, h11 = -2 * s**3 + 3 * s**2, s**3 - s**2
        return (h00 * values[i] + h10 * h * tan0 + h01 * values[(i + 1) % n] + h11 * h * tan1)

    def _tangent(self, values: np.ndarray, i: int) -> np.ndarray:
        """Catmull-Rom tangent at key i: the slope between its neighbours."""
        n, T = len(self.times), self.duration
        t_prev = self.times[i - 1] - (T if i == 0 else 0.0)
        t_next = self.times[(i + 1) % n] + (T if i == n - 1 else 0.0)
        return (values[(i + 1) % n] - values[i - 1]) / (t_next - t_prev)


def _finite(x) -> bool:
    """x is a finite number; an integer too large for a float is not."""
    try:
        return math.isfinite(x)
    except OverflowError:
        return False


def _vector3(where: str, key: str, value) -> list[float]:
    ok = (isinstance(value, list) and len(value) == 3
          and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in value))
    if not ok or not all(_finite(x) for x in value):
        raise MotionError(f"{where}: {key}: expected a list of 3 finite numbers, got {value!r}")
    return [float(x) for x in value]


def _number(where: str, key: str, value) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not _finite(value):
        raise MotionError(f"{where}: {key}: expected a number, got {value!r}")
    return float(value)


def _parse_key(where: str, i: int, table, duration: float):
    """One [[key]] table -> (t, (15, 3) rad, (3,) m)."""
    if not isinstance(table, dict):
        raise MotionError(f"{where}: key[{i}]: expected a table [[key]]")
    if "t" not in table:
        raise MotionError(f"{where}: key[{i}].t: missing")
    t = _number(where, f"key[{i}].t", table["t"])
    if not 0.0 <= t < duration:
        raise MotionError(f"{where}: key[{i}].t: must be in [0, duration = {duration}), got {t}")
    pose, root = np.zeros((BONE_COUNT, 3)), np.zeros(3)
    for name, value in table.items():
        if name == "t":
            continue
        if name == "root":
            root[:] = _vector3(where, f"key[{i}].root", value)
        elif name in _BONES:
            pose[_BONES[name]] = np.deg2rad(_vector3(where, f"key[{i}].{name}", value))
        else:
            name = name if name.isprintable() else repr(name)
            raise MotionError(f"{where}: key[{i}].{name}: unknown bone "
                              f"(known: {', '.join(_BONES)}, root)")
    return t, pose, root


def clip_from_dict(data: dict, where: str = "<clip>", name: str = "clip") -> Clip:
    """Validate a parsed TOML table into a Clip; raises MotionError."""
    for key in data:
        if key not in _TOP_KEYS:
            raise MotionError(f"{where}: {key!r}: unknown key" if not key.isprintable()
                              else f"{where}: {key}: unknown key")
    if "duration" not in data:
        raise MotionError(f"{where}: duration: missing")
    duration = _number(where, "duration", data["duration"])
    if duration <= 0:
        raise MotionError(f"{where}: duration: must be > 0, got {duration}")
    if "description" in data and not isinstance(data["description"], str):
        raise MotionError(f"{where}: description: expected a string")
    keys = data.get("key", [])
    if not isinstance(keys, list) or not keys:
        raise MotionError(f"{where}: key: no keyframes (add [[key]] tables)")
    parsed = [_parse_key(where, i, table, duration) for i, table in enumerate(keys)]
    for i in range(1, len(parsed)):
        if parsed[i][0] <= parsed[i - 1][0]:
            raise MotionError(f"{where}: key[{i}].t: must be greater than key[{i - 1}].t "
                              f"= {parsed[i - 1][0]}, got {parsed[i][0]}")
    return Clip(name, duration, np.array([p[0] for p in parsed]),
                np.array([p[1] for p in parsed]), np.array([p[2] for p in parsed]))


def load_clip(name_or_path: str | Path) -> Clip:
    """A clip by bare name (assets/motions/NAME.toml) or by path; MotionError if bad."""
    text = str(name_or_path)
    bare = isinstance(name_or_path, str) and "/" not in text and not text.endswith(".toml")
    path = MOTIONS / f"{text}.toml" if bare else Path(name_or_path)
    where = path.name if bare else text
    try:
        raw = path.read_bytes()
    except (FileNotFoundError, IsADirectoryError):
        hint = f" (available: {', '.join(available_clips())})" if bare else ""
        raise MotionError(f"{where}: no such motion file{hint}") from None
    except PermissionError:
        raise MotionError(f"{where}: permission denied") from None
    except OSError as e:                     # e.g. a path through a file (not a folder)
        raise MotionError(f"{where}: cannot read ({e.strerror})") from None
    try:
        data = tomllib.loads(raw.decode("utf-8"))
    except UnicodeDecodeError:
        raise MotionError(f"{where}: not a UTF-8 text file") from None
    except RecursionError:
        raise MotionError(f"{where}: TOML syntax: nested too deeply") from None
    except ValueError as e:                  # TOMLDecodeError, or an integer of > 4300 digits
        raise MotionError(f"{where}: TOML syntax: {e}") from None
    return clip_from_dict(data, where, path.stem)
