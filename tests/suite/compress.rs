//! End-to-end tests of the precomputing phase on small rendered data.

use crate::common;

use eigenlight::input::dataset::{Dataset, OpenOptions};
use eigenlight::metrics::psnr_paper;
use eigenlight::model::rotation::{AngleBins, RotationTable};
use eigenlight::model::{Alignment, Coefficients, ColorBasis, Model, Quantization};
use eigenlight::precompute::compress::{
    CompressOptions, ModelSettings, compress, pixel_maps, reconstruct_maps,
};
use eigenlight::precompute::interpolate::CellSampling;
use eigenlight::progress::Silent;
use eigenlight::scene::SceneKind;

/// All pixels' reflection maps straight from the data, and as the model gives them back.
fn maps_and_reconstruction(ds: &Dataset, model: &Model) -> (Vec<f32>, Vec<f32>) {
    let grid = model.grid().unwrap();
    let n = grid.len();
    let sampling = CellSampling::new(&grid, &ds.directions(), model.info.interpolation)
        .unwrap()
        .in_space(model.info.interpolation_space);
    let band = ds.read_band(0, ds.height, 1, &Silent).unwrap();
    let coeffs = model.coefficients_f32();
    let rot = RotationTable::new(&grid, AngleBins(model.info.angle_bins));
    let (mut truth, mut back) = (Vec::new(), Vec::new());
    let (mut a, mut b) = (vec![0.0; 3 * n], vec![0.0; 3 * n]);
    for px in 0..ds.width * ds.height {
        pixel_maps(&sampling, &band, px, &mut a);
        reconstruct_maps(model, &coeffs, &rot, px, &mut b);
        // Interleave as RGB "pixels" (one per cell) for eq. 17.
        for i in 0..n {
            truth.extend([a[i], a[n + i], a[2 * n + i]]);
            back.extend([b[i], b[n + i], b[2 * n + i]]);
        }
    }
    (truth, back)
}

fn spheres_dataset(w: usize, h: usize) -> (tempfile::TempDir, Dataset) {
    let dir = tempfile::tempdir().unwrap();
    common::render_dataset(
        dir.path(),
        SceneKind::Spheres,
        w,
        h,
        &common::paper_grid_lights(),
    );
    let ds = Dataset::open(dir.path(), OpenOptions::default()).unwrap();
    (dir, ds)
}

/// The model file `compress` makes on a pool of `threads` threads.
fn model_bytes(threads: usize, ds: &Dataset, opts: &CompressOptions) -> Vec<u8> {
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .unwrap()
        .install(|| compress(ds, opts, &Silent).unwrap().to_bytes().unwrap())
}

#[test]
fn unaligned_full_basis_gives_the_maps_back_exactly() {
    let (_dir, ds) = spheres_dataset(16, 12);
    for centred in [true, false] {
        let opts = CompressOptions {
            settings: ModelSettings {
                components: 349,
                alignment: Alignment::None,
                quantization: Quantization::F32,
                ..ModelSettings::default()
            },
            centred,
            ..Default::default()
        };
        let model = compress(&ds, &opts, &Silent).unwrap();
        let (truth, back) = maps_and_reconstruction(&ds, &model);
        let err: f64 = truth
            .iter()
            .zip(&back)
            .map(|(a, b)| ((a - b) as f64).powi(2))
            .sum();
        let norm: f64 = truth.iter().map(|a| (*a as f64).powi(2)).sum();
        let rel = (err / norm).sqrt();
        assert!(rel < 1e-5, "centred {centred}: relative error {rel}");
    }
}

