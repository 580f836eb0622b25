//! Projection of chosen vectors onto a basis where they lie: κ_r = Φx_r for
//! the vectors `rows` of a buffer, in place of gathering the rows and a
//! matrix product (whose packing of the gathered rows cost as much as its
//! arithmetic: a 2000×1500 × 49 dome's pass 2 spent 15 % packing them and
//! 5 % gathering and centring them, by perf).
//!
//! The components are stored transposed with P padded to whole 16-lane
//! blocks ([`PackedComponents`]); the AVX2 path takes six vectors and 16
//! components a step (twelve accumulators, each component row loaded once
//! for the six), the AVX-512 path six vectors and 32 components (half the
//! multiply-add instructions, and each vector read once for P ≤ 32: the
//! 4000×3000 dome's pass 2 spends a third of its time here), the scalar
//! path the same sums in the same order (one fused multiply-add a term,
//! i rising), so all give the same bits.

/// Components in a block of the packed layout.
const BLOCK: usize = 16;

/// Φ (P × D) stored for [`project_rows`]: `t[i·pp + k]` = `Φ[k][i]`, with
/// pp = P rounded up to 16 and zeros past P.
#[derive(Debug, Clone)]
pub struct PackedComponents {
    t: Vec<f32>,
    dim: usize,
    p: usize,
    pp: usize,
}

impl PackedComponents {
    /// Packs `matrix` (P × D, row-major) of `p` components.
    pub fn new(matrix: &[f32], p: usize) -> Self {
        let dim = matrix.len().checked_div(p).unwrap_or(0);
        assert_eq!(dim * p, matrix.len(), "a P × D matrix");
        let pp = p.div_ceil(BLOCK) * BLOCK;
        let mut t = vec![0.0f32; dim * pp];
        for (k, row) in matrix.chunks_exact(dim.max(1)).enumerate().take(p) {
            for (i, &v) in row.iter().enumerate() {
                t[i * pp + k] = v;
            }
        }
        Self { t, dim, p, pp }
    }

    /// The number of components, P.
    pub fn components(&self) -> usize {
        self.p
    }

    /// The length of a vector, D.
    pub fn dim(&self) -> usize {
        self.dim
    }
}

/// `out[r·P + k]` = Σᵢ `Φ[k][i] · x_{rows[r]}[i]` for each listed vector
/// (vector v of `x` is `x[v·D .. (v + 1)·D]`), summed i rising with a fused
/// multiply-add a term; the same bits on every path. (Centring is the
/// caller's: in place, or Φμ subtracted.)
pub fn project_rows(pk: &PackedComponents, x: &[f32], rows: &[u32], out: &mut [f32]) {
    let (dim, p) = (pk.dim, pk.p);
    assert_eq!(out.len(), rows.len() * p, "P outputs a vector");
    assert!(
        rows.iter().all(|&r| (r as usize + 1) * dim <= x.len()),
        "every listed vector lies in x"
    );
    if rows.is_empty() || p == 0 {
        return;
    }
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx512f") {
        // SAFETY: the CPU has AVX-512F; every vector read lies in x and
        // every row of `t` has pp values (checked above and by construction).
        unsafe { avx512::project_rows(pk, x, rows, out) };
        return;
    }
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
        // SAFETY: the CPU has AVX2 and FMA; every vector read lies in x and
        // every row of `t` has pp values (checked above and by construction).
        unsafe { avx2::project_rows(pk, x, rows, out) };
        return;
    }
    project_rows_scalar(pk, x, rows, out);
}

/// The scalar path of [`project_rows`] (also its reference in the tests).
fn project_rows_scalar(pk: &PackedComponents, x: &[f32], rows: &[u32], out: &mut [f32]) {
    let (dim, p, pp) = (pk.dim, pk.p, pk.pp);
    let mut acc = vec![0.0f32; pp];
    for (&r, o) in rows.iter().zip(out.chunks_exact_mut(p)) {
        let v = &x[r as usize * dim..(r as usize + 1) * dim];
        acc.fill(0.0);
        for (i, &c) in v.iter().enumerate() {
            for (a, &w) in acc.iter_mut().zip(&pk.t[i * pp..(i + 1) * pp]) {
                *a = w.mul_add(c, *a);
            }
        }
        o.copy_from_slice(&acc[..p]);
    }
}

