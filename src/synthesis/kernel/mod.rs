//! The synthesis kernel's data layout and inner loops, scalar and SIMD.
//!
//! # Layout
//!
//! A model stores its coefficients [H, W, S, P], pixel by pixel, with S = 3
//! sets (one per colour plane) or, for joint colour models, S = 1 set that
//! all three channels share (with eigen-numbers χ(k, c) per channel). The kernel
//! wants every multiply-add of a SIMD register to use *one* eigen-number, so
//! it regroups the pixels:
//!
//! - The image is cut into *tiles* of at most [`TILE`] consecutive pixels
//!   (so a tile's output, 12 bytes a pixel, stays in the core's L2 cache
//!   while its pixels are written in scattered order).
//! - Within a tile the pixels are sorted by angle-bin slot (stable, so in
//!   raster order within a slot). The pixels of one tile and one slot form a
//!   *group*; they all use the same eigen-numbers χ(·, θ, ·).
//! - A group is cut into *blocks* of [`LANES`] pixels (the last block padded
//!   with zeros). A block stores its coefficients planar:
//!   `[k][set][lane]`, P·S·LANES values, so the first K components of a
//!   block are one contiguous run and one SIMD load fetches component k of
//!   one set for eight pixels (a joint model's load serves three FMAs).
//!
//! The kernel then computes, per block and channel, eight sums
//! `base + Σ_k κ_k·χ_k` with one broadcast χ_k per FMA, and writes the eight
//! results to their pixels (their tile-local index is kept as `u16`; groups
//! whose pixels are one run, like every group of an unaligned model, need no
//! index at all). f16 codes are widened with F16C in registers: the kernel
//! never writes a widened copy of the coefficients.
//!
//! 8-bit codes are summed in integers: per slot and channel, χ (already
//! scaled by the per-component scale) is rounded to 16 bits
//! (χ ≈ s·q, |q| ≤ 32767, fewer bits when K > 257 so that no sum of
//! K·255·|q| overflows i32), codes of two components sit side by side
//! (`[k/2][set][lane][2]`, an odd last component `[set][lane]`),
//! and `vpmaddwd` multiplies and pairs them: one instruction per sixteen
//! codes. The result is `base + s·Σ code·q`; the rounding of χ adds at most
//! s/2 per code unit, some 128 times less than the codes' own rounding.
//!
//! # Paths
//!
//! [`Kernel::Avx2`] (AVX2 + FMA + F16C, chosen at run time by
//! `is_x86_feature_detected!`) and [`Kernel::Scalar`] (plain Rust, any CPU)
//! read the same layout; tests check that they agree.

use half::f16;
use rayon::prelude::*;

/// Pixels per block: one AVX2 register of f32.
pub const LANES: usize = 8;
/// Most pixels per tile (tile-local indices are `u16`).
pub const TILE: usize = 1 << 16;
/// Blocks per work item handed to a thread.
const UNIT_BLOCKS: usize = 32;

/// Which inner loop renders.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Kernel {
    /// The fastest the CPU supports.
    #[default]
    Auto,
    /// Plain Rust, any CPU (the reference for the SIMD path).
    Scalar,
    /// AVX2 + FMA + F16C (x86-64).
    Avx2,
}

impl Kernel {
    /// Whether this CPU can run `self` (`Auto` and `Scalar` always can).
    pub fn available(self) -> bool {
        match self {
            Kernel::Auto | Kernel::Scalar => true,
            Kernel::Avx2 => avx2_available(),
        }
    }

    /// `Auto` resolved to what this CPU runs; a path the CPU lacks falls
    /// back to `Scalar`.
    pub fn resolve(self) -> Kernel {
        match self {
            Kernel::Auto if avx2_available() => Kernel::Avx2,
            Kernel::Avx2 if avx2_available() => Kernel::Avx2,
            _ => Kernel::Scalar,
        }
    }

    /// Name for logs and benchmark ids.
    pub fn name(self) -> &'static str {
        match self {
            Kernel::Auto => "auto",
            Kernel::Scalar => "scalar",
            Kernel::Avx2 => "avx2",
        }
    }
}

#[cfg(target_arch = "x86_64")]
fn avx2_available() -> bool {
    is_x86_feature_detected!("avx2")
        && is_x86_feature_detected!("fma")
        && is_x86_feature_detected!("f16c")
}

#[cfg(not(target_arch = "x86_64"))]
fn avx2_available() -> bool {
    false
}

/// Coefficient codes in block layout.
#[derive(Debug, Clone, PartialEq)]
pub(crate) enum Codes {
    F32(Vec<f32>),
    /// f16 bit patterns.
    F16(Vec<u16>),
    U8(Vec<u8>),
}

impl Codes {
    fn bytes(&self) -> usize {
        match self {
            Codes::F32(v) => v.len() * 4,
            Codes::F16(v) => v.len() * 2,
            Codes::U8(v) => v.len(),
        }
    }
}

/// The pixels of one tile that share one slot.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Group {
    slot: u32,
    /// First pixel of the tile.
    tile_base: u32,
    /// First block of the group.
    first_block: u32,
    /// Real pixels (the last block may be partly padding).
    pixels: u32,
    /// Start of the group's tile-local pixel indices, or `CONTIGUOUS` when
    /// its pixels are `tile_base + run_start ..` in order (stored in `run`).
    index: u32,
    /// For contiguous groups, the tile-local first pixel.
    run: u32,
}

const CONTIGUOUS: u32 = u32::MAX;

/// A run of blocks of one group: the work one thread does at a time.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Unit {
    group: u32,
    /// First block, relative to the group.
    block0: u32,
    blocks: u32,
}

/// Coefficients laid out for the kernel.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Layout {
    p: usize,
    /// Coefficient sets per pixel: 3 (per colour plane) or 1 (joint colour).
    sets: usize,
    pixels: usize,
    codes: Codes,
    groups: Vec<Group>,
    index: Vec<u16>,
    units: Vec<Unit>,
    /// Per tile, its range of `units`: a tile is one thread's work, so no
    /// two threads write pixels of one tile (no false sharing).
    tiles: Vec<(u32, u32)>,
}

