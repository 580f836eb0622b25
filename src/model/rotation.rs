//! Rotation of maps about the pole, and the angle bins an aligned model
//! stores per pixel (the paper's section 2.3: components rotated to each
//! bin, 1° steps by default).
//!
//! Rotation must not blur (measured on a POV-Ray scene: bilinear resampling
//! of 21×21 maps caps PSNR at 30–43 dB). [`Rotation`] is band-limited and
//! unitary on a padded raster. The alignment itself (the major axis of a
//! map) is [`crate::precompute::align`]'s; the model reads its angles through
//! [`AngleBins`] and synthesis rotates components with [`RotationTable`].

use crate::model::grid::HemisphereGrid;
use std::f64::consts::TAU;

/// Default number of angle bins over the full circle (1° steps, as the paper).
pub const DEFAULT_BINS: usize = 360;

/// The most angle bins: a pixel's bin is stored as a u16.
pub const MAX_BINS: usize = u16::MAX as usize;

/// Checks a number of angle bins: 1 to [`MAX_BINS`] (more were once stored
/// as 65535 without a word). The error names the parameter `angle_bins`.
pub fn check_bins(bins: usize) -> crate::Result<()> {
    if !(1..=MAX_BINS).contains(&bins) {
        return Err(crate::Error::parameter(
            "angle_bins",
            bins,
            format!(
                "use 1 to {MAX_BINS} bins over the full circle (a pixel's bin is stored in 16 bits; \
                 {DEFAULT_BINS}: 1° steps)"
            ),
        ));
    }
    Ok(())
}

/// Uniform angle bins over the full circle.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct AngleBins(pub usize);

impl AngleBins {
    /// The bin nearest to `angle` (radians).
    pub fn bin(self, angle: f64) -> usize {
        ((angle.rem_euclid(TAU) / TAU * self.0 as f64).round() as usize) % self.0
    }

    /// The angle of bin `b`, in radians.
    pub fn angle(self, b: usize) -> f64 {
        TAU * b as f64 / self.0 as f64
    }
}

/// Rotation of functions on the grid's cells about the pole, by an angle
/// (radians, from +x towards +y): f'(d) = f(R(−angle)·d).
///
/// It does not blur. The angle is split into quarter turns, exact
/// permutations of the raster, and a rest in [−45°, 45°] done by three shears
/// (Paeth; Unser et al. 1995), each a fractional shift of every raster row or
/// column by periodic band-limited (Dirichlet-kernel) interpolation. Each
/// shear is unitary on a raster padded to an odd size S, so the rotation
/// there is exactly invertible; only the little that rings outside the disc
/// is lost when the result is cut back to the cells.
#[derive(Debug, Clone, PartialEq)]
pub struct Rotation {
    q: usize,
    s: usize,
    pad: usize,
    quarter: u8,
    /// The three shears' kernels: per raster line, S taps indexed by (m − n) mod S.
    shear_x: Vec<f32>,
    shear_y: Vec<f32>,
    /// Raster (row, col) of every cell.
    cells: Vec<(u16, u16)>,
}

/// The periodic band-limited interpolation kernel of odd period `s`:
/// D(u) = sin(πu) / (s·sin(πu/s)), D(0) = 1.
fn dirichlet(u: f64, s: usize) -> f64 {
    let den = s as f64 * (std::f64::consts::PI * u / s as f64).sin();
    if den.abs() < 1e-12 {
        // u is a multiple of s: the limit is ±1 (+1 for odd s at even multiples).
        let k = (u / s as f64).round() as i64;
        if k % 2 == 0 {
            1.0
        } else {
            if s % 2 == 1 { 1.0 } else { -1.0 }
        }
    } else {
        (std::f64::consts::PI * u).sin() / den
    }
}

impl Rotation {
    /// The rotation by `angle` on `grid`.
    pub fn new(grid: &HemisphereGrid, angle: f64) -> Self {
        let q = grid.q();
        let pad = 2.max((q as f64 * 0.12).ceil() as usize);
        let s = q + 2 * pad + (q + 1) % 2; // odd, so shifts stay real and unitary
        let quarter_f = (angle / std::f64::consts::FRAC_PI_2).round();
        let quarter = (quarter_f as i64).rem_euclid(4) as u8;
        let phi = angle - quarter_f * std::f64::consts::FRAC_PI_2;
        let (t, sn) = ((phi / 2.0).tan(), phi.sin());
        let c = (q as f64 - 1.0) / 2.0 + pad as f64;
        // Line i (row for x-shears, column for y-shears) at coordinate
        // u_i = i − c is shifted by amount·u_i; tap j is D(j − shift).
        let tap = |amount: f64, i: usize, j: usize| {
            dirichlet(j as f64 - amount * (i as f64 - c), s) as f32
        };
        // Sx(−tan(φ/2)): the row at height y = c − row moves right by
        // −tan(φ/2)·y = t·(row − c). Stored per row, taps twice over.
        let shear_x = (0..s)
            .flat_map(|i| (0..2 * s).map(move |j| tap(t, i, j % s)))
            .collect();
        // Sy(sin φ): the column at x = col − c moves up by sin φ·x, i.e. by
        // −sin φ·x rows. Stored per tap, then column.
        let shear_y = (0..s)
            .flat_map(|j| (0..s).map(move |i| tap(-sn, i, j)))
            .collect();
        let cells = grid
            .cells()
            .iter()
            .map(|cell| (cell.row as u16, cell.col as u16))
            .collect();
        Rotation {
            q,
            s,
            pad,
            quarter,
            shear_x,
            shear_y,
            cells,
        }
    }

