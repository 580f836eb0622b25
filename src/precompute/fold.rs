//! The projection folded into the light interpolation, for unaligned
//! models: coefficients straight from a pixel's light samples.
//!
//! A pixel's map is v = W s per colour plane (W: cells × lights, the
//! interpolation of [`CellSampling`]) and its coefficients κ = Φ(v − μ).
//! Where W is applied to the linear samples, Φ(Ws − μ) = (ΦW)s − Φμ: one
//! P × (planes·L) matrix a basis projects the 147 samples of a 49-light
//! dome's pixel instead of the 1,047 values of its map, and no map is made
//! (the map and its projection were some 94 k multiply-adds a pixel of a
//! 49-light dome with 16 clustering features and P = 25; folded, 6 k).
//!
//! Interpolation in encoded values, v = decode(W encode(s)), is not linear
//! in s, so no matrix gives κ exactly. [`fit`] fits one per basis on
//! sample pixels: the least-squares fit of their exact coefficients from
//! their linear samples, ridge-regularised towards ΦW (a basis seeing few
//! pixels keeps the linear interpolation's fold). The samples are taken
//! linear, not encoded: the sRGB curve is close to a power law, so
//! decode(W encode(αs)) ≈ α·decode(W encode(s)), and a matrix on s keeps
//! that scaling (pixels of one basis differ most by their brightness);
//! a matrix on the encoded values cannot. Whether such a fit is good
//! enough is the caller's check (on other pixels than it was fitted on):
//! measured on RTI domes, folding every pixel this way cost 0.2–0.3 dB at
//! held-out lights, so compress folds only the pixels [`roughness`] ranks
//! smoothest, as many as the check allows, and projects the others' maps.

use crate::input::dataset::Band;
use crate::model::InterpolationSpace;
use crate::precompute::interpolate::CellSampling;
use crate::precompute::project_rows::{PackedComponents, project_rows};
use nalgebra::DMatrix;
use rayon::prelude::*;

/// A projection of light samples: κ = A s − Φμ for each vector s of
/// [`append_sample_vectors`].
#[derive(Debug, Clone)]
pub struct Folded {
    packed: PackedComponents,
    /// Φμ of the basis (the exact map projection's mean term).
    projected_mean: Vec<f32>,
}

impl Folded {
    /// From A (P × D_in, row-major, f64) and Φμ.
    pub fn new(a: &[f64], p: usize, projected_mean: &[f64]) -> Self {
        let a: Vec<f32> = a.iter().map(|&v| v as f32).collect();
        Folded {
            packed: PackedComponents::new(&a, p),
            projected_mean: projected_mean.iter().map(|&v| v as f32).collect(),
        }
    }

    /// The fold ΦW of an unaligned projector's components `matrix`
    /// (P × planes·N) with the interpolation `w` (N × L), and Φμ of its
    /// `mean`: exact where the interpolation is linear.
    pub fn linear(matrix: &[f32], mean: &[f32], w: &DMatrix<f64>, planes: usize) -> Self {
        let p = matrix.len() / mean.len().max(1);
        Self::new(
            &fold_matrix(matrix, p, planes, w),
            p,
            &projected_mean_f64(matrix, mean),
        )
    }

    /// The number of coefficients a vector, P.
    pub fn components(&self) -> usize {
        self.packed.components()
    }

    /// The length of a sample vector (planes·L).
    pub fn dim(&self) -> usize {
        self.packed.dim()
    }

    /// κ of the listed vectors of `x` (vector r at `x[r·D ..]`) into `out`
    /// (`rows.len()` × P).
    pub fn project(&self, x: &[f32], rows: &[u32], out: &mut [f32]) {
        project_rows(&self.packed, x, rows, out);
        for k in out.chunks_exact_mut(self.projected_mean.len().max(1)) {
            k.iter_mut()
                .zip(&self.projected_mean)
                .for_each(|(k, &m)| *k -= m);
        }
    }
}

/// Whether the sampling's cells are linear in the samples: interpolation of
/// linear values, or each cell one light's sample (lights on the cell
/// centres: decoding the encoded sample gives it back).
pub fn is_linear(sampling: &CellSampling) -> bool {
    sampling.space == InterpolationSpace::Linear
        || sampling
            .rows
            .iter()
            .all(|r| matches!(r.as_slice(), [(_, w)] if *w == 1.0))
}

