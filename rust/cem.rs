//! Cross-entropy method (CEM) over action sequences, with the iCEM options of Pinneri et
//! al. 2020 (coloured noise, kept elites, population decay, momentum).
//!
//! The search distribution is a Gaussian over the flattened action sequence. Its dimension
//! `D` is `A` with tied actions (one action repeated over the horizon, the paper's choice)
//! or `H·A` otherwise, flattened row-major as `(step, action)`. The covariance is full
//! (sampled through a Cholesky factor) or diagonal.
//!
//! One round is `ask` (draw `M` sequences, clipped to the bounds) then `tell` (scores, higher
//! is better): the top `K` scored samples are refitted (mean and biased `1/K` covariance),
//! optionally smoothed with the previous distribution (momentum), and every marginal std is
//! raised to at least `min_std`. NaN scores rank last. The best sample seen since the last
//! `reset`/`shift` is kept.
//!
//! The work per round is `O(M·D²)` sampling plus an `M log M` sort: at M = 1000 and D ≤ 6 it
//! is tens of microseconds, so it runs on the calling thread; the rayon pool would only add
//! hand-off latency. The `O(M·D²)` parts (the Cholesky transform, the elite covariance and
//! the coloured-noise synthesis) are matrix products through nalgebra's gemm (matrixmultiply),
//! so even at the size limits below one round takes well under a second.
use crate::error::{try_filled, CoreError, CoreResult};
use nalgebra::{DMatrix, DVector};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use rand_distr::StandardNormal;
use std::cmp::Ordering;

/// Most values one `ask` may produce (`M·H·A`): keeps a typo from exhausting memory.
pub const MAX_ACTION_VALUES: usize = 1 << 24;
/// Most samples per `ask` (`M`).
pub const MAX_SAMPLES: usize = 1 << 20;
/// Longest horizon (`H`), the same limit as the flow kernels'.
pub const MAX_HORIZON: usize = crate::flow::MAX_STEPS;
/// Most rounds one `plan` may run (`J`): a mistyped count fails instead of never returning.
pub const MAX_ITERATIONS: usize = 1000;
/// Largest search dimension allowed with a full covariance. Sampling costs `O(D)` per value
/// and every refit factorises the `D×D` covariance (`O(D³)`, up to ten times with jitter
/// when the fit is rank-deficient); at 256 a round stays below a second at every size the
/// other limits allow. Beyond it use `"diag"`.
pub const MAX_FULL_DIM: usize = 256;
/// Longest horizon coloured noise supports (its synthesis costs `O(H)` per value).
pub const MAX_NOISE_HORIZON: usize = 256;
/// Largest magnitude of a bound, `init_std` or `min_std`: the float32 range, so that `mean`
/// and `std` (float32 like the actions) stay finite; squares and ranges stay finite in f64.
pub const MAX_MAGNITUDE: f64 = f32::MAX as f64;

/// Shape of the search distribution's covariance.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CovarianceKind {
    Full,
    Diag,
}

impl CovarianceKind {
    pub fn parse(name: &str) -> CoreResult<Self> {
        match name {
            "full" => Ok(CovarianceKind::Full),
            "diag" => Ok(CovarianceKind::Diag),
            other => Err(CoreError::value(
                "covariance",
                format!("expected \"full\" or \"diag\", got {other:?}"),
            )),
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            CovarianceKind::Full => "full",
            CovarianceKind::Diag => "diag",
        }
    }
}

/// Everything that defines a planner; `CemConfig::new` gives the defaults.
#[derive(Debug, Clone, PartialEq)]
pub struct CemConfig {
    pub action_dim: usize,
    pub horizon: usize,
    /// Per-action lower bounds, length `action_dim`.
    pub low: Vec<f64>,
    /// Per-action upper bounds, length `action_dim`.
    pub high: Vec<f64>,
    /// Default samples per `ask` (`M`).
    pub samples: usize,
    /// Default elites per `tell` (`K`).
    pub elites: usize,
    /// Default rounds per `plan` (`J`).
    pub iterations: usize,
    pub tie_actions: bool,
    /// `None`: seeded from the operating system.
    pub seed: Option<u64>,
    pub covariance: CovarianceKind,
    /// Initial per-action std in action units; `None`: half the bound range, `(high-low)/2`.
    pub init_std: Option<Vec<f64>>,
    /// Floor on every marginal std after a refit (action units); also floors `init_std`.
    pub min_std: f64,
    /// Coloured-noise exponent β ≥ 0 (power spectrum 1/f^β across the horizon); 0: white.
    pub noise_beta: f64,
    /// Fraction in [0, 1] of each round's elites re-injected into the next population.
    pub keep_elites: f64,
    /// Factor in (0, 1] the population shrinks by per round since `reset`/`shift`.
    pub population_decay: f64,
    /// Weight α in [0, 1) of the previous distribution: new = α·old + (1−α)·fit.
    pub momentum: f64,
}

impl CemConfig {
    /// The defaults of the paper's first plan (M = 40, K = 10, J = 4, tied actions), iCEM
    /// options off.
    pub fn new(action_dim: usize, horizon: usize, low: Vec<f64>, high: Vec<f64>) -> Self {
        CemConfig {
            action_dim,
            horizon,
            low,
            high,
            samples: 40,
            elites: 10,
            iterations: 4,
            tie_actions: true,
            seed: Some(0),
            covariance: CovarianceKind::Full,
            init_std: None,
            min_std: 1e-3,
            noise_beta: 0.0,
            keep_elites: 0.0,
            population_decay: 1.0,
            momentum: 0.0,
        }
    }

    /// Dimension `D` of the search distribution.
    pub fn dim(&self) -> usize {
        if self.tie_actions {
            self.action_dim
        } else {
            self.horizon * self.action_dim
        }
    }

