//! The synthesis kernel, measured against the time to read its
//! coefficient bytes once.
//!
//! For every size, P, quantisation and alignment (lists from
//! `EIGENLIGHT_BENCH_SIZES`, `_PS`, `_QUANTS`, `_ALIGN`):
//! - `read`: read the model's coefficient bytes once (the memory bound);
//! - `kernel`: `render_into` with eigen-numbers made beforehand;
//! - `frame`: `eigen_numbers` + `render_into`, a whole frame;
//! - `scalar` (320×240 only): the kernel on the scalar path;
//! - `kernel_1t`, `read_1t` (P = 25 only): on one thread.
//!
//! `bench/run.sh` runs this, the numpy script, and writes the table.

mod common;

use criterion::{BenchmarkId, Criterion, criterion_group, criterion_main};
use eigenlight::kernel::{Kernel, read_once};
use eigenlight::model::Quantization;
use eigenlight::relight::Relighter;
use std::hint::black_box;
use std::io::Write;
use std::time::Duration;

fn bench(c: &mut Criterion) {
    let mut g = c.benchmark_group("synthesis");
    g.sample_size(10)
        .warm_up_time(Duration::from_millis(300))
        .measurement_time(Duration::from_millis(1200));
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
                    if let Some(f) = &mut meta {
                        writeln!(
                            f,
                            "{{\"id\":\"{id}\",\"coefficient_bytes\":{},\"kernel_bytes\":{},\"padding\":{:.4},\"bins_used\":{},\"kernel\":\"{}\",\"threads\":{}}}",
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

criterion_group!(benches, bench);
criterion_main!(benches);
