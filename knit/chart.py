"""Knitting charts: text files in `assets/patterns/`, one character a stitch.

    k  knit        p  purl        t  tuck        m  miss (float, slip)
    <<<<  a 2/2 left cable cross (the pair travelling left passes in front)
    >>>>  a 2/2 right cable cross (the pair travelling right passes in front)

Charts are read the way knitters read them: bottom-up, so the LAST stitch
line is the first course, and each line left to right is wale 0, 1, ...
Blank lines and lines starting with `#` are ignored; trailing whitespace and
a UTF-8 byte-order mark are tolerated, and stitch letters may be upper case.
The chart repeats over the whole garment: `stitch_at(course, wale)` takes
both modulo the chart's size.

Every error is a `ChartError` whose str() is `FILE:LINE:COL: what is wrong`
(1-based; LINE and COL point at the offending character of the file).
"""
from __future__ import annotations

import enum
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

from knit.stitches import Stitch

PATTERNS = Path(__file__).resolve().parent.parent / "assets" / "patterns"

_LETTERS = {"k": Stitch.KNIT, "p": Stitch.PURL, "t": Stitch.TUCK, "m": Stitch.MISS}
_CABLE_CHARS = "<>"
CABLE_WIDTH = 4


class Cross(enum.IntEnum):
    """Direction of a cable cross (the pair that passes in front travels this way)."""
    NONE = 0
    LEFT = 1      # <<<<
    RIGHT = 2     # >>>>


class Cell(NamedTuple):
    """One chart cell: the stitch, and for a cable its position 0..3 in the
    four-wide group and the cross direction."""
    stitch: Stitch
    sub: int = 0
    cross: Cross = Cross.NONE


class ChartError(ValueError):
    """A bad chart file; str() is `FILE:LINE:COL: what is wrong`."""

    def __init__(self, file: str, line: int, col: int, what: str):
        self.file, self.line, self.col, self.what = str(file), int(line), int(col), what
        super().__init__(f"{self.file}:{self.line}:{self.col}: {what}")


@dataclass(frozen=True)
class Chart:
    """A stitch chart, rows bottom-up: rows[0] is the first course.

    rows    tuple of rows, each a tuple of Cell (all the same length)
    name    the file stem (e.g. 'rib2x2'), or '' for a chart made in code
    source  where it was read from
    """
    rows: tuple
    name: str = ""
    source: str = ""

    @property
    def height(self) -> int:
        return len(self.rows)

    @property
    def width(self) -> int:
        return len(self.rows[0])

    def cell(self, course: int, wale: int) -> Cell:
        """The cell that knits `course` (0 = first course), `wale`; the chart repeats."""
        return self.rows[course % self.height][wale % self.width]

    def stitch_at(self, course: int, wale: int) -> Stitch:
        return self.cell(course, wale).stitch

    def cable_sub(self, course: int, wale: int) -> int:
        """Position 0..3 of the wale in its cable group (0 for other stitches)."""
        return self.cell(course, wale).sub

    def __str__(self) -> str:
        return "\n".join(_row_text(r) for r in reversed(self.rows))


def _row_text(row) -> str:
    out = []
    for c in row:
        if c.stitch == Stitch.CABLE:
            out.append("<" if c.cross == Cross.LEFT else ">")
        else:
            out.append({v: k for k, v in _LETTERS.items()}[c.stitch])
    return "".join(out)


def parse_chart(text: str, file: str = "<chart>", name: str = "") -> Chart:
    """Parse chart text (see the module docstring); raises ChartError."""
    if text.startswith("\ufeff"):
        text = text[1:]
    lines = text.split("\n")
    parsed = []                                  # (line number, cells), top-down
    for ln, raw in enumerate(lines, start=1):
        line = raw.rstrip()
        if not line or line.lstrip().startswith("#"):
            continue
        parsed.append((ln, _parse_row(line, file, ln)))
    if not parsed:
        raise ChartError(file, 1, 1, "empty chart: no stitch rows (only blank or # comment lines)")
    ln0, first = parsed[0]
    for ln, cells in parsed[1:]:
        if len(cells) != len(first):
            col = min(len(cells), len(first)) + 1
            raise ChartError(file, ln, col, f"row has {len(cells)} stitches but line {ln0} has "
                                            f"{len(first)}: all rows must be the same length")
    return Chart(tuple(tuple(cells) for _, cells in reversed(parsed)), name=name, source=str(file))


