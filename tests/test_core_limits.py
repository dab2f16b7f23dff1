"""Issue 16's reproducers for the Rust entry points: degenerate or overflowing shapes,
numbers out of range, thread-pool failure, tiny goal_sigma, float32 bounds and the size
limits of CEMPlanner. Each gives ValueError/TypeError (RuntimeError for a refused thread
pool), never an abort, a hang, OverflowError or PanicException.

The cases that used to abort, hang or segfault run in a child process, so a regression
fails one test instead of killing pytest."""
from __future__ import annotations

import subprocess
import sys
import textwrap

import numpy as np
import pytest

import vfmpc
from vfmpc import CEMPlanner


def run_child(code: str, timeout: float = 60.0) -> str:
    """Runs `code` in a fresh interpreter; returns its stdout, failing on a crash or hang."""
    try:
        done = subprocess.run([sys.executable, "-c", textwrap.dedent(code)], capture_output=True,
                              text=True, timeout=timeout, env={"VFMPC_THREADS": "1", **_env()})
    except subprocess.TimeoutExpired:
        pytest.fail(f"child did not finish within {timeout} s (hang)")
    assert done.returncode == 0, f"child exited with {done.returncode}\n{done.stdout}\n{done.stderr}"
    return done.stdout


def _env() -> dict[str, str]:
    import os

    return {k: v for k, v in os.environ.items() if k != "VFMPC_THREADS"}


# --- 1, 2: zero samples and a huge horizon (was SIGABRT / a hang) -----------------------

def test_huge_horizon_with_zero_samples_is_refused_not_aborted_or_looped():
    out = run_child("""
        import numpy as np, vfmpc._core as c
        H = 2**40
        kernels, masks = np.empty((0, H, 1, 1, 1), 'f4'), np.empty((0, H, 2, 4, 4), 'f4')
        flows = np.empty((0, H, 4, 4, 1, 1), 'f4')
        calls = {
            'score_cdna': lambda: c.score_cdna(kernels, masks, [[1, 1]], [[1, 1]]),
            'score_dense': lambda: c.score_dense(flows, [[1, 1]], [[1, 1]]),
            'propagate_cdna': lambda: c.propagate_cdna(kernels, masks, [[1, 1]]),
            'propagate_dense': lambda: c.propagate_dense(flows, [[1, 1]]),
        }
        for name, call in calls.items():
            try:
                call()
                print(name, 'returned')
            except ValueError as e:
                print(name, 'ValueError', e)
    """)
    lines = out.strip().splitlines()
    assert len(lines) == 4, out
    for line in lines:
        assert " ValueError " in line and "4096" in line, line


def test_zero_samples_at_the_horizon_limit_still_give_empty_results():
    kernels, masks = np.zeros((0, 4096, 1, 3, 3), np.float32), np.zeros((0, 4096, 2, 5, 5), np.float32)
    assert vfmpc.propagate_cdna(kernels, masks, [[1, 1]]).shape == (0, 1, 5, 5)
    assert vfmpc.score_cdna(kernels, masks, [[1, 1]], [[2, 2]]).shape == (0,)
    with pytest.raises(ValueError, match="kernels"):
        vfmpc.score_cdna(np.zeros((1, 4097, 1, 1, 1), np.float32), np.zeros((1, 4097, 2, 1, 1), np.float32),
                         [[0, 0]], [[0, 0]])


# --- 3: tiny goal_sigma (was NaN) -------------------------------------------------------

def test_tiny_goal_sigma_gives_a_finite_score_the_sigma_to_zero_limit():
    kernels = np.full((1, 1, 1, 3, 3), 1 / 9, np.float32)
    masks = np.full((1, 1, 2, 5, 5), 0.5, np.float32)
    on_pixel = vfmpc.score_cdna(kernels, masks, [[2.0, 2.0]], [[2.0, 2.0]])
    for sigma in (1e-160, 1e-300, 5e-324):
        got = vfmpc.score_cdna(kernels, masks, [[2.0, 2.0]], [[2.0, 2.0]], goal_sigma=sigma)
        np.testing.assert_allclose(got, on_pixel, rtol=1e-12)
        between = vfmpc.score_cdna(kernels, masks, [[2.0, 2.0]], [[2.5, 2.0]], goal_sigma=sigma, eps=1e-9)
        np.testing.assert_allclose(between, [np.log(1e-9)], rtol=1e-12)
    # Any σ in between stays finite and between the two limits.
    for sigma in np.logspace(-160, 3, 30):
        assert np.isfinite(vfmpc.score_cdna(kernels, masks, [[2.0, 2.0]], [[2.0, 2.0]], goal_sigma=sigma)).all()


# --- 4: wrong exception types -----------------------------------------------------------

@pytest.mark.parametrize("option", ["eps", "goal_sigma"])
@pytest.mark.parametrize("value", [10**400, -(10**400), float("inf")])
def test_huge_numeric_options_raise_value_error(option, value):
    kernels = np.full((1, 1, 1, 3, 3), 1 / 9, np.float32)
    masks = np.full((1, 1, 2, 5, 5), 0.5, np.float32)
    with pytest.raises(ValueError, match=option):
        vfmpc.score_cdna(kernels, masks, [[2.0, 2.0]], [[2.0, 2.0]], **{option: value})
    flows = np.full((1, 1, 5, 5, 3, 3), 1 / 9, np.float32)
    with pytest.raises(ValueError, match=option):
        vfmpc.score_dense(flows, [[2.0, 2.0]], [[2.0, 2.0]], **{option: value})


