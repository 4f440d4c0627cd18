"""Property-based tests (hypothesis) of the chart, scene and motion parsers
(issue 8 part 6): any input either parses or raises the parser's own error
with a one-line message, never another exception; what parses round-trips."""
import dataclasses
import math
import re
import tomllib

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from knit.chart import CABLE_WIDTH, ChartError, load_chart, parse_chart
from knit.config import _SECTIONS, Scene, SceneError, load_scene, scene_from_dict
from knit.motion import MotionError, clip_from_dict, load_clip

FAST = settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
ONE_LINE = re.compile(r"^[^\n\r]+$")
CHART_MESSAGE = re.compile(r"^(?P<file>.+):(?P<line>\d+):(?P<col>\d+): \S")


# -- charts ------------------------------------------------------------------------------

def _check_chart_error(e: ChartError, text: str, file: str):
    msg = str(e)
    assert ONE_LINE.match(msg), repr(msg)
    m = CHART_MESSAGE.match(msg)
    assert m and m["file"] == file, msg
    lines = text.split("\n")
    assert 1 <= e.line <= max(len(lines), 1)
    assert 1 <= e.col <= len(lines[e.line - 1]) + 1 if lines else e.col == 1


chart_text = st.text(alphabet=st.sampled_from(list("kptmKPTM<>#x \t\n\r\ufeff\x00\u2028\u212a-")),
                     max_size=60) | st.text(max_size=40)


@FAST
@given(chart_text)
def test_any_chart_text_parses_or_raises_a_located_chart_error(text):
    try:
        chart = parse_chart(text, "c.txt")
    except ChartError as e:
        _check_chart_error(e, text, "c.txt")
        return
    assert chart.height >= 1 and chart.width >= 1
    assert all(len(r) == chart.width for r in chart.rows)
    # only the documented alphabet makes stitches: k p t m (any case), <<<< and >>>>
    for line in text.removeprefix("\ufeff").split("\n"):
        body = line.rstrip()
        if body and not body.lstrip().startswith("#"):
            assert set(body) <= set("kptmKPTM<>"), repr(body)


@FAST
@given(st.binary(max_size=80))
def test_any_chart_file_loads_or_raises_a_chart_error(tmp_path_factory, raw):
    p = tmp_path_factory.mktemp("chart") / "c.txt"
    p.write_bytes(raw)
    try:
        load_chart(p)
    except ChartError as e:
        assert ONE_LINE.match(str(e)) and str(e).startswith(f"{p}:")


stitch_group = st.sampled_from(["k", "p", "t", "m", "<" * CABLE_WIDTH, ">" * CABLE_WIDTH])


@st.composite
def valid_charts(draw):
    """Rows of equal width, built from single stitches and whole cable groups."""
    width = draw(st.integers(1, 12))
    rows = []
    for _ in range(draw(st.integers(1, 6))):
        row = ""
        while len(row) < width:
            g = draw(stitch_group)
            row += g if len(row) + len(g) <= width else "k"
        # a cable group must not touch another of the same direction (it would read as 8 wide)
        row = re.sub(r"(<{4})(?=<)|(>{4})(?=>)", lambda m: m.group(0)[:3] + "k", row)
        rows.append(row[:width].ljust(width, "k"))
    rows = [re.sub(r"^(<{1,3}|>{1,3})(?=[^<>]|$)", lambda m: "k" * len(m.group(0)), r) for r in rows]
    rows = [_fix_cables(r) for r in rows]
    return rows


def _fix_cables(row: str) -> str:
    """Turn every run of < or > whose length is not a multiple of 4 into knits."""
    return re.sub(r"<+|>+", lambda m: m.group(0) if len(m.group(0)) % CABLE_WIDTH == 0
                  else "k" * len(m.group(0)), row)


@FAST
@given(valid_charts(), st.booleans(), st.booleans())
def test_valid_charts_round_trip(rows, comments, upper):
    text = "\n".join(("# a comment\n\n" if comments else "") + (r.upper() if upper else r)
                     for r in rows) + "\n"
    chart = parse_chart(text, "c.txt")
    assert chart.height == len(rows) and chart.width == len(rows[0])
    assert str(chart) == "\n".join(rows)                    # top-down, lower case
    assert parse_chart(str(chart)).rows == chart.rows
    # bottom-up: the last line is course 0
    assert "".join(str(chart).split("\n")[-1]) == rows[-1]


