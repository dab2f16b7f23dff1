"""Designated-pixel tracking between replans (paper Algorithm 1, line 10).

Pixels are float64 ``[P, 2]`` (row, col) at the *task* resolution (the model's input size),
with pixel centres on integer coordinates, the convention of ``PushEnv.project`` and of the
planner's one-hot pixel distributions.

``FlowTracker`` (``make_tracker("flow")``, the default everywhere) follows each designated
point by registering the object face under it to the *first* frame, so no error accumulates
from step to step. It uses only the camera images (read at ``size``, 256 by default: sub-pixel
accuracy at the task's 64×64 comes from the finer image) and the points' first-frame pixels:

1. **The face.** In the first frame, the region of the point's colour connected to it (Lab
   distance within a tolerance set from the contrast to what surrounds it, so low-contrast
   objects get a tight one). Its template is a *face channel* — 1 at the face's colour,
   falling linearly with the colour distance — over the face and a ring around it: the
   shading of flat faces is uniform, so the face's outline is what registers it. Where the
   rod stands in front of the face in the first frame and splits it, the piece seen beyond
   the rod joins the face when the two meet the rod over a shared stretch of it and the
   strip between them is all rod (no table between: two objects); the rod is then cut out
   of the template's support, so its outline is no edge of the face (``_across_rod``).
   Beside a face the rod does not split (the rod over its end), the template's ring under
   the rod stays, but the face's colour seen there later counts as hidden (the face
   revealed), not as a misfit — unless a region of the face's colour lies near (a twin the
   template open on that side could slide onto) (``_rod_ring``).
2. **Each update**, around the last estimate moved by the last step's motion: template
   matching finds the face again after a fast move; OpenCV's ECC (``cv2.findTransformECC``)
   registers the template from the prediction (also turned 20° either way: a fast turn), the
   previous estimate and the match, as a rigid motion in the plane of the face (see 4), then
   as an affine one. Pixels of colours never seen around the face at first (the pusher rod
   passing over it), or nearer the face's colour than anything around it was (a pale rod
   over a pale face), are left out where the face is expected, and blobs that disagree with
   the template (a same-coloured object come close) are left out of the rigid fits. The
   pusher rod is known by its colour (``rod_rgb``): pixels of the rod's colour at their
   lightness, shaded as an upright cylinder is, in regions reaching the image's border, hide
   what is under them even when the face has the rod's colour. The candidate that agrees
   best with the template, less a cost for a jump beyond ``_FREE_JUMP`` px, wins; a hidden
   pixel counts about what a right fit's seen ones agree (``_HIDDEN_AGREEMENT``), so moving
   the template off the arriving rod earns nothing, and a candidate beyond the free jump
   must show the face's outline (``_JUMP_OUTLINE``), and one that sees enough of the face
   must show its colour there (``_FACE_AGREEMENT``). When the match's own registration fails
   (the rod over all but the rims of a small face), the match competes unrefined. Holding
   still competes at a discount, and the track holds while nothing converges (the point
   hidden) and registers again once the face is seen. Where no pixel of the face's region
   changed since the last update (a still scene: the renderer is deterministic), the new
   winner replaces the last estimate only if it agrees better by ``static_gain`` or moves
   the points by a pixel or more (``_STATIC_MOVE``): every registration starts from the last
   estimate, and two fits a tenth of a pixel apart, scored alike, took turns on identical
   frames (the rod resting against a grey face), while a wrong estimate left as a push stops
   is corrected over the still frames after it by larger moves.
3. **Round faces** (a cylinder's top) only translate: a uniformly coloured cylinder's turning
   cannot be seen, so a point off its centre is lost by as much as the cylinder turns.
4. **Foreshortening.** The camera looks obliquely at the table, so a turn of an object is no
   rotation in the image but J·R·J⁻¹, with J the foreshortening of the table plane. J is
   learnt per face from its affine fits once it has turned (``_foreshortening``); the rigid
   fits are made in the plane rectified by J⁻¹. A face pushed towards (or away from) the
   camera grows (shrinks) by up to 15 % in a long push: its *zoom* follows the affine fits that
   agree about as well as the rigid one and see the face whole (at most 3 % an update), and the rigid fits are made
   at it, so a point off the face's centre is not slid off by a fit of the first frame's size.
   A match that competes unrefined keeps the last estimate's size.

A point on the background (its same-coloured region reaches ``radius`` round it) warns and
stays where it is; one outside the image raises ``ValueError`` naming it. ``FlowTrackerV1``
(``"flow_v1"``, ``vfmpc.control.tracking_v1``) is the previous, DIS-flow tracker, kept for the
comparison in ``vfmpc track-eval``; ``OracleTracker`` reads the simulator's ground truth (ablation only).
"""
from __future__ import annotations

import os
import time
import warnings
from dataclasses import dataclass, field
from typing import Any, Protocol, Sequence

import cv2
import numpy as np

from vfmpc.control.frames import IDENTITY as _IDENTITY
from vfmpc.control.frames import apply_affine as _apply
from vfmpc.control.frames import check_rgb as _check_rgb
from vfmpc.control.frames import compose_affine as _compose
from vfmpc.control.frames import check_pixels, rescale_pixels

__all__ = [
    "TRACKERS",
    "check_tracker",
    "PixelTracker",
    "FlowTracker",
    "OracleTracker",
    "DesignatedPoint",
    "rescale_pixels",
    "ground_truth_pixels",
    "make_tracker",
]

@dataclass(frozen=True)
class DesignatedPoint:
    """A point fixed to object ``object`` at ``local`` (x, y) metres in the object's frame."""

    object: int
    local: tuple[float, float]


def ground_truth_pixels(env: Any, points: Sequence[DesignatedPoint], size: int | None = None) -> np.ndarray:
    """The simulator's projection of the designated body points, float64 ``[P, 2]``."""
    from vfmpc.sim.points import push_env

    env = push_env(env)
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


