//! The paper's synthesis phase: light map → eigen-numbers → image.
//!
//! Eigen-numbers χ(k, θ, c) = Σ_cells φ(k, θ)·Lmap_c, with φ(k, θ) the k-th
//! eigencomponent rotated to angle bin θ, and the mean term
//! m(θ, c) = Σ_cells μ(θ)·Lmap_c. A pixel with bin θ and coefficients κ then
//! costs P multiply-adds per colour plane: C = m(θ) + Σ_k κ_k χ(k, θ).
//! A joint colour model's components are coloured maps φ_c(k, θ), so
//! χ(k, θ, c) = Σ_cells φ_c(k, θ)·Lmap_c, and its pixel has one κ for the
//! three channels: C_c = m_c(θ) + Σ_k κ_k χ(k, θ, c).
//! The rotated components are precomputed once per model for the bins in
//! use; each frame recomputes only χ, and the per-pixel sum writes into a
//! caller's buffer without allocating.
//!
//! A clustered model (Sloan et al. 2003) has a basis and mean per cluster:
//! the kernel's *slot* is then a distinct (cluster, angle bin) pair in use,
//! with that cluster's components rotated to that bin and, for 8-bit codes,
//! that cluster's scale and offset folded into its eigen-numbers.
//!
//! An 8-bit model's rotated components are held in f16: they are then half
//! the bytes a frame reads (with the coefficient codes, what bounds a frame
//! on a CPU whose caches do not hold them), and their rounding (2⁻¹¹ of a
//! value) stays far below the codes' own (half a step of 255).

use crate::image::RgbImage;
use crate::model::{Coefficients, Model};
pub use crate::synthesis::kernel::Clamped;
use crate::synthesis::kernel::{self, Frame, Kernel, Layout, RowValue};
use crate::synthesis::light::LightMap;
use crate::synthesis::rotated::RotatedComponents;
use crate::{Error, Result};
use half::f16;
use rayon::prelude::*;

/// The rows of rotated components as the eigen-numbers read them.
#[derive(Debug, Clone)]
enum Rows {
    F32(Vec<f32>),
    /// 8-bit models (see the module docs).
    F16(Vec<f16>),
}

/// A model made ready for relighting.
#[derive(Debug, Clone)]
pub struct Relighter {
    width: usize,
    height: usize,
    cells: usize,
    components: usize,
    /// Colour planes of a component: 1, or 3 for joint colour.
    planes: usize,
    slots: usize,
    /// Cells of a row padded to the SIMD width ([`kernel::padded_cells`]).
    npad: usize,
    /// `[slot][P + 1][planes][npad]`: per used (cluster, bin) the P rotated
    /// components of that cluster, then its rotated mean (zeros when
    /// uncentred): [`RotatedComponents::data`] with each row padded.
    rotated: Rows,
    /// 8-bit models: per-cluster and component scale and offset ([K, P]),
    /// folded into χ.
    dequant: Option<(Vec<f32>, Vec<f32>)>,
    /// Each slot's cluster.
    slot_cluster: Vec<u16>,
    layout: Layout,
    kernel: Kernel,
    /// The model's [`Model::response_bound`]: what a light of intensity 1
    /// can relight a pixel to at most (for the overflow error's text).
    gain: f64,
}

/// Frames whose eigen-numbers [`Relighter::render_sequence`] makes as one
/// matrix product, and holds, at a time.
pub const SEQUENCE_FRAMES: usize = 240;

/// Eigen-numbers of one light map: per used bin and channel, the constant
/// term and the K factors the coefficients multiply.
#[derive(Debug, Clone, PartialEq)]
pub struct EigenNumbers {
    /// Components used (K ≤ P).
    pub k: usize,
    /// [slot][channel] constant term.
    base: Vec<[f32; 3]>,
    /// [slot][k][channel].
    chi: Vec<f32>,
    /// 8-bit models: χ rounded to 16 bits for the integer kernel,
    /// [slot][⌈k/2⌉][channel], and its step per slot and channel.
    chi_q: Vec<i32>,
    q_scale: Vec<[f32; 3]>,
}

impl EigenNumbers {
    /// Bytes the numbers take in memory.
    pub fn bytes(&self) -> usize {
        self.base.len() * 12 + (self.chi.len() + self.chi_q.len()) * 4 + self.q_scale.len() * 12
    }

    fn frame(&self) -> Frame<'_> {
        Frame {
            k: self.k,
            base: &self.base,
            chi: &self.chi,
            chi_q: &self.chi_q,
            q_scale: &self.q_scale,
        }
    }

    /// Fills the 8-bit kernel's integer χ from `chi`.
    fn quantize(&mut self) {
        let (k, slots) = (self.k, self.base.len());
        let kq = k.div_ceil(2) * 3;
        self.chi_q.resize(slots * kq, 0);
        self.q_scale.resize(slots, [0.0; 3]);
        for s in 0..slots {
            self.q_scale[s] = kernel::quantize_chi(
                k,
                &self.chi[s * k * 3..(s + 1) * k * 3],
                &mut self.chi_q[s * kq..(s + 1) * kq],
            );
        }
    }
}

impl Relighter {
    /// Prepares `model`: rotates its components to every angle bin in use
    /// and lays the coefficients out for the kernel (see [`crate::synthesis::kernel`]).
    pub fn new(model: &Model) -> Result<Self> {
        let grid = model.grid()?;
        let n = grid.len();
        let p = model.info.components;
        let planes = model.info.color.planes();
        let bins = model.pixel_bins();
        let kc = model.clusters();
        let sets = model.info.color.sets();
        let expected = model.info.width * model.info.height * sets * p;
        // A coded model read with its planes left coded
        // (`Model::load_planes_coded`): its codes are laid out for the
        // kernel straight from the planes, a row of tiles at a time, never
        // held twice.
        let in_planes = model.planes_left_coded();
        let scales_ok = match &model.coefficients {
            Coefficients::U8 { scale, offset, .. } => {
                scale.len() == kc * p && offset.len() == kc * p
            }
            _ => true,
        };
        let held = if in_planes.is_some() {
            expected
        } else {
            model.coefficients.len()
        };
        if held != expected || bins.len() * sets * p != expected || !scales_ok {
            return Err(Error::Invalid(format!(
                "the model holds {} coefficients for {}×{} pixels and P = {p}",
                model.coefficients.len(),
                model.info.width,
                model.info.height
            )));
        }
        // A model whose numbers could relight to ±∞ under a light of
        // intensity 1 is refused before any work (the loaders refuse it
        // too, naming the file; this covers models made in memory).
        let gain = model
            .check_response()
            .map_err(|d| Error::Invalid(format!("{d}: compress or export the model again")))?
            .value;
        let mut rotated = RotatedComponents::new(model)?;
        let slots = std::mem::take(&mut rotated.pixel_slot);
        let npad = kernel::padded_cells(n);
        let mut padded = vec![0.0f32; rotated.data.len() / n.max(1) * npad];
        for (dst, src) in padded
            .chunks_exact_mut(npad)
            .zip(rotated.data.chunks_exact(n))
        {
            dst[..n].copy_from_slice(src);
        }
        let rotated_rows = match &model.coefficients {
            Coefficients::U8 { .. } => {
                Rows::F16(padded.iter().map(|&v| f16::from_f32(v)).collect())
            }
            _ => Rows::F32(padded),
        };
        let (layout, dequant) = match &model.coefficients {
            Coefficients::F32(v) => (Layout::from_f32(&slots, p, sets, v), None),
            Coefficients::F16(v) => (Layout::from_f16(&slots, p, sets, v), None),
            Coefficients::U8 {
                codes,
                scale,
                offset,
            } => (
                match in_planes {
                    Some(coded) => {
                        let size = (model.info.width, model.info.height);
                        let mut bands = PlaneBands::new(coded, size, sets * p);
                        Layout::from_u8_source(&slots, p, sets, &mut bands)?
                    }
                    None => Layout::from_u8(&slots, p, sets, codes),
                },
                Some((scale.clone(), offset.clone())),
            ),
        };
        Ok(Relighter {
            width: model.info.width,
            height: model.info.height,
            cells: n,
            components: p,
            planes,
            slots: rotated.slots(),
            slot_cluster: std::mem::take(&mut rotated.slot_cluster),
            npad,
            rotated: rotated_rows,
            dequant,
            layout,
            kernel: Kernel::Auto.resolve(),
            gain,
        })
    }

