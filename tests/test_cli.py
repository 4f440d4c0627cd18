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


def test_bench_layers_times_the_hybrid_against_full_physics_on_the_same_mesh(tmp_path):
    """bench --suite layers: the record's counts follow the division (physical
    particles = both layers of the tight and loose vertices, proportions within
    2 %), and the hybrid's stage means add up to about its median frame: the
    kernels are compiled before the timed frames (HybridLayers.warm_up), so no
    compile lands in a mean."""
    r = run("bench", "--suite", "layers", "--scene", PREVIEW, "--frames", "6", "--out", str(tmp_path))
    assert r.returncode == 0, r.stderr
    b = json.loads((tmp_path / "bench_layers.json").read_text())
    full, hyb = b["full"], b["hybrid"]
    c = hyb["layers"]
    assert c["tight"] + c["floating"] + c["loose"] == b["vertices"]
    for share, name in zip(b["ratios"], ("tight", "floating", "loose")):
        assert abs(c[name] / b["vertices"] - share) <= 0.02
    assert hyb["physical_particles"] == 2 * (c["tight"] + c["loose"])
    assert full["particles"] == hyb["particles"] == 2 * b["vertices"]
    assert hyb["substeps"] >= full["substeps"]          # self-collision only stiffens the bound
    stages = sum(hyb["stages_ms"].values())
    assert 0.5 * hyb["ms_per_frame"] < stages < 1.5 * hyb["ms_per_frame"]
    assert b["ratio_hybrid_over_full"] > 0


def test_bench_core_measures_ours_and_the_peer_in_one_run(tmp_path):
    """Ours and the peer timed in pairs (knit.bench.measure_pairs): each side's
    record is its fastest batch, spread over particles x substeps; the ratio is
    fastest over fastest; each pair's ratio is its own two times; the medians
    are the pairs' medians and no faster than the fastest."""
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
    assert 1 <= peer["substeps_per_batch"] <= 4 * core["substeps"]  # a batch as long as a frame
    assert b["ratio_core_over_peer"] == pytest.approx(
        core["ns_per_particle_substep"] / peer["ns_per_particle_substep"])
    rounds = b["rounds"]
    assert len(rounds) == core["pairs"] == 3
    for q in rounds:
        assert q["ratio"] == pytest.approx(
            q["core_ns_per_particle_substep"] / q["peer_ns_per_particle_substep"])
        assert q["core_ns_per_particle_substep"] == pytest.approx(
            q["core_ms_per_frame"] * 1e6 / (core["particles"] * core["substeps"]))
        assert q["peer_ns_per_particle_substep"] == pytest.approx(
            q["peer_ms_per_batch"] * 1e6 / (peer["particles"] * peer["substeps_per_batch"]))
    for rec, key in ((core, "core_ns_per_particle_substep"), (peer, "peer_ns_per_particle_substep")):
        times = [q[key] for q in rounds]
        assert rec["ns_per_particle_substep"] == pytest.approx(min(times))
        assert rec["ns_per_particle_substep_median"] == pytest.approx(float(np.median(times)))
    assert core["ms_per_frame_median"] == pytest.approx(
        float(np.median([q["core_ms_per_frame"] for q in rounds])))
    assert b["ratio_pairs_median"] == pytest.approx(float(np.median([q["ratio"] for q in rounds])))
    assert b["yarn"]["ms_per_frame"] > 0 and b["yarn"]["loops"] == core["loops"]


def test_peer_process_reports_a_failed_start():
    """The peer's child process failing (here: an arch Taichi does not have) is an
    error naming the peer and the child's last line, not a hang on its pipe."""
    from knit.bench import PeerProcess
    with pytest.raises(RuntimeError, match="peer benchmark failed.*no_such_arch"):
        PeerProcess(100, "no_such_arch")


# -- bad input, every class (issue 8 part 6): exit 2, one line naming the file or option
# and what is wrong, no traceback, nothing written. In-process (knit.cli.main), since
# every one of these fails before Taichi starts; the subprocess tests above cover the
# same path through main.py.

MOTION_OK = "duration = 1.0\n[[key]]\nt = 0.0\n"


def _bad_input_files(tmp_path):
    files = {
        "syntax.toml": "[gauge\nwale_spacing = 0.01\n",
        "unknown.toml": "[gauge]\nwale_spacin = 0.01\n",
        "type.toml": "[gauge]\nwale_spacing = \"wide\"\n",
        "range.toml": "[simulation]\nsafety = 3.0\n",
        "vector.toml": "[render]\nbackground = [1, 2]\n",
        "nonutf8.toml": b"name = \"\xff\"\n",
        "m_syntax.toml": "duration = \n",
        "m_bone.toml": MOTION_OK + "elbow_l = [0, 0, 0]\n",
        "m_nokey.toml": "duration = 1.0\n",
        "m_order.toml": MOTION_OK + "[[key]]\nt = 0.0\n",
        "m_t.toml": "duration = 1.0\n[[key]]\nt = 1.5\n",
        "c_binary.txt": b"kk\x00k\n",
        "c_letter.txt": "kpz\n",
        "afile": "not a folder\n",
    }
    for name, text in files.items():
        p = tmp_path / name
        p.write_bytes(text) if isinstance(text, bytes) else p.write_text(text)
    (tmp_path / "adir.toml").mkdir()
    return {k.replace(".", "_"): str(tmp_path / k) for k in list(files) + ["adir.toml"]} | {
        "tmp": str(tmp_path), "missing": str(tmp_path / "none" / "such")}


