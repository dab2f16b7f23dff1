//! Propagation of designated-pixel distributions through the flow operator (docs/ARCHITECTURE.md).
//!
//! CDNA form, per step (r = k / 2, zeros outside the image, cross-correlation as in
//! `torch.nn.functional.conv2d(padding=r)`):
//! `P'(y,x) = m0(y,x)·P(y,x) + Σ_c m_c(y,x)·Σ_{i,j} K_c(i,j)·P(y+i−r, x+j−r)`.
//! Dense (DNA) form: `P'(y,x) = Σ_{i,j} F(y,x,i,j)·P(y+i−r, x+j−r)`.
//!
//! Why it is fast, and still exact:
//! * A pixel starts as a one-hot map (or four bilinear taps), so after step t its support
//!   lies inside the start window dilated by r·t and clipped to the image. Every step is
//!   computed only on that window; values outside are exactly zero.
//! * `LANES` samples share one pixel and therefore one window geometry. They are processed
//!   together, sample index innermost (`[f32; LANES]` per position), so every multiply-add
//!   of the operator is one full-width SIMD instruction whatever the window width is.
//!   The small per-step kernel/mask/flow values are transposed into that layout once.
//! * Inside a step the loop for an output position only visits taps that land inside the
//!   previous window, so the work is (input area)·C·k² per step, not (output area)·C·k².
//!
//! Only values inside the support windows are read. They are checked for NaN/inf as they
//! are read; values the operator never reads cannot influence any result and are not
//! scanned (that scan would cost more than the whole computation at planner sizes).
//!
//! Sizes are checked before anything is allocated, with checked arithmetic: a horizon above
//! `MAX_STEPS` or a result whose size overflows is a `CoreError::InvalidValue`, and the
//! result and scratch buffers are allocated fallibly (`CoreError::OutOfMemory`), so no
//! shape can abort the process or loop over a huge horizon with nothing to compute.
use crate::error::{try_filled, CoreError, CoreResult};
use rayon::prelude::*;

/// Longest horizon (steps H) a flow may have: far above any model's prediction horizon, and
/// it bounds the per-step work and weights that are sized by H.
pub const MAX_STEPS: usize = 4096;

/// Samples processed together (one SIMD register of f32 with AVX2).
pub const LANES: usize = 8;
/// Values of one image position for `LANES` samples.
pub type Lanes = [f32; LANES];
const ZERO: Lanes = [0.0; LANES];

/// Half-open rectangle `[y0, y1) × [x0, x1)` of image positions.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Window {
    pub y0: usize,
    pub y1: usize,
    pub x0: usize,
    pub x1: usize,
}

impl Window {
    pub fn height(&self) -> usize {
        self.y1 - self.y0
    }
    pub fn width(&self) -> usize {
        self.x1 - self.x0
    }
    pub fn area(&self) -> usize {
        self.height() * self.width()
    }
    pub fn contains(&self, y: usize, x: usize) -> bool {
        y >= self.y0 && y < self.y1 && x >= self.x0 && x < self.x1
    }
    /// Grown by `r` on every side and clipped to a `height × width` image.
    pub fn dilate(&self, r: usize, height: usize, width: usize) -> Window {
        Window {
            y0: self.y0.saturating_sub(r),
            y1: self.y1.saturating_add(r).min(height),
            x0: self.x0.saturating_sub(r),
            x1: self.x1.saturating_add(r).min(width),
        }
    }
    /// Index of `(y, x)` in a buffer laid out row-major over this window.
    #[inline(always)]
    pub fn index(&self, y: usize, x: usize) -> usize {
        (y - self.y0) * self.width() + (x - self.x0)
    }
}

/// A (row, col) image position, possibly fractional, known to lie inside the image.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Point {
    pub row: f64,
    pub col: f64,
}

impl Point {
    /// Bilinear taps `(y, x, weight)` over the (up to) four neighbouring pixels; taps with
    /// weight exactly zero are left out, so an integer position gives one tap of weight 1.
    pub fn bilinear_taps(&self) -> Vec<(usize, usize, f64)> {
        let (y0, x0) = (self.row.floor(), self.col.floor());
        let (fy, fx) = (self.row - y0, self.col - x0);
        let (y0, x0) = (y0 as usize, x0 as usize);
        let mut taps = Vec::with_capacity(4);
        for (dy, wy) in [(0, 1.0 - fy), (1, fy)] {
            for (dx, wx) in [(0, 1.0 - fx), (1, fx)] {
                let weight = wy * wx;
                if weight > 0.0 {
                    taps.push((y0 + dy, x0 + dx, weight));
                }
            }
        }
        taps
    }

    /// The smallest window holding all bilinear taps.
    pub fn start_window(&self) -> Window {
        let (y0, x0) = (self.row.floor(), self.col.floor());
        let extra_y = usize::from(self.row > y0);
        let extra_x = usize::from(self.col > x0);
        let (y0, x0) = (y0 as usize, x0 as usize);
        Window { y0, y1: y0 + 1 + extra_y, x0, x1: x0 + 1 + extra_x }
    }
}

/// Checks a flat `[n, 2]` (row, col) array: finite and inside `[0, h−1] × [0, w−1]`.
pub fn parse_points(
    data: &[f64],
    height: usize,
    width: usize,
    arg: &'static str,
) -> CoreResult<Vec<Point>> {
    if !data.len().is_multiple_of(2) {
        return Err(CoreError::value(arg, "must have shape [P, 2] (row, col)"));
    }
    if data.is_empty() {
        return Err(CoreError::value(arg, "needs at least one point (P >= 1)"));
    }
    data.chunks_exact(2)
        .enumerate()
        .map(|(p, rc)| {
            let (row, col) = (rc[0], rc[1]);
            if !row.is_finite() || !col.is_finite() {
                return Err(CoreError::value(arg, format!("point {p} is not finite ({row}, {col})")));
            }
            let (max_row, max_col) = ((height - 1) as f64, (width - 1) as f64);
            if !(0.0..=max_row).contains(&row) || !(0.0..=max_col).contains(&col) {
                return Err(CoreError::value(
                    arg,
                    format!(
                        "point {p} = ({row}, {col}) lies outside the image \
                         [0, {max_row}] x [0, {max_col}] (row, col)"
                    ),
                ));
            }
            Ok(Point { row, col })
        })
        .collect()
}

#[inline(always)]
fn any_non_finite(values: &[f32]) -> bool {
    // Exponent all ones <=> NaN or inf; OR-reduce so the loop vectorises.
    values.iter().fold(0u32, |acc, v| acc | u32::from(v.to_bits() & 0x7f80_0000 == 0x7f80_0000))
        != 0
}

