#!/usr/bin/env bash
# The whole frame from Python against the Rust whole frame (issue 17:
# within 1.2x), in one run: `eigenlight relight MODEL --sky --frames 360
# --bench` and bench/python_relight.py on the same model and sky, taken in
# turns EIGENLIGHT_BENCH_RUNS times (default 3), on the 320x240 `spheres`
# grid set compressed at P = 25 and with the default settings. Writes
# bench/out/python.jsonl; prints a table (fastest run of each side).
#
# The package is installed into a virtual environment ($EIGENLIGHT_VENV,
# default /tmp/eigenlight-venv) with `pip install ./python`.
set -euo pipefail
cd "$(dirname "$0")/.."
out=bench/out
runs=${EIGENLIGHT_BENCH_RUNS:-3}
venv=${EIGENLIGHT_VENV:-/tmp/eigenlight-venv}
work=${EIGENLIGHT_BENCH_WORK:-/tmp/eigenlight-frame}
mkdir -p "$out" "$work"
cargo build --release --quiet
bin=target/release/eigenlight
[ -x "$venv/bin/python" ] || python3 -m venv "$venv"
"$venv/bin/python" -m pip install --quiet ./python
[ -f "$work/d320/lights.lp" ] || "$bin" render-olat -q -o "$work/d320"
[ -f "$work/m320-p25.safetensors" ] || "$bin" compress -q "$work/d320" --components 25 -o "$work/m320-p25.safetensors"
[ -f "$work/m320.safetensors" ] || "$bin" compress -q "$work/d320" -o "$work/m320.safetensors"
sky=(--sky --sun-elevation 30 --sun-azimuth 120)
: >"$out/python.jsonl"
for m in "$work/m320-p25.safetensors" "$work/m320.safetensors"; do
    for run in $(seq "$runs"); do
        r=$("$bin" relight "$m" "${sky[@]}" --frames 360 --bench --json)
        p=$("$venv/bin/python" bench/python_relight.py "$m" --frames 360 --json)
        echo "{\"run\": $run, \"rust\": $r, \"python\": $p}" | tr -d '\n' >>"$out/python.jsonl"
        echo >>"$out/python.jsonl"
    done
done
python3 - "$out/python.jsonl" <<'PY'
import json, sys
rows = [json.loads(l) for l in open(sys.argv[1]) if l.strip()]
print("| model | CLI `relight --bench` frame by frame | Rust loop, in turns | Python `relight(out=)`, in turns | Python time ÷ Rust time (the pair) | Python `relight()` | Python `relight_batch` |")
print("|---|---|---|---|---|---|---|")
for m in dict.fromkeys(r["rust"]["model"] for r in rows):
    mine = [r for r in rows if r["rust"]["model"] == m]
    cli = max(r["rust"]["frame_by_frame_fps"] for r in mine)
    best = {k: max(r["python"][k] for r in mine)
            for k in ("paired_rust_fps", "paired_python_fps", "allocating_fps", "batch_fps")}
    p = mine[0]["python"]
    name = f"{p['width']}×{p['height']} P = {p['components']} {p['quantization']}, K = {p['clusters']}"
    print(f"| {name} | {cli:,.0f} fps | {best['paired_rust_fps']:,.0f} fps | {best['paired_python_fps']:,.0f} fps "
          f"| {best['paired_rust_fps'] / best['paired_python_fps']:.2f} | {best['allocating_fps']:,.0f} fps "
          f"| {best['batch_fps']:,.0f} fps |")
PY
