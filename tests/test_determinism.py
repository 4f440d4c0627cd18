"""Determinism (issue 8 part 7): the same scene, motion, seed and arch give
byte-identical `yarn` exports from run to run, whether the layers'
calibration is computed (a fresh KNITSIM_CACHE) or read back (a warm one)."""
import os
import subprocess
import sys
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PREVIEW = str(ROOT / "assets" / "scenes" / "preview.toml")


def _yarn(out: Path, cache: Path):
    env = dict(os.environ, TI_SKIP_VERSION_CHECK="ON", KNITSIM_PROGRESS="0",
               KNITSIM_CACHE=str(cache))
    env.pop("DISPLAY", None)
    r = subprocess.run([sys.executable, str(ROOT / "main.py"), "yarn", "--scene", PREVIEW,
                        "--arch", "cpu", "--frame", "5", "--out", str(out)],
                       cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    return out.read_bytes()


def test_yarn_export_is_byte_identical_with_a_fresh_and_a_warm_cache(tmp_path):
    cache = tmp_path / "cache"
    fresh = _yarn(tmp_path / "a.npz", cache)              # calibrates, writes the cache
    assert len(list(cache.glob("calibration-*.npz"))) == 1
    warm = _yarn(tmp_path / "b.npz", cache)               # reads the calibration back
    assert fresh == warm
    # nothing in the archive depends on the clock (numpy's zip entries carry 1980-01-01)
    with zipfile.ZipFile(tmp_path / "a.npz") as z:
        assert {i.date_time for i in z.infolist()} == {(1980, 1, 1, 0, 0, 0)}