/// Whether the CPU can run the AVX2+FMA build of the step kernels (checked once).
fn use_avx2_fma() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        use std::sync::OnceLock;
        static HAS: OnceLock<bool> = OnceLock::new();
        *HAS.get_or_init(|| {
            std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma")
        })
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// `acc += a * b` lane-wise; fused when the caller was compiled with FMA.
#[inline(always)]
fn madd<const FMA: bool>(acc: &mut Lanes, a: &Lanes, b: &Lanes) {
    for l in 0..LANES {
        acc[l] = if FMA { a[l].mul_add(b[l], acc[l]) } else { acc[l] + a[l] * b[l] };
    }
}

/// Range of kernel offsets `t` in `[0, k)` with `pos + t − r` inside `[lo, hi)`.
#[inline(always)]
fn tap_range(pos: usize, r: usize, k: usize, lo: usize, hi: usize) -> (usize, usize) {
    // pos + t - r >= lo  <=>  t >= lo + r - pos ;  pos + t - r < hi  <=>  t < hi + r - pos
    let start = (lo + r).saturating_sub(pos);
    let end = (hi + r).saturating_sub(pos).min(k);
    (start, end.max(start))
}

/// Cache lines to request ahead of use, issued a few at a time between arithmetic.
///
/// Why: at planner sizes the kernel is bound by memory, not arithmetic. Every sample's
/// mask rows are separate cache misses and a core keeps only a handful in flight. So
/// while one task computes, the lines of the task the worker runs next are requested,
/// spread evenly over the task's output positions: a burst of thousands of prefetches
/// would just stall the core until they drain. Prefetches are hints: they never fault
/// and never change a result.
#[derive(Default)]
pub struct PrefetchQueue {
    lines: Vec<usize>,
    next: usize,
    per_output: usize,
}

impl PrefetchQueue {
    fn clear(&mut self) {
        self.lines.clear();
        self.next = 0;
        self.per_output = 0;
    }

    /// Adds the cache lines holding `data`.
    #[inline(always)]
    fn push(&mut self, data: &[f32]) {
        let Some(last) = data.last() else { return };
        let first_line = data.as_ptr() as usize & !63;
        let last_line = last as *const f32 as usize & !63;
        self.lines.push(first_line);
        if last_line != first_line {
            // Segments are rarely longer than two lines; the loop covers wide windows.
            self.lines.extend((first_line + 64..=last_line).step_by(64));
        }
    }

    /// Spreads the queued lines over `outputs` calls of `issue`.
    fn pace(&mut self, outputs: usize) {
        self.per_output = self.lines.len().div_ceil(outputs.max(1));
    }

    /// Issues the next few prefetches; called once per output position.
    #[inline(always)]
    fn issue(&mut self) {
        let end = (self.next + self.per_output).min(self.lines.len());
        for &line in &self.lines[self.next..end] {
            #[cfg(target_arch = "x86_64")]
            // SAFETY: a prefetch is a hint; it does not access memory architecturally,
            // so any address is allowed.
            unsafe {
                // Into L2 (measured here: ~10% faster than into L1, whose room the
                // current task's scratch needs).
                use std::arch::x86_64::{_mm_prefetch, _MM_HINT_T1};
                _mm_prefetch::<_MM_HINT_T1>(line as *const i8)
            };
            #[cfg(not(target_arch = "x86_64"))]
            let _ = line;
        }
        self.next = end;
    }
}

/// Per-task scratch memory, reused across the tasks a rayon worker runs.
pub struct Scratch {
    pub cur: Vec<Lanes>,
    pub nxt: Vec<Lanes>,
    /// Transposed per-step operator values (kernels or flows).
    taps: Vec<Lanes>,
    /// Transposed masks of one step over its output window (CDNA only).
    row: Vec<Lanes>,
    /// Per-channel accumulators (CDNA only).
    acc: Vec<Lanes>,
    /// Lines of the next task, requested while this one computes.
    pub prefetch: PrefetchQueue,
}

/// Sizes shared by both operator forms.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Geometry {
    pub samples: usize,
    pub steps: usize,
    pub k: usize,
    pub height: usize,
    pub width: usize,
}

impl Geometry {
    /// `arg`: the argument holding k and H; `image_arg`: the one holding h and w.
    fn new(
        [samples, steps, k, height, width]: [usize; 5],
        arg: &'static str,
        image_arg: &'static str,
    ) -> CoreResult<Self> {
        if k.is_multiple_of(2) {
            return Err(CoreError::value(arg, format!("kernel size k must be odd, got {k}")));
        }
        if steps == 0 {
            return Err(CoreError::value(arg, "horizon H must be at least 1"));
        }
        if steps > MAX_STEPS {
            return Err(CoreError::value(arg, format!("horizon H = {steps} exceeds the limit {MAX_STEPS}")));
        }
        if height == 0 || width == 0 {
            return Err(CoreError::value(image_arg, format!("image size must be positive, got {height}x{width}")));
        }
        Ok(Geometry { samples, steps, k, height, width })
    }
    pub fn radius(&self) -> usize {
        self.k / 2
    }
    /// Scratch for windows of at most `area` positions.
    fn scratch(&self, area: usize, taps: usize, row: usize, acc: usize) -> CoreResult<Scratch> {
        let what = "scratch";
        Ok(Scratch {
            cur: try_filled(area, ZERO, what)?,
            nxt: try_filled(area, ZERO, what)?,
            taps: try_filled(taps, ZERO, what)?,
            row: try_filled(row, ZERO, what)?,
            acc: try_filled(acc, ZERO, what)?,
            prefetch: PrefetchQueue::default(),
        })
    }
    /// Support window of `p` after the last step (windows only grow, so it bounds them all).
    pub fn final_window(&self, p: Point) -> Window {
        // Dilating by r then clipping, t times, equals dilating by r·t once then clipping.
        p.start_window().dilate(self.radius().saturating_mul(self.steps), self.height, self.width)
    }
}

/// `dst[j][l] = src[starts[l] + offset + j]` for every lane `l < lanes` (the other lanes
/// are left as they are); returns whether any value read is NaN or inf. `AVX2`: the
/// caller runs with AVX2 enabled, so 8×8 blocks are moved with one register transpose
/// instead of 64 scalar loads and stores.
#[inline(always)]
fn gather_transposed<const AVX2: bool>(
    src: &[f32],
    starts: &[usize; LANES],
    lanes: usize,
    offset: usize,
    dst: &mut [Lanes],
) -> bool {
    let n = dst.len();
    let mut bad = false;
    let mut j = 0;
    #[cfg(target_arch = "x86_64")]
    if AVX2 && lanes > 0 {
        // Whole 8-wide loads may read past the segment (never past `src`); only the
        // first `count` values of a block are stored and checked.
        let last = starts[..lanes].iter().max().copied().unwrap_or(0) + offset;
        while j < n && last + j + 8 <= src.len() {
            let count = (n - j).min(8);
            // SAFETY: AVX2 is enabled in the caller; every load lies inside `src` (checked
            // just above for the largest start) and `dst[j..j + count]` is in bounds.
            bad |= unsafe { transpose_block(src, starts, lanes, offset + j, &mut dst[j..j + count]) };
            j += 8;
        }
    }
    if j < n {
        for (l, &start) in starts.iter().enumerate().take(lanes) {
            let seg = &src[start + offset + j..start + offset + n];
            bad |= any_non_finite(seg);
            for (d, &v) in dst[j..].iter_mut().zip(seg) {
                d[l] = v;
            }
        }
    }
    bad
}

