"""Type stubs for the compiled planner core ``vfmpc._core`` (Rust, pyo3)."""
from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

__version__: str

def set_num_threads(n: int = 0) -> None:
    """Resize the worker pool used by every kernel (0: ``VFMPC_THREADS`` or all cores).

    ``n`` must be an int in ``[0, 4096]`` (else ValueError). If the operating system refuses
    the threads (a process or address-space limit), RuntimeError says so and the previous
    pool stays in use."""

def num_threads() -> int:
    """Number of worker threads the kernels run on. The default pool starts on first use;
    if its threads cannot start, this (and every kernel) raises RuntimeError."""

# --- Flow propagation and scoring (rust/flow.rs, rust/score.rs, rust/py_flow.rs) --------
#
# Operator (r = k // 2, zeros outside the image; the cross-correlation of
# torch.nn.functional.conv2d(padding=r)), per step:
#   CDNA:  P'(y,x) = m0(y,x)·P(y,x) + Σ_c m_c(y,x)·Σ_{i,j} K_c(i,j)·P(y+i−r, x+j−r)
#   dense: P'(y,x) = Σ_{i,j} F(y,x,i,j)·P(y+i−r, x+j−r)
# Pixels and goals are float64 [P, 2] (row, col) inside [0, h−1] × [0, w−1]; an integer
# pixel starts one-hot, a fractional one is split bilinearly over its four neighbours.
# Only the support window of each distribution (the start window grown by r per step) is
# computed: exact, values outside it are zero. Only values inside those windows are read,
# and they are checked for NaN/inf (ValueError) as they are read; kernels are checked in
# full. float32 arrays are read in place when C-contiguous, else copied once; another
# dtype raises TypeError. The GIL is released while the kernels run.
#
# Sizes (checked before anything is allocated, in microseconds; ValueError naming the
# argument): H in [1, 4096], h, w >= 1, k odd, and the result shape [M, P, h, w] must be
# addressable like a numpy array (the product of its nonzero dimensions times 4 bytes fits
# in a signed 64-bit size). M = 0 gives empty results. A valid result that cannot be
# allocated raises MemoryError.

def propagate_cdna(
    kernels: NDArray[np.float32],
    masks: NDArray[np.float32],
    pixels: ArrayLike,
) -> NDArray[np.float32]:
    """Distributions of ``pixels`` after the last step: float32 ``[M, P, h, w]``.

    ``kernels`` float32 ``[M, H, C, k, k]`` (k odd, C >= 1, H >= 1), ``masks`` float32
    ``[M, H, C+1, h, w]`` (channel 0 is the identity), ``pixels`` ``[P, 2]`` (row, col).
    """

def propagate_dense(flows: NDArray[np.float32], pixels: ArrayLike) -> NDArray[np.float32]:
    """Distributions after the last step of a dense flow ``[M, H, h, w, k, k]``:
    float32 ``[M, P, h, w]``."""

def score_cdna(
    kernels: NDArray[np.float32],
    masks: NDArray[np.float32],
    pixels: ArrayLike,
    goals: ArrayLike,
    cost: str = "logprob",
    eps: float = 1e-12,
    goal_sigma: float = 0.0,
    pixel_weights: ArrayLike | None = None,
    step_weights: ArrayLike | None = None,
) -> NDArray[np.float64]:
    """Scores float64 ``[M]``, higher is better; no full-image map is built.

    ``score = Σ_t s_t · Σ_p w_p · cost(P_{p,t}, g_p)`` over steps t = 1..H and pixels p,
    with ``goals`` ``[P, 2]`` (row, col, may be fractional), ``pixel_weights`` ``w`` (length
    P, default ones) and ``step_weights`` ``s`` (length H, default: only the last step,
    weight 1); weights finite and >= 0.

    - ``cost="logprob"`` (the paper), ``goal_sigma=0``: ``log(P(g) + eps)``; at a
      fractional goal ``P(g)`` is the bilinear interpolation of its four neighbours.
    - ``cost="logprob"``, ``goal_sigma=σ>0``: ``log(Σ_yx P(y,x)·exp(−‖(y,x)−g‖²/2σ²) + eps)``.
    - ``cost="distance"``: ``−Σ_yx P(y,x)·‖(y,x)−g‖ / Σ_yx P(y,x)`` (expected distance; if
      no mass is left in the image, the image diagonal). ``goal_sigma`` must be 0.

    ``eps`` must be finite and > 0, ``goal_sigma`` finite and >= 0 (other numbers,
    including ints too large for a float, raise ValueError). A ``goal_sigma`` so small that
    ``1/2σ²`` overflows (below ~1e-154) gives the limit σ → 0, still finite: only a goal
    exactly on a pixel collects probability, ``log(P(g) + eps)``; between pixels
    ``log(eps)``.

    For kernels and masks >= 0 (the model's normalised kernels and softmax masks) every
    score is finite. Negative values can make ``P(g) + eps <= 0``, whose log is NaN (CEM
    ranks NaN last); values so large that a propagated probability overflows float32 give
    inf or NaN.
    """

