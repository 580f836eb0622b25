//! The PCA basis: eigencomponents of the reflection maps, shared by the three
//! colour planes (as in the paper).
//!
//! The Gram matrix Σ v vᵀ and the sum Σ v are accumulated in f64 while pixels
//! stream past (the products of a batch in f32, of vectors shifted near
//! their mean), so memory does not grow with the image; the covariance
//! (centred) or the second-moment matrix (uncentred) is then decomposed with
//! nalgebra's symmetric eigensolver.

use crate::{Error, Result};
use nalgebra::{DMatrix, SymmetricEigen};

/// The fewest pixels a PCA's pixel sample may hold, where it is a sample
/// (fewer than every pixel): the compress statistics' and the relight
/// export's. A handful of pixels gives a basis of a handful of maps, and a
/// silently degenerate model: 2 pixels gave an export whose energy was 0
/// and a compress at 14 dB. Measured on a 96×72 relief dome: compress at
/// P = 12 relit at 14.1 dB from 8 pixels, 34.8 from 16, 45.4 from 64, 51.7
/// from 128, 52.4 from 256 (52.1 from every pixel); the export chose 6
/// planes from 16 pixels, 12 from 64, and from 256 the 15 that every pixel
/// gives.
pub const MIN_SAMPLE_PIXELS: usize = 256;

/// Checks a PCA's pixel sample option `name` (0: every pixel) against
/// [`MIN_SAMPLE_PIXELS`] and [`crate::image::MAX_PIXELS`]; the error
/// names the parameter, its value and the range.
pub fn check_sample_pixels(name: &'static str, sample: usize) -> Result<()> {
    use crate::image::MAX_PIXELS;
    if sample != 0 && !(MIN_SAMPLE_PIXELS..=MAX_PIXELS).contains(&sample) {
        return Err(Error::parameter(
            name,
            sample,
            format!(
                "give 0 (every pixel) or {MIN_SAMPLE_PIXELS} to {MAX_PIXELS} pixels: fewer make \
                 a basis of a handful of pixels' maps, which fits the rest badly"
            ),
        ));
    }
    Ok(())
}

/// Rows (and columns) of the blocks [`GramAccumulator::add_columns`] sums.
const GRAM_BLOCK: usize = 64;

/// Streaming accumulator of Σ v vᵀ and Σ v over vectors of length `dim`.
#[derive(Debug, Clone, PartialEq)]
pub struct GramAccumulator {
    dim: usize,
    gram: Vec<f64>,
    sum: Vec<f64>,
    count: u64,
    /// The vector subtracted before f32 products
    /// ([`GramAccumulator::add_columns_f32`]): the mean of the first
    /// columns added, empty until then.
    shift: Vec<f32>,
}

std::thread_local! {
    /// The f32 products of one [`GramAccumulator::add_columns_f32`]: one
    /// buffer a thread, not one an accumulator (a clustered model holds K
    /// accumulators at once).
    static PRODUCTS: std::cell::RefCell<Vec<f32>> = const { std::cell::RefCell::new(Vec::new()) };
}

impl GramAccumulator {
    /// An empty accumulator for vectors of length `dim`.
    pub fn new(dim: usize) -> Self {
        GramAccumulator {
            dim,
            gram: vec![0.0; dim * dim],
            sum: vec![0.0; dim],
            count: 0,
            shift: Vec::new(),
        }
    }

    /// [`GramAccumulator::new`], or `None` when the memory cannot be had.
    pub fn try_new(dim: usize) -> Option<Self> {
        let mut gram = Vec::new();
        gram.try_reserve_exact(dim.checked_mul(dim)?).ok()?;
        gram.resize(dim * dim, 0.0);
        Some(GramAccumulator {
            dim,
            gram,
            sum: vec![0.0; dim],
            count: 0,
            shift: Vec::new(),
        })
    }

    /// Vector length.
    pub fn dim(&self) -> usize {
        self.dim
    }

    /// Vectors added so far.
    pub fn count(&self) -> u64 {
        self.count
    }