/// One 8 (lanes) × `dst.len()` (≤ 8) block of `gather_transposed`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[inline]
unsafe fn transpose_block(src: &[f32], starts: &[usize; LANES], lanes: usize, offset: usize, dst: &mut [Lanes]) -> bool {
    use std::arch::x86_64::*;
    let zero = _mm256_setzero_ps();
    let mut r = [zero; LANES];
    for l in 0..lanes {
        r[l] = _mm256_loadu_ps(src.as_ptr().add(starts[l] + offset));
    }
    let exponent = _mm256_set1_epi32(0x7f80_0000);
    let valid = _mm256_cmpgt_epi32(_mm256_set1_epi32(dst.len() as i32), _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7));
    let mut non_finite = _mm256_setzero_si256();
    for v in &r[..lanes] {
        let bits = _mm256_and_si256(_mm256_castps_si256(*v), exponent);
        non_finite = _mm256_or_si256(non_finite, _mm256_cmpeq_epi32(bits, exponent));
    }
    let bad = _mm256_movemask_epi8(_mm256_and_si256(non_finite, valid)) != 0;
    // 8×8 transpose: row l = lane l's values at x..x+8  ->  column j = all lanes at x+j.
    let t0 = _mm256_unpacklo_ps(r[0], r[1]);
    let t1 = _mm256_unpackhi_ps(r[0], r[1]);
    let t2 = _mm256_unpacklo_ps(r[2], r[3]);
    let t3 = _mm256_unpackhi_ps(r[2], r[3]);
    let t4 = _mm256_unpacklo_ps(r[4], r[5]);
    let t5 = _mm256_unpackhi_ps(r[4], r[5]);
    let t6 = _mm256_unpacklo_ps(r[6], r[7]);
    let t7 = _mm256_unpackhi_ps(r[6], r[7]);
    let s0 = _mm256_shuffle_ps::<0x44>(t0, t2);
    let s1 = _mm256_shuffle_ps::<0xEE>(t0, t2);
    let s2 = _mm256_shuffle_ps::<0x44>(t1, t3);
    let s3 = _mm256_shuffle_ps::<0xEE>(t1, t3);
    let s4 = _mm256_shuffle_ps::<0x44>(t4, t6);
    let s5 = _mm256_shuffle_ps::<0xEE>(t4, t6);
    let s6 = _mm256_shuffle_ps::<0x44>(t5, t7);
    let s7 = _mm256_shuffle_ps::<0xEE>(t5, t7);
    let columns = [
        _mm256_permute2f128_ps::<0x20>(s0, s4),
        _mm256_permute2f128_ps::<0x20>(s1, s5),
        _mm256_permute2f128_ps::<0x20>(s2, s6),
        _mm256_permute2f128_ps::<0x20>(s3, s7),
        _mm256_permute2f128_ps::<0x31>(s0, s4),
        _mm256_permute2f128_ps::<0x31>(s1, s5),
        _mm256_permute2f128_ps::<0x31>(s2, s6),
        _mm256_permute2f128_ps::<0x31>(s3, s7),
    ];
    for (d, column) in dst.iter_mut().zip(columns) {
        _mm256_storeu_ps(d.as_mut_ptr(), column);
    }
    bad
}

/// One step of one task: samples `first .. first + lanes`, step `t`, reading
/// `scratch.cur` over `win_in` and writing `scratch.nxt` over `win_out` (= `win_in`
/// dilated by r, clipped to the image).
#[derive(Clone, Copy, Debug)]
pub struct Step {
    pub first: usize,
    pub lanes: usize,
    pub t: usize,
    pub win_in: Window,
    pub win_out: Window,
}

/// One flow operator over a horizon for a batch of samples (CDNA or dense).
pub trait FlowOperator: Sync {
    fn geometry(&self) -> Geometry;
    /// Size of the per-position arrays (masks or flows), which decide whether to prefetch.
    fn data_bytes(&self) -> usize;
    /// Scratch for support windows of at most `max_area` positions.
    fn new_scratch(&self, max_area: usize) -> CoreResult<Scratch>;
    /// Queues the cache lines step `t` will read for these samples over `win_out`.
    fn queue_step_lines(&self, first: usize, lanes: usize, t: usize, win_out: Window, queue: &mut PrefetchQueue);
    /// The step itself; `FMA`: the caller is compiled for AVX2 + FMA.
    fn step_impl<const FMA: bool>(&self, step: Step, scratch: &mut Scratch) -> CoreResult<()>;

