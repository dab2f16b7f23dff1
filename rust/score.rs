//! Scores of predicted designated-pixel distributions against goal positions.
//!
//! Higher is better. With `P_{p,t}` the distribution of pixel p after step t and `g_p` its
//! goal (row, col), the score of one sample is `Σ_t s_t · Σ_p w_p · cost(P_{p,t}, g_p)`:
//! * `LogProb`, `goal_sigma = 0` (the paper): `log(P(g) + eps)`, where `P(g)` at a
//!   fractional goal is the bilinear interpolation of the four neighbouring pixels (the
//!   same weights that split a fractional start pixel).
//! * `LogProb`, `goal_sigma = σ > 0`: `log(Σ_yx P(y,x)·exp(−‖(y,x)−g‖²/2σ²) + eps)`, which
//!   stays informative when no probability reaches the goal pixel itself. The Gaussian
//!   weight is computed as exactly 1 at distance 0, so a σ so small that `1/2σ²` overflows
//!   (σ below ~1e-154) still gives a finite score: the limit σ → 0, where only a goal
//!   exactly on a pixel collects probability (`0·∞` would otherwise make it NaN).
//! * `Distance` (expected distance, Ebert et al.): `−Σ_yx P(y,x)·‖(y,x)−g‖ / Σ_yx P(y,x)`.
//!   If no probability mass is left in the image, the distance is the image diagonal (the
//!   largest possible), so such a sample ranks last instead of producing NaN.
//!
//! `s_t` (step weights) default to scoring only the last step; `w_p` default to ones.
//! Every sum runs over the support window only: outside it the distribution is zero.
use crate::error::{CoreError, CoreResult};
use crate::flow::{map_tasks, propagate_task, FlowOperator, Lanes, Point, Window, LANES};

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Cost {
    LogProb,
    Distance,
}

impl Cost {
    pub fn parse(name: &str) -> CoreResult<Cost> {
        match name {
            "logprob" => Ok(Cost::LogProb),
            "distance" => Ok(Cost::Distance),
            other => Err(CoreError::value(
                "cost",
                format!("unknown cost {other:?}; expected \"logprob\" or \"distance\""),
            )),
        }
    }
}

/// Scoring options as the caller gives them; `resolve` checks them against P and H.
#[derive(Clone, Debug)]
pub struct ScoreOptions {
    pub cost: Cost,
    pub eps: f64,
    pub goal_sigma: f64,
    pub pixel_weights: Option<Vec<f64>>,
    pub step_weights: Option<Vec<f64>>,
}

impl Default for ScoreOptions {
    fn default() -> Self {
        ScoreOptions { cost: Cost::LogProb, eps: 1e-12, goal_sigma: 0.0, pixel_weights: None, step_weights: None }
    }
}

/// Validated options with the weights filled in.
#[derive(Clone, Debug)]
struct Resolved {
    cost: Cost,
    eps: f64,
    goal_sigma: f64,
    pixel_weights: Vec<f64>,
    step_weights: Vec<f64>,
}

fn check_weights(arg: &'static str, weights: &[f64], expected: usize, what: &str) -> CoreResult<()> {
    if weights.len() != expected {
        return Err(CoreError::value(
            arg,
            format!("needs one weight per {what} ({expected}), got {}", weights.len()),
        ));
    }
    if let Some(bad) = weights.iter().find(|v| !v.is_finite() || **v < 0.0) {
        return Err(CoreError::value(arg, format!("weights must be finite and >= 0, got {bad:?}")));
    }
    Ok(())
}

