//! Python binding of the CEM planner (`vfmpc.CEMPlanner`): argument conversion with errors
//! that name the argument, GIL release around the Rust work, and `plan`, the loop that calls
//! a Python objective between rounds.
//!
//! One planner may be shared by several Python threads. Its state sits behind a mutex, so
//! every call is atomic and calls are serialized; `plan` holds the mutex for all its rounds.
//! A thread that finds the mutex taken waits with the GIL released (the holder may need the
//! GIL to finish: `plan` calls its objective with it). The one call that could never get
//! the mutex, one made by `plan`'s own objective on the same thread, is refused with a
//! `RuntimeError` instead of deadlocking. The configuration never changes after
//! construction, so its getters read it without the mutex.
use crate::cem::{check_dims, check_iterations, CemConfig, CemPlanner, CovarianceKind};
use crate::error::CoreError;
use crate::py_common::{f64_values, run_detached, to_pyerr, Float, Int};
use numpy::ndarray::{Array2, Array3};
use numpy::{IntoPyArray, PyArray2, PyArray3, PyUntypedArrayMethods};
use pyo3::exceptions::{PyRuntimeError, PyTypeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::{PyInt, PyTuple};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Mutex, MutexGuard, TryLockError};

/// `seed`: an int in [0, 2**64), or None for a seed from the operating system.
#[derive(Clone, Copy)]
struct Seed(Option<u64>);

impl<'a, 'py> FromPyObject<'a, 'py> for Seed {
    type Error = PyErr;
    fn extract(obj: Borrowed<'a, 'py, PyAny>) -> PyResult<Self> {
        if obj.is_none() {
            return Ok(Seed(None));
        }
        match obj.extract::<u64>() {
            Ok(v) => Ok(Seed(Some(v))),
            Err(_) if obj.is_instance_of::<PyInt>() => Err(PyValueError::new_err(format!(
                "seed: must be an int in [0, 2**64) or None, got {}",
                obj.repr()?
            ))),
            Err(_) => Err(PyTypeError::new_err(format!(
                "expected an int or None, got {}",
                obj.get_type().name()?
            ))),
        }
    }
}

/// A count >= 0 (the range checks that follow name the limits).
fn count(v: Int, arg: &'static str) -> PyResult<usize> {
    match usize::try_from(v.0) {
        Ok(n) if v.0 < i64::MAX => Ok(n),
        // Beyond every limit (all are far below 2**63).
        Ok(_) => Err(to_pyerr(CoreError::value(arg, format!("too large: got {v}")))),
        Err(_) => Err(to_pyerr(CoreError::value(arg, format!("must be >= 1, got {v}")))),
    }
}

fn opt_count(v: Option<Int>, arg: &'static str) -> PyResult<Option<usize>> {
    v.map(|v| count(v, arg)).transpose()
}

fn float_list(obj: &Bound<'_, PyAny>, arg: &'static str) -> PyResult<Vec<f64>> {
    if obj.is_instance_of::<pyo3::types::PyString>() {
        return Err(to_pyerr(CoreError::type_(arg, "expected a sequence of numbers, got str")));
    }
    obj.extract::<Vec<Float>>()
        .map(|v| v.into_iter().map(|f| f.0).collect())
        .map_err(|e| to_pyerr(CoreError::type_(arg, format!("expected a sequence of numbers ({e})"))))
}

/// `init_std`: None, one number for every action dimension, or one per dimension.
fn init_std_arg(obj: Option<&Bound<'_, PyAny>>, action_dim: usize) -> PyResult<Option<Vec<f64>>> {
    match obj {
        None => Ok(None),
        Some(o) if o.is_none() => Ok(None),
        Some(o) => match o.extract::<Float>() {
            Ok(f) => Ok(Some(vec![f.0; action_dim])),
            Err(_) => float_list(o, "init_std").map(Some),
        },
    }
}

/// Scores as f64: a 1-D array-like of real numbers (float or int dtype).
fn scores_arg(obj: &Bound<'_, PyAny>, arg: &'static str) -> PyResult<Vec<f64>> {
    let (values, shape) = f64_values(obj, arg)?;
    if shape.len() != 1 {
        return Err(to_pyerr(CoreError::value(
            arg,
            format!("expected a 1-D array of scores, got shape {shape:?}"),
        )));
    }
    Ok(values)
}