    pub fn validate(&self) -> CoreResult<()> {
        check_dims(self.action_dim, self.horizon)?;
        check_bound_vec("low", &self.low, self.action_dim)?;
        check_bound_vec("high", &self.high, self.action_dim)?;
        if let Some(a) = (0..self.action_dim).find(|&a| self.low[a] > self.high[a]) {
            return Err(CoreError::value(
                "low",
                format!("low[{a}] = {} exceeds high[{a}] = {}", self.low[a], self.high[a]),
            ));
        }
        check_counts(self.samples, self.elites)?;
        check_iterations(self.iterations)?;
        check_population_size(self.samples, self.horizon * self.action_dim)?;
        if self.covariance == CovarianceKind::Full && self.dim() > MAX_FULL_DIM {
            return Err(CoreError::value(
                "covariance",
                format!(
                    "\"full\" needs a search dimension <= {MAX_FULL_DIM}, got {}; use \"diag\"",
                    self.dim()
                ),
            ));
        }
        if let Some(init) = &self.init_std {
            if init.len() != self.action_dim {
                return Err(CoreError::value(
                    "init_std",
                    format!("expected {} values, got {}", self.action_dim, init.len()),
                ));
            }
            if let Some(v) = init.iter().find(|v| !(**v >= 0.0 && **v <= MAX_MAGNITUDE)) {
                return Err(CoreError::value(
                    "init_std",
                    format!("must be in [0, {MAX_MAGNITUDE:e}], got {v:?}"),
                ));
            }
        }
        if !(self.min_std >= 0.0 && self.min_std <= MAX_MAGNITUDE) {
            return Err(CoreError::value(
                "min_std",
                format!("must be in [0, {MAX_MAGNITUDE:e}], got {:?}", self.min_std),
            ));
        }
        if !(self.noise_beta.is_finite() && self.noise_beta >= 0.0) {
            return Err(CoreError::value(
                "noise_beta",
                format!("must be finite and >= 0, got {:?}", self.noise_beta),
            ));
        }
        if self.noise_beta > 0.0 && self.tie_actions {
            return Err(CoreError::value(
                "noise_beta",
                "coloured noise correlates steps of the horizon; it needs tie_actions=False",
            ));
        }
        if self.noise_beta > 0.0 && self.horizon > MAX_NOISE_HORIZON {
            return Err(CoreError::value(
                "noise_beta",
                format!("coloured noise supports horizon <= {MAX_NOISE_HORIZON}, got {}", self.horizon),
            ));
        }
        if !(0.0..=1.0).contains(&self.keep_elites) {
            return Err(CoreError::value(
                "keep_elites",
                format!("must be in [0, 1], got {:?}", self.keep_elites),
            ));
        }
        if !(self.population_decay > 0.0 && self.population_decay <= 1.0) {
            return Err(CoreError::value(
                "population_decay",
                format!("must be in (0, 1], got {:?}", self.population_decay),
            ));
        }
        if !(0.0..1.0).contains(&self.momentum) {
            return Err(CoreError::value(
                "momentum",
                format!("must be in [0, 1), got {:?}", self.momentum),
            ));
        }
        Ok(())
    }
}

/// `action_dim` and `horizon` in range (checked first: other arguments are sized by them).
pub fn check_dims(action_dim: usize, horizon: usize) -> CoreResult<()> {
    if action_dim < 1 {
        return Err(CoreError::value("action_dim", "must be >= 1, got 0"));
    }
    if action_dim > MAX_ACTION_VALUES {
        return Err(CoreError::value(
            "action_dim",
            format!("must be <= {MAX_ACTION_VALUES}, got {action_dim}"),
        ));
    }
    if horizon < 1 {
        return Err(CoreError::value("horizon", "must be >= 1, got 0"));
    }
    if horizon > MAX_HORIZON {
        return Err(CoreError::value("horizon", format!("must be <= {MAX_HORIZON}, got {horizon}")));
    }
    if horizon.checked_mul(action_dim).is_none_or(|v| v > MAX_ACTION_VALUES) {
        return Err(CoreError::value(
            "horizon",
            format!("horizon·action_dim exceeds {MAX_ACTION_VALUES}"),
        ));
    }
    Ok(())
}

fn check_bound_vec(arg: &'static str, v: &[f64], action_dim: usize) -> CoreResult<()> {
    if v.len() != action_dim {
        return Err(CoreError::value(
            arg,
            format!("expected action_dim = {action_dim} values, got {}", v.len()),
        ));
    }
    if let Some(x) = v.iter().find(|x| x.is_nan() || x.abs() > MAX_MAGNITUDE) {
        return Err(CoreError::value(
            arg,
            format!("must be finite with magnitude <= {MAX_MAGNITUDE:e} (the float32 range), got {x:?}"),
        ));
    }
    Ok(())
}

/// `iterations` (of the config or one `plan`) in `[1, MAX_ITERATIONS]`.
pub fn check_iterations(iterations: usize) -> CoreResult<()> {
    if !(1..=MAX_ITERATIONS).contains(&iterations) {
        return Err(CoreError::value(
            "iterations",
            format!("must be in [1, {MAX_ITERATIONS}], got {iterations}"),
        ));
    }
    Ok(())
}

fn check_counts(samples: usize, elites: usize) -> CoreResult<()> {
    if samples < 1 {
        return Err(CoreError::value("samples", "must be >= 1, got 0"));
    }
    if samples > MAX_SAMPLES {
        return Err(CoreError::value("samples", format!("must be <= {MAX_SAMPLES}, got {samples}")));
    }
    if elites < 1 {
        return Err(CoreError::value("elites", "must be >= 1, got 0"));
    }
    if elites > samples {
        return Err(CoreError::value(
            "elites",
            format!("elites = {elites} exceeds samples = {samples}"),
        ));
    }
    Ok(())
}

fn check_population_size(samples: usize, values_per_sample: usize) -> CoreResult<()> {
    if samples.checked_mul(values_per_sample).is_none_or(|v| v > MAX_ACTION_VALUES) {
        return Err(CoreError::value(
            "samples",
            format!("samples·horizon·action_dim exceeds {MAX_ACTION_VALUES}"),
        ));
    }
    Ok(())
}

