//! Python binding of the CEM planner (`vfmpc.CEMPlanner`): argument conversion with errors
//! that name the argument, GIL release around the Rust work, and `plan`, the loop that calls
//! a Python objective between rounds.
use crate::cem::{check_dims, CemConfig, CemPlanner, CovarianceKind};
use crate::error::CoreError;
use crate::py_common::{f64_values, run_detached, to_pyerr};
use numpy::ndarray::{Array2, Array3};
use numpy::{IntoPyArray, PyArray2, PyArray3, PyUntypedArrayMethods};
use pyo3::exceptions::{PyTypeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::{PyInt, PyTuple};

/// Extracts a number; Python ints out of `T`'s range saturate to `pos`/`neg`, so that huge
/// values reach the range checks (whose messages name the argument) instead of raising
/// OverflowError. Anything else is a TypeError.
fn extract_saturating<'py, T>(obj: Borrowed<'_, 'py, PyAny>, pos: T, neg: T, what: &str) -> PyResult<T>
where
    T: for<'a> FromPyObject<'a, 'py>,
{
    match obj.extract::<T>() {
        Ok(v) => Ok(v),
        Err(_) if obj.is_instance_of::<PyInt>() => Ok(if obj.gt(0)? { pos } else { neg }),
        Err(_) => Err(PyTypeError::new_err(format!("expected {what}, got {}", obj.get_type().name()?))),
    }
}

/// A Python int, saturated to the i64 range.
#[derive(Clone, Copy)]
struct Int(i64);

impl<'a, 'py> FromPyObject<'a, 'py> for Int {
    type Error = PyErr;
    fn extract(obj: Borrowed<'a, 'py, PyAny>) -> PyResult<Self> {
        extract_saturating(obj, i64::MAX, i64::MIN, "an int").map(Int)
    }
}

/// A Python real number; ints too large for a float become ±inf (then fail the finiteness
/// checks).
#[derive(Clone, Copy)]
struct Float(f64);

impl<'a, 'py> FromPyObject<'a, 'py> for Float {
    type Error = PyErr;
    fn extract(obj: Borrowed<'a, 'py, PyAny>) -> PyResult<Self> {
        extract_saturating(obj, f64::INFINITY, f64::NEG_INFINITY, "a real number").map(Float)
    }
}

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

fn count(v: Int, arg: &'static str) -> PyResult<usize> {
    usize::try_from(v.0).map_err(|_| to_pyerr(CoreError::value(arg, format!("must be >= 1, got {}", v.0))))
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

/// Cross-entropy-method planner over action sequences (see the class stub in
/// `vfmpc/_core.pyi` for the full documentation).
#[pyclass(name = "CEMPlanner", module = "vfmpc._core")]
pub struct PyCemPlanner {
    inner: CemPlanner,
}

impl PyCemPlanner {
    fn sequence<'py>(&self, py: Python<'py>, flat: Vec<f32>) -> Bound<'py, PyArray2<f32>> {
        let cfg = self.inner.config();
        Array2::from_shape_vec((cfg.horizon, cfg.action_dim), flat)
            .expect("a sequence has H·A values")
            .into_pyarray(py)
    }

    fn ask_array<'py>(
        &mut self,
        py: Python<'py>,
        samples: Option<usize>,
        elites: Option<usize>,
    ) -> PyResult<Bound<'py, PyArray3<f32>>> {
        let inner = &mut self.inner;
        let flat = run_detached(py, || inner.ask(samples, elites))?;
        let (h, a) = (self.inner.config().horizon, self.inner.config().action_dim);
        let m = flat.len() / (h * a);
        Ok(Array3::from_shape_vec((m, h, a), flat).expect("ask returns M·H·A values").into_pyarray(py))
    }

    fn tell_vec(&mut self, py: Python<'_>, scores: Vec<f64>, elites: Option<usize>) -> PyResult<()> {
        let inner = &mut self.inner;
        run_detached(py, || inner.tell(&scores, elites))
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
        Ok(PyCemPlanner { inner: CemPlanner::new(cfg).map_err(to_pyerr)? })
    }

    /// Draw one round: float32 [M, H, A] clipped to the bounds. `samples`/`elites` override
    /// M/K for this round (population decay still applies to `samples`).
    #[pyo3(signature = (samples=None, elites=None))]
    fn ask<'py>(
        &mut self,
        py: Python<'py>,
        samples: Option<Int>,
        elites: Option<Int>,
    ) -> PyResult<Bound<'py, PyArray3<f32>>> {
        let samples = opt_count(samples, "samples")?;
        let elites = opt_count(elites, "elites")?;
        self.ask_array(py, samples, elites)
    }

    /// Scores [M] of the last ask (higher is better, NaN ranks last); refits to the top K.
    #[pyo3(signature = (scores, elites=None))]
    fn tell(&mut self, py: Python<'_>, scores: &Bound<'_, PyAny>, elites: Option<Int>) -> PyResult<()> {
        let elites = opt_count(elites, "elites")?;
        let scores = scores_arg(scores, "scores")?;
        self.tell_vec(py, scores, elites)
    }

    /// `iterations` rounds of ask → objective(actions) → tell; returns (best [H, A], score).
    #[pyo3(signature = (objective, iterations=None, samples=None, elites=None))]
    fn plan<'py>(
        &mut self,
        py: Python<'py>,
        objective: &Bound<'py, PyAny>,
        iterations: Option<Int>,
        samples: Option<Int>,
        elites: Option<Int>,
    ) -> PyResult<Bound<'py, PyTuple>> {
        let iterations = match opt_count(iterations, "iterations")? {
            Some(0) => return Err(to_pyerr(CoreError::value("iterations", "must be >= 1, got 0"))),
            Some(j) => j,
            None => self.inner.config().iterations,
        };
        let samples = opt_count(samples, "samples")?;
        let elites = opt_count(elites, "elites")?;
        if !objective.is_callable() {
            return Err(to_pyerr(CoreError::type_("objective", "must be callable")));
        }
        for _ in 0..iterations {
            let actions = self.ask_array(py, samples, elites)?;
            let m = actions.shape()[0];
            let scores = scores_arg(&objective.call1((actions,))?, "objective")?;
            if scores.len() != m {
                return Err(to_pyerr(CoreError::value(
                    "objective",
                    format!("returned {} scores for {m} action sequences", scores.len()),
                )));
            }
            self.tell_vec(py, scores, elites)?;
        }
        let (best, score) = self.inner.best_or_mean();
        (self.sequence(py, best), score).into_pyobject(py)
    }

    /// (actions float32 [H, A], score) of the best sample since reset/shift, or None.
    fn best<'py>(&self, py: Python<'py>) -> Option<(Bound<'py, PyArray2<f32>>, f64)> {
        self.inner.best().map(|(seq, score)| (self.sequence(py, seq), score))
    }

    /// Warm start for the next MPC step (see the stub for what changes).
    fn shift(&mut self) {
        self.inner.shift()
    }

    /// Clear all state; `seed=None` keeps the random stream, an int reseeds it.
    #[pyo3(signature = (seed=Seed(None)))]
    fn reset(&mut self, seed: Seed) {
        self.inner.reset(seed.0)
    }

    /// Mean action sequence, float32 [H, A].
    #[getter]
    fn mean<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f32>> {
        self.sequence(py, self.inner.mean_actions())
    }

    /// Marginal std per step and action, float32 [H, A].
    #[getter]
    fn std<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f32>> {
        self.sequence(py, self.inner.std_actions())
    }

    /// Covariance of the search distribution, float64 [D, D] (D = A tied, H·A untied).
    #[getter]
    fn covariance<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        let d = self.inner.dim();
        Array2::from_shape_vec((d, d), self.inner.covariance()).expect("D·D values").into_pyarray(py)
    }

    #[getter]
    fn covariance_kind(&self) -> &'static str {
        self.inner.config().covariance.name()
    }

    #[getter]
    fn dim(&self) -> usize {
        self.inner.dim()
    }

    #[getter]
    fn action_dim(&self) -> usize {
        self.inner.config().action_dim
    }

    #[getter]
    fn horizon(&self) -> usize {
        self.inner.config().horizon
    }

    #[getter]
    fn samples(&self) -> usize {
        self.inner.config().samples
    }

    #[getter]
    fn elites(&self) -> usize {
        self.inner.config().elites
    }

    #[getter]
    fn iterations(&self) -> usize {
        self.inner.config().iterations
    }

    #[getter]
    fn tie_actions(&self) -> bool {
        self.inner.config().tie_actions
    }

    #[getter]
    fn low(&self) -> Vec<f64> {
        self.inner.config().low.clone()
    }

    #[getter]
    fn high(&self) -> Vec<f64> {
        self.inner.config().high.clone()
    }

    /// Rounds told since construction, reset or shift (drives population decay).
    #[getter]
    fn iteration(&self) -> usize {
        self.inner.iteration()
    }

    /// Number of samples the next default ask() draws (after population decay).
    #[getter]
    fn population(&self) -> PyResult<usize> {
        self.inner.population(None, None).map(|(m, _)| m).map_err(to_pyerr)
    }

    /// Whether an ask() is waiting for its tell().
    #[getter]
    fn pending(&self) -> bool {
        self.inner.has_pending()
    }

    fn __repr__(&self) -> String {
        let c = self.inner.config();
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
