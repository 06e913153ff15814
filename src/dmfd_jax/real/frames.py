"""Frame sources: a folder of images (replay) or a camera through OpenCV (the optional ``real``
extra). Each is an iterator of uint8 RGB frames [H, W, 3]."""

from __future__ import annotations

import os
from collections.abc import Iterator

import numpy as np

IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".bmp")


def folder_frames(path: str) -> Iterator[np.ndarray]:
    """The images of a folder in name order (a logged run's ``frames/`` replays it)."""
    if not os.path.isdir(path):
        raise ValueError(f"frames folder {path!r} does not exist")
    names = sorted(n for n in os.listdir(path) if n.lower().endswith(IMAGE_EXTENSIONS))
    if not names:
        raise ValueError(f"frames folder {path!r} holds no {'/'.join(IMAGE_EXTENSIONS)} images")
    import imageio.v3 as iio

    for n in names:
        img = np.asarray(iio.imread(os.path.join(path, n)))
        if img.ndim == 2:
            img = np.repeat(img[..., None], 3, -1)
        yield np.ascontiguousarray(img[..., :3])


def camera_frames(device: int = 0) -> Iterator[np.ndarray]:
    """Frames of an OpenCV camera (``pip install dmfd_jax[real]``), converted BGR -> RGB."""
    try:
        import cv2
    except ImportError as err:
        raise ValueError("a camera source needs OpenCV: pip install 'dmfd_jax[real]'") from err
    cap = cv2.VideoCapture(int(device))
    if not cap.isOpened():
        raise ValueError(f"camera {device} could not be opened")
    try:
        while True:
            ok, bgr = cap.read()
            if not ok:
                return
            yield np.ascontiguousarray(bgr[..., ::-1])
    finally:
        cap.release()


__all__ = ["folder_frames", "camera_frames", "IMAGE_EXTENSIONS"]
