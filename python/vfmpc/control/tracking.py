"""Designated-pixel tracking between replans (paper Algorithm 1, line 10).

Pixels are float64 ``[P, 2]`` (row, col) at the *task* resolution (the model's input size),
with pixel centres on integer coordinates, the convention of ``PushEnv.project`` and of the
planner's one-hot pixel distributions.

``FlowTracker`` follows the designated pixels with OpenCV's DIS dense optical flow. Chaining
frame-to-frame flow drifts (a prototype drifted 1–3 px, worst 8 px, over eight pushes on 64×64
frames), so each update

1. reads the camera at ``size`` (higher than the model's 64×64: sub-pixel accuracy at the task
   resolution comes from the finer image),
2. takes the median of the flow over a small window around each point, keeping only window
   samples whose forward–backward flow round trip closes (occlusion by the pusher and flow
   at object boundaries fail that check),
3. re-registers each point against the *first* frame with a direct first-to-current flow,
   warm-started from the previous first-to-previous flow composed with the latest step, so
   errors do not accumulate; the chained estimate is the fallback when the direct one fails
   its own consistency check or disagrees with the chain by more than ``gate`` pixels.

``OracleTracker`` reads the simulator's ground truth (ablation and evaluation only).
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any, Protocol, Sequence

import cv2
import numpy as np

__all__ = [
    "PixelTracker",
    "FlowTracker",
    "OracleTracker",
    "DesignatedPoint",
    "rescale_pixels",
    "ground_truth_pixels",
    "make_tracker",
]

_DIS_PRESETS = {
    "ultrafast": cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST,
    "fast": cv2.DISOPTICAL_FLOW_PRESET_FAST,
    "medium": cv2.DISOPTICAL_FLOW_PRESET_MEDIUM,
}


@dataclass(frozen=True)
class DesignatedPoint:
    """A point fixed to object ``object`` at ``local`` (x, y) metres in the object's frame."""

    object: int
    local: tuple[float, float]


def rescale_pixels(pixels: np.ndarray, from_size: int, to_size: int) -> np.ndarray:
    """Convert (row, col) pixel coordinates between square resolutions of the same camera.

    With pixel centres on integers, pixel ``i`` covers ``[i - 0.5, i + 0.5)``, so the
    continuous image coordinate is ``p + 0.5`` and scales by ``to_size / from_size``.
    """
    pixels = np.asarray(pixels, dtype=np.float64)
    if from_size == to_size:
        return pixels.copy()
    return (pixels + 0.5) * (to_size / from_size) - 0.5


def ground_truth_pixels(env: Any, points: Sequence[DesignatedPoint], size: int | None = None) -> np.ndarray:
    """The simulator's projection of the designated body points, float64 ``[P, 2]``."""
    world = np.stack([np.asarray(env.body_point(p.object, p.local), dtype=np.float64) for p in points])
    return np.asarray(env.project(world, size=size), dtype=np.float64).reshape(len(points), 2)


class PixelTracker(Protocol):
    """Tracks designated pixels from frame to frame.

    ``capture`` runs on the caller's thread (it may read the simulator's camera, whose GL
    context is bound to that thread); ``update`` does the work and may run on another thread
    while the video model evaluates samples, as in the paper (flow on the CPU while the model
    runs).
    """

    pixels: np.ndarray
    last_update_s: float

    def reset(self, env: Any, obs: dict, pixels: np.ndarray) -> None: ...

    def capture(self, env: Any, obs: dict) -> Any: ...

    def update(self, frame: Any) -> np.ndarray: ...


class OracleTracker:
    """Ground-truth pixel positions from the simulator (ablation only: not a real tracker)."""

    def __init__(self, points: Sequence[DesignatedPoint], image_size: int):
        self.points = list(points)
        self.image_size = int(image_size)
        self.pixels = np.zeros((len(self.points), 2))
        self.last_update_s = 0.0

    def reset(self, env: Any, obs: dict, pixels: np.ndarray) -> None:
        self.pixels = np.asarray(pixels, dtype=np.float64).copy()

    def capture(self, env: Any, obs: dict) -> np.ndarray:
        return ground_truth_pixels(env, self.points, self.image_size)

    def update(self, frame: np.ndarray) -> np.ndarray:
        self.pixels = np.asarray(frame, dtype=np.float64).copy()
        self.last_update_s = 0.0
        return self.pixels.copy()


