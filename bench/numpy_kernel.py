#!/usr/bin/env python3
"""The synthesis kernel's per-pixel sum with a numpy einsum, on the same
shapes and angle-bin map as `benches/kernel.rs` (benches/common/mod.rs):

    aligned:   C[n, c] = base[slot[n], c] + Σ_k κ[n, c, k] · χ[slot[n], c, k]
    unaligned: C[n, c] = base[c]          + Σ_k κ[n, c, k] · χ[c, k]

κ is stored f32, f16 or u8 (8-bit codes: χ pre-scaled, offsets folded into
the base, as eigenlight does), χ and the result f32. Each configuration is
timed as the best of several runs of `einsum` (plain, and with
`optimize=True`; the faster counts). Plain einsum runs on one thread; with
`optimize=True` numpy may hand the sum to BLAS, which may use every core.

    python3 bench/numpy_kernel.py --sizes 320x240,1024x1024 --ps 1,5,10,25 \
        --quants f32,f16,u8 --align aligned,none --out bench/out/numpy_kernel.json
"""

import argparse
import json
import time

import numpy as np

BINS = 360


def mix(h):
    h = h.astype(np.uint32)
    h ^= h >> np.uint32(16)
    h *= np.uint32(0x7FEB352D)
    h ^= h >> np.uint32(15)
    h *= np.uint32(0x846CA68B)
    h ^= h >> np.uint32(16)
    return h


def bins(w, h):
    """The angle-bin map of benches/common/mod.rs (`bin_of`)."""
    y, x = np.mgrid[0:h, 0:w].astype(np.uint32)
    cx, cy = x // 32, y // 32
    kind = mix(cx * np.uint32(7919) ^ cy * np.uint32(104729)) % 100
    dx = x.astype(np.float64) - (cx * 32).astype(np.float64) - 15.5
    dy = y.astype(np.float64) - (cy * 32).astype(np.float64) - 15.5
    smooth = np.round(np.degrees(np.arctan2(dy, dx)) % 360.0).astype(np.int64) % BINS
    noise = mix(x * np.uint32(0x9E3779B1) ^ y * np.uint32(0x85EBCA77)) % BINS
    out = np.where(kind < 35, 0, np.where(kind < 65, smooth, noise))
    return out.reshape(-1).astype(np.intp)


def best(f, repeat):
    t = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        f()
        t = min(t, time.perf_counter() - t0)
    return t


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", default="320x240,1024x1024")
    ap.add_argument("--ps", default="1,5,10,25")
    ap.add_argument("--quants", default="f32,f16,u8")
    ap.add_argument("--align", default="aligned,none")
    ap.add_argument("--budget", type=float, default=1.5, help="seconds per configuration")
    ap.add_argument("--out", default=None)
    a = ap.parse_args()
    rng = np.random.default_rng(1)
    results = []
    for size in a.sizes.split(","):
        w, h = map(int, size.split("x"))
        npx = w * h
        slot_map = bins(w, h)
        for p in map(int, a.ps.split(",")):
            for q in a.quants.split(","):
                if q == "u8":
                    kappa = rng.integers(0, 256, size=(npx, 3, p), dtype=np.uint8)
                else:
                    kappa = (rng.random((npx, 3, p), dtype=np.float32) * 2 - 1).astype(
                        {"f32": np.float32, "f16": np.float16}[q]
                    )
                for al in a.align.split(","):
                    if al == "aligned":
                        chi = rng.random((BINS, 3, p), dtype=np.float32)
                        base = rng.random((BINS, 3), dtype=np.float32)

                        def run(opt):
                            return base[slot_map] + np.einsum(
                                "nck,nck->nc", kappa, chi[slot_map], optimize=opt
                            )

                    else:
                        chi = rng.random((3, p), dtype=np.float32)
                        base = rng.random(3, dtype=np.float32)

                        def run(opt):
                            return base + np.einsum("nck,ck->nc", kappa, chi, optimize=opt)

                    t0 = time.perf_counter()
                    run(False)
                    once = time.perf_counter() - t0
                    repeat = max(3, min(50, int(a.budget / 2 / max(once, 1e-6))))
                    t_plain = best(lambda: run(False), repeat)
                    t_opt = best(lambda: run(True), repeat)
                    r = {
                        "id": f"{w}x{h}_P{p}_{q}_{al}",
                        "seconds": min(t_plain, t_opt),
                        "seconds_plain": t_plain,
                        "seconds_optimize": t_opt,
                        "repeat": repeat,
                    }
                    results.append(r)
                    print(json.dumps(r), flush=True)
    if a.out:
        with open(a.out, "w") as f:
            json.dump({"numpy": np.__version__, "results": results}, f, indent=1)


if __name__ == "__main__":
    main()