BAD_INPUT = [
    # scene files: syntax, unknown keys, types, ranges, not a file, not text, unreadable
    (["info", "--scene", "{syntax_toml}"], "{syntax_toml}: TOML syntax"),
    (["info", "--scene", "{unknown_toml}"], "gauge.wale_spacin: unknown key"),
    (["info", "--scene", "{type_toml}"], "gauge.wale_spacing: expected a number"),
    (["info", "--scene", "{range_toml}"], "simulation.safety: must be <= 1"),
    (["info", "--scene", "{vector_toml}"], "render.background: expected a list of 3"),
    (["info", "--scene", "{nonutf8_toml}"], "not a UTF-8"),
    (["info", "--scene", "{adir_toml}"], "is a directory"),
    (["info", "--scene", "{afile}/x.toml"], "{afile}/x.toml: cannot read"),
    (["info", "--scene", "{missing}.toml"], "no such file"),
    # motion files
    (["info", "--scene", PREVIEW, "--motion", "{m_syntax_toml}"], "{m_syntax_toml}: TOML syntax"),
    (["info", "--scene", PREVIEW, "--motion", "{m_bone_toml}"], "key[0].elbow_l: unknown bone"),
    (["info", "--scene", PREVIEW, "--motion", "{m_nokey_toml}"], "no keyframes"),
    (["info", "--scene", PREVIEW, "--motion", "{m_order_toml}"], "key[1].t: must be greater"),
    (["info", "--scene", PREVIEW, "--motion", "{m_t_toml}"], "key[0].t: must be in [0"),
    (["info", "--scene", PREVIEW, "--motion", "{missing}.toml"], "no such motion file"),
    (["info", "--scene", PREVIEW, "--motion", "{afile}/x.toml"], "cannot read"),
    # charts
    (["yarn", "--scene", PREVIEW, "--pattern", "{c_binary_txt}", "--out", "{tmp}/y.npz"],
     "{c_binary_txt}:1:3: not a text file"),
    (["yarn", "--scene", PREVIEW, "--pattern", "{c_letter_txt}", "--out", "{tmp}/y.npz"],
     "{c_letter_txt}:1:3: unknown stitch 'z'"),
    (["yarn", "--scene", PREVIEW, "--pattern", "argyle", "--out", "{tmp}/y.npz"],
     "argyle:1:1: no such chart file or pattern name"),
    (["yarn", "--scene", PREVIEW, "--pattern", "{missing}.txt", "--out", "{tmp}/y.npz"],
     "no such chart file"),
    # output paths: a missing folder, a folder that is a file, a wrong kind
    (["yarn", "--scene", PREVIEW, "--out", "{missing}/y.npz"], "does not exist"),
    (["yarn", "--scene", PREVIEW, "--out", "{afile}/y.npz"], "is not a folder"),
    (["yarn", "--scene", PREVIEW, "--out", "{tmp}/y.obj"], "the yarn export is an .npz"),
    (["mesh", "--scene", PREVIEW, "--out", "{tmp}/m.stl"], "unknown mesh format"),
    (["mesh", "--scene", PREVIEW, "--out", "{afile}/m.obj"], "is not a folder"),
    (["export", "--scene", PREVIEW, "--out", "{afile}/v.mp4"], "is not a folder"),
    (["bench", "--scene", PREVIEW, "--out", "{afile}"], "exists and is not a folder"),
    (["stability", "--out", "{afile}"], "exists and is not a folder"),
    (["stability", "--out", "{missing}/deeper"], "does not exist"),
    # command-line values
    (["export", "--scene", PREVIEW, "--size", "640"], "--size"),
    (["export", "--scene", PREVIEW, "--size", "641x480"], "must be even"),
    (["export", "--scene", PREVIEW, "--size", "99999x480"], "out of range"),
    (["export", "--scene", PREVIEW, "--frames", "0"], "--frames"),
    (["export", "--scene", PREVIEW, "--frames", "1.5"], "expected a whole number"),
    (["export", "--scene", PREVIEW, "--fps", "0"], "--fps"),
    (["export", "--scene", PREVIEW, "--yarn-budget", "lots"], "--yarn-budget"),
    (["yarn", "--scene", PREVIEW, "--frame", "-1", "--out", "{tmp}/y.npz"], "--frame"),
    (["info", "--scene", PREVIEW, "--substeps", "0"], "--substeps"),
    (["info", "--scene", PREVIEW, "--ratios", "0.2,0.2,0.2"], "must sum to 1"),
    (["info", "--scene", PREVIEW, "--ratios", "1,0,0,0"], "expected three numbers"),
    (["info", "--scene", PREVIEW, "--arch", "metal"], "--arch"),
    (["info", "--scene", PREVIEW, "--view", "xray"], "unrecognized arguments"),
    (["stability", "--soak", "--soak-frames", "0", "--out", "{tmp}/st"], "--soak-frames"),
    (["stability", "--soak", "--soak-scene", "{range_toml}", "--out", "{tmp}/st"],
     "simulation.safety"),
    (["stability", "--no-map", "--out", "{tmp}/st"], "--no-map"),
    (["frobnicate"], "invalid choice"),
]