#[test]
fn joint_colour_full_basis_gives_the_maps_back_and_beats_per_channel_per_number() {
    let (_dir, ds) = spheres_dataset(16, 12);
    for alignment in [Alignment::None, Alignment::MajorAxis] {
        // All 3 × 349 coloured components: the maps come back exactly
        // (unaligned: an aligned full basis costs a 1047-column projector
        // per angle bin).
        if alignment == Alignment::None {
            let full = CompressOptions {
                settings: ModelSettings {
                    components: 3 * 349,
                    color: ColorBasis::Joint,
                    alignment,
                    quantization: Quantization::F32,
                    ..ModelSettings::default()
                },
                ..Default::default()
            };
            let model = compress(&ds, &full, &Silent).unwrap();
            assert_eq!(model.coefficients.len(), 16 * 12 * 3 * 349);
            let (truth, back) = maps_and_reconstruction(&ds, &model);
            let psnr = psnr_paper(&truth, &back);
            assert!(psnr >= 90.0, "full joint basis {psnr:.1} dB");
        }
        // The same 30 numbers a pixel: joint P = 30 against per-channel P = 10.
        let psnr_of = |color, p| {
            let opts = CompressOptions {
                settings: ModelSettings {
                    components: p,
                    color,
                    alignment,
                    quantization: Quantization::F32,
                    ..ModelSettings::default()
                },
                angle_bins: 36,
                ..Default::default()
            };
            let model = compress(&ds, &opts, &Silent).unwrap();
            let (truth, back) = maps_and_reconstruction(&ds, &model);
            psnr_paper(&truth, &back)
        };
        let (joint, per_channel) = (
            psnr_of(ColorBasis::Joint, 30),
            psnr_of(ColorBasis::PerChannel, 10),
        );
        eprintln!(
            "{}: joint P = 30 {joint:.2} dB, per-channel P = 10 {per_channel:.2} dB",
            alignment.name()
        );
        assert!(joint > per_channel, "{joint} vs {per_channel}");
    }
}

#[test]
fn alignment_round_trip_does_not_blur() {
    let (_dir, ds) = spheres_dataset(12, 9);
    let opts = CompressOptions {
        settings: ModelSettings {
            components: 349,
            alignment: Alignment::MajorAxis,
            quantization: Quantization::F32,
            ..ModelSettings::default()
        },
        ..Default::default()
    };
    let model = compress(&ds, &opts, &Silent).unwrap();
    let distinct: std::collections::HashSet<u16> = model.angle_bins.iter().copied().collect();
    assert!(distinct.len() > 10, "the scene should give many angles");
    let (truth, back) = maps_and_reconstruction(&ds, &model);
    let psnr = psnr_paper(&truth, &back);
    eprintln!("align → un-align round trip: {psnr:.1} dB");
    assert!(psnr >= 50.0, "round trip PSNR {psnr:.1} dB");
}

#[test]
fn fewer_components_lose_gracefully_and_alignment_helps_at_small_p() {
    let (_dir, ds) = spheres_dataset(40, 30);
    let mut results = Vec::new();
    for p in [3, 10] {
        for alignment in [Alignment::None, Alignment::MajorAxis] {
            let opts = CompressOptions {
                settings: ModelSettings {
                    components: p,
                    alignment,
                    quantization: Quantization::F32,
                    ..ModelSettings::default()
                },
                ..Default::default()
            };
            let model = compress(&ds, &opts, &Silent).unwrap();
            let (truth, back) = maps_and_reconstruction(&ds, &model);
            let psnr = psnr_paper(&truth, &back);
            eprintln!("P = {p}, {}: {psnr:.2} dB", alignment.name());
            results.push(psnr);
        }
    }
    assert!(
        results[2] > results[0] && results[3] > results[1],
        "{results:?}"
    );
}

