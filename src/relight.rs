//! The paper's synthesis phase: light map → eigen-numbers → image.
//!
//! Eigen-numbers χ(k, θ, c) = Σ_cells φ(k, θ)·Lmap_c, with φ(k, θ) the k-th
//! eigencomponent rotated to angle bin θ, and the mean term
//! m(θ, c) = Σ_cells μ(θ)·Lmap_c. A pixel with bin θ and coefficients κ then
//! costs P multiply-adds per colour plane: C = m(θ) + Σ_k κ_k χ(k, θ).
//! The rotated components are precomputed once per model for the bins in
//! use; each frame recomputes only χ, and the per-pixel sum writes into a
//! caller's buffer without allocating.

use crate::align::{AngleBins, RotationTable};
use crate::dataset::Dataset;
use crate::field::CellSampling;
use crate::imageio::RgbImage;
use crate::light::LightMap;
use crate::model::{Coefficients, Model};
use crate::progress::Progress;
use crate::{Error, Result};
use half::f16;
use rayon::prelude::*;

/// Coefficients as the kernel reads them.
#[derive(Debug, Clone)]
enum Store {
    F32(Vec<f32>),
    F16(Vec<f16>),
    U8 {
        codes: Vec<u8>,
        scale: Vec<f32>,
        offset: Vec<f32>,
    },
}

/// A model made ready for relighting.
#[derive(Debug, Clone)]
pub struct Relighter {
    width: usize,
    height: usize,
    cells: usize,
    components: usize,
    /// Per pixel, its slot in the used-bin tables.
    pixel_slot: Vec<u16>,
    /// Per used bin: the P rotated components (P × N), then the rotated mean (N).
    rotated: Vec<Vec<f32>>,
    store: Store,
}

/// Eigen-numbers of one light map: per used bin and channel, the constant
/// term and the K factors the coefficients multiply.
#[derive(Debug, Clone, PartialEq)]
pub struct EigenNumbers {
    /// Components used (K ≤ P).
    pub k: usize,
    /// [slot][channel] constant term.
    base: Vec<[f32; 3]>,
    /// [slot][channel][k].
    chi: Vec<f32>,
}

impl Relighter {
    /// Prepares `model`: rotates its components to every angle bin in use.
    pub fn new(model: &Model) -> Result<Self> {
        let grid = model.grid()?;
        let n = grid.len();
        let p = model.info.components;
        let bins = model.pixel_bins();
        let aligned = !model.angle_bins.is_empty();
        let mut slot_of = vec![u16::MAX; model.info.angle_bins.max(1)];
        let mut used = Vec::new();
        for &b in &bins {
            if slot_of[b as usize] == u16::MAX {
                slot_of[b as usize] = used.len() as u16;
                used.push(b as usize);
            }
        }
        let rotations = RotationTable::new(&grid, AngleBins(model.info.angle_bins.max(1)));
        let mean = model.mean.clone().unwrap_or_else(|| vec![0.0; n]);
        let rotated: Vec<Vec<f32>> = used
            .par_iter()
            .map(|&b| {
                let mut out = vec![0.0f32; (p + 1) * n];
                for k in 0..=p {
                    let src = if k < p {
                        &model.basis[k * n..(k + 1) * n]
                    } else {
                        &mean[..]
                    };
                    let dst = &mut out[k * n..(k + 1) * n];
                    if aligned {
                        rotations.forward(b).apply(src, dst);
                    } else {
                        dst.copy_from_slice(src);
                    }
                }
                out
            })
            .collect();
        let store = match &model.coefficients {
            Coefficients::F32(v) => Store::F32(v.clone()),
            Coefficients::F16(v) => Store::F16(v.clone()),
            Coefficients::U8 {
                codes,
                scale,
                offset,
            } => Store::U8 {
                codes: codes.clone(),
                scale: scale.clone(),
                offset: offset.clone(),
            },
        };
        Ok(Relighter {
            width: model.info.width,
            height: model.info.height,
            cells: n,
            components: p,
            pixel_slot: bins.iter().map(|&b| slot_of[b as usize]).collect(),
            rotated,
            store,
        })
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

    /// Angle bins in use.
    pub fn bins_used(&self) -> usize {
        self.rotated.len()
    }

    /// Eigen-numbers of `light` with the first `k` components (k ≤ P).
    pub fn eigen_numbers(&self, light: &LightMap, k: usize) -> Result<EigenNumbers> {
        let (n, p) = (self.cells, self.components);
        if k == 0 || k > p {
            return Err(Error::Invalid(format!(
                "--components {k}: the model has {p}, use 1 to {p}"
            )));
        }
        if light.cells.len() != n {
            return Err(Error::Invalid(format!(
                "light map has {} cells, the model {n}",
                light.cells.len()
            )));
        }
        // The light map as three f32 planes; sums over cells in f32 with
        // eight partial sums (cells ≤ a few thousand, values of one scale).
        let planes: Vec<Vec<f32>> = (0..3)
            .map(|ch| light.cells.iter().map(|l| l[ch] as f32).collect())
            .collect();
        let per: Vec<([f32; 3], Vec<f32>)> = self
            .rotated
            .par_iter()
            .map(|rot| {
                let mut base = [0.0f32; 3];
                let mut chi = vec![0.0f32; 3 * k];
                let mean = &rot[p * n..(p + 1) * n];
                for ch in 0..3 {
                    let plane = &planes[ch];
                    let mut b = dot_f32(mean, plane) as f64;
                    for kk in 0..k {
                        let x = dot_f32(&rot[kk * n..(kk + 1) * n], plane) as f64;
                        // 8-bit codes: κ = offset + scale·code, so fold the
                        // offsets into the constant and the scales into χ.
                        let x = match &self.store {
                            Store::U8 { scale, offset, .. } => {
                                b += offset[kk] as f64 * x;
                                x * scale[kk] as f64
                            }
                            _ => x,
                        };
                        chi[ch * k + kk] = x as f32;
                    }
                    base[ch] = b as f32;
                }
                (base, chi)
            })
            .collect();
        let mut base = Vec::with_capacity(per.len());
        let mut chi = Vec::with_capacity(per.len() * 3 * k);
        for (b, c) in per {
            base.push(b);
            chi.extend(c);
        }
        Ok(EigenNumbers { k, base, chi })
    }

    /// The per-pixel sum into `out` (`width × height × 3`, linear RGB).
    /// Rows run in parallel; f16 and 8-bit coefficients are widened a row at
    /// a time into a per-thread buffer (F16C where the CPU has it).
    pub fn render_into(&self, e: &EigenNumbers, out: &mut [f32]) {
        assert_eq!(
            out.len(),
            self.width * self.height * 3,
            "output buffer size"
        );
        let (p, k, w) = (self.components, e.k, self.width);
        let row_len = w * 3 * p;
        out.par_chunks_mut(w * 3).enumerate().for_each_init(
            || vec![0.0f32; row_len],
            |wide, (y, line)| {
                let at = y * row_len;
                let coeffs: &[f32] = match &self.store {
                    Store::F32(v) => &v[at..at + row_len],
                    Store::F16(v) => {
                        use half::slice::HalfFloatSliceExt;
                        v[at..at + row_len].convert_to_f32_slice(wide);
                        wide
                    }
                    Store::U8 { codes, .. } => {
                        for (o, &c) in wide.iter_mut().zip(&codes[at..at + row_len]) {
                            *o = c as f32;
                        }
                        wide
                    }
                };
                for (x, o) in line.chunks_exact_mut(3).enumerate() {
                    let slot = self.pixel_slot[y * w + x] as usize;
                    let base = &e.base[slot];
                    for ch in 0..3 {
                        let chi = &e.chi[(slot * 3 + ch) * k..(slot * 3 + ch + 1) * k];
                        let c0 = (x * 3 + ch) * p;
                        o[ch] = base[ch] + dot_f32(&coeffs[c0..c0 + k], chi);
                    }
                }
            },
        );
    }

    /// Relights into a new image.
    pub fn render(&self, light: &LightMap, k: usize) -> Result<RgbImage> {
        let e = self.eigen_numbers(light, k)?;
        let mut img = RgbImage::new(self.width, self.height);
        self.render_into(&e, &mut img.pixels);
        Ok(img)
    }
}

/// Dot product with eight independent sums, so the compiler can vectorise
/// (a plain fold is one serial chain of float adds).
#[inline]
fn dot_f32(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0.0f32; 8];
    let (ca, cb) = (a.chunks_exact(8), b.chunks_exact(8));
    let tail: f32 = ca
        .remainder()
        .iter()
        .zip(cb.remainder())
        .map(|(x, y)| x * y)
        .sum();
    for (x, y) in ca.zip(cb) {
        for i in 0..8 {
            acc[i] += x[i] * y[i];
        }
    }
    acc.iter().sum::<f32>() + tail
}