# Settings of FlowTracker that are not parameters (chosen on the track_tune suite).
_ECC_ITERATIONS = 50
_ECC_BLUR = 5  # px of OpenCV's ECC pre-smoothing: the basin of a registration
_MATCH_PRIOR = 0.002  # template-match score lost per (task px)^2 away from the prediction
_MATCH_TURNS = (0.0,)  # degrees the template is turned by for matching
_HELD_TURN = 3.0  # degrees the last step must have turned for the match to try the last estimate's turn too
_START_TURNS = (-20.0, 20.0)  # and the prediction, for more registration starts (a fast turn)
_MIN_VISIBLE = 0.15  # least share of the template a registration must see
_FREE_JUMP = 1.5  # task px a candidate may lie from the prediction and the last estimate at no cost
_HOLD_DISCOUNT = 0.1  # how much worse than the unmoved template a far move may agree
# What a hidden template pixel counts for in a candidate's agreement: about what a right fit's
# seen pixels agree, so hiding a part of the face under the rod neither costs a right fit
# nor pays a wrong one much.
_HIDDEN_AGREEMENT = 0.95
_FACE_AGREEMENT = 0.25  # least agreement of the seen face pixels of any candidate
_FACE_SEEN = 0.1  # share of the face that must be seen for that rule to apply
_JUMP_OUTLINE = 0.5  # least agreement of the seen ring round the face for a candidate beyond the free jump
_REFINE_GAIN = 0.002  # agreement an affine refinement must add to replace the rigid fit
_REFINE_MOVE = 0.5  # task px it may move a point at most
_REFINE_CLEAR = 0.04  # or, agreement it must add to move a point further,
_REFINE_FAR = 2.0  # up to this many task px
_LEARN_TURN = 8.0  # degrees a face must have turned before its foreshortening is read off
_LEARN_SCORE = 0.8  # agreement of an affine fit that the foreshortening is learnt from
_ZOOM_STEP = 0.03  # largest change of a face's zoom per update (a face nearing the camera grows <= 2 %)
_ZOOM_SEEN = 0.85  # least share of the face and its ring an affine fit must see to teach the zoom
_ZOOM_RANGE = (0.6, 1.6)  # zooms taken as real
_PALETTE_BIN = 8  # RGB levels per palette bin
# Where the rod stands in front of a face in the first frame, the face goes on unseen under
# it, so the rod's outline there is no edge of the face: a face the rod splits is joined
# across it (``_across_rod``), and beside one it does not split the ring under the rod takes
# the face's colour seen there later for the face (``_rod_ring``); ``first_frame_rod=False``:
# neither.
_JOIN_OVERLAP = 0.3  # least share of the shorter piece's stretch along the rod that the two share
_JOIN_COVERED = 0.95  # least share of the strip between two pieces across the rod that the rod and they cover
# The support's value for its ring pixels under the rod in the first frame, beside a face the
# rod does not split (``_rod_ring``); and the least size, as a share of the face's, of other
# regions of the face's colour near it that keeps that ring as it is (a twin nearby).
_ROD_RING = 2
_TWIN_SHARE = 0.75
# A face's region is unchanged since the last update when no pixel there (the rod's pixels not
# of the face's colour left out) changed by more than this many RGB levels: a still scene gives
# identical frames (the renderer is deterministic); the margin is for rounding, while an edge
# pixel changes by about its contrast times the move (0.1 px of a 20-level edge: 2 levels), and
# a slower creep adds up against the frame the estimate was made on (``_unchanged``).
_STATIC_LEVELS = 2
# On an unchanged region a new fit replaces the last estimate only when it agrees better by this
# much: two fits a tenth of a pixel apart, scored alike, took turns on identical frames, because
# each update starts its registrations from the last estimate (chosen in docs/EVALUATION.md,
# "The rod resting against a face").
_STATIC_GAIN = 1e-3
# Only for fits moving the points less than this many task px: the fits that took turns lay a
# fraction of a pixel apart, while a wrong estimate left as a scene stops is corrected over the
# still updates after it by moves of a pixel or more, which the rule would freeze.
_STATIC_MOVE = 1.0
# The pusher rod (rgba of ``pusher_rod`` in sim/assets/push_scene.xml): the robot's own
# appearance, the one thing in the scene the tracker may know beforehand.
ROD_RGB = (0.93, 0.93, 0.9)
_ROD_CHROMA = 1.0  # Lab (a, b) distance from the rod's shaded colour within which a pixel may be rod
# Lab lightness the rod is seen at: its upright side is never lit like a top face, nor as dark
# as a dark object (all dark colours are near grey, so chroma tells nothing there).
_ROD_LIGHTNESS = (30.0, 75.0)


def _size_opencv_pool() -> None:
    """OpenCV's own thread pool follows ``VFMPC_THREADS`` like the Rust pool and torch, so
    with ``VFMPC_THREADS=1`` tracking takes one core beside the model."""
    raw = os.environ.get("VFMPC_THREADS")
    if raw and raw.isdigit() and int(raw) >= 1:
        cv2.setNumThreads(int(raw))


def _inverse(transform: np.ndarray) -> np.ndarray:
    return cv2.invertAffineTransform(np.asarray(transform, np.float64))