    /// Adds the rows of `rows` (row-major, `dim` values each) with one
    /// matrix product: gram += XᵀX.
    pub fn add_rows(&mut self, rows: &[f64]) {
        let n = self.dim;
        assert_eq!(rows.len() % n, 0, "rows must hold whole vectors");
        let k = rows.len() / n;
        if k == 0 {
            return;
        }
        // SAFETY: the pointers cover the slices' extents for the shapes and
        // strides given (X is k×n row-major, read as Xᵀ with swapped strides;
        // gram is n×n row-major), and `gram` does not alias `rows`.
        unsafe {
            matrixmultiply::dgemm(
                n,
                k,
                n,
                1.0,
                rows.as_ptr(),
                1,
                n as isize,
                rows.as_ptr(),
                n as isize,
                1,
                1.0,
                self.gram.as_mut_ptr(),
                n as isize,
                1,
            );
        }
        for row in rows.chunks_exact(n) {
            for (s, &v) in self.sum.iter_mut().zip(row) {
                *s += v;
            }
        }
        self.count += k as u64;
    }

    /// Adds `count` vectors given as the columns of `cols` (`dim × count`,
    /// row-major: `cols[i * count + j]` is entry i of vector j), the layout
    /// in which reflection maps are built a chunk of pixels at a time. The
    /// same sums as [`GramAccumulator::add_rows`] of the transpose, but the
    /// Gram matrix is symmetric, so only its upper block triangle is
    /// multiplied (about 58 % of the work for 349 cells) and then mirrored.
    pub fn add_columns(&mut self, cols: &[f64], count: usize) {
        let n = self.dim;
        assert_eq!(cols.len(), n * count, "cols must be dim × count");
        if count == 0 {
            return;
        }
        for i0 in (0..n).step_by(GRAM_BLOCK) {
            let m = GRAM_BLOCK.min(n - i0);
            // SAFETY: A is rows i0..i0+m of cols (m × count, row stride
            // count); B is cols read transposed from column block i0 on
            // (count × (n − i0)); C is gram[i0.., i0..] (m × (n − i0), row
            // stride n). All lie within the slices; C aliases neither.
            unsafe {
                matrixmultiply::dgemm(
                    m,
                    count,
                    n - i0,
                    1.0,
                    cols.as_ptr().add(i0 * count),
                    count as isize,
                    1,
                    cols.as_ptr().add(i0 * count),
                    1,
                    count as isize,
                    1.0,
                    self.gram.as_mut_ptr().add(i0 * n + i0),
                    n as isize,
                    1,
                );
            }
        }
        // The lower blocks are left as they are: [`GramAccumulator::gram`]
        // mirrors the upper ones once, when the sums are read (mirroring
        // after every chunk cost a tenth of a compress).
        for (s, row) in self.sum.iter_mut().zip(cols.chunks_exact(count)) {
            *s += row.iter().sum::<f64>();
        }
        self.count += count as u64;
    }

    /// [`GramAccumulator::add_columns`] of f32 columns (`cols[i * stride +
    /// j]` is entry i of vector j, j < `count`), with the products in f32:
    /// twice the SIMD lanes and half the bytes of f64. The vectors are
    /// shifted first by one near their mean (the mean of the first vectors
    /// this accumulator saw; `cols` is left shifted) and the f32 products
    /// are of the shifted vectors, so their rounding is relative to the
    /// spread of the data, not to its mean (unshifted, an f32 Gram matrix
    /// would lose the covariance of data far from the origin to
    /// cancellation). The sums kept are still the unshifted ones, in f64:
    /// Σ v vᵀ = Σ (v−s)(v−s)ᵀ + s dᵀ + d sᵀ + n s sᵀ with d = Σ (v−s).
    pub fn add_columns_f32(&mut self, cols: &mut [f32], stride: usize, count: usize) {
        assert!(count <= stride, "count within the stride");
        assert!(cols.len() >= self.dim * stride, "cols must be dim × stride");
        self.add_f32(cols, stride, 1, count);
    }

    /// [`GramAccumulator::add_columns_f32`] of vectors given one after
    /// another (`rows[j * dim + i]` is entry i of vector j).
    pub fn add_rows_f32(&mut self, rows: &mut [f32]) {
        let n = self.dim;
        assert_eq!(rows.len() % n, 0, "rows must hold whole vectors");
        self.add_f32(rows, 1, n, rows.len() / n);
    }

