"""PushEnv: Gymnasium conformance, determinism, physics behaviour, cloning, bad input."""
import gymnasium as gym
import mujoco
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from vfmpc.sim import ENV_ID, MAX_STEP, PushEnv, Scene
from vfmpc.sim import objects as lib
from vfmpc.sim.scene import PUSHER_LIMIT


def one_box_scene(robot=0, pusher=(-0.1, 0.0), pos=(0.0, 0.0)):
    return {"robot": robot, "pusher": list(pusher),
            "objects": [{"shape": "box", "size": [0.03, 0.03, 0.02], "pos": list(pos),
                         "rgba": [0.9, 0.2, 0.1, 1], "mass": 0.1, "friction": 0.6}]}


@pytest.fixture(scope="module")
def env():
    e = PushEnv(image_size=32, num_objects=(1, 3))
    yield e
    e.close()


def test_check_env_passes():
    for lift in (False, True):
        e = PushEnv(image_size=32, lift=lift)
        check_env(e, skip_render_check=True)
        e.close()


def test_registered_id_makes_env():
    e = gym.make(ENV_ID, image_size=24, object_family="novel")
    obs, info = e.reset(seed=3)
    assert obs["image"].shape == (24, 24, 3) and obs["image"].dtype == np.uint8
    assert obs["state"].shape == (3,) and obs["state"].dtype == np.float32
    assert set(info) >= {"robot", "object_poses", "out_of_table", "physics_nan"}
    e.close()


def rollout(env, seed, actions):
    obs, _ = env.reset(seed=seed)
    frames, states = [obs["image"]], [obs["state"]]
    for a in actions:
        obs, *_ = env.step(a)
        frames.append(obs["image"])
        states.append(obs["state"])
    return np.stack(frames), np.stack(states)


def test_same_seed_gives_identical_frames(env):
    actions = np.random.default_rng(0).uniform(-1, 1, size=(12, 2))
    other = PushEnv(image_size=32)
    frames_a, states_a = rollout(env, 11, actions)
    frames_b, states_b = rollout(other, 11, actions)
    np.testing.assert_array_equal(frames_a, frames_b)
    np.testing.assert_array_equal(states_a, states_b)
    frames_c, _ = rollout(other, 12, actions)
    assert not np.array_equal(frames_a, frames_c)
    other.close()


def test_bad_actions_raise(env):
    env.reset(seed=0)
    for bad in ([np.nan, 0.0], [np.inf, 0.0], [0.0], [0.0, 0.0, 0.0], [[0.0, 0.0]], "ab"):
        with pytest.raises(ValueError, match="action"):
            env.step(bad)
    env.step([0.0, 0.0])  # still usable afterwards


def test_max_episode_steps_truncates_with_flag():
    e = PushEnv(image_size=16, max_episode_steps=3)
    e.reset(seed=0)
    flags = [e.step([0.0, 0.0])[3] for _ in range(3)]
    assert flags == [False, False, True]
    e.close()


def test_step_before_reset_raises():
    e = PushEnv(image_size=16)
    with pytest.raises(RuntimeError):
        e.step([0.0, 0.0])
    e.close()


def test_constructor_and_reset_validation():
    with pytest.raises(ValueError, match="image_size"):
        PushEnv(image_size=0)
    with pytest.raises(ValueError, match="num_objects"):
        PushEnv(num_objects=(3, 1))
    with pytest.raises(ValueError, match="object_family"):
        PushEnv(object_family="toys")
    with pytest.raises(ValueError, match="robot"):
        PushEnv(robot=True)
    with pytest.raises(ValueError, match="max_episode_steps"):
        PushEnv(max_episode_steps=0)
    e = PushEnv(image_size=16)
    with pytest.raises(ValueError, match="options.colour"):
        e.reset(options={"colour": 1})
    with pytest.raises(ValueError, match="options.robot"):
        e.reset(options={"robot": -2})
    with pytest.raises(ValueError, match=r"objects\[0\].shape"):
        e.reset(options={"scene": {"objects": [{"shape": "cone", "size": [0.02], "pos": [0, 0]}]}})
    e.close()