    /// The same relighter running `kernel` (for tests and benchmarks; a path
    /// the CPU lacks falls back to [`Kernel::Scalar`]).
    pub fn with_kernel(mut self, kernel: Kernel) -> Self {
        self.kernel = kernel.resolve();
        self
    }

    /// The inner loop in use.
    pub fn kernel(&self) -> Kernel {
        self.kernel
    }

    /// Image width.
    pub fn width(&self) -> usize {
        self.width
    }

    /// Image height.
    pub fn height(&self) -> usize {
        self.height
    }

    /// Components stored.
    pub fn components(&self) -> usize {
        self.components
    }

    /// Slots in use: angle bins, or distinct (cluster, angle bin) pairs of
    /// a clustered model.
    pub fn bins_used(&self) -> usize {
        self.slots
    }

    /// Bytes the kernel reads per frame: coefficient codes (with the padding
    /// of the last block of each group) and pixel indices.
    pub fn kernel_bytes(&self) -> usize {
        self.layout.code_bytes() + self.layout.index_bytes()
    }

    /// Reads every byte the per-pixel sum reads once and writes every value
    /// of `out` (an image, RGB) once, doing nothing else: the memory floor
    /// of [`Relighter::render_into`] on this machine (`relight --bench`
    /// times it beside the sum). Returns a fold of the bytes read.
    pub fn stream_floor(&self, out: &mut [f32]) -> u64 {
        assert_eq!(
            out.len(),
            self.width * self.height * 3,
            "output buffer size"
        );
        self.layout.stream_floor(out)
    }

    /// Block lanes over real pixels (≥ 1): the share of padding.
    pub fn padding_ratio(&self) -> f64 {
        self.layout.padded_pixels() as f64 / (self.width * self.height).max(1) as f64
    }

    fn check(&self, light: &LightMap, k: usize) -> Result<()> {
        let (n, p) = (self.cells, self.components);
        if k == 0 || k > p {
            return Err(Error::Invalid(format!(
                "{k} components asked for: the model has {p}, use 1 to {p}"
            )));
        }
        if light.cells.len() != n {
            return Err(Error::Invalid(format!(
                "light map has {} cells, the model {n}",
                light.cells.len()
            )));
        }
        if let Some((i, c)) = light.cells.iter().enumerate().find(|(_, c)| {
            !c.iter()
                .all(|v| v.is_finite() && v.abs() <= f32::MAX as f64)
        }) {
            return Err(Error::Invalid(format!(
                "light map cell {i} holds {c:?}, which is not a finite 32-bit number: \
                 lower the light's intensity"
            )));
        }
        Ok(())
    }

    /// `c`, or the error for a frame whose sums overflowed to ±∞ or NaN
    /// (`frame` names it in a batch): such a frame is no picture, and
    /// writing its −∞ and NaN as 0 would give a black one.
    fn checked(&self, c: Clamped, frame: Option<usize>) -> Result<Clamped> {
        if c.non_finite == 0 {
            return Ok(c);
        }
        let which = frame.map_or(String::new(), |i| format!("frame {i}: "));
        Err(Error::Invalid(format!(
            "{which}the relit image overflows 32-bit floats at {} of its {} pixels (±∞ or \
             NaN, which no picture holds): the model relights light of intensity 1 to at most \
             {:.3e}, so light past about {:.1e} can overflow it; lower the light's intensity, \
             or, if the model's numbers are at fault, export or compress it again",
            c.non_finite,
            self.width * self.height,
            self.gain,
            f32::MAX as f64 / self.gain
        )))
    }

    /// Folds raw sums `x` ([k][3], f32) and the mean term into one slot's
    /// eigen-numbers: 8-bit codes are κ = offset + scale·code, so the
    /// offsets go into the constant and the scales into χ.
    fn fold(
        &self,
        slot: usize,
        k: usize,
        mean: [f32; 3],
        x: impl Fn(usize, usize) -> f32,
        chi: &mut [f32],
    ) -> [f32; 3] {
        let mut base = [0.0f32; 3];
        let g = self.slot_cluster[slot] as usize * self.components;
        for ch in 0..3 {
            let mut b = mean[ch] as f64;
            for kk in 0..k {
                let v = x(kk, ch) as f64;
                let v = match &self.dequant {
                    Some((scale, offset)) => {
                        b += offset[g + kk] as f64 * v;
                        v * scale[g + kk] as f64
                    }
                    None => v,
                };
                chi[kk * 3 + ch] = v as f32;
            }
            base[ch] = b as f32;
        }
        base
    }

    fn finish(&self, mut e: EigenNumbers) -> EigenNumbers {
        if self.dequant.is_some() {
            e.quantize();
        }
        e
    }

    /// Eigen-numbers of `light` with the first `k` components (k ≤ P).
    pub fn eigen_numbers(&self, light: &LightMap, k: usize) -> Result<EigenNumbers> {
        let mut e = EigenNumbers {
            k,
            base: Vec::new(),
            chi: Vec::new(),
            chi_q: Vec::new(),
            q_scale: Vec::new(),
        };
        self.eigen_numbers_into(light, k, &mut e)?;
        Ok(e)
    }

    /// [`Relighter::eigen_numbers`] into `e`, reusing its buffers: a frame
    /// loop that keeps one `EigenNumbers` allocates nothing once they have
    /// grown to this model's size.
    pub fn eigen_numbers_into(
        &self,
        light: &LightMap,
        k: usize,
        e: &mut EigenNumbers,
    ) -> Result<()> {
        self.check(light, k)?;
        match &self.rotated {
            Rows::F32(r) => self.eigen_numbers_of(r, light, k, e),
            Rows::F16(r) => self.eigen_numbers_of(r, light, k, e),
        }
        if self.dequant.is_some() {
            e.quantize();
        }
        Ok(())
    }

    /// [`Relighter::eigen_numbers_into`] over the rows `rotated`, before
    /// the 8-bit models' rounding of χ.
    fn eigen_numbers_of<T: RowValue>(
        &self,
        rotated: &[T],
        light: &LightMap,
        k: usize,
        e: &mut EigenNumbers,
    ) {
        let (p, npad) = (self.components, self.npad);
        e.k = k;
        e.base.resize(self.slots, [0.0; 3]);
        e.chi.resize(self.slots * k * 3, 0.0);
        let kernel = self.kernel;
        let planes = self.planes;
        // Per thread: the light map as three padded f32 planes, one after
        // another, and one slot's raw sums [P + 1][3].
        let init = || {
            let mut l = vec![0.0f32; 3 * npad];
            for (i, c) in light.cells.iter().enumerate() {
                for ch in 0..3 {
                    l[ch * npad + i] = c[ch] as f32;
                }
            }
            (l, vec![0.0f32; (p + 1) * 3])
        };
        let rows = (p + 1) * planes * npad;
        e.base
            .par_iter_mut()
            .zip(e.chi.par_chunks_mut(k * 3))
            .zip(rotated.par_chunks(rows))
            .enumerate()
            .with_min_len(4)
            .for_each_init(init, |(l, raw), (s, ((b, c), rot))| {
                if planes == 1 {
                    // One grey row against the three planes.
                    kernel::row_dots(kernel, rot, p + 1, npad, l, raw);
                } else {
                    // Plane c of every coloured row against light plane c:
                    // raw[kk·3 + c], as the rows lie.
                    kernel::coloured_row_dots(kernel, rot, (p + 1) * 3, npad, l, raw);
                }
                let mean = [raw[p * 3], raw[p * 3 + 1], raw[p * 3 + 2]];
                *b = self.fold(s, k, mean, |kk, ch| raw[kk * 3 + ch], c);
            });
    }

