"""Classroom figures (issue 9, knit/illustrate.py): every figure is built from the
project's data, has its title and a legend, is not blank, is saved small; the
command's output errors exit 2 with one line. Preview scene, a few frames."""
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from knit import illustrate as il

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def ctx(ti_cpu):
    return il.Context(il.PREVIEW_SCENE, frames=0)       # the layers at rest: no kernels to compile


@pytest.fixture(scope="module")
def built(ctx):
    """name -> (title, has legend, pixel std, PNG bytes), every figure built once."""
    import imageio.v3 as iio
    out = {}
    for name, build in il.FIGURES:
        fig, title = build(ctx)
        legend = any(ax.get_legend() is not None for ax in fig.axes) or bool(fig.legends)
        suptitle = fig._suptitle.get_text() if fig._suptitle is not None else ""
        fig.canvas.draw()
        rgb = np.asarray(fig.canvas.buffer_rgba())[..., :3].astype(np.float64)
        path = Path(os.environ.get("PYTEST_TMP", "/tmp")) / f"knitsim_test_{name}.png"
        size = il.save_figure(fig, path)
        png = iio.imread(path)
        path.unlink()
        out[name] = dict(title=title, suptitle=suptitle, legend=legend, std=rgb.std(axis=(0, 1)),
                         bytes=size, shape=png.shape)
    return out


def test_at_least_eight_figures_one_per_paper_figure():
    names = [n for n, _ in il.FIGURES]
    assert len(names) >= 8 and len(set(names)) == len(names)
    for k in range(1, 8):                       # paper Fig. 1 .. Fig. 7 each covered
        assert any(n.startswith(f"fig{k}") for n in names), k


@pytest.mark.parametrize("name", [n for n, _ in il.FIGURES])
def test_figure_has_title_legend_and_is_not_blank(built, name):
    b = built[name]
    assert b["title"] and b["suptitle"] == b["title"]
    assert b["legend"], f"{name}: no legend"
    assert np.all(b["std"] > 20.0), f"{name}: looks blank (pixel std {b['std']})"
    assert 0 < b["bytes"] < il.MAX_BYTES
    assert b["shape"][0] >= 300 and b["shape"][1] >= 600


def test_titles_name_the_paper_figures(built):
    for k in range(1, 8):
        assert any(b["title"].startswith(f"Fig. {k} ") for b in built.values()), k


def test_cuboid_patch_is_real_and_has_every_spring_kind(ctx):
    from knit.particles import SpringType
    ids, parts, springs = il.cuboid_patch(ctx)
    assert len(ids) >= 8 and len(parts) == 2 * len(ids)
    kinds = set(ctx.springs.spring_kind[springs].tolist())
    assert kinds == {k.value for k in SpringType}
    ij = ctx.springs.spring_ij[springs]
    assert np.isin(ij, parts).all()


def test_plain_knit_labels_cover_the_template(ctx):
    from knit.stitches import knit_template
    assert len(il.plain_names()) == len(knit_template(1, 1, 0, ctx.shape)) == 16


def test_newton_example_uses_the_real_iterates(ctx):
    from knit.gap import FittedSection
    ex = il.newton_example(ctx)
    sec: FittedSection = ex["section"]
    direct, _ = sec.gap2d(ex["marker"][None])
    for r in ex["runs"].values():
        it = r["iterates"]
        assert len(it) == r["iterations"] + 1 >= 2
        assert abs(it[-1] - r["x"]) < 1e-12
        assert r["distance"] == pytest.approx(direct[0], abs=1e-6)   # both starts, same gap
    poor = ex["runs"]["poor start: x0 = 0 (centre front)"]
    assert poor["iterations"] > 2                                    # the figure shows iterates


def test_remesh_cases_force_their_operation():
    by = {name: (before, after, rep) for name, before, _, after, rep, _ in il.remesh_cases()}
    assert by["split"][2].splits > 0 and len(by["split"][1].faces) > len(by["split"][0].faces)
    assert by["flip"][2].flips > 0 and by["flip"][2].splits == by["flip"][2].collapses == 0
    assert by["collapse"][2].collapses > 0 and by["collapse"][2].splits == 0
    for _, after, rep in by.values():
        assert rep.max_F <= 1.0 + 1e-9


def _run(*args):
    env = dict(os.environ, KNITSIM_PROGRESS="0", TI_SKIP_VERSION_CHECK="ON")
    return subprocess.run([sys.executable, "main.py", "illustrate", *args], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=300)


def test_command_writes_the_chosen_figures(tmp_path):
    out = tmp_path / "figs"
    r = _run("--out", str(out), "--only", "fig6_remesh")
    assert r.returncode == 0, r.stderr
    assert sorted(p.name for p in out.iterdir()) == ["fig6_remesh.png"]
    assert "wrote" in r.stdout


