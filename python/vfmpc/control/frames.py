"""Pixel coordinates, camera frames and the 2x3 affine maps between frames, shared by the
pixel trackers (``vfmpc.control.tracking``, ``vfmpc.control.tracking_v1``)."""
from __future__ import annotations

import numpy as np

__all__ = ["rescale_pixels", "check_pixels", "check_rgb", "apply_affine", "compose_affine", "IDENTITY"]


def rescale_pixels(pixels: np.ndarray, from_size: int, to_size: int) -> np.ndarray:
    """Convert (row, col) pixel coordinates between square resolutions of the same camera.

    With pixel centres on integers, pixel ``i`` covers ``[i - 0.5, i + 0.5)``, so the
    continuous image coordinate is ``p + 0.5`` and scales by ``to_size / from_size``.
    """
    pixels = np.asarray(pixels, dtype=np.float64)
    if from_size == to_size:
        return pixels.copy()
    return (pixels + 0.5) * (to_size / from_size) - 0.5


def check_pixels(pixels: np.ndarray) -> np.ndarray:
    """Designated pixels as float64 ``[P, 2]`` (row, col); a wrong shape or a non-finite
    pixel raises ``ValueError`` naming it."""
    pixels = np.asarray(pixels, dtype=np.float64)
    if pixels.ndim != 2 or pixels.shape[1] != 2:
        raise ValueError(f"pixels: expected float [P, 2] (row, col), got shape {pixels.shape}")
    bad = np.flatnonzero(~np.all(np.isfinite(pixels), axis=1))
    if bad.size:
        i = int(bad[0])
        raise ValueError(f"pixels[{i}]: {pixels[i].tolist()} is not finite")
    return pixels


def check_rgb(image: np.ndarray) -> np.ndarray:
    image = np.asarray(image)
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise ValueError(f"frame: expected uint8 [h, w, 3], got {image.dtype} {image.shape}")
    return image


def apply_affine(transform: np.ndarray, points: np.ndarray) -> np.ndarray:
    """A 2x3 affine transform applied to (x, y) points ``[N, 2]``."""
    return points @ transform[:, :2].T + transform[:, 2]


def compose_affine(outer: np.ndarray, inner: np.ndarray) -> np.ndarray:
    """2x3 transform of ``outer(inner(x))``."""
    a = np.vstack([outer, [0.0, 0.0, 1.0]]) @ np.vstack([inner, [0.0, 0.0, 1.0]])
    return a[:2]


IDENTITY = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