    fn step(&self, step: Step, scratch: &mut Scratch) -> CoreResult<()>
    where
        Self: Sized,
    {
        #[cfg(target_arch = "x86_64")]
        if use_avx2_fma() {
            // SAFETY: the CPU supports AVX2 and FMA (checked at run time).
            return unsafe { step_avx2(self, step, scratch) };
        }
        self.step_impl::<false>(step, scratch)
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn step_avx2<Op: FlowOperator>(op: &Op, step: Step, s: &mut Scratch) -> CoreResult<()> {
    op.step_impl::<true>(step, s)
}

/// CDNA flow for a horizon: `kernels [M, H, C, k, k]`, `masks [M, H, C+1, h, w]`, row-major.
#[derive(Clone, Copy, Debug)]
pub struct CdnaFlow<'a> {
    kernels: &'a [f32],
    masks: &'a [f32],
    geo: Geometry,
    channels: usize,
}

fn check_len(arg: &'static str, data: &[f32], shape: &[usize]) -> CoreResult<()> {
    let expected = shape
        .iter()
        .try_fold(1usize, |n, &d| n.checked_mul(d))
        .ok_or_else(|| CoreError::value(arg, format!("shape {shape:?} has more values than fit in memory")))?;
    if data.len() != expected {
        return Err(CoreError::value(
            arg,
            format!("holds {} values but its shape {shape:?} needs {expected}", data.len()),
        ));
    }
    Ok(())
}

fn check_rank(arg: &'static str, shape: &[usize], expect: &str) -> CoreResult<()> {
    let rank = expect.split(',').count();
    if shape.len() != rank {
        return Err(CoreError::value(
            arg,
            format!("must have {rank} dimensions {expect}, got {} ({shape:?})", shape.len()),
        ));
    }
    Ok(())
}

fn check_square(arg: &'static str, kh: usize, kw: usize) -> CoreResult<()> {
    if kh != kw {
        return Err(CoreError::value(arg, format!("kernels must be square (k x k), got {kh}x{kw}")));
    }
    Ok(())
}

impl<'a> CdnaFlow<'a> {
    /// Checks shapes and consistency, and that every kernel value is finite (kernels are
    /// small and read in full); masks are checked where they are read.
    pub fn new(
        kernels: &'a [f32],
        kernel_shape: &[usize],
        masks: &'a [f32],
        mask_shape: &[usize],
    ) -> CoreResult<Self> {
        check_rank("kernels", kernel_shape, "[M, H, C, k, k]")?;
        check_rank("masks", mask_shape, "[M, H, C+1, h, w]")?;
        check_len("kernels", kernels, kernel_shape)?;
        check_len("masks", masks, mask_shape)?;
        let [m, steps, channels, kh, kw] = kernel_shape[..] else { unreachable!() };
        let [mm, mh, mc, height, width] = mask_shape[..] else { unreachable!() };
        check_square("kernels", kh, kw)?;
        if channels == 0 {
            return Err(CoreError::value("kernels", "needs at least one kernel (C >= 1)"));
        }
        if mm != m {
            return Err(CoreError::value(
                "masks",
                format!("has {mm} samples but kernels has {m} (dimension 0, M)"),
            ));
        }
        if mh != steps {
            return Err(CoreError::value(
                "masks",
                format!("has {mh} steps but kernels has {steps} (dimension 1, H)"),
            ));
        }
        if mc != channels + 1 {
            return Err(CoreError::value(
                "masks",
                format!(
                    "has {mc} channels but kernels has C = {channels}; masks needs C + 1 = {} \
                     (channel 0 is the identity)",
                    channels + 1
                ),
            ));
        }
        let geo = Geometry::new([m, steps, kh, height, width], "kernels", "masks")?;
        if any_non_finite(kernels) {
            return Err(CoreError::value("kernels", "contains NaN or inf"));
        }
        Ok(CdnaFlow { kernels, masks, geo, channels })
    }

    pub fn channels(&self) -> usize {
        self.channels
    }

    /// Offset of `kernels[m, t]` and of `masks[m, t]`.
    #[inline(always)]
    fn offsets(&self, m: usize, t: usize) -> (usize, usize) {
        let g = &self.geo;
        let mt = m * g.steps + t;
        (mt * self.channels * g.k * g.k, mt * (self.channels + 1) * g.height * g.width)
    }
}

impl FlowOperator for CdnaFlow<'_> {
    fn geometry(&self) -> Geometry {
        self.geo
    }

    fn data_bytes(&self) -> usize {
        std::mem::size_of_val(self.masks)
    }

    fn new_scratch(&self, max_area: usize) -> CoreResult<Scratch> {
        let c = self.channels;
        // No overflow: tasks exist only for M >= 1, and then the masks hold (C+1)·h·w values.
        self.geo.scratch(max_area, c * self.geo.k * self.geo.k, (c + 1) * max_area, c)
    }

    fn queue_step_lines(&self, first: usize, lanes: usize, t: usize, win: Window, queue: &mut PrefetchQueue) {
        let (plane, w, c_n, kk) = (self.geo.height * self.geo.width, self.geo.width, self.channels, self.geo.k * self.geo.k);
        for m in first..first + lanes {
            let (kbase, mbase) = self.offsets(m, t);
            queue.push(&self.kernels[kbase..kbase + c_n * kk]);
            for c in 0..=c_n {
                for y in win.y0..win.y1 {
                    let row = mbase + c * plane + y * w;
                    queue.push(&self.masks[row + win.x0..row + win.x1]);
                }
            }
        }
    }

    #[inline(always)]
    fn step_impl<const FMA: bool>(&self, step: Step, s: &mut Scratch) -> CoreResult<()> {
        let Step { first, lanes, t, win_in, win_out } = step;
        let (c_n, k) = (self.channels, self.geo.k);
        let kk = k * k;
        let (h, w) = (self.geo.height, self.geo.width);
        let Scratch { cur, nxt, taps, row, acc, prefetch } = s;
        let acc = &mut acc[..c_n];
        // Kernels, transposed to taps[c*k*k + i*k + j][lane]; unused lanes stay zero.
        let taps = &mut taps[..kk * c_n];
        if lanes < LANES {
            taps.fill(ZERO);
        }
        let mut kstarts = [0usize; LANES];
        for (l, start) in kstarts.iter_mut().enumerate().take(lanes) {
            *start = self.offsets(first + l, t).0;
        }
        gather_transposed::<FMA>(self.kernels, &kstarts, lanes, 0, taps); // checked finite in `new`
        let taps = &*taps;
        // Masks over the output window, transposed to mt[c*area + index][lane]. One tight
        // loop of independent row reads keeps many cache misses in flight at once.
        let (ow, area) = (win_out.width(), win_out.area());
        let mt = &mut row[..(c_n + 1) * area];
        if lanes < LANES {
            mt.fill(ZERO);
        }
        let plane = h * w;
        let mut starts = [0usize; LANES];
        for (l, start) in starts.iter_mut().enumerate().take(lanes) {
            *start = self.offsets(first + l, t).1 + win_out.x0;
        }
        let mut bad = false;
        for c in 0..=c_n {
            for yo in win_out.y0..win_out.y1 {
                let dst = c * area + (yo - win_out.y0) * ow;
                bad |= gather_transposed::<FMA>(self.masks, &starts, lanes, c * plane + yo * w, &mut mt[dst..dst + ow]);
            }
        }
        if bad {
            return Err(CoreError::value("masks", "contains NaN or inf"));
        }
        let mt = &*mt;
        let cur = &cur[..win_in.area()];
        let nxt = &mut nxt[..area];
        let windows = (win_in, win_out);
        // The common channel counts get accumulators in registers (compile-time C).
        match c_n {
            1 => cdna_outputs::<FMA, 1>(windows, k, taps, mt, cur, nxt, acc, prefetch),
            2 => cdna_outputs::<FMA, 2>(windows, k, taps, mt, cur, nxt, acc, prefetch),
            3 => cdna_outputs::<FMA, 3>(windows, k, taps, mt, cur, nxt, acc, prefetch),
            4 => cdna_outputs::<FMA, 4>(windows, k, taps, mt, cur, nxt, acc, prefetch),
            5 => cdna_outputs::<FMA, 5>(windows, k, taps, mt, cur, nxt, acc, prefetch),
            6 => cdna_outputs::<FMA, 6>(windows, k, taps, mt, cur, nxt, acc, prefetch),
            7 => cdna_outputs::<FMA, 7>(windows, k, taps, mt, cur, nxt, acc, prefetch),
            8 => cdna_outputs::<FMA, 8>(windows, k, taps, mt, cur, nxt, acc, prefetch),
            _ => cdna_outputs::<FMA, 0>(windows, k, taps, mt, cur, nxt, acc, prefetch),
        }
        Ok(())
    }
}