#[test]
fn clustered_pca_reconstructs_better_than_one_basis() {
    let (_dir, ds) = spheres_dataset(40, 30);
    for alignment in [Alignment::None, Alignment::MajorAxis] {
        let psnr_of = |clusters, quantization| {
            let opts = CompressOptions {
                settings: ModelSettings {
                    components: 10,
                    color: ColorBasis::Joint,
                    alignment,
                    quantization,
                    clusters,
                    ..ModelSettings::default()
                },
                angle_bins: 36,
                ..Default::default()
            };
            let model = compress(&ds, &opts, &Silent).unwrap();
            assert_eq!(model.clusters(), clusters);
            if clusters > 1 {
                assert_eq!(model.cluster.len(), 40 * 30);
                assert_eq!(model.basis.len(), clusters * 10 * 3 * 349);
                // Every cluster has pixels.
                for c in 0..clusters as u16 {
                    assert!(model.cluster.contains(&c), "cluster {c} is empty");
                }
            }
            // The file round trip keeps it.
            // (The energies pass through JSON text: equal to rounding.)
            let mut back = Model::from_bytes(&model.to_bytes().unwrap(), "m".as_ref()).unwrap();
            for (a, b) in back.info.energy.iter().zip(&model.info.energy) {
                assert!((a - b).abs() <= 1e-15, "{a} vs {b}");
            }
            back.info.energy = model.info.energy.clone();
            assert!(back == model, "the model changed in its file");
            let (truth, back) = maps_and_reconstruction(&ds, &model);
            psnr_paper(&truth, &back)
        };
        let one = psnr_of(1, Quantization::F32);
        let four = psnr_of(4, Quantization::F32);
        let four_u8 = psnr_of(4, Quantization::U8);
        eprintln!(
            "{}: joint P = 10, K = 1 {one:.2} dB, K = 4 {four:.2} dB (u8 {four_u8:.2} dB)",
            alignment.name()
        );
        assert!(four > one + 1.0, "{four} vs {one}");
        assert!(four_u8 > four - 3.0, "{four_u8} vs {four}");
    }
}

#[test]
fn clustered_models_do_not_depend_on_the_thread_count() {
    let (_dir, ds) = spheres_dataset(20, 15);
    let opts = CompressOptions {
        settings: ModelSettings {
            components: 4,
            color: ColorBasis::PerChannel,
            alignment: Alignment::MajorAxis,
            quantization: Quantization::U8,
            clusters: 3,
            ..ModelSettings::default()
        },
        angle_bins: 36,
        ..Default::default()
    };
    assert!(model_bytes(1, &ds, &opts) == model_bytes(3, &ds, &opts));
    // Bad counts are errors naming the parameter (the CLI adds the flag).
    for bad in [0, 20 * 15 + 1] {
        let e = compress(
            &ds,
            &CompressOptions {
                settings: ModelSettings {
                    clusters: bad,
                    ..opts.settings
                },
                ..opts.clone()
            },
            &Silent,
        )
        .unwrap_err()
        .to_string();
        assert!(
            e.contains(&format!("clusters {bad}")) && !e.contains("--"),
            "{e}"
        );
    }
}

#[test]
fn eight_bit_codes_of_an_image_read_in_bands_are_those_of_its_f32_coefficients() {
    // Read in bands, an 8-bit model's f32 coefficients wait in a temporary
    // file until every value's range is known, then are encoded band by
    // band: the codes, scales and offsets must be those of quantising the
    // f32 model's coefficients at once (clustered or not).
    let (_dir, ds) = spheres_dataset(40, 30);
    let banded = 2 << 20;
    assert!(ds.bands(&ds.band_plan(banded).unwrap()).len() > 1);
    for clusters in [1, 4] {
        let opts = |quantization| CompressOptions {
            settings: ModelSettings {
                components: 3,
                color: ColorBasis::Joint,
                alignment: Alignment::None,
                quantization,
                clusters,
                ..ModelSettings::default()
            },
            statistics_pixels: 300,
            memory_budget: banded,
            ..Default::default()
        };
        let f32_model = compress(&ds, &opts(Quantization::F32), &Silent).unwrap();
        let u8_model = compress(&ds, &opts(Quantization::U8), &Silent).unwrap();
        let Coefficients::F32(values) = &f32_model.coefficients else {
            panic!("f32 asked for")
        };
        let expected = Coefficients::quantize_clustered(
            values.clone(),
            3,
            1,
            &f32_model.cluster,
            f32_model.clusters(),
            Quantization::U8,
        );
        assert_eq!(u8_model.cluster, f32_model.cluster, "K = {clusters}");
        assert!(u8_model.coefficients == expected, "K = {clusters}");
        assert!(matches!(u8_model.coefficients, Coefficients::U8 { .. }));
    }
}