impl ScoreOptions {
    fn resolve(&self, n_pixels: usize, n_steps: usize) -> CoreResult<Resolved> {
        if !(self.eps.is_finite() && self.eps > 0.0) {
            return Err(CoreError::value("eps", format!("must be finite and > 0, got {:?}", self.eps)));
        }
        if !(self.goal_sigma.is_finite() && self.goal_sigma >= 0.0) {
            return Err(CoreError::value(
                "goal_sigma",
                format!("must be finite and >= 0, got {:?}", self.goal_sigma),
            ));
        }
        if self.goal_sigma > 0.0 && self.cost != Cost::LogProb {
            return Err(CoreError::value("goal_sigma", "only applies to cost=\"logprob\""));
        }
        let pixel_weights = self.pixel_weights.clone().unwrap_or_else(|| vec![1.0; n_pixels]);
        check_weights("pixel_weights", &pixel_weights, n_pixels, "pixel")?;
        let step_weights = self.step_weights.clone().unwrap_or_else(|| {
            let mut last_only = vec![0.0; n_steps];
            last_only[n_steps - 1] = 1.0;
            last_only
        });
        check_weights("step_weights", &step_weights, n_steps, "step")?;
        Ok(Resolved { cost: self.cost, eps: self.eps, goal_sigma: self.goal_sigma, pixel_weights, step_weights })
    }
}

/// Σ over the window of `weight(y, x) · P(y, x)` for every lane, in f64.
#[inline]
fn weighted_sum(win: Window, values: &[Lanes], mut weight: impl FnMut(usize, usize) -> f64) -> [f64; LANES] {
    let mut sum = [0.0f64; LANES];
    for y in win.y0..win.y1 {
        for x in win.x0..win.x1 {
            let wt = weight(y, x);
            let v = &values[win.index(y, x)];
            for l in 0..LANES {
                sum[l] += wt * v[l] as f64;
            }
        }
    }
    sum
}

/// Cost of one distribution (window + values) for every lane.
fn step_cost(opts: &Resolved, goal: Point, goal_taps: &[(usize, usize, f64)], win: Window, values: &[Lanes], diagonal: f64) -> [f64; LANES] {
    let dist2 = |y: usize, x: usize| {
        let (dy, dx) = (y as f64 - goal.row, x as f64 - goal.col);
        dy * dy + dx * dx
    };
    match opts.cost {
        Cost::LogProb => {
            let p_goal = if opts.goal_sigma > 0.0 {
                let inv = 1.0 / (2.0 * opts.goal_sigma * opts.goal_sigma);
                let gauss = |d2: f64| if d2 == 0.0 { 1.0 } else { (-d2 * inv).exp() };
                weighted_sum(win, values, |y, x| gauss(dist2(y, x)))
            } else {
                let mut p = [0.0f64; LANES];
                for &(y, x, wt) in goal_taps.iter().filter(|(y, x, _)| win.contains(*y, *x)) {
                    let v = &values[win.index(y, x)];
                    for l in 0..LANES {
                        p[l] += wt * v[l] as f64;
                    }
                }
                p
            };
            p_goal.map(|p| (p + opts.eps).ln())
        }
        Cost::Distance => {
            let expected = weighted_sum(win, values, |y, x| dist2(y, x).sqrt());
            let mass = weighted_sum(win, values, |_, _| 1.0);
            let mut cost = [0.0f64; LANES];
            for l in 0..LANES {
                cost[l] = -if mass[l] > 0.0 { expected[l] / mass[l] } else { diagonal };
            }
            cost
        }
    }
}

