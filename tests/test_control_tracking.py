"""Designated-pixel tracking: ``FlowTracker`` on synthetic image sequences of known motion
(translation, rotation, an occluding band over the point, a same-coloured distractor, a
static scene), in PushEnv (checked against the simulator's projection, also through a
Gymnasium wrapper), and its bad input."""
from __future__ import annotations

import warnings

import cv2
import numpy as np
import pytest

from vfmpc.control import FlowTracker, OracleTracker, Servo, ground_truth_pixels, make_tracker, rescale_pixels
from vfmpc.eval.tasks import load_tasks

SIZE = 256  # the tracker's render size; pixels are given at 64x64
TASK = 64
SUPER = 4  # polygons are drawn at SUPER x SIZE and area-averaged: anti-aliased edges
BACKGROUND = (107, 107, 112)  # the table's grey
ROD = (190, 190, 186)


def _polygon(image: np.ndarray, points: np.ndarray, colour: tuple[int, int, int]) -> None:
    cv2.fillPoly(image, [np.round(points * SUPER).astype(np.int32)], colour, cv2.LINE_8)


def _box(centre: np.ndarray, half: tuple[float, float], angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    corners = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], np.float64) * half
    return corners @ np.array([[c, s], [-s, c]]) + centre


def _to_frame(canvas: np.ndarray) -> np.ndarray:
    return cv2.resize(canvas, (SIZE, SIZE), interpolation=cv2.INTER_AREA)


def _draw_object(canvas: np.ndarray, parts: list[np.ndarray], colour: tuple[int, int, int]) -> None:
    """A flat-shaded block: its darker side faces (the face shifted down by 6 px) under it."""
    side = tuple(int(0.6 * v) for v in colour)
    for part in parts:
        for k in range(1, 7):
            _polygon(canvas, part + [0.0, k], side)
    for part in parts:
        _polygon(canvas, part, colour)


def _scene(centre: np.ndarray, angle: float, shape: str = "box", colour=(200, 60, 60),
           distractor: np.ndarray | None = None, band: float | None = None, zoom: float = 1.0,
           squash: float = 1.0) -> np.ndarray:
    canvas = np.full((SIZE * SUPER, SIZE * SUPER, 3), BACKGROUND, np.uint8)
    if distractor is not None:  # a box of the same colour
        _draw_object(canvas, [_box(distractor, (14.0, 10.0), 0.3)], colour)
    if shape == "box":
        parts = [_box(centre, (24.0, 12.0), angle)]
    else:  # an L: two bars sharing a corner
        c, s = np.cos(angle), np.sin(angle)
        rot = np.array([[c, s], [-s, c]])
        parts = [_box(centre + np.array([0.0, 14.0]) @ rot, (26.0, 6.0), angle),
                 _box(centre + np.array([-20.0, 0.0]) @ rot, (6.0, 20.0), angle)]
    # Nearer the camera: larger; seen obliquely: the table's depth foreshortened by ``squash``.
    parts = [centre + zoom * (part - centre) * [1.0, squash] for part in parts]
    _draw_object(canvas, parts, colour)
    if band is not None:  # the pusher rod: a vertical band from the top of the image
        cv2.rectangle(canvas, (int((band - 6) * SUPER), 0), (int((band + 6) * SUPER), int(200 * SUPER)), ROD, -1)
    return _to_frame(canvas)


def _moved(point: np.ndarray, centre0: np.ndarray, centre: np.ndarray, angle: float, zoom: float = 1.0) -> np.ndarray:
    """Where a point fixed to the object goes ((x, y) at SIZE) when the object's centre
    moves from centre0 to centre, it turns by ``angle`` (image rotation) and is seen ``zoom``
    times larger."""
    c, s = np.cos(angle), np.sin(angle)
    return zoom * (point - centre0) @ np.array([[c, s], [-s, c]]) + centre


