"""Behaviour of the Rust CEM planner (`vfmpc.CEMPlanner`) against an independent numpy
reference of the refit, plus convergence, bounds, determinism, warm starts and the iCEM
options."""
from __future__ import annotations

import numpy as np
import pytest

from vfmpc import CEMPlanner


# ----------------------------------------------------------------------------- reference


def flat_samples(actions: np.ndarray, tie_actions: bool) -> np.ndarray:
    """Search-space rows [M, D] of the sequences ask() returned."""
    if tie_actions:
        return actions[:, 0, :].astype(np.float64)
    return actions.reshape(actions.shape[0], -1).astype(np.float64)


def reference_elites(scores: np.ndarray, k: int) -> np.ndarray:
    """Top-k indices, best first: descending score, NaN last, ties by index."""
    scores = np.asarray(scores, dtype=np.float64)
    nan = np.isnan(scores)
    key = np.where(nan, 0.0, -scores)
    # lexsort: last key is primary -> (is_nan, -score, index)
    order = np.lexsort((np.arange(len(scores)), key, nan))
    return order[:k]


def reference_refit(samples, scores, k, min_std, full, momentum=0.0, old_mean=None, old_cov=None):
    """Plain-numpy CEM refit: elite mean and biased (1/K) covariance, momentum blend, std floor."""
    elites = samples[reference_elites(scores, k)]
    mean = elites.mean(axis=0)
    dev = elites - mean
    cov = dev.T @ dev / k
    if momentum:
        mean = momentum * old_mean + (1 - momentum) * mean
        if full:
            cov = momentum * old_cov + (1 - momentum) * cov
        else:
            std = momentum * np.sqrt(np.diag(old_cov)) + (1 - momentum) * np.sqrt(np.diag(cov))
            cov = np.diag(std**2)
    if full:
        d = np.diag(cov).copy()
        cov[np.diag_indices_from(cov)] = np.maximum(d, min_std**2)
    else:
        cov = np.diag(np.maximum(np.sqrt(np.diag(cov)), min_std) ** 2)
    return mean, cov


def search_mean(planner: CEMPlanner) -> np.ndarray:
    m = planner.mean.astype(np.float64)
    return m[0] if planner.tie_actions else m.reshape(-1)


def quadratic(target):
    target = np.asarray(target, dtype=np.float64)

    def objective(actions):
        return -np.sum((actions.astype(np.float64) - target) ** 2, axis=(1, 2))

    return objective


def rosenbrock(actions):
    x = actions.reshape(actions.shape[0], -1).astype(np.float64)
    return -np.sum(100.0 * (x[:, 1:] - x[:, :-1] ** 2) ** 2 + (1.0 - x[:, :-1]) ** 2, axis=1)


# ------------------------------------------------------------------------ reference match


@pytest.mark.parametrize("covariance", ["full", "diag"])
@pytest.mark.parametrize("tie_actions", [True, False])
@pytest.mark.parametrize("momentum", [0.0, 0.6])
def test_refit_matches_numpy_reference(covariance, tie_actions, momentum):
    rng = np.random.default_rng(3)
    p = CEMPlanner(action_dim=2, horizon=3, low=[-1, -2], high=[1, 0.5], samples=30, elites=7,
                   tie_actions=tie_actions, seed=11, covariance=covariance, min_std=0.05,
                   momentum=momentum)
    full = covariance == "full"
    for round_ in range(6):
        old_mean, old_cov = search_mean(p), p.covariance
        actions = p.ask()
        x = flat_samples(actions, tie_actions)
        scores = rng.normal(size=len(x))
        scores[rng.choice(len(x), size=4, replace=False)] = np.nan
        p.tell(scores)
        mean, cov = reference_refit(x, scores, 7, 0.05, full, momentum, old_mean, old_cov)
        # mean is exposed as float32; covariance as float64
        np.testing.assert_allclose(search_mean(p), mean, rtol=0, atol=1e-6)
        np.testing.assert_allclose(p.covariance, cov, rtol=1e-9, atol=1e-12)
        if not full:
            assert np.count_nonzero(p.covariance - np.diag(np.diag(p.covariance))) == 0