#[cfg(target_arch = "x86_64")]
mod avx2 {
    use super::{BLOCK, PackedComponents};
    use std::arch::x86_64::*;

    /// Vectors a step: six of them × 16 components hold twelve
    /// accumulators.
    const ROWS: usize = 6;

    /// See [`super::project_rows`]: six vectors a step, then the rest in one
    /// shorter step (a short step of six repeating its last vector cost a
    /// whole step: some 7 % of a clustered pass 2's projections, whose
    /// groups of one cluster's vectors end in such a step each).
    ///
    /// # Safety
    /// The CPU has AVX2 and FMA; the arguments passed `project_rows`'
    /// checks.
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn project_rows(
        pk: &PackedComponents,
        x: &[f32],
        rows: &[u32],
        out: &mut [f32],
    ) {
        let p = pk.p;
        let whole = rows.len() / ROWS * ROWS;
        let (head, tail) = out.split_at_mut(whole * p);
        // SAFETY (each call): as this function's.
        unsafe {
            for (group, out) in rows[..whole]
                .chunks_exact(ROWS)
                .zip(head.chunks_exact_mut(ROWS * p))
            {
                step::<ROWS>(pk, x, group, out);
            }
            let rest = &rows[whole..];
            match rest.len() {
                0 => {}
                1 => step::<1>(pk, x, rest, tail),
                2 => step::<2>(pk, x, rest, tail),
                3 => step::<3>(pk, x, rest, tail),
                4 => step::<4>(pk, x, rest, tail),
                _ => step::<5>(pk, x, rest, tail),
            }
        }
    }

