"""The live demo's pure parts: camera rays, ray vs round cone, drag-to-pose, easing."""
import math

import numpy as np
import pytest

from knit.avatar import (BONE_COUNT, JOINT_LIMITS, Bone, clamp_pose, euler_xyz,
                         round_cone_sdf)
from knit.demo_ui import (MAX_JOINT_SPEED, OrbitCamera, PoseDrag, critically_damped, follow, cursor_ray, driven_joints,
                          euler_from_matrix, pick_primitive, ray_round_cones, round_cone_mesh)


def march(o, d, a, b, ra, rb, t_max=3.0, step=2e-4):
    """Brute force: the first sample along the ray inside the cone (closed-form
    SDF from knit.avatar), refined by bisection; inf if none."""
    t = np.arange(0.0, t_max, step)
    p = o[None, :] + t[:, None] * d[None, :]
    s = round_cone_sdf(p, a[None], b[None], np.full(len(t), ra), np.full(len(t), rb))
    inside = np.nonzero(s < 0.0)[0]
    if len(inside) == 0:
        return math.inf, float(s.min())
    k = inside[0]
    lo, hi = t[max(k - 1, 0)], t[k]
    for _ in range(30):
        mid = 0.5 * (lo + hi)
        sm = round_cone_sdf(o + mid * d, a, b, ra, rb)
        lo, hi = (lo, mid) if sm < 0 else (mid, hi)
    return hi, float(s.min())


def random_cone(rng):
    a = rng.uniform(-0.2, 0.2, 3)
    b = a + rng.normal(size=3) * rng.uniform(0.02, 0.3)
    ra, rb = rng.uniform(0.01, 0.12, 2)
    return a, b, ra, rb


def test_ray_vs_round_cone_matches_a_brute_force_march():
    rng = np.random.default_rng(3)
    hits = misses = 0
    for _ in range(300):
        a, b, ra, rb = random_cone(rng)
        o = rng.normal(size=3)
        o = 1.2 * o / np.linalg.norm(o)
        aim = 0.5 * (a + b) + rng.normal(size=3) * 0.12       # near the cone: hits and misses
        d = (aim - o) / np.linalg.norm(aim - o)
        t = ray_round_cones(o, d, a[None], b[None], [ra], [rb])[0]
        t_ref, closest = march(o, d, a, b, ra, rb)
        if abs(closest) < 1e-3:                                # grazing: the march can't tell
            continue
        if math.isinf(t_ref):
            assert math.isinf(t), (a, b, ra, rb, o, d, t)
            misses += 1
        else:
            assert abs(t - t_ref) < 5e-4, (t, t_ref)
            hits += 1
    assert hits > 50 and misses > 50                           # both cases really tested


def test_nested_spheres_and_start_inside():
    a, b = np.zeros(3), np.array([0.0, 0.01, 0.0])             # b's sphere inside a's
    o, d = np.array([0.0, 0.0, 1.0]), np.array([0.0, 0.0, -1.0])
    t = ray_round_cones(o, d, a[None], b[None], [0.1], [0.05])[0]
    assert t == pytest.approx(0.9)
    inside = ray_round_cones(np.zeros(3), d, a[None], b[None], [0.1], [0.05])[0]
    assert math.isinf(inside)


def test_pick_takes_the_nearest_primitive():
    a = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.5]])
    b = a + [0.0, 0.3, 0.0]
    o, d = np.array([0.0, 0.1, 2.0]), np.array([0.0, 0.0, -1.0])
    i, t = pick_primitive(o, d, a, b, [0.05, 0.05], [0.05, 0.05])
    assert i == 1 and t == pytest.approx(1.45, abs=1e-9)
    assert pick_primitive(o, -d, a, b, [0.05, 0.05], [0.05, 0.05])[0] == -1


def test_cursor_ray_through_the_centre_and_the_top_edge():
    eye, target = np.array([0.0, 1.0, 3.0]), np.array([0.0, 1.0, 0.0])
    o, d = cursor_ray((0.5, 0.5), eye, target, 40.0, 16 / 9)
    assert np.allclose(d, [0, 0, -1])
    o, d = cursor_ray((0.5, 1.0), eye, target, 40.0, 16 / 9)
    assert math.degrees(math.atan2(d[1], -d[2])) == pytest.approx(20.0)   # half the vertical fov


def _avatar():
    """The default mannequin (knit.build_cache: built once, read-only arrays)."""
    from knit import build_cache
    from knit.config import Mannequin
    return build_cache.avatar(Mannequin())