@pytest.mark.parametrize("n", [-1, -(10**30), 10**30, 4097])
def test_set_num_threads_out_of_range_is_a_value_error(n):
    before = vfmpc.num_threads()
    with pytest.raises(ValueError, match="n: must be in"):
        vfmpc.set_num_threads(n)
    assert vfmpc.num_threads() == before


@pytest.mark.parametrize("n", [1.5, "2", None])
def test_set_num_threads_non_int_is_a_type_error(n):
    with pytest.raises(TypeError):
        vfmpc.set_num_threads(n)


def test_overflowing_result_shape_is_a_value_error_not_a_crash():
    # [M, P, h, w] = [0, 8, 2**29, 2**30]: empty, but numpy cannot address it (it segfaulted);
    # with P = 1 it is an ordinary empty array.
    out = run_child("""
        import numpy as np, vfmpc._core as c
        kernels, masks = np.empty((0, 1, 1, 1, 1), 'f4'), np.empty((0, 1, 2, 2**29, 2**30), 'f4')
        print(c.propagate_cdna(kernels, masks, [[1, 1]]).shape)
        try:
            c.propagate_cdna(kernels, masks, [[1, 1]] * 8)
            print('returned')
        except ValueError as e:
            print('ValueError', e)
    """)
    first, second = out.strip().splitlines()
    assert first == "(0, 1, 536870912, 1073741824)"
    assert second.startswith("ValueError pixels:"), second


def test_refused_thread_pool_is_a_runtime_error_and_the_old_pool_stays():
    # Under a 3 GB address-space limit 4096 threads (2 MiB stacks each) cannot start.
    out = run_child("""
        import resource
        import numpy as np, vfmpc._core as c
        c.set_num_threads(2)
        resource.setrlimit(resource.RLIMIT_AS, (3 << 30, 3 << 30))
        try:
            c.set_num_threads(4096)
            print('started')
        except RuntimeError as e:
            print('RuntimeError', e)
        print(c.num_threads())
        k = np.full((3, 1, 1, 3, 3), 1 / 9, 'f4'); m = np.full((3, 1, 2, 5, 5), 0.5, 'f4')
        print(np.isfinite(c.score_cdna(k, m, [[2, 2]], [[2, 2]])).all())
    """)
    error, threads, finite = out.strip().splitlines()
    assert error.startswith("RuntimeError cannot start a pool of 4096 worker threads"), error
    assert threads == "2" and finite == "True"


# --- 6: bounds beyond float32 (mean/std were inf) ---------------------------------------

@pytest.mark.parametrize("option, value", [("high", [1e150]), ("high", [3.5e38]), ("low", [-1e39]),
                                           ("init_std", 1e39), ("min_std", 1e300)])
def test_magnitudes_beyond_float32_are_refused(option, value):
    kwargs = dict(low=[-1.0], high=[1.0])
    kwargs[option] = value
    with pytest.raises(ValueError, match=option):
        CEMPlanner(1, 2, **kwargs)


def test_bounds_at_the_float32_limit_give_finite_mean_std_and_samples():
    big = float(np.finfo(np.float32).max)
    for kwargs in (dict(low=[-big], high=[big]), dict(low=[-1.0], high=[big], tie_actions=False, covariance="diag")):
        p = CEMPlanner(1, 2, **kwargs)
        actions = p.ask()
        p.tell(-np.abs(actions.astype(np.float64)).sum(axis=(1, 2)))
        for values in (p.mean, p.std, actions, p.ask()):
            assert np.isfinite(values).all()


# --- 7, 12: iterations, samples and horizon limits; slow sizes refused ------------------

@pytest.mark.parametrize("option, value", [
    ("iterations", 10**30), ("iterations", 1001), ("samples", 2**20 + 1), ("samples", 10**30),
    ("horizon", 4097), ("horizon", 10**30), ("action_dim", 10**30),
])
def test_counts_above_their_limits_are_refused(option, value):
    kwargs = dict(action_dim=1, horizon=2, samples=40, elites=1)
    kwargs[option] = value
    with pytest.raises(ValueError, match=option):
        CEMPlanner(**kwargs)


def test_plan_iterations_above_the_limit_is_refused_before_any_round():
    p = CEMPlanner(1, 1)
    calls = []
    for j in (10**30, 1001, 0, -5):
        with pytest.raises(ValueError, match="iterations"):
            p.plan(lambda a: calls.append(1) or np.zeros(len(a)), iterations=j)
    assert not calls and p.iteration == 0
    assert CEMPlanner(1, 1, iterations=1000).iterations == 1000


def test_full_covariance_and_coloured_noise_beyond_their_limits_are_refused():
    with pytest.raises(ValueError, match="covariance"):
        CEMPlanner(1, 2048, tie_actions=False, samples=300, elites=10)
    with pytest.raises(ValueError, match="noise_beta"):
        CEMPlanner(1, 1024, tie_actions=False, covariance="diag", noise_beta=2.0, samples=2000, elites=10)
    # At the limits they work.
    p = CEMPlanner(1, 256, tie_actions=False, samples=30, elites=10)
    assert p.ask().shape == (30, 256, 1)
    p.tell(np.arange(30.0))
    assert np.isfinite(p.ask()).all()
    q = CEMPlanner(2, 256, tie_actions=False, covariance="diag", noise_beta=2.0, samples=30, elites=10)
    assert np.isfinite(q.ask()).all()