/// A number unique to the calling OS thread (never 0), for `PyCemPlanner::planning`.
fn thread_token() -> u64 {
    static NEXT: AtomicU64 = AtomicU64::new(1);
    thread_local! {
        static TOKEN: u64 = NEXT.fetch_add(1, Ordering::Relaxed);
    }
    TOKEN.with(|t| *t)
}

/// Clears `PyCemPlanner::planning` when `plan` ends, however it ends.
struct PlanningFlag<'a>(&'a AtomicU64);

impl Drop for PlanningFlag<'_> {
    fn drop(&mut self) {
        self.0.store(0, Ordering::Release);
    }
}

/// Cross-entropy-method planner over action sequences (see the class stub in
/// `vfmpc/_core.pyi` for the full documentation).
#[pyclass(name = "CEMPlanner", module = "vfmpc._core", frozen)]
pub struct PyCemPlanner {
    /// The configuration (a copy of the state's; it never changes).
    cfg: CemConfig,
    dim: usize,
    state: Mutex<CemPlanner>,
    /// `thread_token()` of the thread running `plan` (which holds `state`), or 0.
    planning: AtomicU64,
}

type Guard<'a> = MutexGuard<'a, CemPlanner>;

impl PyCemPlanner {
    /// The state, for the call `method`; see the module doc for the waiting rules.
    fn lock(&self, py: Python<'_>, method: &str) -> PyResult<Guard<'_>> {
        loop {
            match self.state.try_lock() {
                Ok(guard) => return Ok(guard),
                // A panic inside a call (a bug) left the mutex poisoned; the state is still
                // memory-safe, and every call validates what it reads.
                Err(TryLockError::Poisoned(poisoned)) => return Ok(poisoned.into_inner()),
                Err(TryLockError::WouldBlock) => {
                    if self.planning.load(Ordering::Acquire) == thread_token() {
                        return Err(PyRuntimeError::new_err(format!(
                            "CEMPlanner.plan() is running: its objective cannot call {method} on \
                             the same planner (the round's samples are waiting for their scores); \
                             use another CEMPlanner inside the objective"
                        )));
                    }
                    // Wait for the holder without the GIL, then race for it again.
                    py.detach(|| drop(self.state.lock()));
                }
            }
        }
    }

    fn sequence<'py>(&self, py: Python<'py>, flat: Vec<f32>) -> Bound<'py, PyArray2<f32>> {
        Array2::from_shape_vec((self.cfg.horizon, self.cfg.action_dim), flat)
            .expect("a sequence has H·A values")
            .into_pyarray(py)
    }

    fn ask_array<'py>(
        &self,
        py: Python<'py>,
        state: &mut CemPlanner,
        samples: Option<usize>,
        elites: Option<usize>,
    ) -> PyResult<Bound<'py, PyArray3<f32>>> {
        let flat = run_detached(py, || state.ask(samples, elites))?;
        let (h, a) = (self.cfg.horizon, self.cfg.action_dim);
        let m = flat.len() / (h * a);
        Ok(Array3::from_shape_vec((m, h, a), flat).expect("ask returns M·H·A values").into_pyarray(py))
    }
}

