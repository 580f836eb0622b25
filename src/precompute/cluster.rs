//! Deterministic k-means for clustered PCA (Sloan et al. 2003, "Clustered
//! principal components for precomputed radiance transfer").
//!
//! Points are f32 feature vectors (a pixel's first few global PCA
//! coefficients). Seeding is k-means++ driven by a fixed xorshift seed;
//! Lloyd iterations follow until no assignment changes or
//! [`MAX_ITERATIONS`] steps; a cluster left empty is re-seeded with the
//! point farthest from its centre. Assignment runs in parallel, one point at
//! a time (ties go to the lowest centre index), skipping by Hamerly's bounds
//! the points whose centre cannot have changed (the same labels as a full
//! search), and every sum is made in point order, so the result does not
//! depend on the thread count.

use crate::{Error, Result};
use rayon::prelude::*;

/// Lloyd iterations at most.
pub const MAX_ITERATIONS: usize = 50;

/// The seed of the k-means++ choices.
pub const SEED: u64 = 0x2545_f491_4f6c_dd1d;

/// k-means++ seedings tried; the clustering with the least sum of squared
/// distances is kept.
pub const RESTARTS: usize = 4;

/// The result of [`kmeans`].
#[derive(Debug, Clone, PartialEq)]
pub struct KMeans {
    /// Feature length.
    pub dim: usize,
    /// `k × dim` centres, row-major.
    pub centres: Vec<f32>,
    /// Lloyd iterations run.
    pub iterations: usize,
    /// The sum of the points' squared distances to their nearest centre.
    pub inertia: f64,
}

impl KMeans {
    /// Number of centres.
    pub fn k(&self) -> usize {
        self.centres.len() / self.dim.max(1)
    }

    /// The nearest centre of every point (`points`: `count × dim`).
    pub fn assign(&self, points: &[f32]) -> Vec<u16> {
        assign(points, self.dim, &self.centres)
    }
}

/// A xorshift64 generator: uniform numbers in [0, 1).
struct XorShift(u64);

impl XorShift {
    fn next(&mut self) -> f64 {
        let mut s = self.0;
        s ^= s << 13;
        s ^= s >> 7;
        s ^= s << 17;
        self.0 = s;
        (s >> 11) as f64 / (1u64 << 53) as f64
    }
}

#[inline]
fn dist2(a: &[f32], b: &[f32]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(&x, &y)| {
            let d = x as f64 - y as f64;
            d * d
        })
        .sum()
}

/// Centres laid out for [`Centres::nearest`]: blocks of [`LANES`] centres,
/// each block feature-major (`[block][feature][lane]`, f64), so that one
/// point's distances to a block's centres are computed side by side in SIMD
/// lanes. Each lane does the scalar definition's operations in its order
/// (difference, square, sum over features in order), so the distances, and
/// the choices, are bit for bit those of [`dist2`] one centre at a time.
struct Centres {
    dim: usize,
    k: usize,
    blocks: Vec<[f64; LANES]>,
}

/// Centres a block of [`Centres`] holds (8 f64: one AVX-512 register).
const LANES: usize = 8;

impl Centres {
    fn new(centres: &[f32], dim: usize) -> Self {
        let k = centres.len() / dim;
        let nblocks = k.div_ceil(LANES);
        // Padding lanes are infinitely far: never chosen.
        let mut blocks = vec![[f64::INFINITY; LANES]; nblocks * dim];
        for (c, centre) in centres.chunks_exact(dim).enumerate() {
            for (d, &v) in centre.iter().enumerate() {
                blocks[(c / LANES) * dim + d][c % LANES] = v as f64;
            }
        }
        Centres { dim, k, blocks }
    }

    /// The nearest centre of `point` and its squared distance (ties: the
    /// lowest index).
    #[inline(always)]
    fn nearest(&self, point: &[f32]) -> (u16, f64) {
        let mut best = (0u16, f64::INFINITY);
        for (b, block) in self.blocks.chunks_exact(self.dim).enumerate() {
            let acc = block_distances(block, point);
            for (l, &d) in acc.iter().enumerate().take(self.k - b * LANES) {
                if d < best.1 {
                    best = ((b * LANES + l) as u16, d);
                }
            }
        }
        best
    }

