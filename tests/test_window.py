"""The live window, for real: a GGUI window on a virtual X display (Xvfb)."""
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent
PREVIEW = str(ROOT / "assets" / "scenes" / "preview.toml")


@pytest.fixture(scope="module")
def display():
    """A private Xvfb display (installed by scripts/install-system-deps.sh)."""
    assert shutil.which("Xvfb"), "Xvfb missing: run scripts/install-system-deps.sh"
    r, w = os.pipe()                  # Xvfb picks a free display and writes its number to w
    proc = subprocess.Popen(["Xvfb", "-displayfd", str(w), "-screen", "0", "1024x768x24",
                             "-nolisten", "tcp"], pass_fds=(w,),
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    os.close(w)
    with os.fdopen(r) as f:
        num = f.readline().strip()
    assert proc.poll() is None and num, "Xvfb did not start"
    yield f":{num}"
    proc.terminate()
    proc.wait(timeout=10)


def test_demo_opens_a_window_and_draws_the_sweater(display, tmp_path):
    import imageio.v3 as iio
    shot = tmp_path / "shot.png"
    env = dict(os.environ, TI_SKIP_VERSION_CHECK="ON", DISPLAY=display)
    r = subprocess.run([sys.executable, str(ROOT / "main.py"), "demo", "--scene", PREVIEW,
                        "--frames", "4", "--size", "320x240", "--screenshot", str(shot)],
                       cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    assert "headless" not in r.stdout                      # the window path, not the export
    img = iio.imread(shot)[:, :, :3].astype(np.float64) / 255.0
    assert img.shape[:2] == (240, 320)
    assert img.std() > 0.04
    # the garment's red (0.70, 0.18, 0.22) covers the middle of the picture
    mid = img[60:180, 110:210]
    red = (mid[:, :, 0] > 1.8 * mid[:, :, 1]) & (mid[:, :, 0] > 0.25)
    assert red.mean() > 0.2


def _start_demo(display, args, timeout=300):
    env = dict(os.environ, TI_SKIP_VERSION_CHECK="ON", DISPLAY=display)
    return subprocess.Popen([sys.executable, str(ROOT / "main.py"), "demo", "--scene", PREVIEW,
                             *args], cwd=ROOT, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def _window(display, proc, timeout=120.0):
    """(x, y, w, h) of the demo's window once it is up, via xdotool."""
    env = dict(os.environ, DISPLAY=display)
    t0 = time.time()
    while time.time() - t0 < timeout:
        assert proc.poll() is None, proc.communicate()[1]
        r = subprocess.run(["xdotool", "search", "--name", "^knitsim"], env=env,
                           capture_output=True, text=True)
        if r.stdout.strip():
            wid = r.stdout.split()[0]
            g = subprocess.run(["xdotool", "getwindowgeometry", "--shell", wid], env=env,
                               capture_output=True, text=True).stdout
            v = dict(line.split("=") for line in g.split())
            return int(v["X"]), int(v["Y"]), int(v["WIDTH"]), int(v["HEIGHT"])
        time.sleep(0.3)
    raise AssertionError("the demo window did not appear")


def _wait_for_frame(log, proc, frame, timeout=300.0):
    """Until the demo's --log-json (rewritten every LOG_EVERY frames) reaches `frame`:
    kernels compile and the layers take over in the first frames, and a drag
    made while a frame stalls arrives as one event."""
    t0 = time.time()
    while time.time() - t0 < timeout:
        assert proc.poll() is None, proc.communicate()[1]
        try:
            frames = json.loads(log.read_text())["frames"]
            if frames and frames[-1]["frame"] >= frame:
                return
        except (OSError, ValueError, KeyError):
            pass
        time.sleep(0.3)
    raise AssertionError(f"the demo did not reach frame {frame}")


def _screen_point(p, size):
    """Where a world point appears in the demo's default view, (x, y) px from the top left."""
    from knit.avatar import Avatar
    from knit.demo_ui import OrbitCamera
    w, h = size
    body = Avatar().rest_mesh()[0]
    cam = OrbitCamera.framing(body.min(0), body.max(0), 40.0, w / h)
    f = cam.target - cam.eye
    f /= np.linalg.norm(f)
    r = np.cross(f, [0.0, 1.0, 0.0])
    r /= np.linalg.norm(r)
    u = np.cross(r, f)
    rel = np.asarray(p) - cam.eye
    t = np.tan(np.radians(20.0))
    x = 0.5 + 0.5 * (rel @ r) / (rel @ f) / (t * w / h)
    y = 0.5 + 0.5 * (rel @ u) / (rel @ f) / t
    return int(x * w), int((1.0 - y) * h)


def test_dragging_the_arm_poses_the_mannequin(display, tmp_path):
    """A left-button drag (xdotool) on the left upper arm lifts it sideways
    (+z, outside the walk clip's range), and the pose eases back on release."""
    import imageio.v3 as iio
    from knit.avatar import Avatar, Bone
    log, shot = tmp_path / "log.json", tmp_path / "shot.png"
    proc = _start_demo(display, ["--max-frames", "2000", "--size", "480x270", "--view", "surface",
                                 "--log-json", str(log), "--screenshot", str(shot)])
    try:
        x, y, w, h = _window(display, proc)
        _wait_for_frame(log, proc, 30)     # past the settle frames and the layers' takeover
        av = Avatar()
        j = av.joint_positions()
        px, py = _screen_point(0.55 * j[Bone.UPPERARM_L] + 0.45 * j[Bone.FOREARM_L], (w, h))
        env = dict(os.environ, DISPLAY=display)
        xdo = lambda *a: subprocess.run(["xdotool", *map(str, a)], env=env, check=True)
        xdo("mousemove", x + px, y + py)
        time.sleep(0.4)
        xdo("mousedown", 1)
        time.sleep(0.4)
        for k in range(1, 13):                               # up and out
            xdo("mousemove", x + px + 3 * k, y + py - 6 * k)
            time.sleep(0.12)
        time.sleep(2.0)
        xdo("mouseup", 1)
        time.sleep(5.0)                                       # easing back, at any frame rate
        xdo("key", "Escape")                                  # quits: log and screenshot written
        out, err = proc.communicate(timeout=300)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err
    frames = json.loads(log.read_text())["frames"]
    assert 30 <= len(frames) < 2000                           # ended by Esc, not by the limit
    assert set(frames[0]) >= {"frame", "sim_ms", "stages_ms", "render_ms", "fps", "pose", "layers"}
    for f in frames:                                          # the split adds up to the step
        assert sum(f["stages_ms"].values()) == pytest.approx(f["sim_ms"], abs=0.01)
    assert np.median([f["stages_ms"]["physics"] for f in frames[5:]]) > 0
    z = np.array([f["pose"] for f in frames]).reshape(len(frames), 15, 3)[:, Bone.UPPERARM_L, 2]
    assert z.max() > 0.5                                      # lifted: the clip keeps z at 0
    k = int(z.argmax())
    assert k < len(z) - 5 and z[-1] < 0.5 * z.max()          # released: easing back to the clip
    img = iio.imread(shot)[:, :, :3].astype(np.float64) / 255.0
    assert img.shape[:2] == (270, 480) and img.std() > 0.04


# GGUI's own per-frame growth for one scene.mesh call, measured beside the demo:
# taichi 1.7.4 never frees about 0.32 MB per mesh call per frame on this driver.
_GGUI_REFERENCE = """
import os, sys, numpy as np, taichi as ti
ti.init(arch=ti.cpu, log_level=ti.WARN)
n = 5000
V = ti.Vector.field(3, ti.f32, n); V.from_numpy(np.random.rand(n, 3).astype(np.float32))
I = ti.field(ti.i32, 3 * 4000); I.from_numpy(np.random.randint(0, n, 3 * 4000).astype(np.int32))
w = ti.ui.Window("reference", (320, 180)); c = w.get_canvas(); s = w.get_scene()
cam = ti.ui.Camera(); cam.position(0.5, 0.5, 3); cam.lookat(0.5, 0.5, 0)
rss = lambda: int(open("/proc/self/statm").read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 1e6
for f in range(601):
    s.set_camera(cam); s.point_light((1, 1, 1), (1, 1, 1)); s.mesh(V, indices=I)
    c.scene(s); w.show()
    if f == 100: r0 = rss()
print(rss() - r0)
"""


def test_memory_stays_bounded_over_600_frames(display, tmp_path, coarse_scene):
    """RSS growth from frame 100 to 600 of the demo (surface view: one mesh
    call a frame, plus the panel) stays within 50 MB of what GGUI itself
    leaks for one mesh call a frame over the same frames. On the coarse
    sweater: the live loop's memory does not depend on the gauge, its time does."""
    log = tmp_path / "log.json"
    env = dict(os.environ, TI_SKIP_VERSION_CHECK="ON", DISPLAY=display)
    ref = subprocess.run([sys.executable, "-c", _GGUI_REFERENCE], env=env, capture_output=True,
                         text=True, timeout=300)
    assert ref.returncode == 0, ref.stderr
    ggui = float(ref.stdout.split()[-1])
    r = subprocess.run([sys.executable, str(ROOT / "main.py"), "demo", "--scene", str(coarse_scene),
                        "--max-frames", "600", "--size", "320x180", "--view", "surface",
                        "--log-json", str(log)],
                       cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    frames = json.loads(log.read_text())["frames"]
    rss = {f["frame"]: f["rss_mb"] for f in frames}
    growth = rss[600] - rss[100]
    print(f"RSS growth frames 100-600: demo {growth:.1f} MB, GGUI one mesh call {ggui:.1f} MB")
    assert growth <= ggui + 50.0


def test_window_remeshes_in_a_worker_process(display, tmp_path, coarse_scene):
    """With --remesh the window remeshes off its frame loop (knit.remesh_worker):
    remeshes land in the log (the frames that apply them), no warning that
    the worker stopped, and the demo exits cleanly with its worker."""
    log = tmp_path / "log.json"
    env = dict(os.environ, TI_SKIP_VERSION_CHECK="ON", DISPLAY=display)
    r = subprocess.run([sys.executable, str(ROOT / "main.py"), "demo", "--scene", str(coarse_scene),
                        "--remesh", "--max-frames", "160", "--size", "320x180", "--view", "surface",
                        "--log-json", str(log)],
                       cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    assert "remesh worker" not in r.stderr, r.stderr
    applied = [f["frame"] for f in json.loads(log.read_text())["frames"] if f["stages_ms"]["remesh"] > 0]
    assert applied, "no remesh applied"
    from knit.config import load_scene
    s = load_scene(coarse_scene)
    due = s.simulation.settle_frames + s.remesh.every        # in line, the first lands here
    assert applied[0] > due                                  # the worker's, frames after it was sent
    print(f"\nremeshes applied at frames {applied} (the first due at {due})")