/// Where code (component k, set, lane) sits in a block of `sets` sets:
/// `[k][set][lane]`, or for 8-bit codes (`paired`) `[k/2][set][lane][2]`
/// with an odd last component `[set][lane]` after the pairs.
fn code_at(paired: bool, p: usize, sets: usize, k: usize, set: usize, lane: usize) -> usize {
    if !paired {
        (k * sets + set) * LANES + lane
    } else if k < p / 2 * 2 {
        ((k / 2) * sets + set) * 2 * LANES + lane * 2 + k % 2
    } else {
        (p / 2) * 2 * sets * LANES + set * LANES + lane
    }
}

/// The coefficient set channel `ch` reads: its own, or the joint one.
#[inline(always)]
fn set_of(sets: usize, ch: usize) -> usize {
    if sets == 3 { ch } else { 0 }
}

/// Raw pointer to the output, shared by the threads; each pixel belongs to
/// exactly one block of the layout, so no two threads write one value.
#[derive(Clone, Copy)]
struct OutPtr(*mut f32);
// SAFETY: writes through it go to disjoint pixels (see `Layout::render`).
unsafe impl Send for OutPtr {}
unsafe impl Sync for OutPtr {}

/// One frame's eigen-numbers as the kernel reads them.
pub(crate) struct Frame<'a> {
    pub k: usize,
    /// [slot][3] constant terms.
    pub base: &'a [[f32; 3]],
    /// [slot][k][3].
    pub chi: &'a [f32],
    /// 8-bit models: [slot][⌈k/2⌉][3] χ rounded to i16, two components
    /// packed per i32 (low half the even one); see [`quantize_chi`].
    pub chi_q: &'a [i32],
    /// 8-bit models: [slot][3] the step s of `chi_q`.
    pub q_scale: &'a [[f32; 3]],
}

/// Rounds one slot's χ ([k][3], f32) to 16-bit integers per channel for the
/// 8-bit kernel: `out` ([⌈k/2⌉][3]) receives pairs packed as i32, the return
/// value is the step per channel (χ ≈ step·q).
pub(crate) fn quantize_chi(k: usize, chi: &[f32], out: &mut [i32]) -> [f32; 3] {
    assert!(chi.len() >= 3 * k && out.len() >= 3 * k.div_ceil(2));
    // Σ 255·|q| over k components stays within i32.
    let qmax = (32767usize).min(i32::MAX as usize / (255 * k.max(1))) as f32;
    let mut step = [0.0f32; 3];
    for ch in 0..3 {
        let m = (0..k).fold(0.0f32, |m, kk| m.max(chi[kk * 3 + ch].abs()));
        step[ch] = if m > 0.0 && m.is_finite() {
            m / qmax
        } else {
            0.0
        };
    }
    let inv = step.map(|s| if s > 0.0 { 1.0 / s } else { 0.0 });
    for j in 0..k.div_ceil(2) {
        for ch in 0..3 {
            let q = |kk: usize| -> i32 {
                if kk >= k || step[ch] == 0.0 {
                    0
                } else {
                    // Round half away from zero without a libm call.
                    let v = (chi[kk * 3 + ch] * inv[ch]).clamp(-qmax, qmax);
                    (v + 0.5f32.copysign(v)) as i32
                }
            };
            out[j * 3 + ch] = (q(2 * j) & 0xffff) | (q(2 * j + 1) << 16);
        }
    }
    step
}

impl Layout {
    /// Lays out coefficients `src` ([pixel][sets][P]) for pixels whose
    /// slots are `slots`.
    fn build<T: Copy + Default + Send + Sync>(
        slots: &[u16],
        p: usize,
        sets: usize,
        src: &[T],
        paired: bool,
        wrap: impl Fn(Vec<T>) -> Codes,
    ) -> Layout {
        assert!(sets == 1 || sets == 3, "1 or 3 coefficient sets");
        let npx = slots.len();
        assert_eq!(src.len(), npx * sets * p, "coefficient count");
        let nslots = slots.iter().map(|&s| s as usize + 1).max().unwrap_or(1);
        // At least a tile per thread where tiles keep 4096 pixels or more.
        let tiles = npx
            .div_ceil(TILE)
            .max(rayon::current_num_threads().min(npx / 4096))
            .max(1);
        let tile_px = npx.div_ceil(tiles).max(1);
        let mut groups = Vec::new();
        let mut index: Vec<u16> = Vec::with_capacity(npx);
        let mut order: Vec<u32> = Vec::with_capacity(npx); // pixel per group position
        let mut blocks = 0usize;
        let mut count = vec![0u32; nslots];
        for t0 in (0..npx).step_by(tile_px) {
            let t1 = (t0 + tile_px).min(npx);
            count.iter_mut().for_each(|c| *c = 0);
            for &s in &slots[t0..t1] {
                count[s as usize] += 1;
            }
            // Counting sort of the tile's pixels by slot.
            let mut start = vec![0u32; nslots];
            let mut acc = 0u32;
            for s in 0..nslots {
                start[s] = acc;
                acc += count[s];
            }
            let mut sorted = vec![0u32; t1 - t0];
            let mut fill = start.clone();
            for (i, &s) in slots[t0..t1].iter().enumerate() {
                sorted[fill[s as usize] as usize] = i as u32;
                fill[s as usize] += 1;
            }
            for s in 0..nslots {
                let c = count[s] as usize;
                if c == 0 {
                    continue;
                }
                let members = &sorted[start[s] as usize..start[s] as usize + c];
                let contiguous = members[c - 1] - members[0] == c as u32 - 1;
                let g = Group {
                    slot: s as u32,
                    tile_base: t0 as u32,
                    first_block: blocks as u32,
                    pixels: c as u32,
                    index: if contiguous {
                        CONTIGUOUS
                    } else {
                        index.len() as u32
                    },
                    run: members[0],
                };
                if !contiguous {
                    index.extend(members.iter().map(|&m| m as u16));
                }
                order.extend(members.iter().map(|&m| t0 as u32 + m));
                groups.push(g);
                blocks += c.div_ceil(LANES);
            }
        }
        // Pixel of every block lane (u32::MAX for padding).
        let mut lane_px = vec![u32::MAX; blocks * LANES];
        let mut at = 0usize;
        for g in &groups {
            let b0 = g.first_block as usize * LANES;
            let c = g.pixels as usize;
            lane_px[b0..b0 + c].copy_from_slice(&order[at..at + c]);
            at += g.pixels as usize;
        }
        let block_len = p * sets * LANES;
        let mut codes = vec![T::default(); blocks * block_len];
        codes
            .par_chunks_mut(block_len)
            .zip(lane_px.par_chunks(LANES))
            .for_each(|(dst, lanes)| {
                for (lane, &px) in lanes.iter().enumerate() {
                    if px == u32::MAX {
                        continue;
                    }
                    let s = &src[px as usize * sets * p..(px as usize + 1) * sets * p];
                    for set in 0..sets {
                        for k in 0..p {
                            dst[code_at(paired, p, sets, k, set, lane)] = s[set * p + k];
                        }
                    }
                }
            });
        let mut units = Vec::new();
        let mut tile_ranges: Vec<(u32, u32)> = Vec::new();
        for (gi, g) in groups.iter().enumerate() {
            if gi == 0 || g.tile_base != groups[gi - 1].tile_base {
                tile_ranges.push((units.len() as u32, units.len() as u32));
            }
            let nb = (g.pixels as usize).div_ceil(LANES);
            for b0 in (0..nb).step_by(UNIT_BLOCKS) {
                units.push(Unit {
                    group: gi as u32,
                    block0: b0 as u32,
                    blocks: UNIT_BLOCKS.min(nb - b0) as u32,
                });
            }
            if let Some(t) = tile_ranges.last_mut() {
                t.1 = units.len() as u32;
            }
        }
        Layout {
            p,
            sets,
            pixels: npx,
            codes: wrap(codes),
            groups,
            index,
            units,
            tiles: tile_ranges,
        }
    }

