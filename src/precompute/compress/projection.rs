//! Projectors and pass 2's projection of pixels onto them: unaligned,
//! aligned (each pixel's angle bin and its neighbours'), clustered, folded.

use super::*;

/// Unaligned projection of a chunk of pixels: κ = Φ(v − μ) for all their
/// maps as one matrix product, into `out` ([pixel][3][P], joint colour
/// [pixel][P]). `jt` is scratch for the joint colour vectors.
#[allow(clippy::too_many_arguments)]
pub(super) fn project_chunk(
    sampling: &CellSampling,
    band: &Band,
    pr: &Projector,
    color: ColorBasis,
    p0: usize,
    cnt: usize,
    mt: &mut Vec<f32>,
    jt: &mut Vec<f32>,
    out: &mut [f32],
) {
    chunk_maps(sampling, band, p0, cnt, mt);
    project_built(pr, color, cnt, mt, jt, out);
}

/// [`project_chunk`] of maps already built by [`chunk_maps`] into `mt`
/// (`cnt` pixels; their values are changed).
pub(super) fn project_built(
    pr: &Projector,
    color: ColorBasis,
    cnt: usize,
    mt: &mut Vec<f32>,
    jt: &mut Vec<f32>,
    out: &mut [f32],
) {
    // The vectors as the rows of a (dim × m) matrix: dim = N cells of one
    // plane, m = 3·cnt vectors; or dim = 3N, m = cnt for joint colour.
    let (v, m) = match color {
        ColorBasis::PerChannel => (&mut *mt, 3 * cnt),
        ColorBasis::Joint => {
            joint_columns(mt, cnt, jt);
            (&mut *jt, cnt)
        }
    };
    let dim = v.len() / m;
    let p = pr.matrix.len() / dim;
    for (row, &mu) in v.chunks_exact_mut(m).zip(&pr.mean) {
        row.iter_mut().for_each(|x| *x -= mu);
    }
    assert_eq!(out.len(), m * p);
    let n = dim;
    let mt = v;
    // SAFETY: A = vᵀ (m × dim: element (r, i) at v[i·m + r]), B = Φᵀ
    // (dim × p: element (i, k) at matrix[k·dim + i]), C = out (m × p,
    // row-major); the slices cover those extents and out aliases neither.
    unsafe {
        matrixmultiply::sgemm(
            m,
            n,
            p,
            1.0,
            mt.as_ptr(),
            1,
            m as isize,
            pr.matrix.as_ptr(),
            1,
            n as isize,
            0.0,
            out.as_mut_ptr(),
            p as isize,
            1,
        );
    }
}

/// The alignment bin of a pixel from its three maps.
#[inline]
pub(super) fn pixel_bin(
    grid: &HemisphereGrid,
    maps: &[f32],
    threshold: f32,
    bins: AngleBins,
    scratch: &mut [f32],
) -> usize {
    let n = grid.len();
    for (i, s) in scratch.iter_mut().enumerate() {
        *s = maps[i] + maps[n + i] + maps[2 * n + i];
    }
    bins.bin(align::major_axis_angle(grid, scratch, threshold))
}

/// Per angle bin, the least-squares projector: κ = P_b · (v − μ_b).
#[derive(Debug, Clone)]
pub struct Projector {
    /// P × D, row-major (D = N, or 3N for joint colour).
    pub matrix: Vec<f32>,
    /// μ rotated to the bin (zeros when uncentred).
    pub mean: Vec<f32>,
    /// The rotated components Bᵀ (P × D) when they are not `matrix`
    /// itself (aligned bins: `matrix` is then B's pseudo-inverse).
    pub rotated: Option<Vec<f32>>,
    /// `matrix` packed for projecting chosen vectors in place, and Φμ, made
    /// on first use by [`Projector::packed`] (most projectors never need it).
    packed: std::sync::OnceLock<(PackedComponents, Vec<f32>)>,
}