/// The CDNA output values of one step over `win_out`, from the transposed kernels
/// `taps[c*k*k + i*k + j]` and masks `mt[c*area + index]`. `CN > 0`: C = CN known at
/// compile time (accumulators stay in registers); `CN = 0`: C = `acc_dyn.len()`.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn cdna_outputs<const FMA: bool, const CN: usize>(
    (win_in, win_out): (Window, Window),
    k: usize,
    taps: &[Lanes],
    mt: &[Lanes],
    cur: &[Lanes],
    nxt: &mut [Lanes],
    acc_dyn: &mut [Lanes],
    prefetch: &mut PrefetchQueue,
) {
    let mut acc_fixed = [ZERO; CN];
    let acc: &mut [Lanes] = if CN > 0 { &mut acc_fixed } else { acc_dyn };
    let (r, kk, ow, area) = (k / 2, k * k, win_out.width(), win_out.area());
    for yo in win_out.y0..win_out.y1 {
        let (i0, i1) = tap_range(yo, r, k, win_in.y0, win_in.y1);
        let row_start = (yo - win_out.y0) * ow;
        for (xo_rel, out) in nxt[row_start..row_start + ow].iter_mut().enumerate() {
            let xo = win_out.x0 + xo_rel;
            let idx = row_start + xo_rel;
            let (j0, j1) = tap_range(xo, r, k, win_in.x0, win_in.x1);
            prefetch.issue();
            acc.fill(ZERO);
            let nj = j1 - j0;
            for i in i0..i1 {
                let start = win_in.index(yo + i - r, xo + j0 - r);
                let inputs = &cur[start..start + nj];
                let tap0 = i * k + j0;
                if CN > 0 {
                    // Each input is loaded once and used by all C accumulators.
                    let rows: [&[Lanes]; CN] = std::array::from_fn(|c| &taps[c * kk + tap0..][..nj]);
                    for (jj, p) in inputs.iter().enumerate() {
                        for (a, row) in acc.iter_mut().zip(&rows) {
                            madd::<FMA>(a, &row[jj], p);
                        }
                    }
                } else {
                    for (c, a) in acc.iter_mut().enumerate() {
                        for (p, kv) in inputs.iter().zip(&taps[c * kk + tap0..][..nj]) {
                            madd::<FMA>(a, kv, p);
                        }
                    }
                }
            }
            let mut total = ZERO;
            if win_in.contains(yo, xo) {
                madd::<FMA>(&mut total, &mt[idx], &cur[win_in.index(yo, xo)]);
            }
            for (c, a) in acc.iter().enumerate() {
                madd::<FMA>(&mut total, &mt[(c + 1) * area + idx], a);
            }
            *out = total;
        }
    }
}

/// Dense (DNA) flow for a horizon: `flows [M, H, h, w, k, k]`, row-major.
#[derive(Clone, Copy, Debug)]
pub struct DenseFlow<'a> {
    flows: &'a [f32],
    geo: Geometry,
}

impl<'a> DenseFlow<'a> {
    /// Checks shape; flow values are checked for NaN/inf where they are read.
    pub fn new(flows: &'a [f32], shape: &[usize]) -> CoreResult<Self> {
        check_rank("flows", shape, "[M, H, h, w, k, k]")?;
        check_len("flows", flows, shape)?;
        let [m, steps, height, width, kh, kw] = shape[..] else { unreachable!() };
        check_square("flows", kh, kw)?;
        Ok(DenseFlow { flows, geo: Geometry::new([m, steps, kh, height, width], "flows", "flows")? })
    }

    /// Offset of `flows[m, t, y, x]`.
    #[inline(always)]
    fn offset(&self, m: usize, t: usize, y: usize, x: usize) -> usize {
        let g = &self.geo;
        (((m * g.steps + t) * g.height + y) * g.width + x) * g.k * g.k
    }
}

impl FlowOperator for DenseFlow<'_> {
    fn geometry(&self) -> Geometry {
        self.geo
    }

    fn data_bytes(&self) -> usize {
        std::mem::size_of_val(self.flows)
    }

    fn new_scratch(&self, max_area: usize) -> CoreResult<Scratch> {
        self.geo.scratch(max_area, self.geo.k * self.geo.k, 0, 0)
    }

    fn queue_step_lines(&self, first: usize, lanes: usize, t: usize, win: Window, queue: &mut PrefetchQueue) {
        for m in first..first + lanes {
            for y in win.y0..win.y1 {
                queue.push(&self.flows[self.offset(m, t, y, win.x0)..self.offset(m, t, y, win.x1)]);
            }
        }
    }

    #[inline(always)]
    fn step_impl<const FMA: bool>(&self, step: Step, s: &mut Scratch) -> CoreResult<()> {
        let Step { first, lanes, t, win_in, win_out } = step;
        let (k, r) = (self.geo.k, self.geo.radius());
        let ow = win_out.width();
        let Scratch { cur, nxt, taps, prefetch, .. } = s;
        let cur = &cur[..win_in.area()];
        let nxt = &mut nxt[..win_out.area()];
        let taps = &mut taps[..k * k];
        let mut bad = false;
        for yo in win_out.y0..win_out.y1 {
            let (i0, i1) = tap_range(yo, r, k, win_in.y0, win_in.y1);
            let out_row = &mut nxt[(yo - win_out.y0) * ow..(yo - win_out.y0 + 1) * ow];
            for (xo_rel, out) in out_row.iter_mut().enumerate() {
                let xo = win_out.x0 + xo_rel;
                let (j0, j1) = tap_range(xo, r, k, win_in.x0, win_in.x1);
                prefetch.issue();
                // This position's flow kernel for every lane, transposed to taps[i*k + j].
                // Only the taps that can meet the support are read (and checked).
                let mut starts = [0usize; LANES];
                for (l, start) in starts.iter_mut().enumerate().take(lanes) {
                    *start = self.offset(first + l, t, yo, xo);
                }
                for i in i0..i1 {
                    let row = &mut taps[i * k + j0..i * k + j1];
                    bad |= gather_transposed::<FMA>(self.flows, &starts, lanes, i * k + j0, row);
                }
                let mut total = ZERO;
                for i in i0..i1 {
                    let start = win_in.index(yo + i - r, xo + j0 - r);
                    let inputs = &cur[start..start + (j1 - j0)];
                    for (p, f) in inputs.iter().zip(&taps[i * k + j0..i * k + j1]) {
                        madd::<FMA>(&mut total, f, p);
                    }
                }
                *out = total;
            }
        }
        if bad {
            return Err(CoreError::value("flows", "contains NaN or inf"));
        }
        Ok(())
    }
}