    /// f32 coefficients, `sets` (3, or 1 for joint colour) sets of P a pixel.
    pub fn from_f32(slots: &[u16], p: usize, sets: usize, src: &[f32]) -> Layout {
        Self::build(slots, p, sets, src, false, Codes::F32)
    }

    /// f16 coefficients.
    pub fn from_f16(slots: &[u16], p: usize, sets: usize, src: &[f16]) -> Layout {
        let bits: Vec<u16> = src.iter().map(|h| h.to_bits()).collect();
        Self::build(slots, p, sets, &bits, false, Codes::F16)
    }

    /// 8-bit codes (the scale and offset are folded into the eigen-numbers).
    pub fn from_u8(slots: &[u16], p: usize, sets: usize, src: &[u8]) -> Layout {
        Self::build(slots, p, sets, src, true, Codes::U8)
    }

    /// Bytes of coefficient codes, padding included.
    pub fn code_bytes(&self) -> usize {
        self.codes.bytes()
    }

    /// Bytes of pixel indices.
    pub fn index_bytes(&self) -> usize {
        self.index.len() * 2
    }

    /// Padded pixels (block lanes) over real pixels.
    pub fn padded_pixels(&self) -> usize {
        self.groups
            .iter()
            .map(|g| (g.pixels as usize).div_ceil(LANES) * LANES)
            .sum()
    }