impl Projector {
    /// The components packed for [`project_rows`] (vectors projected where
    /// they lie), for unaligned projectors (whose `matrix` is the components
    /// themselves); `None` for aligned ones.
    pub fn packed(&self) -> Option<&PackedComponents> {
        self.packed_with_mean().map(|(packed, _)| packed)
    }

    /// [`Projector::packed`] and Φμ by it (P values), for κ = Φv − Φμ: the
    /// mean projected once, not for every group of vectors projected.
    pub fn packed_with_mean(&self) -> Option<(&PackedComponents, &[f32])> {
        if self.rotated.is_some() {
            return None;
        }
        let (packed, mean) = self.packed.get_or_init(|| {
            let p = self.matrix.len() / self.mean.len().max(1);
            let packed = PackedComponents::new(&self.matrix, p);
            let mut projected_mean = vec![0.0f32; p];
            project_rows(&packed, &self.mean, &[0], &mut projected_mean);
            (packed, projected_mean)
        });
        Some((packed, mean))
    }

    /// The reconstruction y = μ + Bκ this projector fits.
    pub fn reconstruction(&self) -> Reconstruction<'_> {
        Reconstruction {
            components: self.rotated.as_deref().unwrap_or(&self.matrix),
            pinv: &self.matrix,
            mean: &self.mean,
        }
    }
}

/// (BᵀB)⁻¹Bᵀ by a Cholesky factor of BᵀB: a rotated orthonormal basis
/// stays nearly orthonormal, so the normal equations are well conditioned
/// and this is an order of magnitude cheaper than an SVD (which made most of
/// the time of compressing small aligned datasets: a projector per angle
/// bin, per candidate and fold of the cross-validation). `None` when BᵀB is
/// far from that (a condition number past 10⁸, as when the rotation pushes
/// a component off the disc), for the SVD to handle.
pub(super) fn normal_pseudo_inverse(b: &DMatrix<f64>) -> Option<DMatrix<f64>> {
    let chol = (b.transpose() * b).cholesky()?;
    let d = chol.l_dirty().diagonal();
    let (lo, hi) = d.iter().fold((f64::INFINITY, 0.0f64), |(lo, hi), &v| {
        (lo.min(v), hi.max(v))
    });
    if !(lo > 0.0 && (hi / lo).powi(2) < 1e8) {
        return None;
    }
    Some(chol.solve(&b.transpose()))
}

/// Builds the projector for rotation `rot` of the basis: with B = Rot·Φᵀ,
/// P = (BᵀB)⁻¹Bᵀ, by a pseudo-inverse that tolerates rank loss. Vectors
/// of `planes` colour planes (1, or 3 for joint colour) rotate plane by plane.
pub fn projector(pca: &Pca, rot: Option<&rotation::Rotation>, planes: usize) -> Projector {
    let n = pca.components[0].len();
    let p = pca.components.len();
    let cells = n / planes;
    let rotate = |v: &[f64]| -> Vec<f64> {
        match rot {
            Some(r) => {
                let mut out = vec![0.0; n];
                for (src, dst) in v.chunks_exact(cells).zip(out.chunks_exact_mut(cells)) {
                    r.apply_f64(src, dst);
                }
                out
            }
            None => v.to_vec(),
        }
    };
    let mean = pca
        .mean
        .as_ref()
        .map(|m| rotate(m).iter().map(|&v| v as f32).collect())
        .unwrap_or_else(|| vec![0.0; n]);
    if rot.is_none() {
        let matrix = pca.components.iter().flatten().map(|&v| v as f32).collect();
        return Projector {
            matrix,
            mean,
            rotated: None,
            packed: Default::default(),
        };
    }
    let mut b = DMatrix::<f64>::zeros(n, p);
    for (k, comp) in pca.components.iter().enumerate() {
        for (i, v) in rotate(comp).into_iter().enumerate() {
            b[(i, k)] = v;
        }
    }
    let pinv = normal_pseudo_inverse(&b).unwrap_or_else(|| {
        let svd = b.clone().svd(true, true);
        let tol = svd.singular_values.max() * 1e-9;
        svd.pseudo_inverse(tol).expect("U and V were computed")
    });
    let matrix = (0..p)
        .flat_map(|k| (0..n).map(move |i| (k, i)))
        .map(|(k, i)| pinv[(k, i)] as f32)
        .collect();
    let rotated = (0..p)
        .flat_map(|k| (0..n).map(move |i| (k, i)))
        .map(|(k, i)| b[(i, k)] as f32)
        .collect();
    Projector {
        matrix,
        mean,
        rotated: Some(rotated),
        packed: Default::default(),
    }
}

