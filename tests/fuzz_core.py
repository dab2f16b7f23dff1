"""Property-based fuzz of the five Rust entry points (propagate_cdna, propagate_dense,
score_cdna, score_dense, CEMPlanner). Not collected by pytest directly: test_core_fuzz.py
runs it in a child process, so an abort or segfault fails that test instead of killing
the test session.

Each example draws a valid case (shapes, memory layouts: C/Fortran/negative-stride/
strided/read-only, values, options) and at most one mutation whose expected exception is
known. Properties:
- a mutated case raises exactly the expected ValueError/TypeError, never anything else;
- a valid case returns results of the documented shape and dtype; probability-like inputs
  (normalised kernels, softmax masks, bounded weights) give finite results equal to a
  float64 numpy reference written from the formulas in _core.pyi; wild but finite inputs
  (negative, huge, tiny) give maps within a rigorous float32 error bound of the reference;
- CEMPlanner: samples inside the bounds with the documented population size, the refit
  equal to the elite mean/covariance of a numpy ranking (NaN last, ties by index), the
  best equal to the best non-NaN score told, shift/reset as documented.
The example budget is fixed and derandomized (deterministic, well under 60 s).
"""
from __future__ import annotations

import math

import numpy as np
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

import vfmpc
from reference_maps import initial_maps

FUZZ = settings(max_examples=500, deadline=None, derandomize=True, database=None,
                suppress_health_check=list(HealthCheck))
F32_MAX = float(np.finfo(np.float32).max)


# --- float64 numpy references -------------------------------------------------------------

def neighbourhood(x: np.ndarray, k: int) -> np.ndarray:
    """[..., h, w] -> [..., k, k, h, w]: entry (i, j) at (y, x) is x(y+i-r, x+j-r), 0 outside."""
    r = k // 2
    h, w = x.shape[-2:]
    padded = np.pad(x, [(0, 0)] * (x.ndim - 2) + [(r, r), (r, r)])
    return np.stack([np.stack([padded[..., i:i + h, j:j + w] for j in range(k)], -3) for i in range(k)], -4)


def ref_cdna_steps(kernels, masks, pixels):
    m, steps, c, k, _ = kernels.shape
    h, w = masks.shape[-2:]
    x = np.broadcast_to(initial_maps(pixels, h, w), (m, len(pixels), h, w)).astype(np.float64)
    kern, mask = kernels.astype(np.float64), masks.astype(np.float64)
    out = []
    for t in range(steps):
        taps = neighbourhood(x, k)  # [M, P, k, k, h, w]
        conv = np.einsum("mcij,mpijyx->mpcyx", kern[:, t], taps)
        x = mask[:, None, t, 0] * x + np.einsum("mcyx,mpcyx->mpyx", mask[:, t, 1:], conv)
        out.append(x)
    return out


def ref_dense_steps(flows, pixels):
    m, steps, h, w, k, _ = flows.shape
    x = np.broadcast_to(initial_maps(pixels, h, w), (m, len(pixels), h, w)).astype(np.float64)
    f = flows.astype(np.float64)
    out = []
    for t in range(steps):
        x = np.einsum("myxij,mpijyx->mpyx", f[:, t], neighbourhood(x, k))
        out.append(x)
    return out


def ref_scores(step_maps, goals, cost, eps, goal_sigma, pixel_weights, step_weights):
    m, n_pix, h, w = step_maps[0].shape
    steps = len(step_maps)
    pw = np.ones(n_pix) if pixel_weights is None else np.asarray(pixel_weights, float)
    sw = np.eye(steps)[-1] if step_weights is None else np.asarray(step_weights, float)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    total = np.zeros(m)
    for t, maps in enumerate(step_maps):
        for p, (gr, gc) in enumerate(goals):
            if sw[t] * pw[p] == 0:
                continue
            d2 = (yy - gr) ** 2 + (xx - gc) ** 2
            if cost == "distance":
                mass = maps[:, p].sum((1, 2))
                expected = (maps[:, p] * np.sqrt(d2)).sum((1, 2))
                safe = np.where(mass > 0, mass, 1.0)
                c = -np.where(mass > 0, expected / safe, math.hypot(h - 1, w - 1))
            else:
                if goal_sigma > 0:
                    with np.errstate(over="ignore", invalid="ignore"):
                        inv = 1.0 / (2.0 * goal_sigma * goal_sigma)
                        weight = np.where(d2 == 0, 1.0, np.exp(-d2 * inv))
                else:
                    weight = initial_maps(np.array([[gr, gc]]), h, w)[0]
                c = np.log((maps[:, p] * weight).sum((1, 2)) + eps)
            total += sw[t] * pw[p] * c
    return total