def test_framing_fits_the_mannequin():
    av = _avatar()
    V = av.rest_mesh()[0]
    lo, hi = V.min(0), V.max(0)
    cam = OrbitCamera.framing(lo, hi, 40.0, 16 / 9)
    assert np.allclose(cam.target, 0.5 * (lo + hi))
    # every vertex projects inside the picture
    f = (cam.target - cam.eye) / np.linalg.norm(cam.target - cam.eye)
    rel = V - cam.eye
    z = rel @ f
    assert np.all(np.abs(rel[:, 1] / z) < math.tan(math.radians(20)))
    assert np.all(np.abs(rel[:, 0] / z) < math.tan(math.radians(20)) * 16 / 9)


def test_euler_round_trip():
    rng = np.random.default_rng(0)
    for _ in range(100):
        e = rng.uniform([-3, -1.5, -3], [3, 1.5, 3])
        assert np.allclose(euler_from_matrix(euler_xyz(e)), e, atol=1e-9)


def test_round_cone_mesh_lies_on_the_surface():
    rng = np.random.default_rng(1)
    for _ in range(10):
        a, b, ra, rb = random_cone(rng)
        if np.linalg.norm(b - a) <= abs(ra - rb):
            continue
        v, n, f = round_cone_mesh(a[None], b[None], [ra], [rb])
        s = round_cone_sdf(v, a, b, ra, rb)
        assert np.abs(s).max() < 1e-9
        assert np.allclose(np.linalg.norm(n, axis=1), 1.0)
        assert f.max() < len(v) and f.min() >= 0


# ------------------------------------------------------------------ posing

def front_camera(av):
    V = av.rest_mesh()[0]
    return OrbitCamera.framing(V.min(0), V.max(0), 40.0, 16 / 9)


def grab(av, cam, cursor, pose=None, root=np.zeros(3)):
    """Press at a cursor position: (drag, bone, ray) or None if it misses."""
    pose = np.zeros((BONE_COUNT, 3)) if pose is None else pose
    o, d = cursor_ray(cursor, cam.eye, cam.target, cam.fov, 16 / 9)
    prim, t = pick_primitive(o, d, *av.proxy_world(pose, root))
    if prim < 0:
        return None
    drag = PoseDrag(av)
    bone = int(av.proxy_bone[prim])
    drag.press(bone, o + t * d, d, pose, root)
    return drag, bone


def project(cam, p, aspect=16 / 9):
    """The cursor position (x, y in [0, 1], y up) where a world point appears."""
    f = cam.target - cam.eye
    f /= np.linalg.norm(f)
    r = np.cross(f, [0, 1, 0])
    r /= np.linalg.norm(r)
    u = np.cross(r, f)
    rel = np.asarray(p) - cam.eye
    tv = math.tan(math.radians(cam.fov / 2))
    z = rel @ f
    return 0.5 + 0.5 * (rel @ r) / z / (tv * aspect), 0.5 + 0.5 * (rel @ u) / z / tv


def settle(drag, seconds=3.0, dt=1 / 30):
    for _ in range(int(seconds / dt)):
        drag.update(dt)


def test_drag_stays_inside_the_joint_limits():
    av = _avatar()
    cam = front_camera(av)
    rng = np.random.default_rng(5)
    tried = 0
    for _ in range(60):
        pose = clamp_pose(rng.uniform(JOINT_LIMITS[..., 0], JOINT_LIMITS[..., 1]) * 0.3)
        a, b, _, _ = av.proxy_world(pose)
        k = rng.integers(len(a))
        g = grab(av, cam, project(cam, a[k] + rng.uniform() * (b[k] - a[k])), pose)
        if g is None:
            continue
        drag, bone = g
        for _ in range(5):
            o = cam.eye
            aim = drag.grab.point + rng.normal(size=3) * 0.4
            drag.move(o, (aim - o) / np.linalg.norm(aim - o))
            wanted = pose + drag.target                       # offset0 was zero
            assert np.all(wanted >= JOINT_LIMITS[..., 0] - 1e-9)
            assert np.all(wanted <= JOINT_LIMITS[..., 1] + 1e-9)
            joints = driven_joints(bone)[0]
            others = [j for j in range(BONE_COUNT) if j not in joints]
            assert np.all(drag.target[others] == 0.0)
        tried += 1
    assert tried > 20