def test_pusher_follows_commands_and_stays_in_bin(env):
    env.reset(options={"scene": one_box_scene(pusher=(0.0, -0.12), pos=(0.1, 0.1))})
    x0 = env.pusher_xy[0]
    for _ in range(3):
        obs, *_ = env.step([-1.0, 0.0])
    # three full steps: 3 * max_step of travel, less the servo's small lag
    assert x0 - obs["state"][0] == pytest.approx(3 * MAX_STEP, abs=0.006)
    for _ in range(10):
        obs, *_ = env.step([-1.0, -1.0])
    assert np.all(np.abs(obs["state"][:2]) <= PUSHER_LIMIT + 1e-3)
    assert obs["state"][0] == pytest.approx(-PUSHER_LIMIT, abs=0.003)


def test_objects_rest_and_get_pushed(env):
    obs, info = env.reset(options={"scene": one_box_scene()})
    body = env.data.xpos[env._slot_body[0]]
    assert body[2] == pytest.approx(0.02, abs=1e-3)  # resting on the table at its half-height
    for _ in range(5):
        _, _, _, _, info = env.step([0.0, 0.0])
    np.testing.assert_allclose(info["object_poses"][0], [0.0, 0.0, 0.0], atol=1e-3)
    for _ in range(6):
        _, _, terminated, truncated, info = env.step([1.0, 0.0])
    x, y, yaw = info["object_poses"][0]
    assert x > 0.05 and abs(y) < 0.01 and abs(yaw) < 0.1
    assert not terminated and not truncated


def test_lifted_pusher_passes_over_objects():
    e = PushEnv(image_size=16, lift=True)
    e.reset(options={"scene": one_box_scene()})
    for _ in range(4):
        obs, *_ = e.step([0.0, 0.0, 1.0])
    assert obs["state"][2] > 0.09
    for _ in range(8):
        obs, _, _, _, info = e.step([1.0, 0.0, 0.0])
    assert obs["state"][0] > 0.1
    np.testing.assert_allclose(info["object_poses"][0], [0.0, 0.0, 0.0], atol=1e-3)
    e.close()


def test_sim_state_round_trip_replays_exactly(env):
    env.reset(seed=5)
    for _ in range(3):
        env.step([0.5, -0.3])
    snapshot = env.get_sim_state()
    actions = np.random.default_rng(1).uniform(-1, 1, size=(6, 2))

    def play():
        out = []
        for a in actions:
            obs, _, _, _, info = env.step(a)
            out.append((obs["image"], obs["state"], info["object_poses"]))
        return out

    first = play()
    env.set_sim_state(snapshot)
    second = play()
    for (ia, sa, pa), (ib, sb, pb) in zip(first, second):
        np.testing.assert_array_equal(ia, ib)
        np.testing.assert_array_equal(sa, sb)
        np.testing.assert_array_equal(pa, pb)
    # advance() (no rendering) follows the same physics as step()
    env.set_sim_state(snapshot)
    for a in actions:
        info = env.advance(a)
    np.testing.assert_array_equal(info["object_poses"], second[-1][2])
    env.reset(seed=6)
    with pytest.raises(ValueError, match="another episode"):
        env.set_sim_state(snapshot)


def test_object_leaving_table_truncates_with_flag(env):
    env.reset(options={"scene": one_box_scene()})
    adr = env._slot_qpos[0]
    env.data.qpos[adr:adr + 3] = (0.5, 0.0, 0.3)  # thrown off the table
    obs, _, terminated, truncated, info = env.step([0.0, 0.0])
    assert truncated and not terminated and info["out_of_table"] and not info["physics_nan"]


