//! The synthesis kernel, measured against the time to read its
//! coefficient bytes once.
//!
//! For every size, P, quantisation and alignment (lists from
//! `EIGENLIGHT_BENCH_SIZES`, `_PS`, `_QUANTS`, `_ALIGN`):
//! - `read`: read the model's coefficient bytes once (the memory bound);
//! - `read_write`: that, and write the output image once;
//! - `kernel`: `render_into` with eigen-numbers made beforehand;
//! - `frame`: `eigen_numbers` + `render_into`, a whole frame;
//! - `scalar` (320×240 only): the kernel on the scalar path;
//! - `kernel_1t`, `read_1t` (P = 25 only): on one thread.
//!
//! `bench/run.sh` runs this, the numpy script, and writes the table.

mod common;

use criterion::{BenchmarkId, Criterion, criterion_group, criterion_main};
use eigenlight::model::Quantization;
use eigenlight::synthesis::kernel::{Kernel, read_once};
use eigenlight::synthesis::relight::Relighter;
use rayon::prelude::*;
use std::hint::black_box;
use std::io::Write;
use std::time::{Duration, Instant};

fn bench(c: &mut Criterion) {
    let mut g = c.benchmark_group("synthesis");
    g.sample_size(10)
        .warm_up_time(Duration::from_millis(200))
        .measurement_time(Duration::from_millis(800));
    let one = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .expect("a thread pool");
    let mut meta = std::env::var("EIGENLIGHT_BENCH_META").ok().map(|p| {
        std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(p)
            .expect("meta file")
    });
    let light = common::environment(30.0);
    for (w, h) in common::sizes() {
        for p in common::list("EIGENLIGHT_BENCH_PS", "1,5,10,25") {
            let p: usize = p.parse().expect("P");
            for qn in common::list("EIGENLIGHT_BENCH_QUANTS", "f32,f16,u8") {
                let q = Quantization::from_name(&qn).expect("quantisation");
                for al in common::list("EIGENLIGHT_BENCH_ALIGN", "aligned,none") {
                    let aligned = al == "aligned";
                    let id = format!("{w}x{h}_P{p}_{qn}_{al}");
                    let model = common::model(w, h, p, q, aligned);
                    let bytes = common::coefficient_bytes(&model);
                    let r = Relighter::new(&model).expect("relighter");
                    drop(model);
                    let e0 = r.eigen_numbers(&light, p).expect("eigen-numbers");
                    let mut buf = vec![0.0f32; w * h * 3];
                    let (kr, krw) = paired_ratios(
                        || {
                            black_box(read_once(black_box(&bytes)));
                        },
                        || {
                            let s = read_once(black_box(&bytes)) as f32;
                            buf.par_chunks_mut(1 << 14).for_each(|c| c.fill(s));
                        },
                        &mut |o: &mut [f32]| {
                            r.render_into(black_box(&e0), o).expect("frame");
                        },
                        w * h * 3,
                    );
                    if let Some(f) = &mut meta {
                        writeln!(
                            f,
                            "{{\"id\":\"{id}\",\"paired_kernel_over_read\":{kr:.4},\"paired_kernel_over_read_write\":{krw:.4},\"coefficient_bytes\":{},\"kernel_bytes\":{},\"padding\":{:.4},\"bins_used\":{},\"kernel\":\"{}\",\"threads\":{}}}",
                            bytes.len(),
                            r.kernel_bytes(),
                            r.padding_ratio(),
                            r.bins_used(),
                            r.kernel().name(),
                            rayon::current_num_threads()
                        )
                        .expect("meta write");
                    }
                    let e = r.eigen_numbers(&light, p).expect("eigen-numbers");
                    let mut out = vec![0.0f32; w * h * 3];
                    g.bench_function(BenchmarkId::new("read", &id), |b| {
                        b.iter(|| read_once(black_box(&bytes)))
                    });
                    // Reading the coefficients and writing the image once:
                    // the bound when the image (12 bytes a pixel) outweighs
                    // the coefficients (3P bytes a pixel with 8-bit codes).
                    g.bench_function(BenchmarkId::new("read_write", &id), |b| {
                        b.iter(|| {
                            let s = read_once(black_box(&bytes)) as f32;
                            out.par_chunks_mut(1 << 14).for_each(|c| c.fill(s));
                        })
                    });
                    g.bench_function(BenchmarkId::new("kernel", &id), |b| {
                        b.iter(|| r.render_into(black_box(&e), &mut out))
                    });
                    g.bench_function(BenchmarkId::new("frame", &id), |b| {
                        b.iter(|| {
                            let e = r.eigen_numbers(black_box(&light), p).expect("χ");
                            r.render_into(&e, &mut out)
                        })
                    });
                    if w * h <= 320 * 240 {
                        let s = r.clone().with_kernel(Kernel::Scalar);
                        g.bench_function(BenchmarkId::new("scalar", &id), |b| {
                            b.iter(|| s.render_into(black_box(&e), &mut out))
                        });
                    }
                    if p == 25 {
                        g.bench_function(BenchmarkId::new("read_1t", &id), |b| {
                            b.iter(|| one.install(|| read_once(black_box(&bytes))))
                        });
                        g.bench_function(BenchmarkId::new("kernel_1t", &id), |b| {
                            b.iter(|| one.install(|| r.render_into(black_box(&e), &mut out)))
                        });
                    }
                }
            }
        }
    }
    g.finish();
}

/// The kernel's time over the time to read (and to read and write), as the
/// median of paired rounds: each round times a few milliseconds of `read`,
/// of `read_write` and of `kernel` one right after the other, so a busy
/// spell on this shared machine slows all three of a round alike.
fn paired_ratios(
    mut read: impl FnMut(),
    mut read_write: impl FnMut(),
    kernel: &mut dyn FnMut(&mut [f32]),
    len: usize,
) -> (f64, f64) {
    fn time(f: &mut dyn FnMut(), n: usize) -> f64 {
        let t = Instant::now();
        for _ in 0..n {
            f();
        }
        t.elapsed().as_secs_f64()
    }
    let mut out = vec![0.0f32; len];
    // Iterations for about 3 ms of the kernel.
    let once = time(&mut || kernel(&mut out), 1).max(time(&mut || kernel(&mut out), 1));
    let n = ((3e-3 / once.max(1e-7)) as usize).clamp(1, 10_000);
    let (mut a, mut b) = (Vec::new(), Vec::new());
    for _ in 0..31 {
        let tr = time(&mut read, n);
        let trw = time(&mut read_write, n);
        let tk = time(&mut || kernel(&mut out), n);
        a.push(tk / tr);
        b.push(tk / trw);
    }
    let median = |v: &mut Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    (median(&mut a), median(&mut b))
}

criterion_group!(benches, bench);
criterion_main!(benches);
