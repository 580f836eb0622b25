#!/usr/bin/env python3
"""A whole frame of an eigenlight model's relight in numpy: the baseline of
`bench/frame.sh` (issue 15: the default model >= 10x this in the same run).

It reads the model file itself (safetensors: an 8-byte header length, a JSON
header, raw little-endian tensors) and relights it as a numpy user would, with
everything that does not depend on the light done once beforehand:

    once:       kappa = offset[cluster] + scale[cluster] * code   (float32),
                pixels sorted by cluster (each cluster's rows contiguous)
    per frame:  chi[c, k, ch]  = sum_n basis[c, k, ch|0, n] * L[n, ch]   (einsum)
                base[c, ch]    = sum_n mean[c, ch|0, n] * L[n, ch]
                out[pixels of c] = kappa_c @ chi[c] + base[c]           (BLAS sgemm)
                image = max(out, 0) put back in raster order

Only unaligned models (the default; `--align none`) are supported: an aligned
model needs its components rotated per angle bin, which has no short numpy
form. Light maps are random non-negative (the cost does not depend on them);
with --check LIGHTMAP --image PFM the script relights that light map (as
written by `eigenlight relight --write-light-map`) and compares with
eigenlight's image of it.

    python3 bench/numpy_relight.py MODEL [--frames 60] [--runs 5] [--json]
    python3 bench/numpy_relight.py MODEL --check map.txt --image relit.pfm
"""

import argparse
import json
import struct
import sys
import time

import numpy as np

DTYPES = {"F32": np.float32, "F16": np.float16, "U8": np.uint8, "U16": np.uint16}


def read_model(path):
    with open(path, "rb") as f:
        data = f.read()
    (n,) = struct.unpack("<Q", data[:8])
    header = json.loads(data[8 : 8 + n])
    meta = header.pop("__metadata__", {})
    tensors = {}
    for name, t in header.items():
        a, b = t["data_offsets"]
        arr = np.frombuffer(data[8 + n + a : 8 + n + b], dtype=DTYPES[t["dtype"]])
        tensors[name] = arr.reshape(t["shape"])
    return meta, tensors


class NumpyRelight:
    def __init__(self, path):
        meta, t = read_model(path)
        if meta.get("alignment", "none") != "none":
            sys.exit(f"{path}: an aligned model; this baseline relights unaligned models only")
        self.w, self.h = int(meta["width"]), int(meta["height"])
        p = int(meta["components"])
        k = int(meta.get("clusters", "1"))
        self.joint = meta.get("color_basis") == "joint"
        planes = 3 if self.joint else 1
        cells = t["cell_directions"].shape[0]
        self.cells = cells
        # basis [K, P, planes, N] (older files: [P, planes, N] or [P, N]).
        self.basis = t["basis"].astype(np.float32).reshape(k, p, planes, cells)
        if "mean" in t:
            self.mean = t["mean"].astype(np.float32).reshape(k, planes, cells)
        else:
            self.mean = np.zeros((k, planes, cells), np.float32)
        npx = self.w * self.h
        sets = 1 if self.joint else 3
        codes = t["coefficients"].reshape(npx, sets, p)
        cluster = t["cluster"].reshape(npx).astype(np.int64) if "cluster" in t else np.zeros(npx, np.int64)
        if codes.dtype == np.uint8:
            scale = t["coefficient_scale"].reshape(k, p)
            offset = t["coefficient_offset"].reshape(k, p)
            kappa = offset[cluster][:, None, :] + scale[cluster][:, None, :] * codes.astype(np.float32)
        else:
            kappa = codes.astype(np.float32)
        self.order = np.argsort(cluster, kind="stable")
        sorted_cluster = cluster[self.order]
        self.ranges = []
        for c in range(k):
            lo, hi = np.searchsorted(sorted_cluster, [c, c + 1])
            if hi > lo:
                self.ranges.append((c, lo, hi))
        # [pixel (sorted), set, P] float32, contiguous per cluster.
        self.kappa = np.ascontiguousarray(kappa[self.order].astype(np.float32))
        self.sets = sets
        self.k, self.p = k, p
        # Per light plane, every cluster's component rows and then its mean
        # row as one contiguous matrix [K·(P + 1), N]: each frame's χ and
        # base are three matrix-vector products (BLAS sgemv), the fastest
        # numpy form we found (einsum: 1.2 ms, with optimize=True 0.17 ms,
        # these 0.10 ms on the default spheres model).
        rows = np.concatenate([self.basis, self.mean[:, None]], axis=1)  # [K, P+1, planes, N]
        self.rows = [np.ascontiguousarray(rows[:, :, c, :].reshape(-1, cells)) for c in range(planes)]
        self.out = np.empty((npx, 3), np.float32)
        self.image = np.empty((npx, 3), np.float32)

    def relight(self, light):
        """light: [N, 3] float32 -> [H, W, 3] float32."""
        k, p = self.k, self.p
        if self.joint:
            sums = np.stack([self.rows[c] @ light[:, c] for c in range(3)], axis=-1)
        else:
            sums = self.rows[0] @ light  # [K·(P+1), 3]
        sums = sums.reshape(k, p + 1, 3)
        chi, base = sums[:, :p], sums[:, p]
        out = self.out
        for c, lo, hi in self.ranges:
            if self.sets == 1:
                np.matmul(self.kappa[lo:hi, 0, :], chi[c], out=out[lo:hi])
            else:
                for ch in range(3):
                    out[lo:hi, ch] = self.kappa[lo:hi, ch, :] @ chi[c, :, ch]
            out[lo:hi] += base[c]
        np.maximum(out, 0.0, out=out)
        self.image[self.order] = out
        return self.image.reshape(self.h, self.w, 3)