def _task_pixels(xy: np.ndarray) -> np.ndarray:
    return rescale_pixels(np.atleast_2d(xy)[:, ::-1], SIZE, TASK)


def _run(frames: list[np.ndarray], truth: list[np.ndarray], tracker: FlowTracker | None = None) -> np.ndarray:
    tracker = tracker or FlowTracker(TASK, size=SIZE)
    tracker.reset_frame(frames[0], _task_pixels(truth[0]))
    errors = [np.linalg.norm(tracker.update(f) - _task_pixels(p), axis=1).max() for f, p in zip(frames[1:], truth[1:])]
    return np.array(errors)


def test_translation_is_followed_to_a_tenth_of_a_pixel():
    centre0, point = np.array([90.0, 120.0]), np.array([108.0, 125.0])  # near the box's edge
    frames, truth = [], []
    for t in range(11):
        centre = centre0 + t * np.array([7.0, 3.5])  # ~2 px at 64x64 per step
        frames.append(_scene(centre, 0.0))
        truth.append(_moved(point, centre0, centre, 0.0))
    errors = _run(frames, truth)
    assert errors.max() < 0.1, errors


def test_a_turning_L_is_followed():
    centre0, point = np.array([128.0, 128.0]), np.array([148.0, 143.0])  # the end of a bar
    frames, truth = [], []
    for t in range(13):
        angle, centre = np.radians(4.0 * t), centre0 + t * np.array([2.0, 1.0])
        frames.append(_scene(centre, angle, shape="L", colour=(40, 160, 200)))
        truth.append(_moved(point, centre0, centre, angle))
    errors = _run(frames, truth)
    assert errors.max() < 0.2, errors


@pytest.mark.parametrize("squash", [1.0, 0.7])
def test_a_face_that_keeps_turning_as_it_nears_the_camera_is_followed(squash):
    """A long one-way push: an L turns 6 degrees a step for 15 steps (1.6 rad) and grows by
    1.2 % a step (18 %) as it is pushed towards the camera, seen from above or obliquely (its
    depth foreshortened by ``squash``). A fit of the first frame's size slid the point near
    an arm's end 1.3-1.8 px off; the face's size is followed."""
    centre0 = np.array([128.0, 110.0])
    body = np.array([20.0, 10.0 / squash])  # on the L's long arm, in the face's own plane
    frames, truth = [], []
    for t in range(16):
        angle, centre, zoom = np.radians(6.0 * t), centre0 + t * np.array([1.5, 2.5]), 1.0 + 0.012 * t
        frames.append(_scene(centre, angle, shape="L", colour=(220, 180, 30), zoom=zoom, squash=squash))
        c, s = np.cos(angle), np.sin(angle)
        truth.append(centre + zoom * (body @ np.array([[c, s], [-s, c]])) * [1.0, squash])
    errors = _run(frames, truth)
    assert errors.max() < 0.8, errors


@pytest.mark.parametrize("stop", [6, 9])
def test_a_fast_turn_that_stops_while_no_rigid_fit_converges_does_not_run_on(monkeypatch, stop):
    """An L turns 6 degrees a step and stops dead (pushed against a wall) after ``stop``
    steps; from then on every rigid registration fails, as they did for a pale L held against
    the bin's wall (ECC diverged from every start), and only the template match is left. The
    match must find the face unturned: matched only under the prediction (the last step's
    turn again) it kept spinning the face about its centre, the point near the arm's end
    4.4-6.3 px off by the end."""
    centre0, body = np.array([128.0, 120.0]), np.array([21.0, 15.0])  # near the end of the long arm
    frames, truth = [], []
    for t in range(16):
        moving = min(t, stop)
        angle, centre = np.radians(6.0 * moving), centre0 + moving * np.array([1.5, 1.0])
        frames.append(_scene(centre, angle, shape="L", colour=(230, 230, 225)))
        c, s = np.cos(angle), np.sin(angle)
        truth.append(centre + body @ np.array([[c, s], [-s, c]]))
    ecc, stopped = cv2.findTransformECC, [False]

    def failing(template, image, warp, motion, *args):
        if stopped[0] and motion != cv2.MOTION_AFFINE:
            raise cv2.error("Iterations do not converge")
        return ecc(template, image, warp, motion, *args)

    monkeypatch.setattr(cv2, "findTransformECC", failing)
    tracker = FlowTracker(TASK, size=SIZE)
    tracker.reset_frame(frames[0], _task_pixels(truth[0]))
    errors = []
    for t in range(1, 16):
        stopped[0] = t > stop
        errors.append(np.linalg.norm(tracker.update(frames[t]) - _task_pixels(truth[t]), axis=1).max())
    errors = np.array(errors)
    assert errors.max() < 0.5, errors


