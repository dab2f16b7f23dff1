"""vfmpc: visual model-predictive control for robot pushing.

The planner core (flow-operator pixel propagation, scoring, CEM) is the compiled
``vfmpc._core`` extension; the video model, simulator, controller and evaluation are
Python subpackages (``vfmpc.model``, ``vfmpc.sim``, ``vfmpc.control``, ``vfmpc.eval``)
imported on demand so that ``import vfmpc`` stays cheap.
"""
from vfmpc._core import (
    CEMPlanner,
    propagate_cdna,
    propagate_dense,
    score_cdna,
    score_dense,
    set_num_threads,
    num_threads,
    __version__,
)

__all__ = [
    "CEMPlanner",
    "propagate_cdna",
    "propagate_dense",
    "score_cdna",
    "score_dense",
    "set_num_threads",
    "num_threads",
    "__version__",
]