    /// The nearest centre of `point`, its squared distance (both as
    /// [`Centres::nearest`] gives them) and the squared distance of the
    /// second nearest (∞ with one centre).
    #[inline(always)]
    fn nearest_two(&self, point: &[f32]) -> (u16, f64, f64) {
        let (mut best, mut second) = ((0u16, f64::INFINITY), f64::INFINITY);
        for (b, block) in self.blocks.chunks_exact(self.dim).enumerate() {
            let acc = block_distances(block, point);
            for (l, &d) in acc.iter().enumerate().take(self.k - b * LANES) {
                if d < best.1 {
                    second = best.1;
                    best = ((b * LANES + l) as u16, d);
                } else if d < second {
                    second = d;
                }
            }
        }
        (best.0, best.1, second)
    }

    /// One Lloyd assignment of a run of points with Hamerly's bounds (see
    /// [`Bounds`]): each point's label, and its bounds, brought up to date
    /// for these centres. Returns whether a label changed.
    fn assign_bounded(&self, b: BoundsChunk) -> bool {
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU has AVX2 (the sums stay those of the plain
            // path, as in `nearest_all`).
            return unsafe { self.assign_bounded_avx2(b) };
        }
        self.assign_bounded_each(b)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn assign_bounded_avx2(&self, b: BoundsChunk) -> bool {
        self.assign_bounded_each(b)
    }

    #[inline(always)]
    fn assign_bounded_each(&self, b: BoundsChunk) -> bool {
        let (centres, half) = (b.centres, b.half);
        let mut changed = false;
        for (j, x) in b.points.chunks_exact(self.dim).enumerate() {
            let own = b.labels[j];
            if own != u16::MAX {
                let a = own as usize;
                let z = b.lower[j].max(half[a]) * (1.0 - BOUND_SLACK);
                if b.upper[j] < z {
                    continue;
                }
                let d = dist2(x, &centres[a * self.dim..(a + 1) * self.dim]);
                b.upper[j] = d.sqrt() * (1.0 + BOUND_SLACK);
                if b.upper[j] < z {
                    continue;
                }
            }
            let (best, d1, d2) = self.nearest_two(x);
            changed |= best != own;
            b.labels[j] = best;
            b.upper[j] = d1.sqrt() * (1.0 + BOUND_SLACK);
            b.lower[j] = d2.sqrt() * (1.0 - BOUND_SLACK);
        }
        changed
    }

    /// [`Centres::nearest`] of every point of `points` into `out`.
    fn nearest_all(&self, points: &[f32], out: &mut [(u16, f64)]) {
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU has AVX2. (Rust never fuses a multiply and an
            // add on its own, so the sums are those of the plain path.)
            return unsafe { self.nearest_all_avx2(points, out) };
        }
        self.nearest_each(points, out);
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn nearest_all_avx2(&self, points: &[f32], out: &mut [(u16, f64)]) {
        self.nearest_each(points, out);
    }

    #[inline(always)]
    fn nearest_each(&self, points: &[f32], out: &mut [(u16, f64)]) {
        for (o, p) in out.iter_mut().zip(points.chunks_exact(self.dim)) {
            *o = self.nearest(p);
        }
    }

    /// The nearest centre of every point, in parallel.
    fn nearest_par(&self, points: &[f32]) -> Vec<(u16, f64)> {
        let mut out = vec![(0u16, 0.0f64); points.len() / self.dim];
        out.par_chunks_mut(256)
            .zip(points.par_chunks(256 * self.dim))
            .for_each(|(o, p)| self.nearest_all(p, o));
        out
    }
}

/// The squared distances of `point` to a block's [`LANES`] centres
/// (`block`: feature-major, one row of lanes a feature), side by side.
#[inline(always)]
fn block_distances(block: &[[f64; LANES]], point: &[f32]) -> [f64; LANES] {
    let mut acc = [0.0f64; LANES];
    for (row, &x) in block.iter().zip(point) {
        let x = x as f64;
        for (a, &c) in acc.iter_mut().zip(row) {
            let t = x - c;
            *a += t * t;
        }
    }
    acc
}

/// Relative slack of Hamerly's bounds: each is moved outward by this much
/// whenever it is set, so that rounding (the distances' relative error is
/// some 10⁻¹⁵) never lets a bound cut off a centre the full search would
/// choose. A point is skipped only when its own centre is nearer than every
/// other by the slack: the full search would choose it too, ties included.
const BOUND_SLACK: f64 = 1e-9;

/// Hamerly's bounds (2010, "Making k-means even faster"), per point: its
/// label, an upper bound on its distance to its centre and a lower bound on
/// its distance to every other. A point whose upper bound is below its
/// lower bound, or below half the distance from its centre to the nearest
/// other centre, keeps its centre without a search; after the first iterations
/// that is most points, so Lloyd's steps cost a fraction of a full
/// assignment, with the same labels.
struct Bounds {
    labels: Vec<u16>,
    upper: Vec<f64>,
    lower: Vec<f64>,
}

/// A run of points with their part of [`Bounds`], and the centres they are
/// assigned to (row-major f32, as laid out in the [`Centres`] at work) with
/// half of each one's distance to the nearest other.
struct BoundsChunk<'a> {
    points: &'a [f32],
    labels: &'a mut [u16],
    upper: &'a mut [f64],
    lower: &'a mut [f64],
    centres: &'a [f32],
    half: &'a [f64],
}

impl Bounds {
    fn new(count: usize) -> Self {
        Bounds {
            labels: vec![u16::MAX; count],
            upper: vec![f64::INFINITY; count],
            lower: vec![0.0; count],
        }
    }