    /// `out = Rot · input` for one function on the cells.
    pub fn apply(&self, input: &[f32], out: &mut [f32]) {
        self.with_rotated(input.iter().copied(), |a| {
            for (o, &(r, c)) in out.iter_mut().zip(&self.cells) {
                *o = a[(r as usize + self.pad) * self.s + c as usize + self.pad];
            }
        });
    }

    /// `Rot · input` for f64 data (computed in f32 internally).
    pub fn apply_f64(&self, input: &[f64], out: &mut [f64]) {
        self.with_rotated(input.iter().map(|&v| v as f32), |a| {
            for (o, &(r, c)) in out.iter_mut().zip(&self.cells) {
                *o = a[(r as usize + self.pad) * self.s + c as usize + self.pad] as f64;
            }
        });
    }

    /// Rotates cell values on the padded raster and hands the raster to `read`.
    /// The rasters are per-thread scratch, so the hot loop never allocates.
    fn with_rotated(&self, input: impl Iterator<Item = f32>, read: impl FnOnce(&[f32])) {
        thread_local! {
            static SCRATCH: std::cell::RefCell<(Vec<f32>, Vec<f32>)> =
                const { std::cell::RefCell::new((Vec::new(), Vec::new())) };
        }
        SCRATCH.with(|cell| {
            let mut guard = cell.borrow_mut();
            let (a, b) = &mut *guard;
            let n = self.s * self.s;
            a.resize(n, 0.0);
            b.resize(n, 0.0);
            self.rotate_raster(input, a, b);
            read(a);
        });
    }

    /// Rotates cell values into the padded raster `a` (using `b` as scratch).
    fn rotate_raster(&self, input: impl Iterator<Item = f32>, a: &mut [f32], b: &mut [f32]) {
        let (s, q, pad) = (self.s, self.q, self.pad);
        a.iter_mut().for_each(|v| *v = 0.0);
        for (v, &(r, c)) in input.zip(&self.cells) {
            // Quarter turns k: new[row][col] = old[col][q−1−row], applied k times.
            let (mut r, mut c) = (r as usize, c as usize);
            for _ in 0..self.quarter {
                (r, c) = (q - 1 - c, r);
            }
            a[(r + pad) * s + c + pad] = v;
        }
        // Three shears: x, y, x.
        shear_rows(a, b, &self.shear_x, s);
        shear_cols(b, a, &self.shear_y, s);
        shear_rows(a, b, &self.shear_x, s);
        a.copy_from_slice(b);
    }
}

/// out[row][m] = Σ_n input[row][n] · k[row][(m − n) mod s], with the kernel
/// of each row stored twice over (2s taps) so every term is one contiguous
/// multiply-add run.
fn shear_rows(input: &[f32], out: &mut [f32], k: &[f32], s: usize) {
    for row in 0..s {
        let src = &input[row * s..(row + 1) * s];
        let dst = &mut out[row * s..(row + 1) * s];
        dst.iter_mut().for_each(|v| *v = 0.0);
        let ker = &k[row * 2 * s..(row + 1) * 2 * s];
        for (n, &v) in src.iter().enumerate() {
            if v == 0.0 {
                continue;
            }
            for (d, &kv) in dst.iter_mut().zip(&ker[s - n..2 * s - n]) {
                *d += v * kv;
            }
        }
    }
}

/// out[m][col] = Σ_n input[n][col] · k[(m − n) mod s][col]: the column
/// version of [`shear_rows`], with kernels stored by tap then column so the
/// inner loop runs along rows.
fn shear_cols(input: &[f32], out: &mut [f32], k: &[f32], s: usize) {
    out.iter_mut().for_each(|v| *v = 0.0);
    for n in 0..s {
        let src = &input[n * s..(n + 1) * s];
        if src.iter().all(|&v| v == 0.0) {
            continue;
        }
        for m in 0..s {
            let j = (m + s - n) % s;
            let ker = &k[j * s..(j + 1) * s];
            let dst = &mut out[m * s..(m + 1) * s];
            for ((d, &v), &kv) in dst.iter_mut().zip(src).zip(ker) {
                *d += v * kv;
            }
        }
    }
}

