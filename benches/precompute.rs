//! The precompute's inner kernels on one thread, each at the sizes of a
//! 49-light JPEG dome's pass 2 (bench/README.md, issue 37):
//! - `project_rows`: κ = Φx of 4,000 vectors, P = 30 over the 1,047 values
//!   of a joint-colour map and over the 147 samples of a folded pixel, and
//!   P = 16 (the clustering's features) over a map;
//! - `cells_of_rows`: the fixed-point cells of 6,000 sample rows, 349 cells
//!   from 49 lights;
//! - `decode_extended_in_place`: 1,047,000 sRGB values to linear;
//! - `normals`: photometric stereo of 16,384 pixels under the 36 lights
//!   `export-relight`'s `normals.jpg` is made under (Lambertian, with cast
//!   shadows and highlights).
//!
//! `cargo bench --bench precompute`; against another commit, run it there
//! with `-- --save-baseline base` and here with `-- --baseline base`.

use criterion::{BenchmarkId, Criterion, criterion_group, criterion_main};
use eigenlight::precompute::fixed_cells::{FixedWeights, cells_of_rows, quantise_rows};
use eigenlight::precompute::project_rows::{PackedComponents, project_rows};
use std::hint::black_box;
use std::time::Duration;

/// A reproducible pseudo-random sequence in [0, 1).
fn uniform(seed: u64) -> impl FnMut() -> f32 {
    let mut x = seed;
    move || {
        x = x
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (x >> 40) as f32 / (1u64 << 24) as f32
    }
}

fn bench(c: &mut Criterion) {
    let mut g = c.benchmark_group("precompute");
    g.sample_size(20)
        .warm_up_time(Duration::from_millis(300))
        .measurement_time(Duration::from_secs(1));
    let mut u = uniform(7);
    let vectors = 4000;
    for (p, dim) in [(30usize, 1047usize), (30, 147), (16, 1047)] {
        let matrix: Vec<f32> = (0..p * dim).map(|_| u() - 0.5).collect();
        let x: Vec<f32> = (0..vectors * dim).map(|_| u()).collect();
        let packed = PackedComponents::new(&matrix, p);
        let rows: Vec<u32> = (0..vectors as u32).collect();
        let mut out = vec![0.0f32; vectors * p];
        g.bench_function(
            BenchmarkId::new("project_rows", format!("P{p}_D{dim}")),
            |b| b.iter(|| project_rows(&packed, black_box(&x), &rows, &mut out)),
        );
    }
    let (cells, lights, rows) = (349, 49, 6000);
    let w: Vec<f32> = (0..cells * lights)
        .map(|_| (0.3 * u() - 0.1) * 4.0 / lights as f32)
        .collect();
    let fw = FixedWeights::new(&w, cells, lights).expect("the weights fit 16 bits");
    let samples: Vec<Vec<f32>> = (0..lights)
        .map(|_| (0..rows).map(|_| u()).collect())
        .collect();
    let slices: Vec<&[f32]> = samples.iter().map(Vec::as_slice).collect();
    let mut q = Vec::new();
    quantise_rows(&fw, &slices, &mut q);
    let mut maps = vec![0.0f32; rows * cells];
    g.bench_function("cells_of_rows", |b| {
        b.iter(|| cells_of_rows(&fw, black_box(&q), &mut maps))
    });
    let encoded: Vec<f32> = (0..1047 * 1000).map(|_| u()).collect();
    let mut values = encoded.clone();
    g.bench_function("decode_extended_in_place", |b| {
        b.iter(|| {
            values.copy_from_slice(&encoded);
            eigenlight::color::decode_extended_in_place(black_box(&mut values))
        })
    });
    let dirs =
        eigenlight::input::dome::ring_directions(eigenlight::web::relight_format::NORMAL_LIGHTS)
            .expect("the normals' dome");
    let npx = 16384;
    let surface: Vec<([f32; 3], f32)> = (0..npx)
        .map(|_| {
            let (x, y) = (u() - 0.5, u() - 0.5);
            let z = (1.0 - x * x - y * y).sqrt();
            ([x, y, z], 0.2 + 0.6 * u())
        })
        .collect();
    let images: Vec<Vec<f32>> = dirs
        .iter()
        .map(|l| {
            surface
                .iter()
                .flat_map(|&(n, rho)| {
                    let s = n[0] * l[0] as f32 + n[1] * l[1] as f32 + n[2] * l[2] as f32;
                    let shadow = if l[0] as f32 > n[1] + 0.4 { 0.1 } else { 1.0 };
                    let h = (s * 2.0 - l[2] as f32).max(0.0);
                    let v = rho * s.max(0.0) * shadow + 0.8 * h.powi(30);
                    [v, 0.9 * v, 0.8 * v]
                })
                .collect()
        })
        .collect();
    let ds = eigenlight::input::dataset::Dataset::from_memory(images, &dirs, npx, 1, None)
        .expect("an in-memory dataset");
    let one = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .expect("a thread pool");
    let opts = eigenlight::precompute::normals::NormalOptions::default();
    g.bench_function("normals", |b| {
        b.iter(|| {
            one.install(|| {
                eigenlight::precompute::normals::estimate(
                    black_box(&ds),
                    &opts,
                    &eigenlight::progress::Silent,
                )
            })
        })
    });
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
