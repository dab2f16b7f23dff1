"""Bad input to `vfmpc.CEMPlanner`: each raises ValueError/TypeError naming the argument;
random arguments give only results or those errors, never a crash."""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from vfmpc import CEMPlanner

GOOD = dict(action_dim=2, horizon=3, low=[-1, -1], high=[1, 1], samples=40, elites=10,
            iterations=4, tie_actions=True, seed=0)


@pytest.mark.parametrize(
    "override, error, arg",
    [
        (dict(elites=41), ValueError, "elites"),
        (dict(elites=0), ValueError, "elites"),
        (dict(elites=-3), ValueError, "elites"),
        (dict(samples=0), ValueError, "samples"),
        (dict(samples=-1), ValueError, "samples"),
        (dict(samples=10**40), ValueError, "samples"),
        (dict(samples=2.5), TypeError, "samples"),
        (dict(iterations=0), ValueError, "iterations"),
        (dict(action_dim=0, low=[], high=[]), ValueError, "action_dim"),
        (dict(action_dim=-2), ValueError, "action_dim"),
        (dict(action_dim="2"), TypeError, "action_dim"),
        (dict(horizon=0), ValueError, "horizon"),
        (dict(horizon=10**9, samples=10, elites=1), ValueError, "horizon"),
        (dict(low=[0.5, -1], high=[0.4, 1]), ValueError, "low"),
        (dict(low=[-1]), ValueError, "low"),
        (dict(high=[1, 1, 1]), ValueError, "high"),
        (dict(low=[float("nan"), -1]), ValueError, "low"),
        (dict(high=[1, float("inf")]), ValueError, "high"),
        (dict(high=[1, 10**400]), ValueError, "high"),
        (dict(low="ab"), TypeError, "low"),
        (dict(low=3.0), TypeError, "low"),
        (dict(high=[1, "x"]), TypeError, "high"),
        (dict(covariance="spherical"), ValueError, "covariance"),
        (dict(covariance=3), TypeError, "covariance"),
        (dict(init_std=-0.1), ValueError, "init_std"),
        (dict(init_std=[0.1]), ValueError, "init_std"),
        (dict(init_std=float("nan")), ValueError, "init_std"),
        (dict(init_std="big"), TypeError, "init_std"),
        (dict(min_std=-1e-3), ValueError, "min_std"),
        (dict(min_std=float("inf")), ValueError, "min_std"),
        (dict(noise_beta=-1.0), ValueError, "noise_beta"),
        (dict(noise_beta=1.0), ValueError, "noise_beta"),  # tied actions: no horizon to colour
        (dict(noise_beta=float("nan"), tie_actions=False), ValueError, "noise_beta"),
        (dict(noise_beta=1.0, tie_actions=False, horizon=257, samples=1, elites=1,
              covariance="diag"), ValueError,
         "noise_beta"),
        (dict(horizon=4096, samples=2049, elites=1, covariance="diag"), ValueError, "samples"),
        (dict(keep_elites=-0.1), ValueError, "keep_elites"),
        (dict(keep_elites=1.5), ValueError, "keep_elites"),
        (dict(population_decay=0.0), ValueError, "population_decay"),
        (dict(population_decay=1.01), ValueError, "population_decay"),
        (dict(momentum=1.0), ValueError, "momentum"),
        (dict(momentum=-0.5), ValueError, "momentum"),
        (dict(seed=-1), ValueError, "seed"),
        (dict(seed=2**64), ValueError, "seed"),
        (dict(seed="zero"), TypeError, "seed"),
        (dict(tie_actions=None), TypeError, "tie_actions"),
    ],
)
def test_bad_constructor_arguments(override, error, arg):
    kwargs = {**GOOD, **override}
    with pytest.raises(error, match=arg):
        CEMPlanner(**kwargs)


def test_accepted_edge_values():
    CEMPlanner(action_dim=1, horizon=1, low=[0.0], high=[0.0], samples=1, elites=1, seed=None)
    CEMPlanner(**{**GOOD, "elites": 40, "keep_elites": 1.0, "population_decay": 1e-3,
                  "momentum": 0.99, "min_std": 0.0, "init_std": [0.0, 2.0], "seed": 2**64 - 1})
    CEMPlanner(**{**GOOD, "tie_actions": False, "noise_beta": 3.0, "covariance": "diag",
                  "low": np.array([-1.0, -2.0]), "high": (1, 2)})


def planner():
    return CEMPlanner(**GOOD)


def test_tell_before_ask_and_twice():
    p = planner()
    with pytest.raises(ValueError, match="ask"):
        p.tell(np.zeros(40))
    p.ask()
    p.tell(np.zeros(40))
    with pytest.raises(ValueError, match="ask"):
        p.tell(np.zeros(40))