    /// Renders frames `frames` into `outs` (one buffer each, pixels × 3), in
    /// one pass over the coefficients: each work unit's blocks are read once
    /// and, while in cache, summed for every frame. Negative sums are
    /// written as 0 and counted, per frame (see [`Clamped`]).
    pub fn render(
        &self,
        kernel: Kernel,
        frames: &[Frame<'_>],
        outs: &mut [&mut [f32]],
    ) -> Vec<Clamped> {
        assert_eq!(frames.len(), outs.len(), "one output per frame");
        for (f, o) in frames.iter().zip(outs.iter()) {
            assert_eq!(o.len(), self.pixels * 3, "output buffer size");
            assert!(f.k >= 1 && f.k <= self.p, "components");
        }
        let ptrs: Vec<OutPtr> = outs.iter_mut().map(|o| OutPtr(o.as_mut_ptr())).collect();
        let kernel = kernel.resolve();
        let counts: Vec<ClampCounter> = frames.iter().map(|_| ClampCounter::default()).collect();
        self.tiles.par_iter().with_max_len(1).for_each_init(
            || vec![0.0f32; UNIT_BLOCKS * 3 * LANES],
            |res, &(u0, u1)| {
                for u in &self.units[u0 as usize..u1 as usize] {
                    let g = &self.groups[u.group as usize];
                    let first = g.first_block as usize + u.block0 as usize;
                    let nb = u.blocks as usize;
                    for ((f, out), count) in frames.iter().zip(&ptrs).zip(&counts) {
                        self.blocks(kernel, first, nb, f, g.slot as usize, res);
                        clamp_blocks(g, u, res, count);
                        // SAFETY: see `scatter`.
                        unsafe { self.scatter(kernel, g, u, res, *out) };
                    }
                }
            },
        );
        counts.iter().map(ClampCounter::get).collect()
    }

    /// Sums `nb` blocks from `first` into `res` ([block][channel][lane])
    /// with frame `f`'s eigen-numbers of `slot`.
    fn blocks(
        &self,
        kernel: Kernel,
        first: usize,
        nb: usize,
        f: &Frame<'_>,
        slot: usize,
        res: &mut [f32],
    ) {
        let k = f.k;
        let sets = self.sets;
        let bl = self.p * sets * LANES;
        let r = first * bl..(first + nb) * bl;
        let res = &mut res[..nb * 3 * LANES];
        let chi = &f.chi[slot * k * 3..(slot + 1) * k * 3];
        let base = f.base[slot];
        let q = || {
            let kq = k.div_ceil(2) * 3;
            (&f.chi_q[slot * kq..(slot + 1) * kq], f.q_scale[slot])
        };
        match (&self.codes, kernel) {
            // SAFETY (every AVX2 arm): `Avx2` is only resolved when the CPU
            // has AVX2, FMA, F16C; the range covers nb blocks of bl codes;
            // sets·k·LANES ≤ bl.
            #[cfg(target_arch = "x86_64")]
            (Codes::F32(v), Kernel::Avx2) => unsafe {
                let x = v[r].as_ptr().cast();
                match sets {
                    3 => avx2::blocks::<0, 3>(x, bl, nb, k, chi, base, res),
                    _ => avx2::blocks::<0, 1>(x, bl, nb, k, chi, base, res),
                }
            },
            #[cfg(target_arch = "x86_64")]
            (Codes::F16(v), Kernel::Avx2) => unsafe {
                let x = v[r].as_ptr().cast();
                match sets {
                    3 => avx2::blocks::<1, 3>(x, bl, nb, k, chi, base, res),
                    _ => avx2::blocks::<1, 1>(x, bl, nb, k, chi, base, res),
                }
            },
            #[cfg(target_arch = "x86_64")]
            (Codes::U8(v), Kernel::Avx2) => {
                let (cq, step) = q();
                unsafe { avx2::blocks_u8(&v[r], self.p, sets, nb, k, cq, base, step, res) }
            }
            (Codes::F32(v), _) => scalar_blocks(&v[r], bl, sets, k, chi, base, res, |x| x),
            (Codes::F16(v), _) => scalar_blocks(&v[r], bl, sets, k, chi, base, res, |x| {
                f16::from_bits(x).to_f32()
            }),
            (Codes::U8(v), _) => {
                let (cq, step) = q();
                scalar_blocks_u8(&v[r], self.p, sets, k, cq, base, step, res)
            }
        }
    }

    /// Writes a unit's results to its pixels.
    ///
    /// # Safety
    /// `out` points to a buffer of `pixels × 3` floats that no one else
    /// reads or writes meanwhile, except other units of this layout, which
    /// write other pixels (every pixel lies in exactly one block lane).
    unsafe fn scatter(&self, kernel: Kernel, g: &Group, u: &Unit, res: &[f32], out: OutPtr) {
        let base = g.tile_base as usize;
        for bi in 0..u.blocks as usize {
            let j0 = (u.block0 as usize + bi) * LANES;
            let lanes = LANES.min(g.pixels as usize - j0);
            let r = &res[bi * 3 * LANES..(bi + 1) * 3 * LANES];
            if g.index == CONTIGUOUS {
                let px0 = base + g.run as usize + j0;
                debug_assert!(px0 + lanes <= self.pixels);
                #[cfg(target_arch = "x86_64")]
                if kernel == Kernel::Avx2 && lanes == LANES {
                    // SAFETY: `Avx2` is only resolved when the CPU has it;
                    // pixels px0 .. px0 + 8 lie in the buffer (see above).
                    unsafe { avx2::store_rgb8(r.as_ptr(), out.0.add(px0 * 3)) };
                    continue;
                }
                for lane in 0..lanes {
                    // SAFETY: px0 + lane < pixels (by construction), see above.
                    unsafe { store_rgb(out, px0 + lane, r, lane) };
                }
            } else {
                let idx = &self.index[g.index as usize + j0..g.index as usize + j0 + lanes];
                for (lane, &i) in idx.iter().enumerate() {
                    debug_assert!(base + (i as usize) < self.pixels);
                    // SAFETY: as above.
                    unsafe { store_rgb(out, base + i as usize, r, lane) };
                }
            }
        }
        let _ = kernel;
    }
}

/// Pixels of a relit frame whose sum came out negative and was written as
/// 0: light reflected towards the camera is never negative, and the
/// uncompressed relight of non-negative data under non-negative light has
/// none; a truncated basis rings below zero where a pixel's reflection map
/// is 0 (cast shadows, beside highlights). See [`crate::precompute::nonnegative`] for
/// the fit that avoids it at the source, at a cost in fidelity.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Clamped {
    /// Pixels with at least one negative channel.
    pub pixels: usize,
    /// The most negative value (0 when none).
    pub min: f32,
}

impl Clamped {
    /// The counts of two frames (or parts of one) together.
    pub fn merge(self, other: Clamped) -> Clamped {
        Clamped {
            pixels: self.pixels + other.pixels,
            min: self.min.min(other.min),
        }
    }
}

/// [`Clamped`] gathered from the threads.
#[derive(Debug, Default)]
struct ClampCounter {
    pixels: std::sync::atomic::AtomicUsize,
    /// Bits of the most negative value seen: for negative f32 the bit
    /// patterns grow with the magnitude, so `fetch_max` keeps the least.
    min_bits: std::sync::atomic::AtomicU32,
}

impl ClampCounter {
    fn get(&self) -> Clamped {
        let bits = self.min_bits.load(std::sync::atomic::Ordering::Relaxed);
        Clamped {
            pixels: self.pixels.load(std::sync::atomic::Ordering::Relaxed),
            min: if bits == 0 { 0.0 } else { f32::from_bits(bits) },
        }
    }
}

/// Clamps a unit's block results ([block][channel][lane]) at 0, counting
/// the pixels (lanes that hold one) with a negative channel.
#[inline]
fn clamp_blocks(g: &Group, u: &Unit, res: &mut [f32], count: &ClampCounter) {
    let nb = u.blocks as usize;
    let (mut pixels, mut least) = (0usize, 0.0f32);
    for (bi, r) in res[..nb * 3 * LANES]
        .chunks_exact_mut(3 * LANES)
        .enumerate()
    {
        if r.iter().all(|&v| v >= 0.0) {
            continue;
        }
        let j0 = (u.block0 as usize + bi) * LANES;
        let lanes = LANES.min(g.pixels as usize - j0);
        for lane in 0..lanes {
            let m = r[lane].min(r[LANES + lane]).min(r[2 * LANES + lane]);
            if m < 0.0 {
                pixels += 1;
                least = least.min(m);
            }
        }
        r.iter_mut().for_each(|v| *v = v.max(0.0));
    }
    if pixels > 0 {
        use std::sync::atomic::Ordering::Relaxed;
        count.pixels.fetch_add(pixels, Relaxed);
        count.min_bits.fetch_max(least.to_bits(), Relaxed);
    }
}

