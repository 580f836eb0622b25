//! The synthesis kernel: the data layout the per-pixel sum reads, and the
//! dispatch to its inner loops (`scalar`, any CPU; `avx2`, x86-64 with
//! AVX2 + FMA + F16C). Tests of both paths against the definition are in
//! `tests.rs`.
//!
//! # Layout
//!
//! A model stores its coefficients [H, W, S, P], pixel by pixel, with S = 3
//! *sets* (one per colour plane) or, for joint colour models, S = 1 set that
//! all three channels share (with eigen-numbers χ(k, c) per channel). The kernel
//! wants every multiply-add of a SIMD register to use *one* eigen-number, so
//! it regroups the pixels:
//!
//! - The image is cut into *tiles* of at most [`TILE`] consecutive pixels,
//!   16,384 where the slots are few (so a tile's output, 12 bytes a pixel,
//!   stays in the core's L2 cache while its pixels are written in scattered
//!   order). A tile is one thread's work, so no two threads write pixels of
//!   one tile.
//! - Within a tile the pixels are sorted by *slot* (stable, so in raster
//!   order within a slot): a slot is a distinct (cluster, angle bin) pair in
//!   use (see [`crate::synthesis::rotated`]). The pixels of one tile and one
//!   slot form a *group*; they all use the same eigen-numbers χ(·, θ, ·).
//! - A group is cut into *blocks* of [`LANES`] = 8 pixels (one AVX2 register
//!   of f32; the last block padded with zeros). A block stores its
//!   coefficients planar: `[k][set][lane]`, P·S·LANES values, so the first K
//!   components of a block are one contiguous run and one SIMD load fetches
//!   component k of one set for eight pixels (a joint model's load serves
//!   three FMAs).
//!
//! The kernel then computes, per block and channel, eight sums
//! `base + Σ_k κ_k·χ_k` with one broadcast χ_k per FMA, and writes the eight
//! results to their pixels. A group's runs of consecutive pixels come first
//! as whole *run blocks*, kept by their first pixel and stored by a
//! transpose (every block of an unaligned model but its last; most of a
//! clustered one's, whose clusters come in runs); the other blocks keep
//! each lane's tile-local pixel as `u16`.
//!
//! # Code types
//!
//! - f32 codes are read as they are.
//! - f16 codes are widened with F16C in registers: the kernel never writes
//!   a widened copy of the coefficients.
//! - 8-bit codes are summed in integers: per slot and channel, χ (already
//!   scaled by the per-component scale) is rounded to 16 bits
//!   (χ ≈ s·q, |q| ≤ 32767, fewer bits when K > 257 so that no sum of
//!   K·255·|q| overflows i32), codes of two components sit side by side
//!   (`[k/2][set][lane][2]`, an odd last component `[set][lane]`),
//!   and `vpmaddwd` multiplies and pairs them: one instruction per sixteen
//!   codes. The result is `base + s·Σ code·q`; the rounding of χ adds at most
//!   s/2 per code unit, some 128 times less than the codes' own rounding.
//!
//! # Why (measured, `bench/README.md`, 2-core Sapphire Rapids guest)
//!
//! - SIMD at all: the scalar path (the reference the tests hold the AVX2
//!   path to) is 1.1–4.5× slower for f32 and 8–50× slower for f16 and 8-bit
//!   codes, where it converts in software and unpacks the paired 16-bit χ
//!   code by code.
//! - Integer sums for 8-bit codes: they are a quarter of f32's bytes for the
//!   same multiply-adds, and the integer kernel (a widen, a `vpmaddwd` and
//!   an add per 16 codes) is the fastest kernel in absolute terms (320×240,
//!   P = 25, aligned: 2,615 fps against 1,866 for f16 and 1,300 for f32),
//!   though bound by the core rather than the cache.
//! - Blocks sorted by slot within tiles: unaligned P = 25 models run at
//!   1.03–1.86× the time of reading their coefficient bytes once (the memory
//!   bound) and 0.89–1.48× of reading them and writing the image; aligned
//!   models reach 1.24–3.10×, because a third of the pixels of a real aligned
//!   model change bin from pixel to pixel and their blocks are stored one
//!   pixel at a time. The padding of groups' last blocks costs 2–3 % more
//!   bytes read.
//! - Contiguous blocks are stored by an AVX2 3 × 8 transpose, 20 % faster
//!   than pixel by pixel; indexed blocks are regrouped by pixel in registers
//!   and stored 12 bytes a pixel, and the clamp at 0 takes a mask a block
//!   (2-core AMD EPYC guest, a clustered 320×240 model: the two had been a
//!   quarter of the sum's time as scalar loops).
//! - Frames in one pass (`Layout::render` of several frames): a sequence of
//!   f32 models at 1024×1024 shares each pass over the coefficients among
//!   eight frames (batch relighting 2.36× faster than frame by frame).
//!
//! # Paths
//!
//! [`Kernel::Vnni`] (the AVX2 path with AVX-512 VNNI's one-instruction
//! multiply-add for 8-bit codes), [`Kernel::Avx2`] (AVX2 + FMA + F16C),
//! chosen at run time by `is_x86_feature_detected!`, and
//! [`Kernel::Scalar`] (plain Rust, any CPU) read the same layout; `tests.rs` checks that they agree with each other
//! and with the relit image computed from the definition.

