"""Ground-truth camera helpers agree with MuJoCo's renderer and with each other."""
import numpy as np
import pytest

from vfmpc.sim.camera import robot_camera_pose
from vfmpc.sim.scene import BIN_HALF


def disc_scene(robot, pos):
    # a thin disc: its visible pixels are (nearly) the projection of its flat top
    pusher = [-0.15 if pos[0] > 0 else 0.15, -0.15]
    return {"robot": robot, "pusher": pusher,
            "objects": [{"shape": "cylinder", "size": [0.03, 0.002], "pos": list(pos),
                         "rgba": [0.1, 0.3, 0.95, 1]}]}


@pytest.mark.parametrize("robot", [0, 3, 7, 12])
@pytest.mark.parametrize("size", [64, 160])
def test_projected_centre_matches_rendered_centroid(env, robot, size):
    for pos in [(0.0, 0.0), (0.09, 0.07), (-0.1, -0.08), (0.11, -0.1)]:
        env.reset(options={"scene": disc_scene(robot, pos)})
        seg = env.render_segmentation(size)
        rows, cols = np.nonzero(seg == 0)
        assert len(rows) > 10
        centroid = np.array([rows.mean(), cols.mean()])
        centre = env.body_point(0, [0.0, 0.0])  # top-surface centre
        projected = env.project(centre, size=size)[0]
        assert np.linalg.norm(projected - centroid) < 1.0, (robot, size, pos, projected, centroid)


def test_colour_centroid_matches_projection(env):
    """The same check on the RGB frame: the pixels of the one saturated object."""
    for robot in (1, 5):
        env.reset(options={"scene": disc_scene(robot, (0.05, 0.04))})
        image = env.render_camera(128).astype(int)
        blue = (image[..., 2] - image[..., 0] > 80)
        rows, cols = np.nonzero(blue)
        projected = env.project(env.body_point(0, [0.0, 0.0]), size=128)[0]
        assert np.linalg.norm(projected - [rows.mean(), cols.mean()]) < 1.0


@pytest.mark.parametrize("robot", [0, 2, 9])
def test_pixel_to_table_inverts_project(env, robot):
    env.reset(options={"robot": robot, "scene": disc_scene(robot, (0.0, 0.0))})
    rng = np.random.default_rng(robot)
    for height in (0.0, 0.03):
        points = np.column_stack([rng.uniform(-BIN_HALF, BIN_HALF, size=(50, 2)),
                                  np.full(50, height)])
        for size in (64, 200):
            pixels = env.project(points, size=size)
            back = env.pixel_to_table(pixels, size=size, height=height)
            np.testing.assert_allclose(back, points[:, :2], atol=1e-9)


def test_camera_matrix_agrees_with_project(env):
    env.reset(options={"scene": disc_scene(6, (0.0, 0.0))})
    points = np.random.default_rng(0).uniform(-0.15, 0.15, size=(20, 3))
    for size in (64, 96):
        p = env.camera_matrix(size)
        assert p.shape == (3, 4)
        h = np.column_stack([points, np.ones(len(points))]) @ p.T
        col_row = h[:, :2] / h[:, 2:]
        np.testing.assert_allclose(col_row[:, ::-1], env.project(points, size=size), atol=1e-9)


def test_whole_bin_is_in_view_for_many_robots(env):
    corners = np.array([[sx * BIN_HALF, sy * BIN_HALF, z] for sx in (-1, 1) for sy in (-1, 1)
                        for z in (0.0, 0.04)])
    for robot in range(50):
        env.reset(options={"scene": disc_scene(robot, (0.0, 0.0))})
        px = env.project(corners)
        assert np.all(px >= 0) and np.all(px <= 63), robot


def test_robot_poses_are_deterministic_and_distinct():
    a, b = robot_camera_pose(3), robot_camera_pose(3)
    np.testing.assert_array_equal(a.pos, b.pos)
    np.testing.assert_array_equal(a.rot, b.rot)
    poses = [robot_camera_pose(r) for r in range(10)]
    shifts = [np.linalg.norm(p.pos - poses[0].pos) for p in poses[1:]]
    assert min(shifts) > 1e-3 and max(shifts) < 0.12
    for p in poses:
        np.testing.assert_allclose(p.rot.T @ p.rot, np.eye(3), atol=1e-12)
        assert np.linalg.det(p.rot) == pytest.approx(1.0)
    with pytest.raises(ValueError, match="robot"):
        robot_camera_pose(-1)


def test_different_robots_render_differently(env):
    images = []
    for robot in (0, 1):
        env.reset(options={"scene": disc_scene(robot, (0.0, 0.0))})
        images.append(env.render_camera(64))
    assert np.abs(images[0].astype(int) - images[1].astype(int)).mean() > 1.0


def test_ground_truth_input_validation(env):
    env.reset(options={"scene": disc_scene(0, (0.0, 0.0))})
    with pytest.raises(ValueError, match="world_points"):
        env.project(np.zeros((4, 2)))
    with pytest.raises(ValueError, match="pixels"):
        env.pixel_to_table(np.zeros((4, 3)))
    with pytest.raises(ValueError, match="size"):
        env.render_camera(0)
    with pytest.raises(ValueError, match="obj_index"):
        env.body_point(3, [0.0, 0.0])
    with pytest.raises(ValueError, match="local_xy"):
        env.body_point(0, [0.0, np.nan])