/// Writes lane `lane` of a block's results `r` ([channel][lane]) to pixel `px`.
///
/// # Safety
/// `px` lies in the buffer `out` points to, and no one else writes it.
#[inline(always)]
unsafe fn store_rgb(out: OutPtr, px: usize, r: &[f32], lane: usize) {
    // SAFETY: the caller's guarantee.
    unsafe {
        let o = out.0.add(px * 3);
        *o = r[lane];
        *o.add(1) = r[LANES + lane];
        *o.add(2) = r[2 * LANES + lane];
    }
}

/// The scalar path: the same sums as the SIMD path, lane by lane.
#[allow(clippy::too_many_arguments)]
fn scalar_blocks<T: Copy>(
    codes: &[T],
    block_len: usize,
    sets: usize,
    k: usize,
    chi: &[f32],
    base: [f32; 3],
    res: &mut [f32],
    widen: impl Fn(T) -> f32,
) {
    for (blk, r) in codes
        .chunks_exact(block_len)
        .zip(res.chunks_exact_mut(3 * LANES))
    {
        for ch in 0..3 {
            let mut acc = [base[ch]; LANES];
            for kk in 0..k {
                let x = chi[kk * 3 + ch];
                let at = kk * sets + set_of(sets, ch);
                let row = &blk[at * LANES..(at + 1) * LANES];
                for (a, &c) in acc.iter_mut().zip(row) {
                    *a += widen(c) * x;
                }
            }
            r[ch * LANES..(ch + 1) * LANES].copy_from_slice(&acc);
        }
    }
}

/// The scalar 8-bit path: exactly the integer sums of the SIMD path.
#[allow(clippy::too_many_arguments)]
fn scalar_blocks_u8(
    codes: &[u8],
    p: usize,
    sets: usize,
    k: usize,
    chi_q: &[i32],
    base: [f32; 3],
    step: [f32; 3],
    res: &mut [f32],
) {
    for (blk, r) in codes
        .chunks_exact(p * sets * LANES)
        .zip(res.chunks_exact_mut(3 * LANES))
    {
        for ch in 0..3 {
            let set = set_of(sets, ch);
            for lane in 0..LANES {
                let mut acc = 0i32;
                for kk in 0..k {
                    let packed = chi_q[(kk / 2) * 3 + ch];
                    let q = if kk % 2 == 0 {
                        packed as i16 as i32
                    } else {
                        packed >> 16
                    };
                    acc += blk[code_at(true, p, sets, kk, set, lane)] as i32 * q;
                }
                r[ch * LANES + lane] = base[ch] + step[ch] * acc as f32;
            }
        }
    }
}

/// `[Σ a·l₀, Σ a·l₁, Σ a·l₂]` over cells: one row of rotated components
/// against the light map's three planes (`planes` holds them one after
/// another, `a.len()` each).
pub(crate) fn dot3(kernel: Kernel, a: &[f32], planes: &[f32]) -> [f32; 3] {
    let n = a.len();
    assert_eq!(planes.len(), 3 * n);
    #[cfg(target_arch = "x86_64")]
    if kernel == Kernel::Avx2 {
        // SAFETY: `Avx2` is only resolved when the CPU has it; lengths checked.
        return unsafe { avx2::dot3(a, planes) };
    }
    let _ = kernel;
    let mut acc = [[0.0f32; 8]; 3];
    let (ca, rest) = a.split_at(n / 8 * 8);
    for (i, x) in ca.chunks_exact(8).enumerate() {
        for ch in 0..3 {
            let l = &planes[ch * n + i * 8..ch * n + i * 8 + 8];
            for j in 0..8 {
                acc[ch][j] += x[j] * l[j];
            }
        }
    }
    let mut out = [0.0f32; 3];
    for ch in 0..3 {
        out[ch] = acc[ch].iter().sum::<f32>()
            + rest
                .iter()
                .zip(&planes[ch * n + n / 8 * 8..(ch + 1) * n])
                .map(|(x, l)| x * l)
                .sum::<f32>();
    }
    out
}

/// `Σ a·b` over cells (a plane of a coloured component against its light
/// plane), in eight partial sums the compiler keeps in one register.
pub(crate) fn dot(kernel: Kernel, a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    let _ = kernel;
    let mut acc = [0.0f32; 8];
    let (ca, ra) = a.split_at(a.len() / 8 * 8);
    let (cb, rb) = b.split_at(ca.len());
    for (x, y) in ca.chunks_exact(8).zip(cb.chunks_exact(8)) {
        for j in 0..8 {
            acc[j] += x[j] * y[j];
        }
    }
    acc.iter().sum::<f32>() + ra.iter().zip(rb).map(|(x, y)| x * y).sum::<f32>()
}

/// Reads every byte of `bytes` once (a wrapping sum of 64-bit words, on
/// all threads of the pool) and returns the sum: the memory-bound time a
/// kernel over those bytes is measured against.
pub fn read_once(bytes: &[u8]) -> u64 {
    const CHUNK: usize = 1 << 16;
    let avx2 = avx2_available();
    bytes
        .par_chunks(CHUNK)
        .map(|c| {
            #[cfg(target_arch = "x86_64")]
            if avx2 {
                // SAFETY: checked above.
                return unsafe { avx2::sum_bytes(c) };
            }
            let _ = avx2;
            sum_words(c)
        })
        .reduce(|| 0, u64::wrapping_add)
}

pub(crate) fn sum_words(c: &[u8]) -> u64 {
    let mut acc = [0u64; 4];
    let words = c.chunks_exact(32);
    let tail: u64 = words.remainder().iter().map(|&b| b as u64).sum();
    for w in words {
        for j in 0..4 {
            let v = u64::from_le_bytes(w[j * 8..j * 8 + 8].try_into().expect("8 bytes"));
            acc[j] = acc[j].wrapping_add(v);
        }
    }
    acc.iter().fold(tail, |a, &b| a.wrapping_add(b))
}

