//! The PCA basis: eigencomponents of the reflection maps, shared by the three
//! colour planes (as in the paper).
//!
//! The Gram matrix Σ v vᵀ and the sum Σ v are accumulated in f64 while pixels
//! stream past, so memory does not grow with the image; the covariance
//! (centred) or the second-moment matrix (uncentred) is then decomposed with
//! nalgebra's symmetric eigensolver.

use crate::{Error, Result};
use nalgebra::{DMatrix, SymmetricEigen};

/// Rows (and columns) of the blocks [`GramAccumulator::add_columns`] sums.
const GRAM_BLOCK: usize = 64;

/// Streaming accumulator of Σ v vᵀ and Σ v over vectors of length `dim`.
#[derive(Debug, Clone, PartialEq)]
pub struct GramAccumulator {
    dim: usize,
    gram: Vec<f64>,
    sum: Vec<f64>,
    count: u64,
}

impl GramAccumulator {
    /// An empty accumulator for vectors of length `dim`.
    pub fn new(dim: usize) -> Self {
        GramAccumulator {
            dim,
            gram: vec![0.0; dim * dim],
            sum: vec![0.0; dim],
            count: 0,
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
/// convergence: the rate is λ_{P+extra}/λ_P per step).
const SUBSPACE_EXTRA: usize = 16;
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
    let mut q = (m * start).qr().q();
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
        q = y.qr().q();
    }
    ritz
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
    fn subspace_iteration_finds_the_leading_eigenpairs() {
        // A 700 × 700 covariance with a decaying spectrum (as reflection
        // maps have), from 900 pseudo-random vectors.
        let n = 700;
        let mut state = 0x1234_5678_9abc_def1u64;
        let mut next = || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            (state >> 11) as f64 / (1u64 << 53) as f64 - 0.5
        };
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
