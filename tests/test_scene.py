"""Scene files: defaults, partial scenes, and every class of bad input."""
import pytest

from knit.config import DEFAULT_SCENE, Gauge, Scene, SceneError, load_scene, scene_from_dict


def test_default_scene_file_equals_dataclass_defaults():
    s = load_scene(DEFAULT_SCENE)
    d = Scene()
    assert s.gauge == d.gauge and s.ease == d.ease and s.mannequin == d.mannequin


def test_default_gauge_follows_munden():
    # Munden's relaxed plain knit: courses/m * l ~ 5.0, wales/m * l ~ 3.8 -> c/w ~ 0.76
    g = Gauge()
    assert abs(g.course_spacing / g.wale_spacing - 0.76) < 0.02
    # Craft Yarn Council bulky (weight 5): 12-15 stitches per 10 cm
    assert 12 <= 0.10 / g.wale_spacing <= 15


def test_partial_scene_takes_defaults():
    s = scene_from_dict({"gauge": {"wale_spacing": 0.008}})
    assert s.gauge.wale_spacing == 0.008
    assert s.gauge.course_spacing == Gauge().course_spacing
    assert s.material == Scene().material


@pytest.mark.parametrize("data, key", [
    ({"gauge": {"wale_spacing": -0.01}}, "gauge.wale_spacing"),
    ({"gauge": {"course_spacing": 0}}, "gauge.course_spacing"),
    ({"material": {"areal_density": 0.0}}, "material.areal_density"),
    ({"gauge": {"wale_spacingg": 0.01}}, "gauge.wale_spacingg"),
    ({"gauge": {"wale_spacing": "wide"}}, "gauge.wale_spacing"),
    ({"simulation": {"substeps": 2.5}}, "simulation.substeps"),
    ({"simulation": {"fps": True}}, "simulation.fps"),
    ({"render": {"camera_position": [0, 1]}}, "render.camera_position"),
    ({"render": {"garment_color": [2, 0, 0]}}, "render.garment_color"),
    ({"colour": "red"}, "colour"),
    ({"gauge": 3}, "gauge"),
    ({"material": {"friction": float("nan")}}, "material.friction"),
    ({"remesh": {"coarseness": 0.5}}, "remesh.coarseness"),
])
def test_bad_values_name_the_key(data, key):
    with pytest.raises(SceneError) as e:
        scene_from_dict(data, "x.toml")
    msg = str(e.value)
    assert msg.startswith("x.toml: ") and key in msg and "\n" not in msg


def test_bad_files(tmp_path):
    p = tmp_path / "s.toml"
    p.write_text("[gauge\nwale_spacing = 1")
    with pytest.raises(SceneError, match="TOML syntax"):
        load_scene(p)
    p.write_bytes(b"\xff\xfe\x00garbage")
    with pytest.raises(SceneError, match="UTF-8"):
        load_scene(p)
    with pytest.raises(SceneError, match="no such file"):
        load_scene(tmp_path / "missing.toml")
    with pytest.raises(SceneError, match="directory"):
        load_scene(tmp_path)
