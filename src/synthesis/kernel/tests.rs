//! Tests of the kernel: the AVX2 transpose, the memory-bound reader, and
//! the scalar and AVX2 paths against each other and against the relit image
//! computed from the definition (through [`Relighter`], whose test models
//! and reference live in `relight.rs`'s tests).

use super::scalar::sum_words;
use super::*;
use crate::synthesis::relight::Relighter;
use crate::synthesis::relight::tests::{
    assert_close, assert_within, light, models, negatives, reference, reference_unclamped,
    u8_allowance,
};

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
fn the_block_scatter_writes_each_lane_to_its_pixel() {
    if !Kernel::Avx2.available() {
        return;
    }
    #[cfg(target_arch = "x86_64")]
    {
        let planar: Vec<f32> = (0..24).map(|i| 1.0 + i as f32).collect();
        // Pixels out of order and apart, some neighbours: each gets its
        // three values and no other pixel is touched.
        let idx: [u16; LANES] = [9, 3, 4, 0, 15, 7, 8, 12];
        let base = 2;
        let mut out = vec![-1.0f32; 3 * 20];
        // SAFETY: the CPU has AVX2 (checked); every pixel lies in `out`.
        unsafe { avx2::scatter_rgb8(planar.as_ptr(), out.as_mut_ptr(), base, &idx) };
        for px in 0..20 {
            let lane = idx.iter().position(|&i| base + i as usize == px);
            for ch in 0..3 {
                let want = lane.map_or(-1.0, |l| planar[ch * LANES + l]);
                assert_eq!(out[px * 3 + ch], want, "pixel {px} channel {ch}");
            }
        }
    }
}

#[test]
fn simd_and_scalar_clamps_agree() {
    if !Kernel::Avx2.available() {
        return;
    }
    #[cfg(target_arch = "x86_64")]
    for last_lanes in [1, 3, 8] {
        // Four blocks: all ≥ 0; negatives in the first lanes; a NaN alone;
        // the last with negatives in and past its real lanes.
        let mut res: Vec<f32> = (0..4 * 24).map(|i| (i % 7) as f32 * 0.5).collect();
        res[24 + 2] = -0.25;
        res[24 + 8 + 5] = -3.0;
        res[24 + 16 + 5] = -1.0;
        res[48 + 9] = f32::NAN;
        res[72] = -0.5;
        res[72 + 16 + 6] = -7.0;
        let mut a = res.clone();
        let want = scalar::clamp_blocks(&mut res, last_lanes);
        // SAFETY: the CPU has AVX2 (checked); whole blocks.
        let got = unsafe { avx2::clamp_blocks(&mut a, last_lanes) };
        assert_eq!(got, want, "last_lanes {last_lanes}");
        assert_eq!(want.0, if last_lanes > 6 { 4 } else { 3 });
        assert_eq!(want.1, if last_lanes > 6 { -7.0 } else { -3.0 });
        assert!(res.iter().all(|v| *v >= 0.0));
        assert_eq!(a, res);
    }
}

#[test]
fn clamps_count_pixels_that_are_not_finite() {
    // Three blocks: +∞ in one pixel and −∞ in another; a pixel with NaN
    // and +∞; in the last block a NaN that is padding unless all its
    // lanes are real.
    let mut res: Vec<f32> = (0..3 * 24).map(|i| (i % 5) as f32).collect();
    res[3] = f32::INFINITY;
    res[8 + 5] = f32::NEG_INFINITY;
    res[24 + 2] = f32::INFINITY;
    res[24 + 16 + 2] = f32::NAN;
    res[48 + 6] = f32::NAN;
    for last_lanes in [4, 8] {
        let mut s = res.clone();
        let want = scalar::clamp_blocks(&mut s, last_lanes);
        let non_finite = if last_lanes == 8 { 4 } else { 3 };
        assert_eq!(want, (1, f32::NEG_INFINITY, non_finite), "{last_lanes}");
        // NaN and −∞ become 0, +∞ stays (the relighter refuses the frame).
        assert_eq!((s[3], s[13], s[42], s[54]), (f32::INFINITY, 0.0, 0.0, 0.0));
        #[cfg(target_arch = "x86_64")]
        if Kernel::Avx2.available() {
            let mut a = res.clone();
            // SAFETY: the CPU has AVX2 (checked); whole blocks.
            let got = unsafe { avx2::clamp_blocks(&mut a, last_lanes) };
            assert_eq!(got, want, "{last_lanes}");
            assert_eq!(a, s);
        }
    }
}