/// Flow arrays up to this size are left to the caches: written by the model just before,
/// they are mostly cache-resident, and there the prefetch queue only costs time (measured
/// here: +25% at M = 40, 64×64; −20% at M = 1000, where the arrays are ~300 MB).
const PREFETCH_ABOVE_BYTES: usize = 32 << 20;

/// Samples `first .. first + lanes` (one lane group) and one pixel's start position.
#[derive(Clone, Copy, Debug)]
pub struct Lanegroup {
    pub first: usize,
    pub lanes: usize,
    pub start: Point,
}

/// One unit of parallel work: a group of up to `LANES` samples and one pixel.
#[derive(Clone, Copy, Debug)]
pub struct Task {
    pub group: usize,
    pub pixel: usize,
    pub this: Lanegroup,
    /// The task this worker most likely runs next, whose data is prefetched meanwhile.
    pub next: Option<Lanegroup>,
}

/// Propagates one pixel for one sample group through all steps. After step `t` (0-based)
/// `visit(t, window, values)` sees the distribution on its support window. Returns the
/// final window; the final values are in `scratch.cur`.
pub fn propagate_task<Op: FlowOperator>(
    op: &Op,
    task: Task,
    scratch: &mut Scratch,
    visit: &mut dyn FnMut(usize, Window, &[Lanes]),
) -> CoreResult<Window> {
    let Lanegroup { first, lanes, start } = task.this;
    let mut win = start.start_window();
    let cur = &mut scratch.cur[..win.area()];
    cur.fill(ZERO);
    for (y, x, weight) in start.bilinear_taps() {
        cur[win.index(y, x)][..lanes].fill(weight as f32);
    }
    let geo = op.geometry();
    let r = geo.radius();
    scratch.prefetch.clear();
    if let Some(n) = task.next.filter(|_| op.data_bytes() > PREFETCH_ABOVE_BYTES) {
        let (mut ahead, mut here, mut outputs) = (n.start.start_window(), win, 0);
        for t in 0..geo.steps {
            ahead = ahead.dilate(r, geo.height, geo.width);
            op.queue_step_lines(n.first, n.lanes, t, ahead, &mut scratch.prefetch);
            here = here.dilate(r, geo.height, geo.width);
            outputs += here.area();
        }
        scratch.prefetch.pace(outputs);
    }
    for t in 0..geo.steps {
        let next = win.dilate(r, geo.height, geo.width);
        op.step(Step { first, lanes, t, win_in: win, win_out: next }, scratch)?;
        std::mem::swap(&mut scratch.cur, &mut scratch.nxt);
        win = next;
        visit(t, win, &scratch.cur[..win.area()]);
    }
    Ok(win)
}

/// Runs `work` for every (sample group, pixel) task on the vfmpc pool, in parallel, and
/// returns the results ordered by `group * P + pixel`. Each worker reuses its scratch.
pub fn map_tasks<Op, R, F>(op: &Op, pixels: &[Point], work: F) -> CoreResult<Vec<R>>
where
    Op: FlowOperator,
    R: Send + Clone + Default,
    F: Fn(Task, &mut Scratch) -> CoreResult<R> + Sync,
{
    let geo = op.geometry();
    let m = geo.samples;
    let n_pixels = pixels.len();
    let n_tasks = m
        .div_ceil(LANES)
        .checked_mul(n_pixels)
        .ok_or_else(|| CoreError::value("pixels", format!("{m} samples x {n_pixels} pixels overflow")))?;
    if n_tasks == 0 {
        return Ok(Vec::new());
    }
    let max_area = pixels.iter().map(|&p| geo.final_window(p).area()).max().unwrap_or(0);
    let mut results = try_filled(n_tasks, R::default(), "results")?;
    let lanegroup = |id: usize| {
        let first = (id / n_pixels) * LANES;
        Lanegroup { first, lanes: LANES.min(m - first), start: pixels[id % n_pixels] }
    };
    crate::threads::install(|| {
        results.par_iter_mut().enumerate().try_for_each_init(
            || op.new_scratch(max_area),
            |scratch, (id, slot)| {
                let scratch = scratch.as_mut().map_err(|e| e.clone())?;
                // rayon hands each worker contiguous id ranges, so id + 1 is usually next.
                let next = (id + 1 < n_tasks).then(|| lanegroup(id + 1));
                let task = Task { group: id / n_pixels, pixel: id % n_pixels, this: lanegroup(id), next };
                *slot = work(task, scratch)?;
                Ok(())
            },
        )
    })??;
    Ok(results)
}

/// Number of values of the `[M, P, h, w]` result of `propagate`. Like numpy, the shape must
/// be addressable even when it is empty: the product of its nonzero dimensions, in float32
/// bytes, fits in `isize` (numpy refuses to build such an array and its strides overflow).
pub fn result_len(geo: Geometry, n_pixels: usize) -> CoreResult<usize> {
    let Geometry { samples, height, width, .. } = geo;
    let dims = [samples, n_pixels, height, width];
    dims.iter()
        .try_fold(1usize, |n, &d| n.checked_mul(d.max(1)))
        .filter(|&n| n <= isize::MAX as usize / std::mem::size_of::<f32>())
        .map(|_| dims.iter().product())
        .ok_or_else(|| {
            CoreError::value(
                "pixels",
                format!("the result [M, P, h, w] = [{samples}, {n_pixels}, {height}, {width}] has more values than fit in memory"),
            )
        })
}

