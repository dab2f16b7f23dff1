"""Closed-loop control: visual MPC (paper Algorithm 1), pixel tracking and the baselines."""
from vfmpc.control.baselines import (
    DoNothing,
    MoveToGoal,
    OracleMPC,
    RandomPolicy,
    Servo,
    StraightPush,
    pixel_to_plane,
    simulated_pixels,
)
from vfmpc.control.controller import CEMController, CEMSchedule, Controller, PlanRecord
from vfmpc.control.mpc import VisualMPC, VisualMPCOptions
from vfmpc.control.tracking import (
    DesignatedPoint,
    FlowTracker,
    OracleTracker,
    PixelTracker,
    ground_truth_pixels,
    make_tracker,
    rescale_pixels,
)

__all__ = [
    "CEMController",
    "CEMSchedule",
    "Controller",
    "DesignatedPoint",
    "DoNothing",
    "FlowTracker",
    "MoveToGoal",
    "OracleMPC",
    "OracleTracker",
    "PixelTracker",
    "PlanRecord",
    "RandomPolicy",
    "Servo",
    "StraightPush",
    "VisualMPC",
    "VisualMPCOptions",
    "ground_truth_pixels",
    "make_tracker",
    "pixel_to_plane",
    "rescale_pixels",
    "simulated_pixels",
]