#[test]
fn clusters_fitted_on_the_gathered_sample_fit_as_well_and_do_not_depend_on_threads() {
    // Unaligned clusters over several bands: pass 1 gathers the statistics
    // sample, the clustering is fitted on it and pass 2 assigns each pixel
    // as it projects it (two passes over the data instead of four). One
    // band (the whole image held): the clustering of every pixel's features.
    let (_dir, ds) = spheres_dataset(40, 30);
    let opts = |memory_budget| CompressOptions {
        settings: ModelSettings {
            components: 3,
            color: ColorBasis::Joint,
            alignment: Alignment::None,
            quantization: Quantization::F32,
            clusters: 4,
            ..ModelSettings::default()
        },
        statistics_pixels: 300,
        memory_budget,
        ..Default::default()
    };
    let banded = 2 << 20;
    assert!(ds.bands(&ds.band_plan(banded).unwrap()).len() > 1);
    let whole = compress(&ds, &opts(1 << 30), &Silent).unwrap();
    let gathered = compress(&ds, &opts(banded), &Silent).unwrap();
    let one = compress(
        &ds,
        &CompressOptions {
            settings: ModelSettings {
                clusters: 1,
                ..opts(banded).settings
            },
            ..opts(banded)
        },
        &Silent,
    )
    .unwrap();
    let fit = |m: &Model| {
        let (truth, back) = maps_and_reconstruction(&ds, m);
        psnr_paper(&truth, &back)
    };
    let (w, g, o) = (fit(&whole), fit(&gathered), fit(&one));
    eprintln!(
        "K = 4: every pixel's features {w:.2} dB, the gathered sample's {g:.2} dB; K = 1 {o:.2} dB"
    );
    // Measured: 28.74, 28.78 and 28.35 dB (clusters win little on so small an image).
    assert!(g > w - 0.5 && g > o + 0.2, "{g} vs {w} (K = 1: {o})");
    let mut used = gathered.cluster.clone();
    used.sort_unstable();
    used.dedup();
    assert_eq!(
        used,
        vec![0, 1, 2, 3],
        "every pixel assigned, every cluster used"
    );
    assert!(model_bytes(1, &ds, &opts(banded)) == model_bytes(3, &ds, &opts(banded)));
}

#[test]
fn the_nonnegative_fit_leaves_no_negative_light_in_the_maps() {
    let (_dir, ds) = spheres_dataset(40, 30);
    let least_over_peak = |model: &Model| -> f32 {
        let (_, back) = maps_and_reconstruction(&ds, model);
        let n = model.covered.len();
        // Per pixel (3N values each), its least value over its peak.
        back.chunks_exact(3 * n)
            .map(|px| {
                let peak = px.iter().fold(1e-9f32, |m, &v| m.max(v));
                px.iter().fold(0.0f32, |m, &v| m.min(v)) / peak
            })
            .fold(0.0f32, f32::min)
    };
    for color in [ColorBasis::PerChannel, ColorBasis::Joint] {
        for alignment in [Alignment::None, Alignment::MajorAxis] {
            let opts = |nonnegative| CompressOptions {
                settings: ModelSettings {
                    components: 6,
                    color,
                    alignment,
                    quantization: Quantization::F32,
                    clusters: 2,
                    ..ModelSettings::default()
                },
                nonnegative,
                ..Default::default()
            };
            let plain = compress(&ds, &opts(false), &Silent).unwrap();
            let fitted = compress(&ds, &opts(true), &Silent).unwrap();
            let (before, after) = (least_over_peak(&plain), least_over_peak(&fitted));
            eprintln!("{color:?} {alignment:?}: least/peak {before:.4} → {after:.4}");
            assert!(
                before < -0.05,
                "{color:?} {alignment:?}: the plain fit rings ({before})"
            );
            // A few pixels may stop at the iteration limit a little below.
            assert!(
                after > 0.1 * before,
                "{color:?} {alignment:?}: {before} → {after}"
            );
            let (truth, back) = maps_and_reconstruction(&ds, &fitted);
            let (_, back_plain) = maps_and_reconstruction(&ds, &plain);
            // The constraint costs fidelity, but it stays the same map.
            assert!(psnr_paper(&truth, &back) > psnr_paper(&truth, &back_plain) - 6.0);
        }
    }
}