/// Stationary Gaussian noise of unit variance along the horizon with power spectrum
/// `1/f^β`, as a real inverse DFT of independent Gaussian Fourier coefficients.
///
/// Coefficient `k` (frequency `k/n`) gets variance ∝ `S(f_k)` times its multiplicity (1 for
/// DC and Nyquist, 2 for the conjugate pairs); `S(0)` is taken as `S(1/n)`, the convention of
/// the `colorednoise` package iCEM uses. Then `Var(y_t) = Σ_k c_k²` for every `t`, so the
/// weights are normalised to sum to one. (With `n ≤ 3` the two frequencies have equal
/// power, so the noise is white whatever β: correlation needs a longer horizon.)
#[derive(Debug, Clone)]
struct ColouredNoise {
    /// Number of frequencies, `n/2 + 1`.
    freqs: usize,
    /// The transposed synthesis matrix `n × 2F`: column `2k` is `c_k cos(2πkt/n)`, column
    /// `2k+1` is `c_k sin(2πkt/n)` over `t` (`c_k` the amplitude of frequency `k`).
    basis_t: DMatrix<f64>,
}

impl ColouredNoise {
    fn new(n: usize, beta: f64) -> Self {
        let freqs = n / 2 + 1;
        let f_min = 1.0 / n as f64;
        let mut power: Vec<f64> = (0..freqs)
            .map(|k| {
                let f = (k as f64 / n as f64).max(f_min);
                let multiplicity = if k == 0 || 2 * k == n { 1.0 } else { 2.0 };
                multiplicity * f.powf(-beta)
            })
            .collect();
        let total: f64 = power.iter().sum();
        power.iter_mut().for_each(|p| *p /= total);
        let basis_t = DMatrix::from_fn(n, 2 * freqs, |t, col| {
            let k = col / 2;
            let phase = 2.0 * std::f64::consts::PI * (k * t) as f64 / n as f64;
            power[k].sqrt() * if col % 2 == 0 { phase.cos() } else { phase.sin() }
        });
        ColouredNoise { freqs, basis_t }
    }

    /// `rows` sequences of length `n`, concatenated (`rows·n` values): per sequence, the
    /// Fourier coefficients `(a_k, b_k)` for k = 0.. are drawn in that order, then all are
    /// synthesised by one gemm.
    fn sample_rows(&self, rng: &mut StdRng, rows: usize) -> Vec<f64> {
        let f2 = 2 * self.freqs;
        // DC and Nyquist have no sine part (their basis columns are zero); drawing b_k
        // regardless keeps the stream layout independent of n's parity.
        let drawn: Vec<f64> = (0..rows * f2).map(|_| rng.sample(StandardNormal)).collect();
        // Column r of the `2F × rows` coefficient matrix is sequence r's draw, so the
        // column-major product `n × rows` holds the sequences one after another.
        let sequences = &self.basis_t * DMatrix::from_column_slice(f2, rows, &drawn);
        sequences.as_slice().to_vec()
    }
}

/// How samples spread around the mean.
#[derive(Debug, Clone)]
enum Spread {
    /// `cov` and its lower Cholesky factor (`chol_is_exact` false when jitter or the diagonal
    /// fallback was needed).
    Full { cov: DMatrix<f64>, chol: DMatrix<f64>, chol_is_exact: bool },
    Diag { std: DVector<f64> },
}

/// Rows sampled per block in `ask`.
const ASK_BLOCK_ROWS: usize = 256;

/// Samples drawn by the last `ask`, waiting for their scores.
#[derive(Debug, Clone)]
struct Pending {
    /// `M×D`, row-major, clipped and rounded to f32 (exactly what the caller sees).
    samples: Vec<f64>,
    count: usize,
    elites: usize,
}

/// The planner: configuration, search distribution and the state of the current round.
#[derive(Debug, Clone)]
pub struct CemPlanner {
    cfg: CemConfig,
    dim: usize,
    rng: StdRng,
    mean: DVector<f64>,
    spread: Spread,
    /// Per search dimension, the float32-representable bounds (inside the f64 bounds).
    low32: Vec<f64>,
    high32: Vec<f64>,
    noise: Option<ColouredNoise>,
    /// Rounds told since construction, `reset` or `shift` (drives population decay).
    iteration: usize,
    pending: Option<Pending>,
    /// Elites kept for the next population (`keep_elites`), `n×D` row-major.
    kept: Vec<f64>,
    best: Option<(Vec<f64>, f64)>,
}

/// Smallest f32 value >= `x` and largest f32 value <= `y`, as f64; when no f32 lies in
/// `[x, y]` (a degenerate, non-representable bound) both are the f32 nearest `x`.
fn f32_interval(x: f64, y: f64) -> (f64, f64) {
    let mut lo = x as f32;
    if (lo as f64) < x {
        lo = lo.next_up();
    }
    let mut hi = y as f32;
    if (hi as f64) > y {
        hi = hi.next_down();
    }
    if lo > hi {
        let nearest = x as f32 as f64;
        (nearest, nearest)
    } else {
        (lo as f64, hi as f64)
    }
}

/// Lower Cholesky factor of a symmetric PSD matrix. Rank-deficient fits (fewer elites than
/// dimensions, collapsed dimensions) get growing diagonal jitter; if even that fails the
/// diagonal square roots are used. Returns the factor and whether it is exact.
fn robust_cholesky(cov: &DMatrix<f64>) -> (DMatrix<f64>, bool) {
    if let Some(c) = cov.clone().cholesky() {
        return (c.l(), true);
    }
    let d = cov.nrows();
    let scale = (cov.trace() / d as f64).max(f64::MIN_POSITIVE);
    let mut jitter = 1e-12 * scale;
    while jitter <= 1e-3 * scale {
        let mut m = cov.clone();
        for i in 0..d {
            m[(i, i)] += jitter;
        }
        if let Some(c) = m.cholesky() {
            return (c.l(), false);
        }
        jitter *= 10.0;
    }
    (DMatrix::from_diagonal(&cov.diagonal().map(|v| v.max(0.0).sqrt())), false)
}