/// The interpolation as a dense N × L matrix.
pub fn interpolation_matrix(sampling: &CellSampling) -> DMatrix<f64> {
    let mut w = DMatrix::<f64>::zeros(sampling.cells(), sampling.lights);
    for (i, row) in sampling.rows.iter().enumerate() {
        for &(l, wt) in row {
            w[(i, l as usize)] += wt as f64;
        }
    }
    w
}

/// ΦW, P × planes·L (row-major): plane c of each component times W.
fn fold_matrix(matrix: &[f32], p: usize, planes: usize, w: &DMatrix<f64>) -> Vec<f64> {
    let (n, lights) = (w.nrows(), w.ncols());
    let phi = DMatrix::<f64>::from_fn(p * planes, n, |r, i| {
        let (k, c) = (r / planes, r % planes);
        matrix[k * planes * n + c * n + i] as f64
    });
    // Row (k, c) of Φ times W: the L values of component k's plane c.
    let a = phi * w;
    let mut out = vec![0.0f64; p * planes * lights];
    for r in 0..p * planes {
        for l in 0..lights {
            out[r * lights + l] = a[(r, l)];
        }
    }
    out
}

/// Φμ in f32 (summed in f64).
pub fn projected_mean(matrix: &[f32], mean: &[f32]) -> Vec<f32> {
    projected_mean_f64(matrix, mean)
        .into_iter()
        .map(|v| v as f32)
        .collect()
}

/// Φμ in f64.
fn projected_mean_f64(matrix: &[f32], mean: &[f32]) -> Vec<f64> {
    matrix
        .chunks_exact(mean.len().max(1))
        .map(|row| {
            row.iter()
                .zip(mean)
                .map(|(&a, &m)| a as f64 * m as f64)
                .sum()
        })
        .collect()
}

/// Appends the sample vectors of pixels `p0 .. p0 + cnt` of `band` to
/// `out`: `out[at + (3j + c)·L + l]` is light l's value of plane c of pixel
/// j (a joint colour vector is a pixel's three planes one after another,
/// the same bytes), decoded to linear when the band holds `encoded` values.
pub fn append_sample_vectors(
    band: &Band,
    p0: usize,
    cnt: usize,
    encoded: bool,
    out: &mut Vec<f32>,
) {
    let lights = band.images.len();
    let at = out.len();
    let m = 3 * cnt;
    out.resize(at + m * lights, 0.0);
    let dst = &mut out[at..];
    // Eight rows (pixel planes) at a time: each image gives a contiguous
    // run of eight values, and the eight rows being written stay in L1
    // while every light passes (one light at a time, a row a value, wrote
    // each value to another cache line: at 349 lights that took twice as
    // long as projecting them).
    const W: usize = 8;
    let whole = m / W * W;
    for r0 in (0..whole).step_by(W) {
        let d = &mut dst[r0 * lights..(r0 + W) * lights];
        for (l, img) in band.images.iter().enumerate() {
            let at = p0 * 3 + r0;
            let src: &[f32; W] = img[at..at + W].try_into().expect("eight values");
            for (q, &v) in src.iter().enumerate() {
                d[q * lights + l] = v;
            }
        }
    }
    for r in whole..m {
        for (l, img) in band.images.iter().enumerate() {
            dst[r * lights + l] = img[p0 * 3 + r];
        }
    }
    if encoded {
        crate::color::decode_extended_in_place(dst);
    }
}

/// [`append_sample_vectors`] of the chunk pixels `p0 + j` for `j` in
/// `pixels` only (in that order), not decoded: the folded pixels of a chunk
/// without first gathering and then dropping the others'.
pub fn append_picked_sample_vectors(band: &Band, p0: usize, pixels: &[usize], out: &mut Vec<f32>) {
    let lights = band.images.len();
    let at = out.len();
    out.resize(at + 3 * pixels.len() * lights, 0.0);
    for (dst, &j) in out[at..].chunks_exact_mut(3 * lights).zip(pixels) {
        let (r, gb) = dst.split_at_mut(lights);
        let (g, b) = gb.split_at_mut(lights);
        let at = 3 * (p0 + j);
        for (l, img) in band.images.iter().enumerate() {
            let s: &[f32; 3] = img[at..at + 3].try_into().expect("three planes");
            (r[l], g[l], b[l]) = (s[0], s[1], s[2]);
        }
    }
}