/// Distributions after the last step: float32 `[M, P, h, w]`, row-major.
pub fn propagate<Op: FlowOperator>(op: &Op, pixels: &[Point]) -> CoreResult<Vec<f32>> {
    let geo = op.geometry();
    let Geometry { height: h, width: w, .. } = geo;
    let n_pixels = pixels.len();
    // Allocated first: a result too large fails here, before any work.
    let mut out = try_filled(result_len(geo, n_pixels)?, 0.0f32, "result")?;
    if out.is_empty() {
        return Ok(out);
    }
    // Per task: the final window and its values lane-major (`lanes × area`), only the
    // lanes in use, so these buffers together are never larger than the result.
    let finals = map_tasks(op, pixels, |task, scratch| {
        let win = propagate_task(op, task, scratch, &mut |_, _, _| {})?;
        let lanes = task.this.lanes;
        let mut values = try_filled(lanes * win.area(), 0.0f32, "result")?;
        for (i, v) in scratch.cur[..win.area()].iter().enumerate() {
            for l in 0..lanes {
                values[l * win.area() + i] = v[l];
            }
        }
        Ok((win, values))
    })?;
    crate::threads::install(|| {
        out.par_chunks_mut(n_pixels * h * w).enumerate().for_each(|(m, sample_maps)| {
            let (group, lane) = (m / LANES, m % LANES);
            for (p, map) in sample_maps.chunks_exact_mut(h * w).enumerate() {
                let (win, values) = &finals[group * n_pixels + p];
                let lane_values = &values[lane * win.area()..(lane + 1) * win.area()];
                for y in win.y0..win.y1 {
                    let src = &lane_values[win.index(y, win.x0)..][..win.width()];
                    map[y * w + win.x0..y * w + win.x1].copy_from_slice(src);
                }
            }
        })
    })?;
    Ok(out)
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// Small deterministic generator for test data (no external crates needed).
    pub struct TestRng(u64);
    impl TestRng {
        pub fn new(seed: u64) -> Self {
            TestRng(seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1)
        }
        pub fn uniform(&mut self) -> f32 {
            self.0 ^= self.0 << 13;
            self.0 ^= self.0 >> 7;
            self.0 ^= self.0 << 17;
            ((self.0 >> 40) as f32) / ((1u64 << 24) as f32)
        }
    }

    /// Random normalised kernels and softmax-like masks.
    pub fn random_cdna(
        rng: &mut TestRng,
        m: usize,
        steps: usize,
        c: usize,
        k: usize,
        h: usize,
        w: usize,
    ) -> (Vec<f32>, Vec<f32>) {
        let mut kernels: Vec<f32> = (0..m * steps * c * k * k).map(|_| rng.uniform()).collect();
        for kern in kernels.chunks_exact_mut(k * k) {
            let s: f32 = kern.iter().sum();
            kern.iter_mut().for_each(|v| *v /= s);
        }
        let mut masks: Vec<f32> = (0..m * steps * (c + 1) * h * w).map(|_| rng.uniform() + 0.01).collect();
        for ms in masks.chunks_exact_mut((c + 1) * h * w) {
            for pos in 0..h * w {
                let s: f32 = (0..=c).map(|ch| ms[ch * h * w + pos]).sum();
                (0..=c).for_each(|ch| ms[ch * h * w + pos] /= s);
            }
        }
        (kernels, masks)
    }

    /// Full-image float64 propagation of one pixel for `m` samples: `value(s, t, y, x, tap)`
    /// gives P'(y, x), with `tap(i, j)` = P(y+i−r, x+j−r) (zero outside the image).
    fn full_reference(
        [m, steps, k, h, w]: [usize; 5],
        p: Point,
        value: impl Fn(usize, usize, usize, usize, &dyn Fn(usize, usize) -> f64) -> f64,
    ) -> Vec<Vec<f64>> {
        let r = k as isize / 2;
        (0..m)
            .map(|s| {
                let mut cur = vec![0.0f64; h * w];
                for (y, x, wt) in p.bilinear_taps() {
                    cur[y * w + x] = wt;
                }
                for t in 0..steps {
                    let mut nxt = vec![0.0f64; h * w];
                    for y in 0..h {
                        for x in 0..w {
                            let tap = |i: usize, j: usize| {
                                let (yy, xx) = (y as isize + i as isize - r, x as isize + j as isize - r);
                                let inside = yy >= 0 && xx >= 0 && (yy as usize) < h && (xx as usize) < w;
                                if inside { cur[yy as usize * w + xx as usize] } else { 0.0 }
                            };
                            nxt[y * w + x] = value(s, t, y, x, &tap);
                        }
                    }
                    cur = nxt;
                }
                cur
            })
            .collect()
    }

    /// Full-image float64 CDNA reference, written straight from the formula.
    pub fn cdna_full_reference(
        kernels: &[f32],
        masks: &[f32],
        [m, steps, c, k, h, w]: [usize; 6],
        p: Point,
    ) -> Vec<Vec<f64>> {
        full_reference([m, steps, k, h, w], p, |s, t, y, x, tap| {
            let mask = |ch: usize| masks[(((s * steps + t) * (c + 1) + ch) * h + y) * w + x] as f64;
            let mut v = mask(0) * tap(k / 2, k / 2);
            for ch in 0..c {
                let kernel = |i: usize, j: usize| kernels[(((s * steps + t) * c + ch) * k + i) * k + j] as f64;
                let q: f64 = (0..k * k).map(|ij| kernel(ij / k, ij % k) * tap(ij / k, ij % k)).sum();
                v += mask(ch + 1) * q;
            }
            v
        })
    }

    fn dense_full_reference(flows: &[f32], [m, steps, k, h, w]: [usize; 5], p: Point) -> Vec<Vec<f64>> {
        full_reference([m, steps, k, h, w], p, |s, t, y, x, tap| {
            let flow = |i: usize, j: usize| flows[((((s * steps + t) * h + y) * w + x) * k + i) * k + j] as f64;
            (0..k * k).map(|ij| flow(ij / k, ij % k) * tap(ij / k, ij % k)).sum()
        })
    }

    fn assert_maps_close(got: &[f32], want: &[Vec<f64>], n_pixels: usize, p: usize, hw: usize) {
        for (s, want_map) in want.iter().enumerate() {
            let got_map = &got[(s * n_pixels + p) * hw..(s * n_pixels + p + 1) * hw];
            for (pos, (&g, &e)) in got_map.iter().zip(want_map).enumerate() {
                assert!((g as f64 - e).abs() < 1e-5, "sample {s} pixel {p} pos {pos}: {g} vs {e}");
            }
        }
    }

    #[test]
    fn windowed_cdna_equals_full_image() {
        let mut rng = TestRng::new(1);
        for &(m, steps, c, k, h, w) in
            &[(3, 3, 2, 3, 9, 11), (11, 4, 3, 5, 12, 7), (9, 2, 1, 7, 10, 10), (2, 1, 4, 1, 5, 6)]
        {
            let (kernels, masks) = random_cdna(&mut rng, m, steps, c, k, h, w);
            let op = CdnaFlow::new(&kernels, &[m, steps, c, k, k], &masks, &[m, steps, c + 1, h, w]).unwrap();
            let pixels = vec![
                Point { row: 0.0, col: 0.0 },
                Point { row: (h - 1) as f64, col: (w - 1) as f64 },
                Point { row: 3.25, col: 2.5 },
                Point { row: (h - 1) as f64, col: 0.75 },
            ];
            let got = propagate(&op, &pixels).unwrap();
            for (p, &px) in pixels.iter().enumerate() {
                let want = cdna_full_reference(&kernels, &masks, [m, steps, c, k, h, w], px);
                assert_maps_close(&got, &want, pixels.len(), p, h * w);
            }
        }
    }

    #[test]
    fn windowed_dense_equals_full_image() {
        let mut rng = TestRng::new(2);
        for &(m, steps, k, h, w) in &[(3, 3, 3, 9, 11), (10, 2, 5, 8, 13), (1, 3, 7, 6, 6)] {
            let flows: Vec<f32> = (0..m * steps * h * w * k * k).map(|_| rng.uniform() / (k * k) as f32).collect();
            let op = DenseFlow::new(&flows, &[m, steps, h, w, k, k]).unwrap();
            let pixels = vec![Point { row: 0.0, col: (w - 1) as f64 }, Point { row: 2.5, col: 3.0 }];
            let got = propagate(&op, &pixels).unwrap();
            for (p, &px) in pixels.iter().enumerate() {
                let want = dense_full_reference(&flows, [m, steps, k, h, w], px);
                assert_maps_close(&got, &want, pixels.len(), p, h * w);
            }
        }
    }

    #[test]
    fn simd_and_scalar_transposes_agree() {
        if !use_avx2_fma() {
            return; // only the scalar path exists on this CPU
        }
        let mut rng = TestRng::new(4);
        let src: Vec<f32> = (0..4000).map(|_| rng.uniform()).collect();
        for lanes in [1, 3, 8] {
            for n in [1, 5, 8, 13, 17] {
                // The last start puts the segment at the very end of `src` (scalar tail).
                let starts: [usize; LANES] = std::array::from_fn(|l| if l + 1 == lanes { 4000 - n - 7 } else { l * 331 + 5 });
                for offset in [0, 3, 7] {
                    let (mut simd, mut scalar) = (vec![ZERO; n], vec![ZERO; n]);
                    assert!(!gather_transposed::<true>(&src, &starts, lanes, offset, &mut simd));
                    assert!(!gather_transposed::<false>(&src, &starts, lanes, offset, &mut scalar));
                    for j in 0..n {
                        for l in 0..lanes {
                            assert_eq!(simd[j][l], src[starts[l] + offset + j]);
                        }
                        assert_eq!(simd[j][..lanes], scalar[j][..lanes]);
                    }
                }
            }
        }
        // Non-finite values are reported only when they are inside the segment.
        let mut bad = src.clone();
        bad[100 + 9] = f32::NAN;
        let starts = [100usize; LANES];
        assert!(!gather_transposed::<true>(&bad, &starts, 8, 0, &mut vec![ZERO; 9]));
        assert!(gather_transposed::<true>(&bad, &starts, 8, 0, &mut vec![ZERO; 10]));
        assert!(gather_transposed::<false>(&bad, &starts, 8, 0, &mut vec![ZERO; 10]));
    }

    #[test]
    fn windows_and_taps() {
        let p = Point { row: 2.0, col: 3.5 };
        assert_eq!(p.start_window(), Window { y0: 2, y1: 3, x0: 3, x1: 5 });
        let taps = p.bilinear_taps();
        assert_eq!(taps, vec![(2, 3, 0.5), (2, 4, 0.5)]);
        let w = p.start_window().dilate(2, 4, 6);
        assert_eq!(w, Window { y0: 0, y1: 4, x0: 1, x1: 6 });
        assert_eq!(tap_range(0, 2, 5, 0, 3), (2, 5));
        let (start, end) = tap_range(10, 2, 5, 0, 3);
        assert_eq!(start, end, "no tap of position 10 reaches rows [0, 3)");
    }

    #[test]
    fn bad_shapes_and_values_are_errors() {
        let (kernels, masks) = random_cdna(&mut TestRng::new(3), 2, 2, 2, 3, 5, 5);
        let ok_k = [2, 2, 2, 3, 3];
        let ok_m = [2, 2, 3, 5, 5];
        assert!(CdnaFlow::new(&kernels, &ok_k, &masks, &ok_m).is_ok());
        let err = CdnaFlow::new(&kernels, &ok_k, &masks, &[2, 2, 2, 5, 5]).unwrap_err();
        assert!(matches!(err, CoreError::InvalidValue { arg: "masks", .. }));
        let mut bad_k = kernels.clone();
        bad_k[5] = f32::NAN;
        let err = CdnaFlow::new(&bad_k, &ok_k, &masks, &ok_m).unwrap_err();
        assert!(matches!(err, CoreError::InvalidValue { arg: "kernels", .. }));
        let mut bad_m = masks.clone();
        bad_m[2 * 25 + 12] = f32::INFINITY; // sample 0, step 0, channel 2, centre pixel
        let op = CdnaFlow::new(&kernels, &ok_k, &bad_m, &ok_m).unwrap();
        let err = propagate(&op, &[Point { row: 2.0, col: 2.0 }]).unwrap_err();
        assert!(matches!(err, CoreError::InvalidValue { arg: "masks", .. }));
        assert!(parse_points(&[0.0, 5.0], 5, 5, "pixels").is_err());
        // Sizes: checked before any allocation or loop over H.
        let err = CdnaFlow::new(&[], &[0, MAX_STEPS + 1, 1, 1, 1], &[], &[0, MAX_STEPS + 1, 2, 4, 4]).unwrap_err();
        assert!(matches!(err, CoreError::InvalidValue { arg: "kernels", .. }));
        let err = DenseFlow::new(&[], &[0, 1 << 40, 4, 4, 1, 1]).unwrap_err();
        assert!(matches!(err, CoreError::InvalidValue { arg: "flows", .. }));
        let err = DenseFlow::new(&[], &[0, usize::MAX, usize::MAX, 4, 1, 1]).unwrap_err();
        assert!(matches!(err, CoreError::InvalidValue { arg: "flows", .. }));
        let op = CdnaFlow::new(&[], &[0, 1, 1, 1, 1], &[], &[0, 1, 2, 1 << 29, 1 << 30]).unwrap();
        let px = Point { row: 1.0, col: 1.0 };
        assert_eq!(propagate(&op, &[px]).unwrap().len(), 0);
        let err = propagate(&op, &[px; 8]).unwrap_err();
        assert!(matches!(err, CoreError::InvalidValue { arg: "pixels", .. }));
        assert!(parse_points(&[f64::NAN, 1.0], 5, 5, "pixels").is_err());
        assert!(parse_points(&[4.0, 4.0, 0.5, 0.0], 5, 5, "pixels").is_ok());
    }
}