    /// The f32 sums of `count` vectors, entry i of vector j at
    /// `data[i * rs + j * cs]` (one of the strides is 1).
    fn add_f32(&mut self, data: &mut [f32], rs: usize, cs: usize, count: usize) {
        let n = self.dim;
        if count == 0 {
            return;
        }
        let _flush = FlushDenormals::new();
        let mut d = vec![0.0f64; n];
        if self.shift.is_empty() {
            for j in 0..count {
                for (i, d) in d.iter_mut().enumerate() {
                    *d += data[i * rs + j * cs] as f64;
                }
            }
            self.shift = d.iter().map(|&s| (s / count as f64) as f32).collect();
            d.iter_mut().for_each(|d| *d = 0.0);
        }
        if cs == 1 {
            for (i, (&s, d)) in self.shift.iter().zip(&mut d).enumerate() {
                let mut acc = 0.0f64;
                for v in &mut data[i * rs..i * rs + count] {
                    *v -= s;
                    acc += *v as f64;
                }
                *d = acc;
            }
        } else {
            for v in data.chunks_exact_mut(cs).take(count) {
                for ((v, &s), d) in v[..n].iter_mut().zip(&self.shift).zip(&mut d) {
                    *v -= s;
                    *d += *v as f64;
                }
            }
        }
        let c = count as f64;
        PRODUCTS.with_borrow_mut(|scratch| {
            scratch.resize(n * n, 0.0);
            for i0 in (0..n).step_by(GRAM_BLOCK) {
                let m = GRAM_BLOCK.min(n - i0);
                // SAFETY: A is entries i0..i0+m of the vectors (m × count,
                // strides rs and cs), B the same vectors' entries from i0 on read
                // transposed (count × (n − i0)), C is scratch[i0.., i0..] (m × (n
                // − i0), row stride n); β = 0, so C is only written. All lie
                // within the slices (the callers check the extents); C aliases
                // neither.
                unsafe {
                    matrixmultiply::sgemm(
                        m,
                        count,
                        n - i0,
                        1.0,
                        data.as_ptr().add(i0 * rs),
                        rs as isize,
                        cs as isize,
                        data.as_ptr().add(i0 * rs),
                        cs as isize,
                        rs as isize,
                        0.0,
                        scratch.as_mut_ptr().add(i0 * n + i0),
                        n as isize,
                        1,
                    );
                }
                let shift = &self.shift;
                for i in i0..i0 + m {
                    // s_i d_j + d_i s_j + n s_i s_j = s_i d_j + (d_i + n s_i) s_j.
                    let (si, ei) = (shift[i] as f64, d[i] + c * shift[i] as f64);
                    let row = &mut self.gram[i * n + i0..(i + 1) * n];
                    let products = &scratch[i * n + i0..(i + 1) * n];
                    for (((g, &x), &dj), &sj) in
                        row.iter_mut().zip(products).zip(&d[i0..]).zip(&shift[i0..])
                    {
                        *g += x as f64 + si * dj + ei * sj as f64;
                    }
                }
            }
        });
        for ((s, &d), &sh) in self.sum.iter_mut().zip(&d).zip(&self.shift) {
            *s += d + c * sh as f64;
        }
        self.count += count as u64;
    }

    /// Adds another accumulator's sums (for parallel accumulation).
    pub fn merge(&mut self, other: &GramAccumulator) {
        assert_eq!(self.dim, other.dim);
        for (a, b) in self.gram.iter_mut().zip(&other.gram) {
            *a += b;
        }
        for (a, b) in self.sum.iter_mut().zip(&other.sum) {
            *a += b;
        }
        self.count += other.count;
    }

    /// The Gram matrix Σ v vᵀ (`dim × dim`, row-major): the upper blocks as
    /// summed, the lower ones their mirror ([`GramAccumulator::add_columns`]
    /// sums only the upper block triangle; for [`GramAccumulator::add_rows`]
    /// the mirror changes nothing).
    pub fn gram(&self) -> Vec<f64> {
        let n = self.dim;
        let mut g = self.gram.clone();
        for i in 0..n {
            for j in 0..i / GRAM_BLOCK * GRAM_BLOCK {
                g[i * n + j] = g[j * n + i];
            }
        }
        g
    }

    /// The mean vector.
    pub fn mean(&self) -> Vec<f64> {
        let n = self.count.max(1) as f64;
        self.sum.iter().map(|s| s / n).collect()
    }
}

/// While it lives, the current thread takes denormal floats as zero and
/// flushes denormal results to zero (x86-64's MXCSR DAZ and FTZ bits; the
/// previous state comes back when it is dropped). Rendered images hold
/// values down to 1e-45, and f32 products of values below 1e-19 are
/// denormal: each takes a microcode assist on Intel cores, which made the
/// f32 Gram products 3–4× slower than f64 ones on a rendered set. Such values
/// are 10⁻³⁸ of any light a sensor or renderer reports.
struct FlushDenormals {
    #[cfg(target_arch = "x86_64")]
    saved: u32,
}