@pytest.mark.parametrize("argv, needle", BAD_INPUT, ids=[" ".join(a)[:60] for a, _ in BAD_INPUT])
def test_bad_input_of_every_class_exits_2_with_one_line(tmp_path, capsys, argv, needle):
    from knit.cli import main
    subs = _bad_input_files(tmp_path)
    before = sorted(p.name for p in tmp_path.iterdir())
    argv = [a.format(**subs) for a in argv]
    code = main(argv)
    out, err = capsys.readouterr()
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert code == 2, err
    assert len(lines) == 1 and lines[0].startswith("knitsim: error: "), err
    assert needle.format(**subs) in lines[0], lines[0]
    assert "Traceback" not in err
    assert sorted(p.name for p in tmp_path.iterdir()) == before        # nothing written


def test_cuda_without_a_device_is_a_usage_error(tmp_path, capsys):
    from knit.cli import _has_cuda, main
    if _has_cuda():
        pytest.skip("this machine has an NVIDIA device: --arch cuda is valid here")
    assert main(["info", "--scene", PREVIEW, "--arch", "cuda"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--arch: cuda is not available" in err


def test_unwritable_output_folder_exits_2(tmp_path, capsys):
    """Tests run as root, for whom chmod does not stop a write: as root, use a
    folder the kernel itself refuses (procfs's /proc/1); as anyone else, chmod."""
    from knit.cli import main
    if os.geteuid() == 0:
        folder = Path("/proc/1")
        if os.access(folder, os.W_OK):
            pytest.skip("root, and /proc/1 is writable here: no unwritable folder to try")
    else:
        folder = tmp_path / "ro"
        folder.mkdir()
        folder.chmod(0o500)
    assert main(["yarn", "--scene", PREVIEW, "--out", str(folder / "y.npz")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"no permission to write in {folder}" in err
    assert not (folder / "y.npz").exists()


def test_unreadable_scene_exits_2(tmp_path, capsys):
    from knit.cli import main
    if os.geteuid() == 0:
        pytest.skip("root reads a file whatever its mode (the path-through-a-file case "
                    "above covers a file that cannot be read)")
    p = tmp_path / "secret.toml"
    p.write_text("name = \"x\"\n")
    p.chmod(0)
    assert main(["info", "--scene", str(p)]) == 2
    assert "permission denied" in capsys.readouterr().err


def test_a_screenshot_or_log_may_replace_an_existing_file(tmp_path):
    from knit.export import OutputError, check_file_output
    shot = tmp_path / "shot.png"
    shot.write_bytes(b"old")
    check_file_output(shot)                                 # replaced, not refused
    with pytest.raises(OutputError, match="is a folder"):
        check_file_output(tmp_path)
    with pytest.raises(OutputError, match="does not exist"):
        check_file_output(tmp_path / "missing" / "shot.png")


def test_a_kernel_error_still_names_its_file_and_line(ti_cpu):
    """knit.taichi_setup.short_debug_info keeps the location of a compile error."""
    import taichi as ti
    from knit.taichi_setup import short_debug_info
    assert short_debug_info()

    @ti.kernel
    def broken() -> ti.i32:
        return undefined_name_here      # noqa: F821

    with pytest.raises(Exception) as e:
        broken()
    assert "test_cli.py" in str(e.value) and "broken" in str(e.value)


@pytest.mark.parametrize("var", ["KNITSIM_OPT_LEVEL", "KNITSIM_UNROLL"])
def test_a_bad_tuning_variable_exits_2_naming_it(var):
    env = dict(os.environ, TI_SKIP_VERSION_CHECK="ON", **{var: "fast"})
    r = subprocess.run([sys.executable, str(ROOT / "main.py"), "info", "--scene", PREVIEW],
                       cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 2 and r.stdout == ""
    assert r.stderr.count("\n") == 1 and var in r.stderr
    assert "Traceback" not in r.stderr