use half::f16;
use rayon::prelude::*;

#[cfg(target_arch = "x86_64")]
mod avx2;
pub(crate) mod scalar;
#[cfg(test)]
mod tests;

/// Pixels per block: one AVX2 register of f32.
pub const LANES: usize = 8;
/// Most pixels per tile (tile-local indices are `u16`).
pub const TILE: usize = 1 << 16;
/// Pixels per tile of a layout with few slots: 192 KB of output.
const SMALL_TILE: usize = 1 << 14;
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
    /// [`Kernel::Avx2`] whose 8-bit sums multiply and add in one AVX-512
    /// VNNI instruction (`vpdpwssd` on 256 bits, AVX-512 VL): the same
    /// integer sums, so the same images bit for bit.
    Vnni,
}

impl Kernel {
    /// Whether this CPU can run `self` (`Auto` and `Scalar` always can).
    pub fn available(self) -> bool {
        match self {
            Kernel::Auto | Kernel::Scalar => true,
            Kernel::Avx2 => avx2_available(),
            Kernel::Vnni => vnni_available(),
        }
    }

    /// `Auto` resolved to what this CPU runs; a path the CPU lacks falls
    /// back to `Scalar`.
    pub fn resolve(self) -> Kernel {
        match self {
            Kernel::Auto | Kernel::Vnni if vnni_available() => Kernel::Vnni,
            Kernel::Auto | Kernel::Avx2 | Kernel::Vnni if avx2_available() => Kernel::Avx2,
            _ => Kernel::Scalar,
        }
    }