impl FlushDenormals {
    #[cfg(target_arch = "x86_64")]
    fn new() -> Self {
        let mut saved = 0u32;
        // SAFETY: stmxcsr/ldmxcsr read and write the SSE control register
        // through a pointer to a live u32; only the DAZ (bit 6) and FTZ (bit
        // 15) modes change, and `drop` restores the saved state.
        unsafe {
            std::arch::asm!("stmxcsr [{}]", in(reg) &mut saved as *mut u32, options(nostack));
            let flush = saved | 0x8040;
            std::arch::asm!("ldmxcsr [{}]", in(reg) &flush as *const u32, options(nostack));
        }
        FlushDenormals { saved }
    }

    #[cfg(not(target_arch = "x86_64"))]
    fn new() -> Self {
        FlushDenormals {}
    }
}

impl Drop for FlushDenormals {
    fn drop(&mut self) {
        // SAFETY: restores the state saved in `new` (see there).
        #[cfg(target_arch = "x86_64")]
        unsafe {
            std::arch::asm!("ldmxcsr [{}]", in(reg) &self.saved as *const u32, options(nostack));
        }
    }
}

/// Columns gathered for [`GramAccumulator::add_columns_f32`] until `cap` of
/// them are there: its f32 products then run on blocks long enough to pay
/// for their packing (a chunk of a sampled band can hold a few dozen
/// pixels).
#[derive(Debug, Clone)]
pub struct ColumnBatch {
    dim: usize,
    cap: usize,
    cols: Vec<f32>,
    filled: usize,
}

impl ColumnBatch {
    /// An empty batch of at most `cap` columns of length `dim`.
    pub fn new(dim: usize, cap: usize) -> Self {
        let cap = cap.max(1);
        ColumnBatch {
            dim,
            cap,
            cols: vec![0.0; dim * cap],
            filled: 0,
        }
    }

    /// Appends `count` columns (`cols[i * count + j]` is entry i of column
    /// j), adding the batch to `acc` whenever it is full.
    pub fn push(&mut self, cols: &[f32], count: usize, acc: &mut GramAccumulator) {
        assert_eq!(cols.len(), self.dim * count, "cols must be dim × count");
        let mut j0 = 0;
        while j0 < count {
            let t = (self.cap - self.filled).min(count - j0);
            for (dst, src) in self
                .cols
                .chunks_exact_mut(self.cap)
                .zip(cols.chunks_exact(count))
            {
                dst[self.filled..self.filled + t].copy_from_slice(&src[j0..j0 + t]);
            }
            self.filled += t;
            j0 += t;
            if self.filled == self.cap {
                self.flush(acc);
            }
        }
    }

    /// Adds the columns gathered so far to `acc`.
    pub fn flush(&mut self, acc: &mut GramAccumulator) {
        acc.add_columns_f32(&mut self.cols, self.cap, self.filled);
        self.filled = 0;
    }
}

/// Eigencomponents of a set of reflection maps.
#[derive(Debug, Clone, PartialEq)]
pub struct Pca {
    /// The mean map subtracted before projection, if centred.
    pub mean: Option<Vec<f64>>,
    /// The first P eigencomponents, each of the accumulator's length,
    /// orthonormal, in order of falling eigenvalue.
    pub components: Vec<Vec<f64>>,
    /// The leading eigenvalues (per vector: covariance or second moment),
    /// falling: all of them, or at least P when only the leading ones were
    /// computed ([`pca`] on long vectors).
    pub eigenvalues: Vec<f64>,
    /// The sum of all eigenvalues (the trace): the total variance.
    pub total: f64,
}

impl Pca {
    /// The fraction of the total variance (or energy, uncentred) that each
    /// kept component captures.
    pub fn energy(&self) -> Vec<f64> {
        let total = self.total;
        self.eigenvalues[..self.components.len()]
            .iter()
            .map(|v| if total > 0.0 { v.max(0.0) / total } else { 0.0 })
            .collect()
    }
}