    /// Eigen-numbers of a sequence of light maps (a turning environment, a
    /// day of sky) as one matrix product: the rotated components of every
    /// bin in use, (bins·(P+1)) × N, times the light maps, N × 3F.
    pub fn eigen_numbers_batch(&self, lights: &[LightMap], k: usize) -> Result<Vec<EigenNumbers>> {
        for l in lights {
            self.check(l, k)?;
        }
        let (n, p, f) = (self.npad, self.components, lights.len());
        if f == 0 {
            return Ok(Vec::new());
        }
        let cols = 3 * f;
        // B: N × 3F, row-major, column = frame·3 + channel (N padded: the
        // rows past the cells stay 0).
        let mut b = vec![0.0f32; n * cols];
        for (fi, l) in lights.iter().enumerate() {
            for (i, c) in l.cells.iter().enumerate() {
                for ch in 0..3 {
                    b[i * cols + fi * 3 + ch] = c[ch] as f32;
                }
            }
        }
        // Rows of N cells: P + 1 per slot, each a component's plane (3 a
        // component for joint colour, whose plane c is then read in the
        // columns of channel c only).
        let planes = self.planes;
        let rows = (p + 1) * planes;
        // C: (slots·rows) × 3F; the slots split among the threads, each
        // part one sgemm.
        let mut c = vec![0.0f32; self.slots * rows * cols];
        let per = self
            .slots
            .div_ceil(rayon::current_num_threads().max(1) * 4)
            .max(1);
        c.par_chunks_mut(per * rows * cols)
            .enumerate()
            .for_each(|(part, cpart)| {
                let m = cpart.len() / cols;
                let at = part * per * rows * n;
                let widened: Vec<f32>;
                let apart: &[f32] = match &self.rotated {
                    Rows::F32(r) => &r[at..at + m * n],
                    Rows::F16(r) => {
                        widened = r[at..at + m * n].iter().map(|v| v.to_f32()).collect();
                        &widened
                    }
                };
                // SAFETY: A is m × N row-major (apart), B is N × cols
                // row-major (b), C is m × cols row-major (cpart); the slices
                // cover those extents and C aliases neither.
                unsafe {
                    matrixmultiply::sgemm(
                        m,
                        n,
                        cols,
                        1.0,
                        apart.as_ptr(),
                        n as isize,
                        1,
                        b.as_ptr(),
                        cols as isize,
                        1,
                        0.0,
                        cpart.as_mut_ptr(),
                        cols as isize,
                        1,
                    );
                }
            });
        let out = (0..f)
            .into_par_iter()
            .map(|fi| {
                let mut base = vec![[0.0f32; 3]; self.slots];
                let mut chi = vec![0.0f32; self.slots * k * 3];
                for s in 0..self.slots {
                    let at = |row: usize, ch: usize| {
                        let r = row * planes + if planes == 3 { ch } else { 0 };
                        c[(s * rows + r) * cols + fi * 3 + ch]
                    };
                    let mean = [at(p, 0), at(p, 1), at(p, 2)];
                    base[s] = self.fold(s, k, mean, at, &mut chi[s * k * 3..(s + 1) * k * 3]);
                }
                self.finish(EigenNumbers {
                    k,
                    base,
                    chi,
                    chi_q: Vec::new(),
                    q_scale: Vec::new(),
                })
            })
            .collect();
        Ok(out)
    }

    /// The per-pixel sum into `out` (`width × height × 3`, linear RGB).
    /// Blocks of pixels run in parallel; f16 and 8-bit coefficients are
    /// widened in registers (F16C / AVX2 where the CPU has them); nothing
    /// is allocated but one small per-thread buffer.
    /// Negative sums are written as 0 and counted in the result.
    ///
    /// Errors: a sum that overflows f32 (±∞ or NaN; a light far too
    /// bright for the model). The same pass as the clamp finds them, so
    /// the check costs nothing measurable.
    pub fn render_into(&self, e: &EigenNumbers, out: &mut [f32]) -> Result<Clamped> {
        let c = self.render_unchecked(std::slice::from_ref(e), &mut [out])[0];
        self.checked(c, None)
    }

    /// The per-pixel sums of several frames in one pass over the
    /// coefficients: each run of blocks is read once and, while in cache,
    /// summed for every frame. `outs[i]` receives frame `es[i]`. Errors as
    /// [`Relighter::render_into`], naming the frame (its index in `es`).
    pub fn render_batch_into(
        &self,
        es: &[EigenNumbers],
        outs: &mut [&mut [f32]],
    ) -> Result<Vec<Clamped>> {
        let cs = self.render_unchecked(es, outs);
        let many = cs.len() > 1;
        cs.into_iter()
            .enumerate()
            .map(|(i, c)| self.checked(c, many.then_some(i)))
            .collect()
    }

    /// Pixels of the kernel's tiles: [`Relighter::render_span_into`]'s
    /// spans start at a multiple of it (pixels in raster order).
    pub fn span_unit(&self) -> usize {
        self.layout.tile_pixels()
    }

    /// [`Relighter::render_batch_into`] of the pixels `span` (raster
    /// order, pixel x + y·width) only: `outs[i]` receives frame `es[i]`,
    /// `span.len()` × 3 values, pixel `span.start` first; each pixel gets
    /// the value a whole image's render gives it. What relights a big
    /// model a band at a time. `span` starts at a multiple of
    /// [`Relighter::span_unit`] and ends at one or at the last pixel
    /// (else an [`Error::Invalid`]).
    pub fn render_span_into(
        &self,
        es: &[EigenNumbers],
        span: std::ops::Range<usize>,
        outs: &mut [&mut [f32]],
    ) -> Result<Vec<Clamped>> {
        let (unit, npx) = (self.span_unit(), self.width * self.height);
        if !span.start.is_multiple_of(unit)
            || span.start > span.end
            || span.end > npx
            || (!span.end.is_multiple_of(unit) && span.end != npx)
        {
            return Err(Error::Invalid(format!(
                "pixels {}..{} are no span of whole tiles of {unit} pixels (of {npx})",
                span.start, span.end
            )));
        }
        if es.len() != outs.len() || outs.iter().any(|o| o.len() != span.len() * 3) {
            return Err(Error::Invalid(format!(
                "{} frames need as many buffers of {} values",
                es.len(),
                span.len() * 3
            )));
        }
        for e in es {
            assert!(
                e.k >= 1 && e.k <= self.components && e.base.len() == self.slots,
                "eigen-numbers of another model"
            );
        }
        let frames: Vec<Frame<'_>> = es.iter().map(EigenNumbers::frame).collect();
        let cs = self.layout.render_span(self.kernel, &frames, span, outs);
        let many = cs.len() > 1;
        cs.into_iter()
            .enumerate()
            .map(|(i, c)| self.checked(c, many.then_some(i)))
            .collect()
    }

    /// [`Relighter::render_batch_into`] without the overflow check.
    fn render_unchecked(&self, es: &[EigenNumbers], outs: &mut [&mut [f32]]) -> Vec<Clamped> {
        assert_eq!(es.len(), outs.len(), "one output buffer per frame");
        for (e, o) in es.iter().zip(outs.iter()) {
            assert_eq!(o.len(), self.width * self.height * 3, "output buffer size");
            assert!(
                e.k >= 1 && e.k <= self.components && e.base.len() == self.slots,
                "eigen-numbers of another model"
            );
        }
        let frames: Vec<Frame<'_>> = es.iter().map(EigenNumbers::frame).collect();
        self.layout.render(self.kernel, &frames, outs)
    }

    /// Relights a sequence of light maps: eigen-numbers of up to
    /// [`SEQUENCE_FRAMES`] of them at a time as one matrix product (memory:
    /// some 100 kB a frame at P = 25 with 360 angle bins), then the per-pixel
    /// sums `chunk` frames per pass over the coefficients (memory: `chunk`
    /// images; 0 picks [`Relighter::sequence_chunk`]). Every light map is
    /// checked before the first frame. `sink(i, pixels)` receives frame i in
    /// order. Returns the negative sums clamped to 0 over all frames.
    pub fn render_sequence<E: From<Error>>(
        &self,
        lights: &[LightMap],
        k: usize,
        chunk: usize,
        mut sink: impl FnMut(usize, &[f32]) -> std::result::Result<(), E>,
    ) -> std::result::Result<Clamped, E> {
        for l in lights {
            self.check(l, k)?;
        }
        let chunk = if chunk == 0 {
            self.sequence_chunk()
        } else {
            chunk
        };
        let chunk = chunk.min(lights.len()).clamp(1, SEQUENCE_FRAMES);
        let len = self.width * self.height * 3;
        let mut bufs: Vec<Vec<f32>> = (0..chunk).map(|_| vec![0.0f32; len]).collect();
        let mut clamped = Clamped::default();
        for (si, segment) in lights.chunks(SEQUENCE_FRAMES).enumerate() {
            let es = self.eigen_numbers_batch(segment, k)?;
            for (ci, part) in es.chunks(chunk).enumerate() {
                let mut outs: Vec<&mut [f32]> =
                    bufs[..part.len()].iter_mut().map(|b| &mut b[..]).collect();
                let first = si * SEQUENCE_FRAMES + ci * chunk;
                for (j, c) in self
                    .render_unchecked(part, &mut outs)
                    .into_iter()
                    .enumerate()
                {
                    clamped = clamped.merge(self.checked(c, Some(first + j))?);
                }
                for (j, b) in bufs[..part.len()].iter().enumerate() {
                    sink(si * SEQUENCE_FRAMES + ci * chunk + j, b)?;
                }
            }
        }
        Ok(clamped)
    }