def _lab(rgb: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(rgb.astype(np.float32) * (1.0 / 255.0), cv2.COLOR_RGB2Lab)


def _face_channel(lab: np.ndarray, seed: np.ndarray, scale: float) -> np.ndarray:
    """float32 in [0, 1]: 1 at the face's colour, falling linearly with the Lab distance
    from it to 0 at ``scale``."""
    distance = np.sqrt(np.sum((lab - seed) ** 2, axis=2))
    return np.clip(1.0 - distance / scale, 0.0, 1.0).astype(np.float32)


def _palette(rgb: np.ndarray) -> np.ndarray:
    """bool [32, 32, 32]: the RGB colours of ``rgb`` as occupied bins, each grown by a bin."""
    bins = 256 // _PALETTE_BIN
    table = np.zeros((bins + 2,) * 3, bool)
    q = rgb.reshape(-1, 3) // _PALETTE_BIN + 1
    table[q[:, 0], q[:, 1], q[:, 2]] = True
    grown = np.zeros_like(table)
    for dr in (-1, 0, 1):
        for dg in (-1, 0, 1):
            for db in (-1, 0, 1):
                grown[1:-1, 1:-1, 1:-1] |= table[1 + dr:bins + 1 + dr, 1 + dg:bins + 1 + dg, 1 + db:bins + 1 + db]
    return grown[1:-1, 1:-1, 1:-1]


def _known(palette: np.ndarray, rgb: np.ndarray, channel: np.ndarray, width: int) -> np.ndarray:
    """bool [h, w]: False on occluders (the rod, an object come close): blobs at least
    ``width`` pixels across of colours not seen around the face at first, or of colours
    nearer the face's than anything around it was (a pale rod over a pale face); thinner
    runs are the blends along edges that moved."""
    q = rgb // _PALETTE_BIN
    new = ~palette[q[..., 0], q[..., 1], q[..., 2]] | ((channel > 0.15) & (channel < 0.85))
    return cv2.morphologyEx(new.astype(np.uint8), cv2.MORPH_OPEN, np.ones((width, width), np.uint8)) == 0


def _rod_chroma(rgb: Sequence[float]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Lab lightness, a and b of the colour ``rgb`` shaded from black to fully lit: the
    chroma a shaded surface of that colour has at each lightness."""
    shades = np.linspace(0.02, 1.0, 50, dtype=np.float32)[:, None] * np.asarray(rgb, np.float32)[None]
    lab = cv2.cvtColor(shades[None], cv2.COLOR_RGB2Lab)[0].astype(np.float64)
    return lab[:, 0], lab[:, 1], lab[:, 2]


def _rod_mask(lab: np.ndarray, chroma: tuple[np.ndarray, np.ndarray, np.ndarray], grow: int) -> np.ndarray:
    """bool [h, w]: the pusher rod — pixels of the rod's colour at their lightness (not lit
    like a top face) in regions that reach the image's border (the rod stands up out of the
    picture; the objects lie in the bin), grown by ``grow`` pixels for the blended edges."""
    lightness, a, b = chroma
    expected_a = np.interp(lab[..., 0], lightness, a)
    expected_b = np.interp(lab[..., 0], lightness, b)
    like = (np.hypot(lab[..., 1] - expected_a, lab[..., 2] - expected_b) <= _ROD_CHROMA) \
        & (lab[..., 0] >= _ROD_LIGHTNESS[0]) & (lab[..., 0] <= _ROD_LIGHTNESS[1])
    count, labels = cv2.connectedComponents(like.astype(np.uint8), connectivity=4)
    if count <= 1:
        return np.zeros(like.shape, bool)
    edge = np.unique(np.concatenate([labels[0], labels[-1], labels[:, 0], labels[:, -1]]))
    rod = np.isin(labels, edge[edge > 0])
    if grow > 0 and rod.any():
        rod = cv2.dilate(rod.astype(np.uint8), np.ones((2 * grow + 1,) * 2, np.uint8)) > 0
    return rod


def _angle(linear: np.ndarray) -> float:
    """The turn (degrees) of the rotation nearest to a 2x2 matrix."""
    return float(np.degrees(np.arctan2(linear[1, 0] - linear[0, 1], linear[0, 0] + linear[1, 1])))


def _corners(shape: tuple[int, int]) -> np.ndarray:
    h, w = shape
    return np.array([[0, 0], [w, 0], [0, h], [w, h]], np.float64)


def _foreshortening(linear: np.ndarray, min_turn: float) -> np.ndarray | None:
    """The 2x2 J (symmetric, largest singular value 1) with ``linear`` ∝ J R(θ) J⁻¹: how the
    camera foreshortens the plane of a face, read off the face's affine motion once it has
    turned by at least ``min_turn`` degrees; None when ``linear`` is no such turn."""
    det = float(np.linalg.det(linear))
    if det <= 0:
        return None
    values, vectors = np.linalg.eig(linear / np.sqrt(det))
    if abs(values[0].imag) < np.sin(np.radians(min_turn)):
        return None
    # In the basis (Re v, Im v) of an eigenvector v the motion is a rotation.
    basis = np.column_stack([vectors[:, 0].real, vectors[:, 0].imag])
    u, s, _ = np.linalg.svd(basis)
    if s[1] < 0.3 * s[0]:
        return None
    return u @ np.diag([1.0, s[1] / s[0]]) @ u.T


@dataclass
class _Face:
    """The object face under one or more designated points, and its first-frame template."""

    anchors: list[int]  # the designated points it carries
    seed: np.ndarray  # [3] Lab colour of the face
    scale: float  # Lab distance at which the face channel reaches 0
    template: np.ndarray  # float32 [h, w]: the face channel around the face, first frame
    origin: np.ndarray  # (x, y) of the template's top-left pixel in the first frame
    support: np.ndarray  # uint8 [h, w]: the face and a ring around it (_ROD_RING where the rod stood)
    mask: np.ndarray  # bool [size, size]: the face in the first frame
    centre: np.ndarray  # (x, y) of the face's centroid in the first frame
    background: bool  # no object outline around the point: held still
    round: bool  # an elliptic face (a cylinder's top): its turning cannot be seen
    palette: np.ndarray  # bool [32, 32, 32]: the colours around the face at first
    warp: np.ndarray = field(default_factory=lambda: _IDENTITY.copy())  # first frame -> now
    step: np.ndarray = field(default_factory=lambda: _IDENTITY.copy())  # the last step's motion
    shape: np.ndarray = field(default_factory=lambda: np.eye(2))  # foreshortening J, learnt
    shapes: list = field(default_factory=list)  # its estimates so far
    zoom: float = 1.0  # how much larger the face is seen now than at first (learnt, see _refine)
    seen: np.ndarray | None = None  # the frame the estimate (warp) was made on
    seen_rod: np.ndarray | None = None  # and the rod's pixels in it


class FlowTracker:
    """Designated-pixel tracking by registration of each point's object face to the first
    frame (see the module docstring); the default tracker of ``visual_mpc``, ``servo`` and
    of ``vfmpc eval``'s measurement.

    Parameters
    ----------
    image_size: the task resolution the pixels are expressed in.
    size: the camera resolution tracking runs at (``None``: the observation image itself).
    radius: the largest distance, in task pixels, of a face pixel from its point; a
        same-coloured region reaching further round it is the background.
    colour_tolerance: the largest Lab distance within which a pixel has the face's colour
        (the tolerance used is 0.4 times the contrast to the face's surroundings, if less).
    margin: width of the ring around the face, in task pixels, that the template holds.
    search: task pixels around the prediction searched by template matching each update.
    occlusion: face-channel difference above which a pixel disagrees with the template.
    jump_cost: agreement lost per (task px)² a candidate lies from both the prediction and
        the previous estimate, beyond the first 1.5 px (a push moves a point that far in
        one step; a same-coloured neighbour lies further).
    max_turn: the largest turn, in degrees per update, taken as real.
    refine: try an affine refinement after the rigid fit (and learn the foreshortening).
    learn_shape: learn each face's foreshortening from its affine motion.
    rod_rgb: the pusher rod's colour (``ROD_RGB``, the simulator's): where the rod is seen it
        hides what lies beneath, whatever the colour of the face; ``None``: no rod known.
    static_gain: where a face's frame region has not changed since the last update, the last
        estimate stands unless a new fit agrees better by this much (a still scene gives a still
        estimate); ``None``: no such rule (for comparisons).
    first_frame_rod: read the rod in the first frame as standing in front of the faces it
        touches (a face it splits is joined across it; the ring under it is not taken as a
        misfit when the face is seen there later); ``False``: no such reading (for comparisons).
    """

    def __init__(
        self,
        image_size: int,
        size: int | None = 256,
        radius: float = 16.0,
        colour_tolerance: float = 8.0,
        margin: float = 1.5,
        search: float = 5.0,
        occlusion: float = 0.5,
        jump_cost: float = 0.02,
        max_turn: float = 60.0,
        refine: bool = True,
        learn_shape: bool = True,
        rod_rgb: Sequence[float] | None = ROD_RGB,
        static_gain: float | None = _STATIC_GAIN,
        first_frame_rod: bool = True,
    ):
        if isinstance(image_size, bool) or not isinstance(image_size, (int, np.integer)) or image_size < 8:
            raise ValueError(f"image_size: expected an int >= 8, got {image_size!r}")
        if size is not None and (isinstance(size, bool) or not isinstance(size, (int, np.integer)) or size < 16):
            raise ValueError(f"size: expected an int >= 16 or None, got {size!r}")
        for name, value in (("radius", radius), ("colour_tolerance", colour_tolerance), ("margin", margin),
                            ("search", search), ("occlusion", occlusion), ("max_turn", max_turn)):
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not np.isfinite(value) or value <= 0:
                raise ValueError(f"{name}: expected a positive number, got {value!r}")
        if isinstance(jump_cost, bool) or not isinstance(jump_cost, (int, float)) or not jump_cost >= 0:
            raise ValueError(f"jump_cost: expected a number >= 0, got {jump_cost!r}")
        if static_gain is not None and (isinstance(static_gain, bool) or not isinstance(static_gain, (int, float))
                                        or not 0 <= static_gain < 1):
            raise ValueError(f"static_gain: expected a number in [0, 1) or None, got {static_gain!r}")
        self.image_size = int(image_size)
        self.size = int(size) if size is not None else self.image_size
        self.scale = self.size / self.image_size
        self.radius = float(radius)
        self.colour_tolerance = float(colour_tolerance)
        self.margin = float(margin)
        self.search = float(search)
        self.occlusion = float(occlusion)
        self.jump_cost = float(jump_cost)
        self.max_turn = float(max_turn)
        self.refine = bool(refine)
        self.learn_shape = bool(learn_shape)
        self.static_gain = None if static_gain is None else float(static_gain)
        self.first_frame_rod = bool(first_frame_rod)
        if rod_rgb is not None:
            rod = np.asarray(rod_rgb, np.float64) if not isinstance(rod_rgb, str) else np.zeros(0)
            if rod.shape != (3,) or not np.all((rod >= 0) & (rod <= 1)):
                raise ValueError(f"rod_rgb: expected three numbers in [0, 1] or None, got {rod_rgb!r}")
            self.rod_rgb: tuple[float, float, float] | None = (float(rod[0]), float(rod[1]), float(rod[2]))
            self._rod_chroma = _rod_chroma(self.rod_rgb)
        else:
            self.rod_rgb = None
        self.pixels = np.zeros((0, 2))
        self.last_update_s = 0.0
        self._faces: list[_Face] = []
        self._anchors = np.zeros((0, 2))
        _size_opencv_pool()

    # -- frames -----------------------------------------------------------------------------
    def capture(self, env: Any, obs: dict) -> np.ndarray:
        """The RGB frame to track on: the observation, or the camera read at ``size`` (from
        ``env``, or the env under its Gymnasium wrappers)."""
        from vfmpc.sim.points import push_env

        if self.size == self.image_size:
            return _check_rgb(obs["image"])
        return _check_rgb(push_env(env).render_camera(self.size))

    def _prepare(self, frame: np.ndarray) -> np.ndarray:
        frame = _check_rgb(frame)
        if frame.shape[:2] != (self.size, self.size):
            raise ValueError(f"frame: expected {self.size}x{self.size}, got {frame.shape[:2]}")
        return frame

    def reset(self, env: Any, obs: dict, pixels: np.ndarray) -> None:
        self.reset_frame(self.capture(env, obs), pixels)

    def reset_frame(self, frame: np.ndarray, pixels: np.ndarray) -> None:
        """Start tracking ``pixels`` (task resolution) on the RGB frame ``frame``.

        A pixel outside the image raises ``ValueError`` naming it; a pixel on the background
        (its same-coloured region reaches ``radius`` round it) warns and is tracked as
        background: it stays where it is."""
        pixels = check_pixels(pixels)
        outside = np.flatnonzero(np.any((pixels < -0.5) | (pixels > self.image_size - 0.5), axis=1))
        if outside.size:
            i = int(outside[0])
            raise ValueError(f"pixels[{i}]: {pixels[i].tolist()} lies outside the "
                             f"{self.image_size}x{self.image_size} image")
        rgb = self._prepare(frame)
        lab = _lab(rgb)
        rod = self._rod(lab)
        rgb = rgb.copy()  # kept: what each face's region is compared with until its estimate moves
        self.pixels = pixels.copy()
        self._anchors = rescale_pixels(pixels, self.image_size, self.size)[:, ::-1]  # (x, y)
        self._faces = []
        for i, anchor in enumerate(self._anchors):
            shared = next((f for f in self._faces if not f.background and f.mask[self._pixel(anchor)]), None)
            if shared is not None:  # a second point on a face already followed moves with it
                shared.anchors.append(i)
                continue
            face = self._face(rgb, lab, anchor, i, rod if self.first_frame_rod else None)
            face.seen, face.seen_rod = rgb, rod
            if face.background:
                warnings.warn(f"pixels[{i}]: {pixels[i].tolist()} lies on the background (no object outline "
                              "around it): it is tracked as background and stays where it is", stacklevel=2)
            self._faces.append(face)

    def _pixel(self, anchor: np.ndarray) -> tuple[int, int]:
        """(row, col) of the render pixel under an (x, y) anchor."""
        return (int(np.clip(round(anchor[1]), 0, self.size - 1)), int(np.clip(round(anchor[0]), 0, self.size - 1)))

    @staticmethod
    def _component(distance: np.ndarray, near: np.ndarray, anchor_disk: np.ndarray, tolerance: float) -> np.ndarray:
        """The region of the anchor's colour (within ``tolerance``) connected to the anchor."""
        similar = (distance <= tolerance) & near
        _, labels = cv2.connectedComponents(similar.astype(np.uint8), connectivity=4)
        counts = np.bincount(labels[anchor_disk & (labels > 0)], minlength=labels.max() + 1)
        if counts.size == 0 or counts.max() == 0:
            return np.zeros_like(similar)
        return labels == int(np.argmax(counts))

    def _face(self, rgb: np.ndarray, lab: np.ndarray, anchor: np.ndarray, index: int,
              rod: np.ndarray | None = None) -> _Face:
        """The face under ``anchor`` (the same-coloured region around it) and its template;
        where the first frame's ``rod`` (bool [size, size]) splits the face, joined across
        it (``_across_rod``) and the rod cut out of the template (``_open_edges``)."""
        size, scale = self.size, self.scale
        radius = self.radius * scale
        ys, xs = np.mgrid[0:size, 0:size]
        from_anchor = np.hypot(xs - anchor[0], ys - anchor[1])
        near = from_anchor <= radius
        anchor_disk = from_anchor <= max(1.0, 0.75 * scale)
        r, c = self._pixel(anchor)
        k = max(1, int(round(scale / 4)))
        seed = np.median(lab[max(r - k, 0): r + k + 1, max(c - k, 0): c + k + 1].reshape(-1, 3), axis=0)
        distance = np.sqrt(np.sum((lab - seed) ** 2, axis=2))
        # A face at a tight tolerance shows the colours around it; the tolerance used is a
        # share of the nearest of them, so a low-contrast object gets a tight one.
        face = self._component(distance, near, anchor_disk, min(2.0, self.colour_tolerance))
        blend = max(1, int(round(scale / 2)))
        outer = cv2.dilate(face.astype(np.uint8), np.ones((2 * blend + 1 + 2 * int(scale),) * 2, np.uint8)) > 0
        inner = cv2.dilate(face.astype(np.uint8), np.ones((2 * blend + 1,) * 2, np.uint8)) > 0
        around = distance[outer & ~inner & near]
        contrast = float(np.percentile(around, 10)) if around.size else self.colour_tolerance
        tolerance = float(np.clip(0.4 * contrast, 1.0, self.colour_tolerance))
        face = self._component(distance, near, anchor_disk, tolerance)
        rim = near & (from_anchor > radius - 1.5)
        background = bool(face[rim].mean() > 0.25) if face.any() else True
        if face.sum() < 4:
            face = anchor_disk
        joined = False
        rod_in_front = rod is not None and not background and not rod[r, c]
        if rod_in_front:
            # The rod with its edge blend: the pixels it covers or tints in the first frame.
            grown = cv2.dilate(rod.astype(np.uint8), np.ones((2 * blend + 1,) * 2, np.uint8)) > 0
            across = self._across_rod(face, (distance <= tolerance) & near & ~rim, grown, blend, xs, ys)
            if across is not None:
                face, joined = across, True
        round_face = False
        contours, _ = cv2.findContours(face.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        outline = max(contours, key=cv2.contourArea) if contours else None
        if outline is not None and len(outline) >= 5:
            ellipse = np.zeros(face.shape, np.uint8)
            cv2.ellipse(ellipse, cv2.fitEllipse(outline), 1, -1)
            union = np.logical_or(ellipse > 0, face).sum()
            round_face = bool(np.logical_and(ellipse > 0, face).sum() >= 0.93 * max(union, 1))
        band = max(1, int(round(self.margin * scale)))
        support = cv2.dilate(face.astype(np.uint8), cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * band + 1,) * 2))
        ys_s, xs_s = np.nonzero(support)
        x0, x1 = max(xs_s.min() - 2, 0), min(xs_s.max() + 3, size)
        y0, y1 = max(ys_s.min() - 2, 0), min(ys_s.max() + 3, size)
        channel_scale = max(contrast, 2.0 * tolerance)
        template = _face_channel(lab[y0:y1, x0:x1], seed, channel_scale)
        if joined:
            self._open_edges(template, support, grown, anchor_disk, (x0, y0, x1, y1))
        elif rod_in_front:
            self._rod_ring(support, grown, face, anchor_disk, (distance <= tolerance) & near & ~rim)
        return _Face([index], seed.astype(np.float32), channel_scale, template, np.array([x0, y0], np.float64),
                     np.ascontiguousarray(support[y0:y1, x0:x1]), face,
                     np.array([xs[face].mean(), ys[face].mean()], np.float64), background, round_face,
                     _palette(rgb[y0:y1, x0:x1]))

    def _across_rod(self, face: np.ndarray, same: np.ndarray, grown: np.ndarray, blend: int, xs: np.ndarray,
                    ys: np.ndarray) -> np.ndarray | None:
        """The face joined with the pieces of it seen beyond the rod, where the rod stands in
        front of it in the first frame and splits it; None where nothing says so.

        A piece is joined when it has the face's colour (``same``), touches the rod's other
        side along the same stretch of the rod as the face touches this side (a rigid face
        under a band: its two parts meet the band over one stretch), and the strip between
        them across the rod is all rod — a strip of table or of another colour between
        them is a gap between two objects. The strip under the rod joins the face."""
        reach = cv2.dilate(grown.astype(np.uint8), np.ones((2 * blend + 3,) * 2, np.uint8)) > 0
        face_contact = face & reach
        least = 2.0 * self.scale  # render px of contact that count as a touch
        if face_contact.sum() < least:
            return None
        around = cv2.dilate(face.astype(np.uint8), np.ones((int(8 * self.scale) | 1,) * 2, np.uint8)) > 0
        rod_near = np.column_stack([xs[grown & around], ys[grown & around]]).astype(np.float32)
        if len(rod_near) < 10:
            return None
        vx, vy, x0, y0 = cv2.fitLine(rod_near, cv2.DIST_L2, 0, 0.01, 0.01).ravel()
        along = (xs - x0) * vx + (ys - y0) * vy  # along the rod's axis
        across = (ys - y0) * vx - (xs - x0) * vy  # across it, 0 on the axis
        face_side = float(np.median(across[face_contact]))
        face_lo, face_hi = np.percentile(along[face_contact], [5, 95])
        count, labels = cv2.connectedComponents((same & ~face & ~grown).astype(np.uint8), connectivity=4)
        joined = face.copy()
        for k in range(1, count):
            piece = labels == k
            contact = piece & reach
            if contact.sum() < least:
                continue
            piece_side = float(np.median(across[contact]))
            if piece_side * face_side >= 0:  # on the face's own side of the rod: no split
                continue
            piece_lo, piece_hi = np.percentile(along[contact], [5, 95])
            lo, hi = max(face_lo, piece_lo), min(face_hi, piece_hi)
            if hi - lo < max(least, _JOIN_OVERLAP * min(face_hi - face_lo, piece_hi - piece_lo)):
                continue
            strip = (along >= lo) & (along <= hi) & (across >= min(face_side, piece_side)) \
                & (across <= max(face_side, piece_side))
            if not strip.any() or (grown | face | piece)[strip].mean() < _JOIN_COVERED:
                continue
            joined |= piece | (strip & grown)
        return joined if joined.sum() > face.sum() else None

    @staticmethod
    def _rod_ring(support: np.ndarray, grown: np.ndarray, face: np.ndarray, anchor_disk: np.ndarray,
                  same: np.ndarray) -> None:
        """Mark (in place, as ``_ROD_RING``) the support's ring pixels that the rod covers in
        the first frame: the face may go on under the rod there (the rod over its end), so
        where the face's colour is seen there later it counts as hidden, not as a misfit,
        while the table seen there still agrees with the ring. Not where another region of
        the face's colour (``same``) lies near (``_TWIN_SHARE``): a template open on one side
        slides onto a twin of its colour as the rod hides the face."""
        if (same & ~face & ~grown).sum() >= _TWIN_SHARE * face.sum():
            return
        support[grown & (support > 0) & ~face & ~anchor_disk] = _ROD_RING

    @staticmethod
    def _open_edges(template: np.ndarray, support: np.ndarray, grown: np.ndarray, anchor_disk: np.ndarray,
                    box: tuple[int, int, int, int]) -> None:
        """For a face the rod stands in front of in the first frame: cut the rod and the
        blend along it out of the support (in place) and fill the template there from the
        face (``cv2.inpaint``): the face goes on unseen under the rod, so the rod's outline
        is no edge of the face, and ECC's pre-smoothing must not see it either."""
        x0, y0, x1, y1 = box
        cut = grown[y0:y1, x0:x1] & ~anchor_disk[y0:y1, x0:x1] & (support[y0:y1, x0:x1] > 0)
        if not cut.any():
            return
        support[y0:y1, x0:x1][cut] = 0
        template[:] = cv2.inpaint(template, cut.astype(np.uint8), 3, cv2.INPAINT_TELEA)

    # -- tracking ---------------------------------------------------------------------------
    def update(self, frame: np.ndarray) -> np.ndarray:
        """Advance the track to RGB frame ``frame``; returns the new pixels (task resolution)."""
        start = time.perf_counter()
        frame = self._prepare(frame).copy()  # a face whose estimate moves keeps it (_Face.seen)
        pixels = np.empty((len(self._anchors), 2))
        if any(not f.background for f in self._faces):
            lab = _lab(frame)
            rod = self._rod(lab)
            for face in self._faces:
                if not face.background:
                    self._follow(face, frame, lab, rod)
        for face in self._faces:
            pixels[face.anchors] = _apply(face.warp, self._anchors[face.anchors])[:, ::-1]
        self.pixels = rescale_pixels(pixels, self.size, self.image_size)
        self.last_update_s = time.perf_counter() - start
        return self.pixels.copy()

    def _rod(self, lab: np.ndarray) -> np.ndarray | None:
        """The pusher rod's pixels in a frame (None when no rod is known)."""
        if self.rod_rgb is None:
            return None
        return _rod_mask(lab, self._rod_chroma, max(1, int(round(self.scale / 2))))

    @staticmethod
    def _unchanged(face: _Face, crop: np.ndarray, channel: np.ndarray, rod: np.ndarray | None,
                   lo: np.ndarray, hi: np.ndarray) -> bool:
        """No pixel of the region changed by more than ``_STATIC_LEVELS`` since the frame the
        face's estimate was made on, leaving out the rod's pixels (now or then) that are not of
        the face's colour: the rod may move beside a face that stays put (pressing on it, or
        drawing back), and where it covers no face it says nothing of where the face is.
        Compared with that frame, not the last one, a face creeping by less than the levels
        an update (a low-contrast face pushed slowly) still shows its move."""
        before = face.seen[lo[1]:hi[1], lo[0]:hi[0]]
        changed = np.abs(crop.astype(np.int16) - before.astype(np.int16)).max(axis=2) > _STATIC_LEVELS
        if rod is not None and face.seen_rod is not None:
            rods = rod[lo[1]:hi[1], lo[0]:hi[0]] | face.seen_rod[lo[1]:hi[1], lo[0]:hi[0]]
            changed &= ~(rods & (channel < 0.5))
        return not changed.any()

    def _region(self, face: _Face, warp: np.ndarray, pad: float) -> tuple[np.ndarray, np.ndarray] | None:
        """Top-left and bottom-right corners of the frame region the warped template covers,
        grown by ``pad`` pixels (None when it leaves the frame)."""
        placed = _apply(warp, _corners(face.template.shape) + face.origin)
        lo = np.clip(np.floor(placed.min(0) - pad), 0, self.size).astype(int)
        hi = np.clip(np.ceil(placed.max(0) + pad + 1), 0, self.size).astype(int)
        if np.any(hi - lo < 8):
            return None
        return lo, hi

    @staticmethod
    def _local(face: _Face, warp: np.ndarray, lo: np.ndarray) -> np.ndarray:
        """``warp`` (first frame -> now) as a map from template to region coordinates."""
        local = np.asarray(warp, np.float64).copy()
        local[:, 2] = warp[:, :2] @ face.origin + warp[:, 2] - lo
        return local

    @staticmethod
    def _global(face: _Face, local: np.ndarray, lo: np.ndarray) -> np.ndarray:
        out = np.asarray(local, np.float64).copy()
        out[:, 2] = local[:, 2] - local[:, :2] @ face.origin + lo
        return out

    def _follow(self, face: _Face, frame: np.ndarray, lab: np.ndarray, rod: np.ndarray | None) -> None:
        predicted = _compose(face.step, face.warp)  # the last step's motion again
        region = self._region(face, predicted, self.search * self.scale)
        if region is None:
            return
        lo, hi = region
        crop = frame[lo[1]:hi[1], lo[0]:hi[0]]
        channel = _face_channel(lab[lo[1]:hi[1], lo[0]:hi[0]], face.seed, face.scale)
        known = _known(face.palette, crop, channel, max(3, int(round(self.scale)) + 1))
        if rod is not None:
            known &= ~rod[lo[1]:hi[1], lo[0]:hi[0]]
        unchanged = self.static_gain is not None and self._unchanged(face, crop, channel, rod, lo, hi)
        matched = self._match(face, channel, predicted, lo)
        # A round face turns unseen: it only translates.
        motion = cv2.MOTION_TRANSLATION if face.round else cv2.MOTION_EUCLIDEAN
        starts: list[np.ndarray] = []
        turned = [] if face.round else [self._turned(face, predicted, d) for d in _START_TURNS]
        for s in (predicted, face.warp, matched, *turned):
            if all(np.abs(s - k).max() > 1e-3 for k in starts):
                starts.append(s)
        # Register from each start; the result that agrees best with the template wins, less
        # a cost for landing far from both the prediction and the previous estimate (a
        # same-coloured object nearby can agree as well). Holding still competes at a
        # discount; when nothing converges (the face hidden under the rod) the track holds.
        held = self._agreement(face, channel, known, face.warp, lo)
        best, best_score = None, held - _HOLD_DISCOUNT
        anchors = self._anchors[face.anchors]
        for s in starts:
            refined = self._register(face, channel, known, s, lo, motion, rectify=True)
            if refined is None and np.abs(s - matched).max() <= 1e-3:
                # The match itself competes when its registration fails: as the rod arrives
                # over a small face, the little that is seen of it beside the rod gives ECC
                # too little to converge on, while the match still finds the face's outline.
                # It keeps the size of the last estimate: repeated step after step, the
                # predicted growth would run on after the face has stopped growing.
                refined = self._resized(face, matched, face.warp)
            if refined is None or abs(_angle(_compose(refined, _inverse(face.warp))[:, :2])) > self.max_turn:
                continue
            jump = min(np.abs(_apply(refined - guess, anchors)).max() for guess in (predicted, face.warp)) / self.scale
            jump = max(jump - _FREE_JUMP, 0.0)
            agreement, outline, inside = self._agreement(face, channel, known, refined, lo, outline=True)
            if jump > 0 and outline < _JUMP_OUTLINE:
                # A jump must show the face's outline: a ring that mostly has the face's
                # colour is a larger region of it (a same-coloured object) the face slid into.
                continue
            if inside is not None and inside < _FACE_AGREEMENT:
                # Where it says the face is seen, a candidate must show the face's colour: a
                # fit that lays the face on the table beside the arriving rod, its ring on
                # plain table and the rest under the rod, scores well without it.
                continue
            score = agreement - self.jump_cost * jump**2
            if score > best_score:
                best, best_score = refined, score
        learnt = face.zoom, face.shape, len(face.shapes)
        if best is not None and self.refine and not face.round:
            best = self._refine(face, channel, known, best, best_score, lo)
        if best is not None and unchanged \
                and np.abs(_apply(best, anchors) - _apply(face.warp, anchors)).max() < _STATIC_MOVE * self.scale \
                and self._agreement(face, channel, known, best, lo) < held + self.static_gain:
            # Nothing changed around the face: the last estimate stands unless a fit agrees
            # clearly better (one left unrefined as the face stopped may still be refined) or
            # moves it a long way (a wrong estimate corrected once the scene is still); what the
            # refinement learnt from the fit goes with it.
            best = None
            face.zoom, face.shape = learnt[0], learnt[1]
            del face.shapes[learnt[2]:]
        if best is None:
            face.step = _IDENTITY.copy()
        else:
            face.step = _compose(best, _inverse(face.warp))
            face.warp = best
            face.seen, face.seen_rod = frame, rod

    def _refine(self, face: _Face, channel: np.ndarray, known: np.ndarray, rigid: np.ndarray, score: float,
                lo: np.ndarray) -> np.ndarray:
        """An affine registration from the rigid one: it teaches the face's foreshortening
        and replaces the rigid fit when it agrees better without moving the points far."""
        refined = self._register(face, channel, known, rigid, lo, cv2.MOTION_AFFINE, rectify=False)
        if refined is None:
            return rigid
        singular = np.linalg.svd(refined[:, :2], compute_uv=False)
        if not (0.5 <= singular.min() and singular.max() <= 2.0 and 0.8 <= singular.prod() <= 1.25):
            return rigid
        agreement = self._agreement(face, channel, known, refined, lo)
        if agreement >= _LEARN_SCORE and agreement > score - _REFINE_GAIN \
                and self._seen_share(face, known, refined, lo) >= _ZOOM_SEEN:
            # The face's size follows the affine fits that agree as well as the rigid one: a
            # face pushed towards the camera grows, and a rigid fit of the first frame's size
            # slides a point off its centre by as much. Only a face seen whole teaches it:
            # the rod over a part of it pulls an affine fit's size.
            zoom = float(np.sqrt(np.linalg.det(refined[:, :2])))
            zoom = float(np.clip(zoom, face.zoom * (1 - _ZOOM_STEP), face.zoom * (1 + _ZOOM_STEP)))
            face.zoom = float(np.clip(zoom, *_ZOOM_RANGE))
        if self.learn_shape and agreement >= _LEARN_SCORE and agreement > score:
            estimate = _foreshortening(refined[:, :2], _LEARN_TURN)
            if estimate is not None:
                face.shapes.append(estimate)
                face.shape = np.median(np.stack(face.shapes), axis=0)
        anchors = self._anchors[face.anchors]
        moved = np.abs(_apply(refined, anchors) - _apply(rigid, anchors)).max()
        if agreement > score + _REFINE_GAIN and moved <= _REFINE_MOVE * self.scale:
            return refined
        if agreement > score + _REFINE_CLEAR and moved <= _REFINE_FAR * self.scale:
            # A refinement that agrees far better may move the points further: late in a
            # fast turn of an L or T the rigid fit (of the learnt foreshortening and zoom)
            # can lag the face by 1-2 px where the affine fit lies on it.
            return refined
        return rigid

    def _seen_share(self, face: _Face, known: np.ndarray, warp: np.ndarray, lo: np.ndarray) -> float:
        """The share of the template's support that no occluder hides under ``warp``."""
        h, w = face.template.shape
        visible = cv2.warpAffine(known.astype(np.uint8), self._local(face, warp, lo), (w, h),
                                 flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_CONSTANT,
                                 borderValue=0) > 0
        return float(visible[face.support > 0].mean())

    def _agreement(self, face: _Face, channel: np.ndarray, known: np.ndarray, warp: np.ndarray,
                   lo: np.ndarray, outline: bool = False) -> Any:
        """How well the region matches the template under ``warp``: the mean over the
        template's support of 1 - |difference| / ``occlusion`` (at least 0), where a pixel
        under an occluder counts ``_HIDDEN_AGREEMENT`` — the same yardstick for every
        candidate. With ``outline``, (that, the mean over the seen ring round the face, the mean
        over the seen face — None when less than ``_FACE_SEEN`` of it is seen).

        Hidden pixels count about what a right fit's seen ones agree: at 1/2, a candidate
        gained by sliding the template's ring off the rod onto plain table (which agrees
        better than 1/2) — a jump away from the rod just as it arrives over the face; at
        the candidate's own mean (not counted), one gained by hiding its misfit under it."""
        local = self._local(face, warp, lo)
        h, w = face.template.shape
        seen = cv2.warpAffine(channel, local, (w, h), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                              borderMode=cv2.BORDER_CONSTANT, borderValue=-1.0)
        visible = cv2.warpAffine(known.astype(np.uint8), local, (w, h), flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP,
                                 borderMode=cv2.BORDER_CONSTANT, borderValue=1) > 0
        support = face.support > 0
        visible &= ~((face.support == _ROD_RING) & (seen > 0.5))  # see _rod_ring
        agree = np.clip(1.0 - np.abs(seen - face.template) / self.occlusion, 0.0, 1.0)
        score = float(np.where(visible, agree, _HIDDEN_AGREEMENT)[support].mean())
        if not outline:
            return score
        ring = visible & support & (face.template <= 0.5)
        inside = support & (face.template > 0.5)
        seen_face = visible & inside
        face_agreement = float(agree[seen_face].mean()) if seen_face.sum() >= _FACE_SEEN * inside.sum() else None
        return score, float(agree[ring].mean()) if ring.any() else 1.0, face_agreement

    @staticmethod
    def _resized(face: _Face, warp: np.ndarray, like: np.ndarray) -> np.ndarray:
        """``warp`` scaled about the face's centre to the size (determinant) of ``like``."""
        centre = _apply(warp, face.centre[None])[0]
        out = np.asarray(warp, np.float64).copy()
        out[:, :2] *= np.sqrt(abs(np.linalg.det(like[:, :2])) / max(abs(np.linalg.det(warp[:, :2])), 1e-9))
        out[:, 2] = centre - out[:, :2] @ face.centre
        return out

    def _turned(self, face: _Face, warp: np.ndarray, degrees: float) -> np.ndarray:
        """``warp`` followed by a turn of the face by ``degrees`` about its centre (in its
        plane: J R J⁻¹ with the face's foreshortening J)."""
        c, s = np.cos(np.radians(degrees)), np.sin(np.radians(degrees))
        linear = face.shape @ np.array([[c, -s], [s, c]]) @ np.linalg.inv(face.shape)
        centre = _apply(warp, face.centre[None])[0]
        return _compose(np.hstack([linear, (centre - linear @ centre)[:, None]]), warp)

    def _match(self, face: _Face, channel: np.ndarray, predicted: np.ndarray, lo: np.ndarray) -> np.ndarray:
        """Template matching of the face over the search region, under the predicted turn
        and shape (turned by ``_MATCH_TURNS``) and under the last estimate's: the best
        translation and turn, mildly preferring the predicted place.

        The last estimate's turn is matched as well because the prediction repeats the last
        step's turn: when a fast turn stops (the face pushed against the bin's wall) and no
        registration converges, the match alone decides, and under the predicted turn only
        it kept the face spinning on about its centre, step after step. After a slow turn
        the two guesses differ by little more than noise, and the second only perturbed
        tracks under the rod: it is tried after a turn of more than ``_HELD_TURN``."""
        best, best_score = predicted, -np.inf
        turns = (0.0,) if face.round else _MATCH_TURNS
        guesses = [self._turned(face, predicted, d) for d in turns]
        if not face.round and abs(_angle(face.step[:, :2])) > _HELD_TURN:
            held = face.warp.copy()
            held[:, 2] = _apply(predicted, face.centre[None])[0] - held[:, :2] @ face.centre
            guesses.append(held)
        for guess in guesses:
            local = self._local(face, guess, lo)
            box = _apply(local, _corners(face.template.shape))
            shift = np.floor(box.min(0)) - 1
            size = (int(np.ceil(box.max(0)[0] - shift[0])) + 2, int(np.ceil(box.max(0)[1] - shift[1])) + 2)
            placed = local.copy()
            placed[:, 2] -= shift
            patch = cv2.warpAffine(face.template, placed, size, flags=cv2.INTER_LINEAR)
            if patch.shape[0] >= channel.shape[0] or patch.shape[1] >= channel.shape[1] or patch.max() <= 0:
                continue
            scores = cv2.matchTemplate(channel, patch, cv2.TM_CCOEFF_NORMED)
            ys, xs = np.mgrid[0:scores.shape[0], 0:scores.shape[1]]
            scores -= _MATCH_PRIOR / self.scale**2 * ((xs - shift[0]) ** 2 + (ys - shift[1]) ** 2)
            at = np.unravel_index(int(np.argmax(scores)), scores.shape)
            if scores[at] > best_score:
                best, best_score = guess.copy(), float(scores[at])
                best[:, 2] += np.array([at[1] - shift[0], at[0] - shift[1]])
        return best

    def _register(self, face: _Face, channel: np.ndarray, known: np.ndarray, start: np.ndarray, lo: np.ndarray,
                  motion: int, rectify: bool) -> np.ndarray | None:
        """ECC registration of the template in the region's face channel from ``start``. With
        ``rectify``, both are first mapped through the inverse of the face's foreshortening,
        where its motion is rigid."""
        local = self._local(face, start, lo)
        template, support = face.template, face.support
        into_t = into_r = None
        if rectify and (np.abs(face.shape - np.eye(2)).max() > 1e-6 or abs(face.zoom - 1.0) > 1e-6):
            # The template is grown by the face's zoom, so that the motion left in the
            # rectified plane is a rigid one.
            inverse = np.linalg.inv(face.shape)
            into_t, into_r = self._canvas(face.zoom * inverse, template.shape), self._canvas(inverse, channel.shape)
            size_t, size_r = self._canvas_size(into_t, template.shape), self._canvas_size(into_r, channel.shape)
            template = cv2.warpAffine(template, into_t, size_t, flags=cv2.INTER_LINEAR)
            support = cv2.warpAffine(support, into_t, size_t, flags=cv2.INTER_NEAREST)
            channel = cv2.warpAffine(channel, into_r, size_r, flags=cv2.INTER_LINEAR)
            known = cv2.warpAffine(known.astype(np.uint8), into_r, size_r, flags=cv2.INTER_NEAREST) > 0
            local = _compose(into_r, _compose(local, _inverse(into_t)))
            if motion != cv2.MOTION_AFFINE:  # start from the nearest rigid motion
                u, _, vt = np.linalg.svd(local[:, :2])
                rotation = u @ vt
                centre = np.array([template.shape[1], template.shape[0]]) / 2.0
                local = np.hstack([rotation, (_apply(local, centre[None])[0] - rotation @ centre)[:, None]])
        refined = self._ecc(template, support, channel, known, local, motion)
        if refined is None:
            return None
        if into_t is not None:
            refined = _compose(_inverse(into_r), _compose(refined, into_t))
        return self._global(face, refined, lo)

    @staticmethod
    def _canvas(linear: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
        """``linear`` with the translation that keeps an image of ``shape`` at (0, 0)."""
        return np.hstack([linear, -(_corners(shape) @ linear.T).min(0)[:, None] + 1.0])

    @staticmethod
    def _canvas_size(transform: np.ndarray, shape: tuple[int, int]) -> tuple[int, int]:
        top = np.ceil(_apply(transform, _corners(shape)).max(0)).astype(int) + 2
        return int(top[0]), int(top[1])

    def _ecc(self, template: np.ndarray, support: np.ndarray, channel: np.ndarray, known: np.ndarray,
             local: np.ndarray, motion: int) -> np.ndarray | None:
        """OpenCV's ECC over the template's support, leaving out occluders where the face is
        expected and — for the rigid fits — blobs that disagree with the template (another
        object of the face's colour come close); None when too little is seen or it fails."""
        shape = (channel.shape[1], channel.shape[0])
        expected = cv2.warpAffine(template, local, shape, flags=cv2.INTER_LINEAR)
        placed_values = cv2.warpAffine(support, local, shape, flags=cv2.INTER_NEAREST)
        # The face's colour where the rod stood beside the face at first: the face, unseen then.
        placed = (placed_values > 0) & ~((placed_values == _ROD_RING) & (channel > 0.5))
        # An occluder hides the face; around the face it is "not the face", as expected.
        placed &= known | (expected < 0.5)
        mask = placed
        if motion != cv2.MOTION_AFFINE:
            # The affine fit goes without: a rigid fit's misfit along the edges would be cut.
            disagree = ((np.abs(expected - channel) > self.occlusion) & placed).astype(np.uint8)
            kernel = np.ones((max(3, int(round(self.scale)) + 1),) * 2, np.uint8)
            blobs = cv2.dilate(cv2.morphologyEx(disagree, cv2.MORPH_OPEN, kernel), np.ones((3, 3), np.uint8)) > 0
            mask = placed & ~blobs
        if mask.sum() < _MIN_VISIBLE * max(placed.sum(), 1):
            return None
        criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, _ECC_ITERATIONS, 1e-6)
        try:
            _, warp = cv2.findTransformECC(template, channel, local.astype(np.float32), motion, criteria,
                                           mask.astype(np.uint8), _ECC_BLUR)
        except cv2.error:  # it did not converge (the correlation fell, or a NaN)
            return None
        return warp.astype(np.float64)