# --- drawing flow cases ----------------------------------------------------------------

def mutation_of(draw, mutations: dict) -> str:
    """Half the cases stay valid; the others get one mutation."""
    if draw(st.booleans()):
        return "none"
    return draw(st.sampled_from(sorted(set(mutations) - {"none"})))


def with_layout(array: np.ndarray, layout: str) -> np.ndarray:
    """The same values in another memory layout."""
    if layout == "fortran":
        return np.asfortranarray(array)
    if layout == "reversed" and array.ndim:
        return np.ascontiguousarray(array[::-1])[::-1]  # negative stride on axis 0
    if layout == "strided":
        wide = np.zeros(array.shape[:-1] + (2 * array.shape[-1],), array.dtype)
        wide[..., ::2] = array
        return wide[..., ::2]
    if layout == "readonly":
        array = array.copy()
        array.setflags(write=False)
    return array


def points(draw, n: int, h: int, w: int) -> np.ndarray:
    rows = [draw(st.sampled_from([0.0, 0.25, 0.5, 1.0])) * (h - 1) for _ in range(n)]
    cols = [draw(st.sampled_from([0.0, 0.3, 0.5, 1.0])) * (w - 1) for _ in range(n)]
    return np.array([rows, cols]).T


def one_hot(rng: np.random.Generator, shape, n: int) -> np.ndarray:
    """float32 `shape + (n,)`, one 1 along the last axis at a random place."""
    return np.eye(n, dtype=np.float32)[rng.integers(n, size=shape)]


def wild_values(rng: np.random.Generator, shape, scale: float) -> np.ndarray:
    return (rng.normal(size=shape) * scale).astype(np.float32)


FLOW_MUTATIONS = {
    # name: expected exception
    "none": None, "dtype float64": TypeError, "dtype float16": TypeError, "dtype int32": TypeError,
    "list": TypeError, "even k": ValueError, "zero steps": ValueError, "nan in operator": ValueError,
    "inf in operator": ValueError, "pixel outside": ValueError, "pixel nan": ValueError,
    "pixels bool": TypeError, "goal count": ValueError, "cost bogus": ValueError, "cost int": TypeError,
    "eps zero": ValueError, "eps huge int": ValueError, "eps nan": ValueError, "eps str": TypeError,
    "sigma negative": ValueError, "sigma huge int": ValueError, "sigma with distance": ValueError,
    "pixel weights length": ValueError, "step weights negative": ValueError, "step weights nan": ValueError,
    "channel mismatch": ValueError,
}