/// [`roughness`] of pixels `p0 .. p0 + out.len()` of `band` (its values as
/// they are, encoded), the same bits as of each pixel's sample vector, read
/// where the band holds them: a block of pixels' planes at a time, each
/// pair's differences one pass over the block (pixel by pixel over its
/// gathered vector, the pairs' scattered reads made 5 % of a JPEG dome's
/// compress).
pub fn roughness_of_band(band: &Band, p0: usize, pairs: &[(u32, u32)], out: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx512f") {
        // SAFETY: the CPU has AVX-512F.
        unsafe { roughness_of_band_avx512(band, p0, pairs, out) };
        return;
    }
    roughness_of_band_in(band, p0, pairs, out);
}

/// [`roughness_of_band`] compiled for AVX-512: its loops are element-wise
/// (no sum across lanes, no fused multiply-add: Rust does not contract
/// `d * d + s`), so sixteen lanes give the bits four do (it was 3.5 % of
/// the 4000×3000 dome's compress at SSE2's width).
///
/// # Safety
/// The CPU has AVX-512F.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn roughness_of_band_avx512(band: &Band, p0: usize, pairs: &[(u32, u32)], out: &mut [f32]) {
    roughness_of_band_in(band, p0, pairs, out);
}

/// [`roughness_of_band`]'s loops, inlined into each path.
#[inline(always)]
fn roughness_of_band_in(band: &Band, p0: usize, pairs: &[(u32, u32)], out: &mut [f32]) {
    const BLOCK: usize = 64;
    let lights = band.images.len();
    let cnt = out.len();
    // planes[(l·3 + c)·BLOCK + k]: plane c of pixel k of the block, light l.
    let mut planes = vec![0.0f32; lights * 3 * BLOCK];
    let (mut spread, mut sum, mut plane_sum) = ([0.0f32; BLOCK], [0.0f32; BLOCK], [0.0f32; BLOCK]);
    for (b0, out) in (0..cnt).step_by(BLOCK).zip(out.chunks_mut(BLOCK)) {
        let q = out.len();
        for (l, img) in band.images.iter().enumerate() {
            let src = &img[3 * (p0 + b0)..3 * (p0 + b0 + q)];
            let dst = &mut planes[l * 3 * BLOCK..(l + 1) * 3 * BLOCK];
            for (k, v) in src.chunks_exact(3).enumerate() {
                dst[k] = v[0];
                dst[BLOCK + k] = v[1];
                dst[2 * BLOCK + k] = v[2];
            }
        }
        let plane = |l: usize, c: usize| &planes[(l * 3 + c) * BLOCK..(l * 3 + c) * BLOCK + q];
        spread[..q].fill(0.0);
        sum[..q].fill(0.0);
        // As `roughness` sums: one running spread over the planes and their
        // pairs in order, and each plane's sum over the lights in order.
        for c in 0..3 {
            for &(a, b) in pairs {
                let (pa, pb) = (plane(a as usize, c), plane(b as usize, c));
                for ((s, &x), &y) in spread[..q].iter_mut().zip(pa).zip(pb) {
                    let d = x - y;
                    *s += d * d;
                }
            }
            plane_sum[..q].fill(-0.0);
            for l in 0..lights {
                for (s, &x) in plane_sum[..q].iter_mut().zip(plane(l, c)) {
                    *s += x;
                }
            }
            for (s, &x) in sum[..q].iter_mut().zip(&plane_sum[..q]) {
                *s += x;
            }
        }
        let values = (3 * lights).max(1) as f32;
        for ((o, &s), &t) in out.iter_mut().zip(&spread).zip(&sum) {
            *o = s * (t / values).max(1e-3).powf(0.4);
        }
    }
}

/// Each light's nearest few other lights (by angle), as pairs (a < b)
/// without repeats: the neighbours [`roughness`] compares.
pub fn light_pairs(directions: &[[f64; 3]]) -> Vec<(u32, u32)> {
    const NEIGHBOURS: usize = 3;
    let mut pairs = Vec::new();
    for (a, &da) in directions.iter().enumerate() {
        let mut by: Vec<(f64, usize)> = directions
            .iter()
            .enumerate()
            .filter(|&(b, _)| b != a)
            .map(|(b, &db)| (crate::model::grid::angle_between(da, db), b))
            .collect();
        by.sort_by(|x, y| x.0.total_cmp(&y.0).then(x.1.cmp(&y.1)));
        for &(_, b) in by.iter().take(NEIGHBOURS) {
            pairs.push((a.min(b) as u32, a.max(b) as u32));
        }
    }
    pairs.sort_unstable();
    pairs.dedup();
    pairs
}