/// What [`project_pixels`] projects with: the band's maps, the colour
/// basis, P, and the projectors (`uniform` when every pixel uses it, else
/// `pick(px, list)`: the candidate projectors of pixel `px`, its index in
/// the band, with their slots, the first its own).
pub(super) struct ProjectionJob<'a, 'p> {
    pub(super) sampling: &'a CellSampling,
    pub(super) band: &'a Band,
    pub(super) color: ColorBasis,
    pub(super) p: usize,
    pub(super) uniform: Option<&'p Projector>,
    pub(super) pick: &'a (dyn Fn(usize, &mut Candidates<'p>) + Sync),
    pub(super) kernel: crate::synthesis::kernel::Kernel,
    /// The band's dense weights, if any ([`DenseWeights::of`]).
    pub(super) dense: Option<&'a DenseWeights>,
    /// Folded projections: the pixels' sample vectors are projected
    /// instead of their maps.
    pub(super) folded: Option<&'a FoldedJob>,
    /// Whether the band holds encoded values (the folded projections take
    /// linear ones).
    pub(super) encoded: bool,
}

/// Pass 2's folded projections ([`crate::precompute::fold`]), one a
/// projector (the same slots), and the clustering features' when pass 2
/// assigns clusters.
pub(super) struct FoldedJob {
    pub(super) projectors: Vec<Folded>,
    pub(super) features: Option<Folded>,
    /// The roughness ([`folding::roughness`]) up to which a pixel is
    /// folded (infinite: every pixel).
    pub(super) limit: f32,
    /// Neighbouring lights, for the roughness.
    pub(super) pairs: Vec<(u32, u32)>,
}

/// The vectors of [`chunk_maps`]'s cell-major buffer `mt` (N × `m`) one
/// after another, appended to `out`: `out[at + r·N + i] = mt[i·m + r]`. For
/// per-channel colour these are the 3 vectors of N a pixel, for joint colour
/// its one vector of 3N: the same bytes either way.
pub(super) fn chunk_vectors(mt: &[f32], m: usize, out: &mut Vec<f32>) {
    let n = mt.len() / m.max(1);
    let at = out.len();
    out.resize(at + n * m, 0.0);
    let out = &mut out[at..];
    // Eight columns of mt at a time: one contiguous read of each row feeds
    // eight output vectors, whose cache lines stay in L1 while 16 rows pass.
    const W: usize = 8;
    let whole = m / W * W;
    for r0 in (0..whole).step_by(W) {
        let dst = &mut out[r0 * n..(r0 + W) * n];
        for (i, row) in mt.chunks_exact(m).enumerate() {
            let src: &[f32; W] = row[r0..r0 + W].try_into().expect("eight columns");
            for (q, &v) in src.iter().enumerate() {
                dst[q * n + i] = v;
            }
        }
    }
    for r in whole..m {
        for (i, d) in out[r * n..(r + 1) * n].iter_mut().enumerate() {
            *d = mt[i * m + r];
        }
    }
}