    /// `R` vectors (`group`) × all components into `out` (R × P), 16
    /// components at a time: 2R accumulators, each vector's value broadcast
    /// straight from memory (a load, no arithmetic) serving two
    /// multiply-adds, one fused multiply-add a term, i rising.
    ///
    /// # Safety
    /// As [`project_rows`]; `group` holds R vectors and `out` R × P values.
    #[target_feature(enable = "avx2,fma")]
    #[inline]
    unsafe fn step<const R: usize>(
        pk: &PackedComponents,
        x: &[f32],
        group: &[u32],
        out: &mut [f32],
    ) {
        let (dim, p, pp) = (pk.dim, pk.p, pk.pp);
        let t = pk.t.as_ptr();
        let v: [*const f32; R] =
            std::array::from_fn(|q| x.as_ptr().wrapping_add(group[q] as usize * dim));
        let mut lanes = [[0.0f32; BLOCK]; R];
        for k0 in (0..pp).step_by(BLOCK) {
            // SAFETY: i < dim reads inside each listed vector and row i of t
            // (pp values from k0 + 16 ≤ pp).
            unsafe {
                let mut a = [[_mm256_setzero_ps(); 2]; R];
                for i in 0..dim {
                    let w = t.add(i * pp + k0);
                    let (w0, w1) = (_mm256_loadu_ps(w), _mm256_loadu_ps(w.add(8)));
                    for q in 0..R {
                        let c = _mm256_broadcast_ss(&*v[q].add(i));
                        a[q][0] = _mm256_fmadd_ps(w0, c, a[q][0]);
                        a[q][1] = _mm256_fmadd_ps(w1, c, a[q][1]);
                    }
                }
                for (acc, lane) in a.iter().zip(lanes.iter_mut()) {
                    _mm256_storeu_ps(lane.as_mut_ptr(), acc[0]);
                    _mm256_storeu_ps(lane.as_mut_ptr().add(8), acc[1]);
                }
            }
            let n = BLOCK.min(p - k0);
            for (lane, o) in lanes.iter().zip(out.chunks_exact_mut(p)) {
                o[k0..k0 + n].copy_from_slice(&lane[..n]);
            }
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod avx512 {
    use super::{BLOCK, PackedComponents};
    use std::arch::x86_64::*;

    /// Vectors a step: six of them × 32 components hold twelve 16-lane
    /// accumulators; for P ≤ 16 twelve vectors (one register each: six
    /// left the multiply-adds waiting on each other, 1.5–1.7 against 1.9
    /// times the AVX2 path's speed).
    const ROWS: usize = 6;
    const ROWS_ONE_BLOCK: usize = 12;

    /// See [`super::project_rows`]: [`ROWS`] (or [`ROWS_ONE_BLOCK`]) vectors
    /// a step, then the rest in shorter steps, as the AVX2 path.
    ///
    /// # Safety
    /// The CPU has AVX-512F; the arguments passed `project_rows`' checks.
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn project_rows(
        pk: &PackedComponents,
        x: &[f32],
        rows: &[u32],
        out: &mut [f32],
    ) {
        // SAFETY: as this function's.
        unsafe {
            if pk.pp == BLOCK {
                steps::<ROWS_ONE_BLOCK>(pk, x, rows, out);
            } else {
                steps::<ROWS>(pk, x, rows, out);
            }
        }
    }

    /// [`project_rows`] `S` vectors a step.
    ///
    /// # Safety
    /// As [`project_rows`].
    #[target_feature(enable = "avx512f")]
    unsafe fn steps<const S: usize>(
        pk: &PackedComponents,
        x: &[f32],
        rows: &[u32],
        out: &mut [f32],
    ) {
        let p = pk.p;
        let whole = rows.len() / S * S;
        let (head, mut tail) = out.split_at_mut(whole * p);
        let mut rest = &rows[whole..];
        // SAFETY (each call): as this function's.
        unsafe {
            for (group, out) in rows[..whole]
                .chunks_exact(S)
                .zip(head.chunks_exact_mut(S * p))
            {
                step::<S>(pk, x, group, out);
            }
            if rest.len() >= ROWS {
                let (now, later) = tail.split_at_mut(ROWS * p);
                step::<ROWS>(pk, x, &rest[..ROWS], now);
                (rest, tail) = (&rest[ROWS..], later);
            }
            match rest.len() {
                0 => {}
                1 => step::<1>(pk, x, rest, tail),
                2 => step::<2>(pk, x, rest, tail),
                3 => step::<3>(pk, x, rest, tail),
                4 => step::<4>(pk, x, rest, tail),
                _ => step::<5>(pk, x, rest, tail),
            }
        }
    }

    /// `R` vectors (`group`) × all components into `out` (R × P): 32
    /// components at a time (two registers a vector), then a last 16 where
    /// P rounds up to an odd number of blocks; one fused multiply-add a
    /// term, i rising, as the other paths.
    ///
    /// # Safety
    /// As [`project_rows`]; `group` holds R vectors and `out` R × P values.
    #[target_feature(enable = "avx512f")]
    #[inline]
    unsafe fn step<const R: usize>(
        pk: &PackedComponents,
        x: &[f32],
        group: &[u32],
        out: &mut [f32],
    ) {
        let (dim, p, pp) = (pk.dim, pk.p, pk.pp);
        let t = pk.t.as_ptr();
        let v: [*const f32; R] =
            std::array::from_fn(|q| x.as_ptr().wrapping_add(group[q] as usize * dim));
        let mut lanes = [[0.0f32; 2 * BLOCK]; R];
        let mut k0 = 0;
        while k0 < pp {
            let width = if k0 + 2 * BLOCK <= pp {
                2 * BLOCK
            } else {
                BLOCK
            };
            // SAFETY: i < dim reads inside each listed vector and row i of t
            // (pp values from k0 + width ≤ pp).
            unsafe {
                if width == 2 * BLOCK {
                    let mut a = [[_mm512_setzero_ps(); 2]; R];
                    for i in 0..dim {
                        let w = t.add(i * pp + k0);
                        let (w0, w1) = (_mm512_loadu_ps(w), _mm512_loadu_ps(w.add(BLOCK)));
                        for q in 0..R {
                            let c = _mm512_set1_ps(*v[q].add(i));
                            a[q][0] = _mm512_fmadd_ps(w0, c, a[q][0]);
                            a[q][1] = _mm512_fmadd_ps(w1, c, a[q][1]);
                        }
                    }
                    for (acc, lane) in a.iter().zip(lanes.iter_mut()) {
                        _mm512_storeu_ps(lane.as_mut_ptr(), acc[0]);
                        _mm512_storeu_ps(lane.as_mut_ptr().add(BLOCK), acc[1]);
                    }
                } else {
                    let mut a = [_mm512_setzero_ps(); R];
                    for i in 0..dim {
                        let w0 = _mm512_loadu_ps(t.add(i * pp + k0));
                        for q in 0..R {
                            let c = _mm512_set1_ps(*v[q].add(i));
                            a[q] = _mm512_fmadd_ps(w0, c, a[q]);
                        }
                    }
                    for (acc, lane) in a.iter().zip(lanes.iter_mut()) {
                        _mm512_storeu_ps(lane.as_mut_ptr(), *acc);
                    }
                }
            }
            let n = width.min(p - k0);
            for (lane, o) in lanes.iter().zip(out.chunks_exact_mut(p)) {
                o[k0..k0 + n].copy_from_slice(&lane[..n]);
            }
            k0 += width;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Φx in f64, the definition.
    fn reference(m: &[f32], p: usize, dim: usize, x: &[f32], rows: &[u32]) -> Vec<f64> {
        let mut out = Vec::new();
        for &r in rows {
            let v = &x[r as usize * dim..(r as usize + 1) * dim];
            for k in 0..p {
                out.push((0..dim).map(|i| m[k * dim + i] as f64 * v[i] as f64).sum());
            }
        }
        out
    }

    #[test]
    fn rows_are_projected_as_defined_and_every_path_gives_the_same_bits() {
        let mut u = crate::testing::uniform(7);
        // P below, at and past a block; D odd; row counts with every tail.
        for &(p, dim, vectors) in &[
            (1, 5, 3),
            (16, 33, 9),
            (25, 1047, 11),
            (38, 349, 6),
            (76, 64, 13),
            // P ≤ 16 with more vectors than one AVX-512 step of twelve.
            (9, 50, 30),
            (30, 147, 20),
        ] {
            let m: Vec<f32> = (0..p * dim).map(|_| u() - 0.5).collect();
            let x: Vec<f32> = (0..vectors * dim).map(|_| u() - 0.5).collect();
            let pk = PackedComponents::new(&m, p);
            assert_eq!((pk.components(), pk.dim()), (p, dim));
            for n in 0..=vectors.min(13) {
                // Out of order, with a repeat: any list of vectors.
                let rows: Vec<u32> = (0..n).map(|q| ((q * 5 + 3) % vectors) as u32).collect();
                let mut fast = vec![f32::NAN; n * p];
                let mut scalar = vec![f32::NAN; n * p];
                project_rows(&pk, &x, &rows, &mut fast);
                project_rows_scalar(&pk, &x, &rows, &mut scalar);
                #[cfg(target_arch = "x86_64")]
                {
                    let bits = |v: &[f32]| v.iter().map(|v| v.to_bits()).collect::<Vec<_>>();
                    let mut path = vec![f32::NAN; n * p];
                    if std::arch::is_x86_feature_detected!("avx2")
                        && std::arch::is_x86_feature_detected!("fma")
                    {
                        // SAFETY: the CPU has the features; the arguments as above.
                        unsafe { avx2::project_rows(&pk, &x, &rows, &mut path) };
                        assert_eq!(bits(&path), bits(&scalar), "AVX2, P = {p}, {n} rows");
                    }
                    if std::arch::is_x86_feature_detected!("avx512f") {
                        // SAFETY: as above.
                        unsafe { avx512::project_rows(&pk, &x, &rows, &mut path) };
                        assert_eq!(bits(&path), bits(&scalar), "AVX-512, P = {p}, {n} rows");
                    }
                }
                assert_eq!(
                    fast.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
                    scalar.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
                    "P = {p}, D = {dim}, {n} rows"
                );
                let want = reference(&m, p, dim, &x, &rows);
                for (got, want) in fast.iter().zip(&want) {
                    assert!(
                        (*got as f64 - want).abs() <= 1e-5 * (1.0 + dim as f64).sqrt(),
                        "P = {p}, D = {dim}: {got} vs {want}"
                    );
                }
            }
        }
    }

    #[test]
    #[should_panic(expected = "every listed vector lies in x")]
    fn a_row_past_the_buffer_is_refused() {
        let pk = PackedComponents::new(&[1.0, 2.0], 1);
        project_rows(&pk, &[1.0, 2.0], &[1], &mut [0.0]);
    }
}