/// How far a pixel's cells are from linear in its samples: its encoded
/// samples `e` (three planes of L, plane-major) differ between
/// neighbouring lights by Σ(e_a − e_b)², times the mean encoded value to
/// the power 0.4. Encoded interpolation departs from linear by about
/// ½·decode″(ē)·(the spread of e among the lights a cell mixes), and
/// decode″ of the sRGB power segment grows as ē^0.4: smooth pixels (no
/// shadow edge or highlight between lights) come out near zero, so a fold
/// fitted on all pixels serves them well. Only a ranking, for
/// [`crate::precompute::compress`] to choose which pixels to fold.
pub fn roughness(e: &[f32], pairs: &[(u32, u32)]) -> f32 {
    let lights = e.len() / 3;
    let (mut spread, mut sum) = (0.0f32, 0.0f32);
    for plane in e.chunks_exact(lights.max(1)) {
        for &(a, b) in pairs {
            let d = plane[a as usize] - plane[b as usize];
            spread += d * d;
        }
        sum += plane.iter().sum::<f32>();
    }
    let mean = (sum / e.len().max(1) as f32).max(1e-3);
    spread * mean.powf(0.4)
}

/// Fraction of the samples' mean square (the Gram matrix's trace over its
/// size) added to its diagonal in [`fit`]: the fit's ridge towards ΦW.
pub const FIT_RIDGE: f64 = 1e-4;

/// A basis to fit a folded projection for: its components and mean, and
/// A₀ = ΦW, the fold of the interpolation as if it were linear.
pub struct Target<'a> {
    /// P × D (row-major) components.
    pub matrix: &'a [f32],
    /// The mean (D values).
    pub mean: &'a [f32],
}

