//! The band source: the dataset's bands of rows as the passes read them,
//! and the reflection maps of their pixels.

use super::*;

/// Builds the three colour planes' reflection maps of pixel `px` of `band`
/// into `out` (3 × N: R plane, G plane, B plane).
#[inline]
pub fn pixel_maps(sampling: &CellSampling, band: &Band, px: usize, out: &mut [f32]) {
    let n = sampling.cells();
    for c in 0..3 {
        sampling.apply(|l| band.images[l][px * 3 + c], &mut out[c * n..(c + 1) * n]);
    }
}

// `pixel_maps` takes a band of linear values (it encodes as it goes);
// compress's own passes encode each band once (`BandSource::read`).

/// Where the passes read the dataset from: the dataset, how its light
/// samples become reflection maps, its bands of rows within the memory
/// budget, the decoder threads a band may use, and the band kept between
/// the passes when the whole image is one band (read once).
pub(super) struct BandSource<'a> {
    pub(super) ds: &'a Dataset,
    pub(super) sampling: CellSampling,
    pub(super) bands: Vec<(usize, usize)>,
    pub(super) decoders: usize,
    pub(super) kept: Option<Band>,
}

impl BandSource<'_> {
    /// Reads a band: with encoded interpolation its values are encoded once
    /// here, and [`chunk_maps`] decodes the cell values.
    pub(super) fn read(&self, (y0, rows): (usize, usize), progress: &dyn Progress) -> Result<Band> {
        self.ds.read_band_as(
            y0,
            rows,
            self.decoders,
            self.sampling.space == InterpolationSpace::Encoded,
            progress,
        )
    }

    /// The bands cut to rows `first_row .. first_row + rows` (a row tile's):
    /// pass 2 then reads only those; a kept band keeps only their pixels.
    pub(super) fn keep_rows(&mut self, first_row: usize, rows: usize) {
        let end = first_row + rows;
        self.bands = self
            .bands
            .iter()
            .filter_map(|&(y0, n)| {
                let (a, b) = (y0.max(first_row), (y0 + n).min(end));
                (a < b).then(|| (a, b - a))
            })
            .collect();
        let w = self.ds.width;
        if let Some(kept) = &self.kept {
            self.kept = Some(kept.pick_pixels(first_row * w..end * w));
        }
    }

    /// The bands handed to `f` in order, from the kept band when there is
    /// one. Each band is read as two halves, the next half read while `f`
    /// works on the last: no more memory than one band, and the reading (a
    /// staged file's rows through a table into fresh pages, or PFM rows)
    /// runs beside the arithmetic instead of between it.
    pub(super) fn each(
        &self,
        progress: &dyn Progress,
        mut f: impl FnMut(usize, &Band) -> Result<()>,
    ) -> Result<()> {
        if let Some(band) = &self.kept {
            for &(y0, _) in &self.bands {
                progress.checkpoint()?;
                f(y0, band)?;
            }
            return Ok(());
        }
        let halves: Vec<(usize, usize)> = self
            .bands
            .iter()
            .flat_map(|&(y0, rows)| {
                let first = rows.div_ceil(2);
                [(y0, first), (y0 + first, rows - first)]
            })
            .filter(|&(_, rows)| rows > 0)
            .collect();
        let read = |half: (usize, usize)| self.read(half, progress);
        std::thread::scope(|scope| {
            let mut next = halves.first().map(|&h| scope.spawn(move || read(h)));
            for (i, &(y0, _)) in halves.iter().enumerate() {
                let band = next
                    .take()
                    .expect("the half being read")
                    .join()
                    .unwrap_or_else(|panic| std::panic::resume_unwind(panic))?;
                next = halves.get(i + 1).map(|&h| scope.spawn(move || read(h)));
                progress.checkpoint()?;
                f(y0, &band)?;
            }
            Ok(())
        })
    }
}

/// A band's values encoded in place when `sampling` interpolates encoded
/// values ([`chunk_maps`] decodes the cells).
pub(super) fn encode_for(sampling: &CellSampling, band: &mut Band) {
    if sampling.space == InterpolationSpace::Encoded {
        band.images
            .par_iter_mut()
            .for_each(|img| crate::color::encode_extended_in_place(img));
    }
}

