//! Criterion bench of the planner's hot path: `score_cdna` (windowed CDNA propagation of
//! P = 2 designated pixels + log-probability scoring) at M ∈ {40, 200, 1000}, H = 3,
//! 64×64, C = 5, k = 5, on the default pool and (M = 1000) on 1 and 2 threads; and the
//! dense form at M = 200. Inputs are normalised random flows, made once per size.
use _core::flow::{CdnaFlow, DenseFlow, Point};
use _core::score::{score, ScoreOptions};
use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion};
use std::hint::black_box;
use std::time::Duration;

const H: usize = 3;
const C: usize = 5;
const K: usize = 5;
const SIZE: usize = 64;

/// xorshift in [0, 1): the bench needs no statistical quality, only fixed inputs.
fn uniform(state: &mut u64) -> f32 {
    *state ^= *state << 13;
    *state ^= *state >> 7;
    *state ^= *state << 17;
    ((*state >> 40) as f32 + 0.5) / (1u64 << 24) as f32
}

/// Normalised `values` in groups of `group` (strided by `stride`): each group sums to 1.
fn normalise(values: &mut [f32], block: usize, group: usize, stride: usize) {
    for chunk in values.chunks_exact_mut(block) {
        for start in 0..stride {
            let total: f32 = (0..group).map(|g| chunk[start + g * stride]).sum();
            (0..group).for_each(|g| chunk[start + g * stride] /= total);
        }
    }
}

fn cdna_inputs(m: usize) -> (Vec<f32>, Vec<f32>) {
    let mut state = 0x9E37_79B9_7F4A_7C15u64 ^ m as u64;
    let mut kernels: Vec<f32> = (0..m * H * C * K * K).map(|_| uniform(&mut state)).collect();
    normalise(&mut kernels, K * K, K * K, 1);
    let plane = SIZE * SIZE;
    let mut masks: Vec<f32> = (0..m * H * (C + 1) * plane).map(|_| uniform(&mut state)).collect();
    normalise(&mut masks, (C + 1) * plane, C + 1, plane); // softmax-like over the channel axis
    (kernels, masks)
}

fn pixels_and_goals() -> ([Point; 2], [Point; 2]) {
    let p = |row, col| Point { row, col };
    ([p(20.0, 30.0), p(40.0, 10.0)], [p(22.0, 33.0), p(38.0, 12.0)])
}

fn bench_score_cdna(c: &mut Criterion) {
    let (pixels, goals) = pixels_and_goals();
    let options = ScoreOptions::default();
    let mut group = c.benchmark_group("score_cdna");
    group.sample_size(20).measurement_time(Duration::from_secs(3)).warm_up_time(Duration::from_secs(1));
    for m in [40usize, 200, 1000] {
        let (kernels, masks) = cdna_inputs(m);
        let op = CdnaFlow::new(&kernels, &[m, H, C, K, K], &masks, &[m, H, C + 1, SIZE, SIZE]).expect("valid inputs");
        let mut run = |id: BenchmarkId, threads: usize| {
            _core::threads::set_num_threads(threads).expect("start the bench thread pool");
            group.bench_function(id, |b| b.iter(|| black_box(score(&op, &pixels, &goals, &options).expect("score"))));
        };
        run(BenchmarkId::new("default_threads", format!("M{m}")), 0);
        if m == 1000 {
            run(BenchmarkId::new("threads1", format!("M{m}")), 1);
            run(BenchmarkId::new("threads2", format!("M{m}")), 2);
        }
    }
    _core::threads::set_num_threads(0).expect("restore the default thread pool");
    group.finish();
}

fn bench_score_dense(c: &mut Criterion) {
    let m = 200;
    let mut state = 0x2545_F491_4F6C_DD1Du64;
    let mut flows: Vec<f32> = (0..m * H * SIZE * SIZE * K * K).map(|_| uniform(&mut state)).collect();
    normalise(&mut flows, K * K, K * K, 1);
    let op = DenseFlow::new(&flows, &[m, H, SIZE, SIZE, K, K]).expect("valid inputs");
    let (pixels, goals) = pixels_and_goals();
    let options = ScoreOptions::default();
    let mut group = c.benchmark_group("score_dense");
    group.sample_size(20).measurement_time(Duration::from_secs(3)).warm_up_time(Duration::from_secs(1));
    group.bench_function(BenchmarkId::new("default_threads", format!("M{m}")), |b| {
        b.iter(|| black_box(score(&op, &pixels, &goals, &options).expect("score")))
    });
    group.finish();
}

criterion_group!(benches, bench_score_cdna, bench_score_dense);
criterion_main!(benches);