/// κ = Φ(v − μ) of `rows` vectors already less their mean (`centred`, one
/// vector after another) into `out` (`rows` × P).
pub(super) fn project_centred(pr: &Projector, centred: &[f32], rows: usize, out: &mut [f32]) {
    let dim = pr.mean.len();
    let p = pr.matrix.len() / dim;
    assert_eq!(centred.len(), rows * dim);
    assert_eq!(out.len(), rows * p);
    if rows == 0 {
        return;
    }
    // SAFETY: A = centred (rows × dim, row-major), B = Φᵀ (dim × p: element
    // (i, k) at matrix[k·dim + i]), C = out (rows × p, row-major); the slices
    // cover those extents (checked above) and out aliases neither.
    unsafe {
        matrixmultiply::sgemm(
            rows,
            dim,
            p,
            1.0,
            centred.as_ptr(),
            dim as isize,
            1,
            pr.matrix.as_ptr(),
            1,
            dim as isize,
            0.0,
            out.as_mut_ptr(),
            p as isize,
            1,
        );
    }
}

/// Appends the vectors of `pixel` (its `sets` vectors, from
/// [`chunk_vectors`]) less the projector's mean to `centred`.
pub(super) fn push_centred(pr: &Projector, pixel: &[f32], centred: &mut Vec<f32>) {
    for v in pixel.chunks_exact(pr.mean.len()) {
        centred.extend(v.iter().zip(&pr.mean).map(|(&x, &mu)| x - mu));
    }
}

/// Projects the pixels of [`chunk_vectors`]'s buffer `x` (`own.len()` of
/// them) each with its one projector `own[j]`: the pixels grouped by slot,
/// each group one product (pixel by pixel it took 4× as long); unaligned
/// (packed) projectors as Φv − Φμ. Writes `out`
/// ([pixel][sets][P]), each pixel's slot into `chosen` and, with
/// `nonnegative`, refits without negative light.
/// With `folded` (one a slot), `x` holds sample vectors
/// ([`folding::append_sample_vectors`]) and they project them.
#[allow(clippy::too_many_arguments)]
pub(super) fn project_grouped(
    x: &[f32],
    own: &[(u32, &Projector)],
    color: ColorBasis,
    p: usize,
    out: &mut [f32],
    mut chosen: Option<&mut [u32]>,
    mut nonnegative: Option<&mut nonnegative::Scratch>,
    folded: Option<&[Folded]>,
) {
    let cnt = own.len();
    let sets = color.sets();
    let per_px = x.len() / cnt.max(1);
    // Pixels by slot, in pixel order within a slot.
    let mut order: Vec<usize> = (0..cnt).collect();
    order.sort_by_key(|&j| own[j].0);
    let (mut centred, mut kappa, mut rows) = (Vec::new(), Vec::new(), Vec::new());
    for group in order.chunk_by(|&a, &b| own[a].0 == own[b].0) {
        let (slot, pr) = own[group[0]];
        kappa.resize(group.len() * sets * p, 0.0);
        if let Some(folded) = folded {
            rows.clear();
            rows.extend(
                group
                    .iter()
                    .flat_map(|&j| (0..sets).map(move |s| (j * sets + s) as u32)),
            );
            folded[slot as usize].project(x, &rows, &mut kappa);
        } else if let Some((packed, projected_mean)) = pr.packed_with_mean() {
            // The group's vectors projected where they lie (a gathered copy
            // cost as much again to pack for a matrix product), as Φv − Φμ:
            // no pass centring them (4 % of a JPEG dome's compress).
            rows.clear();
            rows.extend(
                group
                    .iter()
                    .flat_map(|&j| (0..sets).map(move |s| (j * sets + s) as u32)),
            );
            project_rows(packed, x, &rows, &mut kappa);
            for k in kappa.chunks_exact_mut(p) {
                k.iter_mut().zip(projected_mean).for_each(|(k, &m)| *k -= m);
            }
        } else {
            centred.clear();
            for &j in group {
                push_centred(pr, &x[j * per_px..(j + 1) * per_px], &mut centred);
            }
            project_centred(pr, &centred, group.len() * sets, &mut kappa);
        }
        for (&j, kp) in group.iter().zip(kappa.chunks_exact(sets * p)) {
            let px_out = &mut out[j * sets * p..(j + 1) * sets * p];
            px_out.copy_from_slice(kp);
            if let Some(c) = chosen.as_deref_mut() {
                c[j] = slot;
            }
            if let Some(s) = nonnegative.as_deref_mut() {
                let rec = pr.reconstruction();
                for kp in px_out.chunks_exact_mut(p) {
                    nonnegative::refit(&rec, kp, s);
                }
            }
        }
    }
}