#[test]
fn aligned_pixels_take_the_angle_that_fits_them_best() {
    // Each pixel's angle is its major axis or one of its 8 neighbours',
    // whichever fits its own maps best: the fit can only improve on the
    // major axis alone, which the pixel's own candidate list starts with.
    let (_dir, ds) = spheres_dataset(40, 30);
    let opts = CompressOptions {
        settings: ModelSettings {
            components: 5,
            alignment: Alignment::MajorAxis,
            quantization: Quantization::F32,
            ..ModelSettings::default()
        },
        ..Default::default()
    };
    let model = compress(&ds, &opts, &Silent).unwrap();
    let grid = model.grid().unwrap();
    let sampling = CellSampling::new(&grid, &ds.directions(), model.info.interpolation).unwrap();
    let band = ds.read_band(0, ds.height, 1, &Silent).unwrap();
    let n = grid.len();
    let mut maps = vec![0.0f32; 3 * n];
    let mut scratch = vec![0.0f32; n];
    let bins = AngleBins(model.info.angle_bins);
    let mut differs = 0;
    for px in 0..ds.width * ds.height {
        pixel_maps(&sampling, &band, px, &mut maps);
        for (i, s) in scratch.iter_mut().enumerate() {
            *s = maps[i] + maps[n + i] + maps[2 * n + i];
        }
        let own = bins.bin(eigenlight::precompute::align::major_axis_angle(
            &grid,
            &scratch,
            opts.threshold,
        ));
        let (x, y) = (px % ds.width, px / ds.width);
        let stored = model.angle_bins[px] as usize;
        differs += usize::from(stored != own);
        // The stored angle is the pixel's own or a neighbour's major axis.
        let mut found = stored == own;
        for yy in y.saturating_sub(1)..(y + 2).min(ds.height) {
            for xx in x.saturating_sub(1)..(x + 2).min(ds.width) {
                pixel_maps(&sampling, &band, yy * ds.width + xx, &mut maps);
                for (i, s) in scratch.iter_mut().enumerate() {
                    *s = maps[i] + maps[n + i] + maps[2 * n + i];
                }
                let b = bins.bin(eigenlight::precompute::align::major_axis_angle(
                    &grid,
                    &scratch,
                    opts.threshold,
                ));
                found |= b == stored;
            }
        }
        assert!(found, "pixel {px}: bin {stored} is no candidate's");
    }
    // Some pixels (near-isotropic maps) are better off with a neighbour's.
    assert!(differs > 0, "every pixel kept its own angle");
}

/// A dataset written from `image(light, x, y)`, `w × h`, lights on the grid.
fn dataset_of(
    w: usize,
    h: usize,
    image: impl Fn([f64; 3], usize, usize) -> [f32; 3],
) -> (tempfile::TempDir, Dataset) {
    use eigenlight::image::RgbImage;
    use eigenlight::input::dataset::{ImageFiles, write_dataset};
    let dir = tempfile::tempdir().unwrap();
    let files = ImageFiles {
        prefix: "olat_",
        ext: "pfm",
        jpeg_quality: 92,
    };
    write_dataset(
        dir.path(),
        &common::paper_grid_lights(),
        &files,
        |d| {
            let mut img = RgbImage::new(w, h);
            for (i, px) in img.pixels.chunks_exact_mut(3).enumerate() {
                px.copy_from_slice(&image(d, i % w, i / w));
            }
            img
        },
        &Silent,
    )
    .unwrap();
    let ds = Dataset::open(dir.path(), OpenOptions::default()).unwrap();
    (dir, ds)
}