#[pymethods]
impl PyCemPlanner {
    #[new]
    #[pyo3(signature = (
        action_dim, horizon, low=None, high=None, samples=Int(40), elites=Int(10),
        iterations=Int(4), tie_actions=true, seed=Seed(Some(0)), covariance="full",
        init_std=None, min_std=Float(1e-3), noise_beta=Float(0.0), keep_elites=Float(0.0),
        population_decay=Float(1.0), momentum=Float(0.0)
    ))]
    #[allow(clippy::too_many_arguments)]
    fn new(
        action_dim: Int,
        horizon: Int,
        low: Option<&Bound<'_, PyAny>>,
        high: Option<&Bound<'_, PyAny>>,
        samples: Int,
        elites: Int,
        iterations: Int,
        tie_actions: bool,
        seed: Seed,
        covariance: &str,
        init_std: Option<&Bound<'_, PyAny>>,
        min_std: Float,
        noise_beta: Float,
        keep_elites: Float,
        population_decay: Float,
        momentum: Float,
    ) -> PyResult<Self> {
        let action_dim = count(action_dim, "action_dim")?;
        let horizon = count(horizon, "horizon")?;
        // before anything is sized by them
        check_dims(action_dim, horizon).map_err(to_pyerr)?;
        let bound = |obj: Option<&Bound<'_, PyAny>>, arg, default: f64| match obj {
            Some(o) if !o.is_none() => float_list(o, arg),
            _ => Ok(vec![default; action_dim]),
        };
        let mut cfg = CemConfig::new(action_dim, horizon, bound(low, "low", -1.0)?, bound(high, "high", 1.0)?);
        cfg.samples = count(samples, "samples")?;
        cfg.elites = count(elites, "elites")?;
        cfg.iterations = count(iterations, "iterations")?;
        cfg.tie_actions = tie_actions;
        cfg.seed = seed.0;
        cfg.covariance = CovarianceKind::parse(covariance).map_err(to_pyerr)?;
        cfg.init_std = init_std_arg(init_std, action_dim)?;
        cfg.min_std = min_std.0;
        cfg.noise_beta = noise_beta.0;
        cfg.keep_elites = keep_elites.0;
        cfg.population_decay = population_decay.0;
        cfg.momentum = momentum.0;
        let state = CemPlanner::new(cfg.clone()).map_err(to_pyerr)?;
        Ok(PyCemPlanner { dim: state.dim(), cfg, state: Mutex::new(state), planning: AtomicU64::new(0) })
    }

    /// Draw one round: float32 [M, H, A] clipped to the bounds. `samples`/`elites` override
    /// M/K for this round (population decay still applies to `samples`).
    #[pyo3(signature = (samples=None, elites=None))]
    fn ask<'py>(
        &self,
        py: Python<'py>,
        samples: Option<Int>,
        elites: Option<Int>,
    ) -> PyResult<Bound<'py, PyArray3<f32>>> {
        let samples = opt_count(samples, "samples")?;
        let elites = opt_count(elites, "elites")?;
        let mut state = self.lock(py, "ask()")?;
        self.ask_array(py, &mut state, samples, elites)
    }

    /// Scores [M] of the last ask (higher is better, NaN ranks last); refits to the top K.
    #[pyo3(signature = (scores, elites=None))]
    fn tell(&self, py: Python<'_>, scores: &Bound<'_, PyAny>, elites: Option<Int>) -> PyResult<()> {
        let elites = opt_count(elites, "elites")?;
        // Converted before locking: converting may run Python code (`__array__`).
        let scores = scores_arg(scores, "scores")?;
        let mut state = self.lock(py, "tell()")?;
        let state = &mut *state;
        run_detached(py, || state.tell(&scores, elites))
    }

    /// `iterations` rounds of ask → objective(actions) → tell; returns (best [H, A], score).
    #[pyo3(signature = (objective, iterations=None, samples=None, elites=None))]
    fn plan<'py>(
        &self,
        py: Python<'py>,
        objective: &Bound<'py, PyAny>,
        iterations: Option<Int>,
        samples: Option<Int>,
        elites: Option<Int>,
    ) -> PyResult<Bound<'py, PyTuple>> {
        let iterations = match iterations {
            Some(j) => {
                let j = count(j, "iterations")?;
                check_iterations(j).map_err(to_pyerr)?;
                j
            }
            None => self.cfg.iterations,
        };
        let samples = opt_count(samples, "samples")?;
        let elites = opt_count(elites, "elites")?;
        if !objective.is_callable() {
            return Err(to_pyerr(CoreError::type_("objective", "must be callable")));
        }
        let mut state = self.lock(py, "plan()")?;
        self.planning.store(thread_token(), Ordering::Release);
        // Declared after `state`, so dropped first: the flag is cleared before the unlock.
        let _planning = PlanningFlag(&self.planning);
        for _ in 0..iterations {
            let actions = self.ask_array(py, &mut state, samples, elites)?;
            let m = actions.shape()[0];
            let scores = scores_arg(&objective.call1((actions,))?, "objective")?;
            if scores.len() != m {
                return Err(to_pyerr(CoreError::value(
                    "objective",
                    format!("returned {} scores for {m} action sequences", scores.len()),
                )));
            }
            let inner = &mut *state;
            run_detached(py, || inner.tell(&scores, elites))?;
        }
        let (best, score) = state.best_or_mean();
        (self.sequence(py, best), score).into_pyobject(py)
    }

    /// (actions float32 [H, A], score) of the best sample since reset/shift, or None.
    fn best<'py>(&self, py: Python<'py>) -> PyResult<Option<(Bound<'py, PyArray2<f32>>, f64)>> {
        let best = self.lock(py, "best()")?.best();
        Ok(best.map(|(seq, score)| (self.sequence(py, seq), score)))
    }

    /// Warm start for the next MPC step (see the stub for what changes).
    fn shift(&self, py: Python<'_>) -> PyResult<()> {
        self.lock(py, "shift()")?.shift();
        Ok(())
    }

    /// Clear all state; `seed=None` keeps the random stream, an int reseeds it.
    #[pyo3(signature = (seed=Seed(None)))]
    fn reset(&self, py: Python<'_>, seed: Seed) -> PyResult<()> {
        self.lock(py, "reset()")?.reset(seed.0);
        Ok(())
    }

    /// Mean action sequence, float32 [H, A].
    #[getter]
    fn mean<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyArray2<f32>>> {
        let mean = self.lock(py, "mean")?.mean_actions();
        Ok(self.sequence(py, mean))
    }

    /// Marginal std per step and action, float32 [H, A].
    #[getter]
    fn std<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyArray2<f32>>> {
        let std = self.lock(py, "std")?.std_actions();
        Ok(self.sequence(py, std))
    }

    /// Covariance of the search distribution, float64 [D, D] (D = A tied, H·A untied).
    #[getter]
    fn covariance<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyArray2<f64>>> {
        let d = self.dim;
        let cov = self.lock(py, "covariance")?.covariance();
        Ok(Array2::from_shape_vec((d, d), cov).expect("D·D values").into_pyarray(py))
    }

    #[getter]
    fn covariance_kind(&self) -> &'static str {
        self.cfg.covariance.name()
    }

    #[getter]
    fn dim(&self) -> usize {
        self.dim
    }

    #[getter]
    fn action_dim(&self) -> usize {
        self.cfg.action_dim
    }

    #[getter]
    fn horizon(&self) -> usize {
        self.cfg.horizon
    }

    #[getter]
    fn samples(&self) -> usize {
        self.cfg.samples
    }

    #[getter]
    fn elites(&self) -> usize {
        self.cfg.elites
    }

    #[getter]
    fn iterations(&self) -> usize {
        self.cfg.iterations
    }

    #[getter]
    fn tie_actions(&self) -> bool {
        self.cfg.tie_actions
    }

    #[getter]
    fn low(&self) -> Vec<f64> {
        self.cfg.low.clone()
    }

    #[getter]
    fn high(&self) -> Vec<f64> {
        self.cfg.high.clone()
    }

    /// Rounds told since construction, reset or shift (drives population decay).
    #[getter]
    fn iteration(&self, py: Python<'_>) -> PyResult<usize> {
        Ok(self.lock(py, "iteration")?.iteration())
    }

    /// Number of samples the next default ask() draws (after population decay).
    #[getter]
    fn population(&self, py: Python<'_>) -> PyResult<usize> {
        let state = self.lock(py, "population")?;
        state.population(None, None).map(|(m, _)| m).map_err(to_pyerr)
    }

    /// Whether an ask() is waiting for its tell().
    #[getter]
    fn pending(&self, py: Python<'_>) -> PyResult<bool> {
        Ok(self.lock(py, "pending")?.has_pending())
    }

    fn __repr__(&self) -> String {
        let c = &self.cfg;
        format!(
            "CEMPlanner(action_dim={}, horizon={}, samples={}, elites={}, iterations={}, \
             tie_actions={}, covariance={:?}, noise_beta={}, keep_elites={}, \
             population_decay={}, momentum={})",
            c.action_dim,
            c.horizon,
            c.samples,
            c.elites,
            c.iterations,
            if c.tie_actions { "True" } else { "False" },
            c.covariance.name(),
            c.noise_beta,
            c.keep_elites,
            c.population_decay,
            c.momentum
        )
    }
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<PyCemPlanner>()
}