/// Projects the pixels `p0 ..` of the band into `out` ([pixel][sets][P]),
/// each with the projector of its cluster, found as it goes: the features
/// of its maps (the global components' projection) and the nearest centre.
/// Writes each pixel's cluster into `clusters` (its slot: `projectors`
/// holds one a cluster, in order).
#[allow(clippy::too_many_arguments)]
pub(super) fn project_assigned(
    job: &ProjectionJob,
    assignment: &ClusterAssignment,
    projectors: &[Projector],
    p0: usize,
    out: &mut [f32],
    clusters: &mut [u32],
    mt: &mut Vec<f32>,
    nonnegative: Option<&mut nonnegative::Scratch>,
) {
    let (color, p) = (job.color, job.p);
    let cnt = out.len() / (color.sets() * p);
    if let Some(folded) = job.folded {
        let split = split_folded(folded, job.band, p0, cnt, job.encoded);
        let exact = exact_vectors(job, p0, &split.exact, mt);
        // Features: folded for the folded pixels, of the maps for the rest.
        let fl = assignment.km.dim;
        let per_px = |n: usize| (0..(n * color.sets()) as u32).collect::<Vec<u32>>();
        let mut features = vec![0.0f32; cnt * fl];
        let mut part = vec![0.0f32; split.fold.len() * fl];
        folded
            .features
            .as_ref()
            .expect("folded features where pass 2 assigns clusters")
            .project(&split.samples, &per_px(split.fold.len()), &mut part);
        for (&j, f) in split.fold.iter().zip(part.chunks_exact(fl)) {
            features[j * fl..(j + 1) * fl].copy_from_slice(f);
        }
        part.resize(split.exact.len() * fl, 0.0);
        let packed = assignment.features.packed().expect("unaligned");
        project_rows(packed, &exact, &per_px(split.exact.len()), &mut part);
        for (&j, f) in split.exact.iter().zip(part.chunks_exact(fl)) {
            for ((d, &v), &m) in features[j * fl..(j + 1) * fl]
                .iter_mut()
                .zip(f)
                .zip(&assignment.projected_mean)
            {
                *d = v - m;
            }
        }
        let own: Vec<(u32, &Projector)> = crate::precompute::cluster::assign(
            &features,
            assignment.km.dim,
            &assignment.km.centres,
        )
        .into_iter()
        .map(|c| (c as u32, &projectors[c as usize]))
        .collect();
        project_split(
            &split,
            &exact,
            &own,
            color,
            p,
            out,
            Some(clusters),
            nonnegative,
            &folded.projectors,
        );
        return;
    }
    // The maps a piece of CHUNK pixels at a time (a cell-major piece stays
    // in L2 while it is turned into vectors).
    let dense = job.dense;
    // With dense weights the thread's scratch (`chunk_maps`' otherwise)
    // holds the vectors: no fresh 8 MB a work item to fault in.
    let mut x = if dense.is_some() {
        std::mem::take(mt)
    } else {
        Vec::with_capacity(cnt * 3 * job.sampling.cells())
    };
    x.clear();
    if let Some(dense) = dense {
        append_dense_vectors(job.sampling, job.band, dense, p0, cnt, &mut x);
    } else {
        for q0 in (0..cnt).step_by(CHUNK) {
            let q = CHUNK.min(cnt - q0);
            chunk_maps(job.sampling, job.band, p0 + q0, q, mt);
            chunk_vectors(mt, 3 * q, &mut x);
        }
    }
    // The features Φ(v − μ) as Φv − Φμ, of the vectors where they lie in
    // `x` (as the clusters' projections below); they only choose clusters.
    let fp = &assignment.features;
    let mut features = vec![0.0f32; cnt * assignment.km.dim];
    let rows: Vec<u32> = (0..(cnt * color.sets()) as u32).collect();
    let packed = fp.packed().expect("an unaligned projector is packed");
    project_rows(packed, &x, &rows, &mut features);
    for f in features.chunks_exact_mut(assignment.projected_mean.len()) {
        for (f, &m) in f.iter_mut().zip(&assignment.projected_mean) {
            *f -= m;
        }
    }
    let own: Vec<(u32, &Projector)> =
        crate::precompute::cluster::assign(&features, assignment.km.dim, &assignment.km.centres)
            .into_iter()
            .map(|c| (c as u32, &projectors[c as usize]))
            .collect();
    project_grouped(&x, &own, color, p, out, Some(clusters), nonnegative, None);
    if mt.is_empty() {
        *mt = x;
    }
}