def test_the_point_is_recovered_after_a_band_hides_it():
    """A rod-coloured band sweeps over the designated point while the box creeps on: the
    estimate stays near while it is hidden and is back on the point once the band has
    passed."""
    centre0, point = np.array([120.0, 130.0]), np.array([126.0, 128.0])
    frames, truth, hidden = [], [], []
    for t in range(14):
        centre = centre0 + t * np.array([1.5, 0.5])
        band = 60.0 + 10.0 * t  # passes the point around t = 6..8
        frames.append(_scene(centre, 0.0, colour=(60, 200, 90), band=band))
        truth.append(_moved(point, centre0, centre, 0.0))
        hidden.append(abs(band - truth[-1][0]) < 6.0)
    errors = _run(frames, truth)
    hidden = np.array(hidden[1:])
    assert hidden.sum() >= 1 and not hidden[-4:].any()
    assert errors[hidden].max() < 1.0, errors
    assert errors[-4:].max() < 0.15, errors


def _shaded_rod(frame: np.ndarray, x: float, half_width: float = 10.0, bottom: float = 200.0,
                slope: float = 0.0) -> np.ndarray:
    """The pusher rod as the camera sees it: an upright cylinder of the rod's colour
    (``ROD_RGB``), shaded across its width (30-65 % lit), from the top of the image down to
    row ``bottom``, where its axis is at column ``x`` (leaning by ``slope`` columns a row)."""
    from vfmpc.control.tracking import ROD_RGB

    out = frame.copy()
    rows, cols = np.mgrid[0:SIZE, 0:SIZE]
    across = (cols - (x + slope * (rows - bottom))) / half_width
    inside = (np.abs(across) <= 1.0) & (rows < bottom)
    light = 0.3 + 0.35 * np.sqrt(np.clip(1.0 - across**2, 0.0, 1.0))
    shaded = np.round(255.0 * light[..., None] * np.asarray(ROD_RGB)).astype(np.uint8)
    out[inside] = shaded[inside]
    return out


def test_a_pale_rod_standing_over_a_pale_box_beside_a_pale_distractor_is_no_face():
    """The rod's own colour (near white, as the scene's pale objects) stands over the point
    of a near-white box for five steps while it pushes the box on, a box of the same colour
    beside: every step's error stays within 2 px and the point is held again at the end."""
    from vfmpc.control.tracking import ROD_RGB

    pale = tuple(int(round(255 * 0.6 * v)) for v in ROD_RGB)  # the rod's colour where it is half lit
    centre0, point = np.array([110.0, 120.0]), np.array([122.0, 118.0])
    distractor = np.array([112.0, 160.0])
    frames, truth = [], []
    for t in range(14):
        centre = centre0 + min(t, 9) * np.array([2.5, 0.6])
        angle = np.radians(1.5 * min(t, 9))
        scene = _scene(centre, angle, colour=pale, distractor=distractor)
        truth.append(_moved(point, centre0, centre, angle))
        if 2 <= t <= 7:  # the rod comes over the point and pushes on with the box
            scene = _shaded_rod(scene, truth[-1][0] + 2.0)
        elif t == 8:
            scene = _shaded_rod(scene, truth[-1][0] + 16.0)
        frames.append(scene)
    errors = _run(frames, truth)
    assert errors.max() <= 2.0, errors
    assert errors[-3:].max() < 0.3, errors