#[test]
fn clusters_of_one_pixel_and_empty_clusters_are_handled() {
    // Four pixels with four different reflectances, four clusters: each
    // cluster is one pixel, its mean is that pixel's map, so even P = 1
    // gives every map back; every pixel belongs to exactly one cluster.
    let lobe = |d: [f64; 3], x: usize, y: usize| -> [f32; 3] {
        let k = (y * 2 + x) as f64;
        let v = (d[2].max(0.0).powf(1.0 + 20.0 * k) + 0.1 * k * d[0].max(0.0)) as f32;
        [v, 0.5 * v, (0.2 + 0.2 * k as f32) * v]
    };
    let (_d1, ds) = dataset_of(2, 2, lobe);
    let opts = CompressOptions {
        settings: ModelSettings {
            components: 1,
            color: ColorBasis::Joint,
            quantization: Quantization::F32,
            clusters: 4,
            ..ModelSettings::default()
        },
        ..Default::default()
    };
    let model = compress(&ds, &opts, &Silent).unwrap();
    let mut seen = model.cluster.clone();
    seen.sort_unstable();
    assert_eq!(seen, vec![0, 1, 2, 3], "one pixel a cluster");
    let (truth, back) = maps_and_reconstruction(&ds, &model);
    let peak = truth.iter().fold(0.0f32, |m, v| m.max(v.abs()));
    let worst = truth
        .iter()
        .zip(&back)
        .fold(0.0f32, |m, (a, b)| m.max((a - b).abs()));
    assert!(worst <= 1e-4 * peak, "worst {worst} of peak {peak}");

    // Every pixel alike: k-means can fill one cluster only; the others are
    // empty, and the model is still valid, relights and gives the maps back.
    let (_d2, flat) = dataset_of(5, 4, |d, _, _| {
        let v = d[2].max(0.0) as f32;
        [v, v, v]
    });
    for quantization in [Quantization::F32, Quantization::U8] {
        let model = compress(
            &flat,
            &CompressOptions {
                settings: ModelSettings {
                    quantization,
                    ..opts.settings
                },
                ..opts.clone()
            },
            &Silent,
        )
        .unwrap();
        assert_eq!(model.cluster.len(), 20);
        assert!(
            model
                .cluster
                .iter()
                .all(|&c| (c as usize) < model.clusters())
        );
        let back = Model::from_bytes(&model.to_bytes().unwrap(), "m".as_ref()).unwrap();
        let (truth, maps) = maps_and_reconstruction(&flat, &back);
        let worst = truth
            .iter()
            .zip(&maps)
            .fold(0.0f32, |m, (a, b)| m.max((a - b).abs()));
        assert!(worst <= 1e-2, "{}: worst {worst}", quantization.name());
        eigenlight::synthesis::relight::Relighter::new(&back).unwrap();
    }
}

#[test]
fn statistics_from_a_pixel_sample_lose_little_and_stay_deterministic() {
    use eigenlight::precompute::compress::StatisticsSample;
    // The sample: about `max` pixels, the same every time, all when small.
    let s = StatisticsSample::new(100_000, 10_000);
    let inside = (0..100_000).filter(|&i| s.contains(i)).count();
    assert!((9_000..11_000).contains(&inside), "{inside}");
    assert!(StatisticsSample::new(500, 500).is_all());
    assert!(StatisticsSample::new(500, 0).is_all());
    // No stride: every column of a 64-wide image has sampled pixels.
    let cols: std::collections::HashSet<usize> = (0..100_000)
        .filter(|&i| s.contains(i))
        .map(|i| i % 64)
        .collect();
    assert_eq!(cols.len(), 64);

    let (_dir, ds) = spheres_dataset(48, 32);
    for (alignment, clusters) in [(Alignment::None, 4), (Alignment::MajorAxis, 1)] {
        let opts = |statistics_pixels| CompressOptions {
            settings: ModelSettings {
                components: 12,
                color: ColorBasis::Joint,
                alignment,
                quantization: Quantization::F32,
                clusters,
                ..ModelSettings::default()
            },
            angle_bins: 36,
            statistics_pixels,
            ..Default::default()
        };
        let psnr_of = |m: &Model| {
            let (truth, back) = maps_and_reconstruction(&ds, m);
            psnr_paper(&truth, &back)
        };
        let all = compress(&ds, &opts(0), &Silent).unwrap();
        // Half the 1536 pixels feed the Gram matrices (a few hundred a
        // cluster: the loss shrinks with the sample's size, not its share).
        let sampled = compress(&ds, &opts(768), &Silent).unwrap();
        let (a, b) = (psnr_of(&all), psnr_of(&sampled));
        eprintln!("{alignment:?} K = {clusters}: all pixels {a:.2} dB, 768 sampled {b:.2} dB");
        assert!(b > a - 1.0 && b < a + 0.01, "{b} vs {a}");
        assert!(all != sampled, "the sample changed nothing");
        assert!(model_bytes(1, &ds, &opts(768)) == model_bytes(2, &ds, &opts(768)));
        // A sample of a handful of pixels is refused, naming the option (2
        // pixels once gave a model of energy 0, relit at 14 dB, silently).
        let e = compress(&ds, &opts(2), &Silent).unwrap_err().to_string();
        assert!(e.starts_with("statistics_pixels 2: "), "{e}");
    }
}

