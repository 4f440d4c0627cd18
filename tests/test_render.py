"""A headless frame shows the mannequin and the garment."""
import numpy as np
import pytest

from knit.config import ASSETS, load_scene


@pytest.fixture(scope="module")
def frame(ti_cpu):
    from knit.session import Session
    scene = load_scene(ASSETS / "scenes" / "preview.toml")
    s = Session(scene, "walk", size=(320, 240), show_window=False, view="surface")
    s.advance()
    img = s.render_frame()
    s.close()
    return scene, img


def _share_near(img, rgb, tol=0.25):
    """Share of pixels whose colour is within tol (per channel, relative) of rgb, any shade."""
    c = img.reshape(-1, 3).astype(np.float64) / 255.0
    target = np.asarray(rgb)
    # allow for lighting: compare chromaticity (colour divided by its brightness)
    chroma = c / (c.sum(1, keepdims=True) + 1e-6)
    t = target / target.sum()
    return float(np.mean(np.all(np.abs(chroma - t) < tol * t + 0.02, axis=1) & (c.sum(1) > 0.15)))


def test_frame_has_the_requested_size_and_is_not_blank(frame):
    _, img = frame
    assert img.shape == (240, 320, 3) and img.dtype == np.uint8
    assert img.std() > 10.0                                   # not one flat colour


def test_frame_shows_the_garment_and_the_body(frame):
    scene, img = frame
    assert _share_near(img, scene.render.garment_color) > 0.03
    assert _share_near(img, scene.render.body_color, tol=0.15) > 0.01
    # the garment is in the middle of the picture, where the torso is
    h, w, _ = img.shape
    centre = img[h // 4: 3 * h // 4, w // 3: 2 * w // 3]
    assert _share_near(centre, scene.render.garment_color) > 0.2


def test_yarn_view_draws_tubes_over_the_surface(ti_cpu):
    """The 'both' view adds the yarn tubes in the same mesh call: the picture
    changes where the garment is, and the extra triangles are there. From
    0.9 m the preview's 4 mm yarn is about 1.6 px wide at 320x240 (drawn);
    from the default 2 m, 0.66 px: under MIN_YARN_PX, so no tube at all."""
    from knit.session import Session
    from knit.yarn import MIN_YARN_PX
    scene = load_scene(ASSETS / "scenes" / "preview.toml")
    imgs, far = {}, {}
    for view in ("surface", "both"):
        s = Session(scene, "walk", size=(320, 240), show_window=False, view=view)
        s.renderer.camera.position(0.0, 1.2, 0.9)
        s.advance()
        imgs[view] = s.render_frame().astype(np.int16)
        if view == "both":
            assert s.yarn.triangle_count > 0 and s.yarn.n_draw > 0
            f = s.renderer.focal_px
            assert f == pytest.approx(240 / (2 * np.tan(np.radians(scene.render.fov) / 2)))
        s.renderer.camera.position(*scene.render.camera_position)
        s.render_frame()                        # the far camera: levels chosen again
        far[view] = s.render_frame().astype(np.int16)
        if view == "both":
            assert scene.gauge.yarn_diameter * f / 1.9 < MIN_YARN_PX      # nearest loop ~1.9 m
            assert s.yarn.n_draw == 0 and s.yarn.triangle_count == 0
        s.close()
    diff = np.abs(imgs["both"] - imgs["surface"]).sum(axis=2) > 30
    assert diff.mean() > 0.01
    # no loop drawn: the both view is the surface view (the outer layer), pixel for pixel
    np.testing.assert_array_equal(far["both"], far["surface"])


def test_renderer_mesh_draws_what_ggui_scene_mesh_draws(ti_cpu):
    """Renderer.mesh (our packed vertex buffer and host index copy) against
    Taichi's own scene.mesh on the same fields: the same picture, in the
    yarn view with tubes and in the surface view's prefix call."""
    from knit.session import Session
    scene = load_scene(ASSETS / "scenes" / "preview.toml")
    s = Session(scene, "walk", size=(320, 240), show_window=False, view="both")
    try:
        r = s.renderer
        r.camera.position(0.0, 1.2, 0.9)
        s.advance()
        ours = s.render_frame().astype(np.int16)
        assert s.yarn.triangle_count > 0
        r.lights()                                    # as ours, then GGUI's own call
        r.scene.mesh(r.verts, indices=r.indices, normals=r.normals, per_vertex_color=r.colors,
                     vertex_count=s.yarn.vertex_count, index_count=s.yarn.index_count,
                     two_sided=True)
        r.canvas.scene(r.scene)
        theirs = r.capture().astype(np.int16)
        assert ours.std() > 10.0
        np.testing.assert_array_equal(ours, theirs)
        # the surface prefix alone, one colour, as the wireframe views call it
        nf = 3 * r.n_prefix_faces
        r.lights()
        r.mesh(nf, color=(0.2, 0.6, 0.3))
        r.canvas.scene(r.scene)
        ours = r.capture().astype(np.int16)
        r.lights()
        r.scene.mesh(r.verts, indices=r.indices, normals=r.normals, color=(0.2, 0.6, 0.3),
                     index_count=nf, two_sided=True)
        r.canvas.scene(r.scene)
        np.testing.assert_array_equal(ours, r.capture().astype(np.int16))
    finally:
        s.close()