/// Rotation operators for every angle bin, built on first use.
#[derive(Debug)]
pub struct RotationTable {
    bins: AngleBins,
    grid: HemisphereGrid,
    table: Vec<std::sync::OnceLock<Rotation>>,
}

impl RotationTable {
    /// A table for `bins` bins on `grid`.
    pub fn new(grid: &HemisphereGrid, bins: AngleBins) -> Self {
        RotationTable {
            bins,
            grid: grid.clone(),
            table: (0..bins.0).map(|_| std::sync::OnceLock::new()).collect(),
        }
    }

    /// The rotation by +angle(bin): maps from the aligned frame to the pixel's.
    pub fn forward(&self, bin: usize) -> &Rotation {
        self.table[bin].get_or_init(|| Rotation::new(&self.grid, self.bins.angle(bin)))
    }

    /// The rotation by −angle(bin): brings a pixel's map into the aligned frame.
    pub fn inverse(&self, bin: usize) -> &Rotation {
        self.forward((self.bins.0 - bin) % self.bins.0)
    }

    /// The bins.
    pub fn bins(&self) -> AngleBins {
        self.bins
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// A lobe around the direction at map point (r cos a, r sin a), elongated along a.
    pub(crate) fn lobe(grid: &HemisphereGrid, a: f64, r: f64) -> Vec<f32> {
        let (ca, sa) = (a.cos(), a.sin());
        grid.cells()
            .iter()
            .map(|c| {
                let (dx, dy) = (c.map[0] - r * ca, c.map[1] - r * sa);
                let along = dx * ca + dy * sa;
                let across = -dx * sa + dy * ca;
                (-(along * along) / 0.15 - (across * across) / 0.04).exp() as f32
            })
            .collect()
    }

    #[test]
    fn bins_round_trip() {
        let b = AngleBins(360);
        for k in 0..360 {
            assert_eq!(b.bin(b.angle(k)), k);
        }
        assert_eq!(b.bin(TAU - 1e-9), 0);
    }

    #[test]
    fn rotation_by_zero_is_identity_and_quarter_turns_permute() {
        let g = HemisphereGrid::paper();
        let f: Vec<f32> = (0..g.len()).map(|i| ((i * 31) % 17) as f32).collect();
        let mut out = vec![0.0; g.len()];
        Rotation::new(&g, 0.0).apply(&f, &mut out);
        for (a, b) in f.iter().zip(&out) {
            assert!((a - b).abs() < 1e-4, "{a} {b}");
        }
        // A quarter turn moves content at +x to +y, exactly.
        let east = g.cell_at(10, 20).unwrap();
        let north = g.cell_at(0, 10).unwrap();
        let mut spike = vec![0.0; g.len()];
        spike[east] = 1.0;
        Rotation::new(&g, std::f64::consts::FRAC_PI_2).apply(&spike, &mut out);
        assert!((out[north] - 1.0).abs() < 1e-5);
        assert!(out.iter().map(|v| v.abs()).sum::<f32>() < 1.0 + 1e-4);
    }

    #[test]
    fn rotation_moves_a_smooth_lobe_and_back_without_loss() {
        let g = HemisphereGrid::paper();
        let m = lobe(&g, 0.3, 0.4);
        let mut turned = vec![0.0; g.len()];
        let mut back = vec![0.0; g.len()];
        for deg in [17.0f64, 44.0, 100.0, 233.0] {
            let a = deg.to_radians();
            Rotation::new(&g, a).apply(&m, &mut turned);
            // The lobe turned by the angle: compare with the lobe made there.
            let want = lobe(&g, 0.3 + a, 0.4);
            let err: f32 = want.iter().zip(&turned).map(|(a, b)| (a - b).powi(2)).sum();
            let norm: f32 = want.iter().map(|a| a * a).sum();
            assert!(
                err / norm < 1e-3,
                "{deg}: turned lobe differs by {}",
                err / norm
            );
            Rotation::new(&g, -a).apply(&turned, &mut back);
            let err: f32 = m.iter().zip(&back).map(|(a, b)| (a - b).powi(2)).sum();
            let norm: f32 = m.iter().map(|a| a * a).sum();
            assert!(
                err / norm < 1e-3,
                "{deg}: relative squared error {}",
                err / norm
            );
        }
    }
}
