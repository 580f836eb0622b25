#!/usr/bin/env python3
"""Builds the tables of bench/README.md from one run of bench/run.sh:
criterion's estimates (target/criterion), the benchmark's metadata
(bench/out/meta.jsonl), the numpy timings (bench/out/numpy_kernel.json) and
the compress timings (bench/out/compress.json, if bench/compress.sh ran).
Times are the fastest of criterion's samples (see `median`); every ratio is
of two numbers of the same run.

    python3 bench/table.py > bench/out/tables.md
"""

import json
import os
import sys

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")
CRIT = os.path.join(ROOT, "target", "criterion")
OUT = os.path.join(ROOT, "bench", "out")


RUNS = os.path.join(ROOT, "target", "bench-runs")


def runs_of(group):
    """Criterion folders of `group`: one per run of bench/run.sh (kept in
    target/bench-runs) and the latest in target/criterion."""
    dirs = [os.path.join(CRIT, group)]
    if os.path.isdir(RUNS):
        dirs += sorted(
            os.path.join(RUNS, d) for d in os.listdir(RUNS) if d.startswith(group + "_")
        )
    return dirs


def median(group, fn, ident):
    """Seconds per iteration: the fastest of criterion's samples (each the
    mean of many iterations) over every run. On a shared 2-core machine the
    fastest sample is the one least disturbed by other work; numpy is timed
    the same way (best of several runs). Set EIGENLIGHT_TABLE_STAT=median
    for the median of the runs' medians."""
    found = []
    for g in runs_of(group):
        d = os.path.join(g, fn, ident, "new")
        if not os.path.exists(os.path.join(d, "estimates.json")):
            continue
        if os.environ.get("EIGENLIGHT_TABLE_STAT") == "median":
            with open(os.path.join(d, "estimates.json")) as f:
                found.append(json.load(f)["median"]["point_estimate"] * 1e-9)
            continue
        with open(os.path.join(d, "sample.json")) as f:
            s = json.load(f)
        found.append(min(t / n for t, n in zip(s["times"], s["iters"])) * 1e-9)
    if not found:
        return None
    if os.environ.get("EIGENLIGHT_TABLE_STAT") == "median":
        return sorted(found)[len(found) // 2]
    return min(found)


def ms(t):
    return "–" if t is None else (f"{t * 1e3:.3f}" if t < 0.01 else f"{t * 1e3:.1f}")


def fps(t):
    return "–" if t is None else f"{1 / t:,.0f}"


def ratio(a, b, fmt="{:.2f}×"):
    if a is None or b is None:
        return "–"
    if fmt == "{:.0f}×" and a / b < 10:
        fmt = "{:.1f}×"
    return fmt.format(a / b)


def main():
    meta = {}
    mp = os.path.join(OUT, "meta.jsonl")
    if os.path.exists(mp):
        for line in open(mp):
            m = json.loads(line)
            old = meta.get(m["id"], {})
            for key in ["paired_kernel_over_read", "paired_kernel_over_read_write"]:
                m[key + "_runs"] = old.get(key + "_runs", []) + ([m[key]] if key in m else [])
            meta[m["id"]] = m
    numpy = {}
    npps = [os.path.join(OUT, "numpy_kernel.json")]
    if os.path.isdir(RUNS):
        npps += [os.path.join(RUNS, f) for f in os.listdir(RUNS) if f.startswith("numpy_kernel")]
    for npp in npps:
        if os.path.exists(npp):
            for r in json.load(open(npp))["results"]:
                numpy[r["id"]] = min(r["seconds"], numpy.get(r["id"], float("inf")))
    ids = sorted(
        meta,
        key=lambda i: (
            [int(x) for x in i.split("_")[0].split("x")][::-1],
            i.split("_")[2] != "u8",
            ["f32", "f16", "u8"].index(i.split("_")[2]),
            i.split("_")[3] != "aligned",
            int(i.split("_")[1][1:]),
        ),
    )
    out = sys.stdout
    sp = os.path.join(RUNS, "stolen.jsonl")
    if os.path.exists(sp):
        st = [json.loads(line)["stolen_percent"] for line in open(sp)]
        out.write(
            "CPU time stolen by other guests during the kernel runs: "
            + ", ".join(f"{v:.0f} %" for v in st)
            + ".\n\n"
        )
    any_meta = next(iter(meta.values()), {})
    out.write(
        f"Kernel path: {any_meta.get('kernel', '?')}, {any_meta.get('threads', '?')} threads. "
        "`read`: read the model's coefficient bytes once (memory bound); "
        "in the two main tables the ratios to `read` and `read+write` are medians of 31 "
        "paired rounds (each round times all three, one right after the other), the median "
        "over the runs (of two runs, the larger); "
        "`read+write`: that, and write the 12-byte-a-pixel image once; "
        "`kernel`: `render_into` (eigen-numbers made); `frame`: `eigen_numbers` + `render_into`; "
        "`numpy`: the einsum of the same sum.\n\n"
    )
    def paired(i, key):
        """A ratio of the kernel to a bound: the median over paired rounds
        (benches/kernel.rs `paired_ratios`) of each run, and of those the
        median over the runs."""
        v = sorted(meta.get(i, {}).get(key + "_runs", []))
        return "–" if not v else f"{v[len(v) // 2]:.2f}×"

    for align in ["aligned", "none"]:
        title = (
            "aligned models (360 angle bins, the default)"
            if align == "aligned"
            else "unaligned models (one basis, `--align none`)"
        )
        out.write(f"### {title}\n\n")
        out.write(
            "| size | P | coeffs | MB | read ms | kernel ms | kernel fps | kernel / read | "
            "read+write ms | kernel / (read+write) | "
            "frame ms | frame fps | numpy ms | numpy / kernel | numpy / frame |\n"
        )
        out.write("|---|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|\n")
        for i in ids:
            size, p, q, al = i.split("_")
            if al != align:
                continue
            r = median("synthesis", "read", i)
            rw = median("synthesis", "read_write", i)
            k = median("synthesis", "kernel", i)
            fr = median("synthesis", "frame", i)
            n = numpy.get(i)
            mb = meta[i]["coefficient_bytes"] / 1e6
            out.write(
                f"| {size} | {p[1:]} | {q} | {mb:.1f} | {ms(r)} | {ms(k)} | {fps(k)} | "
                f"{paired(i, 'paired_kernel_over_read')} | {ms(rw)} | "
                f"{paired(i, 'paired_kernel_over_read_write')} | {ms(fr)} | {fps(fr)} | {ms(n)} | {ratio(n, k, '{:.0f}×')} | "
                f"{ratio(n, fr, '{:.0f}×')} |\n"
            )
        out.write("\n")
    # One thread and the scalar path.
    rows = []
    for i in ids:
        k1, r1 = median("synthesis", "kernel_1t", i), median("synthesis", "read_1t", i)
        sc, k = median("synthesis", "scalar", i), median("synthesis", "kernel", i)
        if k1 or sc:
            rows.append(
                f"| {i} | {ms(r1)} | {ms(k1)} | {ratio(k1, r1)} | {ms(numpy.get(i))} | "
                f"{ratio(numpy.get(i), k1, '{:.0f}×')} | {ms(sc)} | {ratio(sc, k)} |\n"
            )
    if rows:
        out.write("### One thread, and the scalar path\n\n")
        out.write(
            "| model | read ms (1 thread) | kernel ms (1 thread) | kernel / read | numpy ms | "
            "numpy / kernel (1 thread) | scalar ms (all threads) | scalar / SIMD |\n"
        )
        out.write("|---|---:|---:|---:|---:|---:|---:|---:|\n")
        out.writelines(rows)
        out.write("\n")
    # Layout overheads.
    out.write("### Layout\n\n| model | coefficient MB | kernel reads MB | padding | bins used |\n")
    out.write("|---|---:|---:|---:|---:|\n")
    for i in ids:
        if "_P25_" in i:
            m = meta[i]
            out.write(
                f"| {i} | {m['coefficient_bytes'] / 1e6:.1f} | {m['kernel_bytes'] / 1e6:.1f} | "
                f"{(m['padding'] - 1) * 100:.1f} % | {m['bins_used']} |\n"
            )
    out.write("\n")
    # Batch.
    bdir = os.path.join(CRIT, "batch", "loop")
    if os.path.isdir(bdir):
        out.write("### Batch relighting: 360 frames of a turning environment, P = 25, aligned\n\n")
        out.write(
            "| model | frame by frame: s | fps | sequence: s | fps | speed-up | "
            "eigen-numbers frame by frame s | as one matrix product s |\n"
        )
        out.write("|---|---:|---:|---:|---:|---:|---:|---:|\n")
        bids = sorted(
            os.listdir(bdir),
            key=lambda i: ([int(x) for x in i.split("_")[0].split("x")][::-1], i),
        )
        for i in bids:
            lo, ba = median("batch", "loop", i), median("batch", "batch", i)
            if lo is None or ba is None:
                continue
            el, eb = median("batch", "eigen_loop", i), median("batch", "eigen_batch", i)
            out.write(
                f"| {i} | {lo:.3f} | {360 / lo:,.0f} | {ba:.3f} | {360 / ba:,.0f} | "
                f"{ratio(lo, ba)} | {el:.3f} | {eb:.3f} |\n"
            )
        out.write("\n")
    cp = os.path.join(OUT, "compress.json")
    if os.path.exists(cp):
        c = json.load(open(cp))
        out.write(f"### Precompute at scale: {c.get('dataset', '')}\n\n")
        out.write("| run | wall s | peak RSS MB |\n|---|---:|---:|\n")
        for r in c["runs"]:
            out.write(f"| {r['name']} | {r['seconds']:.1f} | {r['rss_mb']:.0f} |\n")
        out.write("\n")
    frame_table(out)


def frame_table(out):
    """bench/frame.sh: per model, each side's fastest run (all runs in
    bench/out/frame.jsonl alternate eigenlight and numpy)."""
    fp = os.path.join(OUT, "frame.jsonl")
    if not os.path.exists(fp):
        return
    rows = {}
    for line in open(fp):
        if not line.strip():
            continue
        r = json.loads(line)
        e, n = r["eigenlight"], r["numpy"]
        key = e["model"]
        best = rows.setdefault(key, {"e": e, "n": n, "stolen": [], "runs": 0})
        if e["frame_by_frame_fps"] > best["e"]["frame_by_frame_fps"]:
            best["e"] = e
        if n["fps"] > best["n"]["fps"]:
            best["n"] = n
        best["stolen"].append(r["stolen_percent"])
        best["runs"] += 1
    out.write(
        "### The whole frame of the default model (eigen-numbers + per-pixel sum), "
        "360 frames of a turning sky\n\n"
        "| model | size | P | coeffs | clusters (slots) | eigen-numbers ms | sum ms | "
        "memory alone ms (MB read) | sum / memory | "
        "frame by frame fps | sequence fps | numpy fps | eigenlight / numpy | runs | stolen CPU % |\n"
        "|---|---|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|\n"
    )
    for key, b in rows.items():
        e, n = b["e"], b["n"]
        st = b["stolen"]
        # Reading the sum's bytes and writing the image once (in the same
        # run as the sum; absent from older runs' lines).
        if "memory_floor_ms" in e:
            floor = f"{e['memory_floor_ms']:.3f} ({e['kernel_bytes'] / 1e6:.1f})"
            ratio = f"{e['sum_ms'] / e['memory_floor_ms']:.2f}×"
        else:
            floor = ratio = "—"
        out.write(
            f"| {os.path.basename(key)} | {e['width']}x{e['height']} | {e['components']} | "
            f"{e['coefficients']} | {e['bins_used']} | {e['eigen_numbers_ms']:.3f} | "
            f"{e['sum_ms']:.3f} | {floor} | {ratio} | "
            f"{e['frame_by_frame_fps']:,.0f} | {e['sequence_fps']:,.0f} | "
            f"{n['fps']:,.0f} | {e['frame_by_frame_fps'] / n['fps']:.0f}× | {b['runs']} | "
            f"{min(st):.0f}–{max(st):.0f} |\n"
        )
    out.write("\n")


if __name__ == "__main__":
    if sys.argv[1:] == ["--frame"]:
        frame_table(sys.stdout)
    else:
        main()