    /// Frames per pass that [`Relighter::render_sequence`] uses by default:
    /// 8 for f32/f16 coefficients of 16 MiB or more (reading them is what
    /// costs, so one read serves eight frames), else 1 (the sums cost more
    /// than the reading, and one image's scattered writes stay in cache).
    pub fn sequence_chunk(&self) -> usize {
        if self.dequant.is_none() && self.layout.code_bytes() >= 16 << 20 {
            8
        } else {
            1
        }
    }

    /// Relights into a new image (negative sums written as 0).
    pub fn render(&self, light: &LightMap, k: usize) -> Result<RgbImage> {
        Ok(self.render_clamped(light, k)?.0)
    }

    /// Relights into a new image, with the count of negative sums that
    /// were written as 0.
    pub fn render_clamped(&self, light: &LightMap, k: usize) -> Result<(RgbImage, Clamped)> {
        let e = self.eigen_numbers(light, k)?;
        let mut img = RgbImage::new(self.width, self.height);
        let clamped = self.render_into(&e, &mut img.pixels)?;
        Ok((img, clamped))
    }
}

/// A coded model's codes decoded a row of tiles at a time, as a
/// [`kernel::CoefficientSource`] of runs of pixels in raster order: the
/// rows of tiles a run needs are decoded and kept until a later run no
/// longer needs them, so at most about two rows of tiles are held.
struct PlaneBands<'a> {
    coded: &'a crate::model::CodedPlanes,
    size: (usize, usize),
    planes: usize,
    /// The rows held (from `first_row`, a whole row of tiles) and their codes.
    first_row: usize,
    rows: usize,
    codes: Vec<u8>,
}

impl<'a> PlaneBands<'a> {
    /// The bands of `coded`, the planes of a `w` × `h` model of `planes`
    /// codes a pixel.
    fn new(coded: &'a crate::model::CodedPlanes, (w, h): (usize, usize), planes: usize) -> Self {
        PlaneBands {
            coded,
            size: (w, h),
            planes,
            first_row: 0,
            rows: 0,
            codes: Vec::new(),
        }
    }
}

impl kernel::CoefficientSource<u8> for PlaneBands<'_> {
    fn pixels(&mut self, range: std::ops::Range<usize>, per: usize) -> Result<&[u8]> {
        let ((w, h), planes, tile) = (self.size, self.planes, self.coded.tile.max(1));
        if per != planes || range.end > w * h || range.start > range.end {
            return Err(Error::Invalid(format!(
                "pixels {range:?} of {per} codes from a {w}×{h} model of {planes} planes"
            )));
        }
        if range.is_empty() {
            return Ok(&[]);
        }
        let (first, last) = (range.start / w, (range.end - 1) / w);
        // Rows of tiles before the run's are done with.
        let done = (first / tile * tile)
            .saturating_sub(self.first_row)
            .min(self.rows);
        self.codes.drain(..done * w * planes);
        self.first_row += done;
        self.rows -= done;
        if self.rows == 0 {
            self.first_row = first / tile * tile;
        }
        while self.first_row + self.rows <= last {
            let y0 = self.first_row + self.rows;
            let n = tile.min(h - y0);
            let at = self.codes.len();
            self.codes.resize(at + n * w * planes, 0);
            crate::model::decode_band(
                &self.coded.images,
                (w, h),
                planes,
                tile,
                y0 / tile,
                &mut self.codes[at..],
                "coded planes",
            )?;
            self.rows += n;
        }
        let from = range.start - self.first_row * w;
        Ok(&self.codes[from * planes..(from + range.len()) * planes])
    }
}

/// A model a band of rows at a time ([`ModelRows::rows`], the bands in
/// increasing order): what relights a big model without the layout of
/// every pixel's codes at once. A model whose planes are left coded has
/// them decoded a row of tiles at a time, each once.
pub(crate) struct ModelRows<'a> {
    model: &'a Model,
    planes: Option<PlaneBands<'a>>,
}

impl<'a> ModelRows<'a> {
    /// The bands of `model`.
    pub(crate) fn new(model: &'a Model) -> Self {
        let size = (model.info.width, model.info.height);
        let per = model.coefficients_per_pixel();
        ModelRows {
            model,
            planes: model
                .planes_left_coded()
                .map(|coded| PlaneBands::new(coded, size, per)),
        }
    }

    /// The model of rows `rows` (after the rows asked for before).
    pub(crate) fn rows(&mut self, rows: std::ops::Range<usize>) -> Result<Model> {
        let w = self.model.info.width;
        let per = self.model.coefficients_per_pixel();
        let codes = match &mut self.planes {
            Some(bands) => {
                use kernel::CoefficientSource;
                Some(bands.pixels(rows.start * w..rows.end * w, per)?.to_vec())
            }
            None => None,
        };
        self.model.rows(rows, codes)
    }
}