/// Folded projections fitted to sample vectors `samples` (planes·L values
/// each, one after another), their maps' exact projections Φv
/// (`projected`, P values each, uncentred) and their targets (`slot`,
/// one a vector), one projection a target: A = A₀ + (Y − A₀S)Sᵀ(SSᵀ + λI)⁻¹
/// over the target's vectors, with A₀ its linear fold (a target no vector
/// belongs to keeps it). The sums are of whole matrices in f64, one target
/// at a time: the same result for any thread count.
pub fn fit(
    targets: &[Target],
    w: &DMatrix<f64>,
    planes: usize,
    samples: &[f32],
    projected: &[f32],
    slot: &[u32],
    p: usize,
) -> Vec<Folded> {
    let din = planes * w.ncols();
    let count = slot.len();
    assert_eq!(samples.len(), count * din);
    assert_eq!(projected.len(), count * p);
    targets
        .par_iter()
        .enumerate()
        .map(|(t, target)| {
            let a0 = fold_matrix(target.matrix, p, planes, w);
            let pm = projected_mean_f64(target.matrix, target.mean);
            let mine: Vec<usize> = (0..count).filter(|&r| slot[r] == t as u32).collect();
            if mine.is_empty() {
                return Folded::new(&a0, p, &pm);
            }
            let s =
                DMatrix::<f64>::from_fn(mine.len(), din, |r, i| samples[mine[r] * din + i] as f64);
            let a0m = DMatrix::<f64>::from_row_slice(p, din, &a0);
            let y =
                DMatrix::<f64>::from_fn(mine.len(), p, |r, k| projected[mine[r] * p + k] as f64);
            // What A₀ leaves of Y, and the normal equations of the rest.
            let resid = y - &s * a0m.transpose();
            let mut g = s.transpose() * &s;
            let lambda = FIT_RIDGE * g.trace() / din as f64 + 1e-300;
            for i in 0..din {
                g[(i, i)] += lambda;
            }
            let rhs = s.transpose() * resid;
            let a = match g.cholesky() {
                Some(ch) => {
                    let x = ch.solve(&rhs);
                    a0m + x.transpose()
                }
                None => a0m,
            };
            let flat: Vec<f64> = (0..p)
                .flat_map(|k| (0..din).map(move |i| (k, i)))
                .map(|(k, i)| a[(k, i)])
                .collect();
            Folded::new(&flat, p, &pm)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::input::dome::dome_directions;
    use crate::model::Interpolation;
    use crate::model::grid::HemisphereGrid;

    #[test]
    fn roughness_of_the_band_is_that_of_each_pixels_samples() {
        let lights = dome_directions(30);
        let pairs = light_pairs(&lights);
        let mut seed = 5u64;
        let mut rnd = || {
            seed ^= seed << 13;
            seed ^= seed >> 7;
            seed ^= seed << 17;
            (seed % 10_000) as f32 / 10_000.0
        };
        // 150 pixels: two whole blocks and a part; some dark (the mean's floor).
        let width = 150;
        let band = Band {
            y0: 0,
            rows: 1,
            width,
            images: (0..lights.len())
                .map(|_| {
                    (0..3 * width)
                        .map(|i| rnd() * if i < 30 { 1e-4 } else { 1.0 })
                        .collect()
                })
                .collect(),
            negative_clamped: 0,
        };
        let (p0, cnt) = (7, 140);
        let mut x = Vec::new();
        append_sample_vectors(&band, p0, cnt, false, &mut x);
        let mut got = vec![0.0f32; cnt];
        roughness_of_band(&band, p0, &pairs, &mut got);
        let per_px = 3 * lights.len();
        for (j, &g) in got.iter().enumerate() {
            let want = roughness(&x[j * per_px..(j + 1) * per_px], &pairs);
            assert_eq!(g.to_bits(), want.to_bits(), "pixel {j}: {g} vs {want}");
        }
        // The path of every CPU where the AVX-512 one was taken: the same bits.
        let mut narrow = vec![0.0f32; cnt];
        roughness_of_band_in(&band, p0, &pairs, &mut narrow);
        assert_eq!(
            narrow.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
            got.iter().map(|v| v.to_bits()).collect::<Vec<_>>()
        );
        // The picked pixels' vectors are those of the whole chunk.
        let picked = [0, 3, 4, 139];
        let mut y = Vec::new();
        append_picked_sample_vectors(&band, p0, &picked, &mut y);
        for (k, &j) in picked.iter().enumerate() {
            assert_eq!(
                y[k * per_px..(k + 1) * per_px],
                x[j * per_px..(j + 1) * per_px]
            );
        }
    }

    #[test]
    fn the_linear_fold_projects_samples_as_the_maps_are_projected() {
        let grid = HemisphereGrid::paper();
        let lights = dome_directions(30);
        let sampling = CellSampling::new(&grid, &lights, Interpolation::Rbf).unwrap();
        assert!(is_linear(&sampling));
        let n = sampling.cells();
        let w = interpolation_matrix(&sampling);
        let mut seed = 11u64;
        let mut rnd = || {
            seed ^= seed << 13;
            seed ^= seed >> 7;
            seed ^= seed << 17;
            (seed % 10_000) as f32 / 10_000.0
        };
        for planes in [1, 3] {
            let p = 5;
            let matrix: Vec<f32> = (0..p * planes * n).map(|_| rnd() - 0.5).collect();
            let mean: Vec<f32> = (0..planes * n).map(|_| rnd()).collect();
            let f = Folded::linear(&matrix, &mean, &w, planes);
            assert_eq!((f.components(), f.dim()), (p, planes * lights.len()));
            let band = Band {
                y0: 0,
                rows: 1,
                width: 4,
                images: (0..lights.len())
                    .map(|_| (0..12).map(|_| rnd()).collect())
                    .collect(),
                negative_clamped: 0,
            };
            let mut x = Vec::new();
            append_sample_vectors(&band, 0, 4, false, &mut x);
            let vectors = 12 / planes;
            let rows: Vec<u32> = (0..vectors as u32).collect();
            let mut got = vec![0.0f32; vectors * p];
            f.project(&x, &rows, &mut got);
            for v in 0..vectors {
                // The map of vector v: W times each plane's samples.
                let mut map = vec![0.0f64; planes * n];
                for c in 0..planes {
                    for i in 0..n {
                        map[c * n + i] = (0..lights.len())
                            .map(|l| w[(i, l)] * x[(v * planes + c) * lights.len() + l] as f64)
                            .sum();
                    }
                }
                for k in 0..p {
                    let want: f64 = (0..planes * n)
                        .map(|d| matrix[k * planes * n + d] as f64 * (map[d] - mean[d] as f64))
                        .sum();
                    let g = got[v * p + k] as f64;
                    assert!(
                        (g - want).abs() < 1e-4 * (1.0 + want.abs()),
                        "{g} vs {want}"
                    );
                }
            }
        }
    }
}