@pytest.mark.parametrize("side,slope", [(1, 0.3), (-1, 0.0), (1, 0.0), (-1, 0.3)])
def test_the_rod_arriving_over_the_face_does_not_pull_the_estimate_off(side, slope):
    """The rod comes in from one side (upright or leaning) over the end of a near-white box
    that carries the point, covers it and pushes it on, turning it 8 degrees a step, then
    leaves: every step stays within 2 px. (Scoring candidates with hidden pixels at 1/2 let
    a candidate gain by sliding the template's ring off the rod onto the table: up to
    2.9 px here.)"""
    pale = (200, 200, 196)  # the rod's colour (ROD_RGB) where it is 85 % lit
    centre0 = np.array([128.0, 128.0])
    point = centre0 + np.array([-side * 16.0, -7.0])  # near the end the rod arrives at
    frames, truth = [], []
    for t in range(12):
        pushed = min(max(t - 2, 0), 6)  # steps the rod has pushed for
        centre = centre0 + pushed * np.array([side * 5.0, 2.0])
        angle = side * np.radians(8.0 * pushed)
        truth.append(_moved(point, centre0, centre, angle))
        # 40 px short of the point at first, 2 px past it from t = 3 to 8, then back again
        off = -2.0 + 14.0 * (max(0, 3 - t) + max(0, t - 8))
        frames.append(_shaded_rod(_scene(centre, angle, colour=pale), truth[-1][0] - side * off, half_width=12.0,
                                  slope=slope))
    errors = _run(frames, truth)
    assert errors.max() <= 2.0, errors


def _disc_scene(centre: np.ndarray, colour: tuple[int, int, int], radius: float) -> np.ndarray:
    """A cylinder's top seen obliquely: a flat-shaded ellipse over its darker side."""
    canvas = np.full((SIZE * SUPER, SIZE * SUPER, 3), BACKGROUND, np.uint8)
    side = tuple(int(0.6 * v) for v in colour)
    c = np.round(np.asarray(centre) * SUPER).astype(int)
    axes = (int(radius * SUPER), int(0.7 * radius * SUPER))
    for k in range(1, 9):
        cv2.ellipse(canvas, (int(c[0]), int(c[1]) + k * SUPER), axes, 0, 0, 360, side, -1)
    cv2.ellipse(canvas, (int(c[0]), int(c[1])), axes, 0, 0, 360, colour, -1)
    return _to_frame(canvas)


@pytest.mark.parametrize("colour,jump,rod_width", [((200, 200, 196), 8.0, 10.0), ((60, 120, 200), 8.0, 11.0),
                                                   ((200, 60, 60), 11.0, 11.0)])
def test_a_small_face_the_rod_arrives_over_as_it_starts_moving_is_followed(colour, jump, rod_width):
    """The rod comes in from the side over a small round face and covers all but its rims in
    the step it starts pushing it 2-3 px (task resolution) a step: ECC cannot converge on the
    little that is seen, the template match still finds the face, and every step stays within
    2 px. (Holding the track while no registration converged: up to 5.9 px here.)"""
    centre0 = np.array([128.0, 130.0])
    moves = [0.0, 0.0, jump, 0.7 * jump, 0.3 * jump, 0.0, 0.0, 0.0, 0.0]
    rod = [-60.0, -45.0, 0.0, 0.0, 0.0, 60.0, 60.0, 60.0, 60.0]  # columns from the face's centre
    frames, truth, travelled = [], [], 0.0
    for move, off in zip(moves, rod):
        travelled += move
        centre = centre0 + travelled * np.array([1.0, -0.4])
        truth.append(centre.copy())
        frames.append(_shaded_rod(_disc_scene(centre, colour, 14.0), centre[0] + off, half_width=rod_width,
                                  bottom=centre[1] + 22.0))
    errors = _run(frames, truth)
    assert errors.max() <= 2.0, errors
    assert errors[-3:].max() < 0.2, errors