/// Decomposes the accumulated matrix and keeps `p` components. `centred`
/// subtracts the mean first (covariance); otherwise the second-moment matrix.
pub fn pca(acc: &GramAccumulator, p: usize, centred: bool) -> Result<Pca> {
    let n = acc.dim;
    if p == 0 || p > n {
        return Err(Error::Invalid(format!(
            "{p} components asked for, but the grid has {n} cells: use 1 to {n}"
        )));
    }
    if acc.count == 0 {
        return Err(Error::Invalid("no reflection maps to analyse".into()));
    }
    let count = acc.count as f64;
    let mean = acc.mean();
    let mut m = DMatrix::<f64>::from_row_slice(n, n, &acc.gram()) / count;
    if centred {
        for i in 0..n {
            for j in 0..n {
                m[(i, j)] -= mean[i] * mean[j];
            }
        }
    }
    // Symmetrise against rounding so the solver sees an exactly symmetric matrix.
    let m = (&m + m.transpose()) * 0.5;
    if m.iter().any(|v| !v.is_finite()) {
        return Err(Error::Invalid(
            "the reflection maps hold non-finite values".into(),
        ));
    }
    let (values, vectors) = if n >= SUBSPACE_MIN_DIM && p + SUBSPACE_EXTRA <= n / 2 {
        leading_eigen(&m, p)
    } else {
        let eig = SymmetricEigen::new(m.clone());
        (eig.eigenvalues, eig.eigenvectors)
    };
    let mut order: Vec<usize> = (0..values.len()).collect();
    order.sort_by(|&a, &b| values[b].total_cmp(&values[a]));
    let eigenvalues: Vec<f64> = order.iter().map(|&i| values[i]).collect();
    // Negative eigenvalues are rounding; the total variance is the trace
    // (the sum of all eigenvalues) without them when all are known.
    let total = if values.len() == n {
        eigenvalues.iter().map(|v| v.max(0.0)).sum()
    } else {
        m.trace().max(0.0)
    };
    let components = order[..p]
        .iter()
        .map(|&i| {
            let mut v: Vec<f64> = vectors.column(i).iter().copied().collect();
            // A fixed sign so that files are reproducible: positive sum, or a
            // positive largest entry when the sum is nearly zero.
            let s: f64 = v.iter().sum();
            let big = v
                .iter()
                .copied()
                .fold(0.0f64, |a, b| if b.abs() > a.abs() { b } else { a });
            let flip = if s.abs() > 1e-9 { s < 0.0 } else { big < 0.0 };
            if flip {
                v.iter_mut().for_each(|x| *x = -*x);
            }
            v
        })
        .collect();
    Ok(Pca {
        mean: centred.then_some(mean),
        components,
        eigenvalues,
        total,
    })
}

/// Vectors at least this long (joint colour maps: 3 × 349 at Q = 21) get
/// their leading eigenvectors by subspace iteration instead of a full
/// decomposition (measured: 0.7 s for all 1047, some 30 ms for 25).
const SUBSPACE_MIN_DIM: usize = 600;
/// Extra vectors the subspace iteration carries beyond P (they speed its
/// convergence: the rate is λ_{P+extra}/λ_P per step). 32 rather than 16:
/// the 16 clusters' PCAs of a 1024×1024 × 349 set (P = 76 of 1047) took
/// 1.07–1.13 s against 1.28–1.39 s, the relit lights the same to 0.01 dB.
const SUBSPACE_EXTRA: usize = 32;
/// Steps of subspace iteration at most.
const SUBSPACE_STEPS: usize = 300;

/// The `p` leading eigenpairs of the symmetric positive semi-definite `m`
/// by block subspace iteration with Rayleigh–Ritz (Golub & Van Loan §8.3):
/// Q ← qr(M Q) from a fixed start, until every wanted Ritz pair's residual
/// ‖M v − λ v‖ is below 1e-6·λ₁ (or SUBSPACE_STEPS steps). Deterministic:
/// the start is a fixed pseudo-random matrix. Returns (values, vectors as
/// columns), `p + SUBSPACE_EXTRA` of them, unsorted.
fn leading_eigen(m: &DMatrix<f64>, p: usize) -> (nalgebra::DVector<f64>, DMatrix<f64>) {
    let n = m.nrows();
    let l = (p + SUBSPACE_EXTRA).min(n);
    let mut state = 0x853c_49e6_748f_ea9bu64;
    let start = DMatrix::<f64>::from_fn(n, l, |_, _| {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        (state >> 11) as f64 / (1u64 << 53) as f64 - 0.5
    });
    let mut q = orthonormal_basis(m * start);
    let mut ritz = (nalgebra::DVector::zeros(l), DMatrix::zeros(n, l));
    for step in 0..SUBSPACE_STEPS {
        let y = m * &q;
        // Rayleigh–Ritz every few steps: T = Qᵀ M Q, its eigenpairs give
        // the Ritz pairs; stop when the wanted ones have converged.
        if step % 4 == 3 || step + 1 == SUBSPACE_STEPS {
            let t = q.transpose() * &y;
            let t = (&t + t.transpose()) * 0.5;
            let eig = SymmetricEigen::new(t);
            let v = &q * &eig.eigenvectors;
            let mv = &y * &eig.eigenvectors;
            let top = eig.eigenvalues.iter().fold(0.0f64, |a, &b| a.max(b));
            let mut order: Vec<usize> = (0..l).collect();
            order.sort_by(|&a, &b| eig.eigenvalues[b].total_cmp(&eig.eigenvalues[a]));
            let converged = order[..p].iter().all(|&i| {
                let r = mv.column(i) - v.column(i) * eig.eigenvalues[i];
                r.norm() <= 1e-6 * top.max(f64::MIN_POSITIVE)
            });
            ritz = (eig.eigenvalues, v);
            if converged {
                break;
            }
        }
        q = orthonormal_basis(y);
    }
    ritz
}