/// A chunk's pixels split between the folded projections and the maps'.
pub(super) struct Split {
    /// Chunk offsets of the folded pixels, rising.
    pub(super) fold: Vec<usize>,
    /// Their sample vectors (linear), one pixel after another.
    pub(super) samples: Vec<f32>,
    /// Chunk offsets of the pixels whose maps are projected, rising.
    pub(super) exact: Vec<usize>,
}

/// Splits pixels `p0 .. p0 + cnt` of `band`: a pixel is folded when its
/// roughness ([`folding::roughness`]) is within the job's limit (every
/// pixel where the cells are linear in the samples).
pub(super) fn split_folded(
    folded: &FoldedJob,
    band: &Band,
    p0: usize,
    cnt: usize,
    encoded: bool,
) -> Split {
    let mut x = Vec::new();
    let (mut fold, mut exact) = (Vec::with_capacity(cnt), Vec::new());
    if folded.limit.is_infinite() {
        fold.extend(0..cnt);
        folding::append_sample_vectors(band, p0, cnt, false, &mut x);
    } else {
        let mut rough = vec![0.0f32; cnt];
        folding::roughness_of_band(band, p0, &folded.pairs, &mut rough);
        for (j, &r) in rough.iter().enumerate() {
            if r <= folded.limit {
                fold.push(j)
            } else {
                exact.push(j)
            }
        }
        folding::append_picked_sample_vectors(band, p0, &fold, &mut x);
    }
    if encoded {
        crate::color::decode_extended_in_place(&mut x);
    }
    Split {
        fold,
        samples: x,
        exact,
    }
}

/// The map vectors (as [`chunk_vectors`] gives them) of the chunk's pixels
/// `p0 + j` for `j` in `exact`, one pixel after another.
pub(super) fn exact_vectors(
    job: &ProjectionJob,
    p0: usize,
    exact: &[usize],
    mt: &mut Vec<f32>,
) -> Vec<f32> {
    let mut x = Vec::new();
    if exact.is_empty() {
        return x;
    }
    let band = job.band.pick_pixels(exact.iter().map(|&j| p0 + j));
    match job.dense {
        Some(dense) => append_dense_vectors(job.sampling, &band, dense, 0, exact.len(), &mut x),
        None => {
            for q0 in (0..exact.len()).step_by(CHUNK) {
                let q = CHUNK.min(exact.len() - q0);
                chunk_maps(job.sampling, &band, q0, q, mt);
                chunk_vectors(mt, 3 * q, &mut x);
            }
        }
    }
    x
}