#[test]
fn run_blocks_and_indexed_lanes_write_every_pixel_once() {
    // Slots in runs of every length from 1 to 20 (runs' tails, short runs
    // and whole blocks), over more than one tile; f32 codes, P = 1, each
    // pixel's code its own index: the relit value names the pixel.
    let npx = 40_000usize;
    let mut slots = Vec::with_capacity(npx);
    let (mut len, mut slot) = (1usize, 0u16);
    while slots.len() < npx {
        slots.extend(std::iter::repeat_n(slot, len.min(npx - slots.len())));
        len = len % 20 + 1;
        slot = (slot + 1) % 5;
    }
    let codes: Vec<f32> = (0..npx).map(|i| i as f32).collect();
    let layout = Layout::from_f32(&slots, 1, 1, &codes);
    assert!(!layout.starts.is_empty() && !layout.index.is_empty());
    let (base, chi) = (vec![[0.0f32; 3]; 5], [1.0f32, 2.0, 3.0].repeat(5));
    for kernel in [Kernel::Scalar, Kernel::Avx2] {
        let frame = Frame {
            k: 1,
            base: &base,
            chi: &chi,
            chi_q: &[],
            q_scale: &[],
        };
        if !kernel.available() {
            continue;
        }
        let mut out = vec![-1.0f32; npx * 3];
        layout.render(kernel, &[frame], &mut [&mut out[..]]);
        for (px, v) in out.chunks_exact(3).enumerate() {
            let i = px as f32;
            assert_eq!(v, [i, 2.0 * i, 3.0 * i], "{kernel:?} pixel {px}");
        }
    }
}