/// The `k` best sample indices, best first: descending score, NaN last, ties by index.
/// A selection then a sort of the `k` (the comparator is a total order, so the result is
/// the same as a stable full sort, at O(M + K log K)).
fn rank_top(scores: &[f64], k: usize) -> Vec<usize> {
    let better = |&i: &usize, &j: &usize| match (scores[i].is_nan(), scores[j].is_nan()) {
        (false, false) => scores[j].partial_cmp(&scores[i]).unwrap_or(Ordering::Equal).then(i.cmp(&j)),
        (a, b) => a.cmp(&b).then(i.cmp(&j)),
    };
    let mut order: Vec<usize> = (0..scores.len()).collect();
    let k = k.min(order.len());
    if k == 0 {
        return Vec::new();
    }
    if k < order.len() {
        order.select_nth_unstable_by(k - 1, better);
        order.truncate(k);
    }
    order.sort_unstable_by(better);
    order
}

impl CemPlanner {
    pub fn new(cfg: CemConfig) -> CoreResult<Self> {
        cfg.validate()?;
        let dim = cfg.dim();
        let a = cfg.action_dim;
        let (low32, high32): (Vec<f64>, Vec<f64>) =
            (0..dim).map(|i| f32_interval(cfg.low[i % a], cfg.high[i % a])).unzip();
        let rng = match cfg.seed {
            Some(s) => StdRng::seed_from_u64(s),
            None => StdRng::from_os_rng(),
        };
        let noise = (cfg.noise_beta > 0.0).then(|| ColouredNoise::new(cfg.horizon, cfg.noise_beta));
        let mut planner = CemPlanner {
            dim,
            rng,
            mean: DVector::zeros(dim),
            spread: Spread::Diag { std: DVector::zeros(dim) },
            low32,
            high32,
            noise,
            iteration: 0,
            pending: None,
            kept: Vec::new(),
            best: None,
            cfg,
        };
        planner.reset_distribution();
        Ok(planner)
    }

    pub fn config(&self) -> &CemConfig {
        &self.cfg
    }

    /// Dimension `D` of the search distribution (`A` tied, `H·A` untied).
    pub fn dim(&self) -> usize {
        self.dim
    }

    /// Rounds told since construction, `reset` or `shift`.
    pub fn iteration(&self) -> usize {
        self.iteration
    }

    /// Whether an `ask` is waiting for its `tell`.
    pub fn has_pending(&self) -> bool {
        self.pending.is_some()
    }

    /// Initial per-dimension std: `init_std` (or half the range), floored at `min_std`.
    fn init_std(&self) -> DVector<f64> {
        let a = self.cfg.action_dim;
        DVector::from_fn(self.dim, |i, _| {
            let s = match &self.cfg.init_std {
                Some(v) => v[i % a],
                None => 0.5 * (self.cfg.high[i % a] - self.cfg.low[i % a]),
            };
            s.max(self.cfg.min_std)
        })
    }

    /// Covariance back to `diag(init_std²)`.
    fn reset_spread(&mut self) {
        let std = self.init_std();
        self.spread = match self.cfg.covariance {
            CovarianceKind::Diag => Spread::Diag { std },
            CovarianceKind::Full => {
                let cov = DMatrix::from_diagonal(&std.map(|s| s * s));
                let (chol, chol_is_exact) = robust_cholesky(&cov);
                Spread::Full { cov, chol, chol_is_exact }
            }
        };
    }

    /// Mean to the centre of the bounds and covariance to its initial value.
    fn reset_distribution(&mut self) {
        let a = self.cfg.action_dim;
        self.mean = DVector::from_fn(self.dim, |i, _| 0.5 * (self.cfg.low[i % a] + self.cfg.high[i % a]));
        self.reset_spread();
    }

    /// Clears all state between episodes: mean to the centre of the bounds, covariance to
    /// `diag(init_std²)`, best, kept elites, pending samples and the round counter.
    /// `seed = None` keeps the random stream going (episodes differ); `Some(s)` reseeds it,
    /// so `reset(Some(s))` behaves like a fresh planner built with `seed = s`.
    pub fn reset(&mut self, seed: Option<u64>) {
        if let Some(s) = seed {
            self.rng = StdRng::seed_from_u64(s);
        }
        self.reset_distribution();
        self.iteration = 0;
        self.pending = None;
        self.kept.clear();
        self.best = None;
    }

    /// Warm start for the next MPC step: the mean drops its first step and repeats its last
    /// (unchanged with tied actions), kept elites shift the same way, the covariance returns
    /// to `diag(init_std²)` (the previous fit is too narrow once the plan moved on), and the
    /// best, pending samples and round counter are cleared.
    pub fn shift(&mut self) {
        if !self.cfg.tie_actions {
            let a = self.cfg.action_dim;
            shift_sequence(self.mean.as_mut_slice(), a);
            for row in self.kept.chunks_mut(self.dim) {
                shift_sequence(row, a);
            }
        }
        self.reset_spread();
        self.iteration = 0;
        self.pending = None;
        self.best = None;
    }

    /// Samples and elites the next `ask(samples, elites)` uses: `samples` (default `M`)
    /// shrunk by `population_decay^iteration`, never below `min(2K, samples)`.
    pub fn population(&self, samples: Option<usize>, elites: Option<usize>) -> CoreResult<(usize, usize)> {
        let base = samples.unwrap_or(self.cfg.samples);
        let k = elites.unwrap_or(self.cfg.elites);
        check_counts(base, k)?;
        let m = if self.cfg.population_decay < 1.0 {
            let decayed = (base as f64 * self.cfg.population_decay.powi(self.iteration.min(i32::MAX as usize) as i32)).round() as usize;
            decayed.max(base.min(2 * k)).min(base)
        } else {
            base
        };
        check_population_size(m, self.cfg.horizon * self.cfg.action_dim)?;
        Ok((m, k))
    }