# -- scenes ------------------------------------------------------------------------------

def _check_scene_error(e: SceneError, where: str):
    msg = str(e)
    assert ONE_LINE.match(msg), repr(msg)
    assert msg.startswith(f"{where}: ")


leaf = (st.none() | st.booleans() | st.integers() | st.integers(-10**30, 10**30)
        | st.floats(allow_nan=True, allow_infinity=True) | st.text(max_size=8)
        | st.lists(st.floats(-2, 2) | st.integers(-3, 3), max_size=4)
        | st.dates() | st.datetimes() | st.times())
KNOWN_KEYS = {s: [f.name for f in dataclasses.fields(c)] for s, c in _SECTIONS.items()}
section_key = st.sampled_from(sorted(KNOWN_KEYS)) | st.text(min_size=1, max_size=6)


@st.composite
def scene_dicts(draw):
    d = {}
    for _ in range(draw(st.integers(0, 4))):
        sec = draw(section_key)
        if draw(st.integers(0, 9)) == 0:
            d[sec] = draw(leaf)
            continue
        names = KNOWN_KEYS.get(sec, ["x"])
        table = {}
        for _ in range(draw(st.integers(0, 3))):
            key = draw(st.sampled_from(names) | st.text(min_size=1, max_size=5))
            table[key] = draw(leaf | st.dictionaries(st.text(max_size=3), leaf, max_size=2))
        d[sec] = table
    for key in ("name", "motion", "pattern"):
        if draw(st.integers(0, 5)) == 0:
            d[key] = draw(leaf)
    return {k: v for k, v in d.items() if v is not None}


@FAST
@given(scene_dicts())
def test_any_scene_table_validates_or_raises_a_one_line_scene_error(d):
    try:
        scene = scene_from_dict(d, "s.toml")
    except SceneError as e:
        _check_scene_error(e, "s.toml")
        return
    assert isinstance(scene, Scene)
    _assert_round_trip(scene)


@FAST
@given(st.text(max_size=80) | st.sampled_from(["[gauge]\nwale_spacing = ", "a = [", "[[x]]\n",
                                                "[gauge]\n[gauge]\n", "name = \"\n\"", "\ufeff"]))
def test_any_scene_text_loads_or_raises_a_one_line_scene_error(tmp_path_factory, text):
    p = tmp_path_factory.mktemp("scene") / "s.toml"
    p.write_text(text, encoding="utf-8", errors="surrogatepass") if "\ud800" not in text \
        else p.write_bytes(b"\xff")
    try:
        load_scene(p)
    except SceneError as e:
        _check_scene_error(e, str(p))


@FAST
@given(st.data())
def test_accepted_scenes_round_trip_through_toml(data):
    """Perturb a few keys of the default scene; if it is accepted, writing it out
    as TOML and reading that back gives the same scene."""
    d = {}
    for sec, cls in _SECTIONS.items():
        for f in dataclasses.fields(cls):
            if data.draw(st.integers(0, 12)) == 0:
                v = getattr(cls(), f.name)
                if isinstance(v, bool):
                    nv = data.draw(st.booleans())
                elif isinstance(v, int):
                    nv = data.draw(st.integers(0, max(4 * v, 8)))
                elif isinstance(v, float):
                    nv = data.draw(st.floats(0.0, max(4 * v, 1e-3), allow_subnormal=False))
                else:
                    nv = data.draw(st.lists(st.floats(0, 1, allow_subnormal=False), min_size=3, max_size=3))
                d.setdefault(sec, {})[f.name] = nv
    try:
        scene = scene_from_dict(d, "s.toml")
    except SceneError as e:
        _check_scene_error(e, "s.toml")
        return
    for sec, table in d.items():                  # given keys taken, the rest the defaults
        for k, v in table.items():
            assert getattr(getattr(scene, sec), k) == pytest.approx(v)
    _assert_round_trip(scene)


def _assert_round_trip(scene: Scene):
    d = dataclasses.asdict(scene)
    d.pop("path")
    assert scene_from_dict(d, "s.toml") == dataclasses.replace(scene, path="s.toml")
    again = scene_from_dict(tomllib.loads(_to_toml(d)), "s.toml")
    assert again == dataclasses.replace(scene, path="s.toml")


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return repr(v) if math.isfinite(v) else ("nan" if v != v else ("inf" if v > 0 else "-inf"))
    if isinstance(v, int):
        return str(v)
    if isinstance(v, str):
        return '"' + "".join(f"\\u{ord(c):04x}" if ord(c) < 0x20 or c in '"\\\x7f' else c
                             for c in v) + '"'
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(type(v))