/// The reflection maps of pixels `p0 .. p0 + cnt` of `band`, cell-major:
/// `mt[cell · 3cnt + 3j + c]` is cell `cell` of colour plane c of pixel
/// p0 + j. Each cell is a weighted sum of contiguous runs of the band's
/// images, so the reads stream.
pub(super) fn chunk_maps(
    sampling: &CellSampling,
    band: &Band,
    p0: usize,
    cnt: usize,
    mt: &mut Vec<f32>,
) {
    let m = 3 * cnt;
    mt.resize(sampling.cells() * m, 0.0);
    let lights = sampling.lights;
    if let Some(w) = dense_weights(sampling, band) {
        // Dense weights (an RBF spreads every light over many cells): the
        // cells as one matrix product, W (cells × lights) times the samples
        // (lights × 3·cnt), instead of an axpy per weight.
        let n = sampling.cells();
        let b = light_samples(band, p0, cnt);
        // SAFETY: W is n × lights, B lights × m, C = mt n × m, all
        // row-major and within their slices; mt aliases neither.
        unsafe {
            matrixmultiply::sgemm(
                n,
                lights,
                m,
                1.0,
                w.as_ptr(),
                lights as isize,
                1,
                b.as_ptr(),
                m as isize,
                1,
                0.0,
                mt.as_mut_ptr(),
                m as isize,
                1,
            );
        }
        if sampling.space == InterpolationSpace::Encoded {
            crate::color::decode_extended_in_place(mt);
        }
        return;
    }
    for (dst, row) in mt.chunks_exact_mut(m).zip(&sampling.rows) {
        match row.as_slice() {
            [(l, wt)] if *wt == 1.0 => {
                dst.copy_from_slice(&band.images[*l as usize][p0 * 3..p0 * 3 + m])
            }
            _ => {
                dst.iter_mut().for_each(|v| *v = 0.0);
                for &(l, wt) in row {
                    let src = &band.images[l as usize][p0 * 3..p0 * 3 + m];
                    for (d, &s) in dst.iter_mut().zip(src) {
                        *d += wt * s;
                    }
                }
            }
        }
        // The band holds encoded values when interpolating in them.
        if sampling.space == InterpolationSpace::Encoded {
            crate::color::decode_extended_in_place(dst);
        }
    }
}

/// The interpolation matrix W (cells × lights, row-major) when the weights
/// are dense (an RBF spreads every light over many cells: more than four
/// weights a cell) and the band holds every light; else `None` (an axpy per
/// weight is then cheaper).
pub(super) fn dense_weights(sampling: &CellSampling, band: &Band) -> Option<Vec<f32>> {
    let (n, lights) = (sampling.cells(), sampling.lights);
    let weights: usize = sampling.rows.iter().map(Vec::len).sum();
    if lights == 0 || weights <= 4 * n || band.images.len() != lights {
        return None;
    }
    let mut w = vec![0.0f32; n * lights];
    for (i, row) in sampling.rows.iter().enumerate() {
        for &(l, wt) in row {
            w[i * lights + l as usize] += wt;
        }
    }
    Some(w)
}

/// A band's dense interpolation weights ([`dense_weights`]) and, when the
/// samples are encoded values, their 16-bit fixed-point form (`None` where
/// that would be too coarse), made once a band instead of once a work item.
pub(super) struct DenseWeights {
    pub(super) w: Vec<f32>,
    pub(super) fixed: Option<crate::precompute::fixed_cells::FixedWeights>,
}

impl DenseWeights {
    pub(super) fn of(sampling: &CellSampling, band: &Band) -> Option<Self> {
        let w = dense_weights(sampling, band)?;
        let fixed = (sampling.space == InterpolationSpace::Encoded)
            .then(|| {
                crate::precompute::fixed_cells::FixedWeights::new(
                    &w,
                    sampling.cells(),
                    sampling.lights,
                )
            })
            .flatten();
        Some(Self { w, fixed })
    }
}

/// The light samples of pixels `p0 .. p0 + cnt` of the band, lights × 3·cnt
/// (row l: light l's R, G, B of each pixel in turn).
pub(super) fn light_samples(band: &Band, p0: usize, cnt: usize) -> Vec<f32> {
    let m = 3 * cnt;
    let mut b = vec![0.0f32; band.images.len() * m];
    for (dst, img) in b.chunks_exact_mut(m).zip(&band.images) {
        dst.copy_from_slice(&img[p0 * 3..p0 * 3 + m]);
    }
    b
}

