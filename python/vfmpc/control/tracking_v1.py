"""The previous designated-pixel tracker, ``FlowTrackerV1`` (``make_tracker("flow_v1")``), kept
for the tracking benchmark's comparison (``vfmpc track-eval --trackers flow,flow_v1``).

It follows the designated pixels with OpenCV's DIS dense optical flow. Each update

1. reads the camera at ``size`` (higher than the model's 64×64),
2. moves a colour segment around each point (its support) with DIS flow, keeping samples whose
   forward–backward round trip closes and whose colour still matches, and fits a rigid motion
   by RANSAC,
3. re-registers the segment against the *first* frame by a coarse-to-fine search of the rigid
   motion under which the first frame's segment has its colour and a ring outside it does not.

On ``vfmpc track-eval --tasks track`` it loses points on dark and low-contrast objects and
next to same-coloured distractors (docs/EVALUATION.md, "Tracking"); ``FlowTracker`` replaces it.
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from vfmpc.control.frames import IDENTITY as _IDENTITY
from vfmpc.control.frames import apply_affine as _apply
from vfmpc.control.frames import check_rgb as _check_rgb
from vfmpc.control.frames import compose_affine as _compose
from vfmpc.control.frames import check_pixels, rescale_pixels

__all__ = ["FlowTrackerV1"]

_DIS_PRESETS = {
    "ultrafast": cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST,
    "fast": cv2.DISOPTICAL_FLOW_PRESET_FAST,
    "medium": cv2.DISOPTICAL_FLOW_PRESET_MEDIUM,
}


def _sample(field: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Bilinear samples of a ``[h, w, c]`` field at fractional (x, y) points ``[N, 2]``."""
    n = len(points)
    width = 256  # remap maps must stay below 32767 rows: sample in rows of 256
    padded = np.zeros((-(-n // width) * width, 2), np.float32)
    padded[:n] = points
    xy = padded.reshape(-1, width, 2)
    out = cv2.remap(field, xy[..., 0], xy[..., 1], interpolation=cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_REPLICATE)
    return out.reshape(len(padded), -1)[:n]


def _procrustes(source: np.ndarray, target: np.ndarray, rotate: bool) -> np.ndarray:
    """Least-squares rigid transform (2x3) taking ``source`` to ``target`` points."""
    cs, ct = source.mean(0), target.mean(0)
    if rotate:
        h = (source - cs).T @ (target - ct)
        angle = np.arctan2(h[0, 1] - h[1, 0], h[0, 0] + h[1, 1])
    else:
        angle = 0.0
    rot = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
    return np.hstack([rot, (ct - rot @ cs)[:, None]])


@dataclass
class _Support:
    """The pixels that move with one designated point (first-frame (x, y) coordinates)."""

    points: np.ndarray  # [N, 2] float32 (x, y) at tracker resolution
    colours: np.ndarray  # [N, 3] Lab colour of each point in the first frame (diagnostics)
    anchor: np.ndarray  # [2] (x, y) of the designated point in the first frame
    transform: np.ndarray  # 2x3 first frame -> latest frame
    segmented: bool  # a colour segment (True) or a plain window (False)
    seed: np.ndarray  # [3] Lab colour of the segment
    ring: np.ndarray  # [R, 2] (x, y) just outside the segment: must not have its colour


class FlowTrackerV1:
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
    radius: largest distance of a support pixel from its point, in task pixels (large
        enough for a whole object face: a face cut short has a false boundary).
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
        radius: float = 24.0,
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
        self._rng = np.random.default_rng(0)
        self.pixels = np.zeros((0, 2))
        self.last_update_s = 0.0
        self.used_direct: list[bool] = []

    # -- frames -----------------------------------------------------------------------------
    def capture(self, env: Any, obs: dict) -> np.ndarray:
        """The RGB frame to track on (reads the camera at ``size`` when it differs)."""
        from vfmpc.sim.points import push_env

        if self.size == self.image_size:
            return _check_rgb(obs["image"])
        return _check_rgb(push_env(env).render_camera(self.size))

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
        pixels = check_pixels(pixels)
        gray, lab = self._prepare(frame)
        self.pixels = pixels.copy()
        self._rng = np.random.default_rng(0)  # RANSAC draws: the same frames give the same track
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
        similar = (self._colour_map(lab, seed) >= 1.0) & near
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
        # Inside samples keep a pixel's distance from the boundary and the ring starts a
        # pixel outside it, so the blurred edge pulls neither way.
        core = cv2.erode(mask.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0 if segmented else mask
        if core.sum() < 12:
            core = mask
        points = np.column_stack([xs[core], ys[core]]).astype(np.float32)
        if len(points) > 400:  # a regular subsample is as good for the fit and cheaper
            points = points[:: int(np.ceil(len(points) / 400))]
        band = max(2, int(round(self.scale)))
        grown = cv2.dilate(mask.astype(np.uint8), np.ones((2 * band + 1, 2 * band + 1), np.uint8))
        gap = cv2.dilate(mask.astype(np.uint8), np.ones((3, 3), np.uint8))
        ring_mask = (grown > 0) & (gap == 0) & ~similar
        ring = np.column_stack([xs[ring_mask], ys[ring_mask]]).astype(np.float32)
        if len(ring) > 400:
            ring = ring[:: int(np.ceil(len(ring) / 400))]
        return _Support(points, _sample(lab, points), anchor.astype(np.float64), _IDENTITY.copy(), segmented,
                        seed.astype(np.float32), ring)

    # -- tracking ---------------------------------------------------------------------------
    def _fit(
        self,
        support: _Support,
        source: np.ndarray,
        forward: np.ndarray,
        backward: np.ndarray,
        origin: np.ndarray,
        colour: np.ndarray,
    ) -> tuple[np.ndarray | None, float]:
        """Rigid transform taking ``source`` points to where the flow (computed on a crop
        whose top-left corner is ``origin``) sends them, over the consistent samples;
        returns (2x3 or None, share of samples used)."""
        moved = source + _sample(forward, source - origin)
        keep = _sample(colour, moved)[:, 0] > 0.5
        back = moved + _sample(backward, moved - origin)
        keep &= np.linalg.norm(back - source, axis=1) <= self.fb_threshold * self.scale
        if keep.sum() < 3:
            return None, float(keep.mean())
        transform, inliers = self._rigid(source[keep], moved[keep], support.segmented)
        return transform, inliers / len(source)

    def _colour_map(self, lab: np.ndarray, seed: np.ndarray) -> np.ndarray:
        """float32 [h, w] in [0, 1]: 1 up to ``colour_tolerance`` (Lab) from ``seed``, 0 from
        1.5 times it, so an adjacent face of the same object (the same hue, other shading)
        does not count as the segment's colour."""
        distance = np.linalg.norm(lab - seed, axis=2)
        return np.clip(3.0 - 2.0 * distance / self.colour_tolerance, 0.0, 1.0).astype(np.float32)

    def _likelihood(self, colour: np.ndarray) -> np.ndarray:
        """The colour map slightly blurred, so alignment scores vary smoothly below a pixel."""
        return cv2.GaussianBlur(colour, (0, 0), max(0.5, 0.35 * self.scale))

    def _adapt_seed(self, support: _Support, transform: np.ndarray, lab: np.ndarray) -> None:
        """Follow slow changes of the face's colour (it turns under the lights): move the
        seed halfway to the median colour where the predicted face lies, over the samples
        still close to the seed."""
        now = _sample(lab, _apply(transform, support.points))
        close = np.linalg.norm(now - support.seed, axis=1) <= 2.0 * self.colour_tolerance
        if close.mean() >= 0.3:
            support.seed = (0.5 * support.seed + 0.5 * np.median(now[close], axis=0)).astype(np.float32)

    def _align(self, support: _Support, guesses: list[np.ndarray], like: np.ndarray) -> np.ndarray:
        """Re-register the first frame's segment in the current frame: the rigid transform,
        searched coarse to fine around ``guesses``, under which the segment's pixels have
        its colour and the ring just outside it does not. Matching the first frame's
        silhouette leaves no drift to accumulate; the pusher rod hiding part of the object
        lowers every candidate's score alike, and the visible boundary still decides."""
        inside, ring = support.points.astype(np.float64), support.ring.astype(np.float64)
        w_in = 1.0 / max(len(inside), 1)
        w_ring = 1.0 / max(len(ring), 1)

        def scores(candidates: np.ndarray) -> np.ndarray:
            # candidates [K, 3]: (angle, tx, ty), a rotation about the anchor's position under
            # ``base`` followed by a translation.
            cos = np.cos(candidates[:, 0]).astype(np.float32)[:, None]
            sin = np.sin(candidates[:, 0]).astype(np.float32)[:, None]
            total = np.zeros(len(candidates))
            for rel, weight in ((rel_in, w_in), (rel_ring, -w_ring)):
                if rel.shape[0] == 0:
                    continue
                moved = np.empty((len(candidates), rel.shape[0], 2), np.float32)
                moved[..., 0] = cos * rel[:, 0] - sin * rel[:, 1] + (pivot[0] + candidates[:, 1:2])
                moved[..., 1] = sin * rel[:, 0] + cos * rel[:, 1] + (pivot[1] + candidates[:, 2:3])
                values = _sample(like, moved.reshape(-1, 2)).reshape(len(candidates), -1)
                total += weight * values.sum(1)
            return total

        def transform_of(c: np.ndarray) -> np.ndarray:
            cos, sin = np.cos(c[0]), np.sin(c[0])
            rot = np.array([[cos, -sin], [sin, cos]])
            delta = np.hstack([rot, (pivot - rot @ pivot + c[1:])[:, None]])
            return _compose(delta, base)

        best_transform, best_score = None, -np.inf
        kept: list[np.ndarray] = []
        for guess in guesses:  # a second guess only when it is not the first one again
            if all(np.abs(_apply(guess, inside[:1]) - _apply(k, inside[:1])).max() > 0.5 for k in kept):
                kept.append(guess)
        for guess in kept:
            base = guess
            pivot = _apply(base, support.anchor[None])[0].astype(np.float32)
            rel_in = (_apply(base, inside) - pivot).astype(np.float32)
            rel_ring = (_apply(base, ring) - pivot).astype(np.float32)
            centre = np.zeros(3)
            for step, span, angle_step, angle_span in ((2.0, 3, 0.04, 2), (0.5, 2, 0.015, 1), (0.125, 2, 0.005, 1)):
                offsets = np.arange(-span, span + 1) * step * self.scale / 4.0
                angles = np.arange(-angle_span, angle_span + 1) * angle_step
                grid = np.array(np.meshgrid(angles, offsets, offsets, indexing="ij")).reshape(3, -1).T
                candidates = centre + grid
                # On a plateau of equal fits (a face sliding along itself) keep the move
                # closest to the flow's prediction.
                values = scores(candidates) - 1e-4 * np.linalg.norm(candidates[:, 1:], axis=1) / self.scale
                centre = candidates[int(np.argmax(values))]
                score = float(values.max())
            if score > best_score:
                best_score, best_transform = score, transform_of(centre)
        return best_transform

    def _rigid(self, source: np.ndarray, target: np.ndarray, rotate: bool) -> tuple[np.ndarray, int]:
        """RANSAC fit of a rigid image motion (rotation + translation; no scale, which lets a
        partly occluded support collapse) ``source -> target``; a pure translation when
        ``rotate`` is False. Returns the 2x3 transform and the inlier count."""
        source = source.astype(np.float64)
        target = target.astype(np.float64)
        threshold = 0.5 * self.scale
        n = len(source)
        if rotate and n >= 2:
            pairs = self._rng.integers(0, n, size=(64, 2))
            ds, dt = source[pairs[:, 1]] - source[pairs[:, 0]], target[pairs[:, 1]] - target[pairs[:, 0]]
            angles = np.arctan2(dt[:, 1], dt[:, 0]) - np.arctan2(ds[:, 1], ds[:, 0])
            angles[np.linalg.norm(ds, axis=1) < 2.0] = 0.0  # too close to define a rotation
        else:
            pairs = self._rng.integers(0, n, size=(min(n, 64), 1))
            angles = np.zeros(len(pairs))
        cos, sin = np.cos(angles), np.sin(angles)
        rot = np.stack([np.stack([cos, -sin], -1), np.stack([sin, cos], -1)], -2)  # [R, 2, 2]
        anchor_s, anchor_t = source[pairs[:, 0]], target[pairs[:, 0]]
        shift = anchor_t - np.einsum("rij,rj->ri", rot, anchor_s)
        predicted = np.einsum("rij,nj->rni", rot, source) + shift[:, None]
        inliers = np.linalg.norm(predicted - target[None], axis=2) <= threshold
        best = int(np.argmax(inliers.sum(1)))
        keep = inliers[best]
        if keep.sum() < 2:
            return None, 0
        for _ in range(2):  # least-squares refit on the inliers (Kabsch in 2-D), then re-select
            transform = _procrustes(source[keep], target[keep], rotate)
            residual = np.linalg.norm(_apply(transform, source) - target, axis=1)
            keep = residual <= threshold
            if keep.sum() < 2:
                return None, 0
        return _procrustes(source[keep], target[keep], rotate), int(keep.sum())

    def update(self, frame: np.ndarray) -> np.ndarray:
        """Advance the track to RGB frame ``frame``; returns the new pixels (task resolution)."""
        start = time.perf_counter()
        gray, lab = self._prepare(frame)
        # The flow is only read near the supports: solve it on a crop around them (with room
        # for several steps of motion), which costs a fraction of the full frame.
        placed = np.concatenate([_apply(sp.transform, sp.points) for sp in self._supports])
        margin = 10.0 * self.scale
        lo = np.clip(np.floor(placed.min(0) - margin), 0, self.size - 32).astype(int)
        hi = np.clip(np.ceil(placed.max(0) + margin), lo + 32, self.size).astype(int)
        origin = lo.astype(np.float64)
        crop = (slice(lo[1], hi[1]), slice(lo[0], hi[0]))
        before, after = np.ascontiguousarray(self._prev[crop]), np.ascontiguousarray(gray[crop])
        forward = self._dis.calc(before, after, None)
        backward = self._dis.calc(after, before, None)
        all_direct = True
        pixels = np.empty((len(self._supports), 2))
        for i, support in enumerate(self._supports):
            current = _apply(support.transform, support.points)
            step, _ = self._fit(support, current, forward, backward, origin, self._colour_map(lab, support.seed))
            chained = support.transform if step is None else _compose(step, support.transform)
            chosen = chained
            if self.reregister and support.segmented:
                self._adapt_seed(support, chained, lab)
                like = self._likelihood(self._colour_map(lab, support.seed))
                chosen = self._align(support, [chained, support.transform], like)
            all_direct &= chosen is not chained
            support.transform = chosen
            pixels[i] = _apply(chosen, support.anchor[None])[0, ::-1]
        self.used_direct.append(bool(all_direct))
        self._prev = gray
        self.pixels = rescale_pixels(pixels, self.size, self.image_size)
        self.last_update_s = time.perf_counter() - start
        return self.pixels.copy()