#[test]
fn kernels_resolve_to_what_the_cpu_runs() {
    assert_eq!(Kernel::Scalar.resolve(), Kernel::Scalar);
    let auto = Kernel::Auto.resolve();
    assert!(auto.available());
    if Kernel::Vnni.available() {
        assert_eq!(auto, Kernel::Vnni);
        assert_eq!(Kernel::Avx2.resolve(), Kernel::Avx2);
    } else if Kernel::Avx2.available() {
        assert_eq!(auto, Kernel::Avx2);
        assert_eq!(Kernel::Vnni.resolve(), Kernel::Avx2);
    } else {
        assert_eq!(auto, Kernel::Scalar);
        assert_eq!(Kernel::Vnni.resolve(), Kernel::Scalar);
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

#[test]
fn simd_and_scalar_kernels_agree_with_the_definition() {
    let mut counted = 0;
    for (name, m) in models() {
        let n = m.covered.len();
        let map = light(n, 0.3);
        let r = Relighter::new(&m).unwrap();
        let pad = r.padding_ratio();
        let big = m.info.width * m.info.height > 10_000;
        assert!(pad >= 1.0 && (!big || pad < 1.2), "{name}: {pad}");
        let p = m.info.components;
        for k in [1, 2, p / 2 + 1, p - 1, p] {
            let want = reference(&m, &map, k);
            let scalar = r.clone().with_kernel(Kernel::Scalar);
            assert_eq!(scalar.kernel(), Kernel::Scalar);
            let (s, clamped) = scalar.render_clamped(&map, k).unwrap();
            // Negative sums are written as 0 and counted: the count is
            // the definition's where no value sits at rounding distance
            // from 0.
            let raw = reference_unclamped(&m, &map, k);
            let (neg, least) = negatives(&raw);
            if raw.iter().all(|v| v.abs() > 1e-3) {
                counted += usize::from(neg > 0);
                assert_eq!(clamped.pixels, neg, "{name} k={k} negative pixels");
                assert!((clamped.min - least).abs() <= 1e-3 * least.abs().max(1.0));
            }
            let extra = u8_allowance(&m, &r.eigen_numbers(&map, k).unwrap());
            assert_within(&s.pixels, &want, extra, &format!("{name} scalar k={k}"));
            for path in [Kernel::Avx2, Kernel::Vnni] {
                if !path.available() {
                    continue;
                }
                let simd = r.clone().with_kernel(path);
                assert_eq!(simd.kernel(), path);
                let (v, simd_clamped) = simd.render_clamped(&map, k).unwrap();
                if raw.iter().all(|v| v.abs() > 1e-3) {
                    assert_eq!(
                        simd_clamped.pixels, neg,
                        "{name} {path:?} k={k} negative pixels"
                    );
                    assert!((simd_clamped.min - least).abs() <= 1e-3 * least.abs().max(1.0));
                }
                if extra > 0.0 {
                    // With the same eigen-numbers the 8-bit paths do the
                    // same integer sums.
                    let e = simd.eigen_numbers(&map, k).unwrap();
                    let (mut a, mut b) = (vec![0.0; v.pixels.len()], vec![0.0; v.pixels.len()]);
                    simd.render_into(&e, &mut a).unwrap();
                    scalar.render_into(&e, &mut b).unwrap();
                    assert_eq!(a, b, "{name} {path:?} vs scalar k={k}");
                    assert_within(&v.pixels, &want, extra, &format!("{name} {path:?} k={k}"));
                } else {
                    assert_close(
                        &v.pixels,
                        &s.pixels,
                        &format!("{name} {path:?} vs scalar k={k}"),
                    );
                }
            }
        }
    }
    assert!(counted > 0, "no model relit a negative pixel");
}

/// Three light planes of 349 cells, padded to `npad` with zeros.
fn light_planes(npad: usize) -> Vec<f32> {
    (0..3 * npad)
        .map(|i| {
            if i % npad < 349 {
                ((i * 13 % 97) as f32) / 97.0
            } else {
                0.0
            }
        })
        .collect()
}

#[test]
fn row_dots_agree_with_the_definition_on_every_path() {
    let npad = padded_cells(349);
    assert_eq!(npad, 352);
    let lights = light_planes(npad);
    // Row counts below, at and past the AVX2 path's four a step.
    for m in [0, 1, 3, 4, 5, 9] {
        let rows: Vec<f32> = (0..m * npad)
            .map(|i| ((i * 31 % 53) as f32 - 26.0) / 64.0)
            .collect();
        let want: Vec<f32> = (0..m * 3)
            .map(|o| {
                let (r, l) = (o / 3, o % 3);
                (0..npad)
                    .map(|i| rows[r * npad + i] as f64 * lights[l * npad + i] as f64)
                    .sum::<f64>() as f32
            })
            .collect();
        // The same rows held in f16 (these values are exact in f16).
        let halves: Vec<f16> = rows.iter().map(|&v| f16::from_f32(v)).collect();
        assert!(halves.iter().zip(&rows).all(|(h, &v)| h.to_f32() == v));
        for kernel in [Kernel::Scalar, Kernel::Avx2, Kernel::Vnni] {
            if !kernel.available() {
                continue;
            }
            let mut out = vec![f32::NAN; m * 3];
            row_dots(kernel, &rows, m, npad, &lights, &mut out);
            assert_within(&out, &want, 1e-5, &format!("{kernel:?} m={m}"));
            let mut out_half = vec![f32::NAN; m * 3];
            row_dots(kernel, &halves, m, npad, &lights, &mut out_half);
            assert_eq!(out_half, out, "{kernel:?} m={m}: f16 rows");
        }
    }
}

#[test]
fn coloured_row_dots_agree_with_the_definition_on_every_path() {
    let npad = padded_cells(349);
    let lights = light_planes(npad);
    // Row counts below, at and past the AVX2 path's twelve a step.
    for m in [0, 3, 9, 12, 15, 27] {
        let rows: Vec<f32> = (0..m * npad)
            .map(|i| ((i * 31 % 53) as f32 - 26.0) / 64.0)
            .collect();
        let want: Vec<f32> = (0..m)
            .map(|r| {
                (0..npad)
                    .map(|i| rows[r * npad + i] as f64 * lights[(r % 3) * npad + i] as f64)
                    .sum::<f64>() as f32
            })
            .collect();
        let halves: Vec<f16> = rows.iter().map(|&v| f16::from_f32(v)).collect();
        for kernel in [Kernel::Scalar, Kernel::Avx2, Kernel::Vnni] {
            if !kernel.available() {
                continue;
            }
            let mut out = vec![f32::NAN; m];
            coloured_row_dots(kernel, &rows, m, npad, &lights, &mut out);
            assert_within(&out, &want, 1e-5, &format!("{kernel:?} m={m}"));
            // Each row's sum is the one row_dots gives it against its plane.
            let mut all = vec![f32::NAN; 3 * m];
            row_dots(kernel, &rows, m, npad, &lights, &mut all);
            let own: Vec<f32> = (0..m).map(|r| all[r * 3 + r % 3]).collect();
            assert_eq!(out, own, "{kernel:?} m={m}: against row_dots");
            let mut out_half = vec![f32::NAN; m];
            coloured_row_dots(kernel, &halves, m, npad, &lights, &mut out_half);
            assert_eq!(out_half, out, "{kernel:?} m={m}: f16 rows");
        }
    }
}

#[test]
fn the_memory_floor_writes_the_whole_image() {
    for (name, model) in models() {
        let r = Relighter::new(&model).unwrap();
        let mut out = vec![f32::NAN; model.info.width * model.info.height * 3];
        let sum = r.stream_floor(&mut out);
        assert!(out.iter().all(|&v| v == (sum & 1) as f32), "{name}");
        assert!(r.kernel_bytes() > 0, "{name}");
    }
}