def _box_split_by_the_rod(slide: float, turn: float, twin_gap: float | None = None):
    """A navy box pushed away from the camera (up the image) with the rod standing in front
    of it from the first frame, splitting its face, the rod sliding ``slide`` px a step along
    the box as it turns ``turn`` degrees a step. With ``twin_gap``, two boxes instead, the
    rod over the first one's end and the second ``twin_gap`` px beyond it."""
    colour = (30, 45, 110)
    centre0 = np.array([128.0, 140.0])
    point = centre0 + np.array([-14.0, 2.0])
    frames, truth = [], []
    for t in range(12):
        step = min(t, 9)
        centre = centre0 + step * np.array([0.0, -2.5])
        angle = np.radians(turn * step)
        truth.append(_moved(point, centre0, centre, angle))
        rod_x = centre[0] + 4.0 + slide * step
        if twin_gap is None:
            scene = _scene(centre, angle, colour=colour)
        else:
            canvas = np.full((SIZE * SUPER, SIZE * SUPER, 3), BACKGROUND, np.uint8)
            ends = (centre[0] - 24.0, rod_x - 5.0, rod_x - 5.0 + twin_gap, centre[0] + 40.0)
            _draw_object(canvas, [_box(np.array([(a + b) / 2, centre[1]]), ((b - a) / 2, 12.0), 0.0)
                                  for a, b in (ends[:2], ends[2:])], colour)
            scene = _to_frame(canvas)
        frames.append(_shaded_rod(scene, rod_x, half_width=8.0, bottom=centre[1] + 24.0))
    return frames, truth


@pytest.mark.parametrize("slide,turn", [(1.5, 1.0), (2.0, -1.0)])
def test_a_face_the_rod_splits_from_the_first_frame_is_followed(slide, turn):
    """The rod stands in front of a box from the first frame, splitting its face, and pushes
    it away from the camera while sliding along it: the face is joined across the rod, and
    every step stays within 0.5 px. (A template of the seen part only, its ring along the
    rod's outline, slid along the box with the rod: 3.9 and 5.2 px here.)"""
    frames, truth = _box_split_by_the_rod(slide, turn)
    errors = _run(frames, truth)
    assert errors.max() <= 0.5, errors


def test_two_boxes_with_table_between_them_under_the_rod_are_not_joined():
    """Two boxes of one colour either side of the rod, a strip of table between them that the
    rod does not cover: the point's face stays the box it lies on; with no table between them
    (a box split by the rod as far as a camera can tell) it is joined across the rod."""
    for gap, joined in ((24.0, False), (8.0, True)):  # 11 px of table beyond the rod; none
        frames, truth = _box_split_by_the_rod(0.0, 0.0, twin_gap=gap)
        tracker = FlowTracker(TASK, size=SIZE)
        tracker.reset_frame(frames[0], _task_pixels(truth[0]))
        face = tracker._faces[0].mask
        assert bool(face[:, 141:].any()) == joined, gap


def _box_end_under_the_rod(twin: bool = False):
    """A navy box pushed away from the camera with the rod over its left end from the first
    frame, sliding 1 px a step off that end (the end revealed as the box goes on); with
    ``twin``, a box of its size and colour lies still 40 px below it."""
    colour = (30, 45, 110)
    centre0 = np.array([128.0, 140.0])
    point = centre0 + np.array([-6.0, 2.0])
    frames, truth = [], []
    for t in range(12):
        centre = centre0 + min(t, 9) * np.array([0.0, -2.5])
        truth.append(_moved(point, centre0, centre, 0.0))
        canvas = np.full((SIZE * SUPER, SIZE * SUPER, 3), BACKGROUND, np.uint8)
        _draw_object(canvas, [_box(centre, (24.0, 12.0), 0.0)] + ([_box(centre0 + [0.0, 40.0], (24.0, 12.0), 0.0)]
                                                                  if twin else []), colour)
        scene = _to_frame(canvas)
        frames.append(_shaded_rod(scene, centre[0] - 20.0 - min(t, 9), half_width=8.0, bottom=centre[1] + 24.0))
    return frames, truth


