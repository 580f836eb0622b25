#!/usr/bin/env python3
"""The whole frame from Python (issue 17): a model relit frame by frame
through the `eigenlight` package, timed as `eigenlight relight --bench`
times the Rust whole frame (the fastest of passes over all frames repeated
for at least a second, after a warm-up), under the same turning sky.

    python3 bench/python_relight.py MODEL [--frames 360] [--json]

Figures: `relight(lm, out=buf)` (no allocation, what a viewer loop does)
timed in turns with the same loop in Rust alone (`Model._rust_frames_seconds`,
the loop of `relight --bench`'s "frame by frame", in this process: the
pair is what the ratio divides, as the machine's load shifts between
separate runs); then `relight(lm, out=buf)` alone, `relight(lm)` (a new
array a frame) and `relight_batch` of all frames. The light maps are made before the timing, as the CLI makes them
before its timing.
"""

import argparse
import json
import time

import numpy as np

import eigenlight as el


def fastest_pass(run, seconds=1.0):
    run()
    t0 = time.perf_counter()
    best = float("inf")
    while best == float("inf") or time.perf_counter() - t0 < seconds:
        t = time.perf_counter()
        run()
        best = min(best, time.perf_counter() - t)
    return best


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("model")
    ap.add_argument("--frames", type=int, default=360)
    ap.add_argument("--sun-elevation", type=float, default=30.0)
    ap.add_argument("--sun-azimuth", type=float, default=120.0)
    ap.add_argument("--paired-seconds", type=float, default=4.0)
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()
    model = el.Model.load(a.model)
    # The CLI's --frames N turns the light a full circle over the frames.
    maps = [
        el.sky(a.sun_elevation, a.sun_azimuth, grid=model, rotate_deg=360.0 * i / a.frames)
        for i in range(a.frames)
    ]
    stack = np.stack(maps)
    out = np.empty((model.height, model.width, 3), np.float32)

    def with_out():
        for lm in maps:
            model.relight(lm, out=out)

    def allocating():
        for lm in maps:
            model.relight(lm)

    batch_out = np.empty((a.frames, model.height, model.width, 3), np.float32)
    n = len(maps)
    # The pair: a pass of the Rust loop (in this process, through the same
    # library build) and a pass of the Python loop, in turns, fastest of each.
    rust_best = py_best = float("inf")
    model._rust_frames_seconds(stack)
    with_out()
    t0 = time.perf_counter()
    while time.perf_counter() - t0 < a.paired_seconds:
        rust_best = min(rust_best, model._rust_frames_seconds(stack))
        t = time.perf_counter()
        with_out()
        py_best = min(py_best, time.perf_counter() - t)
    r = {
        "model": a.model,
        "width": model.width,
        "height": model.height,
        "components": model.components,
        "quantization": model.quantization,
        "clusters": model.clusters,
        "frames": n,
        "paired_rust_fps": n / rust_best,
        "paired_python_fps": n / py_best,
        "frame_by_frame_fps": n / fastest_pass(with_out),
        "allocating_fps": n / fastest_pass(allocating),
        "batch_fps": n / fastest_pass(lambda: model.relight_batch(stack, out=batch_out)),
    }
    if a.json:
        print(json.dumps(r))
    else:
        print(f"{r['width']}×{r['height']}, P = {r['components']}, {r['quantization']}, {n} frames:")
        for k in ("paired_rust_fps", "paired_python_fps", "frame_by_frame_fps", "allocating_fps", "batch_fps"):
            print(f"  {k}: {r[k]:.0f}")


if __name__ == "__main__":
    main()
