"""The command line as a user types it: exports, info, and bad input."""
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent
PREVIEW = str(ROOT / "assets" / "scenes" / "preview.toml")


def run(*args, cwd=None):
    env = dict(os.environ, TI_SKIP_VERSION_CHECK="ON")
    env.pop("DISPLAY", None)
    return subprocess.run([sys.executable, str(ROOT / "main.py"), *args], cwd=cwd or ROOT,
                          env=env, capture_output=True, text=True, timeout=600)


def test_info_json_matches_the_scene():
    r = run("info", "--json", "--scene", PREVIEW)
    assert r.returncode == 0, r.stderr
    info = json.loads(r.stdout)                # stdout is the JSON and nothing else
    assert set(info) == {"loops", "vertices", "particles", "springs", "dt", "substeps", "bones",
                         "ratios", "layers"}
    assert info["particles"] == 2 * info["vertices"]
    assert info["dt"] * info["substeps"] == pytest.approx(1 / 30.0)
    assert info["ratios"] == [0.35, 0.30, 0.35]                  # the default
    assert sum(info["layers"].values()) == info["vertices"]
    for name, share in zip(("tight", "floating", "loose"), info["ratios"]):
        assert abs(info["layers"][name] / info["vertices"] - share) <= 0.02


def test_info_ratios_sets_the_layers():
    r = run("info", "--json", "--scene", PREVIEW, "--ratios", "1,0,0")
    assert r.returncode == 0, r.stderr
    info = json.loads(r.stdout)
    assert info["layers"] == {"tight": info["vertices"], "floating": 0, "loose": 0}


@pytest.mark.parametrize("value", ["0.5,0.5,0.5", "0.5,0.5", "a,b,c", "-0.2,0.6,0.6", "nan,0,1"])
def test_bad_ratios_exit_2_naming_the_flag(value):
    r = run("info", "--scene", PREVIEW, "--ratios", value)
    assert r.returncode == 2
    assert r.stderr.count("\n") == 1 and "--ratios" in r.stderr and "Traceback" not in r.stderr


@pytest.mark.parametrize("name, frames", [("clip.mp4", 6), ("clip.gif", 4), ("frames", 3)])
def test_export_has_the_requested_frames_and_size(tmp_path, name, frames):
    import imageio.v3 as iio
    out = tmp_path / name
    r = run("export", "--scene", PREVIEW, "--frames", str(frames), "--size", "160x120",
            "--out", str(out))
    assert r.returncode == 0, r.stderr
    if out.is_dir():
        imgs = sorted(out.glob("*.png"))
        assert len(imgs) == frames
        shapes = {iio.imread(p).shape[:2] for p in imgs}
    else:
        video = iio.imread(out)
        assert len(video) == frames
        shapes = {video.shape[1:3]}
    assert shapes == {(120, 160)}
    assert not list(tmp_path.glob(".*partial*"))          # no temporary left behind


BAD_SCENE = "[gauge]\nwale_spacing = -0.01\n"


@pytest.mark.parametrize("args, needle", [
    (["--scene", "{bad}"], "gauge.wale_spacing"),
    (["--scene", "{missing}"], "no such file"),
    (["--motion", "dance"], "dance"),
    (["--size", "12x7"], "--size"),
    (["--frames", "-3"], "--frames"),
    (["--arch", "tpu"], "--arch"),
    (["--out", "{nofolder}/x.mp4"], "does not exist"),
    (["--out", "{tmp}/x.avi"], "unknown output format"),
])
def test_bad_input_exits_2_with_one_line_and_no_output(tmp_path, args, needle):
    bad = tmp_path / "bad.toml"
    bad.write_text(BAD_SCENE)
    subs = {"bad": str(bad), "missing": str(tmp_path / "none.toml"),
            "nofolder": str(tmp_path / "no" / "such"), "tmp": str(tmp_path)}
    args = [a.format(**subs) for a in args]
    out = tmp_path / "x.mp4"
    full = ["export"] + args + ([] if "--out" in args else ["--out", str(out)])
    r = run(*full)
    assert r.returncode == 2
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("knitsim: error: "), r.stderr
    assert needle in lines[0]
    assert "Traceback" not in r.stderr
    assert not out.exists() and not (tmp_path / "x.avi").exists()


