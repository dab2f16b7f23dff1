"""The oblique camera: its pose per robot id and the pinhole model that matches MuJoCo's
renderer (ground truth for evaluation and the calibrated baselines only).

Pixel convention: ``(row, col)`` with ``(0, 0)`` the *centre* of the top-left pixel, rows
growing downwards, so a square image of ``size`` pixels spans ``[-0.5, size - 0.5]`` on each
axis and its optical centre is at ``((size - 1) / 2, (size - 1) / 2)``.
MuJoCo cameras look along their local -z axis with +y up and +x to the right.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# Nominal over-the-shoulder pose: behind the -y edge of the bin, looking down over it at
# about 48 degrees; chosen so the whole bin stays in view for every robot perturbation.
NOMINAL_POS = np.array([0.0, -0.48, 0.54])
NOMINAL_TARGET = np.array([0.0, -0.02, 0.0])
NOMINAL_FOVY_DEG = 43.0
# Per-robot perturbation ranges (uniform, +-).
POS_JITTER = 0.025          # metres, each axis
TARGET_JITTER = 0.015       # metres, x and y
AZIMUTH_JITTER_DEG = 6.0    # rotation of the whole rig about the table's z axis
ROLL_JITTER_DEG = 3.0
FOVY_JITTER_DEG = 2.5
_ROBOT_SEED_TAG = 0x70B07  # keeps robot poses independent of every other seeded stream


@dataclass(frozen=True)
class CameraPose:
    pos: np.ndarray        # (3,) world position
    rot: np.ndarray        # (3, 3) columns: camera x (right), y (up), z (backwards) in world
    fovy_deg: float

    @property
    def quat(self) -> np.ndarray:
        from vfmpc.sim.objects import mat_to_quat
        return mat_to_quat(self.rot)


def _look_at(pos: np.ndarray, target: np.ndarray, roll: float) -> np.ndarray:
    forward = target - pos
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, np.array([0.0, 0.0, 1.0]))
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    c, s = np.cos(roll), np.sin(roll)
    right, up = c * right + s * up, -s * right + c * up
    return np.stack([right, up, -forward], axis=1)


def robot_camera_pose(robot: int) -> CameraPose:
    """The camera pose of robot ``robot`` (deterministic; robot 0 is perturbed too)."""
    if isinstance(robot, bool) or not isinstance(robot, (int, np.integer)) or robot < 0:
        raise ValueError(f"robot: expected an integer >= 0, got {robot!r}")
    rng = np.random.default_rng(np.random.SeedSequence([_ROBOT_SEED_TAG, int(robot)]))
    azimuth = np.deg2rad(rng.uniform(-AZIMUTH_JITTER_DEG, AZIMUTH_JITTER_DEG))
    ca, sa = np.cos(azimuth), np.sin(azimuth)
    rot_z = np.array([[ca, -sa, 0.0], [sa, ca, 0.0], [0.0, 0.0, 1.0]])
    pos = rot_z @ NOMINAL_POS + rng.uniform(-POS_JITTER, POS_JITTER, size=3)
    target = NOMINAL_TARGET + np.array([*rng.uniform(-TARGET_JITTER, TARGET_JITTER, size=2), 0.0])
    roll = np.deg2rad(rng.uniform(-ROLL_JITTER_DEG, ROLL_JITTER_DEG))
    fovy = NOMINAL_FOVY_DEG + rng.uniform(-FOVY_JITTER_DEG, FOVY_JITTER_DEG)
    return CameraPose(pos=pos, rot=_look_at(pos, target, roll), fovy_deg=float(fovy))


def focal_length(fovy_deg: float, size: int) -> float:
    """Focal length in pixels of a square image of ``size`` pixels."""
    return 0.5 * size / np.tan(0.5 * np.deg2rad(fovy_deg))


def camera_matrix(pos: np.ndarray, rot: np.ndarray, fovy_deg: float, size: int) -> np.ndarray:
    """3x4 matrix P with P @ [x, y, z, 1] proportional to [col, row, 1] (OpenCV u, v order,
    the pixel-centre convention of this module)."""
    f = focal_length(fovy_deg, size)
    c = 0.5 * (size - 1)
    # OpenCV camera frame: x right, y down, z forward = MuJoCo's (x, -y, -z).
    r_cv = (rot @ np.diag([1.0, -1.0, -1.0])).T
    intrinsics = np.array([[f, 0.0, c], [0.0, f, c], [0.0, 0.0, 1.0]])
    return intrinsics @ np.hstack([r_cv, (-r_cv @ pos)[:, None]])


def project(points: np.ndarray, pos: np.ndarray, rot: np.ndarray, fovy_deg: float,
            size: int) -> np.ndarray:
    """(row, col) pixel coordinates of world points [N, 3]; points behind the camera -> NaN."""
    pts = np.asarray(points, dtype=np.float64)
    cam = (pts - pos) @ rot          # camera-frame coordinates (x right, y up, z back)
    depth = -cam[:, 2]
    f = focal_length(fovy_deg, size)
    c = 0.5 * (size - 1)
    with np.errstate(divide="ignore", invalid="ignore"):
        col = c + f * cam[:, 0] / depth
        row = c - f * cam[:, 1] / depth
    out = np.stack([row, col], axis=1)
    out[depth <= 0] = np.nan
    return out


def pixel_rays(pixels: np.ndarray, rot: np.ndarray, fovy_deg: float, size: int) -> np.ndarray:
    """World-frame ray directions [N, 3] through (row, col) pixels."""
    px = np.asarray(pixels, dtype=np.float64)
    f = focal_length(fovy_deg, size)
    c = 0.5 * (size - 1)
    cam_dirs = np.stack([(px[:, 1] - c) / f, -(px[:, 0] - c) / f, -np.ones(len(px))], axis=1)
    return cam_dirs @ rot.T


def pixel_to_plane(pixels: np.ndarray, pos: np.ndarray, rot: np.ndarray, fovy_deg: float,
                   size: int, height: float) -> np.ndarray:
    """(x, y) where the rays through ``pixels`` meet the plane z = ``height``; NaN for rays
    that never reach it (above the horizon)."""
    rays = pixel_rays(pixels, rot, fovy_deg, size)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (height - pos[2]) / rays[:, 2]
    hits = pos[None, :2] + t[:, None] * rays[:, :2]
    hits[~(t > 0)] = np.nan
    return hits
