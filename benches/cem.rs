//! Criterion bench of one CEM round (ask + tell) at M = 1000, H = 3, A = 2: tied and untied
//! actions, full and diagonal covariance, plus the paper's replanning round (M = 20); and
//! one `ask` at the largest full covariance (D = 256) and coloured-noise horizon (H = 256),
//! the sizes whose per-value cost grows with D or H.
use _core::cem::{CemConfig, CemPlanner, CovarianceKind};
use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion};
use std::hint::black_box;

fn planner(tie_actions: bool, covariance: CovarianceKind, samples: usize) -> CemPlanner {
    let mut cfg = CemConfig::new(2, 3, vec![-1.0; 2], vec![1.0; 2]);
    cfg.samples = samples;
    cfg.elites = (samples / 10).max(1);
    cfg.tie_actions = tie_actions;
    cfg.covariance = covariance;
    CemPlanner::new(cfg).expect("valid bench configuration")
}

/// Fixed scores (a permutation, so selection does real work): the cost of a round does not
/// depend on the values, so the bench times ask + tell alone, not an objective.
fn scores(samples: usize) -> Vec<f64> {
    (0..samples).map(|i| ((i * 7919) % samples) as f64).collect()
}

fn bench_cem(c: &mut Criterion) {
    let mut group = c.benchmark_group("cem_ask_tell");
    for samples in [1000usize, 20] {
        for (tie, tie_name) in [(true, "tied"), (false, "untied")] {
            for covariance in [CovarianceKind::Full, CovarianceKind::Diag] {
                let id = BenchmarkId::new(format!("{tie_name}_{}", covariance.name()), format!("M{samples}"));
                let mut p = planner(tie, covariance, samples);
                let scores = scores(samples);
                group.bench_function(id, |b| {
                    b.iter(|| {
                        black_box(p.ask(None, None).expect("ask"));
                        p.tell(black_box(&scores), None).expect("tell");
                    })
                });
            }
        }
    }
    group.finish();

    let mut group = c.benchmark_group("cem_ask_at_limits");
    group.sample_size(10);
    let limits = [
        ("full_D256_M300", CovarianceKind::Full, 0.0, 300),
        ("coloured_H256_M2000", CovarianceKind::Diag, 2.0, 2000),
    ];
    for (name, covariance, noise_beta, samples) in limits {
        let mut cfg = CemConfig::new(1, 256, vec![-1.0], vec![1.0]);
        cfg.tie_actions = false;
        cfg.covariance = covariance;
        cfg.noise_beta = noise_beta;
        cfg.samples = samples;
        let mut p = CemPlanner::new(cfg).expect("valid bench configuration");
        group.bench_function(name, |b| b.iter(|| black_box(p.ask(None, None).expect("ask"))));
    }
    group.finish();
}

criterion_group!(benches, bench_cem);
criterion_main!(benches);