/// Scores `[M]` of the operator's samples: pixels start at `pixels` and are scored
/// against `goals` (one goal per pixel). No full-image map is ever built.
pub fn score<Op: FlowOperator>(op: &Op, pixels: &[Point], goals: &[Point], options: &ScoreOptions) -> CoreResult<Vec<f64>> {
    if goals.len() != pixels.len() {
        return Err(CoreError::value(
            "goals",
            format!("needs one goal per pixel: {} pixels but {} goals", pixels.len(), goals.len()),
        ));
    }
    let geo = op.geometry();
    let opts = options.resolve(pixels.len(), geo.steps)?;
    let (h, w) = (geo.height as f64, geo.width as f64);
    let diagonal = ((h - 1.0).powi(2) + (w - 1.0).powi(2)).sqrt();
    let n_pixels = pixels.len();
    let per_task = map_tasks(op, pixels, |task, scratch| {
        let goal = goals[task.pixel];
        let goal_taps = goal.bilinear_taps();
        let pixel_weight = opts.pixel_weights[task.pixel];
        let mut total = [0.0f64; LANES];
        propagate_task(op, task, scratch, &mut |t, win, values| {
            let weight = opts.step_weights[t] * pixel_weight;
            if weight == 0.0 {
                return;
            }
            let cost = step_cost(&opts, goal, &goal_taps, win, values, diagonal);
            for l in 0..LANES {
                total[l] += weight * cost[l];
            }
        })?;
        Ok(total)
    })?;
    // Sum pixels in a fixed order so results do not depend on the thread count.
    Ok((0..geo.samples)
        .map(|m| {
            let (group, lane) = (m / LANES, m % LANES);
            (0..n_pixels).map(|p| per_task[group * n_pixels + p][lane]).sum()
        })
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::flow::tests::{cdna_full_reference, random_cdna, TestRng};
    use crate::flow::CdnaFlow;

    /// Straight-from-the-definition scores over full-image f64 maps.
    fn reference_cost(map: &[f64], w: usize, goal: Point, opts: &ScoreOptions, diagonal: f64) -> f64 {
        let at = |y: usize, x: usize| map[y * w + x];
        let positions = (0..map.len()).map(|i| (i / w, i % w));
        let d = |(y, x): (usize, usize)| ((y as f64 - goal.row).powi(2) + (x as f64 - goal.col).powi(2)).sqrt();
        match opts.cost {
            Cost::LogProb if opts.goal_sigma > 0.0 => {
                let s: f64 = positions.map(|p| at(p.0, p.1) * (-d(p).powi(2) / (2.0 * opts.goal_sigma.powi(2))).exp()).sum();
                (s + opts.eps).ln()
            }
            Cost::LogProb => {
                let p: f64 = goal.bilinear_taps().iter().map(|&(y, x, wt)| wt * at(y, x)).sum();
                (p + opts.eps).ln()
            }
            Cost::Distance => {
                let mass: f64 = map.iter().sum();
                let e: f64 = positions.map(|p| at(p.0, p.1) * d(p)).sum();
                if mass > 0.0 { -e / mass } else { -diagonal }
            }
        }
    }

    #[test]
    fn scores_match_full_image_reference() {
        let (m, steps, c, k, h, w) = (10, 3, 3, 5, 14, 12);
        let (kernels, masks) = random_cdna(&mut TestRng::new(7), m, steps, c, k, h, w);
        let op = CdnaFlow::new(&kernels, &[m, steps, c, k, k], &masks, &[m, steps, c + 1, h, w]).unwrap();
        let pixels = [Point { row: 5.0, col: 6.0 }, Point { row: 0.5, col: 11.0 }];
        let goals = [Point { row: 6.0, col: 7.5 }, Point { row: 2.0, col: 10.0 }];
        let diagonal = (((h - 1).pow(2) + (w - 1).pow(2)) as f64).sqrt();
        for (cost, sigma) in [(Cost::LogProb, 0.0), (Cost::LogProb, 1.5), (Cost::Distance, 0.0)] {
            let opts = ScoreOptions {
                cost,
                eps: 1e-9,
                goal_sigma: sigma,
                pixel_weights: Some(vec![0.7, 1.3]),
                step_weights: Some(vec![0.2, 0.0, 1.0]),
            };
            let got = score(&op, &pixels, &goals, &opts).unwrap();
            // Reference: propagate prefixes of the horizon on the full image.
            let mut want = vec![0.0; m];
            for t in 0..steps {
                let sw = opts.step_weights.as_ref().unwrap()[t];
                for (p, (&px, &goal)) in pixels.iter().zip(&goals).enumerate() {
                    let prefix = prefix_maps(&kernels, &masks, [m, steps, c, k, h, w], px, t + 1);
                    for s in 0..m {
                        want[s] += sw * opts.pixel_weights.as_ref().unwrap()[p] * reference_cost(&prefix[s], w, goal, &opts, diagonal);
                    }
                }
            }
            for (g, e) in got.iter().zip(&want) {
                assert!((g - e).abs() < 1e-4 * (1.0 + e.abs()), "{cost:?} sigma {sigma}: {g} vs {e}");
            }
        }
    }

    /// Full-image maps after the first `t` steps (a horizon truncated to `t`).
    fn prefix_maps(kernels: &[f32], masks: &[f32], [m, steps, c, k, h, w]: [usize; 6], p: Point, t: usize) -> Vec<Vec<f64>> {
        let kk: Vec<f32> = (0..m).flat_map(|s| kernels[s * steps * c * k * k..(s * steps + t) * c * k * k].to_vec()).collect();
        let mm: Vec<f32> = (0..m).flat_map(|s| masks[s * steps * (c + 1) * h * w..(s * steps + t) * (c + 1) * h * w].to_vec()).collect();
        cdna_full_reference(&kk, &mm, [m, t, c, k, h, w], p)
    }

    #[test]
    fn tiny_goal_sigma_gives_the_sigma_to_zero_limit() {
        let (m, steps, c, k, h, w) = (3, 2, 2, 3, 7, 7);
        let (kernels, masks) = random_cdna(&mut TestRng::new(9), m, steps, c, k, h, w);
        let op = CdnaFlow::new(&kernels, &[m, steps, c, k, k], &masks, &[m, steps, c + 1, h, w]).unwrap();
        let px = [Point { row: 3.0, col: 3.0 }];
        for goal in [Point { row: 4.0, col: 2.0 }, Point { row: 4.5, col: 2.0 }] {
            let exact = score(&op, &px, &[goal], &ScoreOptions::default()).unwrap();
            for sigma in [1e-160, 1e-300, f64::MIN_POSITIVE, 5e-324] {
                let opts = ScoreOptions { goal_sigma: sigma, ..ScoreOptions::default() };
                let got = score(&op, &px, &[goal], &opts).unwrap();
                for (g, e) in got.iter().zip(&exact) {
                    assert!(g.is_finite(), "sigma {sigma}: {g}");
                    // On a pixel: P(g) itself; between pixels no position is at distance 0.
                    let want = if goal.col.fract() == 0.0 && goal.row.fract() == 0.0 { *e } else { 1e-12f64.ln() };
                    assert!((g - want).abs() < 1e-9, "sigma {sigma}: {g} vs {want}");
                }
            }
        }
    }

    #[test]
    fn options_are_validated() {
        let (kernels, masks) = random_cdna(&mut TestRng::new(8), 2, 2, 1, 3, 6, 6);
        let op = CdnaFlow::new(&kernels, &[2, 2, 1, 3, 3], &masks, &[2, 2, 2, 6, 6]).unwrap();
        let px = [Point { row: 1.0, col: 1.0 }];
        let arg_of = |opts: ScoreOptions, goals: &[Point]| match score(&op, &px, goals, &opts).unwrap_err() {
            CoreError::InvalidValue { arg, .. } => arg,
            e => panic!("unexpected {e:?}"),
        };
        let base = ScoreOptions::default();
        assert_eq!(arg_of(ScoreOptions { eps: 0.0, ..base.clone() }, &px), "eps");
        assert_eq!(arg_of(ScoreOptions { goal_sigma: -1.0, ..base.clone() }, &px), "goal_sigma");
        assert_eq!(arg_of(ScoreOptions { pixel_weights: Some(vec![1.0, 1.0]), ..base.clone() }, &px), "pixel_weights");
        assert_eq!(arg_of(ScoreOptions { step_weights: Some(vec![1.0, f64::NAN]), ..base.clone() }, &px), "step_weights");
        assert_eq!(arg_of(base.clone(), &[]), "goals");
        assert!(Cost::parse("l2").is_err());
    }
}
