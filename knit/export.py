"""Headless export: frames to mp4 (H.264 via imageio-ffmpeg), gif or a folder of png.

Written under a temporary name beside the target and renamed at the end, so a
failed or interrupted export never leaves a partial file at the target path.
"""
from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path

import numpy as np

FORMATS = (".mp4", ".gif")


class OutputError(ValueError):
    """A bad output path; str() is the one-line message."""


def output_kind(path: Path) -> str:
    """'mp4', 'gif' or 'png' (a folder: an existing folder, a path without a
    suffix, or one ending in /)."""
    s = path.suffix.lower()
    if s in FORMATS and not path.is_dir():
        return s[1:]
    if s == "" or str(path).endswith(os.sep) or path.is_dir():
        return "png"
    raise OutputError(f"{path}: unknown output format '{s}' (use .mp4, .gif or a folder for png)")


def _check_parent(path: Path, create_parent: bool) -> None:
    """The folder `path` goes into exists (or is created), is a folder, is writable."""
    parent = path.parent if path.parent != Path("") else Path(".")
    if not parent.exists():
        if create_parent:
            parent.mkdir(parents=True, exist_ok=True)
        else:
            raise OutputError(f"{path}: folder {parent} does not exist")
    if not parent.is_dir():
        raise OutputError(f"{path}: {parent} is not a folder")
    if not os.access(parent, os.W_OK):
        raise OutputError(f"{path}: no permission to write in {parent}")


def check_output(path: Path, create_parent: bool = False) -> None:
    """Fail early (before any simulation) on a path we could not write."""
    _check_parent(path, create_parent)
    if path.resolve() in (Path.cwd().resolve(), Path.cwd().resolve().parent) or path.name in ("", ".", ".."):
        raise OutputError(f"{path}: name a file or a new folder, not the current folder")
    if path.is_dir():
        others = [p.name for p in path.iterdir() if not (p.name.startswith("frame_") and p.suffix == ".png")]
        if others:
            raise OutputError(f"{path}: folder exists and holds other files ({others[0]}); "
                              "name a new or empty folder")
    elif path.exists() and output_kind(path) == "png":
        raise OutputError(f"{path}: exists and is not a folder")


def check_file_output(path: Path, create_parent: bool = False) -> None:
    """Fail early on a single file we could not write (a screenshot, a log);
    an existing file is replaced."""
    path = Path(path)
    _check_parent(path, create_parent)
    if path.is_dir():
        raise OutputError(f"{path}: is a folder, not a file")


def atomic_write(out: Path, write) -> None:
    """write(tmp) to a temporary beside `out` (same suffix, so writers that go
    by it still work), then rename: no partial file at `out`, ever. The
    temporary's name is unique, so processes writing the same file at once
    (two test workers caching one build) never write into each other's."""
    out = Path(out)
    fd, name = tempfile.mkstemp(prefix=f".{out.name}.", suffix=f".partial{out.suffix}",
                                dir=out.parent)
    os.close(fd)
    tmp = Path(name)
    try:
        write(tmp)
        os.replace(tmp, out)
    finally:
        if tmp.exists():
            tmp.unlink()


class FrameWriter:
    """Context manager: `write(img (H,W,3) uint8)` per frame; commits on success."""

    def __init__(self, path: Path, fps: float, size: tuple[int, int]):
        self.path, self.fps, self.size = Path(path), float(fps), size
        self.kind = output_kind(self.path)
        name = self.path.name.rstrip(os.sep) or "frames"
        suffix = "" if self.kind == "png" else self.path.suffix
        self.tmp = self.path.with_name(f".{name}.partial{suffix}")
        self.count = 0
        self._writer = None

    def __enter__(self):
        self._cleanup()
        if self.kind == "png":
            self.tmp.mkdir()
        elif self.kind == "mp4":
            import imageio_ffmpeg
            w, h = self.size
            self._writer = imageio_ffmpeg.write_frames(
                str(self.tmp), (w, h), fps=self.fps, codec="libx264", pix_fmt_out="yuv420p",
                quality=8, macro_block_size=2, ffmpeg_log_level="error")
            self._writer.send(None)
        else:
            self._frames = []
        return self

    def write(self, img: np.ndarray) -> None:
        if not np.isfinite(img).all():
            raise ValueError("refusing to write a frame with non-finite pixels")
        img = np.ascontiguousarray(img)
        if self.kind == "png":
            import imageio.v3 as iio
            iio.imwrite(self.tmp / f"frame_{self.count:05d}.png", img)
        elif self.kind == "mp4":
            self._writer.send(img)
        else:
            self._frames.append(img)
        self.count += 1

    def __exit__(self, exc_type, exc, tb):
        try:
            if self.kind == "mp4" and self._writer is not None:
                self._writer.close()
            if exc_type is None and self.kind == "gif":
                import imageio.v3 as iio
                iio.imwrite(self.tmp, np.stack(self._frames), duration=1000.0 / self.fps, loop=0)
        except BaseException:
            self._cleanup()
            raise
        if exc_type is not None:
            self._cleanup()
            return False
        try:
            if self.path.is_dir():         # checked before: holds only frame_*.png
                shutil.rmtree(self.path)
            os.replace(self.tmp, self.path)
        except BaseException:
            self._cleanup()
            raise
        return False

    def _cleanup(self):
        if self.tmp.is_dir():
            shutil.rmtree(self.tmp, ignore_errors=True)
        elif self.tmp.exists():
            self.tmp.unlink()
