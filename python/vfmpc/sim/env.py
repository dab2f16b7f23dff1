"""``PushEnv``: a MuJoCo table-top pushing world with the Gymnasium API."""
from __future__ import annotations

import itertools
from dataclasses import dataclass
from importlib import resources
from typing import Any

import gymnasium as gym
import mujoco
import numpy as np
from gymnasium import spaces

from vfmpc.sim import camera as cam
from vfmpc.sim import objects as lib
from vfmpc.sim.scene import (BIN_HALF, MAX_OBJECTS_PER_SCENE, PUSHER_LIMIT,
                             PUSHER_RADIUS, ObjectSpec, Scene, sample_scene)


def _preload_triton() -> None:
    """Load triton (shipped with torch) before the first EGL context, if it is installed.

    Mesa's EGL/llvmpipe loads its own LLVM; importing triton's LLVM-based extension *after*
    that segfaults the process (seen here: render a frame, then build a torch.optim.Adam,
    which imports torch._dynamo -> triton). Loaded first, both coexist. Costs ~0.2 s once."""
    import importlib.util
    import sys

    if "triton" in sys.modules:
        return
    try:
        if importlib.util.find_spec("triton") is not None:
            import triton  # noqa: F401
    except Exception:  # a broken triton must not stop rendering; torch then runs without it
        pass


CONTROL_DT = 0.2            # seconds per env step (5 Hz, as in the paper)
PHYSICS_DT = 0.01           # MuJoCo timestep; 20 substeps per env step
MAX_STEP = 0.03             # metres of commanded pusher displacement per unit action
MAX_LIFT_STEP = 0.03        # metres of commanded lift per unit action (lift=True)
PUSHER_Z0 = 0.004           # rod tip height above the table when lowered
PUSHER_LIFT = 0.10          # highest tip height (clears every object)
PUSHER_KP = 1500.0
PUSHER_DAMPING = 2.0 * np.sqrt(PUSHER_KP * 0.5)   # critically damped for the 0.5 kg rod
NUM_ROBOTS = 10             # robot ids drawn by reset when none is given
SETTLE_STEPS = 10           # physics steps after reset so objects rest on the table
OUT_OF_BIN_MARGIN = 0.04    # an object further than this outside the bin has left the table
_EPISODE_TOKENS = itertools.count(1)  # unique per episode across all envs in the process
_PARK_Z = -2.0              # unused slots float (gravity-compensated) under the table
_SLOT_GEOMS = ("box_a", "box_b", "cylinder", "capsule")
_GEOM_TYPES = {"box_a": "box", "box_b": "box", "cylinder": "cylinder", "capsule": "capsule"}
OBJECT_CONTYPE = 3
OBJECT_CONAFFINITY = 3
MAX_IMAGE_SIZE = 1024       # px: the offscreen framebuffer of push_scene.xml
HIDDEN_GROUP = 5            # not drawn by the default visual options (groups 0-2)


def _slot_xml(slot: int) -> str:
    geoms = []
    for name in _SLOT_GEOMS:
        quat = " quat='0.70710678 0 0.70710678 0'" if name == "capsule" else ""
        # compiled off the body origin (pos) so MuJoCo does not treat the geom frame as
        # fixed to the body frame: the per-episode geom_pos/geom_quat must take effect
        geoms.append(f"<geom name='obj{slot}_{name}' type='{_GEOM_TYPES[name]}' size='0.01 0.01 0.01'"
                     f" pos='0.001 0.002 0.003'"
                     f"{quat} rgba='1 1 1 0' group='{HIDDEN_GROUP}' contype='0' conaffinity='0'"
                     f" condim='4' friction='0.6 0.005 0.0001' mass='0'/>")
    return (f"<body name='obj{slot}' pos='{0.1 * slot} 0 {_PARK_Z}'>"
            f"<freejoint name='obj{slot}_free'/>"
            # an off-centre, non-diagonal inertia keeps the body out of MuJoCo's "simple body"
            # fast path, which would ignore per-episode body_ipos/body_iquat
            f"<inertial pos='0.001 0.002 0.003' mass='0.1' fullinertia='1e-5 1.1e-5 1.2e-5 1e-7 2e-7 3e-7'/>"
            + "".join(geoms) + "</body>")