def score_dense(
    flows: NDArray[np.float32],
    pixels: ArrayLike,
    goals: ArrayLike,
    cost: str = "logprob",
    eps: float = 1e-12,
    goal_sigma: float = 0.0,
    pixel_weights: ArrayLike | None = None,
    step_weights: ArrayLike | None = None,
) -> NDArray[np.float64]:
    """``score_cdna`` for a dense flow ``[M, H, h, w, k, k]``."""

# --- CEM planner (rust/cem.rs, rust/py_cem.rs) -------------------------------------------

class CEMPlanner:
    """Cross-entropy-method planner over action sequences (Rust), with the iCEM options of
    Pinneri et al. 2020, each off by default.

    The search distribution is a Gaussian over the flattened action sequence: dimension
    ``dim = A`` with ``tie_actions=True`` (one action repeated over the horizon, the paper's
    choice) or ``H*A`` otherwise, flattened row-major as (step, action). ``ask()`` draws
    ``M`` sequences ``x = mean + L z`` (``L`` the Cholesky factor of the covariance, or the
    std vector for ``covariance="diag"``), clipped to ``[low, high]`` and rounded to
    float32. ``tell(scores)`` (higher is better) ranks them (NaN last, ties by index), fits
    the top ``K``: elite mean and biased (1/K) covariance, blended with the previous
    distribution by ``momentum``, then every marginal std is raised to ``min_std``. A full
    covariance that is not positive definite (fewer elites than dimensions, a collapsed
    dimension) is factorised with growing diagonal jitter, else its diagonal is used.

    A full covariance needs ``elites`` well above ``dim``; with many untied steps, or with
    optima on the bounds, ``"diag"`` converges more reliably.

    Arguments (all validated; bad values raise ValueError/TypeError naming the argument,
    never OverflowError, also for ints beyond 64 bits). Size limits: ``M <= 2**20``,
    ``H <= 4096``, ``iterations <= 1000`` (here and in ``plan``), ``M*H*A <= 2**24`` per
    ask, ``dim <= 256`` for a full covariance, ``H <= 256`` with coloured noise, magnitudes
    of bounds, ``init_std`` and ``min_std`` ``<= 3.4028235e38`` (the float32 range, so that
    ``mean`` and ``std`` stay finite). Within them one ask + tell takes at most about two
    seconds on one core (at ``M*H*A = 2**24`` with the largest full covariance or coloured
    horizon); sampling and refitting a full covariance, and synthesising coloured noise, are
    matrix products.

    Threads: one planner may be shared by several threads. Every call is atomic and calls
    are serialized (``plan`` holds the planner for all its rounds); a thread that finds the
    planner busy waits with the GIL released. Calls from ``plan``'s objective (same thread)
    to the planner's state (``ask``, ``tell``, ``plan``, ``best``, ``shift``, ``reset``,
    ``mean``, ``std``, ``covariance``, ``iteration``, ``population``, ``pending``) raise
    ``RuntimeError("CEMPlanner.plan() is running: ...")``; the configuration properties
    (``action_dim``, ``horizon``, ``samples``, ...) and ``repr`` stay readable. An
    objective that waits for another thread which itself calls this planner deadlocks:
    give such threads their own planner. Interleaved ``ask``/``tell`` pairs from several
    threads are each atomic but may pair one thread's ``tell`` with another's ``ask``
    (ValueError "no pending samples" or a refit on the other samples): share a planner
    across threads through ``plan`` or an outer lock.

    - ``action_dim`` (A), ``horizon`` (H): ints >= 1.
    - ``low``, ``high``: per-action bounds, length A, finite, ``low <= high``; default
      ``-1`` / ``1`` for every action.
    - ``samples`` (M, default 40), ``elites`` (K, default 10, ``1 <= K <= M``),
      ``iterations`` (J, default 4): the defaults of ``ask``/``tell``/``plan``.
    - ``seed``: int in [0, 2**64), default 0; ``None`` seeds from the operating system.
    - ``covariance``: ``"full"`` (default) or ``"diag"``.
    - ``init_std``: initial std in action units, one number or one per action; default
      ``(high - low) / 2``. Floored at ``min_std``.
    - ``min_std``: floor on every marginal std after a refit (action units), default 1e-3.
    - ``noise_beta``: coloured-noise exponent β >= 0 (default 0: white). The standard
      normal ``z`` is, per action, stationary Gaussian noise of unit variance along the
      horizon with power spectrum 1/f^β (the ``colorednoise`` convention, S(0) := S(1/H)),
      so β > 0 raises the correlation of neighbouring steps. Needs ``tie_actions=False``;
      with H <= 3 the spectrum has only two equal-power frequencies, so it stays white.
    - ``keep_elites``: fraction ξ in [0, 1] (default 0): the top ``round(ξ K)`` elites of a
      round become the first rows of the next ``ask()`` (shifted one step by ``shift()``,
      cleared by ``reset()``).
    - ``population_decay``: γ in (0, 1] (default 1): ``ask()`` draws
      ``max(round(M γ^i), min(2K, M))`` samples, ``i`` = rounds told since reset/shift.
    - ``momentum``: α in [0, 1) (default 0): ``new = α old + (1 - α) fit`` for the mean and
      the covariance (full) or the std vector (diag).
    """

    def __init__(
        self,
        action_dim: int,
        horizon: int,
        low: Sequence[float] | NDArray[np.floating] | None = None,
        high: Sequence[float] | NDArray[np.floating] | None = None,
        samples: int = 40,
        elites: int = 10,
        iterations: int = 4,
        tie_actions: bool = True,
        seed: int | None = 0,
        covariance: str = "full",
        init_std: float | Sequence[float] | None = None,
        min_std: float = 1e-3,
        noise_beta: float = 0.0,
        keep_elites: float = 0.0,
        population_decay: float = 1.0,
        momentum: float = 0.0,
    ) -> None: ...
    def ask(self, samples: int | None = None, elites: int | None = None) -> NDArray[np.float32]:
        """Draw one round: float32 ``[M, H, A]`` inside the bounds. ``samples``/``elites``
        override M/K for this round (population decay still applies); K must be <= M. A
        second ``ask`` before ``tell`` replaces the pending samples."""
    def tell(self, scores: ArrayLike, elites: int | None = None) -> None:
        """Scores ``[M]`` of the last ``ask`` (1-D float/int array or sequence of numbers;
        higher is better; NaN ranks last and never becomes best). Refits to the top
        ``elites`` (default: the ``ask``'s K). Exactly one ``tell`` per ``ask``."""
    def plan(
        self,
        objective: Callable[[NDArray[np.float32]], ArrayLike],
        iterations: int | None = None,
        samples: int | None = None,
        elites: int | None = None,
    ) -> tuple[NDArray[np.float32], float]:
        """Run ``iterations`` (default J) rounds of ``ask`` -> ``objective(actions)`` ->
        ``tell``, the objective called with the GIL held and its exceptions propagated.
        Returns the best ``(actions [H, A], score)`` since the last reset/shift; if every
        score was NaN, ``(mean clipped to the bounds, nan)``. The paper's schedule:
        ``plan(f)`` with the defaults (J=4, M=40, K=10), then per MPC step ``shift()`` and
        ``plan(f, iterations=1, samples=20)``."""
    def best(self) -> tuple[NDArray[np.float32], float] | None:
        """``(actions float32 [H, A], score)`` of the best sample told since the last
        reset/shift (non-NaN scores only), or ``None``."""
    def shift(self) -> None:
        """Warm start for the next MPC step: the mean drops its first step and repeats its
        last (unchanged when tied), kept elites likewise; the covariance returns to
        ``diag(init_std**2)``; the best, the pending samples and ``iteration`` are cleared.
        The random stream continues."""
    def reset(self, seed: int | None = None) -> None:
        """Clear all state between episodes: mean to the centre of the bounds, covariance
        to ``diag(init_std**2)``, best, kept elites, pending samples, ``iteration``.
        ``seed=None`` keeps the random stream (episodes differ); an int reseeds it, making
        the planner behave exactly like a fresh one built with that seed."""
    @property
    def mean(self) -> NDArray[np.float32]:
        """Mean action sequence, float32 ``[H, A]`` (rows equal when tied)."""
    @property
    def std(self) -> NDArray[np.float32]:
        """Marginal std per step and action, float32 ``[H, A]``."""
    @property
    def covariance(self) -> NDArray[np.float64]:
        """Covariance of the search distribution, float64 ``[dim, dim]`` (diagonal for
        ``"diag"``)."""
    @property
    def covariance_kind(self) -> str:
        """``"full"`` or ``"diag"``."""
    @property
    def dim(self) -> int:
        """Search dimension: A when tied, H*A otherwise."""
    @property
    def action_dim(self) -> int: ...
    @property
    def horizon(self) -> int: ...
    @property
    def samples(self) -> int: ...
    @property
    def elites(self) -> int: ...
    @property
    def iterations(self) -> int: ...
    @property
    def tie_actions(self) -> bool: ...
    @property
    def low(self) -> list[float]: ...
    @property
    def high(self) -> list[float]: ...
    @property
    def iteration(self) -> int:
        """Rounds told since construction, reset or shift (drives population decay)."""
    @property
    def population(self) -> int:
        """Samples the next default ``ask()`` draws (after population decay)."""
    @property
    def pending(self) -> bool:
        """Whether an ``ask()`` is waiting for its ``tell()``."""