#[cfg(target_arch = "x86_64")]
mod avx2 {
    use super::LANES;
    use std::arch::x86_64::*;

    /// How far ahead of the kernel the codes are fetched into cache.
    const PREFETCH_BYTES: usize = 4096;

    /// Asks for the `len` bytes from `p` in cache (a hint: addresses need
    /// not be valid).
    #[inline]
    #[target_feature(enable = "avx2")]
    fn prefetch(p: *const u8, len: usize) {
        let mut off = 0;
        while off < len {
            // SAFETY: a prefetch never faults, whatever the address.
            _mm_prefetch::<_MM_HINT_T0>(p.wrapping_add(off).cast());
            off += 64;
        }
    }

    /// Eight lanes of row `row` of a block, widened to f32. `Q`: 0 f32,
    /// 1 f16, 2 u8 codes; `p` points at the block's first code.
    #[inline]
    #[target_feature(enable = "avx2,fma,f16c")]
    unsafe fn load<const Q: u8>(p: *const u8, row: usize) -> __m256 {
        // SAFETY: the caller keeps `row` inside the block.
        unsafe {
            match Q {
                0 => _mm256_loadu_ps(p.cast::<f32>().add(row * LANES)),
                1 => _mm256_cvtph_ps(_mm_loadu_si128(p.cast::<u16>().add(row * LANES).cast())),
                _ => _mm256_cvtepi32_ps(_mm256_cvtepu8_epi32(_mm_loadl_epi64(
                    p.add(row * LANES).cast(),
                ))),
            }
        }
    }

    /// The AVX2 path of `Layout::blocks` for f32 (`Q` = 0) and f16 (1)
    /// codes in `S` sets (3, or 1 for joint colour, whose one load per
    /// component serves the three channels): `codes` points at `nb` blocks
    /// of `block_len` codes. Two blocks a step share each broadcast χ.
    ///
    /// # Safety
    /// The CPU has AVX2, FMA and F16C; `codes` covers `nb · block_len`
    /// codes; `k · S ≤ block_len / LANES`; `chi.len() ≥ 3k`; `res.len() ≥ 24·nb`.
    #[target_feature(enable = "avx2,fma,f16c")]
    pub(super) unsafe fn blocks<const Q: u8, const S: usize>(
        codes: *const u8,
        block_len: usize,
        nb: usize,
        k: usize,
        chi: &[f32],
        base: [f32; 3],
        res: &mut [f32],
    ) {
        assert!(chi.len() >= 3 * k && res.len() >= nb * 3 * LANES && S * k * LANES <= block_len);
        let bytes = block_len * if Q == 0 { 4 } else { 2 };
        // Row of component kk, channel ch.
        let row = |kk: usize, ch: usize| kk * S + if S == 3 { ch } else { 0 };
        let c = chi.as_ptr();
        let o = res.as_mut_ptr();
        let mut b = 0;
        // SAFETY: within the caller's guarantees (b + 1 < nb in the loop).
        unsafe {
            while b + 2 <= nb {
                let x = codes.add(b * bytes);
                let y = x.add(bytes);
                prefetch(x.wrapping_add(PREFETCH_BYTES), 2 * bytes);
                let mut a0 = _mm256_set1_ps(base[0]);
                let mut a1 = _mm256_set1_ps(base[1]);
                let mut a2 = _mm256_set1_ps(base[2]);
                let (mut b0, mut b1, mut b2) = (a0, a1, a2);
                for kk in 0..k {
                    let r = kk * 3;
                    let (c0, c1, c2) = (
                        _mm256_set1_ps(*c.add(r)),
                        _mm256_set1_ps(*c.add(r + 1)),
                        _mm256_set1_ps(*c.add(r + 2)),
                    );
                    if S == 3 {
                        a0 = _mm256_fmadd_ps(load::<Q>(x, r), c0, a0);
                        a1 = _mm256_fmadd_ps(load::<Q>(x, r + 1), c1, a1);
                        a2 = _mm256_fmadd_ps(load::<Q>(x, r + 2), c2, a2);
                        b0 = _mm256_fmadd_ps(load::<Q>(y, r), c0, b0);
                        b1 = _mm256_fmadd_ps(load::<Q>(y, r + 1), c1, b1);
                        b2 = _mm256_fmadd_ps(load::<Q>(y, r + 2), c2, b2);
                    } else {
                        let (u, v) = (load::<Q>(x, kk), load::<Q>(y, kk));
                        a0 = _mm256_fmadd_ps(u, c0, a0);
                        a1 = _mm256_fmadd_ps(u, c1, a1);
                        a2 = _mm256_fmadd_ps(u, c2, a2);
                        b0 = _mm256_fmadd_ps(v, c0, b0);
                        b1 = _mm256_fmadd_ps(v, c1, b1);
                        b2 = _mm256_fmadd_ps(v, c2, b2);
                    }
                }
                let ob = o.add(b * 3 * LANES);
                _mm256_storeu_ps(ob, a0);
                _mm256_storeu_ps(ob.add(LANES), a1);
                _mm256_storeu_ps(ob.add(2 * LANES), a2);
                _mm256_storeu_ps(ob.add(3 * LANES), b0);
                _mm256_storeu_ps(ob.add(4 * LANES), b1);
                _mm256_storeu_ps(ob.add(5 * LANES), b2);
                b += 2;
            }
            if b < nb {
                let x = codes.add(b * bytes);
                let mut a0 = _mm256_set1_ps(base[0]);
                let mut a1 = _mm256_set1_ps(base[1]);
                let mut a2 = _mm256_set1_ps(base[2]);
                let mut z0 = _mm256_setzero_ps();
                let mut z1 = _mm256_setzero_ps();
                let mut z2 = _mm256_setzero_ps();
                let mut kk = 0;
                // Two components a step: six independent sums hide the FMA latency.
                let fma = |acc, kk: usize, ch: usize| {
                    _mm256_fmadd_ps(
                        load::<Q>(x, row(kk, ch)),
                        _mm256_set1_ps(*c.add(kk * 3 + ch)),
                        acc,
                    )
                };
                while kk + 2 <= k {
                    a0 = fma(a0, kk, 0);
                    a1 = fma(a1, kk, 1);
                    a2 = fma(a2, kk, 2);
                    z0 = fma(z0, kk + 1, 0);
                    z1 = fma(z1, kk + 1, 1);
                    z2 = fma(z2, kk + 1, 2);
                    kk += 2;
                }
                if kk < k {
                    a0 = fma(a0, kk, 0);
                    a1 = fma(a1, kk, 1);
                    a2 = fma(a2, kk, 2);
                }
                let ob = o.add(b * 3 * LANES);
                _mm256_storeu_ps(ob, _mm256_add_ps(a0, z0));
                _mm256_storeu_ps(ob.add(LANES), _mm256_add_ps(a1, z1));
                _mm256_storeu_ps(ob.add(2 * LANES), _mm256_add_ps(a2, z2));
            }
        }
    }