def build_model(num_slots: int) -> mujoco.MjModel:
    """Compile the scene with ``num_slots`` object slots (done once per environment)."""
    template = resources.files("vfmpc.sim").joinpath("assets/push_scene.xml").read_text()
    wall_ht = 0.005
    xml = template.format(
        timestep=PHYSICS_DT, bin_half=BIN_HALF, wall_c=BIN_HALF + wall_ht, wall_ht=wall_ht,
        wall_len=BIN_HALF + 2 * wall_ht, wall_hz=0.02, pusher_z0=PUSHER_Z0,
        pusher_lim=PUSHER_LIMIT, pusher_lift=PUSHER_LIFT - PUSHER_Z0,
        pusher_damping=PUSHER_DAMPING, pusher_r=PUSHER_RADIUS, pusher_kp=PUSHER_KP)
    slots = "".join(_slot_xml(i) for i in range(num_slots))
    xml = xml.replace("<!-- OBJECT_SLOTS -->", slots)
    return mujoco.MjModel.from_xml_string(xml)


def _point_rows(value: Any, width: int, name: str) -> np.ndarray:
    """float64 [N, width] from [N, width] or a single [width] point."""
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name}: expected numbers of shape [N, {width}]") from exc
    if arr.ndim == 1:
        arr = arr[None]
    if arr.ndim != 2 or arr.shape[1] != width:
        raise ValueError(f"{name}: expected shape [N, {width}], got {arr.shape}")
    return arr


@dataclass(frozen=True)
class SimState:
    """A full physics snapshot of one episode (``PushEnv.get_sim_state``)."""

    physics: np.ndarray      # mj_getState(mjSTATE_INTEGRATION): time, qpos, qvel, act, ctrl, ...
    target: np.ndarray       # commanded pusher position (x, y, z)
    steps: int
    episode: int             # which episode (model properties) the snapshot belongs to