def test_the_end_of_a_face_the_rod_stands_over_from_the_first_frame_does_not_drag_it():
    """The rod stands over the end of a box from the first frame and slides off it as it
    pushes the box away: the face's colour seen where the rod stood is the face, not a misfit,
    and the estimate stays within 0.75 px. (Taken for a misfit, it dragged the estimate
    along with the rod: 1.9 px here.)"""
    frames, truth = _box_end_under_the_rod()
    errors = _run(frames, truth)
    assert errors.max() <= 0.75, errors
    assert errors[-3:].max() <= 0.25, errors


def test_the_ring_under_the_rod_stays_closed_beside_a_twin_of_the_face_s_colour():
    """With a box of the face's size and colour near, the ring under the rod is kept as it
    is (a template open on that side slid onto such a twin as the rod hid the face);
    without, it is marked."""
    from vfmpc.control.tracking import _ROD_RING

    for twin in (False, True):
        frames, truth = _box_end_under_the_rod(twin)
        tracker = FlowTracker(TASK, size=SIZE)
        tracker.reset_frame(frames[0], _task_pixels(truth[0]))
        assert bool((tracker._faces[0].support == _ROD_RING).any()) != twin, twin


def test_the_rod_mask_takes_the_shaded_rod_and_no_face():
    """The rod is the region of its colour, shaded, reaching the image's border; a face of
    the rod's colour lit from above, a dark grey object and the table are not rod."""
    from vfmpc.control.tracking import ROD_RGB, _lab, _rod_chroma, _rod_mask

    lit = tuple(int(round(255 * 0.95 * v)) for v in ROD_RGB)
    frame = _scene(np.array([116.0, 130.0]), 0.2, colour=lit, distractor=np.array([170.0, 60.0]))  # under the rod
    dark = np.array([[150, 180], [200, 180], [200, 220], [150, 220]], np.int32)
    cv2.fillPoly(frame, [dark], (22, 22, 22))
    frame = _shaded_rod(frame, 140.0)
    rod = _rod_mask(_lab(frame), _rod_chroma(ROD_RGB), 1)
    band = np.zeros_like(rod)
    band[:200, 131:150] = True
    assert rod[band].mean() > 0.97
    assert not rod[:, :120].any() and not rod[:, 160:].any()


def test_the_rod_colour_is_the_simulator_s(env):
    import mujoco

    from vfmpc.control.tracking import ROD_RGB

    geom = mujoco.mj_name2id(env.model, mujoco.mjtObj.mjOBJ_GEOM, "pusher_rod")
    assert np.allclose(env.model.geom_rgba[geom, :3], ROD_RGB)


def test_a_same_coloured_distractor_beside_the_push_is_not_followed():
    centre0, point = np.array([100.0, 110.0]), np.array([112.0, 104.0])
    distractor = np.array([150.0, 140.0])
    frames, truth = [], []
    for t in range(11):
        centre = centre0 + t * np.array([3.0, 1.0])  # passes 8-14 px from the distractor
        frames.append(_scene(centre, np.radians(1.0 * t), distractor=distractor))
        truth.append(_moved(point, centre0, centre, np.radians(1.0 * t)))
    errors = _run(frames, truth)
    assert errors.max() < 0.2, errors