    /// Draws one round of action sequences, float32 `M×H×A` row-major; their scores go to
    /// `tell`. With `keep_elites > 0` the first rows are the previous round's kept elites.
    /// A second `ask` before `tell` replaces the pending samples.
    pub fn ask(&mut self, samples: Option<usize>, elites: Option<usize>) -> CoreResult<Vec<f32>> {
        let (m, k) = self.population(samples, elites)?;
        let d = self.dim;
        let mut rows = try_filled(m * d, 0.0f64, "samples")?;
        let reused = (self.kept.len() / d).min(m);
        rows[..reused * d].copy_from_slice(&self.kept[..reused * d]);
        // Blocks of rows keep the noise buffer small and the products gemm-sized.
        for block in rows[reused * d..].chunks_mut(ASK_BLOCK_ROWS * d) {
            let z = self.standard_noise(block.len() / d);
            self.transform(&z, block);
            for row in block.chunks_mut(d) {
                for (i, x) in row.iter_mut().enumerate() {
                    // Rounded to f32 so that the refit sees exactly the values the caller scored.
                    *x = x.clamp(self.low32[i], self.high32[i]) as f32 as f64;
                }
            }
        }
        let actions = self.expand_rows(&rows, m);
        self.pending = Some(Pending { samples: rows, count: m, elites: k });
        Ok(actions)
    }

    /// `rows` draws of `z ~ N(0, I)` over the search dimensions (`rows × D`, row-major),
    /// coloured along the horizon if configured. The stream is consumed row by row: all of
    /// one row's normals (per action, its Fourier coefficients) before the next row's.
    fn standard_noise(&mut self, rows: usize) -> Vec<f64> {
        let d = self.dim;
        match &self.noise {
            Some(noise) => {
                // Coloured noise is untied: D = H·A, z[r][t·A + a] = sequence (r, a) at t.
                let (h, a_n) = (self.cfg.horizon, self.cfg.action_dim);
                let sequences = noise.sample_rows(&mut self.rng, rows * a_n);
                let mut z = vec![0.0; rows * d];
                for (ra, seq) in sequences.chunks_exact(h).enumerate() {
                    let (r, a) = (ra / a_n, ra % a_n);
                    for (t, v) in seq.iter().enumerate() {
                        z[r * d + t * a_n + a] = *v;
                    }
                }
                z
            }
            None => (0..rows * d).map(|_| self.rng.sample(StandardNormal)).collect(),
        }
    }

    /// `out = mean + L z` (full) or `mean + std ∘ z` (diagonal), row by row (`z`, `out`:
    /// `rows × D`, row-major).
    fn transform(&self, z: &[f64], out: &mut [f64]) {
        let d = self.dim;
        for row in out.chunks_mut(d) {
            row.copy_from_slice(self.mean.as_slice());
        }
        match &self.spread {
            Spread::Diag { std } => {
                for (row, zr) in out.chunks_mut(d).zip(z.chunks(d)) {
                    for i in 0..d {
                        row[i] += std[i] * zr[i];
                    }
                }
            }
            Spread::Full { chol, .. } => {
                // out += z · Lᵀ as one gemm: (z · Lᵀ)ᵀ = L · zᵀ, and the row-major `rows × D`
                // buffers read column-major are exactly the `D × rows` transposes.
                let rows = out.len() / d;
                let spread = chol * DMatrix::from_column_slice(d, rows, z);
                for (x, v) in out.iter_mut().zip(spread.as_slice()) {
                    *x += v;
                }
            }
        }
    }

    /// Search-space rows (`n×D`) to action sequences (`n×H×A`, float32).
    fn expand_rows(&self, rows: &[f64], n: usize) -> Vec<f32> {
        let (h, a) = (self.cfg.horizon, self.cfg.action_dim);
        let mut out = Vec::with_capacity(n * h * a);
        for row in rows.chunks(self.dim) {
            if self.cfg.tie_actions {
                for _ in 0..h {
                    out.extend(row.iter().map(|&v| v as f32));
                }
            } else {
                out.extend(row.iter().map(|&v| v as f32));
            }
        }
        out
    }

    /// Scores for the pending `ask` (higher is better, NaN ranks last); refits the
    /// distribution to the top `elites` (default: the `ask`'s) and updates the best.
    pub fn tell(&mut self, scores: &[f64], elites: Option<usize>) -> CoreResult<()> {
        let pending = self
            .pending
            .as_ref()
            .ok_or_else(|| CoreError::state("tell: no pending samples; call ask() first (each ask takes one tell)"))?;
        if scores.len() != pending.count {
            return Err(CoreError::value(
                "scores",
                format!("expected {} scores (one per asked sample), got {}", pending.count, scores.len()),
            ));
        }
        let k = elites.unwrap_or(pending.elites);
        check_counts(pending.count, k)?;
        let pending = self.pending.take().expect("checked above");
        let d = self.dim;
        let order = rank_top(scores, k);
        let row = |i: usize| &pending.samples[i * d..(i + 1) * d];

        let top = order[0];
        if !scores[top].is_nan() && self.best.as_ref().is_none_or(|(_, s)| scores[top] > *s) {
            self.best = Some((row(top).to_vec(), scores[top]));
        }

        let elite_rows: Vec<&[f64]> = order[..k].iter().map(|&i| row(i)).collect();
        let fit_mean = DVector::from_fn(d, |i, _| elite_rows.iter().map(|r| r[i]).sum::<f64>() / k as f64);
        let alpha = self.cfg.momentum;
        let min_var = self.cfg.min_std * self.cfg.min_std;
        match &mut self.spread {
            Spread::Diag { std } => {
                for i in 0..d {
                    let var = elite_rows.iter().map(|r| (r[i] - fit_mean[i]).powi(2)).sum::<f64>() / k as f64;
                    std[i] = (alpha * std[i] + (1.0 - alpha) * var.sqrt()).max(self.cfg.min_std);
                }
            }
            Spread::Full { cov, chol, chol_is_exact } => {
                let devs: Vec<f64> =
                    elite_rows.iter().flat_map(|r| (0..d).map(|i| r[i] - fit_mean[i])).collect();
                let devs = DMatrix::from_row_slice(k, d, &devs);
                let scatter = devs.transpose() * &devs;
                // The lower triangle is used and mirrored, so the matrix is exactly symmetric.
                for i in 0..d {
                    for j in 0..=i {
                        let fit = scatter[(i, j)] / k as f64;
                        let v = alpha * cov[(i, j)] + (1.0 - alpha) * fit;
                        cov[(i, j)] = v;
                        cov[(j, i)] = v;
                    }
                }
                for i in 0..d {
                    cov[(i, i)] = cov[(i, i)].max(min_var);
                }
                (*chol, *chol_is_exact) = robust_cholesky(cov);
            }
        }
        self.mean = &self.mean * alpha + fit_mean * (1.0 - alpha);

        let keep = ((self.cfg.keep_elites * k as f64).round() as usize).min(k);
        self.kept.clear();
        for &i in &order[..keep] {
            self.kept.extend_from_slice(row(i));
        }
        self.iteration += 1;
        Ok(())
    }