    /// Name for logs and benchmark ids.
    pub fn name(self) -> &'static str {
        match self {
            Kernel::Auto => "auto",
            Kernel::Scalar => "scalar",
            Kernel::Avx2 => "avx2",
            Kernel::Vnni => "avx2+vnni",
        }
    }

    /// Whether `self` runs the AVX2 inner loops (with or without VNNI).
    fn avx2(self) -> bool {
        matches!(self, Kernel::Avx2 | Kernel::Vnni)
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

#[cfg(target_arch = "x86_64")]
fn vnni_available() -> bool {
    avx2_available()
        && is_x86_feature_detected!("avx512vnni")
        && is_x86_feature_detected!("avx512vl")
}

#[cfg(not(target_arch = "x86_64"))]
fn vnni_available() -> bool {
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
    /// Leading blocks whose eight pixels are consecutive ("run blocks"),
    /// each stored by a transpose at its first pixel.
    run_blocks: u32,
    /// Start of the run blocks' tile-local first pixels in `Layout::starts`.
    starts: u32,
    /// Start of the tile-local pixel indices of the pixels after the run
    /// blocks (group positions `8·run_blocks ..`) in `Layout::index`.
    index: u32,
}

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
    /// Tile-local first pixels of run blocks.
    starts: Vec<u16>,
    /// Tile-local pixels of the other blocks' lanes.
    index: Vec<u16>,
    units: Vec<Unit>,
    /// Per tile, its range of `units`: a tile is one thread's work, so no
    /// two threads write pixels of one tile (no false sharing).
    tiles: Vec<(u32, u32)>,
    /// Pixels of a tile (the last may have fewer): tile t holds pixels
    /// t·tile_px .. (t + 1)·tile_px.
    tile_px: usize,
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
        // The largest |χ|, NaN if any is NaN (f32::max would skip it).
        let m = (0..k).fold(0.0f32, |m, kk| {
            let a = chi[kk * 3 + ch].abs();
            if a.is_nan() || a > m { a } else { m }
        });
        step[ch] = if !m.is_finite() {
            // χ overflowed (or the light map did): a NaN step makes every
            // pixel of the slot NaN, which the clamp pass counts, instead
            // of dropping the components silently.
            f32::NAN
        } else if m > 0.0 {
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

/// Where [`Layout`] reads the coefficients it lays out: the whole image's
/// (a slice), or a source that makes them a run of pixels at a time (a
/// coded model's planes decoded a band at a time), so that they need not
/// be held twice.
pub(crate) trait CoefficientSource<T> {
    /// The coefficients `[pixel][per]` of the pixels `range`; ranges are
    /// asked for in increasing order, each after the last.
    fn pixels(&mut self, range: std::ops::Range<usize>, per: usize) -> crate::Result<&[T]>;
}

impl<T> CoefficientSource<T> for &[T] {
    fn pixels(&mut self, range: std::ops::Range<usize>, per: usize) -> crate::Result<&[T]> {
        Ok(&self[range.start * per..range.end * per])
    }
}

impl Layout {
    /// Lays out the coefficients of `src` ([pixel][sets][P]) for pixels
    /// whose slots are `slots`, asking `src` for each kernel tile's pixels
    /// in turn.
    fn build<T: Copy + Default + Send + Sync>(
        slots: &[u16],
        p: usize,
        sets: usize,
        src: &mut dyn CoefficientSource<T>,
        paired: bool,
        wrap: impl Fn(Vec<T>) -> Codes,
    ) -> crate::Result<Layout> {
        assert!(sets == 1 || sets == 3, "1 or 3 coefficient sets");
        let npx = slots.len();
        let nslots = slots.iter().map(|&s| s as usize + 1).max().unwrap_or(1);
        // Tiles of some SMALL_TILE pixels keep their output in L2 while
        // their groups' blocks write it in scattered order (a 1024×1024
        // clustered frame: the sum 10 % faster than with 65,536), unless
        // the slots are many (aligned models): then up to TILE pixels, so
        // that groups average 512 pixels and padding stays small. At least
        // a tile per thread, and a multiple of the threads (each a tile's
        // work: five tiles on two threads took 1.18× the time of six),
        // where tiles keep 4096 pixels or more.
        let tile_target = (nslots * 512).clamp(SMALL_TILE, TILE);
        let tiles = npx
            .div_ceil(tile_target)
            .next_multiple_of(rayon::current_num_threads().max(1))
            .min(npx / 4096)
            .max(npx.div_ceil(TILE))
            .max(1);
        let tile_px = npx.div_ceil(tiles).max(1);
        let mut groups = Vec::new();
        let mut index: Vec<u16> = Vec::with_capacity(npx);
        let mut starts: Vec<u16> = Vec::new();
        let mut rest: Vec<u32> = Vec::new(); // a group's pixels outside run blocks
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
                // Runs of consecutive pixels give whole blocks stored by a
                // transpose; the rest (runs' tails, short runs) is indexed
                // lane by lane. A clustered model's clusters come in runs
                // (1024×1024: 34 pixels on average, 92 % of the pixels in
                // such blocks).
                let first_start = starts.len();
                rest.clear();
                for run in members.chunk_by(|a, b| b - a == 1) {
                    let whole = run.len() / LANES * LANES;
                    for b in run[..whole].chunks_exact(LANES) {
                        starts.push(b[0] as u16);
                        order.extend(b.iter().map(|&m| t0 as u32 + m));
                    }
                    rest.extend_from_slice(&run[whole..]);
                }
                groups.push(Group {
                    slot: s as u32,
                    tile_base: t0 as u32,
                    first_block: blocks as u32,
                    pixels: c as u32,
                    run_blocks: (starts.len() - first_start) as u32,
                    starts: first_start as u32,
                    index: index.len() as u32,
                });
                index.extend(rest.iter().map(|&m| m as u16));
                order.extend(rest.iter().map(|&m| t0 as u32 + m));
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
        let per = sets * p;
        let mut codes = vec![T::default(); blocks * block_len];
        // A tile's blocks are consecutive and hold only its pixels: filled
        // a tile at a time from its pixels' coefficients.
        let mut b0 = 0usize;
        for (g0, t0) in groups
            .iter()
            .enumerate()
            .filter(|(i, g)| *i == 0 || g.tile_base != groups[i - 1].tile_base)
            .map(|(i, g)| (i, g.tile_base as usize))
            .collect::<Vec<_>>()
        {
            let t1 = (t0 + tile_px).min(npx);
            let b1 = groups[g0..]
                .iter()
                .take_while(|g| g.tile_base as usize == t0)
                .map(|g| g.first_block as usize + (g.pixels as usize).div_ceil(LANES))
                .last()
                .unwrap_or(b0);
            let tile_src = src.pixels(t0..t1, per)?;
            codes[b0 * block_len..b1 * block_len]
                .par_chunks_mut(block_len)
                .zip(lane_px[b0 * LANES..b1 * LANES].par_chunks(LANES))
                .for_each(|(dst, lanes)| {
                    for (lane, &px) in lanes.iter().enumerate() {
                        if px == u32::MAX {
                            continue;
                        }
                        let at = px as usize - t0;
                        let s = &tile_src[at * per..(at + 1) * per];
                        for set in 0..sets {
                            for k in 0..p {
                                dst[code_at(paired, p, sets, k, set, lane)] = s[set * p + k];
                            }
                        }
                    }
                });
            b0 = b1;
        }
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
        Ok(Layout {
            p,
            sets,
            pixels: npx,
            codes: wrap(codes),
            groups,
            starts,
            index,
            units,
            tiles: tile_ranges,
            tile_px,
        })
    }

    /// [`Layout::build`] of a slice holding every pixel's coefficients.
    fn build_slice<T: Copy + Default + Send + Sync>(
        slots: &[u16],
        p: usize,
        sets: usize,
        src: &[T],
        paired: bool,
        wrap: impl Fn(Vec<T>) -> Codes,
    ) -> Layout {
        assert_eq!(src.len(), slots.len() * sets * p, "coefficient count");
        match Self::build(slots, p, sets, &mut { src }, paired, wrap) {
            Ok(layout) => layout,
            Err(_) => unreachable!("a slice gives every pixel's coefficients"),
        }
    }

    /// f32 coefficients, `sets` (3, or 1 for joint colour) sets of P a pixel.
    pub fn from_f32(slots: &[u16], p: usize, sets: usize, src: &[f32]) -> Layout {
        Self::build_slice(slots, p, sets, src, false, Codes::F32)
    }

    /// f16 coefficients.
    pub fn from_f16(slots: &[u16], p: usize, sets: usize, src: &[f16]) -> Layout {
        let bits: Vec<u16> = src.iter().map(|h| h.to_bits()).collect();
        Self::build_slice(slots, p, sets, &bits, false, Codes::F16)
    }

    /// 8-bit codes (the scale and offset are folded into the eigen-numbers).
    pub fn from_u8(slots: &[u16], p: usize, sets: usize, src: &[u8]) -> Layout {
        Self::build_slice(slots, p, sets, src, true, Codes::U8)
    }

    /// 8-bit codes taken from `src` a kernel tile at a time (each pixel's
    /// `sets` × P codes).
    pub fn from_u8_source(
        slots: &[u16],
        p: usize,
        sets: usize,
        src: &mut dyn CoefficientSource<u8>,
    ) -> crate::Result<Layout> {
        Self::build(slots, p, sets, src, true, Codes::U8)
    }

    /// Bytes of coefficient codes, padding included.
    pub fn code_bytes(&self) -> usize {
        self.codes.bytes()
    }

    /// Bytes of pixel indices (run blocks' first pixels and the other
    /// blocks' lanes).
    pub fn index_bytes(&self) -> usize {
        (self.starts.len() + self.index.len()) * 2
    }

    /// What memory alone costs a frame: reads every byte [`Layout::render`]
    /// reads (the codes and the pixel indices) once by [`read_once`] and
    /// writes every value of `out` once, on all threads, doing nothing else.
    /// No per-pixel sum reads less, so its time over this one says how far
    /// from the machine's memory a frame is. Returns the sum read.
    pub fn stream_floor(&self, out: &mut [f32]) -> u64 {
        let codes: &[u8] = match &self.codes {
            Codes::F32(v) => bytemuck::cast_slice(v),
            Codes::F16(v) => bytemuck::cast_slice(v),
            Codes::U8(v) => v,
        };
        let sum = read_once(codes)
            .wrapping_add(read_once(bytemuck::cast_slice(&self.starts)))
            .wrapping_add(read_once(bytemuck::cast_slice(&self.index)));
        out.par_chunks_mut(1 << 14)
            .for_each(|c| c.fill((sum & 1) as f32));
        sum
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
        self.render_span(kernel, frames, 0..self.pixels, outs)
    }

    /// Pixels of a tile: [`Layout::render_span`]'s spans start at a
    /// multiple of it.
    pub fn tile_pixels(&self) -> usize {
        self.tile_px
    }

    /// [`Layout::render`] of the pixels `span` only, into `outs` of
    /// `span.len()` × 3 values each (pixel `span.start` first): the tiles
    /// that hold them, so `span` starts at a multiple of
    /// [`Layout::tile_pixels`] and ends at one or at the last pixel. A
    /// pixel's value is the one [`Layout::render`] gives it.
    pub fn render_span(
        &self,
        kernel: Kernel,
        frames: &[Frame<'_>],
        span: std::ops::Range<usize>,
        outs: &mut [&mut [f32]],
    ) -> Vec<Clamped> {
        let tp = self.tile_px;
        assert!(
            span.start.is_multiple_of(tp)
                && span.start <= span.end
                && (span.end.is_multiple_of(tp) || span.end == self.pixels)
                && span.end <= self.pixels,
            "a span of whole tiles"
        );
        assert_eq!(frames.len(), outs.len(), "one output per frame");
        for (f, o) in frames.iter().zip(outs.iter()) {
            assert_eq!(o.len(), span.len() * 3, "output buffer size");
            assert!(f.k >= 1 && f.k <= self.p, "components");
        }
        let ptrs: Vec<OutPtr> = outs.iter_mut().map(|o| OutPtr(o.as_mut_ptr())).collect();
        let kernel = kernel.resolve();
        let counts: Vec<ClampCounter> = frames.iter().map(|_| ClampCounter::default()).collect();
        let offset = span.start;
        let tiles = &self.tiles[span.start / tp..span.end.div_ceil(tp).min(self.tiles.len())];
        tiles.par_iter().with_max_len(1).for_each_init(
            || vec![0.0f32; UNIT_BLOCKS * 3 * LANES],
            |res, &(u0, u1)| {
                for u in &self.units[u0 as usize..u1 as usize] {
                    let g = &self.groups[u.group as usize];
                    let first = g.first_block as usize + u.block0 as usize;
                    let nb = u.blocks as usize;
                    for ((f, out), count) in frames.iter().zip(&ptrs).zip(&counts) {
                        self.blocks(kernel, first, nb, f, g.slot as usize, res);
                        clamp_blocks(kernel, g, u, res, count);
                        // SAFETY: see `scatter`; the group's tile lies in
                        // `span`, so its pixels less `offset` lie in `out`.
                        unsafe { self.scatter(kernel, g, u, res, *out, offset) };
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
            (Codes::F32(v), Kernel::Avx2 | Kernel::Vnni) => unsafe {
                avx2::blocks_of::<0>(v[r].as_ptr().cast(), sets, bl, nb, k, chi, base, res)
            },
            #[cfg(target_arch = "x86_64")]
            (Codes::F16(v), Kernel::Avx2 | Kernel::Vnni) => unsafe {
                avx2::blocks_of::<1>(v[r].as_ptr().cast(), sets, bl, nb, k, chi, base, res)
            },
            #[cfg(target_arch = "x86_64")]
            (Codes::U8(v), Kernel::Avx2 | Kernel::Vnni) => {
                let (cq, step) = q();
                let vnni = kernel == Kernel::Vnni;
                // SAFETY: also, `Vnni` is only resolved when the CPU has
                // AVX-512 VNNI and VL.
                unsafe { avx2::blocks_u8(vnni, &v[r], self.p, sets, nb, k, cq, base, step, res) }
            }
            (Codes::F32(v), _) => scalar::blocks(&v[r], bl, sets, k, chi, base, res, |x| x),
            (Codes::F16(v), _) => scalar::blocks(&v[r], bl, sets, k, chi, base, res, |x| {
                f16::from_bits(x).to_f32()
            }),
            (Codes::U8(v), _) => {
                let (cq, step) = q();
                scalar::blocks_u8(&v[r], self.p, sets, k, cq, base, step, res)
            }
        }
    }

    /// Writes a unit's results to its pixels.
    ///
    /// # Safety
    /// `out` points to a buffer of floats, 3 a pixel, that holds pixel px at
    /// px − `offset` for every pixel of the unit's tile, and that no one
    /// else reads or writes meanwhile, except other units of this layout,
    /// which write other pixels (every pixel lies in exactly one block lane).
    unsafe fn scatter(
        &self,
        kernel: Kernel,
        g: &Group,
        u: &Unit,
        res: &[f32],
        out: OutPtr,
        offset: usize,
    ) {
        // Pixel px is written at px − offset of `out`.
        let base = g.tile_base as usize - offset;
        for bi in 0..u.blocks as usize {
            let j0 = (u.block0 as usize + bi) * LANES;
            let lanes = LANES.min(g.pixels as usize - j0);
            let r = &res[bi * 3 * LANES..(bi + 1) * 3 * LANES];
            let b = u.block0 as usize + bi;
            if b < g.run_blocks as usize {
                let px0 = base + self.starts[g.starts as usize + b] as usize;
                debug_assert!(px0 + offset + lanes <= self.pixels);
                #[cfg(target_arch = "x86_64")]
                if kernel.avx2() && lanes == LANES {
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
                let at = g.index as usize + j0 - g.run_blocks as usize * LANES;
                let idx = &self.index[at..at + lanes];
                #[cfg(target_arch = "x86_64")]
                if kernel.avx2() && lanes == LANES {
                    let idx: &[u16; LANES] = idx.try_into().expect("a block of indices");
                    // SAFETY: `Avx2` is only resolved when the CPU has it;
                    // every base + i is a pixel of the buffer (see above).
                    unsafe { avx2::scatter_rgb8(r.as_ptr(), out.0, base, idx) };
                    continue;
                }
                for (lane, &i) in idx.iter().enumerate() {
                    debug_assert!(base + offset + (i as usize) < self.pixels);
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
///
/// The same pass counts the pixels whose sum is not finite (an overflow of
/// f32 to ±∞, or NaN): those are no picture at all, and
/// [`crate::synthesis::relight::Relighter`] answers them with an error
/// instead of writing −∞ and NaN as 0 (a black picture).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Clamped {
    /// Pixels with at least one negative channel.
    pub pixels: usize,
    /// The most negative value (0 when none).
    pub min: f32,
    /// Pixels with at least one channel that is NaN or ±∞.
    pub non_finite: usize,
}

impl Clamped {
    /// The counts of two frames (or parts of one) together.
    pub fn merge(self, other: Clamped) -> Clamped {
        Clamped {
            pixels: self.pixels + other.pixels,
            min: self.min.min(other.min),
            non_finite: self.non_finite + other.non_finite,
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
    non_finite: std::sync::atomic::AtomicUsize,
}

impl ClampCounter {
    fn get(&self) -> Clamped {
        use std::sync::atomic::Ordering::Relaxed;
        let bits = self.min_bits.load(Relaxed);
        Clamped {
            pixels: self.pixels.load(Relaxed),
            min: if bits == 0 { 0.0 } else { f32::from_bits(bits) },
            non_finite: self.non_finite.load(Relaxed),
        }
    }
}

/// Clamps a unit's block results ([block][channel][lane]) at 0, counting
/// the pixels (lanes that hold one) with a negative channel and those with
/// a channel that is not finite.
#[inline]
fn clamp_blocks(kernel: Kernel, g: &Group, u: &Unit, res: &mut [f32], count: &ClampCounter) {
    let nb = u.blocks as usize;
    // Real pixels in the unit's last block (earlier blocks are full).
    let last = (u.block0 as usize + nb - 1) * LANES;
    let last_lanes = LANES.min(g.pixels as usize - last);
    let (pixels, least, non_finite) = clamp_counts(kernel, &mut res[..nb * 3 * LANES], last_lanes);
    use std::sync::atomic::Ordering::Relaxed;
    if pixels > 0 {
        count.pixels.fetch_add(pixels, Relaxed);
        count.min_bits.fetch_max(least.to_bits(), Relaxed);
    }
    if non_finite > 0 {
        count.non_finite.fetch_add(non_finite, Relaxed);
    }
}

/// Clamps whole blocks of results at 0 on `kernel`'s path; see
/// `scalar::clamp_blocks` (the pixels below 0, the least value, the
/// pixels not finite).
fn clamp_counts(kernel: Kernel, res: &mut [f32], last_lanes: usize) -> (usize, f32, usize) {
    #[cfg(target_arch = "x86_64")]
    if kernel.avx2() {
        // SAFETY: `Avx2` is only resolved when the CPU has it.
        return unsafe { avx2::clamp_blocks(res, last_lanes) };
    }
    let _ = kernel;
    scalar::clamp_blocks(res, last_lanes)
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

/// `[Σ a·l₀, Σ a·l₁, Σ a·l₂]` over cells: one row of rotated components
/// against the light map's three planes (`planes` holds them one after
/// another, `a.len()` each).
pub(crate) fn dot3(kernel: Kernel, a: &[f32], planes: &[f32]) -> [f32; 3] {
    assert_eq!(planes.len(), 3 * a.len());
    #[cfg(target_arch = "x86_64")]
    if kernel.avx2() {
        // SAFETY: `Avx2` is only resolved when the CPU has it; lengths checked.
        return unsafe { avx2::dot3(a, planes) };
    }
    let _ = kernel;
    scalar::dot3(a, planes)
}

/// `Σ a·b` over cells (a plane of a coloured component against its light
/// plane), in eight partial sums the compiler keeps in one register.
pub(crate) fn dot(a: &[f32], b: &[f32]) -> f32 {
    scalar::dot(a, b)
}

/// Cells of a row of rotated components and of a light plane, padded with
/// zeros to a multiple of the SIMD width so the dot products need no tail.
pub(crate) fn padded_cells(n: usize) -> usize {
    n.div_ceil(LANES) * LANES
}

/// A value of the rows of rotated components the eigen-numbers read: f32,
/// or f16 where the model's coefficients are 8-bit (the rows are then half
/// the bytes a frame reads; see [`crate::synthesis::relight`]).
pub(crate) trait RowValue: Copy + Send + Sync + 'static {
    /// The value widened to f32 (exact for both).
    fn to_f32(self) -> f32;
    /// Eight values from `p` widened to f32 lanes.
    ///
    /// # Safety
    /// The CPU has AVX2 and F16C; `p` points at eight readable values.
    #[cfg(target_arch = "x86_64")]
    unsafe fn load8(p: *const Self) -> std::arch::x86_64::__m256;
}

impl RowValue for f32 {
    #[inline(always)]
    fn to_f32(self) -> f32 {
        self
    }
    #[cfg(target_arch = "x86_64")]
    #[inline(always)]
    unsafe fn load8(p: *const f32) -> std::arch::x86_64::__m256 {
        // SAFETY: the caller's contract.
        unsafe { std::arch::x86_64::_mm256_loadu_ps(p) }
    }
}

impl RowValue for f16 {
    #[inline(always)]
    fn to_f32(self) -> f32 {
        f16::to_f32(self)
    }
    #[cfg(target_arch = "x86_64")]
    #[inline(always)]
    unsafe fn load8(p: *const f16) -> std::arch::x86_64::__m256 {
        use std::arch::x86_64::*;
        // SAFETY: the caller's contract (F16C widens the eight halves).
        unsafe { _mm256_cvtph_ps(_mm_loadu_si128(p.cast())) }
    }
}

/// Eigen-number sums of `m` grey rows of rotated components against the
/// light's three planes: `out[r·3 + l] = Σ_i rows[r·npad + i]·lights[l·npad + i]`,
/// rows and planes [`padded_cells`] long (`npad`); the rows f32 or f16
/// ([`RowValue`]), the sums in f32. The AVX2 path takes four rows a step
/// against each load of a plane.
pub(crate) fn row_dots<T: RowValue>(
    kernel: Kernel,
    rows: &[T],
    m: usize,
    npad: usize,
    lights: &[f32],
    out: &mut [f32],
) {
    assert!(npad.is_multiple_of(LANES) && lights.len() >= 3 * npad && out.len() >= 3 * m);
    assert!(rows.len() >= m * npad, "rows extent");
    #[cfg(target_arch = "x86_64")]
    if kernel.avx2() {
        // SAFETY: `Avx2` is only resolved when the CPU has it; extents checked.
        unsafe { avx2::row_dots(rows, m, npad, lights, out) };
        return;
    }
    let _ = kernel;
    scalar::row_dots(rows, m, npad, lights, out)
}

/// Eigen-number sums of coloured rows against the light's three planes,
/// each row against its own plane: `out[r] = Σ_i rows[r·npad + i]·lights[(r mod 3)·npad + i]`
/// for the `m` rows (a multiple of 3: a component's rows for R, G, B, one
/// after another, as rotated components of a joint colour model are held).
/// One pass over the rows in the order they lie (a pass per plane over
/// every third row took some 1.15× as long: the rows come from L3). The
/// AVX2 path takes twelve rows a step against each load of the three
/// planes; each row's sum is the one [`row_dots`] gives it against its
/// plane.
pub(crate) fn coloured_row_dots<T: RowValue>(
    kernel: Kernel,
    rows: &[T],
    m: usize,
    npad: usize,
    lights: &[f32],
    out: &mut [f32],
) {
    assert!(m.is_multiple_of(3), "rows in threes");
    assert!(npad.is_multiple_of(LANES) && lights.len() >= 3 * npad && out.len() >= m);
    assert!(rows.len() >= m * npad, "rows extent");
    #[cfg(target_arch = "x86_64")]
    if kernel.avx2() {
        // SAFETY: `Avx2` is only resolved when the CPU has it; extents checked.
        unsafe { avx2::coloured_row_dots(rows, m, npad, lights, out) };
        return;
    }
    let _ = kernel;
    scalar::coloured_row_dots(rows, m, npad, lights, out)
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
            scalar::sum_words(c)
        })
        .reduce(|| 0, u64::wrapping_add)
}