    /// One Lloyd assignment of every point to `centres`, in parallel.
    /// Returns whether a label changed.
    fn assign(&mut self, points: &[f32], centres: &[f32], dim: usize) -> bool {
        let layout = Centres::new(centres, dim);
        let k = layout.k;
        let centre = |c: usize| &centres[c * dim..(c + 1) * dim];
        let half: Vec<f64> = (0..k)
            .map(|a| {
                let nearest = (0..k)
                    .filter(|&b| b != a)
                    .map(|b| dist2(centre(a), centre(b)))
                    .fold(f64::INFINITY, f64::min);
                nearest.sqrt() / 2.0
            })
            .collect();
        const RUN: usize = 256;
        self.labels
            .par_chunks_mut(RUN)
            .zip(self.upper.par_chunks_mut(RUN))
            .zip(self.lower.par_chunks_mut(RUN))
            .zip(points.par_chunks(RUN * dim))
            .map(|(((labels, upper), lower), p)| {
                layout.assign_bounded(BoundsChunk {
                    points: p,
                    labels,
                    upper,
                    lower,
                    centres,
                    half: &half,
                })
            })
            .reduce(|| false, |a, b| a | b)
    }

    /// The bounds after the centres moved from `old` to `new`.
    fn moved(&mut self, old: &[f32], new: &[f32], dim: usize) {
        let shift: Vec<f64> = old
            .chunks_exact(dim)
            .zip(new.chunks_exact(dim))
            .map(|(a, b)| dist2(a, b).sqrt() * (1.0 + BOUND_SLACK))
            .collect();
        // The largest shift, and the largest of the others (for the points
        // of the centre that moved most).
        let (mut first, mut second) = ((usize::MAX, 0.0f64), 0.0f64);
        for (c, &d) in shift.iter().enumerate() {
            if d > first.1 {
                second = first.1;
                first = (c, d);
            } else if d > second {
                second = d;
            }
        }
        self.labels
            .par_iter()
            .zip(self.upper.par_iter_mut())
            .zip(self.lower.par_iter_mut())
            .with_min_len(4096)
            .for_each(|((&l, u), lo)| {
                if l == u16::MAX {
                    return;
                }
                let l = l as usize;
                *u = (*u + shift[l]) * (1.0 + BOUND_SLACK);
                let others = if l == first.0 { second } else { first.1 };
                *lo = (*lo - others) * (1.0 - BOUND_SLACK);
            });
    }
}

/// The nearest centre of every point (ties: the lowest index).
pub fn assign(points: &[f32], dim: usize, centres: &[f32]) -> Vec<u16> {
    let centres = Centres::new(centres, dim);
    centres
        .nearest_par(points)
        .into_iter()
        .map(|(c, _)| c)
        .collect()
}

/// At most `max` indices of `0..count`, evenly spread (all when
/// `count ≤ max`): a deterministic subsample.
pub fn subsample(count: usize, max: usize) -> Vec<usize> {
    if count <= max {
        return (0..count).collect();
    }
    (0..max)
        .map(|i| (i as u128 * count as u128 / max as u128) as usize)
        .collect()
}

/// k-means of the `points` (`count × dim`, row-major) into `k` clusters.
pub fn kmeans(points: &[f32], dim: usize, k: usize) -> Result<KMeans> {
    if dim == 0 || !points.len().is_multiple_of(dim) {
        return Err(Error::Invalid(format!(
            "k-means: {} values are not whole points of {dim}",
            points.len()
        )));
    }
    let count = points.len() / dim;
    if k == 0 || k > u16::MAX as usize {
        return Err(Error::parameter(
            "clusters",
            k,
            format!("use 1 to {}", u16::MAX),
        ));
    }
    if k > count {
        return Err(Error::parameter(
            "clusters",
            k,
            format!("only {count} pixels to cluster"),
        ));
    }
    if let Some(i) = points.iter().position(|v| !v.is_finite()) {
        return Err(Error::Invalid(format!(
            "k-means: feature value {i} is not finite"
        )));
    }
    // Lloyd's iterations end in a local optimum that depends on the seeding
    // (measured on a 2000×1500 dome: clusterings of two samples of the same
    // image 0.6 % of the energy and up to 2 dB apart at a light): the best
    // of several seedings, by the sum of squared distances.
    let mut best: Option<KMeans> = None;
    for run in 0..RESTARTS {
        let km = seeded(points, dim, k, run_seed(run));
        if best.as_ref().is_none_or(|b| km.inertia < b.inertia) {
            best = Some(km);
        }
    }
    Ok(best.expect("at least one run"))
}

/// The seed of run `run` of [`kmeans`] (nonzero, as xorshift needs).
fn run_seed(run: usize) -> u64 {
    SEED.wrapping_add(run as u64)
        .wrapping_mul(0x9E37_79B9_7F4A_7C15)
        | 1
}

/// One k-means++ seeding (from `seed`) and its Lloyd iterations.
fn seeded(points: &[f32], dim: usize, k: usize, seed: u64) -> KMeans {
    let count = points.len() / dim;
    let point = |i: usize| &points[i * dim..(i + 1) * dim];
    // k-means++ seeding.
    let mut rng = XorShift(seed);
    let mut centres = Vec::with_capacity(k * dim);
    let first = ((rng.next() * count as f64) as usize).min(count - 1);
    centres.extend_from_slice(point(first));
    let mut d2: Vec<f64> = points
        .par_chunks_exact(dim)
        .with_min_len(256)
        .map(|p| dist2(p, point(first)))
        .collect();
    for _ in 1..k {
        let total: f64 = d2.iter().sum();
        let chosen = if total > 0.0 {
            let target = rng.next() * total;
            let mut acc = 0.0;
            let mut pick = count - 1;
            for (i, &d) in d2.iter().enumerate() {
                acc += d;
                if acc > target && d > 0.0 {
                    pick = i;
                    break;
                }
            }
            pick
        } else {
            // Every point sits on a centre: any point will do.
            ((rng.next() * count as f64) as usize).min(count - 1)
        };
        let c = point(chosen).to_vec();
        d2.par_iter_mut()
            .zip(points.par_chunks_exact(dim))
            .with_min_len(256)
            .for_each(|(d, p)| *d = d.min(dist2(p, &c)));
        centres.extend_from_slice(&c);
    }
    let (centres, iterations) = lloyd(points, dim, k, centres);
    // Summed in point order: the same choice of run whatever the threads.
    let inertia = Centres::new(&centres, dim)
        .nearest_par(points)
        .iter()
        .map(|&(_, d)| d)
        .sum();
    KMeans {
        dim,
        centres,
        iterations,
        inertia,
    }
}

/// Lloyd's iterations from `centres` until no label changes (or
/// [`MAX_ITERATIONS`]): the centres and the iterations run. Assignment by
/// Hamerly's bounds ([`Bounds`]): the labels of a full search each step.
fn lloyd(points: &[f32], dim: usize, k: usize, mut centres: Vec<f32>) -> (Vec<f32>, usize) {
    let count = points.len() / dim;
    let point = |i: usize| &points[i * dim..(i + 1) * dim];
    let mut bounds = Bounds::new(count);
    let mut iterations = 0;
    for step in 0..MAX_ITERATIONS {
        let changed = bounds.assign(points, &centres, dim);
        iterations = step + 1;
        if !changed && step > 0 {
            break;
        }
        let labels = &bounds.labels;
        // New centres: the means of their points, summed in point order.
        let mut sums = vec![0.0f64; k * dim];
        let mut sizes = vec![0usize; k];
        for (i, &l) in labels.iter().enumerate() {
            let l = l as usize;
            sizes[l] += 1;
            for (s, &v) in sums[l * dim..(l + 1) * dim].iter_mut().zip(point(i)) {
                *s += v as f64;
            }
        }
        // Empty clusters take the points farthest from their centres.
        let mut far: Vec<usize> = Vec::new();
        if sizes.contains(&0) {
            let assigned = Centres::new(&centres, dim).nearest_par(points);
            far = (0..count).collect();
            far.sort_by(|&a, &b| assigned[b].1.total_cmp(&assigned[a].1).then(a.cmp(&b)));
        }
        let old = centres.clone();
        let mut next_far = 0;
        for c in 0..k {
            let centre = &mut centres[c * dim..(c + 1) * dim];
            if sizes[c] > 0 {
                let n = sizes[c] as f64;
                for (x, &s) in centre.iter_mut().zip(&sums[c * dim..(c + 1) * dim]) {
                    *x = (s / n) as f32;
                }
            } else if next_far < far.len() {
                centre.copy_from_slice(point(far[next_far]));
                next_far += 1;
            }
        }
        bounds.moved(&old, &centres, dim);
    }
    (centres, iterations)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Lloyd's iterations with a full search of every point each step: the
    /// definition [`lloyd`] must match.
    fn lloyd_full(
        points: &[f32],
        dim: usize,
        k: usize,
        mut centres: Vec<f32>,
    ) -> (Vec<f32>, usize) {
        let count = points.len() / dim;
        let point = |i: usize| &points[i * dim..(i + 1) * dim];
        let mut labels = vec![u16::MAX; count];
        let mut iterations = 0;
        for step in 0..MAX_ITERATIONS {
            let assigned: Vec<(u16, f64)> = (0..count)
                .map(|i| nearest(point(i), &centres, dim))
                .collect();
            let changed = assigned.iter().zip(&labels).any(|((a, _), &b)| *a != b);
            labels = assigned.iter().map(|&(a, _)| a).collect();
            iterations = step + 1;
            if !changed && step > 0 {
                break;
            }
            let mut sums = vec![0.0f64; k * dim];
            let mut sizes = vec![0usize; k];
            for (i, &l) in labels.iter().enumerate() {
                sizes[l as usize] += 1;
                for (s, &v) in sums[l as usize * dim..(l as usize + 1) * dim]
                    .iter_mut()
                    .zip(point(i))
                {
                    *s += v as f64;
                }
            }
            let mut far: Vec<usize> = (0..count).collect();
            far.sort_by(|&a, &b| assigned[b].1.total_cmp(&assigned[a].1).then(a.cmp(&b)));
            let mut next_far = 0;
            for c in 0..k {
                let centre = &mut centres[c * dim..(c + 1) * dim];
                if sizes[c] > 0 {
                    for (x, &s) in centre.iter_mut().zip(&sums[c * dim..(c + 1) * dim]) {
                        *x = (s / sizes[c] as f64) as f32;
                    }
                } else {
                    centre.copy_from_slice(point(far[next_far]));
                    next_far += 1;
                }
            }
        }
        (centres, iterations)
    }

    #[test]
    fn bounded_lloyd_steps_are_the_full_search_steps() {
        let mut rng = XorShift(0x1234_5678_9abc_def1);
        // Blobs with noise; every point given twice (exact ties between
        // centres seeded on duplicates); one value in a few decimals (ties
        // of distance); more clusters than distinct blobs (empty ones).
        for (count, dim, k, blobs) in [
            (5000, 16, 16, 6),
            (3000, 4, 24, 3),
            (800, 1, 8, 8),
            (600, 3, 40, 2),
        ] {
            let centres_true: Vec<f32> = (0..blobs * dim)
                .map(|_| (rng.next() * 10.0) as f32)
                .collect();
            let mut points = Vec::with_capacity(count * dim);
            for i in 0..count / 2 {
                let b = i % blobs;
                let p: Vec<f32> = (0..dim)
                    .map(|d| {
                        let v = centres_true[b * dim + d] + (rng.next() - 0.5) as f32;
                        if d == 0 { (v * 4.0).round() / 4.0 } else { v }
                    })
                    .collect();
                points.extend_from_slice(&p);
                points.extend_from_slice(&p);
            }
            for seed in 1..4u64 {
                let mut r = XorShift(seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1);
                let n = points.len() / dim;
                let start: Vec<f32> = (0..k)
                    .flat_map(|_| {
                        let i = ((r.next() * n as f64) as usize).min(n - 1);
                        points[i * dim..(i + 1) * dim].to_vec()
                    })
                    .collect();
                let full = lloyd_full(&points, dim, k, start.clone());
                let bounded = lloyd(&points, dim, k, start);
                assert_eq!(bounded.1, full.1, "iterations, {count}×{dim}, k {k}");
                assert_eq!(bounded.0, full.0, "centres, {count}×{dim}, k {k}");
            }
        }
    }

    /// The nearest of `centres` (`k × dim`) and its squared distance, one
    /// centre at a time: the definition.
    fn nearest(point: &[f32], centres: &[f32], dim: usize) -> (u16, f64) {
        let mut best = (0u16, f64::INFINITY);
        for (c, centre) in centres.chunks_exact(dim).enumerate() {
            let d = dist2(point, centre);
            if d < best.1 {
                best = (c as u16, d);
            }
        }
        best
    }

    #[test]
    fn centres_side_by_side_give_the_distances_of_the_definition() {
        // 13 centres (two blocks, the second part padding), 16 features,
        // points with repeats and ties (a point twice among the centres).
        let dim = 16;
        let mut rng = XorShift(11);
        let mut v = || (rng.next() as f32 - 0.5) * 3.0;
        let mut centres: Vec<f32> = (0..13 * dim).map(|_| v()).collect();
        let dup = centres[2 * dim..3 * dim].to_vec();
        centres[9 * dim..10 * dim].copy_from_slice(&dup);
        let mut points: Vec<f32> = (0..1000 * dim).map(|_| v()).collect();
        points[5 * dim..6 * dim].copy_from_slice(&dup);
        let blocked = Centres::new(&centres, dim).nearest_par(&points);
        for (i, p) in points.chunks_exact(dim).enumerate() {
            let (c, d) = nearest(p, &centres, dim);
            assert_eq!(blocked[i].0, c, "point {i}");
            assert_eq!(blocked[i].1.to_bits(), d.to_bits(), "point {i}");
        }
        assert_eq!(blocked[5], (2, 0.0), "ties go to the lowest index");
        assert_eq!(assign(&points, dim, &centres)[5], 2);
    }

    /// Points around `centres` with a small deterministic jitter.
    fn blobs(centres: &[[f32; 2]], per: usize) -> Vec<f32> {
        let mut rng = XorShift(7);
        let mut v = Vec::new();
        for i in 0..per {
            for c in centres {
                let _ = i;
                v.push(c[0] + (rng.next() as f32 - 0.5) * 0.2);
                v.push(c[1] + (rng.next() as f32 - 0.5) * 0.2);
            }
        }
        v
    }

    #[test]
    fn the_best_of_the_seedings_is_kept() {
        // Overlapping blobs, more clusters than blobs: seedings end in
        // different local optima.
        let pts = blobs(&[[0.0, 0.0], [0.3, 0.1], [1.0, 0.9], [0.2, 1.0]], 60);
        let km = kmeans(&pts, 2, 7).unwrap();
        let runs: Vec<f64> = (0..RESTARTS)
            .map(|run| seeded(&pts, 2, 7, run_seed(run)).inertia)
            .collect();
        let least = runs.iter().copied().fold(f64::INFINITY, f64::min);
        assert_eq!(km.inertia, least, "{runs:?}");
        let direct: f64 = pts
            .chunks_exact(2)
            .map(|p| nearest(p, &km.centres, 2).1)
            .sum();
        assert!(
            (direct - km.inertia).abs() <= 1e-9 * direct,
            "{direct} vs {}",
            km.inertia
        );
    }

    #[test]
    fn finds_separated_blobs() {
        let truth = [[0.0, 0.0], [5.0, 0.0], [0.0, 5.0], [5.0, 5.0]];
        let pts = blobs(&truth, 50);
        let km = kmeans(&pts, 2, 4).unwrap();
        assert_eq!(km.k(), 4);
        let labels = km.assign(&pts);
        // Points of one blob share a label, different blobs different ones.
        for b in 0..4 {
            let l = labels[b];
            for i in 0..50 {
                assert_eq!(labels[i * 4 + b], l, "blob {b} point {i}");
            }
        }
        let mut seen: Vec<u16> = labels[..4].to_vec();
        seen.sort();
        seen.dedup();
        assert_eq!(seen.len(), 4);
        for c in km.centres.chunks_exact(2) {
            assert!(
                truth
                    .iter()
                    .any(|t| (t[0] - c[0]).abs() < 0.1 && (t[1] - c[1]).abs() < 0.1),
                "{c:?}"
            );
        }
    }

    #[test]
    fn independent_of_the_thread_count() {
        let truth: Vec<[f32; 2]> = (0..9).map(|i| [i as f32, (i * i % 7) as f32]).collect();
        let pts = blobs(&truth, 300);
        let one = rayon::ThreadPoolBuilder::new()
            .num_threads(1)
            .build()
            .unwrap()
            .install(|| kmeans(&pts, 2, 6).unwrap());
        let many = rayon::ThreadPoolBuilder::new()
            .num_threads(5)
            .build()
            .unwrap()
            .install(|| kmeans(&pts, 2, 6).unwrap());
        assert_eq!(one, many);
        assert!(one.iterations <= MAX_ITERATIONS);
    }

    #[test]
    fn identical_points_and_bad_input() {
        // All points equal: k-means still ends, every point in one cluster.
        let pts = vec![1.5f32; 3 * 20];
        let km = kmeans(&pts, 3, 4).unwrap();
        assert!(km.assign(&pts).iter().all(|&l| l == 0));
        assert!(kmeans(&pts, 3, 21).is_err());
        assert!(kmeans(&pts, 3, 0).is_err());
        assert!(kmeans(&pts[..5], 3, 1).is_err());
        let mut nan = pts.clone();
        nan[4] = f32::NAN;
        assert!(kmeans(&nan, 3, 2).is_err());
        // One cluster: the centre is the mean.
        let km = kmeans(&[0.0, 2.0, 4.0], 1, 1).unwrap();
        assert_eq!(km.centres, vec![2.0]);
    }

    #[test]
    fn subsample_is_even_and_bounded() {
        assert_eq!(subsample(5, 10), vec![0, 1, 2, 3, 4]);
        let s = subsample(1000, 10);
        assert_eq!(s, (0..10).map(|i| i * 100).collect::<Vec<_>>());
    }
}