def _check_rgb(image: np.ndarray) -> np.ndarray:
    image = np.asarray(image)
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise ValueError(f"frame: expected uint8 [h, w, 3], got {image.dtype} {image.shape}")
    return image


def _sample(field: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Bilinear samples of a ``[h, w, c]`` field at fractional (x, y) points ``[N, 2]``."""
    xy = points.astype(np.float32).reshape(-1, 1, 2)
    out = cv2.remap(field, xy[..., 0], xy[..., 1], interpolation=cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_REPLICATE)
    return out.reshape(len(points), -1)


def _apply(transform: np.ndarray, points: np.ndarray) -> np.ndarray:
    """A 2x3 affine transform applied to (x, y) points ``[N, 2]``."""
    return points @ transform[:, :2].T + transform[:, 2]


def _compose(outer: np.ndarray, inner: np.ndarray) -> np.ndarray:
    """2x3 transform of ``outer(inner(x))``."""
    a = np.vstack([outer, [0.0, 0.0, 1.0]]) @ np.vstack([inner, [0.0, 0.0, 1.0]])
    return a[:2]


_IDENTITY = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])


@dataclass
class _Support:
    """The pixels that move with one designated point (first-frame (x, y) coordinates)."""

    points: np.ndarray  # [N, 2] float32 (x, y) at tracker resolution
    colours: np.ndarray  # [N, 3] Lab colour of each point in the first frame
    anchor: np.ndarray  # [2] (x, y) of the designated point in the first frame
    transform: np.ndarray  # 2x3 first frame -> latest frame
    segmented: bool  # a colour segment (True) or a plain window (False)


class FlowTracker:
    """DIS dense optical flow tracking of designated pixels (see the module docstring).

    Each designated point is carried by a *support*: the pixels of the same colour connected
    to it in the first frame (its object's visible surface; a small window when no such
    segment exists). Every update moves the support with DIS flow, keeps the samples whose
    forward–backward round trip closes and whose colour still matches the first frame
    (occlusion by the pusher fails that), fits a similarity transform to them with RANSAC,
    and maps the designated point through it. Uniformly coloured objects have no texture for
    the flow inside them, so only a rigid fit over the whole support (its boundary carries the
    information) tracks them without bias. Drift is removed by re-registering every frame
    against the first one: the current frame is warped back by the current estimate, and the
    residual DIS flow from the first frame refines the transform.

    Parameters
    ----------
    image_size: the task resolution the pixels are expressed in.
    size: the camera resolution the flow runs at (``None``: the observation image itself).
    preset: DIS preset, ``"ultrafast"``, ``"fast"`` or ``"medium"``.
    radius: largest distance of a support pixel from its point, in task pixels.
    colour_tolerance: Lab distance for "the same colour" (segmentation and occlusion test).
    fb_threshold: forward–backward round-trip error, in task pixels, above which a flow
        sample is rejected.
    reregister: refine against the first frame every update (removes accumulated drift).
    gate: largest disagreement, in task pixels, between the re-registered and the chained
        estimate for which the re-registered one is trusted.
    """

    def __init__(
        self,
        image_size: int,
        size: int | None = 256,
        preset: str = "medium",
        radius: float = 10.0,
        colour_tolerance: float = 14.0,
        fb_threshold: float = 0.25,
        reregister: bool = True,
        gate: float = 2.0,
    ):
        if preset not in _DIS_PRESETS:
            raise ValueError(f"preset: expected one of {sorted(_DIS_PRESETS)}, got {preset!r}")
        if size is not None and (not isinstance(size, (int, np.integer)) or size < 16):
            raise ValueError(f"size: expected an int >= 16 or None, got {size!r}")
        for name, value in (("radius", radius), ("colour_tolerance", colour_tolerance),
                            ("fb_threshold", fb_threshold), ("gate", gate)):
            if not np.isfinite(value) or value <= 0:
                raise ValueError(f"{name}: expected a positive number, got {value!r}")
        self.image_size = int(image_size)
        self.size = int(size) if size is not None else self.image_size
        self.scale = self.size / self.image_size
        self.radius = float(radius)
        self.colour_tolerance = float(colour_tolerance)
        self.fb_threshold = float(fb_threshold)
        self.reregister = bool(reregister)
        self.gate = float(gate)
        self.preset = preset
        self._dis = cv2.DISOpticalFlow_create(_DIS_PRESETS[preset])
        self.pixels = np.zeros((0, 2))
        self.last_update_s = 0.0
        self.used_direct: list[bool] = []

    # -- frames -----------------------------------------------------------------------------
    def capture(self, env: Any, obs: dict) -> np.ndarray:
        """The RGB frame to track on (reads the camera at ``size`` when it differs)."""
        if self.size == self.image_size:
            return _check_rgb(obs["image"])
        return _check_rgb(env.render_camera(self.size))

    def _prepare(self, frame: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        frame = _check_rgb(frame)
        if frame.shape[:2] != (self.size, self.size):
            raise ValueError(f"frame: expected {self.size}x{self.size}, got {frame.shape[:2]}")
        gray = cv2.cvtColor(frame, cv2.COLOR_RGB2GRAY)
        lab = cv2.cvtColor(frame.astype(np.float32) / 255.0, cv2.COLOR_RGB2Lab)
        return gray, lab

    def reset(self, env: Any, obs: dict, pixels: np.ndarray) -> None:
        self.reset_frame(self.capture(env, obs), pixels)

    def reset_frame(self, frame: np.ndarray, pixels: np.ndarray) -> None:
        """Start tracking ``pixels`` (task resolution) on the RGB frame ``frame``."""
        pixels = np.asarray(pixels, dtype=np.float64)
        if pixels.ndim != 2 or pixels.shape[1] != 2 or not np.all(np.isfinite(pixels)):
            raise ValueError(f"pixels: expected finite float [P, 2], got shape {pixels.shape}")
        gray, lab = self._prepare(frame)
        self.pixels = pixels.copy()
        self._first, self._first_lab = gray, lab
        self._prev = gray
        anchors = rescale_pixels(pixels, self.image_size, self.size)[:, ::-1]  # (x, y)
        self._supports = [self._segment(lab, a) for a in anchors]
        self.used_direct = []

    def _segment(self, lab: np.ndarray, anchor: np.ndarray) -> _Support:
        """The same-coloured pixels connected to ``anchor`` within ``radius``."""
        radius = self.radius * self.scale
        ys, xs = np.mgrid[0 : self.size, 0 : self.size]
        near = (xs - anchor[0]) ** 2 + (ys - anchor[1]) ** 2 <= radius**2
        offsets = np.array([[dx, dy] for dx in (-1, 0, 1) for dy in (-1, 0, 1)], np.float64) * max(1.0, self.scale / 2)
        seed = np.median(_sample(lab, anchor[None] + offsets), axis=0)
        similar = (np.linalg.norm(lab - seed, axis=2) <= self.colour_tolerance) & near
        _, labels = cv2.connectedComponents(similar.astype(np.uint8), connectivity=4)
        # The component that covers most of a small disk around the anchor (robust to the
        # anchor lying on a shading edge).
        disk = (xs - anchor[0]) ** 2 + (ys - anchor[1]) ** 2 <= (1.5 * self.scale) ** 2
        counts = np.bincount(labels[disk & (labels > 0)], minlength=labels.max() + 1)
        label = int(np.argmax(counts)) if counts.size and counts.max() > 0 else 0
        mask = (labels == label) & (label > 0)
        segmented = int(mask.sum()) >= 12
        if not segmented:  # no coloured surface here: a small window moves with the point
            window = max(1.0, 1.5 * self.scale)
            mask = (np.abs(xs - anchor[0]) <= window) & (np.abs(ys - anchor[1]) <= window)
        points = np.column_stack([xs[mask], ys[mask]]).astype(np.float32)
        if len(points) > 600:  # a regular subsample is as good for the fit and cheaper
            points = points[:: int(np.ceil(len(points) / 600))]
        return _Support(points, _sample(lab, points), anchor.astype(np.float64), _IDENTITY.copy(), segmented)

    # -- tracking ---------------------------------------------------------------------------
    def _fit(
        self,
        support: _Support,
        source: np.ndarray,
        forward: np.ndarray,
        backward: np.ndarray | None,
        lab: np.ndarray,
    ) -> tuple[np.ndarray | None, float]:
        """Similarity transform taking ``source`` points to where the flow sends them, over
        the consistent samples; returns (2x3 or None, share of samples used)."""
        moved = source + _sample(forward, source)
        keep = np.linalg.norm(_sample(lab, moved) - support.colours, axis=1) <= self.colour_tolerance
        if backward is not None:
            back = moved + _sample(backward, moved)
            keep &= np.linalg.norm(back - source, axis=1) <= self.fb_threshold * self.scale
        if keep.sum() < 3:
            return None, float(keep.mean())
        if not support.segmented:
            shift = np.median(moved[keep] - source[keep], axis=0)
            return np.hstack([np.eye(2), shift[:, None]]), float(keep.mean())
        transform, inliers = cv2.estimateAffinePartial2D(
            source[keep], moved[keep], method=cv2.RANSAC,
            ransacReprojThreshold=0.5 * self.scale, maxIters=200, confidence=0.995, refineIters=10,
        )
        if transform is None:
            return None, 0.0
        return transform, float(inliers.sum()) / len(source)

    def _register(self, support: _Support, guess: np.ndarray, gray: np.ndarray, lab: np.ndarray) -> np.ndarray | None:
        """Re-register the support against the first frame: warp the current frame into the
        first frame's coordinates by ``guess``, solve the residual DIS flow, and fit the
        similarity that maps first-frame support points to where they are now."""
        warped = cv2.warpAffine(gray, guess, (self.size, self.size), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                                borderMode=cv2.BORDER_REPLICATE)
        # Only support points visible now (the colour at the guessed position still matches)
        # carry information; the rest are occluded, e.g. by the pusher rod.
        visible = np.linalg.norm(_sample(lab, _apply(guess, support.points)) - support.colours, axis=1)
        visible = visible <= self.colour_tolerance
        residual = self._dis.calc(self._first, warped, None)
        back = self._dis.calc(warped, self._first, None)
        refined = support.points + _sample(residual, support.points)
        round_trip = np.linalg.norm(refined + _sample(back, refined) - support.points, axis=1)
        now = _apply(guess, refined)
        keep = visible & (round_trip <= self.fb_threshold * self.scale)
        keep &= np.linalg.norm(_sample(lab, now) - support.colours, axis=1) <= self.colour_tolerance
        if keep.sum() < max(3, 0.2 * len(keep)):
            return None
        if not support.segmented:
            shift = np.median(now[keep] - support.points[keep], axis=0)
            return np.hstack([np.eye(2), shift[:, None]])
        transform, _ = cv2.estimateAffinePartial2D(
            support.points[keep], now[keep], method=cv2.RANSAC,
            ransacReprojThreshold=0.5 * self.scale, maxIters=200, confidence=0.995, refineIters=10,
        )
        return transform

    def update(self, frame: np.ndarray) -> np.ndarray:
        """Advance the track to RGB frame ``frame``; returns the new pixels (task resolution)."""
        start = time.perf_counter()
        gray, lab = self._prepare(frame)
        forward = self._dis.calc(self._prev, gray, None)
        backward = self._dis.calc(gray, self._prev, None)
        all_direct = True
        pixels = np.empty((len(self._supports), 2))
        for i, support in enumerate(self._supports):
            current = _apply(support.transform, support.points)
            step, _ = self._fit(support, current, forward, backward, lab)
            chained = support.transform if step is None else _compose(step, support.transform)
            chosen = chained
            if self.reregister:
                registered = self._register(support, chained, gray, lab)
                if registered is not None:
                    gap = np.linalg.norm(_apply(registered, support.anchor[None]) - _apply(chained, support.anchor[None]))
                    if gap <= self.gate * self.scale:
                        chosen = registered
            all_direct &= chosen is not chained
            support.transform = chosen
            pixels[i] = _apply(chosen, support.anchor[None])[0, ::-1]
        self.used_direct.append(bool(all_direct))
        self._prev = gray
        self.pixels = rescale_pixels(pixels, self.size, self.image_size)
        self.last_update_s = time.perf_counter() - start
        return self.pixels.copy()


def make_tracker(
    kind: str,
    image_size: int,
    points: Sequence[DesignatedPoint] | None = None,
    size: int | None = 256,
    **options: Any,
) -> PixelTracker:
    """``"flow"`` → ``FlowTracker``; ``"oracle"`` → ``OracleTracker`` (needs ``points``)."""
    if kind == "flow":
        return FlowTracker(image_size, size=size, **options)
    if kind == "oracle":
        if points is None:
            raise ValueError("points: the oracle tracker needs the designated body points")
        return OracleTracker(points, image_size)
    raise ValueError(f"tracker: expected 'flow' or 'oracle', got {kind!r}")
