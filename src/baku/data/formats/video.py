"""MP4 decode and encode through an ffmpeg binary (the one imageio-ffmpeg ships, else ``ffmpeg`` on PATH).

Why a subprocess and not PyAV/torchcodec: imageio-ffmpeg's wheel bundles a static ffmpeg with
AV1 (libdav1d, SVT-AV1) and H.264, installs without touching torch, and a pipe of raw RGB
frames costs one copy. Measured on the 2-core build machine at 128x128: SVT-AV1 encodes
~1,100 frames/s and decoding runs ~3,000 frames/s, so video is not the bottleneck.
"""

from __future__ import annotations

import functools
import os
import re
import shutil
import subprocess
from pathlib import Path

import numpy as np

from baku.data.store import DatasetError


def ffmpeg_exe() -> str:
    """Path of an ffmpeg binary; DatasetError naming the fix when there is none."""
    try:
        import imageio_ffmpeg

        return imageio_ffmpeg.get_ffmpeg_exe()
    except (ImportError, RuntimeError):
        pass
    exe = shutil.which("ffmpeg")
    if exe:
        return exe
    raise DatasetError("video features need ffmpeg: pip install imageio-ffmpeg "
                       "(or export with --image-format png)")


def _env() -> dict:
    # SVT-AV1 prints its banner on stderr whatever ffmpeg's log level; keep only its errors.
    return {**os.environ, "SVT_LOG": "1"}


def read_frames(path: str | Path, start_s: float, count: int, fps: float) -> np.ndarray:
    """``count`` frames from ``start_s`` seconds on: uint8[count, H, W, 3] (RGB).

    Seeks half a frame early so a frame whose timestamp rounds to just below ``start_s`` is kept;
    ffmpeg's input seek is frame-accurate when decoding (it decodes from the previous keyframe).

    A damaged file is a DatasetError, never frozen frames: ffmpeg exits 0 on a corrupt packet,
    prints the decode error and (in its default constant-frame-rate output) repeats the previous
    frame in place of the lost one. So frames pass through untouched (``-fps_mode passthrough``),
    decoding stops at the episode's end time (``-t``: a lost frame cannot be made up by the next
    episode's first frame in a shared file), any decode error on stderr fails, and the frame count
    must be exactly ``count``.
    """
    path = Path(path)
    if not path.exists():
        raise DatasetError(f"{path}: video file is missing")
    size = _video_size(str(path), path.stat().st_mtime_ns)
    seek = max(0.0, float(start_s) - 0.5 / fps)
    # After the seek, episode frame k is at (start_s - seek) + k / fps: the span ends a quarter frame
    # after frame count-1, so it keeps k = 0 .. count-1 and stops before the next episode's first frame.
    span = (float(start_s) - seek) + (count - 0.5) / fps + 0.25 / fps
    res = _decode(path, seek, span, count)
    err = res.stderr.decode(errors="replace").strip()
    if res.returncode != 0:
        raise DatasetError(f"{path}: ffmpeg could not decode it: {err[-300:]}")
    if err:
        first = err.splitlines()[0]
        raise DatasetError(f"{path}: damaged video: ffmpeg reported decode errors from t={start_s:.3f}s "
                           f"({len(err.splitlines())} lines; first: {first[:200]})")
    w, h = size
    n = len(res.stdout) // (w * h * 3)
    if n != count:
        raise DatasetError(f"{path}: has {n} frames from t={start_s:.3f}s to the episode's end, the episode needs "
                           f"{count} (a damaged or short video)")
    return np.frombuffer(res.stdout, np.uint8, count * h * w * 3).reshape(count, h, w, 3).copy()


def _decode(path: Path, seek: float, span: float, count: int) -> subprocess.CompletedProcess:
    def cmd(fps_mode: list[str]) -> list[str]:
        return [ffmpeg_exe(), "-nostdin", "-loglevel", "error", "-ss", f"{seek:.6f}", "-i", str(path),
                "-t", f"{span:.6f}", "-frames:v", str(count), *fps_mode, "-f", "rawvideo", "-pix_fmt", "rgb24", "-"]

    res = subprocess.run(cmd(["-fps_mode", "passthrough"]), capture_output=True, env=_env())
    if res.returncode != 0 and b"fps_mode" in res.stderr:  # ffmpeg < 5.1 spells it -vsync
        res = subprocess.run(cmd(["-vsync", "passthrough"]), capture_output=True, env=_env())
    return res


@functools.lru_cache(maxsize=64)
def _video_size(path: str, _mtime: int) -> tuple[int, int]:
    """(width, height) of the first video stream, from ffmpeg's stream summary (cached per file version)."""
    text = subprocess.run([ffmpeg_exe(), "-hide_banner", "-i", path], capture_output=True, text=True,
                          env=_env()).stderr
    for line in text.splitlines():
        if "Video:" in line:
            m = re.search(r"(\d{2,5})x(\d{2,5})", line.split("Video:", 1)[1])
            if m:
                return int(m.group(1)), int(m.group(2))
    raise DatasetError(f"{path}: no video stream found")


class VideoWriter:
    """Append uint8[T, H, W, 3] frames to one mp4 (several episodes back to back, as LeRobot v3 does).

    ``codec`` is an ffmpeg encoder (libsvtav1 = LeRobot's default "av1", libx264 = "h264");
    ``gop`` = keyframe interval (LeRobot uses 2 so random access decodes at most one extra frame).
    """

    def __init__(self, path: str | Path, fps: float, width: int, height: int, codec: str = "libsvtav1",
                 crf: int = 30, gop: int = 2, pix_fmt: str = "yuv420p"):
        self.path, self.frames = Path(path), 0
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.size = (width, height)
        cmd = [ffmpeg_exe(), "-nostdin", "-y", "-loglevel", "error", "-f", "rawvideo", "-pix_fmt", "rgb24",
               "-s", f"{width}x{height}", "-r", f"{fps}", "-i", "-", "-c:v", codec, "-pix_fmt", pix_fmt,
               "-g", str(gop), "-crf", str(crf), str(self.path)]
        self._proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stderr=subprocess.PIPE, env=_env())

    def write(self, frames: np.ndarray) -> None:
        if frames.shape[1:] != (self.size[1], self.size[0], 3):
            raise DatasetError(f"{self.path}: frames of shape {frames.shape[1:]} in a {self.size} video")
        try:
            self._proc.stdin.write(np.ascontiguousarray(frames, dtype=np.uint8).tobytes())
        except BrokenPipeError:
            self.close()  # raises with ffmpeg's message
        self.frames += len(frames)

    def bytes_written(self) -> int:
        return self.path.stat().st_size if self.path.exists() else 0

    def close(self) -> None:
        if self._proc.stdin and not self._proc.stdin.closed:
            try:
                self._proc.stdin.close()
            except BrokenPipeError:
                pass
        err = self._proc.stderr.read().decode(errors="replace") if self._proc.stderr else ""
        if self._proc.wait() != 0:
            raise DatasetError(f"{self.path}: ffmpeg failed to encode: {err[-300:]}")