def _to_toml(d: dict) -> str:
    top = [f"{k} = {_toml_value(v)}" for k, v in d.items() if not isinstance(v, dict)]
    tables = [f"[{k}]\n" + "\n".join(f"{kk} = {_toml_value(vv)}" for kk, vv in v.items())
              for k, v in d.items() if isinstance(v, dict)]
    return "\n".join(top) + "\n\n" + "\n\n".join(tables) + "\n"


def test_deeply_nested_toml_is_a_scene_error_not_a_crash(tmp_path):
    p = tmp_path / "deep.toml"
    p.write_text("a = " + "[" * 5000 + "]" * 5000 + "\n")
    with pytest.raises(SceneError) as e:
        load_scene(p)
    _check_scene_error(e.value, str(p))


# -- motion clips --------------------------------------------------------------------------

BONES = ["pelvis", "spine", "upperarm_l", "shin_r", "root", "elbow"]


@st.composite
def clip_dicts(draw):
    d = {}
    if draw(st.integers(0, 9)):
        d["duration"] = draw(st.floats(allow_nan=True) | st.integers(-2, 3) | leaf)
    if draw(st.integers(0, 5)) == 0:
        d["description"] = draw(leaf)
    if draw(st.integers(0, 9)) == 0:
        d[draw(st.text(min_size=1, max_size=5))] = 1
    keys = []
    for _ in range(draw(st.integers(0, 4))):
        k = {draw(st.text(max_size=3)): 1} if draw(st.integers(0, 19)) == 0 else {}
        if draw(st.integers(0, 9)):
            k["t"] = draw(st.floats(-1, 3) | leaf)
        for _ in range(draw(st.integers(0, 3))):
            k[draw(st.sampled_from(BONES))] = draw(
                st.lists(st.floats(-200, 200) | st.integers(-90, 90), min_size=3, max_size=3) | leaf)
        keys.append(k if draw(st.integers(0, 19)) else draw(leaf))
    if keys or draw(st.booleans()):
        d["key"] = keys
    return {k: v for k, v in d.items() if v is not None}


@FAST
@given(clip_dicts(), st.floats(-10, 10))
def test_any_clip_table_validates_or_raises_a_one_line_motion_error(d, t):
    try:
        clip = clip_from_dict(d, "m.toml")
    except MotionError as e:
        assert ONE_LINE.match(str(e)) and str(e).startswith("m.toml: "), str(e)
        return
    pose = clip.pose(t)
    assert pose.shape == (15, 3) and np.all(np.isfinite(pose))
    assert np.all(np.isfinite(clip.root(t)))
    np.testing.assert_allclose(clip.pose(0.0), clip.pose(clip.duration), atol=1e-9)   # loops


def test_deeply_nested_motion_toml_is_a_motion_error(tmp_path):
    p = tmp_path / "deep.toml"
    p.write_text("duration = 1\nx = " + "[" * 5000 + "]" * 5000 + "\n")
    with pytest.raises(MotionError) as e:
        load_clip(p)
    assert ONE_LINE.match(str(e.value))


@pytest.mark.parametrize("text", ["[gauge]\nwale_spacing = 1" + "0" * 400,
                                  "[render]\nbackground = [1" + "0" * 400 + ", 0, 0]",
                                  "[simulation]\nsettle_frames = 1" + "0" * 5000])
def test_huge_integers_are_scene_errors(tmp_path, text):
    p = tmp_path / "big.toml"
    p.write_text(text + "\n")
    with pytest.raises(SceneError) as e:
        load_scene(p)
    _check_scene_error(e.value, str(p))
    assert len(str(e.value)) < 300


@pytest.mark.parametrize("d", [{"duration": 10**400, "key": [{"t": 0}]},
                               {"duration": 1, "key": [{"t": 0, "spine": [10**400, 0, 0]}]}])
def test_huge_integers_are_motion_errors(d):
    with pytest.raises(MotionError) as e:
        clip_from_dict(d, "m.toml")
    assert ONE_LINE.match(str(e.value))