/// Projects a [`Split`] chunk: its folded pixels' samples by `folded`, the
/// rest's map vectors `exact` by their projectors, `own` giving every
/// pixel's slot and projector; writes `out` ([pixel][sets][P]) and each
/// pixel's slot into `chosen`.
#[allow(clippy::too_many_arguments)]
pub(super) fn project_split(
    split: &Split,
    exact: &[f32],
    own: &[(u32, &Projector)],
    color: ColorBasis,
    p: usize,
    out: &mut [f32],
    mut chosen: Option<&mut [u32]>,
    mut nonnegative: Option<&mut nonnegative::Scratch>,
    folded: &[Folded],
) {
    let per = color.sets() * p;
    for (pixels, x, fold) in [
        (&split.fold, &split.samples[..], Some(folded)),
        (&split.exact, exact, None),
    ] {
        if pixels.is_empty() {
            continue;
        }
        let mine: Vec<(u32, &Projector)> = pixels.iter().map(|&j| own[j]).collect();
        let mut part = vec![0.0f32; pixels.len() * per];
        let mut slots = vec![0u32; pixels.len()];
        project_grouped(
            x,
            &mine,
            color,
            p,
            &mut part,
            Some(&mut slots),
            nonnegative.as_deref_mut(),
            fold,
        );
        for ((&j, k), &slot) in pixels.iter().zip(part.chunks_exact(per)).zip(&slots) {
            out[j * per..(j + 1) * per].copy_from_slice(k);
            if let Some(c) = chosen.as_deref_mut() {
                c[j] = slot;
            }
        }
    }
}