def test_no_drift_on_a_static_scene():
    centre, point = np.array([128.0, 128.0]), np.array([140.0, 132.0])
    frame = _scene(centre, 0.3, colour=(90, 90, 40))
    errors = _run([frame] * 12, [point] * 12)
    assert errors.max() <= 0.01, errors


def test_a_still_scene_with_the_rod_resting_against_a_grey_face_gives_a_still_estimate():
    """The rod pushes a grey box for five steps and stays resting against its end face,
    standing in front of a part of it; ten identical frames follow: the estimate stays put
    within 0.05 px (the issue's target: 0.1). Registering each update from the last estimate,
    it wandered by 0.34 px over these frames before it settled; only a fit agreeing clearly
    better than the last estimate may move it on an unchanged frame region."""
    centre0, point = np.array([120.0, 120.0]), np.array([132.0, 124.0])
    frames, truth = [], []
    for t in range(16):
        centre = centre0 + min(t, 5) * np.array([-3.0, -1.5])
        scene = _scene(centre, 0.0, colour=(100, 100, 104))
        frames.append(_shaded_rod(scene, centre[0] + 34.0, bottom=centre[1] + 26.0))  # touching the right end
        truth.append(_moved(point, centre0, centre, 0.0))
    tracker = FlowTracker(TASK, size=SIZE)
    tracker.reset_frame(frames[0], _task_pixels(truth[0]))
    estimates = np.array([tracker.update(f) for f in frames[1:]])
    errors = np.linalg.norm(estimates - _task_pixels(truth[-1])[None], axis=2).max(axis=1)
    still = estimates[5:]  # after frames 6-15, all equal to frame 5
    spread = max(np.linalg.norm(a - b, axis=1).max() for a in still for b in still)
    assert spread <= 0.05, still
    assert errors[5:].max() < 0.3, errors


def test_a_point_on_the_background_warns_and_stays_put():
    frames = [_scene(np.array([100.0 + 4 * t, 100.0]), 0.0) for t in range(5)]
    tracker = FlowTracker(TASK, size=SIZE)
    background = np.array([[50.0, 10.0]])  # (row, col) at 64: bare table
    with pytest.warns(UserWarning, match=r"pixels\[0\].*background"):
        tracker.reset_frame(frames[0], background)
    for frame in frames[1:]:
        assert np.array_equal(tracker.update(frame), background)


def test_bad_input_names_the_argument():
    frame = _scene(np.array([128.0, 128.0]), 0.0)
    tracker = FlowTracker(TASK, size=SIZE)
    with pytest.raises(ValueError, match=r"pixels\[1\]: \[64.0, 3.0\] lies outside the 64x64 image"):
        tracker.reset_frame(frame, np.array([[32.0, 32.0], [64.0, 3.0]]))
    with pytest.raises(ValueError, match=r"pixels\[0\]"):
        tracker.reset_frame(frame, np.array([[-1.0, 10.0]]))
    with pytest.raises(ValueError, match=r"pixels: expected float \[P, 2\]"):
        tracker.reset_frame(frame, np.zeros(2))
    with pytest.raises(ValueError, match=r"pixels\[1\]: \[nan, 3.0\] is not finite"):
        tracker.reset_frame(frame, np.array([[32.0, 32.0], [np.nan, 3.0]]))
    tracker.reset_frame(frame, np.array([[32.0, 32.0]]))
    with pytest.raises(ValueError, match="frame"):
        tracker.update(np.zeros((32, 32, 3), np.uint8))
    with pytest.raises(ValueError, match="frame"):
        tracker.update(np.zeros((SIZE, SIZE, 3), np.float32))
    with pytest.raises(ValueError, match="size"):
        FlowTracker(TASK, size=8)
    with pytest.raises(ValueError, match="radius"):
        FlowTracker(TASK, radius=-1.0)
    with pytest.raises(ValueError, match="rod_rgb"):
        FlowTracker(TASK, rod_rgb=(1.0, 2.0))
    with pytest.raises(ValueError, match="rod_rgb"):
        FlowTracker(TASK, rod_rgb="white")
    for gain in (-0.1, 1.0, True, "small"):
        with pytest.raises(ValueError, match="static_gain"):
            FlowTracker(TASK, static_gain=gain)
    with pytest.raises(ValueError, match="tracker"):
        make_tracker("magic", 64)
    with pytest.raises(ValueError, match="points"):
        make_tracker("oracle", 64)