    /// The 8-bit AVX2 path (see the module docs): `codes` holds `nb` blocks
    /// of `p · sets · 8` codes, `chi_q` the packed 16-bit χ ([⌈k/2⌉][3]).
    ///
    /// # Safety
    /// The CPU has AVX2; `1 ≤ k ≤ p`; `sets` is 1 or 3.
    #[allow(clippy::too_many_arguments)]
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn blocks_u8(
        codes: &[u8],
        p: usize,
        sets: usize,
        nb: usize,
        k: usize,
        chi_q: &[i32],
        base: [f32; 3],
        step: [f32; 3],
        res: &mut [f32],
    ) {
        let bl = p * sets * LANES;
        assert!(k >= 1 && k <= p && codes.len() >= nb * bl && res.len() >= nb * 3 * LANES);
        assert!(sets == 1 || sets == 3);
        assert!(chi_q.len() >= k.div_ceil(2) * 3);
        let pairs = p / 2;
        // Components 0..2·full come from whole pairs; an odd k uses one more
        // row: half a pair (its partner's χ is 0) or the odd last component.
        let full = k / 2;
        let tail_pair = k % 2 == 1 && k - 1 < 2 * pairs;
        let tail_single = k % 2 == 1 && !tail_pair;
        let q = chi_q.as_ptr();
        let finish = |acc: __m256i, ch: usize| {
            // base + step·acc, as the scalar path rounds it.
            _mm256_add_ps(
                _mm256_set1_ps(base[ch]),
                _mm256_mul_ps(_mm256_set1_ps(step[ch]), _mm256_cvtepi32_ps(acc)),
            )
        };
        let o = res.as_mut_ptr();
        let mut b = 0;
        // SAFETY: every row read lies in blocks b, b + 1 < nb; chi_q holds
        // ⌈k/2⌉·3 values.
        unsafe {
            let pair_row = |blk: *const u8, j: usize, ch: usize| {
                let at = (j * sets + super::set_of(sets, ch)) * 16;
                _mm256_cvtepu8_epi16(_mm_loadu_si128(blk.add(at).cast()))
            };
            let single_row = |blk: *const u8, ch: usize| {
                let at = pairs * 16 * sets + super::set_of(sets, ch) * 8;
                _mm256_cvtepu8_epi32(_mm_loadl_epi64(blk.add(at).cast()))
            };
            let cp = codes.as_ptr();
            while b + 2 <= nb {
                let x = cp.add(b * bl);
                let y = x.add(bl);
                prefetch(x.wrapping_add(PREFETCH_BYTES), 2 * bl);
                let mut a = [_mm256_setzero_si256(); 3];
                let mut c = [_mm256_setzero_si256(); 3];
                for j in 0..full + tail_pair as usize {
                    for ch in 0..3 {
                        let w = _mm256_set1_epi32(*q.add(j * 3 + ch));
                        a[ch] = _mm256_add_epi32(a[ch], _mm256_madd_epi16(pair_row(x, j, ch), w));
                        c[ch] = _mm256_add_epi32(c[ch], _mm256_madd_epi16(pair_row(y, j, ch), w));
                    }
                }
                if tail_single {
                    for ch in 0..3 {
                        let w = _mm256_set1_epi32(*q.add(full * 3 + ch));
                        a[ch] = _mm256_add_epi32(a[ch], _mm256_madd_epi16(single_row(x, ch), w));
                        c[ch] = _mm256_add_epi32(c[ch], _mm256_madd_epi16(single_row(y, ch), w));
                    }
                }
                let ob = o.add(b * 3 * LANES);
                for ch in 0..3 {
                    _mm256_storeu_ps(ob.add(ch * LANES), finish(a[ch], ch));
                    _mm256_storeu_ps(ob.add((3 + ch) * LANES), finish(c[ch], ch));
                }
                b += 2;
            }
            if b < nb {
                let x = cp.add(b * bl);
                let mut a = [_mm256_setzero_si256(); 3];
                for j in 0..full + tail_pair as usize {
                    for ch in 0..3 {
                        let w = _mm256_set1_epi32(*q.add(j * 3 + ch));
                        a[ch] = _mm256_add_epi32(a[ch], _mm256_madd_epi16(pair_row(x, j, ch), w));
                    }
                }
                if tail_single {
                    for ch in 0..3 {
                        let w = _mm256_set1_epi32(*q.add(full * 3 + ch));
                        a[ch] = _mm256_add_epi32(a[ch], _mm256_madd_epi16(single_row(x, ch), w));
                    }
                }
                let ob = o.add(b * 3 * LANES);
                for ch in 0..3 {
                    _mm256_storeu_ps(ob.add(ch * LANES), finish(a[ch], ch));
                }
            }
        }
    }