/// The model of the pixels `picks` (increasing indices) alone, in one row
/// ([`Model::picked`]); a model whose planes are left coded has them
/// decoded a row of tiles at a time for the picked pixels' codes.
pub(crate) fn picked_model(model: &Model, picks: &[usize]) -> Result<Model> {
    let npx = model.info.width * model.info.height;
    if picks.windows(2).any(|w| w[0] >= w[1]) || picks.last().is_some_and(|&p| p >= npx) {
        return Err(Error::Invalid(format!(
            "picked pixels must be increasing indices below {npx}"
        )));
    }
    let Some(coded) = model.planes_left_coded() else {
        return Ok(model.picked(picks));
    };
    let (w, h) = (model.info.width, model.info.height);
    let per = model.coefficients_per_pixel();
    let mut bands = PlaneBands::new(coded, (w, h), per);
    let tile = coded.tile.max(1);
    let mut codes = Vec::with_capacity(picks.len() * per);
    let mut next = 0;
    for y0 in (0..h).step_by(tile) {
        let range = y0 * w..(y0 + tile).min(h) * w;
        let end = next + picks[next..].partition_point(|&p| p < range.end);
        if end == next {
            continue;
        }
        let band = kernel::CoefficientSource::pixels(&mut bands, range.clone(), per)?;
        for &p in &picks[next..end] {
            let at = (p - range.start) * per;
            codes.extend_from_slice(&band[at..at + per]);
        }
        next = end;
    }
    model.picked_with_codes(picks, codes)
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::image::Encoding;
    use crate::model::Interpolation;
    use crate::model::grid::{HemisphereGrid, Projection};
    use crate::model::rotation::{AngleBins, RotationTable};
    use crate::model::tests::{clustered, tiny_model};
    use crate::model::{Alignment, BasisKind, ColorBasis, ModelInfo, Quantization};

    #[test]
    fn a_relighter_lays_out_codes_left_in_their_planes_as_the_decoded_ones() {
        let dir = tempfile::tempdir().unwrap();
        // 130 × 90 in tiles of 16: the kernel's tiles (two or more) each
        // span several rows of plane tiles, which end mid-tile.
        let (w, h, tile) = (130, 90, 16);
        for (joint, k) in [(false, 1), (true, 3)] {
            let mut m = crate::model::tests::uniform_model(w, h, joint, k);
            m.code_planes(90).unwrap();
            crate::model::tests::retile(&mut m, tile, 90);
            let path = dir.path().join(format!("tiled-{joint}-{k}.safetensors"));
            m.save(&path).unwrap();
            // The codes the tiles decode to, as a load gives them, and the
            // planes left coded.
            let whole = Model::load(&path).unwrap();
            let left = Model::load_planes_coded(&path).unwrap();
            assert!(left.coefficients.is_empty());
            let grid = whole.grid().unwrap();
            let mut light = LightMap::zero(grid.len());
            light.add_directional(&grid, [0.3, -0.2, 0.9], [1.0; 3], 0.0);
            let p = whole.info.components;
            let want = Relighter::new(&whole).unwrap().render(&light, p).unwrap();
            let got = Relighter::new(&left).unwrap().render(&light, p).unwrap();
            assert!(got.pixels == want.pixels, "joint {joint}, K = {k}");
            // Picked pixels relit alone, and bands of rows, get the whole
            // image's values, their codes held or read from the planes.
            let picks: Vec<usize> = (0..w * h).step_by(37).chain([w * h - 1]).collect();
            for from in [&whole, &left] {
                let picked = picked_model(from, &picks).unwrap();
                assert_eq!((picked.info.width, picked.info.height), (picks.len(), 1));
                let alone = Relighter::new(&picked).unwrap().render(&light, p).unwrap();
                for (i, &at) in picks.iter().enumerate() {
                    assert_eq!(
                        alone.pixels[i * 3..i * 3 + 3],
                        want.pixels[at * 3..at * 3 + 3],
                        "pixel {at}, joint {joint}, K = {k}"
                    );
                }
                let mut rows = ModelRows::new(from);
                for y0 in (0..h).step_by(tile) {
                    let y1 = (y0 + tile).min(h);
                    let band = rows.rows(y0..y1).unwrap();
                    let got = Relighter::new(&band).unwrap().render(&light, p).unwrap();
                    assert!(
                        got.pixels == want.pixels[y0 * w * 3..y1 * w * 3],
                        "rows {y0}..{y1}"
                    );
                }
            }
            assert!(picked_model(&whole, &[5, 5]).is_err());
            assert!(picked_model(&whole, &[w * h]).is_err());
            // Without its planes, a model without codes is refused.
            let mut bare = left.clone();
            bare.coded = None;
            assert!(Relighter::new(&bare).is_err());
        }
    }

    /// How far a relit legacy model may lie from its own basis spread over
    /// the cells: the f16 rounding of its rotated components (2⁻¹¹ of a
    /// value, summed over the cells; a sixteenth of an 8-bit step).
    const LEGACY_SPREAD_TOLERANCE: f64 = 2.5e-4;

    /// Relights `model` under a unit directional light from each of `dirs`
    /// and returns the largest differences, over pixels and channels, of the
    /// relit value from (a) `truth` interpolated over the cells as the light
    /// map spreads the light, (b) `truth` at the light itself (negative
    /// values clamped to 0, as the relighter writes them).
    /// (a) is within [`LEGACY_SPREAD_TOLERANCE`]: the relighter holds an 8-bit
    /// model's rotated components in f16.
    fn legacy_relight_errors(
        model: &Model,
        dirs: &[[f64; 3]],
        truth: impl Fn(usize, [f64; 3]) -> [f64; 3],
    ) -> (f64, f64) {
        let grid = model.grid().unwrap();
        let r = Relighter::new(model).unwrap();
        let (mut spread, mut direct) = (0.0f64, 0.0f64);
        let npx = model.info.width * model.info.height;
        for &l in dirs {
            let mut map = LightMap::zero(grid.len());
            map.add_directional(&grid, l, [1.0; 3], 0.0);
            let img = r.render(&map, model.info.components).unwrap();
            let weights = grid.interpolate(l);
            for px in 0..npx {
                let at_light = truth(px, l);
                let mut interpolated = [0.0; 3];
                for &(c, w) in &weights {
                    let v = truth(px, grid.cells()[c].direction);
                    for ch in 0..3 {
                        interpolated[ch] += w * v[ch];
                    }
                }
                for ch in 0..3 {
                    let got = img.pixels[px * 3 + ch] as f64;
                    spread = spread.max((got - interpolated[ch].max(0.0)).abs());
                    direct = direct.max((got - at_light[ch].max(0.0)).abs());
                }
            }
        }
        (spread, direct)
    }

    /// Legacy files (`.ptm` RGB and LRGB, HSH `.rti` of 4, 9 and 16 terms)
    /// relight as RTIViewer shows them: within the spread of the light over
    /// the cells, and within half an 8-bit step of the value at the light.
    #[test]
    fn legacy_models_relight_as_rtiviewer_shows() {
        use crate::model::legacy::tests::{H, W, hsh_values, lights, ptm_values};
        use crate::model::legacy::{HshRti, LEGACY_Q, Ptm};
        let ptm = Ptm::rgb_from_values(W, H, &ptm_values(3)).unwrap();
        let model = ptm.to_model(LEGACY_Q, Projection::Equidistant).unwrap();
        let (spread, direct) =
            legacy_relight_errors(&model, &lights(10.0), |px, l| ptm.value(px, l));
        eprintln!("PTM RGB: relit vs spread {spread:.2e}, vs at the light {direct:.2e} (10°+)");
        assert!(spread < LEGACY_SPREAD_TOLERANCE, "{spread}");
        assert!(direct < 0.5 / 255.0, "{direct}");
        let (_, grazing) = legacy_relight_errors(&model, &lights(2.0), |px, l| ptm.value(px, l));
        eprintln!("PTM RGB: relit vs at the light {grazing:.2e} (2°+)");
        assert!(grazing < 2.0 / 255.0, "{grazing}");
        let rgb: Vec<u8> = (0..W * H * 3).map(|i| (40 + i * 37 % 215) as u8).collect();
        let ptm = Ptm::lrgb_from_values(W, H, &ptm_values(1), &rgb).unwrap();
        let model = ptm.to_model(LEGACY_Q, Projection::Equidistant).unwrap();
        let (spread, direct) =
            legacy_relight_errors(&model, &lights(10.0), |px, l| ptm.value(px, l));
        eprintln!("PTM LRGB: relit vs spread {spread:.2e}, vs at the light {direct:.2e} (10°+)");
        assert!(spread < LEGACY_SPREAD_TOLERANCE, "{spread}");
        assert!(direct < 0.5 / 255.0, "{direct}");
        for terms in [4, 9, 16] {
            let hsh = HshRti::from_values(W, H, terms, &hsh_values(terms)).unwrap();
            let model = hsh.to_model(LEGACY_Q, Projection::Equidistant).unwrap();
            // The spread comparison includes cells beyond RTIViewer's clamp,
            // so it checks the reordering, signs and clamp at once.
            let (spread, direct) =
                legacy_relight_errors(&model, &lights(10.0), |px, l| hsh.value(px, l));
            eprintln!(
                "HSH {terms}: relit vs spread {spread:.2e}, vs at the light {direct:.2e} (10°+)"
            );
            assert!(spread < LEGACY_SPREAD_TOLERANCE, "{terms} terms: {spread}");
            assert!(direct < 0.5 / 255.0, "{terms} terms: {direct}");
            let (spread, _) = legacy_relight_errors(&model, &lights(1.0), |px, l| hsh.value(px, l));
            assert!(
                spread < LEGACY_SPREAD_TOLERANCE,
                "{terms} terms near the horizon: {spread}"
            );
        }
    }

    /// The bound holds every relit value under unit lights (a distant light
    /// on each cell, of either sign), for every quantisation and alignment,
    /// clustered too; and it is within a small factor of the worst of them.
    #[test]
    fn the_response_bound_holds_every_unit_light() {
        use crate::synthesis::light::LightMap;
        for q in [Quantization::F32, Quantization::F16, Quantization::U8] {
            for a in [Alignment::None, Alignment::MajorAxis] {
                for m in [tiny_model(q, a), clustered(&tiny_model(q, a), 2)] {
                    let b = m.check_response().unwrap();
                    let r = Relighter::new(&m).unwrap();
                    let n = m.covered.len();
                    let mut worst = 0.0f64;
                    for cell in 0..n {
                        for sign in [1.0, -1.0] {
                            let mut l = LightMap::zero(n);
                            l.cells[cell] = [sign; 3];
                            // Unclamped: the kernel's clamp hides negatives.
                            let e = r.eigen_numbers(&l, m.info.components).unwrap();
                            let mut px = vec![0.0f32; m.info.width * m.info.height * 3];
                            r.render_into(&e, &mut px).unwrap();
                            worst = px.iter().fold(worst, |w, &v| w.max(v.abs() as f64));
                        }
                    }
                    let what = format!("{q:?} {a:?} K={}", m.clusters());
                    assert!(
                        worst <= b.value * (1.0 + 1e-3),
                        "{what}: {worst} > {}",
                        b.value
                    );
                    assert!(worst * 40.0 > b.value, "{what}: {worst} ≪ {}", b.value);
                }
            }
        }
    }

    /// Finite scales, offsets, coefficients or bases that relight past the
    /// f32 range are refused when the file is read, naming the component;
    /// just inside the range they are not.
    #[test]
    fn numbers_that_relight_past_f32_are_refused_on_load() {
        use crate::model::Coefficients;
        use std::path::Path;
        let path = Path::new("big.safetensors");
        let refuse = |m: &Model, words: &[&str]| {
            let e = Model::from_bytes(&m.to_bytes().unwrap(), path)
                .unwrap_err()
                .to_string();
            for w in [
                "big.safetensors",
                "overflow",
                "compress the photographs again",
            ]
            .iter()
            .chain(words)
            {
                assert!(e.contains(w), "{e:?} lacks {w:?}");
            }
            assert!(Relighter::new(m).is_err());
        };
        // The basis rows' norms are about 0.2: 255·|scale| + |offset| past
        // some 1.6e39 overflows.
        for (scale, offset) in [(-3e38f32, 0.0f32), (3e38, 0.0), (1e37, -3e38), (1e37, 0.0)] {
            let mut m = tiny_model(Quantization::U8, Alignment::MajorAxis);
            if let Coefficients::U8 {
                scale: s,
                offset: o,
                ..
            } = &mut m.coefficients
            {
                s[2] = scale;
                o[2] = offset;
            }
            refuse(&m, &["component 2", &format!("scale {scale:e}")]);
        }
        let mut m = tiny_model(Quantization::U8, Alignment::None);
        if let Coefficients::U8 { scale, .. } = &mut m.coefficients {
            // 255 × 1e35 × the basis norm stays below 3.4e38.
            scale[1] = 1e35;
        }
        let back = Model::from_bytes(&m.to_bytes().unwrap(), path).unwrap();
        assert!(back.check_response().unwrap().value < f32::MAX as f64);
        // f32 coefficients and bases: the largest value of each counts.
        let mut m = tiny_model(Quantization::F32, Alignment::None);
        let n = m.covered.len();
        if let Coefficients::F32(v) = &mut m.coefficients {
            v[7] = -3e38;
        }
        // Alone, 3e38 over a row of norm 0.2 fits; over a row ten times
        // longer it does not.
        assert!(m.check_response().is_ok());
        m.basis[3 * n..4 * n].iter_mut().for_each(|v| *v *= 10.0);
        refuse(&m, &["component 3", "coefficients reach 3.000e38"]);
        let mut m = tiny_model(Quantization::F16, Alignment::MajorAxis);
        m.basis[n + 4] = -3e38;
        m.basis[n + 5] = 3e38;
        refuse(&m, &["component 1"]);
    }

    /// A model of `w × h` pixels with P = `p`, pseudo-random coefficients
    /// and (aligned) bins that come in runs, noise and one big region, so
    /// groups are both contiguous and scattered and the image spans tiles.
    pub(crate) fn synthetic(w: usize, h: usize, p: usize, q: Quantization, aligned: bool) -> Model {
        synthetic_in(w, h, p, q, aligned, ColorBasis::PerChannel)
    }

    /// [`synthetic`] with a colour basis.
    pub(crate) fn synthetic_in(
        w: usize,
        h: usize,
        p: usize,
        q: Quantization,
        aligned: bool,
        color: ColorBasis,
    ) -> Model {
        let grid = HemisphereGrid::new(7, Projection::Equidistant).unwrap();
        let n = grid.len();
        let (d, sets) = (color.planes() * n, color.sets());
        let mut state = 0x9e37_79b9_7f4a_7c15u64;
        let mut next = move || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            (state >> 11) as f64 / (1u64 << 53) as f64
        };
        let basis: Vec<f32> = (0..p * d).map(|_| next() as f32 - 0.5).collect();
        let values: Vec<f32> = (0..w * h * sets * p)
            .map(|_| (next() as f32 - 0.3) * 2.0)
            .collect();
        let bins = 360;
        let angle_bins = if aligned {
            (0..w * h)
                .map(|i| {
                    let (x, y) = (i % w, i / w);
                    if x < w / 3 {
                        7
                    } else if y % 3 == 0 {
                        ((x / 5) % bins) as u16
                    } else {
                        (next() * bins as f64) as u16 % bins as u16
                    }
                })
                .collect()
        } else {
            Vec::new()
        };
        Model {
            info: ModelInfo {
                width: w,
                height: h,
                q: 7,
                projection: Projection::Equidistant,
                components: p,
                color,
                alignment: if aligned {
                    Alignment::MajorAxis
                } else {
                    Alignment::None
                },
                angle_bins: if aligned { bins } else { 1 },
                threshold: 0.5,
                centred: true,
                interpolation: Interpolation::Direct,
                interpolation_space: crate::model::InterpolationSpace::Linear,
                input_encoding: Encoding::Linear,
                lights: n,
                energy: vec![0.0; p],
                basis_kind: BasisKind::Pca,
                selection: None,
                clusters: 1,
            },
            basis,
            mean: Some((0..d).map(|i| 0.1 + 0.01 * (i % 50) as f32).collect()),
            coefficients: Coefficients::quantize(values, p, q),
            angle_bins,
            cluster: Vec::new(),
            covered: vec![true; n],
            coded: None,
        }
    }

    #[test]
    fn sequences_longer_than_one_batch_keep_their_order() {
        let m = synthetic(9, 7, 3, Quantization::F32, true);
        let r = Relighter::new(&m).unwrap();
        let n = m.info.lights;
        let maps: Vec<_> = (0..SEQUENCE_FRAMES + 3)
            .map(|i| light(n, i as f64 * 0.01))
            .collect();
        let mut seen = Vec::new();
        r.render_sequence(&maps, 3, 4, |i, px| -> Result<()> {
            let mut one = vec![0.0; px.len()];
            r.render_into(&r.eigen_numbers(&maps[i], 3).unwrap(), &mut one)
                .unwrap();
            assert_close(px, &one, &format!("frame {i}"));
            seen.push(i);
            Ok(())
        })
        .unwrap();
        assert_eq!(seen, (0..maps.len()).collect::<Vec<_>>());
        // A bad map anywhere is refused before any frame is made.
        let mut bad = maps.clone();
        bad[SEQUENCE_FRAMES + 1] = light(n - 1, 0.0);
        let mut frames = 0;
        let e = r.render_sequence(&bad, 3, 0, |_, _| -> Result<()> {
            frames += 1;
            Ok(())
        });
        assert!(e.is_err());
        assert_eq!(frames, 0);
    }

    pub(crate) fn light(n: usize, seed: f64) -> LightMap {
        LightMap {
            cells: (0..n)
                .map(|i| {
                    let t = i as f64 * 0.7 + seed;
                    [1.0 + t.sin(), 0.5 + 0.5 * t.cos(), (0.3 * t).sin().abs()]
                })
                .collect(),
        }
    }

    /// The relit image straight from the definition, in f64.
    pub(crate) fn reference(model: &Model, light: &LightMap, k: usize) -> Vec<f32> {
        let mut out = reference_unclamped(model, light, k);
        out.iter_mut().for_each(|v| *v = v.max(0.0));
        out
    }

    /// The pixels with a negative channel in an unclamped relight, and the least value.
    pub(crate) fn negatives(raw: &[f32]) -> (usize, f32) {
        let pixels = raw
            .chunks_exact(3)
            .filter(|p| p.iter().any(|&v| v < 0.0))
            .count();
        (pixels, raw.iter().fold(0.0f32, |m, &v| m.min(v)))
    }

    /// [`reference`] before the clamp of negative values, with the rotated
    /// components of 8-bit models rounded to f16 as the relighter holds them.
    pub(crate) fn reference_unclamped(model: &Model, light: &LightMap, k: usize) -> Vec<f32> {
        let half_rows = matches!(model.coefficients, Coefficients::U8 { .. });
        reference_with_rows(model, light, k, half_rows)
    }

    /// The unclamped relit image from the definition, the rotated components
    /// rounded to f16 (`half_rows`) or not.
    fn reference_with_rows(model: &Model, light: &LightMap, k: usize, half_rows: bool) -> Vec<f32> {
        let grid = model.grid().unwrap();
        let n = grid.len();
        let p = model.info.components;
        let rot = RotationTable::new(&grid, AngleBins(model.info.angle_bins.max(1)));
        let kappa = model.coefficients_f32();
        let joint = model.info.color == ColorBasis::Joint;
        let d = model.component_len();
        let bins = model.pixel_bins();
        let clusters = model.pixel_clusters();
        type Entry = (Vec<[f64; 3]>, [f64; 3]);
        let mut cache: std::collections::HashMap<(u16, u16), Entry> = Default::default();
        let mut out = vec![0.0f32; bins.len() * 3];
        for (px, (&b, &cl)) in bins.iter().zip(&clusters).enumerate() {
            let cl = cl as usize;
            let basis = &model.basis[cl * p * d..(cl + 1) * p * d];
            let mean = &model.mean.as_ref().unwrap()[cl * d..(cl + 1) * d];
            let (chi, base) = cache.entry((cl as u16, b)).or_insert_with(|| {
                // Channel ch of a component: its one grey plane, or plane ch.
                let dot = |v: &[f32]| {
                    let mut s = [0.0f64; 3];
                    for ch in 0..3 {
                        let plane = if joint { &v[ch * n..(ch + 1) * n] } else { v };
                        let mut r = vec![0.0f32; n];
                        if model.angle_bins.is_empty() {
                            r.copy_from_slice(plane);
                        } else {
                            rot.forward(b as usize).apply(plane, &mut r);
                        }
                        if half_rows {
                            // The relighter's rows of an 8-bit model.
                            r.iter_mut().for_each(|v| *v = f16::from_f32(*v).to_f32());
                        }
                        for (x, l) in r.iter().zip(&light.cells) {
                            s[ch] += *x as f64 * l[ch];
                        }
                    }
                    s
                };
                let chi = (0..p).map(|kk| dot(&basis[kk * d..(kk + 1) * d])).collect();
                let base = dot(mean);
                (chi, base)
            });
            for ch in 0..3 {
                let mut s = base[ch];
                for kk in 0..k {
                    let at = if joint { px * p } else { (px * 3 + ch) * p };
                    s += kappa[at + kk] as f64 * chi[kk][ch];
                }
                out[px * 3 + ch] = s as f32;
            }
        }
        out
    }

    /// What holding an 8-bit model's rotated components in f16 costs: the
    /// relighter's images against the definition with f32 components, next
    /// to what the 8-bit codes themselves cost (the same model with its
    /// coefficients unquantised).
    #[test]
    fn half_rows_of_8_bit_models_cost_far_less_than_their_codes() {
        let rms = |a: &[f32], b: &[f32]| {
            let s: f64 = a
                .iter()
                .zip(b)
                .map(|(&x, &y)| (x as f64 - y as f64).powi(2))
                .sum();
            (s / a.len() as f64).sqrt()
        };
        for (aligned, color) in [
            (false, ColorBasis::PerChannel),
            (true, ColorBasis::PerChannel),
            (true, ColorBasis::Joint),
        ] {
            let codes = synthetic_in(45, 31, 6, Quantization::U8, aligned, color);
            let floats = synthetic_in(45, 31, 6, Quantization::F32, aligned, color);
            let light = light(codes.grid().unwrap().len(), 0.4);
            let mut got = vec![0.0f32; 45 * 31 * 3];
            let r = Relighter::new(&codes).unwrap();
            let e = r.eigen_numbers(&light, 6).unwrap();
            r.render_into(&e, &mut got).unwrap();
            // Both references clamped as the relighter clamps.
            let clamped = |m: &Model| -> Vec<f32> {
                let mut v = reference_with_rows(m, &light, 6, false);
                v.iter_mut().for_each(|x| *x = x.max(0.0));
                v
            };
            let exact = clamped(&codes);
            let of_rows = rms(&got, &exact);
            let of_codes = rms(&exact, &clamped(&floats));
            // Random bases are the worst case (their χ are sums of random
            // signs, so the rows' rounding is large beside them): 9× here.
            assert!(
                of_rows * 5.0 < of_codes,
                "aligned={aligned} {color:?}: rows {of_rows}, codes {of_codes}"
            );
        }
    }

    pub(crate) fn assert_close(a: &[f32], b: &[f32], what: &str) {
        assert_within(a, b, 0.0, what)
    }

    /// |a − b| ≤ 2e-5·max|b| + `extra` everywhere.
    pub(crate) fn assert_within(a: &[f32], b: &[f32], extra: f64, what: &str) {
        assert_eq!(a.len(), b.len());
        let scale = b.iter().fold(1e-3f32, |m, v| m.max(v.abs()));
        for (i, (x, y)) in a.iter().zip(b).enumerate() {
            assert!(
                ((x - y).abs() as f64) <= 2e-5 * scale as f64 + 1e-6 + extra,
                "{what}: value {i}: {x} vs {y} (scale {scale}, extra {extra})"
            );
        }
    }

    /// What rounding χ to 16 bits may add for 8-bit models: half a step
    /// per code unit, the step being max|χ·scale| / 32767.
    pub(crate) fn u8_allowance(m: &Model, e: &EigenNumbers) -> f64 {
        if !matches!(m.coefficients, Coefficients::U8 { .. }) {
            return 0.0;
        }
        let big = e.chi.iter().fold(0.0f32, |a, v| a.max(v.abs())) as f64;
        e.k as f64 * 255.0 * big / 32767.0 * 0.5
    }

    pub(crate) fn models() -> Vec<(String, Model)> {
        let mut v = Vec::new();
        for q in [Quantization::F32, Quantization::F16, Quantization::U8] {
            for a in [Alignment::None, Alignment::MajorAxis] {
                v.push((format!("tiny {q:?} {a:?}"), tiny_model(q, a)));
            }
            for aligned in [false, true] {
                // More than one tile (TILE pixels), P odd.
                v.push((
                    format!("synthetic {q:?} aligned={aligned}"),
                    synthetic(331, 203, 5, q, aligned),
                ));
                v.push((
                    format!("synthetic P=6 {q:?} aligned={aligned}"),
                    synthetic(45, 31, 6, q, aligned),
                ));
                // Joint colour: one coefficient set, coloured components.
                v.push((
                    format!("joint P=7 {q:?} aligned={aligned}"),
                    synthetic_in(97, 71, 7, q, aligned, ColorBasis::Joint),
                ));
                // Clustered: a basis, mean and 8-bit range per cluster;
                // slots are (cluster, bin) pairs.
                v.push((
                    format!("clustered K=5 P=5 {q:?} aligned={aligned}"),
                    clustered(&synthetic(97, 71, 5, q, aligned), 5),
                ));
                v.push((
                    format!("clustered K=3 joint P=6 {q:?} aligned={aligned}"),
                    clustered(&synthetic_in(45, 31, 6, q, aligned, ColorBasis::Joint), 3),
                ));
            }
        }
        v
    }

    /// A per-channel model as the joint colour model it equals: component
    /// (k, c) is φ_k in plane c and zero elsewhere, κ(k, c) its coefficient.
    fn as_joint(m: &Model) -> Model {
        let (n, p) = (m.covered.len(), m.info.components);
        let kappa = m.coefficients.to_f32(p);
        let mut basis = vec![0.0f32; 3 * p * 3 * n];
        for k in 0..p {
            for c in 0..3 {
                let row = &mut basis[(c * p + k) * 3 * n..(c * p + k + 1) * 3 * n];
                row[c * n..(c + 1) * n].copy_from_slice(&m.basis[k * n..(k + 1) * n]);
            }
        }
        let mut j = m.clone();
        j.info.color = ColorBasis::Joint;
        j.info.components = 3 * p;
        j.info.energy = vec![0.0; 3 * p];
        j.basis = basis;
        j.mean = m.mean.as_ref().map(|mu| mu.repeat(3));
        // [pixel][3][P] is [pixel][(c, k)] already.
        j.coefficients = Coefficients::F32(kappa);
        j
    }

    #[test]
    fn spans_relight_as_the_whole_image() {
        for (name, m) in models() {
            let n = m.covered.len();
            let maps: Vec<LightMap> = (0..2).map(|i| light(n, 0.3 + i as f64)).collect();
            let r = Relighter::new(&m).unwrap();
            let k = m.info.components;
            let es: Vec<EigenNumbers> = maps
                .iter()
                .map(|l| r.eigen_numbers(l, k).unwrap())
                .collect();
            let npx = m.info.width * m.info.height;
            let whole: Vec<Vec<f32>> = es
                .iter()
                .map(|e| {
                    let mut o = vec![0.0; npx * 3];
                    r.render_into(e, &mut o).unwrap();
                    o
                })
                .collect();
            // Spans of one and of two tiles, to the last pixel.
            let unit = r.span_unit();
            for step in [unit, 2 * unit] {
                for s0 in (0..npx).step_by(step) {
                    let span = s0..(s0 + step).min(npx);
                    let mut bufs = vec![vec![0.0f32; span.len() * 3]; es.len()];
                    let mut outs: Vec<&mut [f32]> = bufs.iter_mut().map(|b| &mut b[..]).collect();
                    r.render_span_into(&es, span.clone(), &mut outs).unwrap();
                    for (b, w) in bufs.iter().zip(&whole) {
                        assert_eq!(&b[..], &w[span.start * 3..span.end * 3], "{name} {span:?}");
                    }
                }
            }
            // A span that is not whole tiles is refused.
            if npx > 1 {
                let mut b = [0.0f32; 3];
                assert!(
                    r.render_span_into(&es[..1], 1..2, &mut [&mut b[..]])
                        .is_err()
                );
            }
        }
    }

    #[test]
    fn joint_and_per_channel_models_relight_alike() {
        for aligned in [false, true] {
            let m = synthetic(41, 23, 4, Quantization::F32, aligned);
            let j = as_joint(&m);
            let back = Model::from_bytes(&j.to_bytes().unwrap(), "j".as_ref()).unwrap();
            assert_eq!(back, j);
            let map = light(m.covered.len(), 0.9);
            let a = Relighter::new(&m).unwrap().render(&map, 4).unwrap();
            let b = Relighter::new(&j).unwrap().render(&map, 12).unwrap();
            assert_close(&b.pixels, &a.pixels, &format!("aligned={aligned}"));
            assert_eq!(j.bytes_per_pixel(), m.bytes_per_pixel());
        }
    }

    #[test]
    fn batch_matches_frame_by_frame() {
        for (name, m) in models().into_iter().step_by(2) {
            let n = m.covered.len();
            let maps: Vec<LightMap> = (0..5).map(|i| light(n, i as f64)).collect();
            let r = Relighter::new(&m).unwrap();
            let k = m.info.components;
            let batch = r.eigen_numbers_batch(&maps, k).unwrap();
            let mut seen = 0;
            r.render_sequence(&maps, k, 2, |i, px| -> Result<()> {
                let single = r.eigen_numbers(&maps[i], k).unwrap();
                assert_eq!(single.k, batch[i].k);
                assert_close(&batch[i].chi, &single.chi, &format!("{name} χ {i}"));
                assert_close(
                    &batch[i].base.concat(),
                    &single.base.concat(),
                    &format!("{name} base {i}"),
                );
                let mut one = vec![0.0; px.len()];
                r.render_into(&single, &mut one).unwrap();
                let extra = 2.0 * u8_allowance(&m, &single);
                assert_within(px, &one, extra, &format!("{name} frame {i}"));
                seen += 1;
                Ok(())
            })
            .unwrap();
            assert_eq!(seen, maps.len());
        }
    }

    #[test]
    fn clustered_slots_are_cluster_bin_pairs() {
        let m = synthetic(40, 20, 4, Quantization::U8, true);
        let c = clustered(&m, 4);
        let pairs: std::collections::HashSet<(u16, u16)> = c
            .cluster
            .iter()
            .copied()
            .zip(c.angle_bins.iter().copied())
            .collect();
        let r = Relighter::new(&c).unwrap();
        assert_eq!(r.bins_used(), pairs.len());
        assert!(r.bins_used() > Relighter::new(&m).unwrap().bins_used());
        // A cluster id past K, or a basis of the wrong size, is an error.
        let mut bad = c.clone();
        bad.cluster[3] = 4;
        assert!(Relighter::new(&bad).is_err());
        let mut bad = c.clone();
        bad.info.clusters = 5;
        assert!(Relighter::new(&bad).is_err());
    }

    /// Sums that overflow f32, of either sign, are errors (never a picture
    /// of zeros), for every code type and kernel path, frame by frame and
    /// in sequences (which name the frame and stop there); light maps that
    /// are not finite f32 numbers are refused before any work.
    #[test]
    fn overflowing_frames_are_errors_of_either_sign() {
        for q in [Quantization::F32, Quantization::F16, Quantization::U8] {
            let m = synthetic(45, 31, 5, q, true);
            let n = m.covered.len();
            for kernel in [Kernel::Scalar, Kernel::Avx2, Kernel::Vnni] {
                if !kernel.available() {
                    continue;
                }
                let r = Relighter::new(&m).unwrap().with_kernel(kernel);
                assert!(r.render(&light(n, 0.2), 5).is_ok());
                for sign in [1.0, -1.0] {
                    // Cells of up to 2e38: the mean term alone passes f32.
                    let mut big = light(n, 0.2);
                    big.cells
                        .iter_mut()
                        .for_each(|c| c.iter_mut().for_each(|v| *v *= sign * 1e38));
                    let what = format!("{q:?} {kernel:?} sign {sign}");
                    let e = r.render(&big, 5).unwrap_err().to_string();
                    assert!(e.contains("overflows 32-bit floats at"), "{what}: {e}");
                    let maps = vec![light(n, 0.1), big, light(n, 0.3)];
                    let mut seen = Vec::new();
                    let e = r
                        .render_sequence(&maps, 5, 1, |i, _| -> Result<()> {
                            seen.push(i);
                            Ok(())
                        })
                        .unwrap_err()
                        .to_string();
                    assert!(e.starts_with("frame 1: "), "{what}: {e}");
                    assert_eq!(seen, vec![0], "{what}");
                    let es = r.eigen_numbers_batch(&maps, 5).unwrap();
                    let mut bufs = vec![vec![0.0f32; 45 * 31 * 3]; 3];
                    let mut outs: Vec<&mut [f32]> = bufs.iter_mut().map(|b| &mut b[..]).collect();
                    let e = r.render_batch_into(&es, &mut outs).unwrap_err().to_string();
                    assert!(e.starts_with("frame 1: "), "{what}: {e}");
                }
            }
        }
        let m = synthetic(9, 7, 3, Quantization::U8, false);
        let r = Relighter::new(&m).unwrap();
        for bad in [f64::NAN, f64::INFINITY, -1e39] {
            let mut l = light(m.covered.len(), 0.0);
            l.cells[3][1] = bad;
            let e = r.eigen_numbers(&l, 3).unwrap_err().to_string();
            assert!(e.contains("light map cell 3 "), "{e}");
            assert!(r.eigen_numbers_batch(&[l], 3).is_err());
        }
    }

    #[test]
    fn bad_components_and_light_maps_are_errors() {
        let m = tiny_model(Quantization::F16, Alignment::MajorAxis);
        let r = Relighter::new(&m).unwrap();
        let n = m.covered.len();
        assert!(r.eigen_numbers(&light(n, 0.0), 0).is_err());
        assert!(r.eigen_numbers(&light(n, 0.0), 5).is_err());
        assert!(r.eigen_numbers(&light(n + 1, 0.0), 2).is_err());
        assert!(r.eigen_numbers_batch(&[light(n + 1, 0.0)], 2).is_err());
        assert!(r.eigen_numbers_batch(&[], 2).unwrap().is_empty());
    }
}