/// The vectors of pixels `p0 .. p0 + cnt` (as [`chunk_maps`] then
/// [`chunk_vectors`] give them: `x[(3j + c)·N + i]` is cell i of plane c of
/// pixel j) appended to `x`, for dense weights `w` ([`dense_weights`]): one
/// matrix product a colour plane, the samples (pixels × lights, strided)
/// times Wᵀ, written straight into the vectors, then decoded when
/// interpolating in encoded values. No cell-major copy, transpose or
/// append (on a 2000×1500 × 49 dome 9 % of pass 2 by perf).
pub(super) fn append_dense_vectors(
    sampling: &CellSampling,
    band: &Band,
    dense: &DenseWeights,
    p0: usize,
    cnt: usize,
    x: &mut Vec<f32>,
) {
    let (n, lights, m) = (sampling.cells(), sampling.lights, 3 * cnt);
    let w = &dense.w;
    let at = x.len();
    x.resize(at + n * m, 0.0);
    if let Some(fw) = &dense.fixed {
        // Encoded samples of photographs lie in [0, 1]: the cells in 16-bit
        // fixed point (twice the multiply-adds an instruction; about
        // 2.5·10⁻⁴ RMS of a sample of 1 for a 49-light dome, `fixed_cells`).
        // Vector 3j + c is row 3j + c of the samples.
        use crate::precompute::fixed_cells::{cells_of_rows, in_unit_range, quantise_rows};
        let samples: Vec<&[f32]> = band
            .images
            .iter()
            .map(|img| &img[p0 * 3..p0 * 3 + m])
            .collect();
        if in_unit_range(&samples) {
            // A few rows at a time: their quantised samples and cells stay
            // in L1 while the cells are made and decoded.
            const ROWS: usize = 24;
            let mut q = Vec::new();
            for (r0, x) in (0..m).step_by(ROWS).zip(x[at..].chunks_mut(ROWS * n)) {
                let rows: Vec<&[f32]> = samples.iter().map(|s| &s[r0..r0 + x.len() / n]).collect();
                quantise_rows(fw, &rows, &mut q);
                cells_of_rows(fw, &q, x);
                crate::color::decode_extended_in_place(x);
            }
            return;
        }
    }
    let b = light_samples(band, p0, cnt);
    for c in 0..3 {
        // SAFETY: A = pixel j's samples of plane c under light l at
        // b[l·m + 3j + c] (cnt × lights: strides 3 and m), B = Wᵀ (lights ×
        // n: element (l, i) at w[i·lights + l]), C = x[at + (3j + c)·n + i]
        // (cnt × n: strides 3n and 1). All lie within their slices (b is
        // lights × m, w n × lights, x holds cnt·3n from at); x aliases
        // neither.
        unsafe {
            matrixmultiply::sgemm(
                cnt,
                lights,
                n,
                1.0,
                b.as_ptr().add(c),
                3,
                m as isize,
                w.as_ptr(),
                1,
                lights as isize,
                0.0,
                x.as_mut_ptr().add(at + c * n),
                3 * n as isize,
                1,
            );
        }
    }
    if sampling.space == InterpolationSpace::Encoded {
        crate::color::decode_extended_in_place(&mut x[at..]);
    }
}

/// The joint colour vectors of a chunk from [`chunk_maps`]'s cell-major
/// buffer `mt` of `cnt` pixels: `out[(c·N + i)·cnt + j]` is cell i of plane c
/// of pixel j, so that each column is one pixel's coloured map (3N values).
pub(super) fn joint_columns(mt: &[f32], cnt: usize, out: &mut Vec<f32>) {
    let m = 3 * cnt;
    let n = mt.len() / m;
    out.resize(3 * n * cnt, 0.0);
    for (i, col) in mt.chunks_exact(m).enumerate() {
        for c in 0..3 {
            let dst = &mut out[(c * n + i) * cnt..(c * n + i + 1) * cnt];
            for (j, d) in dst.iter_mut().enumerate() {
                *d = col[j * 3 + c];
            }
        }
    }
}

/// Pixel j's three maps (3 × N: R, G, B planes) from [`chunk_maps`]'s
/// cell-major buffer of `m` = 3·count columns.
pub(super) fn pixel_of_chunk(mt: &[f32], m: usize, j: usize, maps: &mut [f32]) {
    let n = mt.len() / m;
    for (i, col) in mt.chunks_exact(m).enumerate() {
        for c in 0..3 {
            maps[c * n + i] = col[j * 3 + c];
        }
    }
}

/// The maps of pixels `p0 ..` of `band` in the aligned frame (rotated back
/// by their angle bin `bins[px]` when `rotations` is given) into `out`,
/// 3N values a pixel in plane order: a pixel's 3 vectors of N (per-channel)
/// or its one vector of 3N (joint colour).
pub(super) fn aligned_maps(
    sampling: &CellSampling,
    band: &Band,
    rotations: Option<(&RotationTable, &[u16])>,
    p0: usize,
    out: &mut [f32],
    mt: &mut Vec<f32>,
) {
    let n = sampling.cells();
    let cnt = out.len() / (3 * n);
    chunk_maps(sampling, band, p0, cnt, mt);
    let mut maps = vec![0.0f32; 3 * n];
    for (j, dst) in out.chunks_exact_mut(3 * n).enumerate() {
        match rotations {
            None => pixel_of_chunk(mt, 3 * cnt, j, dst),
            Some((rot, bins)) => {
                pixel_of_chunk(mt, 3 * cnt, j, &mut maps);
                let inv = rot.inverse(bins[p0 + j] as usize);
                for (src, d) in maps.chunks_exact(n).zip(dst.chunks_exact_mut(n)) {
                    inv.apply(src, d);
                }
            }
        }
    }
}