/// An orthonormal basis of the span of `y`'s columns (n × l, n ≥ l): by
/// CholeskyQR2 (Fukaya et al. 2014: Q = Y R⁻¹ with RᵀR = YᵀY, twice), whose
/// work is three matrix products (`dgemm`) and an l × l Cholesky factor a
/// pass; nalgebra's Householder QR, column by column, was a third of the
/// subspace iteration's time. The second pass makes the basis orthonormal
/// to rounding where cond(Y) < 10⁸ or so; where the first pass's columns
/// are far from orthonormal (the second Gram matrix more than ½ from I), or
/// a factor fails (Y of lower rank: a cluster of few pixels), Householder
/// QR gives the basis instead.
fn orthonormal_basis(y: DMatrix<f64>) -> DMatrix<f64> {
    fn pass(y: &DMatrix<f64>, bound: f64) -> Option<DMatrix<f64>> {
        let gram = y.transpose() * y;
        let l = gram.ncols();
        let off = (0..l)
            .flat_map(|i| (0..l).map(move |j| (i, j)))
            .map(|(i, j)| (gram[(i, j)] - f64::from(u8::from(i == j))).abs())
            .fold(0.0f64, f64::max);
        if off > bound || !off.is_finite() {
            return None;
        }
        let lower = gram.cholesky()?.unpack();
        // Q = Y L⁻ᵀ: L⁻¹ of the small triangle, then one product.
        let inverse = lower.solve_lower_triangular(&DMatrix::identity(l, l))?;
        Some(y * inverse.transpose())
    }
    pass(&y, f64::INFINITY)
        .and_then(|q| pass(&q, 0.5))
        .unwrap_or_else(|| y.qr().q())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gram_matches_naive_sum_and_merge() {
        let rows: Vec<f64> = (0..5 * 3).map(|i| ((i * 7) % 11) as f64 - 4.0).collect();
        let mut a = GramAccumulator::new(3);
        a.add_rows(&rows[..6]);
        let mut b = GramAccumulator::new(3);
        b.add_rows(&rows[6..]);
        a.merge(&b);
        for i in 0..3 {
            for j in 0..3 {
                let naive: f64 = rows.chunks(3).map(|r| r[i] * r[j]).sum();
                assert_eq!(a.gram()[i * 3 + j], naive);
            }
        }
        assert_eq!(a.count(), 5);
    }

    #[test]
    fn columns_give_the_same_sums_as_rows() {
        // 150 vectors of length 70 (more than one block of 64).
        let (n, k) = (70, 150);
        let rows: Vec<f64> = (0..n * k).map(|i| ((i * 37) % 23) as f64 - 11.0).collect();
        let mut cols = vec![0.0; n * k];
        for j in 0..k {
            for i in 0..n {
                cols[i * k + j] = rows[j * n + i];
            }
        }
        let mut a = GramAccumulator::new(n);
        a.add_rows(&rows);
        let mut b = GramAccumulator::new(n);
        b.add_columns(&cols[..], k);
        b.add_columns(&[], 0);
        assert_eq!(a.gram(), b.gram());
        assert_eq!((a.sum, a.count), (b.sum, b.count));
    }

    /// A xorshift generator of values uniform in [−½, ½) from `seed`.
    fn uniform_around_zero(mut state: u64) -> impl FnMut() -> f64 {
        move || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            (state >> 11) as f64 / (1u64 << 53) as f64 - 0.5
        }
    }

    /// `k` pseudo-random vectors of length `n` around `offset`: spread 1
    /// in a decaying spectrum.
    fn vectors_far_from_the_origin(n: usize, k: usize, offset: f64) -> Vec<f64> {
        let mut next = uniform_around_zero(0x9e37_79b9_7f4a_7c15u64);
        (0..n * k)
            .map(|i| offset + next() / (1.0 + 0.1 * (i % n) as f64))
            .map(|v| v as f32 as f64)
            .collect()
    }

    /// Covariance from an accumulator's sums.
    fn covariance(acc: &GramAccumulator) -> Vec<f64> {
        let (n, c, mean) = (acc.dim, acc.count as f64, acc.mean());
        let g = acc.gram();
        (0..n * n)
            .map(|ij| g[ij] / c - mean[ij / n] * mean[ij % n])
            .collect()
    }

    #[test]
    fn f32_products_of_shifted_vectors_keep_the_covariance_of_data_far_from_the_origin() {
        // 150 vectors of 70 (more than a block) around 1000 with a spread of
        // 1: unshifted, f32 products would lose the covariance (ε·10⁶ ≫ 1).
        let (n, k) = (70, 150);
        let rows = vectors_far_from_the_origin(n, k, 1000.0);
        let mut exact = GramAccumulator::new(n);
        exact.add_rows(&rows);
        let want = covariance(&exact);
        let scale = (0..n).map(|i| want[i * n + i]).fold(0.0f64, f64::max);
        let close = |acc: &GramAccumulator, what: &str| {
            let got = covariance(acc);
            let worst = got
                .iter()
                .zip(&want)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0f64, f64::max);
            assert!(worst <= 1e-4 * scale, "{what}: {worst} of {scale}");
            assert_eq!(acc.count, exact.count, "{what}");
            for (a, b) in acc.sum.iter().zip(&exact.sum) {
                assert!((a - b).abs() <= 1e-9 * b.abs(), "{what}: sums {a} {b}");
            }
        };
        // Vectors one after another, in two calls (the shift from the first).
        let mut f32_rows: Vec<f32> = rows.iter().map(|&v| v as f32).collect();
        let mut by_rows = GramAccumulator::new(n);
        let (a, b) = f32_rows.split_at_mut(40 * n);
        by_rows.add_rows_f32(a);
        by_rows.add_rows_f32(b);
        close(&by_rows, "rows");
        // Columns, through a batch of 64 (three flushes, the last partial).
        let mut cols = vec![0.0f32; n * k];
        for j in 0..k {
            for i in 0..n {
                cols[i * k + j] = rows[j * n + i] as f32;
            }
        }
        let mut batched = GramAccumulator::new(n);
        let mut batch = ColumnBatch::new(n, 64);
        batch.push(&cols, k, &mut batched);
        batch.flush(&mut batched);
        close(&batched, "columns");
        // A merge of a shifted and an f64 accumulator is the whole set's.
        let mut half = GramAccumulator::new(n);
        half.add_rows(&rows[..75 * n]);
        let mut rest: Vec<f32> = rows[75 * n..].iter().map(|&v| v as f32).collect();
        let mut other = GramAccumulator::new(n);
        other.add_rows_f32(&mut rest);
        half.merge(&other);
        close(&half, "merged");
    }

    #[test]
    fn denormal_values_count_as_zero_and_the_float_mode_comes_back() {
        #[cfg(target_arch = "x86_64")]
        let mode = || {
            let mut m = 0u32;
            // SAFETY: stores the SSE control register into a live u32.
            unsafe { std::arch::asm!("stmxcsr [{}]", in(reg) &mut m as *mut u32) };
            m
        };
        #[cfg(target_arch = "x86_64")]
        let before = mode();
        // Rendered images hold values like 1e-45 next to ordinary ones.
        let n = 3;
        let mut rows = vec![1e-45f32, 0.5, 2.0, 0.0, 0.25, 1e-40, 1e-45, 1.0, 3.0];
        let mut acc = GramAccumulator::new(n);
        acc.add_rows_f32(&mut rows);
        let plain = [0.0, 0.5, 2.0, 0.0, 0.25, 0.0, 0.0, 1.0, 3.0];
        let mut exact = GramAccumulator::new(n);
        exact.add_rows(&plain);
        for (a, b) in acc.gram().iter().zip(exact.gram()) {
            assert!((a - b).abs() <= 1e-6, "{a} vs {b}");
        }
        #[cfg(target_arch = "x86_64")]
        assert_eq!(mode(), before, "the MXCSR flags are restored");
    }

    #[test]
    fn pca_recovers_a_dominant_direction() {
        let mut acc = GramAccumulator::new(4);
        let dir = [0.5, 0.5, 0.5, 0.5];
        let mut rows = Vec::new();
        for k in 0..200 {
            let t = (k as f64 * 0.37).sin() * 3.0 + 1.0;
            let noise = (k as f64 * 1.7).cos() * 0.01;
            rows.extend(
                dir.iter()
                    .enumerate()
                    .map(|(i, d)| d * t + if i == 1 { noise } else { 0.0 }),
            );
        }
        acc.add_rows(&rows);
        for centred in [false, true] {
            let p = pca(&acc, 2, centred).unwrap();
            let c = &p.components[0];
            let dot: f64 = c.iter().zip(dir).map(|(a, b)| a * b).sum();
            assert!(dot > 0.9999, "{c:?}");
            assert!(p.energy()[0] > 0.99);
            let norm: f64 = p.components[1].iter().map(|x| x * x).sum();
            assert!((norm - 1.0).abs() < 1e-9);
        }
    }

    #[test]
    fn cholesky_qr2_gives_an_orthonormal_basis_of_the_same_span() {
        // Columns of very different lengths (condition number about 10⁶,
        // as M·Q has in subspace iteration), and columns that depend on
        // each other (Householder QR then).
        let (n, l) = (300, 12);
        let mut next = uniform_around_zero(0x2545_f491_4f6c_dd1du64);
        let y = DMatrix::from_fn(n, l, |_, j| next() * 10f64.powi(-(j as i32) / 2));
        let mut dependent = y.clone();
        let first = dependent.column(0).clone_owned();
        dependent.set_column(3, &(first * 2.0));
        for (y, full_rank) in [(y, true), (dependent, false)] {
            let q = orthonormal_basis(y.clone());
            assert_eq!(q.shape(), (n, l));
            let err = (q.transpose() * &q - DMatrix::<f64>::identity(l, l))
                .abs()
                .max();
            assert!(err < 1e-12, "QᵀQ − I = {err:e}");
            if full_rank {
                // The same span: Y projected on Q is Y.
                let rest = &y - &q * (q.transpose() * &y);
                assert!(
                    rest.abs().max() < 1e-12 * y.abs().max(),
                    "{}",
                    rest.abs().max()
                );
            }
        }
    }

    #[test]
    fn subspace_iteration_finds_the_leading_eigenpairs() {
        // A 700 × 700 covariance with a decaying spectrum (as reflection
        // maps have), from 900 pseudo-random vectors.
        let n = 700;
        let mut next = uniform_around_zero(0x1234_5678_9abc_def1u64);
        let mut acc = GramAccumulator::new(n);
        let mut rows = Vec::new();
        for _ in 0..900 {
            let r: Vec<f64> = (0..n).map(|i| next() / (1.0 + 0.05 * i as f64)).collect();
            rows.extend(r);
        }
        acc.add_rows(&rows);
        let p = 20;
        let fast = pca(&acc, p, true).unwrap();
        assert!(fast.eigenvalues.len() < n, "the subspace path ran");
        // The full decomposition of the same matrix.
        let count = acc.count as f64;
        let mean = acc.mean();
        let g = acc.gram();
        let m = DMatrix::from_fn(n, n, |i, j| g[i * n + j] / count - mean[i] * mean[j]);
        let m = (&m + m.transpose()) * 0.5;
        let full = SymmetricEigen::new(m.clone());
        let mut vals: Vec<f64> = full.eigenvalues.iter().copied().collect();
        vals.sort_by(|a, b| b.total_cmp(a));
        for k in 0..p {
            assert!(
                (fast.eigenvalues[k] - vals[k]).abs() <= 1e-6 * vals[0],
                "λ{k}"
            );
            // Each vector is an eigenvector: ‖M v − λ v‖ small.
            let v = nalgebra::DVector::from_column_slice(&fast.components[k]);
            let r = &m * &v - &v * fast.eigenvalues[k];
            assert!(r.norm() <= 1e-5 * vals[0], "residual {k}: {}", r.norm());
        }
        let total: f64 = vals.iter().map(|v| v.max(0.0)).sum();
        assert!((fast.total - total).abs() <= 1e-9 * total);
    }

    #[test]
    fn bad_component_counts() {
        let mut acc = GramAccumulator::new(3);
        acc.add_rows(&[1.0, 2.0, 3.0]);
        assert!(pca(&acc, 0, true).is_err());
        assert!(
            pca(&acc, 4, true)
                .unwrap_err()
                .to_string()
                .contains("1 to 3")
        );
    }
}