@st.composite
def flow_cases(draw, dense: bool):
    m = draw(st.integers(0, 11))
    steps, k = draw(st.integers(1, 4)), draw(st.sampled_from([1, 3, 5]))
    c = draw(st.integers(1, 3))
    h, w = draw(st.integers(1, 9)), draw(st.integers(1, 9))
    n_pix = draw(st.integers(1, 3))
    kind = draw(st.sampled_from(["prob", "prob", "onehot", "wild"]))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    if kind == "onehot":
        # Each kernel moves all mass by one offset and each position keeps one channel:
        # probability moves exactly and may leave the image (exact zeros, empty maps).
        if dense:
            operator = [one_hot(rng, (m, steps, h, w), k * k).reshape(m, steps, h, w, k, k)]
        else:
            operator = [one_hot(rng, (m, steps, c), k * k).reshape(m, steps, c, k, k),
                        np.moveaxis(one_hot(rng, (m, steps, h, w), c + 1), -1, 2)]
        kind = "prob"
    elif kind == "prob":
        if dense:
            flows = rng.random((m, steps, h, w, k, k)) + 0.01
            operator = [(flows / flows.sum((-1, -2), keepdims=True)).astype(np.float32)]
        else:
            kernels = rng.random((m, steps, c, k, k)) + 0.01
            logits = rng.normal(size=(m, steps, c + 1, h, w))
            masks = np.exp(logits) / np.exp(logits).sum(2, keepdims=True)
            operator = [(kernels / kernels.sum((-1, -2), keepdims=True)).astype(np.float32), masks.astype(np.float32)]
    else:
        scale = draw(st.sampled_from([1e-30, 1.0, 1e10, 1e30]))
        shapes = [(m, steps, h, w, k, k)] if dense else [(m, steps, c, k, k), (m, steps, c + 1, h, w)]
        operator = [wild_values(rng, s, scale) for s in shapes]
    pixels, goals = points(draw, n_pix, h, w), points(draw, n_pix, h, w)
    cost = draw(st.sampled_from(["logprob", "logprob", "distance"]))
    options = dict(
        cost=cost,
        eps=draw(st.sampled_from([1e-12, 1e-6, 1.0, 5e-324, 1e300])),
        goal_sigma=0.0 if cost == "distance" else draw(st.sampled_from([0.0, 0.0, 0.7, 3.0, 1e-160, 1e200])),
        pixel_weights=draw(st.sampled_from([None, "random"])),
        step_weights=draw(st.sampled_from([None, "random", "zeros"])),
    )
    if options["pixel_weights"] == "random":
        options["pixel_weights"] = list(rng.random(n_pix) * draw(st.sampled_from([1.0, 1e6])))
    if options["step_weights"] == "random":
        options["step_weights"] = rng.random(steps)
    elif options["step_weights"] == "zeros":
        options["step_weights"] = np.zeros(steps)
    layouts = [draw(st.sampled_from(["c", "c", "fortran", "reversed", "strided", "readonly"])) for _ in operator]
    mutation = mutation_of(draw, FLOW_MUTATIONS)
    return dict(dense=dense, operator=operator, layouts=layouts, pixels=pixels, goals=goals, options=options,
                kind=kind, mutation=mutation, m=m, h=h, w=w, rng=rng)


def apply_mutation(case) -> type[Exception] | None:
    """Mutates `case` in place; returns the exception it must raise (None: valid)."""
    name, op, opts = case["mutation"], case["operator"], case["options"]
    expected = FLOW_MUTATIONS[name]
    m, h, w, rng = case["m"], case["h"], case["w"], case["rng"]
    if name.startswith("dtype"):
        op[0] = op[0].astype(name.split()[1])
    elif name == "list":
        op[-1] = op[-1].tolist()
    elif name == "even k":
        op[0] = np.ones(op[0].shape[:-2] + (2, 2), np.float32)
    elif name == "zero steps":
        for i in range(len(op)):
            op[i] = op[i][:, :0]
    elif name in ("nan in operator", "inf in operator"):
        if m == 0:
            return None  # nothing is read: an empty, valid call
        bad = np.nan if name.startswith("nan") else -np.inf
        s = rng.integers(m)
        row, col = (int(math.floor(v)) for v in case["pixels"][0])
        if case["dense"]:  # the centre tap at the start pixel is read at step 0
            r = op[0].shape[-1] // 2
            op[0] = op[0].copy()
            op[0][s, 0, row, col, r, r] = bad
        else:  # every mask channel at the start pixel is read at step 0
            op[1] = op[1].copy()
            op[1][s, 0, rng.integers(op[1].shape[2]), row, col] = bad
    elif name == "channel mismatch":
        if case["dense"]:
            op[0] = op[0][..., :0]  # k x 0: not square
        else:
            op[1] = op[1][:, :, :-1]
    elif name == "pixel outside":
        case["pixels"] = case["pixels"].copy()
        axis = int(rng.integers(2))
        case["pixels"][-1, axis] = [-0.5, (h, w)[axis] - 0.5][rng.integers(2)]
    elif name == "pixel nan":
        case["pixels"] = case["pixels"].copy()
        case["pixels"][0, 1] = np.nan
    elif name == "pixels bool":
        case["pixels"] = np.ones_like(case["pixels"], dtype=bool)
    elif name == "goal count":
        case["goals"] = np.concatenate([case["goals"], case["goals"][:1]])
    elif name == "cost bogus":
        opts["cost"] = "l2"
    elif name == "cost int":
        opts["cost"] = 3
    elif name == "eps zero":
        opts["eps"] = 0.0
    elif name == "eps huge int":
        opts["eps"] = 10**400
    elif name == "eps nan":
        opts["eps"] = float("nan")
    elif name == "eps str":
        opts["eps"] = "small"
    elif name == "sigma negative":
        opts["goal_sigma"] = -1.0
    elif name == "sigma huge int":
        opts["goal_sigma"] = 10**400
    elif name == "sigma with distance":
        opts.update(cost="distance", goal_sigma=1.0)
    elif name == "pixel weights length":
        opts["pixel_weights"] = [1.0] * (len(case["pixels"]) + 1)
    elif name == "step weights negative":
        opts["step_weights"] = -np.ones(op[0].shape[1])
    elif name == "step weights nan":
        opts["step_weights"] = np.full(op[0].shape[1], np.nan)
    return expected