    /// Best sequence (float32 `H×A`) and its score since the last `reset`/`shift`, or `None`
    /// if no finite-or-infinite (non-NaN) score was told since.
    pub fn best(&self) -> Option<(Vec<f32>, f64)> {
        self.best.as_ref().map(|(row, s)| (self.expand_rows(row, 1), *s))
    }

    /// What a `plan` returns: the best sequence and score, or the mean (clipped to the
    /// bounds) with a NaN score when every score was NaN.
    pub fn best_or_mean(&self) -> (Vec<f32>, f64) {
        self.best().unwrap_or_else(|| {
            let clipped: Vec<f64> =
                (0..self.dim).map(|i| self.mean[i].clamp(self.low32[i], self.high32[i])).collect();
            (self.expand_rows(&clipped, 1), f64::NAN)
        })
    }

    /// Mean action sequence, float32 `H×A`.
    pub fn mean_actions(&self) -> Vec<f32> {
        self.expand_rows(self.mean.as_slice(), 1)
    }

    /// Marginal std per step and action, float32 `H×A`.
    pub fn std_actions(&self) -> Vec<f32> {
        let std: Vec<f64> = match &self.spread {
            Spread::Diag { std } => std.iter().copied().collect(),
            Spread::Full { cov, .. } => cov.diagonal().iter().map(|v| v.sqrt()).collect(),
        };
        self.expand_rows(&std, 1)
    }

    /// Covariance of the search distribution, `D×D` row-major (diagonal for `Diag`).
    pub fn covariance(&self) -> Vec<f64> {
        let cov = match &self.spread {
            Spread::Diag { std } => DMatrix::from_diagonal(&std.map(|s| s * s)),
            Spread::Full { cov, .. } => cov.clone(),
        };
        // nalgebra is column-major; the matrix is symmetric, but transpose to be exact.
        cov.transpose().as_slice().to_vec()
    }

    /// Whether the last covariance factorisation needed jitter or the diagonal fallback.
    pub fn cholesky_was_regularised(&self) -> bool {
        matches!(&self.spread, Spread::Full { chol_is_exact: false, .. })
    }

    /// Search-space rows (`M×D`) of the pending `ask`, if any.
    pub fn pending_samples(&self) -> Option<&[f64]> {
        self.pending.as_ref().map(|p| p.samples.as_slice())
    }

    /// Number of elites kept for the next population.
    pub fn kept_count(&self) -> usize {
        self.kept.len() / self.dim
    }
}