def _parse_row(line: str, file: str, ln: int) -> list:
    cells, i = [], 0
    while i < len(line):
        ch = line[i]
        low = ch.lower() if ch.isascii() else ch      # not the Kelvin sign U+212A -> 'k'
        if low in _LETTERS:
            cells.append(Cell(_LETTERS[low]))
            i += 1
        elif ch in _CABLE_CHARS:
            j = i
            while j < len(line) and line[j] == ch:
                j += 1
            run = j - i
            if run % CABLE_WIDTH:
                other = "<" if ch == ">" else ">"
                hint = (f" (a cross is {ch * CABLE_WIDTH}; '{other}' next to it starts another group)"
                        if j < len(line) and line[j] == other else f" (write {ch * CABLE_WIDTH})")
                raise ChartError(file, ln, i + 1, f"cable group '{ch * run}' is {run} wide, "
                                                  f"must be {CABLE_WIDTH}{hint}")
            cross = Cross.LEFT if ch == "<" else Cross.RIGHT
            cells.extend(Cell(Stitch.CABLE, s % CABLE_WIDTH, cross) for s in range(run))
            i = j
        else:
            shown = repr(ch) if ch.isprintable() else f"U+{ord(ch):04X}"
            raise ChartError(file, ln, i + 1, f"unknown stitch {shown} "
                                              f"(use k, p, t, m, <<<< or >>>>)")
    return cells


def load_chart(path: str | Path) -> Chart:
    """Read a chart file; raises ChartError (also for a missing or binary file)."""
    p = Path(path)
    where = str(path)
    try:
        raw = p.read_bytes()
    except FileNotFoundError:
        raise ChartError(where, 1, 1, "no such chart file") from None
    except IsADirectoryError:
        raise ChartError(where, 1, 1, "is a directory, not a chart file") from None
    except PermissionError:
        raise ChartError(where, 1, 1, "permission denied") from None
    except OSError as e:                     # e.g. a path through a file (not a folder)
        raise ChartError(where, 1, 1, f"cannot read ({e.strerror})") from None
    nul = raw.find(b"\x00")
    if nul >= 0:
        line, col = _position(raw, nul)
        raise ChartError(where, line, col, "not a text file (contains a NUL byte)")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as e:
        line, col = _position(raw, e.start)
        raise ChartError(where, line, col, f"not a text file (byte 0x{raw[e.start]:02x} "
                                           f"is not UTF-8)") from None
    return parse_chart(text.replace("\r\n", "\n").replace("\r", "\n"), where, name=p.stem)


def _position(raw: bytes, offset: int) -> tuple[int, int]:
    """1-based line and column (in bytes) of a byte offset."""
    line = raw.count(b"\n", 0, offset) + 1
    col = offset - (raw.rfind(b"\n", 0, offset) + 1) + 1
    return line, col


def available_patterns() -> list[str]:
    """Names of the charts shipped in assets/patterns/ (file stems), sorted."""
    return sorted(p.stem for p in PATTERNS.glob("*.txt"))


def resolve_pattern(name_or_path: str | Path) -> Path:
    """A chart file from a path, or from a name in assets/patterns/ ('rib2x2'
    or 'rib2x2.txt'). Raises ChartError naming the choices."""
    p = Path(name_or_path)
    if p.exists() or p.suffix or "/" in str(name_or_path):
        return p
    q = PATTERNS / f"{name_or_path}.txt"
    if q.exists():
        return q
    raise ChartError(str(name_or_path), 1, 1, "no such chart file or pattern name (available: "
                     + ", ".join(available_patterns()) + ")")


def pattern_chart(name_or_path: str | Path) -> Chart:
    """`load_chart(resolve_pattern(name_or_path))`."""
    return load_chart(resolve_pattern(name_or_path))


def plain_chart() -> Chart:
    """Stockinette: every stitch knit."""
    return Chart(((Cell(Stitch.KNIT),),), name="stockinette")
