//! Python bindings of flow propagation and scoring: argument conversion and checks, GIL
//! release around the kernels, error mapping. The work itself is in `flow` and `score`.
use crate::flow::{self, CdnaFlow, DenseFlow, FlowOperator, Geometry, Point};
use crate::py_common::{f32_array, point_values, run_detached, to_pyerr, weight_values, Float};
use crate::score::{self, Cost, ScoreOptions};
use numpy::ndarray::Array4;
use numpy::{IntoPyArray, PyArray1, PyArray4, PyUntypedArrayMethods};
use pyo3::prelude::*;

fn points(obj: &Bound<'_, PyAny>, arg: &'static str, height: usize, width: usize) -> PyResult<Vec<Point>> {
    let values = point_values(obj, arg)?;
    flow::parse_points(&values, height, width, arg).map_err(to_pyerr)
}

fn propagate_with<'py, Op: FlowOperator + Send>(
    py: Python<'py>,
    op: Op,
    pixels: &Bound<'py, PyAny>,
) -> PyResult<Bound<'py, PyArray4<f32>>> {
    let Geometry { samples, height, width, .. } = op.geometry();
    let pixels = points(pixels, "pixels", height, width)?;
    let maps = run_detached(py, || flow::propagate(&op, &pixels))?;
    let array = Array4::from_shape_vec((samples, pixels.len(), height, width), maps)
        .map_err(|e| pyo3::exceptions::PyRuntimeError::new_err(format!("vfmpc internal error: {e}")))?;
    Ok(array.into_pyarray(py))
}

struct ScoreArgs<'a, 'py> {
    goals: &'a Bound<'py, PyAny>,
    cost: &'a str,
    eps: Float,
    goal_sigma: Float,
    pixel_weights: Option<&'a Bound<'py, PyAny>>,
    step_weights: Option<&'a Bound<'py, PyAny>>,
}

fn score_with<'py, Op: FlowOperator + Send>(
    py: Python<'py>,
    op: Op,
    pixels: &Bound<'py, PyAny>,
    args: ScoreArgs<'_, 'py>,
) -> PyResult<Bound<'py, PyArray1<f64>>> {
    let Geometry { height: h, width: w, .. } = op.geometry();
    let pixels = points(pixels, "pixels", h, w)?;
    let goals = points(args.goals, "goals", h, w)?;
    let options = ScoreOptions {
        cost: Cost::parse(args.cost).map_err(to_pyerr)?,
        eps: args.eps.0,
        goal_sigma: args.goal_sigma.0,
        pixel_weights: weight_values(args.pixel_weights, "pixel_weights")?,
        step_weights: weight_values(args.step_weights, "step_weights")?,
    };
    let scores = run_detached(py, || score::score(&op, &pixels, &goals, &options))?;
    Ok(scores.into_pyarray(py))
}

/// Distributions of `pixels` after the last step of a CDNA flow: float32 `[M, P, h, w]`.
#[pyfunction]
#[pyo3(signature = (kernels, masks, pixels))]
fn propagate_cdna<'py>(
    py: Python<'py>,
    kernels: &Bound<'py, PyAny>,
    masks: &Bound<'py, PyAny>,
    pixels: &Bound<'py, PyAny>,
) -> PyResult<Bound<'py, PyArray4<f32>>> {
    let kernels = f32_array(kernels, "kernels")?;
    let masks = f32_array(masks, "masks")?;
    let op = CdnaFlow::new(kernels.as_slice()?, kernels.shape(), masks.as_slice()?, masks.shape())
        .map_err(to_pyerr)?;
    propagate_with(py, op, pixels)
}

/// Distributions of `pixels` after the last step of a dense flow: float32 `[M, P, h, w]`.
#[pyfunction]
#[pyo3(signature = (flows, pixels))]
fn propagate_dense<'py>(
    py: Python<'py>,
    flows: &Bound<'py, PyAny>,
    pixels: &Bound<'py, PyAny>,
) -> PyResult<Bound<'py, PyArray4<f32>>> {
    let flows = f32_array(flows, "flows")?;
    let op = DenseFlow::new(flows.as_slice()?, flows.shape()).map_err(to_pyerr)?;
    propagate_with(py, op, pixels)
}

/// Scores float64 `[M]` (higher is better) of a CDNA flow; no full map is built.
#[pyfunction]
#[pyo3(signature = (kernels, masks, pixels, goals, cost="logprob", eps=Float(1e-12), goal_sigma=Float(0.0),
                    pixel_weights=None, step_weights=None))]
#[allow(clippy::too_many_arguments)]
fn score_cdna<'py>(
    py: Python<'py>,
    kernels: &Bound<'py, PyAny>,
    masks: &Bound<'py, PyAny>,
    pixels: &Bound<'py, PyAny>,
    goals: &Bound<'py, PyAny>,
    cost: &str,
    eps: Float,
    goal_sigma: Float,
    pixel_weights: Option<&Bound<'py, PyAny>>,
    step_weights: Option<&Bound<'py, PyAny>>,
) -> PyResult<Bound<'py, PyArray1<f64>>> {
    let kernels = f32_array(kernels, "kernels")?;
    let masks = f32_array(masks, "masks")?;
    let op = CdnaFlow::new(kernels.as_slice()?, kernels.shape(), masks.as_slice()?, masks.shape())
        .map_err(to_pyerr)?;
    let args = ScoreArgs { goals, cost, eps, goal_sigma, pixel_weights, step_weights };
    score_with(py, op, pixels, args)
}

/// Scores float64 `[M]` (higher is better) of a dense flow; no full map is built.
#[pyfunction]
#[pyo3(signature = (flows, pixels, goals, cost="logprob", eps=Float(1e-12), goal_sigma=Float(0.0),
                    pixel_weights=None, step_weights=None))]
#[allow(clippy::too_many_arguments)]
fn score_dense<'py>(
    py: Python<'py>,
    flows: &Bound<'py, PyAny>,
    pixels: &Bound<'py, PyAny>,
    goals: &Bound<'py, PyAny>,
    cost: &str,
    eps: Float,
    goal_sigma: Float,
    pixel_weights: Option<&Bound<'py, PyAny>>,
    step_weights: Option<&Bound<'py, PyAny>>,
) -> PyResult<Bound<'py, PyArray1<f64>>> {
    let flows = f32_array(flows, "flows")?;
    let op = DenseFlow::new(flows.as_slice()?, flows.shape()).map_err(to_pyerr)?;
    let args = ScoreArgs { goals, cost, eps, goal_sigma, pixel_weights, step_weights };
    score_with(py, op, pixels, args)
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(propagate_cdna, m)?)?;
    m.add_function(wrap_pyfunction!(propagate_dense, m)?)?;
    m.add_function(wrap_pyfunction!(score_cdna, m)?)?;
    m.add_function(wrap_pyfunction!(score_dense, m)?)?;
    Ok(())
}