def test_physics_nan_truncates_without_raising(env):
    env.reset(options={"scene": one_box_scene()})
    env.data.qvel[env._slot_qvel[0]] = np.nan
    obs, _, terminated, truncated, info = env.step([0.0, 0.0])
    assert truncated and not terminated and info["physics_nan"]
    assert np.all(np.isfinite(obs["state"])) and np.all(np.isfinite(info["object_poses"]))
    np.testing.assert_allclose(info["object_poses"][0], [0, 0, 0], atol=1e-3)


def test_more_objects_than_slots_rebuilds():
    e = PushEnv(image_size=16, num_objects=1)
    objects = [{"shape": "cylinder", "size": [0.015, 0.015], "pos": [x, y]}
               for x in (-0.12, -0.04, 0.04, 0.12) for y in (-0.06, 0.06)]
    obs, info = e.reset(options={"scene": {"objects": objects, "pusher": [0.0, -0.15]}})
    assert info["object_poses"].shape == (8, 3)
    np.testing.assert_allclose(info["object_poses"][:, :2], [o["pos"] for o in objects], atol=1e-3)
    e.close()


def test_scene_is_built_exactly(env):
    scene = Scene.from_dict({
        "robot": 4, "pusher": [0.1, -0.1],
        "objects": [{"shape": "L", "size": [0.04, 0.035, 0.012, 0.02], "pos": [-0.05, 0.06],
                     "yaw": 0.7, "rgba": [0.2, 0.8, 0.1, 1], "mass": 0.2, "friction": 0.8},
                    {"shape": "capsule", "size": [0.02, 0.03], "pos": [0.07, 0.05], "yaw": -1.2}]})
    _, info = env.reset(options={"scene": scene})
    assert info["robot"] == 4 and env.robot == 4
    np.testing.assert_allclose(env.pusher_xy, [0.1, -0.1], atol=1e-3)
    np.testing.assert_allclose(info["object_poses"], [[-0.05, 0.06, 0.7], [0.07, 0.05, -1.2]],
                               atol=2e-3)
    _, info = env.reset(options={"scene": scene, "robot": 9})
    assert info["robot"] == 9


@pytest.mark.parametrize("shape,size", [("box", [0.03, 0.02, 0.015]), ("cylinder", [0.03, 0.02]),
                                        ("capsule", [0.02, 0.035]),
                                        ("L", [0.045, 0.04, 0.012, 0.02]),
                                        ("T", [0.045, 0.04, 0.012, 0.02])])
def test_mass_properties_match_mujoco_compiler(shape, size):
    """Independent reference: MuJoCo's own compiler on the same parts."""
    size = np.array(size)
    mass = 0.17
    parts = lib.parts(shape, size)
    volume = sum(lib.part_volume(p) for p in parts)
    geoms = "".join(
        f"<geom type='{p.kind}' size='{' '.join(map(str, p.size[:3 if p.kind == 'box' else 2]))}'"
        f" pos='{' '.join(map(str, p.pos))}' quat='{' '.join(map(str, p.quat))}'"
        f" density='{mass / volume}'/>" for p in parts)
    model = mujoco.MjModel.from_xml_string(
        f"<mujoco><worldbody><body name='o'><freejoint/>{geoms}</body></worldbody></mujoco>")
    com, principal, iquat = lib.mass_properties(shape, size, mass)
    assert model.body_mass[1] == pytest.approx(mass, rel=1e-6)
    np.testing.assert_allclose(com, model.body_ipos[1], atol=1e-9)
    np.testing.assert_allclose(np.sort(principal), np.sort(model.body_inertia[1]), rtol=1e-6)

    def tensor(diag, quat):
        r = np.zeros(9)
        mujoco.mju_quat2Mat(r, np.asarray(quat, dtype=np.float64))
        r = r.reshape(3, 3)
        return r @ np.diag(diag) @ r.T

    np.testing.assert_allclose(tensor(principal, iquat),
                               tensor(model.body_inertia[1], model.body_iquat[1]), atol=1e-10)