def call_both(case):
    op = [with_layout(a, lay) if isinstance(a, np.ndarray) else a for a, lay in zip(case["operator"], case["layouts"])]
    if case["dense"]:
        maps = vfmpc.propagate_dense(op[0], case["pixels"])
        scores = vfmpc.score_dense(op[0], case["pixels"], case["goals"], **case["options"])
    else:
        maps = vfmpc.propagate_cdna(op[0], op[1], case["pixels"])
        scores = vfmpc.score_cdna(op[0], op[1], case["pixels"], case["goals"], **case["options"])
    return maps, scores


def check_flow_case(case):
    expected = apply_mutation(case)
    # Propagation ignores the scoring options: their mutations only concern the scores.
    if expected is not None:
        try:
            call_both(case)
        except expected:
            event(f"rejected: {expected.__name__}")
            return
        except Exception as error:  # noqa: BLE001 - the wrong type is the failure
            raise AssertionError(f"{case['mutation']}: expected {expected.__name__}, got {error!r}") from error
        raise AssertionError(f"{case['mutation']}: expected {expected.__name__}, got a result")
    maps, scores = call_both(case)
    m, n_pix, h, w = case["m"], len(case["pixels"]), case["h"], case["w"]
    assert maps.shape == (m, n_pix, h, w) and maps.dtype == np.float32
    assert scores.shape == (m,) and scores.dtype == np.float64
    if m == 0:
        event("computed: M = 0")
        return
    event(f"computed: {case['kind']}")
    op = case["operator"]
    steps = ref_dense_steps(op[0], case["pixels"]) if case["dense"] else ref_cdna_steps(op[0], op[1], case["pixels"])
    if case["kind"] == "prob":
        assert np.isfinite(maps).all() and np.isfinite(scores).all(), case["options"]
        np.testing.assert_allclose(maps, steps[-1], rtol=1e-4, atol=1e-6)
        want = ref_scores(steps, case["goals"], **case["options"])
        np.testing.assert_allclose(scores, want, rtol=1e-4, atol=1e-4)
        return
    # Wild values: float32 rounding of every product and sum is bounded by the propagation
    # of the absolute values (same number of terms); compare where that bound is in range.
    abs_op = [np.abs(a) for a in op]
    bound = ref_dense_steps(abs_op[0], case["pixels"]) if case["dense"] else ref_cdna_steps(abs_op[0], abs_op[1], case["pixels"])
    bound = bound[-1]
    in_range = bound < 1e30
    err = np.abs(maps.astype(np.float64) - steps[-1])
    assert (err[in_range] <= 1e-4 * bound[in_range] + 1e-37).all()


@FUZZ
@given(flow_cases(dense=False))
def test_cdna_entry_points(case):
    check_flow_case(case)


@FUZZ
@given(flow_cases(dense=True))
def test_dense_entry_points(case):
    check_flow_case(case)


# --- CEMPlanner ------------------------------------------------------------------------

