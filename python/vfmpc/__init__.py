"""vfmpc: visual model-predictive control for robot pushing.

The planner core (flow-operator pixel propagation, scoring, CEM) is the compiled
``vfmpc._core`` extension; the video model, simulator, controller and evaluation are
Python subpackages (``vfmpc.model``, ``vfmpc.sim``, ``vfmpc.control``, ``vfmpc.eval``)
imported on demand so that ``import vfmpc`` stays cheap.

Importing vfmpc sets ``OMP_WAIT_POLICY=PASSIVE`` unless it is set already: torch's OpenMP
threads then sleep between parallel regions instead of spinning. A spinning thread holds a core
that its peers (and every other job) need; on the shared 2-core VM, torch at 2 threads ran the
planner's forward pass 3-17x slower spinning than sleeping (docs/ARCHITECTURE.md, "Threads").
OpenMP reads the variable when torch loads, so it takes effect where vfmpc is imported first
(the ``vfmpc`` command, anything that imports vfmpc before torch).
"""
import os as _os

_os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

from vfmpc._core import (  # noqa: E402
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
