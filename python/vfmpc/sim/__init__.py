"""The MuJoCo pushing simulator: ``PushEnv`` (registered as ``vfmpc/Push-v0``), the scene
schema (``Scene``/``ObjectSpec``) and the object library.

MuJoCo renders headless through EGL unless ``MUJOCO_GL`` says otherwise. MuJoCo reads the
variable when it is imported, and every module of vfmpc that renders imports MuJoCo through
this package (``vfmpc.sim.env`` runs this file first), so this is the one place it is set.
"""
import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import gymnasium as gym  # noqa: E402

from vfmpc.sim.env import (CONTROL_DT, MAX_STEP, NUM_ROBOTS, PushEnv, SimState)  # noqa: E402
from vfmpc.sim.objects import FAMILIES, SHAPES, classify_object  # noqa: E402
from vfmpc.sim.points import designate, goal_pixel, push_env  # noqa: E402
from vfmpc.sim.scene import BIN_HALF, ObjectSpec, Scene, sample_scene  # noqa: E402

ENV_ID = "vfmpc/Push-v0"
if ENV_ID not in gym.registry:
    gym.register(id=ENV_ID, entry_point="vfmpc.sim.env:PushEnv")

__all__ = ["PushEnv", "SimState", "Scene", "ObjectSpec", "sample_scene", "classify_object",
           "SHAPES", "FAMILIES", "BIN_HALF", "CONTROL_DT", "MAX_STEP", "NUM_ROBOTS", "ENV_ID",
           "designate", "goal_pixel", "push_env"]