@pytest.mark.parametrize(
    "scores, error",
    [
        (np.zeros(39), ValueError),
        (np.zeros(41), ValueError),
        (np.zeros((40, 1)), ValueError),
        (np.array(1.0), ValueError),  # 0-d array
        (np.float64(1.0), ValueError),  # a scalar: not 1-D
        (np.array(["a"] * 40), TypeError),
        (np.zeros(40, dtype=np.complex128), TypeError),
        (np.zeros(40, dtype=bool), TypeError),
        (np.array([object()] * 40), TypeError),
        ("scores", TypeError),
        (None, TypeError),
        ([1.0, "x"] + [0.0] * 38, TypeError),
        (3.5, ValueError),
    ],
)
def test_tell_bad_scores(scores, error):
    p = planner()
    p.ask()
    with pytest.raises(error, match="scores"):
        p.tell(scores)
    # the pending samples survive a rejected tell
    p.tell(np.zeros(40))


@pytest.mark.parametrize("elites, error", [(0, ValueError), (41, ValueError), (-1, ValueError),
                                           (1.5, TypeError)])
def test_tell_bad_elites(elites, error):
    p = planner()
    p.ask()
    with pytest.raises(error, match="elites"):
        p.tell(np.zeros(40), elites=elites)


@pytest.mark.parametrize(
    "kwargs, error, arg",
    [
        (dict(samples=0), ValueError, "samples"),
        (dict(samples=-5), ValueError, "samples"),
        (dict(samples=5), ValueError, "elites"),  # fewer samples than the default 10 elites
        (dict(samples=20, elites=21), ValueError, "elites"),
        (dict(samples=20, elites=0), ValueError, "elites"),
        (dict(samples=10**30), ValueError, "samples"),
        (dict(samples="20"), TypeError, "samples"),
    ],
)
def test_ask_bad_counts(kwargs, error, arg):
    with pytest.raises(error, match=arg):
        planner().ask(**kwargs)


@pytest.mark.parametrize(
    "kwargs, error, arg",
    [
        (dict(iterations=0), ValueError, "iterations"),
        (dict(iterations=-1), ValueError, "iterations"),
        (dict(samples=3), ValueError, "elites"),
        (dict(elites=50), ValueError, "elites"),
    ],
)
def test_plan_bad_counts(kwargs, error, arg):
    with pytest.raises(error, match=arg):
        planner().plan(lambda a: np.zeros(len(a)), **kwargs)


def test_reset_bad_seed():
    p = planner()
    with pytest.raises(ValueError, match="seed"):
        p.reset(seed=-1)
    with pytest.raises(TypeError, match="seed"):
        p.reset(seed=1.5)


numbers = st.one_of(
    st.integers(min_value=-(10**20), max_value=10**20),
    st.floats(allow_nan=True, allow_infinity=True),
    st.none(),
    st.text(max_size=3),
)
small = st.one_of(st.integers(min_value=-3, max_value=60), numbers)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    action_dim=st.one_of(st.integers(min_value=-1, max_value=4), numbers),
    horizon=st.one_of(st.integers(min_value=-1, max_value=6), numbers),
    low=st.one_of(st.lists(st.floats(min_value=-3, max_value=3), max_size=5),
                  st.lists(st.floats(), max_size=5), numbers),
    width=st.lists(st.floats(min_value=-0.5, max_value=3), min_size=0, max_size=5),
    samples=small,
    elites=small,
    tie_actions=st.booleans(),
    covariance=st.sampled_from(["full", "diag", "Full", ""]),
    init_std=st.one_of(st.none(), st.floats(min_value=-1, max_value=5), numbers),
    min_std=st.one_of(st.floats(min_value=0, max_value=0.5), numbers),
    noise_beta=st.one_of(st.just(0.0), st.floats(min_value=-1, max_value=3)),
    keep_elites=st.floats(min_value=-0.2, max_value=1.2),
    population_decay=st.floats(min_value=-0.1, max_value=1.1),
    momentum=st.floats(min_value=-0.1, max_value=1.1),
    seed=st.one_of(st.integers(min_value=-5, max_value=2**65), st.none()),
    ask_samples=st.one_of(st.none(), st.integers(min_value=-2, max_value=60)),
    score_kind=st.sampled_from(["ok", "nan", "short", "2d", "str"]),
)
def test_random_arguments_give_results_or_clean_errors(
    action_dim, horizon, low, width, samples, elites, tie_actions, covariance, init_std,
    min_std, noise_beta, keep_elites, population_decay, momentum, seed, ask_samples, score_kind,
):
    high = low
    if isinstance(low, list):
        high = [lo + w for lo, w in zip(low, width + [1.0] * len(low))]
    try:
        p = CEMPlanner(action_dim=action_dim, horizon=horizon, low=low, high=high,
                       samples=samples, elites=elites, tie_actions=tie_actions, seed=seed,
                       covariance=covariance, init_std=init_std, min_std=min_std,
                       noise_beta=noise_beta, keep_elites=keep_elites,
                       population_decay=population_decay, momentum=momentum)
    except (ValueError, TypeError):
        return
    lo, hi = np.asarray(p.low), np.asarray(p.high)
    for _ in range(3):
        try:
            actions = p.ask(samples=ask_samples)
        except (ValueError, TypeError):
            return
        m = len(actions)
        assert actions.shape == (m, p.horizon, p.action_dim) and actions.dtype == np.float32
        assert np.all(np.isfinite(actions))
        assert np.all(actions >= lo.astype(np.float32)) and np.all(actions <= hi.astype(np.float32))
        scores = {
            "ok": -np.abs(actions.astype(np.float64)).sum(axis=(1, 2)),
            "nan": np.full(m, np.nan),
            "short": np.zeros(m + 1),
            "2d": np.zeros((m, 2)),
            "str": ["a"] * m,
        }[score_kind]
        try:
            p.tell(scores)
        except (ValueError, TypeError):
            assert score_kind in ("short", "2d", "str")
            return
        assert score_kind in ("ok", "nan")
        assert np.all(np.isfinite(p.mean)) and np.all(np.isfinite(p.covariance))
        best = p.best()
        if score_kind == "nan":
            assert best is None
        else:
            assert best is not None and not math.isnan(best[1])
        p.shift()


