//! `eigenlight relight --bench`: the benchmark harness. The frames' light
//! maps are made as for `relight`; this times the relighting alone, frame by
//! frame and as one sequence, and reports frames per second.

use super::relight::Args;
use anyhow::Result;
use eigenlight::precompute::model::Model;
use eigenlight::synthesis::light::LightMap;
use eigenlight::synthesis::relight::Relighter;
use serde_json::json;
use std::time::Instant;

/// `relight --bench`: frames per second of the relighting alone, frame by
/// frame and as a sequence, each repeated for at least a second.
pub fn run(
    args: &Args,
    model: &Model,
    relighter: &Relighter,
    maps: &[LightMap],
    k: usize,
) -> Result<()> {
    let mut out = vec![0.0f32; model.info.width * model.info.height * 3];
    let mut checksum = 0.0f64;
    let time = |run: &mut dyn FnMut() -> Result<()>| -> Result<(usize, f64)> {
        run()?; // warm-up
        let t = Instant::now();
        let mut reps = 0;
        while reps == 0 || t.elapsed().as_secs_f64() < 1.0 {
            run()?;
            reps += 1;
        }
        Ok((reps, t.elapsed().as_secs_f64()))
    };
    let (reps_f, s_f) = time(&mut || {
        for m in maps {
            let e = relighter.eigen_numbers(m, k)?;
            relighter.render_into(&e, &mut out);
        }
        checksum += out[0] as f64;
        Ok(())
    })?;
    let (reps_s, s_s) = time(&mut || {
        relighter.render_sequence(maps, k, 0, |_, px| -> eigenlight::Result<()> {
            checksum += px[0] as f64;
            Ok(())
        })?;
        Ok(())
    })?;
    std::hint::black_box(checksum);
    let n = maps.len() as f64;
    let fps_f = n * reps_f as f64 / s_f;
    let fps_s = n * reps_s as f64 / s_s;
    let summary = json!({
        "model": args.model,
        "width": model.info.width,
        "height": model.info.height,
        "components": k,
        "coefficients": model.coefficients.quantization().name(),
        "bins_used": relighter.bins_used(),
        "kernel": relighter.kernel().name(),
        "threads": rayon::current_num_threads(),
        "frames": maps.len(),
        "frame_by_frame_fps": fps_f,
        "sequence_fps": fps_s,
    });
    if args.json {
        return super::print_json(&summary);
    }
    println!(
        "{}×{}, K = {k}, {} coefficients, {} kernel, {} threads, {} frames:",
        model.info.width,
        model.info.height,
        model.coefficients.quantization().name(),
        relighter.kernel().name(),
        rayon::current_num_threads(),
        maps.len()
    );
    println!("  frame by frame: {fps_f:.0} frames/s");
    println!("  as a sequence:  {fps_s:.0} frames/s");
    Ok(())
}