/// Projects the pixels `p0 ..` of the band into `out` ([pixel][sets][P], as
/// many pixels as `out` holds): by one matrix product with the uniform
/// projector, else pixel by pixel; with several candidates, the one that
/// fits the pixel's maps best is used and its slot written to `chosen` (one
/// a pixel of `out`). Then the coefficients are refitted without negative
/// light when `nonnegative` holds scratch for it. `mt` and `maps` are scratch.
pub(super) fn project_pixels(
    job: &ProjectionJob,
    p0: usize,
    out: &mut [f32],
    mt: &mut Vec<f32>,
    maps: &mut Vec<f32>,
    mut nonnegative: Option<&mut nonnegative::Scratch>,
    mut chosen: Option<&mut [u32]>,
) {
    let ProjectionJob {
        sampling,
        band,
        color,
        p,
        uniform,
        pick,
        kernel,
        dense: _,
        folded,
        encoded,
    } = *job;
    let n = sampling.cells();
    let joint = color == ColorBasis::Joint;
    let (sets, dim) = (color.sets(), color.planes() * n);
    let cnt = out.len() / (sets * p);
    if let Some(folded) = folded {
        // Unaligned: one candidate a pixel.
        let split = split_folded(folded, band, p0, cnt, encoded);
        let exact = exact_vectors(job, p0, &split.exact, mt);
        let mut candidates: Candidates = Vec::new();
        let own: Vec<(u32, &Projector)> = (0..cnt)
            .map(|j| match uniform {
                Some(pr) => (0, pr),
                None => {
                    candidates.clear();
                    pick(p0 + j, &mut candidates);
                    assert_eq!(candidates.len(), 1, "an unaligned pixel has one projector");
                    candidates[0]
                }
            })
            .collect();
        project_split(
            &split,
            &exact,
            &own,
            color,
            p,
            out,
            chosen,
            nonnegative,
            &folded.projectors,
        );
        return;
    }
    if let Some(pr) = uniform {
        // `maps` serves as the joint colour scratch here.
        project_chunk(sampling, band, pr, color, p0, cnt, mt, maps, out);
        if let Some(s) = nonnegative {
            let rec = pr.reconstruction();
            for kappa in out.chunks_exact_mut(p) {
                nonnegative::refit(&rec, kappa, s);
            }
        }
        return;
    }
    maps.resize(3 * n, 0.0);
    chunk_maps(sampling, band, p0, cnt, mt);
    let mut candidates: Candidates = Vec::new();
    // One candidate a pixel (clusters without alignment): grouped by slot.
    let mut own = Vec::with_capacity(cnt);
    for j in 0..cnt {
        candidates.clear();
        pick(p0 + j, &mut candidates);
        if candidates.len() != 1 {
            break;
        }
        own.push(candidates[0]);
    }
    if own.len() == cnt {
        let mut x = Vec::new();
        chunk_vectors(mt, 3 * cnt, &mut x);
        project_grouped(&x, &own, color, p, out, chosen, nonnegative, None);
        return;
    }
    let mut raw = vec![0.0f32; 3 * n];
    let mut trial = vec![0.0f32; sets * p];
    let mut recon = vec![0.0f32; dim];
    for (j, px_out) in out.chunks_exact_mut(sets * p).enumerate() {
        pixel_of_chunk(mt, 3 * cnt, j, &mut raw);
        candidates.clear();
        pick(p0 + j, &mut candidates);
        let mut best = (f32::INFINITY, 0usize);
        for (ci, &(_, pr)) in candidates.iter().enumerate() {
            // The rotated mean: one grey map for every plane, or the
            // coloured map's own planes.
            for (i, (v, &r)) in maps.iter_mut().zip(&raw).enumerate() {
                *v = r - pr.mean[if joint { i } else { i % n }];
            }
            for k in 0..p {
                if joint {
                    let row = &pr.matrix[k * dim..(k + 1) * dim];
                    trial[k] = crate::synthesis::kernel::dot(row, maps);
                } else {
                    let row = &pr.matrix[k * n..(k + 1) * n];
                    let x = crate::synthesis::kernel::dot3(kernel, row, maps);
                    for c in 0..3 {
                        trial[c * p + k] = x[c];
                    }
                }
            }
            // With several candidate angles, the one whose fit of this
            // pixel's own maps leaves the least error.
            let err = if candidates.len() == 1 {
                0.0
            } else {
                fit_error(&pr.reconstruction(), &trial, maps, &mut recon)
            };
            if err < best.0 || ci == 0 {
                best = (err, ci);
                px_out.copy_from_slice(&trial);
            }
        }
        let pr = candidates[best.1].1;
        if let Some(c) = chosen.as_deref_mut() {
            c[j] = candidates[best.1].0;
        }
        if let Some(s) = nonnegative.as_deref_mut() {
            let rec = pr.reconstruction();
            for kappa in px_out.chunks_exact_mut(p) {
                nonnegative::refit(&rec, kappa, s);
            }
        }
    }
}

/// A pixel's candidate projectors with their slots, its own first.
pub(super) type Candidates<'a> = Vec<(u32, &'a Projector)>;

/// Gives a candidate list closure of [`project_pixels`] its projectors'
/// lifetime (a closure's own annotations cannot name one).
pub(super) fn candidates<'a, F: Fn(usize, &mut Candidates<'a>) + Sync>(f: F) -> F {
    f
}

/// ‖v − Bκ‖² over a pixel's coefficient sets (`kappa` holds `sets` of P,
/// `centred` the maps less the mean: one vector of D, or three of D for
/// per-channel sets). `recon` is scratch of D values.
pub(super) fn fit_error(
    rec: &Reconstruction,
    kappa: &[f32],
    centred: &[f32],
    recon: &mut [f32],
) -> f32 {
    let d = rec.mean.len();
    let p = rec.components.len() / d;
    let mut err = 0.0f32;
    for (set, v) in kappa.chunks_exact(p).zip(centred.chunks_exact(d)) {
        recon.fill(0.0);
        for (&k, row) in set.iter().zip(rec.components.chunks_exact(d)) {
            for (r, &b) in recon.iter_mut().zip(row) {
                *r += k * b;
            }
        }
        err += recon
            .iter()
            .zip(v)
            .map(|(r, v)| (v - r) * (v - r))
            .sum::<f32>();
    }
    err
}