class PushEnv(gym.Env):
    """A pusher rod and 1-N free objects in a walled bin on a table, seen by an oblique
    camera ("over the shoulder") whose pose depends on the ``robot`` id.

    Table frame: origin at the bin centre on the table top, x right and y away from the
    camera, z up; the inner bin area is [-0.18, 0.18]^2 m. One step is 0.2 s (5 Hz) of
    simulated time (20 physics steps of 10 ms).

    ==================  ==========================================================
    Action space        ``Box(-1, 1, (2,), float32)``; ``(3,)`` with ``lift=True``
    ==================  ==========================================================
    ``action[0:2]``     commanded pusher displacement in x, y, times ``max_step``
                        (0.03 m); the commanded position is clipped to the pusher
                        range [-0.165, 0.165]^2 and followed by a position servo
    ``action[2]``       (lift only) commanded change of the rod-tip height times
                        0.03 m, clipped to [0.004, 0.10] m (0.10 clears every object)
    ==================  ==========================================================

    Actions outside [-1, 1] are clipped; NaN/inf or a wrong shape raise ``ValueError``.

    ======================  ====================================================
    Observation (``Dict``)
    ======================  ====================================================
    ``"image"``             ``Box(0, 255, (h, w, 3), uint8)``: the camera at
                            ``image_size`` (h = w = image_size)
    ``"state"``             ``Box(float32, (3,))``: pusher rod-tip position
                            (x, y, z) in metres, table frame
    ======================  ====================================================

    ======================  ====================================================
    Step information
    ======================  ====================================================
    reward                  always 0.0 (no task; tasks live in ``vfmpc.eval``)
    terminated              always False
    truncated               True when an object left the table, the physics
                            produced NaN/instability, or ``max_episode_steps``
                            was reached
    ``info["robot"]``       camera pose id of the episode
    ``info["object_poses"]``  float64 [N, 3]: (x, y, yaw) of each object
    ``info["out_of_table"]``  bool: an object left the bin (or fell/flew off)
    ``info["physics_nan"]``   bool: the physics diverged (state restored to
                            the last good one)
    ``info["time_limit"]``    bool: ``max_episode_steps`` reached
    ======================  ====================================================

    ``reset(seed=..., options={"scene": Scene | dict, "robot": int})``: with a scene, exactly
    those objects, poses, pusher start and robot id (``options["robot"]`` overrides the
    scene's); without, ``num_objects`` random objects of ``object_family`` and a robot id
    from the constructor's ``robot`` or drawn from ``range(10)``.

    Ground truth (for evaluation and calibrated baselines, never the visual controller):
    :meth:`project`, :meth:`pixel_to_table`, :meth:`camera_matrix`, :meth:`body_point`,
    :meth:`object_pose`, :attr:`pusher_xy`, :meth:`get_sim_state` / :meth:`set_sim_state`,
    and :meth:`advance` (a step without rendering, for oracle planners).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": int(round(1.0 / CONTROL_DT))}

    def __init__(self, image_size: int = 64, num_objects: int | tuple[int, int] = (1, 3),
                 object_family: str = "train", lift: bool = False,
                 max_episode_steps: int | None = None, robot: int | None = None,
                 render_mode: str | None = None, render_size: int | None = None) -> None:
        super().__init__()
        if isinstance(image_size, bool) or not isinstance(image_size, (int, np.integer)) \
                or not 8 <= image_size <= MAX_IMAGE_SIZE:
            raise ValueError(f"image_size: expected an integer in [8, {MAX_IMAGE_SIZE}], got {image_size!r}")
        lo, hi = (num_objects, num_objects) if isinstance(num_objects, (int, np.integer)) \
            else tuple(num_objects)
        if not (1 <= lo <= hi <= MAX_OBJECTS_PER_SCENE):
            raise ValueError(f"num_objects: expected n or (lo, hi) with 1 <= lo <= hi <= "
                             f"{MAX_OBJECTS_PER_SCENE}, got {num_objects!r}")
        if object_family not in lib.FAMILIES:
            raise ValueError(f"object_family: must be one of {lib.FAMILIES}, got {object_family!r}")
        if max_episode_steps is not None and (
                isinstance(max_episode_steps, bool)
                or not isinstance(max_episode_steps, (int, np.integer)) or max_episode_steps < 1):
            raise ValueError(f"max_episode_steps: must be an integer >= 1 or None, "
                             f"got {max_episode_steps!r}")
        if robot is not None and (isinstance(robot, bool) or not isinstance(robot, (int, np.integer))
                                  or robot < 0):
            raise ValueError(f"robot: expected an integer >= 0 or None, got {robot!r}")
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode: only 'rgb_array' is supported, got {render_mode!r}")
        self.image_size = int(image_size)
        self.num_objects = (int(lo), int(hi))
        self.object_family = object_family
        self.lift = bool(lift)
        self.max_episode_steps = max_episode_steps
        self.default_robot = robot
        self.render_mode = render_mode
        self.render_size = int(render_size or image_size)
        self.max_step = MAX_STEP
        self.max_lift_step = MAX_LIFT_STEP
        self.control_dt = CONTROL_DT
        self.substeps = int(round(CONTROL_DT / PHYSICS_DT))

        self.action_space = spaces.Box(-1.0, 1.0, shape=(3 if self.lift else 2,), dtype=np.float32)
        state_lo = np.array([-BIN_HALF, -BIN_HALF, 0.0], dtype=np.float32)
        state_hi = np.array([BIN_HALF, BIN_HALF, PUSHER_LIFT + 0.02], dtype=np.float32)
        self.observation_space = spaces.Dict({
            "image": spaces.Box(0, 255, shape=(self.image_size, self.image_size, 3), dtype=np.uint8),
            "state": spaces.Box(state_lo, state_hi, dtype=np.float32)})

        self._renderers: dict[int, mujoco.Renderer] = {}
        self._build(max(hi, 6))
        self.scene: Scene | None = None
        self.robot = 0
        self._camera: cam.CameraPose = cam.robot_camera_pose(0)
        self._target = np.array([0.0, 0.0, PUSHER_Z0])
        self._steps = 0
        self._episode = 0

    # ------------------------------------------------------------------ model set-up
    def _build(self, num_slots: int) -> None:
        self.close()
        self.model = build_model(num_slots)
        self.data = mujoco.MjData(self.model)
        self.num_slots = num_slots
        m = self.model
        self._cam_id = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, "main")
        self._pusher_site = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "pusher_tip")
        self._pusher_qpos = np.array([m.jnt_qposadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, f"pusher_{a}")]
                                      for a in "xyz"])
        self._pusher_qvel = np.array([m.jnt_dofadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, f"pusher_{a}")]
                                      for a in "xyz"])
        self._slot_body = np.array([mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, f"obj{i}")
                                    for i in range(num_slots)])
        self._slot_qpos = np.array([m.jnt_qposadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, f"obj{i}_free")]
                                    for i in range(num_slots)])
        self._slot_qvel = np.array([m.jnt_dofadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, f"obj{i}_free")]
                                    for i in range(num_slots)])
        self._slot_geoms = {(i, name): mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, f"obj{i}_{name}")
                            for i in range(num_slots) for name in _SLOT_GEOMS}
        self._state_size = mujoco.mj_stateSize(m, mujoco.mjtState.mjSTATE_INTEGRATION)

    def _renderer(self, size: int) -> mujoco.Renderer:
        renderer = self._renderers.get(size)
        if renderer is None:
            _preload_triton()
            renderer = mujoco.Renderer(self.model, size, size)
            self._renderers[size] = renderer
        return renderer

    def _hide_slot(self, slot: int) -> None:
        m = self.model
        for name in _SLOT_GEOMS:
            g = self._slot_geoms[(slot, name)]
            m.geom_rgba[g] = (1.0, 1.0, 1.0, 0.0)
            m.geom_group[g] = HIDDEN_GROUP
            m.geom_contype[g] = 0
            m.geom_conaffinity[g] = 0
        body = self._slot_body[slot]
        m.body_gravcomp[body] = 1.0
        m.body_mass[body] = 0.1
        m.body_inertia[body] = (1e-5, 1e-5, 1e-5)
        m.body_ipos[body] = 0.0
        m.body_iquat[body] = (1.0, 0.0, 0.0, 0.0)

    def _configure_slot(self, slot: int, spec: ObjectSpec) -> None:
        """Give slot ``slot`` the shape, size, colour, friction and mass of ``spec``."""
        m = self.model
        self._hide_slot(slot)
        used = {"box": ["box_a"], "cylinder": ["cylinder"], "capsule": ["capsule"],
                "L": ["box_a", "box_b"], "T": ["box_a", "box_b"]}[spec.shape]
        for name, part in zip(used, lib.parts(spec.shape, spec.size)):
            g = self._slot_geoms[(slot, name)]
            m.geom_size[g] = part.size
            m.geom_pos[g] = part.pos
            m.geom_quat[g] = part.quat
            m.geom_rgba[g] = spec.rgba
            m.geom_group[g] = 0
            m.geom_contype[g] = OBJECT_CONTYPE
            m.geom_conaffinity[g] = OBJECT_CONAFFINITY
            m.geom_friction[g, 0] = spec.friction
            # broad/mid-phase bounds are compile-time quantities; keep them consistent
            r, h = part.size[0], part.size[1]
            if part.kind == "box":
                m.geom_rbound[g] = float(np.linalg.norm(part.size))
                m.geom_aabb[g] = (0, 0, 0, *part.size)
            elif part.kind == "cylinder":
                m.geom_rbound[g] = float(np.hypot(r, h))
                m.geom_aabb[g] = (0, 0, 0, r, r, h)
            else:
                m.geom_rbound[g] = float(r + h)
                m.geom_aabb[g] = (0, 0, 0, r, r, h + r)
        com, inertia, iquat = lib.mass_properties(spec.shape, spec.size, spec.mass)
        body = self._slot_body[slot]
        m.body_gravcomp[body] = 0.0
        m.body_mass[body] = spec.mass
        m.body_ipos[body] = com
        m.body_inertia[body] = inertia
        m.body_iquat[body] = iquat

    # ------------------------------------------------------------------ gym API
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None
              ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        super().reset(seed=seed)
        options = dict(options or {})
        unknown = sorted(set(options) - {"scene", "robot"})
        if unknown:
            raise ValueError(f"options.{unknown[0]}: unknown reset option (allowed: scene, robot)")
        robot = options.get("robot")
        if robot is not None and (isinstance(robot, bool) or not isinstance(robot, (int, np.integer))
                                  or robot < 0):
            raise ValueError(f"options.robot: expected an integer >= 0, got {robot!r}")
        if options.get("scene") is not None:
            scene = Scene.coerce(options["scene"])
            if robot is not None:
                scene = Scene(objects=scene.objects, pusher=scene.pusher, robot=int(robot))
        else:
            if robot is None:
                robot = self.default_robot if self.default_robot is not None \
                    else int(self.np_random.integers(NUM_ROBOTS))
            n = int(self.np_random.integers(self.num_objects[0], self.num_objects[1] + 1))
            scene = sample_scene(self.np_random, self.object_family, n, int(robot))
        self._apply_scene(scene)
        return self._observation(), self._info(False, False, False)

    def _apply_scene(self, scene: Scene) -> None:
        if len(scene.objects) > self.num_slots:
            self._build(len(scene.objects))
        m, d = self.model, self.data
        self.scene = scene
        self.robot = scene.robot
        self._episode = next(_EPISODE_TOKENS)
        self._steps = 0
        self._camera = cam.robot_camera_pose(scene.robot)
        m.cam_pos[self._cam_id] = self._camera.pos
        m.cam_quat[self._cam_id] = self._camera.quat
        m.cam_fovy[self._cam_id] = self._camera.fovy_deg
        for slot in range(self.num_slots):
            if slot < len(scene.objects):
                self._configure_slot(slot, scene.objects[slot])
            else:
                self._hide_slot(slot)
        # mj_setConst evaluates the model at qpos0 using d as scratch, so it goes first
        mujoco.mj_setConst(m, d)
        mujoco.mj_resetData(m, d)
        for slot in range(self.num_slots):
            adr = self._slot_qpos[slot]
            if slot < len(scene.objects):
                spec = scene.objects[slot]
                z = spec.half_height + 0.0005
                d.qpos[adr:adr + 3] = (spec.pos[0], spec.pos[1], z)
                d.qpos[adr + 3:adr + 7] = (np.cos(spec.yaw / 2), 0.0, 0.0, np.sin(spec.yaw / 2))
            else:
                d.qpos[adr:adr + 3] = (0.15 * slot, 0.0, _PARK_Z)
                d.qpos[adr + 3:adr + 7] = (1.0, 0.0, 0.0, 0.0)
        self._target = np.array([scene.pusher[0], scene.pusher[1], PUSHER_Z0])
        d.qpos[self._pusher_qpos] = (scene.pusher[0], scene.pusher[1], 0.0)
        d.ctrl[:] = self._ctrl(self._target)
        mujoco.mj_forward(m, d)
        for _ in range(SETTLE_STEPS):
            mujoco.mj_step(m, d)
        d.time = 0.0
        mujoco.mj_forward(m, d)

    @staticmethod
    def _ctrl(target: np.ndarray) -> np.ndarray:
        # joint coordinates: x, y as is, z relative to the lowered tip height
        return np.array([target[0], target[1], target[2] - PUSHER_Z0])

    def _check_action(self, action: Any) -> np.ndarray:
        try:
            a = np.asarray(action, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"action: expected {self.action_space.shape[0]} numbers, "
                             f"got {action!r}") from exc
        if a.shape != self.action_space.shape:
            raise ValueError(f"action: expected shape {self.action_space.shape}, got {a.shape}")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"action: must be finite, got {a.tolist()}")
        return np.clip(a, -1.0, 1.0)

    def advance(self, action: Any) -> dict[str, Any]:
        """Apply ``action`` for one 0.2 s step without rendering; returns the step info
        (with ``"truncated"``). ``step`` is ``advance`` plus the camera image."""
        if self.scene is None:
            raise RuntimeError("call reset() before step()")
        a = self._check_action(action)
        m, d = self.model, self.data
        start_target = self._target.copy()
        target = start_target.copy()
        target[:2] = np.clip(target[:2] + a[:2] * self.max_step, -PUSHER_LIMIT, PUSHER_LIMIT)
        if self.lift:
            target[2] = np.clip(target[2] + a[2] * self.max_lift_step, PUSHER_Z0, PUSHER_LIFT)
        saved = self._snapshot()
        nan_warnings = self._instability_warnings()
        # ramp the servo set-point over the step so the rod moves smoothly
        start_ctrl, end_ctrl = self._ctrl(start_target), self._ctrl(target)
        for k in range(1, self.substeps + 1):
            d.ctrl[:] = start_ctrl + (end_ctrl - start_ctrl) * (k / self.substeps)
            mujoco.mj_step(m, d)
        self._target = target
        self._steps += 1
        physics_nan = (self._instability_warnings() != nan_warnings
                       or not np.all(np.isfinite(d.qpos)) or not np.all(np.isfinite(d.qvel)))
        if physics_nan:
            self._restore(saved)
        mujoco.mj_forward(m, d)
        out_of_table = (not physics_nan) and self._objects_out_of_table()
        time_limit = self.max_episode_steps is not None and self._steps >= self.max_episode_steps
        info = self._info(out_of_table, physics_nan, time_limit)
        info["truncated"] = bool(out_of_table or physics_nan or time_limit)
        return info

    def _instability_warnings(self) -> int:
        # MuJoCo resets the data itself when qpos/qvel/qacc blow up; these count the resets
        w = self.data.warning
        return sum(int(w[k].number) for k in (mujoco.mjtWarning.mjWARN_BADQPOS,
                                              mujoco.mjtWarning.mjWARN_BADQVEL,
                                              mujoco.mjtWarning.mjWARN_BADQACC))

    def step(self, action: Any) -> tuple[dict[str, np.ndarray], float, bool, bool, dict[str, Any]]:
        info = self.advance(action)
        truncated = info.pop("truncated")
        return self._observation(), 0.0, False, truncated, info

    def render(self) -> np.ndarray | None:
        if self.render_mode == "rgb_array":
            return self.render_camera(self.render_size)
        return None

    def close(self) -> None:
        for renderer in getattr(self, "_renderers", {}).values():
            renderer.close()
        self._renderers = {}

    # ------------------------------------------------------------------ observations
    def _observation(self) -> dict[str, np.ndarray]:
        return {"image": self.render_camera(self.image_size),
                "state": self.data.site_xpos[self._pusher_site].astype(np.float32)}

    def _info(self, out_of_table: bool, physics_nan: bool, time_limit: bool) -> dict[str, Any]:
        return {"robot": self.robot, "object_poses": self.object_poses(),
                "out_of_table": bool(out_of_table), "physics_nan": bool(physics_nan),
                "time_limit": bool(time_limit)}

    def _objects_out_of_table(self) -> bool:
        n = len(self.scene.objects)
        pos = self.data.xpos[self._slot_body[:n]]
        limit = BIN_HALF + OUT_OF_BIN_MARGIN
        return bool(np.any(np.abs(pos[:, :2]) > limit) or np.any(pos[:, 2] < -0.05)
                    or np.any(pos[:, 2] > 0.5))

    def render_camera(self, size: int | None = None) -> np.ndarray:
        """uint8 [size, size, 3]: the episode's camera at any resolution."""
        size = self._size(size)
        renderer = self._renderer(size)
        renderer.update_scene(self.data, camera=self._cam_id)
        return renderer.render().copy()

    def render_segmentation(self, size: int | None = None) -> np.ndarray:
        """int32 [size, size]: index of the scene object seen at each pixel, -1 elsewhere
        (the rendered ground truth that tests ``project`` against)."""
        size = self._size(size)
        renderer = self._renderer(size)
        renderer.enable_segmentation_rendering()
        try:
            renderer.update_scene(self.data, camera=self._cam_id)
            seg = renderer.render()
        finally:
            renderer.disable_segmentation_rendering()
        geom_ids = np.where(seg[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM), seg[..., 0], -1)
        owner = np.full(self.model.ngeom + 1, -1, dtype=np.int32)
        for (slot, _), g in self._slot_geoms.items():
            owner[g] = slot
        return owner[geom_ids]

    def _size(self, size: int | None) -> int:
        if size is None:
            return self.image_size
        if isinstance(size, bool) or not isinstance(size, (int, np.integer)) or not 1 <= size <= MAX_IMAGE_SIZE:
            raise ValueError(f"size: expected an integer in [1, {MAX_IMAGE_SIZE}], got {size!r}")
        return int(size)

    # ------------------------------------------------------------------ ground truth
    def project(self, world_points: Any, size: int | None = None) -> np.ndarray:
        """float64 [N, 2] (row, col) pixel coordinates of world points [N, 3] (or [3]) in the
        image of ``size`` (default ``image_size``); (0, 0) is the centre of the top-left
        pixel. Points behind the camera give NaN."""
        pts = _point_rows(world_points, 3, "world_points")
        c = self._camera
        return cam.project(pts, c.pos, c.rot, c.fovy_deg, self._size(size))

    def pixel_to_table(self, pixels: Any, size: int | None = None,
                       height: float = 0.0) -> np.ndarray:
        """float64 [N, 2]: table-frame (x, y) where the rays through (row, col) ``pixels``
        [N, 2] meet the plane z = ``height`` (default the table top); NaN above the horizon."""
        px = _point_rows(pixels, 2, "pixels")
        c = self._camera
        return cam.pixel_to_plane(px, c.pos, c.rot, c.fovy_deg, self._size(size), float(height))

    def camera_matrix(self, size: int | None = None) -> np.ndarray:
        """float64 [3, 4] P with P @ [x, y, z, 1] ~ [col, row, 1] (OpenCV u, v order; note
        that ``project`` returns (row, col))."""
        c = self._camera
        return cam.camera_matrix(c.pos, c.rot, c.fovy_deg, self._size(size))

    def _object_index(self, obj_index: int) -> int:
        if self.scene is None:
            raise RuntimeError("call reset() first")
        n = len(self.scene.objects)
        if isinstance(obj_index, bool) or not isinstance(obj_index, (int, np.integer)) \
                or not 0 <= obj_index < n:
            raise ValueError(f"obj_index: expected an integer in [0, {n}), got {obj_index!r}")
        return int(obj_index)

    def body_point(self, obj_index: int, local_xy: Any, local_z: float | None = None) -> np.ndarray:
        """float64 [3]: the world position of the point (local_xy, local_z) fixed to object
        ``obj_index`` (body frame: bounding-box centre, object x/y axes); ``local_z`` defaults
        to the object's top surface, the point the camera sees."""
        i = self._object_index(obj_index)
        xy = np.asarray(local_xy, dtype=np.float64)
        if xy.shape != (2,) or not np.all(np.isfinite(xy)):
            raise ValueError(f"local_xy: expected 2 finite numbers, got {local_xy!r}")
        z = self.scene.objects[i].half_height if local_z is None else float(local_z)
        body = self._slot_body[i]
        rot = self.data.xmat[body].reshape(3, 3)
        return self.data.xpos[body] + rot @ np.array([xy[0], xy[1], z])

    def object_pose(self, obj_index: int) -> tuple[float, float, float]:
        """(x, y, yaw) of object ``obj_index``; yaw is the heading of its body x axis."""
        i = self._object_index(obj_index)
        body = self._slot_body[i]
        rot = self.data.xmat[body].reshape(3, 3)
        pos = self.data.xpos[body]
        return float(pos[0]), float(pos[1]), float(np.arctan2(rot[1, 0], rot[0, 0]))

    def object_poses(self) -> np.ndarray:
        """float64 [N, 3]: (x, y, yaw) of every object."""
        if self.scene is None:
            return np.zeros((0, 3))
        n = len(self.scene.objects)
        bodies = self._slot_body[:n]
        rot = self.data.xmat[bodies].reshape(n, 3, 3)
        return np.column_stack([self.data.xpos[bodies, :2], np.arctan2(rot[:, 1, 0], rot[:, 0, 0])])

    @property
    def pusher_xy(self) -> np.ndarray:
        """float64 [2]: the pusher rod's position in the table plane."""
        return self.data.site_xpos[self._pusher_site, :2].copy()

    @property
    def pusher_target(self) -> np.ndarray:
        """float64 [3]: the commanded pusher position the servo is driving to."""
        return self._target.copy()

    # ------------------------------------------------------------------ cloning
    def _snapshot(self) -> np.ndarray:
        state = np.empty(self._state_size)
        mujoco.mj_getState(self.model, self.data, state, mujoco.mjtState.mjSTATE_INTEGRATION)
        return state

    def _restore(self, physics: np.ndarray) -> None:
        mujoco.mj_setState(self.model, self.data, physics, mujoco.mjtState.mjSTATE_INTEGRATION)

    def get_sim_state(self) -> SimState:
        """A snapshot of the full physics (time, qpos, qvel, act, ctrl, warm start) and the
        pusher command; restoring it with :meth:`set_sim_state` replays bit-identically."""
        if self.scene is None:
            raise RuntimeError("call reset() first")
        return SimState(physics=self._snapshot(), target=self._target.copy(), steps=self._steps,
                        episode=self._episode)

    def set_sim_state(self, state: SimState) -> None:
        """Restore a snapshot taken by :meth:`get_sim_state` in the current episode."""
        if not isinstance(state, SimState):
            raise TypeError(f"state: expected a SimState, got {type(state).__name__}")
        if state.episode != self._episode or state.physics.shape != (self._state_size,):
            raise ValueError("state: the snapshot belongs to another episode (object "
                             "properties differ); snapshots are valid until the next reset()")
        self._restore(state.physics)
        self._target = state.target.copy()
        self._steps = state.steps
        mujoco.mj_forward(self.model, self.data)