    /// Writes one block's results, planar `[channel][lane]` (24 floats at
    /// `r`), to eight consecutive RGB pixels at `o` (24 interleaved floats):
    /// a 3 × 8 transpose by three lane permutes and two blends per vector.
    ///
    /// # Safety
    /// The CPU has AVX2; `r` and `o` each cover 24 floats.
    #[inline]
    #[target_feature(enable = "avx2")]
    pub(super) unsafe fn store_rgb8(r: *const f32, o: *mut f32) {
        // SAFETY: the caller's guarantee.
        unsafe {
            let (a, b, c) = (
                _mm256_loadu_ps(r),
                _mm256_loadu_ps(r.add(LANES)),
                _mm256_loadu_ps(r.add(2 * LANES)),
            );
            // Output vector j holds the pixel lanes idx_j, alternating R G B
            // from channel (j·2) mod 3 on (R0 G0 B0 R1 …, B2 R3 G3 …, G5 B5 R6 …).
            let i0 = _mm256_setr_epi32(0, 0, 0, 1, 1, 1, 2, 2);
            let i1 = _mm256_setr_epi32(2, 3, 3, 3, 4, 4, 4, 5);
            let i2 = _mm256_setr_epi32(5, 5, 6, 6, 6, 7, 7, 7);
            let p = |i| {
                (
                    _mm256_permutevar8x32_ps(a, i),
                    _mm256_permutevar8x32_ps(b, i),
                    _mm256_permutevar8x32_ps(c, i),
                )
            };
            let (r0, g0, b0) = p(i0);
            let (r1, g1, b1) = p(i1);
            let (r2, g2, b2) = p(i2);
            // Blend masks: bit i set takes the second operand at position i.
            let v0 = _mm256_blend_ps::<0x24>(_mm256_blend_ps::<0x92>(r0, g0), b0);
            let v1 = _mm256_blend_ps::<0x49>(_mm256_blend_ps::<0x24>(r1, g1), b1);
            let v2 = _mm256_blend_ps::<0x92>(_mm256_blend_ps::<0x49>(r2, g2), b2);
            _mm256_storeu_ps(o, v0);
            _mm256_storeu_ps(o.add(LANES), v1);
            _mm256_storeu_ps(o.add(2 * LANES), v2);
        }
    }

    #[inline]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn hsum(v: __m256) -> f32 {
        let s = _mm_add_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps(v, 1));
        let s = _mm_add_ps(s, _mm_movehl_ps(s, s));
        let s = _mm_add_ss(s, _mm_shuffle_ps(s, s, 1));
        _mm_cvtss_f32(s)
    }

    /// See `super::dot3`.
    ///
    /// # Safety
    /// The CPU has AVX2 and FMA; `planes.len() == 3 · a.len()`.
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn dot3(a: &[f32], planes: &[f32]) -> [f32; 3] {
        let n = a.len();
        assert_eq!(planes.len(), 3 * n);
        let (pa, pl) = (a.as_ptr(), planes.as_ptr());
        let mut acc = [_mm256_setzero_ps(); 3];
        let mut i = 0;
        // SAFETY: i + 8 ≤ n in the loop; the planes hold 3n values.
        unsafe {
            while i + 8 <= n {
                let x = _mm256_loadu_ps(pa.add(i));
                acc[0] = _mm256_fmadd_ps(x, _mm256_loadu_ps(pl.add(i)), acc[0]);
                acc[1] = _mm256_fmadd_ps(x, _mm256_loadu_ps(pl.add(n + i)), acc[1]);
                acc[2] = _mm256_fmadd_ps(x, _mm256_loadu_ps(pl.add(2 * n + i)), acc[2]);
                i += 8;
            }
            let mut out = [hsum(acc[0]), hsum(acc[1]), hsum(acc[2])];
            for j in i..n {
                for ch in 0..3 {
                    out[ch] += a[j] * planes[ch * n + j];
                }
            }
            out
        }
    }

    /// See `super::read_once`.
    ///
    /// # Safety
    /// The CPU has AVX2.
    #[target_feature(enable = "avx2")]
    pub(super) unsafe fn sum_bytes(c: &[u8]) -> u64 {
        let mut acc = [_mm256_setzero_si256(); 4];
        let blocks = c.len() / 128;
        let p = c.as_ptr();
        // SAFETY: every load lies within the first blocks·128 bytes.
        unsafe {
            for b in 0..blocks {
                for j in 0..4 {
                    let v = _mm256_loadu_si256(p.add(b * 128 + j * 32).cast());
                    acc[j] = _mm256_add_epi64(acc[j], v);
                }
            }
            let mut lanes = [0u64; 4];
            let s = _mm256_add_epi64(
                _mm256_add_epi64(acc[0], acc[1]),
                _mm256_add_epi64(acc[2], acc[3]),
            );
            _mm256_storeu_si256(lanes.as_mut_ptr().cast(), s);
            let tail = super::sum_words(&c[blocks * 128..]);
            lanes.iter().fold(tail, |a, &b| a.wrapping_add(b))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rgb_transpose_interleaves_the_channels() {
        if !Kernel::Avx2.available() {
            return;
        }
        #[cfg(target_arch = "x86_64")]
        {
            let planar: Vec<f32> = (0..24).map(|i| i as f32).collect();
            let mut out = [0.0f32; 24];
            // SAFETY: the CPU has AVX2 (checked); both cover 24 floats.
            unsafe { avx2::store_rgb8(planar.as_ptr(), out.as_mut_ptr()) };
            for lane in 0..LANES {
                for ch in 0..3 {
                    assert_eq!(out[lane * 3 + ch], planar[ch * LANES + lane]);
                }
            }
        }
    }

    #[test]
    fn read_once_sums_every_byte() {
        let bytes: Vec<u8> = (0..100_003u32).map(|i| (i * 7 % 251) as u8).collect();
        let words = sum_words(&bytes);
        assert_eq!(read_once(&bytes), words);
        // The same sum however the bytes are cut.
        let (a, b) = bytes.split_at(65_536);
        assert_eq!(sum_words(a).wrapping_add(sum_words(b)), words);
    }
}