# -- in the simulator -------------------------------------------------------------------------
def test_rescale_pixels_matches_the_camera_at_both_resolutions(env):
    task = load_tasks("default").tasks[0]
    env.reset(seed=task.seed, options={"scene": task.scene()})
    world = np.array([env.body_point(0, [0.01, -0.005]), env.body_point(0, [0.0, 0.0])])
    low, high = env.project(world, size=64), env.project(world, size=256)
    assert np.allclose(rescale_pixels(high, 256, 64), low, atol=1e-9)
    assert np.allclose(rescale_pixels(low, 64, 256), high, atol=1e-9)


def _servo_push(env, task, tracker, steps):
    """Push with the ground-truth servo (the push is the same whatever the tracker does);
    the tracker's error at each step."""
    obs, _ = env.reset(seed=task.seed, options={"scene": task.scene()})
    start, goals = task.resolve(env.unwrapped, 64)
    pusher = Servo()
    pusher.reset(env.unwrapped, obs, start, goals, OracleTracker(task.designated, 64))
    tracker.reset(env, obs, start)
    errors = []
    for _ in range(steps):
        obs, *_ = env.step(pusher.act(env.unwrapped, obs))
        truth = ground_truth_pixels(env.unwrapped, task.designated, 64)
        errors.append(np.linalg.norm(tracker.update(tracker.capture(env, obs)) - truth, axis=1).max())
    return np.array(errors), float(np.linalg.norm(truth - start, axis=1).max())


@pytest.mark.parametrize("name", ["track05_rotate_ccw", "track07_hide"])
def test_flow_tracking_follows_a_pushed_object_in_the_simulator(env, name):
    """A two-point turn and a push the rod hides the point in (track_tune)."""
    task = next(t for t in load_tasks("track_tune").tasks if t.name == name)
    errors, moved = _servo_push(env, task, FlowTracker(64), 12)
    assert moved > 1.5  # the object really moved: not a static scene
    assert errors.max() < 1.0 and errors[-1] < 0.5, errors


def test_the_tracker_reaches_the_env_through_gymnasium_wrappers():
    import gymnasium as gym

    import vfmpc.sim  # noqa: F401  (registers vfmpc/Push-v0)

    env = gym.make("vfmpc/Push-v0")
    try:
        assert not hasattr(env, "render_camera")  # the wrapper does not forward it
        task = load_tasks("default").tasks[1]
        errors, _ = _servo_push(env, task, FlowTracker(64), 4)
        assert errors.max() < 0.5, errors
    finally:
        env.close()


def test_previous_tracker_stays_available_for_comparisons(env):
    task = load_tasks("default").tasks[1]
    obs, _ = env.reset(seed=task.seed, options={"scene": task.scene()})
    start, _ = task.resolve(env, 64)
    tracker = make_tracker("flow_v1", 64, size=None)
    tracker.reset(env, obs, start)
    obs, *_ = env.step(np.zeros(2, np.float32))
    assert np.linalg.norm(tracker.update(tracker.capture(env, obs)) - start) < 0.5  # nothing moved
    with pytest.raises(ValueError, match="preset"):
        make_tracker("flow_v1", 64, preset="slow")


def test_warnings_are_not_raised_for_points_on_objects(env):
    task = load_tasks("track_tune").tasks[0]
    obs, _ = env.reset(seed=task.seed, options={"scene": task.scene()})
    start, _ = task.resolve(env, 64)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        FlowTracker(64).reset(env, obs, start)
