//! `eigenlight relight --bench`: the benchmark harness. The frames' light
//! maps are made as for `relight`; this times the relighting alone, frame by
//! frame and as one sequence, and reports frames per second.

use anyhow::Result;
use eigenlight::eval::{fastest_pass, whole_frames};
use eigenlight::model::Model;
use eigenlight::synthesis::kernel::Kernel;
use eigenlight::synthesis::light::LightMap;
use eigenlight::synthesis::relight::Relighter;
use serde_json::json;
use std::path::Path;

/// `relight --bench`: frames per second of the relighting alone, frame by
/// frame and as a sequence, each repeated for at least a second, of the
/// model read from `model_path`; as JSON on stdout when `json`.
pub fn run(
    model_path: &Path,
    json: bool,
    model: &Model,
    relighter: &Relighter,
    maps: &[LightMap],
    k: usize,
) -> Result<()> {
    let mut out = vec![0.0f32; model.info.width * model.info.height * 3];
    let mut checksum = 0.0f64;
    let time = |run: &mut dyn FnMut() -> Result<()>| fastest_pass(1.0, run);
    let s_f = whole_frames(relighter, maps, k, &mut out, 1.0)?;
    let s_s = time(&mut || {
        relighter.render_sequence(maps, k, 0, |_, px| -> eigenlight::Result<()> {
            checksum += px[0] as f64;
            Ok(())
        })?;
        Ok(())
    })?;
    // The two halves of a frame, apart: eigen-numbers of every map, and the
    // sum with one frame's eigen-numbers.
    let mut e = relighter.eigen_numbers(&maps[0], k)?;
    let e0 = e.clone();
    let s_e = time(&mut || {
        for m in maps {
            relighter.eigen_numbers_into(m, k, &mut e)?;
        }
        checksum += e.k as f64;
        Ok(())
    })?;
    let s_r = time(&mut || {
        for _ in maps {
            relighter.render_into(&e0, &mut out)?;
        }
        checksum += out[0] as f64;
        Ok(())
    })?;
    // Memory alone: the sum's bytes read once and the image written once.
    let s_m = time(&mut || {
        for _ in maps {
            checksum += relighter.stream_floor(&mut out) as f64;
        }
        Ok(())
    })?;
    // The sum on each SIMD path the CPU has, timed in turns (paired: the
    // machine's load changes between runs, seldom within a turn).
    let paths: Vec<Kernel> = [Kernel::Avx2, Kernel::Vnni]
        .into_iter()
        .filter(|k| k.available())
        .collect();
    let mut by_path = vec![f64::INFINITY; paths.len()];
    if paths.len() > 1 {
        let relighters: Vec<Relighter> = paths
            .iter()
            .map(|&p| relighter.clone().with_kernel(p))
            .collect();
        for _ in 0..3 {
            for (r, best) in relighters.iter().zip(&mut by_path) {
                let s = fastest_pass(0.3, &mut || -> Result<()> {
                    for _ in maps {
                        r.render_into(&e0, &mut out)?;
                    }
                    checksum += out[0] as f64;
                    Ok(())
                })?;
                *best = best.min(s);
            }
        }
    }
    std::hint::black_box(checksum);
    let n = maps.len() as f64;
    let ms_e = 1e3 * s_e / n;
    let ms_r = 1e3 * s_r / n;
    let ms_m = 1e3 * s_m / n;
    let fps_f = 1.0 / s_f;
    let fps_s = n / s_s;
    let summary = json!({
        "model": model_path,
        "width": model.info.width,
        "height": model.info.height,
        "components": k,
        "coefficients": model.quantization().name(),
        "bins_used": relighter.bins_used(),
        "kernel": relighter.kernel().name(),
        "threads": rayon::current_num_threads(),
        "frames": maps.len(),
        "frame_by_frame_fps": fps_f,
        "sequence_fps": fps_s,
        "eigen_numbers_ms": ms_e,
        "sum_ms": ms_r,
        "memory_floor_ms": ms_m,
        "kernel_bytes": relighter.kernel_bytes(),
        "sum_ms_by_kernel": paths
            .iter()
            .zip(&by_path)
            .filter(|(_, s)| s.is_finite())
            .map(|(k, s)| (k.name().to_string(), json!(1e3 * s / n)))
            .collect::<serde_json::Map<_, _>>(),
    });
    if json {
        return crate::cli::print_json(&summary);
    }
    println!(
        "{}×{}, K = {k}, {} coefficients, {} kernel, {} threads, {} frames:",
        model.info.width,
        model.info.height,
        model.quantization().name(),
        relighter.kernel().name(),
        rayon::current_num_threads(),
        maps.len()
    );
    println!("  frame by frame: {fps_f:.0} frames/s");
    println!("  as a sequence:  {fps_s:.0} frames/s");
    println!("  a frame's parts: eigen-numbers {ms_e:.3} ms, per-pixel sum {ms_r:.3} ms");
    println!(
        "  memory alone (the sum's {:.1} MB read, the image written): {ms_m:.3} ms, the sum {:.2}× it",
        relighter.kernel_bytes() as f64 / 1e6,
        ms_r / ms_m
    );
    if by_path.iter().all(|s| s.is_finite()) && paths.len() > 1 {
        let parts: Vec<String> = paths
            .iter()
            .zip(&by_path)
            .map(|(k, s)| format!("{} {:.3} ms", k.name(), 1e3 * s / n))
            .collect();
        println!("  the sum by path, timed in turns: {}", parts.join(", "));
    }
    Ok(())
}