@pytest.mark.parametrize("case", ["file", "under_a_file", "no_permission"])
def test_bad_out_exits_2_with_one_line(tmp_path, case, capsys, monkeypatch):
    from knit.cli import main
    f = tmp_path / "a_file.txt"
    f.write_text("x")
    if case == "file":
        out = f
    elif case == "under_a_file":
        out = f / "figs"
    else:                       # a folder we may not write in (root ignores modes: ask os.access)
        out = tmp_path / "ro"
        out.mkdir()
        real = os.access
        monkeypatch.setattr(os, "access", lambda p, mode: False if Path(p) == out else real(p, mode))
    capsys.readouterr()
    assert main(["illustrate", "--out", str(out), "--only", "fig1_framework"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("knitsim: error: ") and str(out) in err[0]
    assert f.read_text() == "x"
    if out.is_dir():
        assert list(out.iterdir()) == []


# ---------------------------------------------------------------- the live demo's lesson (`n`)

def test_lesson_steps_through_the_stages_in_order():
    from knit.demo_ui import LESSON, LESSON_VIEWS, VIEWS, next_lesson
    assert [s.name for s in LESSON] == ["body", "garment surface", "particles", "springs",
                                        "bonding points", "yarn", "layers", "adaptive mesh"]
    assert all(s.view in VIEWS + LESSON_VIEWS and s.caption for s in LESSON)
    seen, i = [], None
    for _ in range(len(LESSON) + 1):            # n from outside the lesson, through it, and out
        i = next_lesson(i)
        seen.append(i)
    assert seen == list(range(len(LESSON))) + [None]


def test_lesson_captions_are_filled_from_the_simulation(ctx):
    from knit.demo_ui import LESSON, lesson_caption
    sim = ctx.sim
    for k in range(len(LESSON)):
        lines = lesson_caption(k, sim, width=60)
        assert lines[0].startswith(f"lesson {k + 1}/{len(LESSON)}: {LESSON[k].name}")
        assert all(len(line) <= 60 for line in lines[1:])
        assert "{" not in " ".join(lines)
    assert str(sim.particle_count) in " ".join(lesson_caption(2, sim))
    assert "0.35 / 0.30 / 0.35" in " ".join(lesson_caption(6, sim))


def test_lesson_views_draw_headless(ti_cpu):
    """The views only the lesson has: the body alone, the bonding points (from
    the yarn's field) over it, and the adaptive mesh over the surface; rendered
    by GGUI headless."""
    from knit.config import load_scene
    from knit.demo_ui import OrbitCamera, ViewPainter
    from knit.session import Session
    s = Session(load_scene(il.PREVIEW_SCENE), "walk", size=(320, 180), show_window=False,
                view="surface")
    try:
        body = s.sim.avatar.rest_mesh()[0]
        cam = OrbitCamera.framing(body.min(0), body.max(0), s.renderer.cfg.fov, 320 / 180)
        cam.apply(s.renderer.camera)
        p = ViewPainter(s)
        img = {}
        for view in ("body", "surface", "bonding", "adaptive"):
            p.draw(view, tuple(cam.eye))
            img[view] = s.renderer.capture().astype(np.float64)
        assert s.renderer.yarn is not None                       # bonding built the yarn
        bp = s.renderer.yarn.bonding_points_numpy()
        assert np.isfinite(bp).all() and np.abs(bp).max() < 3.0
        for view, im in img.items():
            assert im.std() > 10.0, view
        assert np.abs(img["bonding"] - img["body"]).mean() > 1.0  # the points are drawn
        assert np.abs(img["surface"] - img["body"]).mean() > 1.0  # the body view hides the garment
        assert np.abs(img["adaptive"] - img["surface"]).mean() > 1.0  # the mesh's lines are drawn
        # the adaptive mesh: fewer vertices than the lattice, and riding on it: its map
        # from the lattice is a convex combination (rows sum to 1, no negative weight)
        mesh = s.sim.lesson_adaptive
        assert 0 < mesh.vertex_count < s.sim.vertex_count and mesh.max_F <= 1.0 + 1e-9
        rows = np.asarray(mesh.transfer.sum(axis=1)).ravel()
        np.testing.assert_allclose(rows, 1.0, atol=1e-9)
        assert mesh.transfer.data.min() >= -1e-12
        from knit.demo_ui import LESSON, lesson_caption
        text = " ".join(lesson_caption(len(LESSON) - 1, s.sim))
        assert f"{mesh.vertex_count} vertices for the loop lattice's {s.sim.vertex_count}" in text
    finally:
        s.close()
