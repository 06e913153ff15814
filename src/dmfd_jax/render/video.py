"""Write frame sequences (uint8 [T, H, W, 3]) to GIF or MP4 files on the host.

Videos are rendered larger than observations: ``render(scene, camera, VIDEO_SIZE, VIDEO_SIZE,
supersample=2)`` per step, then one env's frames stacked along time.
"""

from __future__ import annotations

import os

import numpy as np

VIDEO_SIZE = 256  # default video frame height and width (px)


def _frames(frames) -> np.ndarray:
    f = np.asarray(frames)
    if f.ndim != 4 or f.shape[-1] not in (3, 4) or f.shape[0] < 1:
        raise ValueError(f"frames must have shape [T, H, W, 3], got {f.shape}")
    if f.dtype != np.uint8:
        raise TypeError(f"frames must be uint8, got {f.dtype}")
    return f


def _fps(fps) -> float:
    if not float(fps) > 0:
        raise ValueError(f"fps must be > 0, got {fps}")
    return float(fps)


def write_gif(frames, path: str | os.PathLike, fps: float = 12.5) -> str:
    """Looping GIF at ``fps`` frames/s (default 12.5: one frame per env step of 0.08 s).

    GIF stores frame durations in 10 ms units, so fps is rounded to that resolution."""
    import imageio.v3 as iio

    f = _frames(frames)
    path = os.fspath(path)
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    iio.imwrite(path, f[..., :3], extension=".gif", duration=1000.0 / _fps(fps), loop=0)
    return path


def write_mp4(frames, path: str | os.PathLike, fps: float = 12.5, quality: int = 8) -> str:
    """H.264 MP4 through imageio's ffmpeg plugin (needs the ``imageio-ffmpeg`` package).

    Frames are padded to even height/width (yuv420p needs it) by repeating the last row/col."""
    try:
        import imageio.v2 as iio2
        import imageio_ffmpeg  # noqa: F401
    except ImportError as err:  # pragma: no cover - depends on the install
        raise RuntimeError("write_mp4 needs the imageio-ffmpeg package: pip install imageio-ffmpeg "
                           "(or use write_gif)") from err
    f = _frames(frames)[..., :3]
    pad_h, pad_w = f.shape[1] % 2, f.shape[2] % 2
    if pad_h or pad_w:
        f = np.pad(f, ((0, 0), (0, pad_h), (0, pad_w), (0, 0)), mode="edge")
    path = os.fspath(path)
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    # macro_block_size=1: keep small frames (32 x 32) at their size instead of resizing to 16s
    with iio2.get_writer(path, fps=_fps(fps), codec="libx264", quality=quality,
                         pixelformat="yuv420p", macro_block_size=1) as writer:
        for frame in f:
            writer.append_data(frame)
    return path


__all__ = ["write_gif", "write_mp4", "VIDEO_SIZE"]