@settings(max_examples=150, deadline=None)
@given(
    action_dim=st.integers(min_value=1, max_value=3),
    horizon=st.integers(min_value=1, max_value=7),
    samples=st.integers(min_value=1, max_value=30),
    elite_frac=st.floats(min_value=0.0, max_value=1.0),
    tie_actions=st.booleans(),
    covariance=st.sampled_from(["full", "diag"]),
    init_std=st.one_of(st.none(), st.floats(min_value=0.0, max_value=1e3)),
    min_std=st.floats(min_value=0.0, max_value=2.0),
    noise_beta=st.floats(min_value=0.0, max_value=4.0),
    keep_elites=st.floats(min_value=0.0, max_value=1.0),
    population_decay=st.floats(min_value=1e-3, max_value=1.0),
    momentum=st.floats(min_value=0.0, max_value=0.999),
    ops=st.lists(st.sampled_from(["round", "round", "round", "shift", "reset", "plan", "nan",
                                  "inf", "ask2"]), max_size=8),
    seed=st.integers(min_value=0, max_value=2**64 - 1),
)
def test_random_valid_sessions_keep_the_invariants(
    action_dim, horizon, samples, elite_frac, tie_actions, covariance, init_std, min_std,
    noise_beta, keep_elites, population_decay, momentum, ops, seed,
):
    elites = max(1, round(elite_frac * samples))
    rng = np.random.default_rng(seed % 2**32)
    low = rng.uniform(-2, 1, size=action_dim)
    high = low + rng.choice([0.0, 0.01, 1.0, 3.0], size=action_dim)
    p = CEMPlanner(action_dim=action_dim, horizon=horizon, low=low, high=high, samples=samples,
                   elites=elites, tie_actions=tie_actions, seed=seed, covariance=covariance,
                   init_std=init_std, min_std=min_std,
                   noise_beta=0.0 if tie_actions else noise_beta, keep_elites=keep_elites,
                   population_decay=population_decay, momentum=momentum)

    def check(actions):
        assert actions.dtype == np.float32 and actions.shape[1:] == (horizon, action_dim)
        assert 1 <= len(actions) <= samples
        assert np.all(actions >= low.astype(np.float32)) and np.all(actions <= high.astype(np.float32))
        if tie_actions:
            assert np.all(actions == actions[:, :1])

    def objective(actions):
        check(actions)
        return rng.normal(size=len(actions))

    for op in ops:
        if op == "shift":
            p.shift()
        elif op == "reset":
            p.reset(seed=None if rng.random() < 0.5 else int(rng.integers(0, 2**31)))
        elif op == "plan":
            best, score = p.plan(objective, iterations=2)
            assert best.shape == (horizon, action_dim) and not np.isnan(score)
        else:
            actions = p.ask()
            if op == "ask2":
                actions = p.ask()
            check(actions)
            scores = rng.normal(size=len(actions))
            if op == "nan":
                scores[rng.random(len(scores)) < 0.7] = np.nan
            if op == "inf":
                scores[0] = np.inf
                scores[-1] = -np.inf
            p.tell(scores)
            best = p.best()
            if best is not None:
                assert not np.isnan(best[1])
                assert np.all(best[0] >= low.astype(np.float32)) and np.all(best[0] <= high.astype(np.float32))
        assert np.all(np.isfinite(p.mean)) and np.all(np.isfinite(p.covariance))
        assert np.all(p.std >= np.float32(min_std) * (1 - 1e-6))
        cov = p.covariance
        np.testing.assert_allclose(cov, cov.T)