def test_dragging_the_upper_arm_up_raises_it_towards_the_cursor():
    av = _avatar()
    cam = front_camera(av)
    pose = np.zeros((BONE_COUNT, 3))
    elbow = av.joint_positions(pose)[Bone.FOREARM_L]
    shoulder = av.joint_positions(pose)[Bone.UPPERARM_L]
    drag, bone = grab(av, cam, project(cam, 0.6 * elbow + 0.4 * shoulder), pose)
    assert bone == Bone.UPPERARM_L
    target = drag.grab.point + np.array([0.15, 0.25, 0.0])     # up and out, in the view plane
    o = cam.eye
    drag.move(o, (target - o) / np.linalg.norm(target - o))
    settle(drag)
    new_pose = clamp_pose(pose + drag.offset)
    m = av.skinning_matrices(new_pose)[Bone.UPPERARM_L]
    moved = m[:3, :3] @ drag.grab.point + m[:3, 3]
    n = drag.grab.normal                                       # the drag plane, facing the camera
    ray = (target - o) / np.linalg.norm(target - o)
    q = o + ray * ((drag.grab.point - o) @ n) / (ray @ n)     # where the cursor is in it
    J = shoulder
    cosang = (moved - J) @ (q - J) / np.linalg.norm(moved - J) / np.linalg.norm(q - J)
    assert math.degrees(math.acos(min(cosang, 1.0))) < 2.0     # the grabbed point followed
    assert new_pose[Bone.UPPERARM_L, 2] > 0.3                  # +z lifts a left arm sideways
    assert np.allclose(np.delete(new_pose, Bone.UPPERARM_L, 0), 0.0, atol=1e-9)


def test_dragging_the_torso_sideways_twists_the_spine():
    av = _avatar()
    cam = front_camera(av)
    g = grab(av, cam, (0.5, 0.55))
    drag, bone = g
    assert bone in (Bone.PELVIS, Bone.SPINE, Bone.CHEST)
    o, d = cursor_ray((0.56, 0.55), cam.eye, cam.target, cam.fov, 16 / 9)
    drag.move(o, d)
    settle(drag)
    for j in (Bone.SPINE, Bone.CHEST):
        assert drag.offset[j, 1] > 0.05                        # a twist about +y, to the right
        assert abs(drag.offset[j, 1]) > 3 * abs(drag.offset[j, 0])
    o, d = cursor_ray((0.5, 0.45), cam.eye, cam.target, cam.fov, 16 / 9)
    drag.move(o, d)
    settle(drag)
    assert drag.offset[Bone.SPINE, 0] > 0.05                   # down the front: bend forward


def test_release_eases_back_to_zero_without_overshoot():
    drag = PoseDrag(_avatar())
    drag.offset[Bone.FOREARM_L] = [-1.0, 0.2, 0.1]
    drag.release()
    prev = np.abs(drag.offset).max()
    for _ in range(90):
        drag.update(1 / 30)
        now = np.abs(drag.offset).max()
        assert now <= prev + 1e-12
        prev = now
    assert prev < 1e-2                                          # 3 s at ease = 4/s: e^-12 (1+12)
    settle(drag, 3.0)
    assert np.abs(drag.offset).max() < 1e-6


def test_follow_caps_the_joint_speed_and_still_arrives():
    # a flung mouse asks for a 2.6 rad turn at once: the joint turns at the cap, no faster
    dt, x, v, target = 1 / 30, np.zeros(3), np.zeros(3), np.array([2.6, 0.0, 0.0])
    path = [x]
    for _ in range(120):
        x, v = follow(x, v, target, 12.0, dt)
        path.append(x)
        assert np.linalg.norm(v) <= MAX_JOINT_SPEED * (1 + 1e-12)
    steps = np.linalg.norm(np.diff(path, axis=0), axis=1)
    assert steps.max() <= MAX_JOINT_SPEED * dt * (1 + 1e-12)
    assert steps.max() == pytest.approx(MAX_JOINT_SPEED * dt)     # the cap binds ...
    assert np.abs(x - target).max() < 1e-6                          # ... and it gets there
    # slow enough, it is the critically damped spring unchanged
    x1, v1 = follow(np.zeros(3), np.zeros(3), np.array([0.01, 0, 0]), 4.0, dt)
    x2, v2 = critically_damped(np.zeros(3), np.zeros(3), np.array([0.01, 0, 0]), 4.0, dt)
    np.testing.assert_array_equal(x1, x2)
    np.testing.assert_array_equal(v1, v2)


def test_critically_damped_step_is_exact_for_any_dt():
    # one step of 1 s equals thirty steps of 1/30 s (the closed form, not an integrator)
    x1, v1 = critically_damped(np.array(1.0), np.array(0.5), 0.0, 5.0, 1.0)
    x, v = np.array(1.0), np.array(0.5)
    for _ in range(30):
        x, v = critically_damped(x, v, 0.0, 5.0, 1 / 30)
    assert x == pytest.approx(float(x1), rel=1e-9) and v == pytest.approx(float(v1), rel=1e-9)