TRACKERS = ("flow", "flow_v1", "oracle")


def check_tracker(kind: str) -> str:
    """``kind`` if it names a tracker ``make_tracker`` builds, else ValueError."""
    if kind not in TRACKERS:
        raise ValueError(f"tracker: expected one of {', '.join(TRACKERS)}, got {kind!r}")
    return kind


def make_tracker(
    kind: str,
    image_size: int,
    points: Sequence[DesignatedPoint] | None = None,
    **options: Any,
) -> PixelTracker:
    """``"flow"`` → ``FlowTracker`` (the default), ``"flow_v1"`` → ``FlowTrackerV1`` (the
    previous tracker, for comparisons); ``"oracle"`` → ``OracleTracker`` (needs ``points``).
    ``options`` go to the tracker's constructor (``size=...``, ...)."""
    if kind == "flow":
        return FlowTracker(image_size, **options)
    if kind == "flow_v1":
        from vfmpc.control.tracking_v1 import FlowTrackerV1

        return FlowTrackerV1(image_size, **options)
    if kind == "oracle":
        if points is None:
            raise ValueError("points: the oracle tracker needs the designated body points")
        return OracleTracker(points, image_size)
    check_tracker(kind)
    raise AssertionError(kind)  # check_tracker knows every kind handled above