/// A dome of `lights` rendered at `w × h` as `ext` (pfm: linear floats;
/// jpg: 8-bit sRGB).
fn dome_dataset(
    scene: SceneKind,
    w: usize,
    h: usize,
    lights: usize,
    ext: &str,
) -> (tempfile::TempDir, Dataset) {
    use eigenlight::input::dataset::{ImageFiles, write_dataset};
    let dir = tempfile::tempdir().unwrap();
    let r = eigenlight::scene::Renderer::new(scene, w, h).unwrap();
    let files = ImageFiles {
        prefix: "l",
        ext,
        jpeg_quality: 92,
    };
    let dirs = eigenlight::input::dome::dome_directions(lights);
    write_dataset(dir.path(), &dirs, &files, |d| r.render(d), &Silent).unwrap();
    let ds = Dataset::open(dir.path(), OpenOptions::default()).unwrap();
    (dir, ds)
}

/// Squared error of the model's maps from the data's, summed.
fn map_error(ds: &Dataset, model: &Model) -> f64 {
    let (truth, back) = maps_and_reconstruction(ds, model);
    truth
        .iter()
        .zip(&back)
        .map(|(a, b)| ((a - b) as f64).powi(2))
        .sum()
}

#[test]
fn folded_projection_of_linear_interpolation_is_the_exact_projection() {
    // Linear interpolation: Φ(Ws − μ) = (ΦW)s − Φμ, so projecting the
    // samples gives the maps' coefficients up to f32 rounding, one basis or
    // clusters (assigned from the whole image held, or in pass 2 from the
    // gathered sample's clustering, by folded features), either colour basis.
    let (_dir, ds) = dome_dataset(SceneKind::Relief, 40, 30, 30, "pfm");
    // Bands of 4 rows beside the gathered sample (256 pixels).
    let banded = 150 << 10;
    assert!(ds.bands(&ds.band_plan(banded).unwrap()).len() > 1);
    for (clusters, memory_budget) in [(1, 1 << 30), (3, 1 << 30), (3, banded)] {
        for color in [ColorBasis::Joint, ColorBasis::PerChannel] {
            let opts = |fold| CompressOptions {
                settings: ModelSettings {
                    components: 6,
                    color,
                    alignment: Alignment::None,
                    quantization: Quantization::F32,
                    clusters,
                    ..ModelSettings::default()
                },
                statistics_pixels: 256,
                memory_budget,
                fold,
                ..Default::default()
            };
            let exact = compress(&ds, &opts(false), &Silent).unwrap();
            let folded = compress(&ds, &opts(true), &Silent).unwrap();
            let what = format!("K = {clusters}, {}, budget {memory_budget}", color.name());
            assert_eq!(exact.info.interpolation.name(), "rbf");
            assert_eq!(folded.cluster, exact.cluster, "{what}");
            let (a, b) = (exact.coefficients_f32(), folded.coefficients_f32());
            let peak = a.iter().fold(0.0f32, |m, v| m.max(v.abs()));
            let worst = a
                .iter()
                .zip(&b)
                .fold(0.0f32, |m, (x, y)| m.max((x - y).abs()));
            assert!(worst <= 1e-4 * peak, "{what}: {worst} of {peak}");
            assert!(a != b, "{what}: the folded path ran (other rounding)");
        }
    }
}