/// One step forward in time: steps `1..H` move to `0..H-1`, the last step is repeated.
fn shift_sequence(seq: &mut [f64], action_dim: usize) {
    if seq.len() > action_dim {
        seq.copy_within(action_dim.., 0);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cfg(a: usize, h: usize) -> CemConfig {
        CemConfig::new(a, h, vec![-1.0; a], vec![1.0; a])
    }

    fn run(planner: &mut CemPlanner, rounds: usize, f: impl Fn(&[f32]) -> f64) {
        let (h, a) = (planner.config().horizon, planner.config().action_dim);
        for _ in 0..rounds {
            let actions = planner.ask(None, None).unwrap();
            let scores: Vec<f64> = actions.chunks(h * a).map(&f).collect();
            planner.tell(&scores, None).unwrap();
        }
    }

    #[test]
    fn converges_on_quadratic_full_and_diag() {
        for kind in [CovarianceKind::Full, CovarianceKind::Diag] {
            let mut c = cfg(2, 3);
            c.tie_actions = false;
            c.covariance = kind;
            c.samples = 200;
            c.elites = 20;
            let mut p = CemPlanner::new(c).unwrap();
            let target = [0.3, -0.5];
            run(&mut p, 30, |s| -s.iter().enumerate().map(|(i, &v)| (v as f64 - target[i % 2]).powi(2)).sum::<f64>());
            for (i, &m) in p.mean_actions().iter().enumerate() {
                assert!((m as f64 - target[i % 2]).abs() < 0.02, "{kind:?} mean {m}");
            }
            assert!(p.best().unwrap().1 > -1e-3);
        }
    }

    #[test]
    fn samples_stay_inside_bounds_and_tied_rows_repeat() {
        let mut c = CemConfig::new(2, 4, vec![-0.1, 0.0], vec![0.1, 0.3]);
        c.init_std = Some(vec![5.0, 5.0]);
        let mut p = CemPlanner::new(c).unwrap();
        let actions = p.ask(Some(500), None).unwrap();
        for seq in actions.chunks(8) {
            for step in seq.chunks(2) {
                assert_eq!(step, &seq[..2]);
                assert!((-0.1..=0.1).contains(&(step[0] as f64)) && (0.0..=0.3).contains(&(step[1] as f64)));
            }
        }
    }

    #[test]
    fn nan_scores_rank_last_and_never_become_best() {
        let scores = [f64::NAN, 1.0, 3.0, f64::NAN, 2.0, 3.0];
        assert_eq!(rank_top(&scores, 6), vec![2, 5, 4, 1, 0, 3]);
        assert_eq!(rank_top(&scores, 3), vec![2, 5, 4]);
        assert_eq!(rank_top(&scores, 5), vec![2, 5, 4, 1, 0]);
        let mut p = CemPlanner::new(cfg(1, 1)).unwrap();
        p.ask(Some(4), Some(2)).unwrap();
        p.tell(&[f64::NAN; 4], None).unwrap();
        assert!(p.best().is_none());
        assert!(p.best_or_mean().1.is_nan());
    }

    #[test]
    fn refit_is_the_elite_mean_and_biased_covariance() {
        let mut c = cfg(2, 1);
        c.min_std = 0.0;
        let mut p = CemPlanner::new(c).unwrap();
        p.ask(Some(6), Some(3)).unwrap();
        let rows = p.pending_samples().unwrap().to_vec();
        let scores = [0.0, 5.0, 1.0, 4.0, 3.0, -1.0];
        p.tell(&scores, None).unwrap();
        let elites = [1usize, 3, 4];
        let mu: Vec<f64> = (0..2).map(|i| elites.iter().map(|&e| rows[e * 2 + i]).sum::<f64>() / 3.0).collect();
        let cov = p.covariance();
        for i in 0..2 {
            assert!((p.mean[i] - mu[i]).abs() < 1e-12);
            for j in 0..2 {
                let want = elites.iter().map(|&e| (rows[e * 2 + i] - mu[i]) * (rows[e * 2 + j] - mu[j])).sum::<f64>() / 3.0;
                assert!((cov[i * 2 + j] - want).abs() < 1e-12);
            }
        }
        assert_eq!(p.best().unwrap().0, vec![rows[2] as f32, rows[3] as f32]);
    }

    #[test]
    fn rank_deficient_fit_still_factorises() {
        let mut c = cfg(3, 4);
        c.tie_actions = false;
        c.min_std = 0.0;
        let mut p = CemPlanner::new(c).unwrap();
        p.ask(Some(3), Some(2)).unwrap();
        p.tell(&[1.0, 2.0, 3.0], None).unwrap();
        assert!(p.cholesky_was_regularised());
        let actions = p.ask(Some(10), Some(2)).unwrap();
        assert!(actions.iter().all(|v| v.is_finite()));
    }

    #[test]
    fn state_errors() {
        let mut p = CemPlanner::new(cfg(2, 3)).unwrap();
        assert!(matches!(p.tell(&[0.0; 40], None), Err(CoreError::InvalidState { .. })));
        p.ask(None, None).unwrap();
        assert!(matches!(p.tell(&[0.0; 39], None), Err(CoreError::InvalidValue { arg: "scores", .. })));
        assert!(matches!(p.tell(&[0.0; 40], Some(41)), Err(CoreError::InvalidValue { arg: "elites", .. })));
        p.tell(&[0.0; 40], None).unwrap();
        assert!(matches!(p.tell(&[0.0; 40], None), Err(CoreError::InvalidState { .. })));
        assert!(matches!(p.ask(Some(5), None), Err(CoreError::InvalidValue { arg: "elites", .. })));
    }

    #[test]
    fn invalid_configs_name_their_argument() {
        let base = cfg(2, 3);
        type Edit = Box<dyn Fn(&mut CemConfig)>;
        let cases: Vec<(&str, Edit)> = vec![
            ("action_dim", Box::new(|c| c.action_dim = 0)),
            ("action_dim", Box::new(|c| c.action_dim = usize::MAX)),
            ("horizon", Box::new(|c| c.horizon = usize::MAX / 2)),
            ("horizon", Box::new(|c| c.horizon = 0)),
            ("low", Box::new(|c| c.low = vec![0.0])),
            ("high", Box::new(|c| c.high[1] = f64::NAN)),
            ("low", Box::new(|c| c.low[0] = 2.0)),
            ("samples", Box::new(|c| c.samples = 0)),
            ("elites", Box::new(|c| c.elites = 0)),
            ("elites", Box::new(|c| c.elites = 41)),
            ("iterations", Box::new(|c| c.iterations = 0)),
            ("init_std", Box::new(|c| c.init_std = Some(vec![-1.0, 1.0]))),
            ("min_std", Box::new(|c| c.min_std = f64::INFINITY)),
            ("noise_beta", Box::new(|c| c.noise_beta = 1.0)),
            ("noise_beta", Box::new(|c| {
                c.tie_actions = false;
                c.covariance = CovarianceKind::Diag;
                c.horizon = MAX_NOISE_HORIZON + 1;
                c.noise_beta = 1.0;
            })),
            ("keep_elites", Box::new(|c| c.keep_elites = 1.5)),
            ("population_decay", Box::new(|c| c.population_decay = 0.0)),
            ("momentum", Box::new(|c| c.momentum = 1.0)),
            ("samples", Box::new(|c| c.samples = usize::MAX)),
        ];
        for (arg, edit) in cases {
            let mut c = base.clone();
            edit(&mut c);
            match CemPlanner::new(c) {
                Err(CoreError::InvalidValue { arg: got, .. }) => assert_eq!(got, arg),
                other => panic!("{arg}: expected an error, got {other:?}"),
            }
        }
        assert!(CovarianceKind::parse("spherical").is_err());
    }

    #[test]
    fn coloured_noise_has_unit_variance_and_lag_one_correlation() {
        let n = 16;
        let mut rng = StdRng::seed_from_u64(1);
        for (beta, lo, hi) in [(0.0, -0.1, 0.1), (2.0, 0.6, 1.0)] {
            let noise = ColouredNoise::new(n, beta);
            let (mut var, mut lag1) = (0.0, 0.0);
            let trials = 4000;
            for y in noise.sample_rows(&mut rng, trials).chunks(n) {
                var += y.iter().map(|v| v * v).sum::<f64>() / n as f64;
                lag1 += y.windows(2).map(|w| w[0] * w[1]).sum::<f64>() / (n - 1) as f64;
            }
            let (var, rho) = (var / trials as f64, lag1 / var);
            assert!((var - 1.0).abs() < 0.05, "beta {beta}: var {var}");
            assert!(rho > lo && rho < hi, "beta {beta}: lag-1 correlation {rho}");
        }
    }

    /// The naive per-sample `mean + L z` with the planner's own random stream.
    fn naive_full_samples(p: &CemPlanner, m: usize) -> Vec<f64> {
        let mut rng = p.rng.clone();
        let Spread::Full { chol, .. } = &p.spread else { panic!("full covariance expected") };
        let d = p.dim;
        let mut out = Vec::new();
        for _ in 0..m {
            let z: Vec<f64> = (0..d).map(|_| rng.sample(StandardNormal)).collect();
            for i in 0..d {
                let x = p.mean[i] + (0..=i).map(|j| chol[(i, j)] * z[j]).sum::<f64>();
                out.push(x.clamp(p.low32[i], p.high32[i]) as f32 as f64);
            }
        }
        out
    }

    #[test]
    fn full_covariance_samples_are_mean_plus_cholesky_times_noise() {
        // D = 8 and 300 rows: the blocked gemm path (several blocks, sizes above nalgebra's
        // small-matrix cut-off) against the textbook loop.
        let mut c = CemConfig::new(2, 4, vec![-3.0, -2.0], vec![3.0, 2.5]);
        c.tie_actions = false;
        let mut p = CemPlanner::new(c).unwrap();
        let first = p.ask(Some(60), Some(20)).unwrap();
        let scores: Vec<f64> = first.chunks(8).map(|s| -s.iter().map(|v| (*v as f64 - 0.4).powi(2)).sum::<f64>()).collect();
        p.tell(&scores, None).unwrap();
        assert!(!p.cholesky_was_regularised());
        let want = naive_full_samples(&p, 300);
        p.ask(Some(300), Some(20)).unwrap();
        for (g, w) in p.pending_samples().unwrap().iter().zip(&want) {
            assert!((g - w).abs() <= 1e-6 * (1.0 + w.abs()), "{g} vs {w}");
        }
    }

    #[test]
    fn coloured_samples_are_the_inverse_dft_of_the_drawn_coefficients() {
        let (h, a_n) = (6usize, 2usize);
        let mut c = CemConfig::new(a_n, h, vec![-1e3; a_n], vec![1e3; a_n]);
        c.tie_actions = false;
        c.covariance = CovarianceKind::Diag;
        c.noise_beta = 1.5;
        c.init_std = Some(vec![0.5; a_n]); // no sample reaches the bounds
        let mut p = CemPlanner::new(c).unwrap();
        let mut rng = p.rng.clone();
        let m = 7;
        p.ask(Some(m), Some(1)).unwrap();
        let got = p.pending_samples().unwrap().to_vec();
        let noise = p.noise.clone().unwrap();
        let Spread::Diag { std } = &p.spread else { panic!() };
        for r in 0..m {
            for a in 0..a_n {
                let coef: Vec<f64> = (0..2 * noise.freqs).map(|_| rng.sample(StandardNormal)).collect();
                for t in 0..h {
                    let z: f64 = (0..2 * noise.freqs).map(|q| coef[q] * noise.basis_t[(t, q)]).sum();
                    let i = t * a_n + a;
                    let want = (p.mean[i] + std[i] * z) as f32 as f64;
                    assert!((got[r * h * a_n + i] - want).abs() < 1e-9, "row {r} step {t} action {a}");
                }
            }
        }
    }

    #[test]
    fn shift_moves_untied_mean_one_step() {
        let mut c = cfg(1, 3);
        c.tie_actions = false;
        let mut p = CemPlanner::new(c).unwrap();
        p.mean = DVector::from_vec(vec![0.1, 0.2, 0.3]);
        p.shift();
        assert_eq!(p.mean.as_slice(), &[0.2, 0.3, 0.3]);
        assert_eq!(p.covariance(), CemPlanner::new(p.config().clone()).unwrap().covariance());
    }

    #[test]
    fn kept_elites_lead_the_next_population() {
        let mut c = cfg(1, 2);
        c.tie_actions = false;
        c.keep_elites = 0.5;
        let mut p = CemPlanner::new(c).unwrap();
        p.ask(Some(8), Some(4)).unwrap();
        let rows = p.pending_samples().unwrap().to_vec();
        p.tell(&[0.0, 7.0, 1.0, 6.0, 2.0, 5.0, 3.0, 4.0], None).unwrap();
        assert_eq!(p.kept_count(), 2);
        p.ask(Some(8), Some(4)).unwrap();
        let next = p.pending_samples().unwrap();
        assert_eq!(&next[..2], &rows[2..4]); // sample 1 (score 7)
        assert_eq!(&next[2..4], &rows[6..8]); // sample 3 (score 6)
    }

    #[test]
    fn momentum_blends_old_and_fitted_mean() {
        let mut c = cfg(1, 1);
        c.momentum = 0.25;
        let mut p = CemPlanner::new(c).unwrap();
        p.ask(Some(4), Some(2)).unwrap();
        let rows = p.pending_samples().unwrap().to_vec();
        p.tell(&[1.0, 0.0, 3.0, 2.0], None).unwrap();
        let fit = (rows[2] + rows[3]) / 2.0;
        assert!((p.mean[0] - 0.75 * fit).abs() < 1e-12); // old mean 0
    }

    #[test]
    fn population_decays_to_twice_the_elites() {
        let mut c = cfg(1, 1);
        c.population_decay = 0.5;
        let mut p = CemPlanner::new(c).unwrap();
        let mut sizes = Vec::new();
        for _ in 0..4 {
            let n = p.ask(None, None).unwrap().len();
            sizes.push(n);
            p.tell(&vec![0.0; n], None).unwrap();
        }
        assert_eq!(sizes, vec![40, 20, 20, 20]);
    }
}
