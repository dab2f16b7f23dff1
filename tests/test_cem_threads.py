"""One CEMPlanner shared by several Python threads (issue 16, defect 5): calls are
serialized and atomic, waiting threads release the GIL, and a call from inside plan()'s
objective raises RuntimeError instead of pyo3's bare "Already borrowed"."""
from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from vfmpc import CEMPlanner

# Big enough rounds that the Rust part (run without the GIL) overlaps other threads' calls.
BIG = dict(action_dim=2, horizon=10, tie_actions=False, samples=2000, elites=50)


def run_threads(target, n: int = 4, timeout: float = 120.0) -> None:
    threads = [threading.Thread(target=target, args=(i,)) for i in range(n)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout)
        assert not t.is_alive(), "a thread is still running: deadlock"


def quadratic(actions: np.ndarray) -> np.ndarray:
    return -np.square(actions.astype(np.float64) - 0.3).sum(axis=(1, 2))


def test_concurrent_plans_are_serialized_and_each_one_is_atomic():
    p = CEMPlanner(**BIG)
    errors, results = [], []

    def work(_):
        for _ in range(10):
            try:
                results.append(p.plan(quadratic, iterations=2))
            except Exception as e:  # noqa: BLE001 - any exception is the failure under test
                errors.append(repr(e))

    run_threads(work)
    assert errors == []
    # Every tell of every plan was applied exactly once (no lost or doubled round).
    assert len(results) == 40 and p.iteration == 80 and not p.pending
    assert all(np.isfinite(actions).all() and np.isfinite(score) for actions, score in results)


def test_interleaved_ask_tell_from_threads_never_fail_with_borrow_errors():
    p = CEMPlanner(**BIG)
    told, errors = [], []

    def work(_):
        for _ in range(50):
            try:
                actions = p.ask()
                p.tell(quadratic(actions))
                told.append(1)
            except ValueError as e:
                # Each call is atomic, but another thread's ask may come between this
                # thread's ask and tell; the planner then reports the state, nothing else.
                assert "no pending samples" in str(e) or "expected" in str(e), e
            except Exception as e:  # noqa: BLE001
                errors.append(repr(e))

    run_threads(work)
    assert errors == []
    assert p.iteration == len(told) > 0


def test_a_thread_waiting_for_the_planner_releases_the_gil():
    # While thread A is inside plan() (its objective needs the GIL between rounds), thread B
    # reads p.mean. B must wait for the whole plan without holding the GIL, or A's next
    # objective call could never run.
    p = CEMPlanner(**BIG)
    started, order = threading.Event(), []

    def slow(actions):
        started.set()
        time.sleep(0.05)  # releases the GIL; B gets it and asks for the planner
        return quadratic(actions)

    def planner_thread(_):
        p.plan(slow, iterations=4)
        order.append("plan done")

    def reader_thread(_):
        started.wait(30)
        mean = p.mean
        order.append("mean read")
        assert mean.shape == (10, 2)

    threads = [threading.Thread(target=planner_thread, args=(0,)), threading.Thread(target=reader_thread, args=(1,))]
    for t in threads:
        t.start()
    for t in threads:
        t.join(60)
        assert not t.is_alive(), "deadlock"
    assert order == ["plan done", "mean read"]
    assert p.iteration == 4


STATEFUL_CALLS = {
    "ask": lambda p: p.ask(),
    "tell": lambda p: p.tell(np.zeros(40)),
    "plan": lambda p: p.plan(quadratic),
    "best": lambda p: p.best(),
    "shift": lambda p: p.shift(),
    "reset": lambda p: p.reset(),
    "mean": lambda p: p.mean,
    "std": lambda p: p.std,
    "covariance": lambda p: p.covariance,
    "iteration": lambda p: p.iteration,
    "population": lambda p: p.population,
    "pending": lambda p: p.pending,
}


@pytest.mark.parametrize("name", list(STATEFUL_CALLS))
def test_a_call_from_inside_the_objective_raises_runtime_error(name):
    p = CEMPlanner(2, 3)
    seen = []

    def objective(actions):
        seen.append((p.action_dim, p.horizon, p.samples, repr(p)))  # configuration stays readable
        STATEFUL_CALLS[name](p)
        return quadratic(actions)

    with pytest.raises(RuntimeError, match=r"^CEMPlanner\.plan\(\) is running: ") as info:
        p.plan(objective)
    assert "Already" not in str(info.value)
    assert len(seen) == 1 and seen[0][:3] == (2, 3, 40)
    # The failed plan released the planner: it works again, from any thread.
    assert p.pending  # the round's samples still wait for their scores
    p.tell(np.zeros(40))
    actions, score = p.plan(quadratic)
    assert actions.shape == (3, 2) and np.isfinite(score)


def test_an_objective_may_use_another_planner():
    outer, inner = CEMPlanner(2, 3), CEMPlanner(1, 1)

    def objective(actions):
        inner.plan(lambda a: -np.abs(a).sum(axis=(1, 2)), iterations=1)
        return quadratic(actions)

    _, score = outer.plan(objective)
    assert np.isfinite(score) and inner.iteration == 4