CEM_MUTATIONS = {
    "none": (None, None), "action_dim 0": ("action_dim", 0), "action_dim huge": ("action_dim", 10**30),
    "action_dim str": ("action_dim", "2"), "horizon 0": ("horizon", 0), "horizon 4097": ("horizon", 4097),
    "horizon float": ("horizon", 1.0), "samples 0": ("samples", 0), "samples huge": ("samples", 10**30),
    "samples float": ("samples", 3.5), "elites 0": ("elites", 0), "elites > samples": ("elites", None),
    "iterations 0": ("iterations", 0), "iterations 1001": ("iterations", 1001),
    "iterations huge": ("iterations", 10**30), "low length": ("low", None), "high nan": ("high", None),
    "high beyond float32": ("high", None), "low > high": ("low", None), "low str": ("low", "ab"),
    "seed negative": ("seed", -1), "seed 2**64": ("seed", 2**64), "seed str": ("seed", "zero"),
    "covariance bogus": ("covariance", "spherical"), "covariance int": ("covariance", 3),
    "tie_actions None": ("tie_actions", None), "init_std negative": ("init_std", -0.5),
    "init_std nan": ("init_std", float("nan")), "init_std huge": ("init_std", 1e39),
    "min_std inf": ("min_std", float("inf")), "min_std negative": ("min_std", -1.0),
    "noise_beta tied": ("noise_beta", None), "noise_beta negative": ("noise_beta", -1.0),
    "keep_elites 1.5": ("keep_elites", 1.5), "keep_elites nan": ("keep_elites", float("nan")),
    "population_decay 0": ("population_decay", 0.0), "population_decay > 1": ("population_decay", 1.5),
    "momentum 1": ("momentum", 1.0), "momentum huge int": ("momentum", 10**400),
}
TYPE_ERRORS = {"action_dim str", "horizon float", "samples float", "low str", "seed str", "covariance int",
               "tie_actions None"}


@st.composite
def planner_configs(draw):
    a, h = draw(st.integers(1, 3)), draw(st.integers(1, 5))
    samples = draw(st.integers(1, 40))
    tied = draw(st.booleans())
    scale = draw(st.sampled_from([1.0, 0.1, 1e3, 1e30, F32_MAX]))
    low = [-scale * draw(st.sampled_from([1.0, 0.5, 0.0])) for _ in range(a)]
    high = [lo + scale * draw(st.sampled_from([0.0, 1.0, 2.0])) if lo + scale * 2 <= F32_MAX else -lo for lo in low]
    cfg = dict(
        action_dim=a, horizon=h, low=low, high=high, samples=samples, elites=draw(st.integers(1, samples)),
        iterations=draw(st.integers(1, 3)), tie_actions=tied, seed=draw(st.sampled_from([0, 1, 2**64 - 1, None])),
        covariance=draw(st.sampled_from(["full", "diag"])),
        init_std=draw(st.sampled_from([None, None, 0.0, 0.5, [0.3] * a])),
        min_std=draw(st.sampled_from([1e-3, 0.0, 0.1])),
        noise_beta=0.0 if tied else draw(st.sampled_from([0.0, 0.0, 1.0, 2.5])),
        keep_elites=draw(st.sampled_from([0.0, 0.0, 0.5, 1.0])),
        population_decay=draw(st.sampled_from([1.0, 1.0, 0.7, 0.3])),
        momentum=draw(st.sampled_from([0.0, 0.0, 0.2, 0.9])),
    )
    mutation = mutation_of(draw, CEM_MUTATIONS)
    ops = draw(st.lists(st.sampled_from(["ask", "ask_override", "tell", "plan", "shift", "reset", "reset_seed"]),
                        min_size=1, max_size=8))
    return cfg, mutation, ops, draw(st.integers(0, 2**32 - 1))


def mutate_config(cfg, name):
    arg, value = CEM_MUTATIONS[name]
    cfg = dict(cfg)
    if name == "elites > samples":
        value = cfg["samples"] + 1
    elif name == "low length":
        value = cfg["low"] + [0.0]
    elif name == "high nan":
        value = [float("nan")] * cfg["action_dim"]
    elif name == "high beyond float32":
        value = [1e39] * cfg["action_dim"]
    elif name == "low > high":
        value = [hi + max(1.0, abs(hi)) for hi in cfg["high"]]
        if not all(math.isfinite(v) and abs(v) <= F32_MAX for v in value):
            value = [float("nan")] * cfg["action_dim"]
    elif name == "noise_beta tied":
        cfg["tie_actions"] = True
        value = 1.0
    if arg is not None:
        cfg[arg] = value
    return cfg


def round_half_away(x: float) -> int:
    return int(math.floor(x + 0.5))


