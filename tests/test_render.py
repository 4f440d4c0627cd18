"""A headless frame shows the mannequin and the garment."""
import numpy as np
import pytest

from knit.config import ASSETS, load_scene


@pytest.fixture(scope="module")
def preview_sim(ti_cpu):
    """One preview simulation for the sessions below (Session(sim=...)), each
    starting it again with reset(): what they draw does not depend on it
    being new, and each new one compiles its kernels again (5-6 s)."""
    from knit.sim import KnitSim
    return KnitSim(load_scene(ASSETS / "scenes" / "preview.toml"), "walk")


def _session(sim, **kw):
    from knit.session import Session
    sim.reset()
    return Session(sim.scene, "walk", show_window=False, sim=sim, **kw)


@pytest.fixture(scope="module")
def frame(preview_sim):
    scene = preview_sim.scene
    s = _session(preview_sim, size=(320, 240), view="surface")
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


def test_yarn_view_draws_tubes_over_the_surface(preview_sim):
    """The 'both' view adds the yarn tubes in the same mesh call: the picture
    changes where the garment is, and the extra triangles are there. From
    0.9 m the preview's 4 mm yarn is about 1.6 px wide at 320x240 (drawn);
    from the default 2 m, 0.66 px: under MIN_YARN_PX, so no tube at all."""
    from knit.yarn import MIN_YARN_PX
    scene = preview_sim.scene
    imgs, far = {}, {}
    for view in ("surface", "both"):
        s = _session(preview_sim, size=(320, 240), view=view)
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


def test_renderer_mesh_draws_what_ggui_scene_mesh_draws(preview_sim):
    """Renderer.mesh (our packed vertex buffer and host index copy) against
    Taichi's own scene.mesh on the same fields: the same picture, in the
    yarn view with tubes and in the surface view's prefix call."""
    s = _session(preview_sim, size=(320, 240), view="both")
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


def test_hidden_and_back_body_faces_change_no_pixel_but_poke_through(ti_cpu, coarse_scene):
    """The body faces the garment hides (knit.render.hidden_body_faces, 40 % of
    the body) are left out of the surface views' call, and so are, each
    frame, the body's faces that turn away from the camera (Renderer.cull_back,
    away from the open seams of the body's mesh): over every motion clip,
    at its middle and its extreme, from the front, the side, the back and from
    below the hem, the picture with them left out is the picture with every
    face drawn, except where the body pokes through the garment's triangles
    between its particles (a few pixels: skin with them, the garment without,
    or the background where an elbow pokes out past a sleeve's edge; a hole,
    where a face that shows was left out, would show more than that, and not
    skin in the picture with every face)."""
    from knit.motion import available_clips
    from knit.session import Session
    cameras = [((0.0, 1.2, 2.0), (0.0, 1.12, 0.0)), ((2.0, 1.3, 0.3), (0.0, 1.1, 0.0)),
               ((0.3, 1.4, -2.0), (0.0, 1.1, 0.0)), ((0.4, 0.35, 1.3), (0.0, 1.0, 0.0))]
    scene = load_scene(coarse_scene)                 # the preview sweater, knit coarser: quicker
    scene.simulation.fps = 10.0                      # the clips' poses in a third of the frames
    scene.simulation.settle_frames = 8
    scene.layers.ratios = [1.0, 0.0, 0.0]            # full physics: no calibration pass
    compared, shown = 0, []
    clips = available_clips()
    s = Session(scene, clips[0], size=(240, 180), show_window=False, view="surface")
    try:
        r = s.renderer
        assert 0.3 < r.n_hidden_faces / len(r.body_faces) < 0.6
        for clip in clips:                   # one simulation, from rest for each clip
            s.sim.set_clip(clip)
            s.sim.reset()
            for frame in range(1, 8 + 16):
                s.advance()
                if frame not in (8 + 7, 8 + 15):     # t = 0.7 s and 1.5 s of the clip
                    continue
                for eye, at in cameras:
                    r.camera.position(*eye)
                    r.camera.lookat(*at)
                    pics = []
                    for cull in (True, False):
                        r.cull_hidden = r.cull_back = cull
                        pics.append(s.render_frame().astype(np.int16))
                    r.cull_hidden = r.cull_back = True
                    culled, drawn = pics
                    assert culled.std() > 10.0
                    diff = np.any(culled != drawn, axis=-1)
                    where = f"{clip} frame {frame} camera {eye}"
                    assert diff.mean() < 1e-3, where
                    skin = np.abs(drawn[diff][:, 0] - drawn[diff][:, 1]) < 25    # the body's (grey-beige)
                    assert skin.all(), where
                    red = culled[:, :, 0] > culled[:, :, 1] + 25                 # the garment's colour
                    shown.append(red[diff])
                    compared += 1
    finally:
        s.close()
    assert compared == 4 * 2 * len(cameras)
    shown = np.concatenate(shown)
    assert shown.mean() > 0.9        # the garment there; else an elbow poking out of a silhouette
    print(f"\n{compared} pictures, {len(shown)} pixels changed (the body poking through), "
          f"{int(shown.sum())} of them now the garment")