def test_tell_with_explicit_elites_matches_reference():
    p = CEMPlanner(action_dim=1, horizon=2, tie_actions=False, seed=1, min_std=0.0)
    actions = p.ask(samples=12)
    x = flat_samples(actions, False)
    scores = np.linspace(0.0, 1.0, 12)[::-1].copy()  # sample 0 best
    p.tell(scores, elites=3)
    mean, cov = reference_refit(x, scores, 3, 0.0, True)
    np.testing.assert_allclose(search_mean(p), mean, atol=1e-6)
    np.testing.assert_allclose(p.covariance, cov, rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("covariance", ["full", "diag"])
def test_samples_follow_the_fitted_gaussian(covariance):
    """With bounds far away, ask() draws from N(mean, covariance) of the search space."""
    p = CEMPlanner(action_dim=2, horizon=2, low=[-100, -100], high=[100, 100], samples=20,
                   elites=10, tie_actions=False, seed=5, covariance=covariance, min_std=0.0,
                   init_std=1.0)
    actions = p.ask()
    x = flat_samples(actions, False)
    # correlated elites: a strongly non-diagonal fit for the full case
    x_scores = x[:, 0] + x[:, 1] + 0.5 * x[:, 2]
    p.tell(x_scores)
    mean, cov = search_mean(p), p.covariance
    draws = flat_samples(p.ask(samples=40000), False)
    np.testing.assert_allclose(draws.mean(axis=0), mean, atol=0.05 * np.sqrt(cov.diagonal().max()) + 1e-3)
    emp = np.cov(draws.T, bias=True)
    np.testing.assert_allclose(emp, cov, atol=0.05 * cov.diagonal().max())


# -------------------------------------------------------------------------- convergence


@pytest.mark.parametrize(
    "tie_actions, covariance, target",
    [
        # the second action's optimum lies outside the bounds: the answer is on the bound
        (True, "full", [0.3, 1.7]),
        (True, "diag", [0.3, 1.7]),
        (False, "diag", [0.3, 1.7]),
        # a full covariance fitted to samples piled up on a bound degenerates (the numpy
        # reference does the same), so the untied full case has an interior optimum
        (False, "full", [0.3, -0.6]),
    ],
)
def test_converges_on_bounded_quadratic(tie_actions, covariance, target):
    target = np.array(target)
    optimum = np.clip(target, -1, 1)
    p = CEMPlanner(action_dim=2, horizon=3, low=[-1, -1], high=[1, 1], samples=200, elites=40,
                   iterations=25, tie_actions=tie_actions, seed=2, covariance=covariance)
    actions, score = p.plan(quadratic(target))
    assert actions.shape == (3, 2) and actions.dtype == np.float32
    np.testing.assert_allclose(actions, np.tile(optimum, (3, 1)), atol=0.02)
    assert score == pytest.approx(-3 * np.sum((optimum - target) ** 2), abs=0.01)
    np.testing.assert_allclose(p.mean, np.tile(optimum, (3, 1)), atol=0.03)


@pytest.mark.parametrize("covariance", ["full", "diag"])
def test_converges_on_rosenbrock_3d(covariance):
    p = CEMPlanner(action_dim=1, horizon=3, low=[-2], high=[2], samples=500, elites=50,
                   iterations=600, tie_actions=False, seed=0, covariance=covariance, min_std=0.01)
    actions, score = p.plan(rosenbrock)
    assert score > -2e-3
    np.testing.assert_allclose(actions.reshape(-1), 1.0, atol=0.05)


def test_converges_on_rosenbrock_6d_untied():
    # H*A = 6 search dimensions; 6-D Rosenbrock also has a local minimum near x0 = -1 (f ~ 3.7)
    p = CEMPlanner(action_dim=2, horizon=3, low=[-2, -2], high=[2, 2], samples=500, elites=50,
                   iterations=1000, tie_actions=False, seed=0, covariance="full", min_std=0.01)
    actions, score = p.plan(rosenbrock)
    assert score > -0.01
    np.testing.assert_allclose(actions.reshape(-1), 1.0, atol=0.15)


# ---------------------------------------------------------------------- structural checks


@pytest.mark.parametrize("tie_actions", [True, False])
@pytest.mark.parametrize("covariance", ["full", "diag"])
def test_bounds_always_hold(tie_actions, covariance):
    low = np.array([-0.3, 0.1, -5.0])
    high = np.array([0.2, 0.1000001, -4.0])
    p = CEMPlanner(action_dim=3, horizon=6, low=low, high=high, samples=200, elites=20,
                   tie_actions=tie_actions, seed=4, covariance=covariance, init_std=10.0,
                   noise_beta=0.0 if tie_actions else 1.5, keep_elites=0.3)
    rng = np.random.default_rng(0)
    for step in range(8):
        actions = p.ask()
        assert actions.dtype == np.float32
        assert np.all(actions >= low.astype(np.float32)) and np.all(actions <= high)
        assert np.all(actions >= low) and np.all(actions <= high)
        p.tell(rng.normal(size=len(actions)) - np.abs(actions).sum(axis=(1, 2)))
        if step % 3 == 2:
            p.shift()
    best, _ = p.best()
    assert np.all(best >= low) and np.all(best <= high)
    m = p.mean
    assert np.all(m >= low - 1e-6) and np.all(m <= high + 1e-6)


def test_tied_actions_repeat_over_the_horizon_untied_do_not():
    tied = CEMPlanner(action_dim=2, horizon=4, seed=0).ask()
    assert tied.shape == (40, 4, 2)
    assert np.all(tied == tied[:, :1, :])
    untied = CEMPlanner(action_dim=2, horizon=4, tie_actions=False, seed=0).ask()
    assert untied.shape == (40, 4, 2)
    assert not np.all(untied == untied[:, :1, :])
    assert CEMPlanner(action_dim=2, horizon=4).dim == 2
    assert CEMPlanner(action_dim=2, horizon=4, tie_actions=False).dim == 8


def test_same_seed_same_samples_different_seed_differs():
    def run(seed):
        p = CEMPlanner(action_dim=2, horizon=3, tie_actions=False, seed=seed, noise_beta=1.0,
                       keep_elites=0.2)
        out = []
        for _ in range(3):
            a = p.ask()
            out.append(a)
            p.tell(-np.abs(a).sum(axis=(1, 2)))
        return np.stack(out)

    np.testing.assert_array_equal(run(7), run(7))
    assert not np.array_equal(run(7), run(8))


def test_reset_restores_initial_state_and_reseeds():
    fresh = CEMPlanner(action_dim=2, horizon=3, low=[-1, 0], high=[3, 2], seed=9)
    p = CEMPlanner(action_dim=2, horizon=3, low=[-1, 0], high=[3, 2], seed=9)
    first = p.ask()
    p.tell(first.sum(axis=(1, 2)))
    assert p.best() is not None and p.iteration == 1
    p.reset()  # keeps the random stream: new samples
    np.testing.assert_array_equal(p.mean, np.tile([1.0, 1.0], (3, 1)))
    np.testing.assert_array_equal(p.covariance, fresh.covariance)
    np.testing.assert_array_equal(fresh.covariance, np.diag([2.0**2, 1.0**2]))  # (high-low)/2
    assert p.best() is None and p.iteration == 0 and not p.pending
    assert not np.array_equal(p.ask(), first)
    p.reset(seed=9)  # reseeded: exactly a fresh planner
    np.testing.assert_array_equal(p.ask(), first)
    with pytest.raises(ValueError, match="ask"):
        p.reset()
        p.tell(np.zeros(40))


def test_shift_moves_the_mean_one_step():
    p = CEMPlanner(action_dim=2, horizon=4, tie_actions=False, seed=0, init_std=0.4,
                   covariance="diag")
    target = np.array([[0.1, -0.2], [0.3, 0.4], [-0.5, 0.6], [0.7, -0.8]])
    p.plan(quadratic(target), iterations=20, samples=200, elites=20)
    before = p.mean.copy()
    np.testing.assert_allclose(before, target, atol=0.05)
    p.shift()
    np.testing.assert_array_equal(p.mean, np.concatenate([before[1:], before[-1:]]))
    np.testing.assert_array_equal(p.covariance, np.eye(8) * 0.4**2)
    assert p.best() is None and p.iteration == 0
    with pytest.raises(ValueError):
        p.tell(np.zeros(40))
    # tied: the mean (one action) is unchanged by a shift
    t = CEMPlanner(action_dim=2, horizon=3, seed=0)
    t.plan(quadratic([0.5, 0.5]))
    m = t.mean.copy()
    t.shift()
    np.testing.assert_array_equal(t.mean, m)


def test_nan_scores_rank_last_and_never_become_best():
    p = CEMPlanner(action_dim=1, horizon=1, seed=0, samples=10, elites=3, min_std=0.0)
    a = p.ask()
    x = flat_samples(a, True)[:, 0]
    scores = np.full(10, np.nan)
    scores[[2, 5, 7, 8]] = [1.0, 4.0, -3.0, 2.0]
    p.tell(scores)
    np.testing.assert_allclose(p.mean[0, 0], x[[5, 8, 2]].mean(), atol=1e-6)
    best, score = p.best()
    assert score == 4.0 and best[0, 0] == a[5, 0, 0]
    # fewer finite than elites: the NaN-scored fill in after every finite one
    a = p.ask()
    x = flat_samples(a, True)[:, 0]
    scores = np.full(10, np.nan)
    scores[6] = -1.0
    p.tell(scores)
    np.testing.assert_allclose(p.mean[0, 0], x[[6, 0, 1]].mean(), atol=1e-6)
    assert p.best()[1] == 4.0
    # all NaN: nothing becomes best; plan falls back to the mean with a NaN score
    q = CEMPlanner(action_dim=2, horizon=3, seed=0)
    q.ask()
    q.tell(np.full(40, np.nan))
    assert q.best() is None
    actions, score = q.plan(lambda acts: np.full(len(acts), np.nan))
    assert np.isnan(score) and actions.shape == (3, 2)
    np.testing.assert_array_equal(actions, q.mean)


def test_best_is_kept_across_iterations():
    p = CEMPlanner(action_dim=2, horizon=3, tie_actions=False, seed=0)
    a = p.ask()
    scores = np.zeros(40)
    scores[13] = 100.0
    p.tell(scores)
    for _ in range(5):
        b = p.ask()
        p.tell(np.full(len(b), 50.0))
    best, score = p.best()
    assert score == 100.0
    np.testing.assert_array_equal(best, a[13])
    a2, s2 = p.plan(lambda acts: np.full(len(acts), 60.0), iterations=2)
    assert s2 == 100.0
    np.testing.assert_array_equal(a2, a[13])


# ---------------------------------------------------------------------------- iCEM options


def lag1_autocorrelation(actions: np.ndarray, mean: np.ndarray) -> float:
    dev = actions.astype(np.float64) - mean
    return float(np.sum(dev[:, 1:] * dev[:, :-1]) / np.sum(dev[:, :-1] ** 2))


@pytest.mark.parametrize("covariance", ["full", "diag"])
def test_coloured_noise_raises_lag1_autocorrelation(covariance):
    def rho(beta):
        p = CEMPlanner(action_dim=2, horizon=20, low=[-50, -50], high=[50, 50], samples=4000,
                       elites=10, tie_actions=False, seed=1, covariance=covariance,
                       init_std=1.0, noise_beta=beta)
        a = p.ask()
        # marginal variance stays the initial one whatever beta
        np.testing.assert_allclose(a.astype(np.float64).var(axis=0), 1.0, rtol=0.12)
        return lag1_autocorrelation(a, p.mean.astype(np.float64))

    white, pink, red = rho(0.0), rho(1.0), rho(2.0)
    assert abs(white) < 0.05
    assert 0.2 < pink < red
    assert red > 0.6


def test_keep_elites_reinjects_previous_elites():
    p = CEMPlanner(action_dim=2, horizon=3, tie_actions=False, seed=0, samples=40, elites=10,
                   keep_elites=0.5)
    a = p.ask()
    scores = np.random.default_rng(0).normal(size=40)
    p.tell(scores)
    kept = a[reference_elites(scores, 5)]
    b = p.ask()
    assert b.shape == (40, 3, 2)
    np.testing.assert_array_equal(b[:5], kept)
    # the other rows are fresh draws
    assert not any(np.array_equal(b[5 + i], a[j]) for i in range(35) for j in range(40))
    # and a shift moves kept elites one step in time
    p.tell(np.arange(40, dtype=np.float64))  # the last 5 rows are the elites kept now
    kept = b[[39, 38, 37, 36, 35]]
    p.shift()
    c = p.ask()
    np.testing.assert_array_equal(c[:5], np.concatenate([kept[:, 1:], kept[:, -1:]], axis=1))
    # off by default: nothing re-injected
    q = CEMPlanner(action_dim=2, horizon=3, tie_actions=False, seed=0)
    qa = q.ask()
    q.tell(scores)
    qb = q.ask()
    assert not any(np.array_equal(qb[i], qa[j]) for i in range(40) for j in range(40))


def test_population_decay_shrinks_ask_size():
    p = CEMPlanner(action_dim=2, horizon=3, samples=40, elites=5, population_decay=0.5, seed=0)
    sizes = []
    for _ in range(5):
        assert p.population == 40 * 0.5 ** len(sizes) or p.population == 10
        a = p.ask()
        sizes.append(len(a))
        p.tell(np.zeros(len(a)))
    assert sizes == [40, 20, 10, 10, 10]  # floor: 2 * elites
    p.shift()
    assert len(p.ask()) == 40
    p.tell(np.zeros(40))
    assert len(p.ask(samples=30)) == 15
    q = CEMPlanner(action_dim=2, horizon=3, samples=40, elites=5, seed=0)
    for _ in range(3):
        a = q.ask()
        assert len(a) == 40
        q.tell(np.zeros(40))


def test_momentum_slows_mean_movement():
    def first_step(momentum):
        p = CEMPlanner(action_dim=2, horizon=3, seed=3, momentum=momentum)
        start = p.mean.astype(np.float64)
        a = p.ask()
        p.tell(quadratic([0.9, -0.9])(a))
        return start, p.mean.astype(np.float64), a

    s0, m0, a0 = first_step(0.0)
    s1, m1, a1 = first_step(0.75)
    np.testing.assert_array_equal(a0, a1)  # same seed, same first samples
    np.testing.assert_allclose(m1 - s1, 0.25 * (m0 - s0), atol=1e-6)
    assert np.linalg.norm(m1 - s1) < np.linalg.norm(m0 - s0)


# ----------------------------------------------------------------------------------- plan


def test_plan_follows_the_papers_schedule():
    calls = []

    def objective(actions):
        calls.append(actions.shape)
        return quadratic([0.2, -0.4])(actions)

    p = CEMPlanner(action_dim=2, horizon=3, low=[-1, -1], high=[1, 1], samples=40, elites=10,
                   iterations=4, seed=0)
    actions, score = p.plan(objective)
    assert calls == [(40, 3, 2)] * 4
    p.shift()
    calls.clear()
    actions, score = p.plan(objective, iterations=1, samples=20)
    assert calls == [(20, 3, 2)]
    assert np.isfinite(score) and actions.shape == (3, 2)


def test_plan_propagates_objective_errors():
    p = CEMPlanner(action_dim=2, horizon=3, seed=0)

    def boom(actions):
        raise RuntimeError("model failed")

    with pytest.raises(RuntimeError, match="model failed"):
        p.plan(boom)
    with pytest.raises(ValueError, match="objective"):
        p.plan(lambda a: np.zeros(len(a) - 1))
    with pytest.raises(ValueError, match="objective"):
        p.plan(lambda a: np.zeros((len(a), 1)))
    with pytest.raises(TypeError, match="objective"):
        p.plan(lambda a: np.array(["x"] * len(a)))
    with pytest.raises(TypeError, match="objective"):
        p.plan(lambda a: None)
    with pytest.raises(TypeError, match="objective"):
        p.plan(42)
    # lists, float32 arrays and torch tensors are accepted
    p.plan(lambda a: [0.0] * len(a), iterations=1)
    p.plan(lambda a: np.zeros(len(a), dtype=np.float32), iterations=1)
    import torch  # a project dependency: the video model returns tensors
    actions, score = p.plan(lambda a: -torch.from_numpy(a).square().sum(dim=(1, 2)), iterations=2)
    assert np.isfinite(score)


def test_ask_tell_accessors():
    p = CEMPlanner(action_dim=2, horizon=3, seed=0, covariance="diag", init_std=[0.5, 0.25])
    assert p.mean.shape == (3, 2) and p.mean.dtype == np.float32
    np.testing.assert_allclose(p.std, np.tile([0.5, 0.25], (3, 1)))
    assert p.covariance.shape == (2, 2) and p.covariance.dtype == np.float64
    assert p.covariance_kind == "diag"
    assert (p.samples, p.elites, p.iterations, p.horizon, p.action_dim) == (40, 10, 4, 3, 2)
    assert p.low == [-1.0, -1.0] and p.high == [1.0, 1.0]
    assert not p.pending
    p.ask()
    assert p.pending
    p.tell(np.zeros(40, dtype=np.float32))
    assert not p.pending and p.iteration == 1
    assert "CEMPlanner(" in repr(p)