def rank(scores: np.ndarray) -> np.ndarray:
    """Best first: descending score, NaN last, ties by index (the documented order)."""
    nan = np.isnan(scores)
    return np.lexsort((np.arange(len(scores)), np.where(nan, 0.0, -scores), nan))


class Reference:
    """What the planner's observable state must be, from the documented rules."""

    def __init__(self, cfg):
        self.cfg = cfg
        self.dim = cfg["action_dim"] * (1 if cfg["tie_actions"] else cfg["horizon"])
        self.iteration, self.best, self.kept, self.pending = 0, None, None, None

    def search_rows(self, actions):
        return actions[:, 0, :].astype(np.float64) if self.cfg["tie_actions"] else actions.reshape(len(actions), -1).astype(np.float64)

    def population(self, samples=None, elites=None):
        base = samples or self.cfg["samples"]
        k = elites or self.cfg["elites"]
        if self.cfg["population_decay"] < 1.0:
            decayed = round_half_away(base * self.cfg["population_decay"] ** self.iteration)
            return min(max(decayed, min(base, 2 * k)), base), k
        return base, k


def f32_interval(low: float, high: float) -> tuple[float, float]:
    """The float32 values inside [low, high] (documented: if there is none, both ends are
    the float32 nearest `low`)."""
    lo, hi = np.float32(low), np.float32(high)
    if lo < low:
        lo = np.nextafter(lo, np.float32(np.inf))
    if hi > high:
        hi = np.nextafter(hi, np.float32(-np.inf))
    if lo > hi:
        lo = hi = np.float32(low)
    return float(lo), float(hi)


def check_ask(ref, actions, samples=None, elites=None):
    """Checks one ask's actions (from `ask` or inside `plan`) and records them as pending."""
    cfg = ref.cfg
    m, k = ref.population(samples, elites)
    assert actions.shape == (m, cfg["horizon"], cfg["action_dim"]) and actions.dtype == np.float32
    assert np.isfinite(actions).all()
    lo, hi = np.array([f32_interval(a, b) for a, b in zip(cfg["low"], cfg["high"])]).T
    values = actions.astype(np.float64)
    assert (values >= lo).all() and (values <= hi).all()
    if cfg["tie_actions"]:
        assert (actions == actions[:, :1]).all()
    if ref.kept is not None:
        n = min(len(ref.kept), m)
        np.testing.assert_array_equal(ref.search_rows(actions)[:n], ref.kept[:n])
    ref.pending = (ref.search_rows(actions), k)


def ref_tell(ref, scores, k):
    """The reference's bookkeeping of one tell: best, kept elites, round count."""
    rows, _ = ref.pending
    s = np.asarray(scores, np.float64)
    order = rank(s)
    if not np.isnan(s[order[0]]) and (ref.best is None or s[order[0]] > ref.best[1]):
        ref.best = (rows[order[0]], s[order[0]])
    keep = min(round_half_away(ref.cfg["keep_elites"] * k), k)
    ref.kept = rows[order[:keep]] if keep else None
    ref.iteration += 1
    ref.pending = None
    return order


def check_best(p, ref):
    best = p.best()
    if ref.best is None:
        assert best is None
    else:
        assert best[1] == ref.best[1]
        np.testing.assert_array_equal(ref.search_rows(best[0][None])[0], ref.best[0])


def check_tell(p, ref, scores):
    cfg = ref.cfg
    rows, k = ref.pending
    old_mean = p.mean.astype(np.float64)
    old_mean = old_mean[0] if cfg["tie_actions"] else old_mean.reshape(-1)
    old_cov = p.covariance
    p.tell(scores)
    top = ref_tell(ref, scores, k)[:k]
    fit_mean = rows[top].mean(0)
    alpha = cfg["momentum"]
    scale = max(1.0, max(abs(v) for v in cfg["low"] + cfg["high"]))
    mean = p.mean.astype(np.float64)
    mean = mean[0] if cfg["tie_actions"] else mean.reshape(-1)
    np.testing.assert_allclose(mean, alpha * old_mean + (1 - alpha) * fit_mean, rtol=1e-5, atol=1e-5 * scale)
    devs = rows[top] - fit_mean
    if cfg["covariance"] == "full":
        want = alpha * old_cov + (1 - alpha) * devs.T @ devs / k
        want[np.diag_indices_from(want)] = np.maximum(np.diag(want), cfg["min_std"] ** 2)
    else:
        std = np.maximum(alpha * np.sqrt(np.diag(old_cov)) + (1 - alpha) * np.sqrt((devs ** 2).mean(0)), cfg["min_std"])
        want = np.diag(std ** 2)
    np.testing.assert_allclose(p.covariance, want, rtol=1e-6, atol=1e-9 * scale ** 2)
    check_best(p, ref)
    assert p.iteration == ref.iteration and not p.pending