def read_light_map(path, cells):
    rows = [l.split() for l in open(path) if l.strip() and not l.lstrip().startswith("#")]
    vals = np.array([[float(v) for v in r] for r in rows], np.float64)
    if vals.shape[0] == cells + 1 and vals.shape[1] == 1:
        vals = vals[1:]
    if vals.shape[0] != cells:
        sys.exit(f"{path}: {vals.shape[0]} lights, the model has {cells} cells")
    rgb = vals[:, 3:6] if vals.shape[1] >= 6 else np.repeat(vals[:, 3:4], 3, axis=1)
    return rgb.astype(np.float32)


def read_pfm(path):
    with open(path, "rb") as f:
        kind = f.readline().strip()
        w, h = map(int, f.readline().split())
        scale = float(f.readline())
        data = np.frombuffer(f.read(), "<f4" if scale < 0 else ">f4")
    ch = 3 if kind == b"PF" else 1
    return data.reshape(h, w, ch)[::-1].astype(np.float32)  # PFM rows run bottom to top


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("model")
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--check", help="a light map written by `relight --write-light-map`")
    ap.add_argument("--image", help="eigenlight's PFM image of --check's light map")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()
    r = NumpyRelight(a.model)
    if a.check:
        got = r.relight(read_light_map(a.check, r.cells)).copy()
        want = read_pfm(a.image)
        peak = float(want.max())
        err = float(np.abs(got - want).max())
        mse = float(np.mean((got - want) ** 2))
        psnr = 10 * np.log10(peak * peak / mse) if mse > 0 else float("inf")
        print(json.dumps({"max_abs_diff": err, "peak": peak, "psnr_db": psnr}))
        sys.exit(0 if err <= 1e-3 * max(peak, 1e-6) else 1)
    rng = np.random.default_rng(1)
    lights = [rng.random((r.cells, 3), dtype=np.float32) for _ in range(a.frames)]
    r.relight(lights[0])  # warm-up
    best = float("inf")
    for _ in range(a.runs):
        t = time.perf_counter()
        for l in lights:
            r.relight(l)
        best = min(best, (time.perf_counter() - t) / a.frames)
    res = {"model": a.model, "width": r.w, "height": r.h, "frame_ms": best * 1e3, "fps": 1.0 / best}
    print(json.dumps(res) if a.json else f"numpy: {best * 1e3:.3f} ms a frame, {1 / best:.0f} frames/s")


if __name__ == "__main__":
    main()