def test_body_skinned_on_the_device_is_numpy_skinning(preview_sim):
    """Renderer.update_posed (the skinning kernel) against Avatar.skin on a
    random pose within the limits: the same body to f32 rounding."""
    from knit.avatar import JOINT_LIMITS
    s = _session(preview_sim, size=(160, 120), view="surface")
    try:
        r = s.renderer
        rng = np.random.default_rng(3)
        lo, hi = np.asarray(JOINT_LIMITS)[..., 0], np.asarray(JOINT_LIMITS)[..., 1]
        pose, root = rng.uniform(lo, hi), np.array([0.05, -0.02, 0.1])
        r.update_posed(pose, root, s.sim.model.x)
        ours = r.verts.to_numpy()[:r.n_body]
        ref = s.sim.avatar.skin(pose, root)
        assert np.abs(ref - s.sim.avatar.mesh_v).max() > 0.05      # the pose moves the body
        np.testing.assert_allclose(ours, ref, rtol=0, atol=1e-6)
    finally:
        s.close()


def test_cull_back_faces_leaves_out_exactly_the_faces_turned_away(ti_cpu):
    """The kernel against the closed form on a sphere: a face is left out
    (0, 0, 0) iff its normal points away from the eye, and never where it is
    not cullable."""
    import taichi as ti
    import trimesh
    from ti_kernels.render_buffers import cull_back_faces
    m = trimesh.creation.icosphere(subdivisions=3, radius=0.3)
    V, F = m.vertices.astype(np.float32), m.faces.astype(np.int32)
    eye = np.array([0.2, 0.4, 1.5], np.float32)
    verts = ti.Vector.field(3, ti.f32, shape=len(V))
    verts.from_numpy(V)
    idx = ti.field(ti.i32, shape=F.size)
    idx.from_numpy(F.reshape(-1))
    cullable = ti.field(ti.i32, shape=len(F))
    keep = np.arange(len(F)) % 7 == 0                   # these never culled
    cullable.from_numpy((~keep).astype(np.int32))
    out = np.full(F.size, -1, np.int32)
    cull_back_faces(verts, idx, cullable, 5, len(F), ti.Vector(eye), out)
    n = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    front = np.einsum("ij,ij->i", n, eye - V[F[:, 0]]) > 0
    want = np.where((front | keep)[:, None], F, 0)
    want[:5] = -1                                       # before f0: untouched
    np.testing.assert_array_equal(out.reshape(-1, 3), want)
    assert 0.3 < front.mean() < 0.6


def _tube(radius, z0, z1, n_around=48, n_along=40, flip=False):
    """An open cylinder about the z axis: vertices, faces (outward), normals."""
    from types import SimpleNamespace
    t = np.linspace(0.0, 2 * np.pi, n_around, endpoint=False)
    z = np.linspace(z0, z1, n_along)
    T, Z = np.meshgrid(t, z)
    V = np.stack([radius * np.cos(T), radius * np.sin(T), Z], -1).reshape(-1, 3)
    F = []
    for j in range(n_along - 1):
        for i in range(n_around):
            a, b = j * n_around + i, j * n_around + (i + 1) % n_around
            F += [[a, b, b + n_around], [a, b + n_around, a + n_around]]
    N = V * [1.0, 1.0, 0.0] / radius
    return SimpleNamespace(vertices=V, faces=np.array(F), normals=N * (-1 if flip else 1))


def test_hidden_body_faces_on_a_tube():
    """A body tube inside a sleeve: hidden exactly where it is more than
    HIDDEN_MARGIN from the sleeve's ends; a body outside the sleeve, or
    farther than HIDDEN_REACH inside it, hides nothing."""
    from knit.render import HIDDEN_MARGIN, HIDDEN_REACH, hidden_body_faces
    sleeve = _tube(0.1, 0.0, 0.5)
    body = _tube(0.09, -0.1, 0.6, n_along=71)
    hidden = hidden_body_faces(body.vertices, body.faces, sleeve)
    z = body.vertices[body.faces][:, :, 2]
    deep = (z.min(axis=1) > HIDDEN_MARGIN + 0.01) & (z.max(axis=1) < 0.5 - HIDDEN_MARGIN - 0.01)
    near_end = (z.max(axis=1) < HIDDEN_MARGIN - 0.01) | (z.min(axis=1) > 0.5 - HIDDEN_MARGIN + 0.01)
    assert hidden[deep].all() and not hidden[near_end].any()
    outer = _tube(0.11, -0.1, 0.6, n_along=71)                       # the body over the sleeve
    assert not hidden_body_faces(outer.vertices, outer.faces, sleeve).any()
    thin = _tube(0.03, -0.1, 0.6, n_along=71)                         # out of reach inside
    assert 0.1 - 0.03 > HIDDEN_REACH
    assert not hidden_body_faces(thin.vertices, thin.faces, sleeve).any()