def draw_scores(rng, n):
    kind = rng.integers(4)
    scores = rng.normal(size=n) * [1.0, 1e300, 1e-300, 1.0][kind]
    if kind == 3:  # NaN, inf, ties
        scores[rng.random(n) < 0.3] = np.nan
        scores[rng.random(n) < 0.1] = np.inf
        scores[rng.random(n) < 0.2] = -1.0
    return scores


@FUZZ
@given(planner_configs())
def test_cem_planner(drawn):
    cfg, mutation, ops, seed = drawn
    if mutation != "none":
        bad = mutate_config(cfg, mutation)
        expected = TypeError if mutation in TYPE_ERRORS else ValueError
        try:
            vfmpc.CEMPlanner(**bad)
        except expected:
            event(f"rejected: {expected.__name__}")
            return
        except Exception as error:  # noqa: BLE001
            raise AssertionError(f"{mutation}: expected {expected.__name__}, got {error!r}") from error
        raise AssertionError(f"{mutation}: expected {expected.__name__}, got a planner")
    event("planner: " + ("tied" if cfg["tie_actions"] else "untied") + f", {cfg['covariance']}"
          + (", coloured" if cfg["noise_beta"] else ""))
    rng = np.random.default_rng(seed)
    p = vfmpc.CEMPlanner(**cfg)
    ref = Reference(cfg)
    for op in ops:
        if op in ("ask", "ask_override"):
            samples = elites = None
            if op == "ask_override":
                samples = int(rng.integers(1, 30))
                elites = int(rng.integers(1, samples + 1))
            actions = p.ask(samples, elites)
            check_ask(ref, actions, samples, elites)
        elif op == "tell":
            if ref.pending is None:
                try:
                    p.tell(np.zeros(3))
                except ValueError:
                    continue
                raise AssertionError("tell without ask must raise ValueError")
            check_tell(p, ref, draw_scores(rng, len(ref.pending[0])))
            ref.pending = None
        elif op == "plan":
            rounds = []

            def objective(actions):
                check_ask(ref, actions)  # population, bounds, kept elites of every round
                scores = draw_scores(rng, len(actions))
                ref_tell(ref, scores, cfg["elites"])
                rounds.append(scores)
                return scores

            iterations = int(rng.integers(1, 3))
            actions, score = p.plan(objective, iterations=iterations)
            assert actions.shape == (cfg["horizon"], cfg["action_dim"]) and np.isfinite(actions).all()
            assert len(rounds) == iterations and p.iteration == ref.iteration and not p.pending
            check_best(p, ref)
            assert score == ref.best[1] if ref.best is not None else math.isnan(score)
        elif op == "shift":
            mean = p.mean.copy()
            p.shift()
            if cfg["tie_actions"]:
                np.testing.assert_array_equal(p.mean, mean)
            else:
                np.testing.assert_array_equal(p.mean, np.concatenate([mean[1:], mean[-1:]]))
            assert p.best() is None and not p.pending and p.iteration == 0
            ref.iteration, ref.best, ref.pending = 0, None, None
            if ref.kept is not None and not cfg["tie_actions"]:
                a = cfg["action_dim"]
                ref.kept = np.concatenate([ref.kept[:, a:], ref.kept[:, -a:]], axis=1)
        else:
            reseed = op == "reset_seed"
            p.reset(seed=int(rng.integers(2**63)) if reseed else None)
            assert p.best() is None and not p.pending and p.iteration == 0
            ref.iteration, ref.best, ref.kept, ref.pending = 0, None, None, None
    # reset(seed=s) makes the planner behave exactly like a fresh one with that seed.
    p.reset(seed=7)
    np.testing.assert_array_equal(p.ask(), vfmpc.CEMPlanner(**{**cfg, "seed": 7}).ask())
