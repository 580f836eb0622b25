#!/usr/bin/env python3
"""The precompute of `eigenlight compress --align none` done with numpy, for
a side-by-side timing: read an OLAT dataset of PFM images (lights on the grid's
cell centres, so a pixel's reflection map is its samples), accumulate the Gram
matrix of all pixel/channel vectors in f64 band by band, eigh, keep P
components, project every vector (centred) onto them, save the coefficients
as f16 like the model's default.

    python3 bench/numpy_pca.py DATASET_DIR -p 25 [--rows 64] [--out coeffs.npy]

Prints one JSON line: seconds per stage, total, and the eigenvalue energies
(to check against the model's `energy` metadata). Run it under
`/usr/bin/time -v` for the peak RSS. Images are read with plain reads, not
memory maps, so the RSS counts only what the script holds.
"""

import argparse
import json
import os
import sys
import time

import numpy as np


def pfm_header(f):
    """Returns (width, height, channels, little_endian, header_bytes)."""
    head = f.read(256)
    parts = head.split(maxsplit=3)
    kind, w, h = parts[0], int(parts[1]), int(parts[2])
    # The scale ends at the next whitespace; one whitespace byte ends the header.
    rest = parts[3]
    scale_tok = rest.split(maxsplit=1)[0]
    scale = float(scale_tok)
    end = head.index(scale_tok, len(head) - len(rest)) + len(scale_tok) + 1
    channels = 3 if kind == b"PF" else 1
    return w, h, channels, scale < 0, end


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("dataset")
    ap.add_argument("-p", type=int, default=25)
    ap.add_argument("--rows", type=int, default=64, help="rows per band")
    ap.add_argument("--out", default=None, help="where to save the coefficients (.npy)")
    a = ap.parse_args()

    lp = [f for f in os.listdir(a.dataset) if f.endswith(".lp")][0]
    lines = open(os.path.join(a.dataset, lp)).read().split("\n")
    count = int(lines[0])
    files = []
    for line in lines[1 : count + 1]:
        name = line.rsplit(maxsplit=3)[0]
        files.append(os.path.join(a.dataset, name))
    with open(files[0], "rb") as f:
        w, h, ch, le, _ = pfm_header(f)
    assert ch == 3, "RGB PFM expected"
    dtype = np.dtype("<f4" if le else ">f4")
    m = len(files)
    heads = []
    for p in files:
        with open(p, "rb") as f:
            heads.append(pfm_header(f)[4])
    t0 = time.perf_counter()

    def band(y0, rows):
        """Xᵀ: (m, rows·w·3) float32, one light a row (contiguous reads);
        a column is one pixel/channel vector."""
        x = np.empty((m, rows * w * 3), dtype=np.float32)
        # File rows run bottom to top.
        first = h - y0 - rows
        for i, (p, hb) in enumerate(zip(files, heads)):
            with open(p, "rb") as f:
                f.seek(hb + first * w * 3 * 4)
                v = np.fromfile(f, dtype=dtype, count=rows * w * 3).reshape(rows, w * 3)
            x[i] = v[::-1].reshape(-1)
        return x

    gram = np.zeros((m, m))
    total = np.zeros(m)
    n = 0
    t_read = 0.0
    for y0 in range(0, h, a.rows):
        rows = min(a.rows, h - y0)
        tr = time.perf_counter()
        x = band(y0, rows)
        t_read += time.perf_counter() - tr
        x64 = x.astype(np.float64)
        gram += x64 @ x64.T
        total += x64.sum(axis=1)
        n += x64.shape[1]
        del x, x64
    t1 = time.perf_counter()
    mean = total / n
    cov = gram / n - np.outer(mean, mean)
    cov = (cov + cov.T) * 0.5
    vals, vecs = np.linalg.eigh(cov)
    order = np.argsort(vals)[::-1]
    vals, vecs = vals[order], vecs[:, order]
    basis = vecs[:, : a.p].T.astype(np.float32)  # P × m
    t2 = time.perf_counter()
    coeffs = np.empty((h * w * 3, a.p), dtype=np.float16)
    mean32 = mean.astype(np.float32)
    for y0 in range(0, h, a.rows):
        rows = min(a.rows, h - y0)
        tr = time.perf_counter()
        x = band(y0, rows)
        t_read += time.perf_counter() - tr
        x -= mean32[:, None]
        coeffs[y0 * w * 3 : (y0 + rows) * w * 3] = (x.T @ basis.T).astype(np.float16)
        del x
    t3 = time.perf_counter()
    if a.out:
        np.save(a.out, coeffs.reshape(h, w, 3, a.p))
    t4 = time.perf_counter()
    energy = (np.maximum(vals, 0) / np.maximum(vals, 0).sum())[: a.p]
    print(
        json.dumps(
            {
                "pixels": w * h,
                "lights": m,
                "p": a.p,
                "seconds_gram": t1 - t0,
                "seconds_eigh": t2 - t1,
                "seconds_project": t3 - t2,
                "seconds_save": t4 - t3,
                "seconds_reading": t_read,
                "seconds_total": t4 - t0,
                "energy": [round(float(e), 6) for e in energy],
                "numpy": np.__version__,
            }
        )
    )
    sys.stdout.flush()


if __name__ == "__main__":
    main()