/// The uncompressed relighting straight from a dataset (the paper's
/// comparison image): C = Σ_cells R(cell)·Lmap(cell) with R from the same
/// cell sampling as the model. Since R is linear in the images, this is a
/// weighted sum of the images, read one at a time.
pub fn uncompressed(
    ds: &Dataset,
    sampling: &CellSampling,
    light: &LightMap,
    progress: &dyn Progress,
) -> Result<RgbImage> {
    if sampling.lights != ds.len() || sampling.cells() != light.cells.len() {
        return Err(Error::Invalid(format!(
            "the reference dataset has {} lights; the model was made from {}: pass the model's own dataset",
            ds.len(),
            sampling.lights
        )));
    }
    let mut weights = vec![[0.0f64; 3]; ds.len()];
    for (row, l) in sampling.rows.iter().zip(&light.cells) {
        for &(i, w) in row {
            for ch in 0..3 {
                weights[i as usize][ch] += w as f64 * l[ch];
            }
        }
    }
    let npx = ds.width * ds.height;
    progress.begin("reference (uncompressed)", ds.len() as u64);
    let threads = rayon::current_num_threads().max(1);
    let lights: Vec<usize> = (0..ds.len()).filter(|&i| weights[i] != [0.0; 3]).collect();
    let per = lights.len().div_ceil(threads).max(1);
    let partial = lights
        .par_chunks(per)
        .map(|chunk| -> Result<Vec<f64>> {
            let mut acc = vec![0.0f64; npx * 3];
            for &i in chunk {
                let img = ds.read_image(i)?;
                let w = weights[i];
                for (a, px) in acc.chunks_exact_mut(3).zip(img.pixels.chunks_exact(3)) {
                    for ch in 0..3 {
                        a[ch] += w[ch] * px[ch] as f64;
                    }
                }
                progress.advance(1);
            }
            Ok(acc)
        })
        .collect::<Result<Vec<_>>>()?;
    progress.end();
    let mut img = RgbImage::new(ds.width, ds.height);
    for part in partial {
        for (o, v) in img.pixels.iter_mut().zip(part) {
            *o += v as f32;
        }
    }
    Ok(img)
}