#[test]
fn folded_projection_of_encoded_interpolation_stays_within_its_tolerance() {
    // Encoded interpolation decodes every cell: the fold is fitted on sample
    // pixels and kept only when on others it leaves at most FOLD_TOLERANCE
    // more squared error than the exact projection. Over the whole image
    // it must stay near that bound, one basis or clusters (whole image held,
    // or pass 2 assigning clusters from folded features).
    let (_dir, ds) = dome_dataset(SceneKind::Relief, 64, 48, 30, "jpg");
    // Bands of 10 rows beside the gathered sample (1000 pixels).
    let banded = 600 << 10;
    assert!(ds.bands(&ds.band_plan(banded).unwrap()).len() > 1);
    let bound = 1.0 + 2.0 * eigenlight::precompute::compress::FOLD_TOLERANCE;
    // Joint colour, 8 components, unaligned f32 fits of encoded values.
    let settings = |clusters| ModelSettings {
        components: 8,
        color: ColorBasis::Joint,
        alignment: Alignment::None,
        quantization: Quantization::F32,
        interpolation_space: eigenlight::model::InterpolationSpace::Encoded,
        clusters,
        ..ModelSettings::default()
    };
    for (clusters, memory_budget) in [(1, 1 << 30), (3, 1 << 30), (3, banded)] {
        let opts = |fold| CompressOptions {
            settings: settings(clusters),
            statistics_pixels: 1000,
            memory_budget,
            fold,
            ..Default::default()
        };
        let exact = compress(&ds, &opts(false), &Silent).unwrap();
        let folded = compress(&ds, &opts(true), &Silent).unwrap();
        let what = format!("K = {clusters}, budget {memory_budget}");
        assert!(
            folded.coefficients != exact.coefficients,
            "{what}: the fold was kept"
        );
        let (e, f) = (map_error(&ds, &exact), map_error(&ds, &folded));
        eprintln!(
            "{what}: squared error exact {e:.4e}, folded {f:.4e} ({:.4})",
            f / e
        );
        assert!(f <= bound * e, "{what}: {f} against {e}");
        if memory_budget == banded {
            assert!(model_bytes(1, &ds, &opts(true)) == model_bytes(3, &ds, &opts(true)));
        }
    }
    // With the error at unseen lights known (the chooser's estimate, in
    // 8-bit codes), the fold may change the relit codes by FOLD_SHARE of
    // it (here on check pixels; the whole image within twice that).
    let expected = 4.0;
    let opts = |fold| CompressOptions {
        settings: settings(1),
        statistics_pixels: 1000,
        expected_mse: Some(expected),
        fold,
        ..Default::default()
    };
    let exact = compress(&ds, &opts(false), &Silent).unwrap();
    let folded = compress(&ds, &opts(true), &Silent).unwrap();
    assert!(
        folded.coefficients != exact.coefficients,
        "the fold was kept"
    );
    let (_, a) = maps_and_reconstruction(&ds, &exact);
    let (_, b) = maps_and_reconstruction(&ds, &folded);
    let code = |v: f32| 255.0 * eigenlight::color::linear_to_srgb(v.clamp(0.0, 1.0)) as f64;
    let change = a
        .iter()
        .zip(&b)
        .map(|(&x, &y)| (code(x) - code(y)).powi(2))
        .sum::<f64>()
        / a.len() as f64;
    let share = eigenlight::precompute::compress::FOLD_SHARE;
    eprintln!("expected MSE {expected}: the fold changed the codes by {change:.4e} (MSE)");
    assert!(
        change <= 2.0 * share * expected,
        "{change} against {expected}"
    );
}