def test_yarn_export_has_the_documented_layout(tmp_path):
    out = tmp_path / "y.npz"
    r = run("yarn", "--scene", PREVIEW, "--pattern", "rib1x1", "--out", str(out))
    assert r.returncode == 0, r.stderr
    d = np.load(out)
    P = len(d["points"])
    assert d["points"].shape == (P, 3) and d["points"].dtype == np.float32
    start = d["yarn_start"]
    assert start.dtype == np.int64 and start[0] == 0 and start[-1] == P
    assert np.all(np.diff(start) > 0)
    assert d["loop_id"].shape == (P,) and d["loop_id"].dtype == np.int32
    assert d["stitch"].dtype == np.uint8 and set(np.unique(d["stitch"])) == {0, 1}   # knit, purl
    assert float(d["radius"]) == pytest.approx(0.5 * 0.004)                         # preview d/2
    assert d["gauge"].tolist() == pytest.approx([0.0152, 0.020, 0.006, 0.004])


def test_mesh_export_loads_back(tmp_path):
    import trimesh
    out = tmp_path / "surface.obj"
    r = run("mesh", "--scene", PREVIEW, "--what", "surface", "--out", str(out))
    assert r.returncode == 0, r.stderr
    m = trimesh.load(out, process=False)
    info = json.loads(run("info", "--json", "--scene", PREVIEW).stdout.strip().splitlines()[-1])
    assert len(m.vertices) == info["vertices"]


@pytest.mark.parametrize("chart, where", [("kkx\n", ":1:3:"), ("kk\nk\n", ":2:"),
                                          ("k<<<\n", ":1:2:"), ("# only a comment\n", ":")])
def test_bad_chart_exits_2_with_file_line_col(tmp_path, chart, where):
    p = tmp_path / "c.txt"
    p.write_text(chart)
    r = run("yarn", "--scene", PREVIEW, "--pattern", str(p), "--out", str(tmp_path / "y.npz"))
    assert r.returncode == 2
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith(f"knitsim: error: {p}{where}"), r.stderr
    assert not (tmp_path / "y.npz").exists()


def test_ctrl_c_during_an_export_leaves_no_file(tmp_path):
    import signal
    import time
    out = tmp_path / "clip.mp4"
    env = dict(os.environ, TI_SKIP_VERSION_CHECK="ON", KNITSIM_PROGRESS="0")
    env.pop("DISPLAY", None)
    p = subprocess.Popen([sys.executable, str(ROOT / "main.py"), "export", "--scene", PREVIEW,
                          "--frames", "2000", "--size", "160x120", "--out", str(out)],
                         cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    deadline = time.time() + 120
    while time.time() < deadline and not list(tmp_path.glob(".*partial*")):
        time.sleep(0.2)                          # wait until frames are being written
    time.sleep(1.0)
    p.send_signal(signal.SIGINT)
    _, err = p.communicate(timeout=120)
    assert p.returncode == 130, err
    assert "Traceback" not in err
    assert list(tmp_path.iterdir()) == []        # neither the video nor its temporary


def test_bench_core_measures_ours_and_the_peer_in_one_run(tmp_path):
    r = run("bench", "--suite", "core", "--scene", PREVIEW, "--frames", "3", "--out", str(tmp_path))
    assert r.returncode == 0, r.stderr
    b = json.loads((tmp_path / "bench.json").read_text())
    core, peer = b["core"], b["peer"]
    for rec in (core, peer):
        assert {"particles", "springs", "substeps", "ms_per_frame", "ns_per_particle_substep"} <= set(rec)
    # ns per particle-substep is the frame time spread over particles x substeps
    assert core["ns_per_particle_substep"] == pytest.approx(
        core["ms_per_frame"] * 1e6 / (core["particles"] * core["substeps"]), rel=1e-9)
    assert peer["ns_per_particle_substep"] == pytest.approx(
        peer["ms_per_frame"] * 1e6 / (peer["particles"] * peer["substeps"]), rel=1e-9)
    assert abs(peer["particles"] - core["particles"]) <= 2 * peer["n"]   # n x n ~ ours
    assert b["ratio_core_over_peer"] == pytest.approx(
        core["ns_per_particle_substep"] / peer["ns_per_particle_substep"])
    assert b["yarn"]["ms_per_frame"] > 0 and b["yarn"]["loops"] == core["loops"]
