//! Batch relighting: 360 frames of a turning environment (one degree a
//! frame), frame by frame (`loop`: `eigen_numbers` + `render_into` each) and
//! as a sequence (`batch`: the eigen-numbers of all 360 as one matrix
//! product, then `Relighter::sequence_chunk` frames per pass over the
//! coefficients, or `EIGENLIGHT_BENCH_CHUNK`). Lists from
//! `EIGENLIGHT_BENCH_SIZES`, `_BATCH_QUANTS`; P = 25, aligned.

mod common;

use criterion::{BenchmarkId, Criterion, criterion_group, criterion_main};
use eigenlight::model::Quantization;
use eigenlight::synthesis::light::LightMap;
use eigenlight::synthesis::relight::Relighter;
use std::hint::black_box;
use std::time::Duration;

const FRAMES: usize = 360;
const P: usize = 25;

fn bench(c: &mut Criterion) {
    let mut g = c.benchmark_group("batch");
    g.sample_size(10)
        .warm_up_time(Duration::from_millis(100))
        .measurement_time(Duration::from_secs(2));
    let maps: Vec<LightMap> = (0..FRAMES).map(|i| common::environment(i as f64)).collect();
    let chunk: usize = std::env::var("EIGENLIGHT_BENCH_CHUNK")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(0);
    for (w, h) in common::sizes() {
        for qn in common::list("EIGENLIGHT_BENCH_BATCH_QUANTS", "f32,f16,u8") {
            let q = Quantization::from_name(&qn).expect("quantisation");
            let id = format!("{w}x{h}_P{P}_{qn}_aligned");
            let r = Relighter::new(&common::model(w, h, P, q, true)).expect("relighter");
            let mut out = vec![0.0f32; w * h * 3];
            g.bench_function(BenchmarkId::new("loop", &id), |b| {
                b.iter(|| {
                    for m in &maps {
                        let e = r.eigen_numbers(black_box(m), P).expect("χ");
                        r.render_into(&e, &mut out).expect("frame");
                    }
                })
            });
            g.bench_function(BenchmarkId::new("batch", &id), |b| {
                b.iter(|| {
                    r.render_sequence(
                        black_box(&maps),
                        P,
                        chunk,
                        |_, px| -> eigenlight::Result<()> {
                            black_box(px[0]);
                            Ok(())
                        },
                    )
                    .expect("sequence")
                })
            });
            g.bench_function(BenchmarkId::new("eigen_loop", &id), |b| {
                b.iter(|| {
                    for m in &maps {
                        black_box(r.eigen_numbers(black_box(m), P).expect("χ"));
                    }
                })
            });
            g.bench_function(BenchmarkId::new("eigen_batch", &id), |b| {
                b.iter(|| black_box(r.eigen_numbers_batch(black_box(&maps), P).expect("χ")))
            });
        }
    }
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
