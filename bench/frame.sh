#!/usr/bin/env bash
# The whole frame (issue 15, target 1): eigen-numbers and per-pixel sum of
# the DEFAULT model (what `eigenlight compress DATASET` makes), with
# bench/numpy_relight.py's numpy relight of the same model in the same run,
# at 320x240 and 1024x1024. Writes bench/out/frame.jsonl (one line per
# measurement; bench/table.py turns it into a table).
#
#   bench/frame.sh                    # both sizes; renders and compresses what is missing
#   bench/frame.sh M1.safetensors ... # these models instead
#
# EIGENLIGHT_BENCH_RUNS (default 3) repeats each pair of measurements; the
# table keeps each side's fastest run. The 1024x1024 dataset is the one of
# bench/compress.sh (/tmp/eigenlight-big, 4.4 GB of PFM, made if missing).
set -euo pipefail
cd "$(dirname "$0")/.."
out=bench/out
runs=${EIGENLIGHT_BENCH_RUNS:-3}
mkdir -p "$out"
python3 -c 'import numpy' 2>/dev/null || python3 -m pip install --quiet numpy
cargo build --release --quiet
bin=target/release/eigenlight
work=${EIGENLIGHT_BENCH_WORK:-/tmp/eigenlight-frame}
mkdir -p "$work"
models=("$@")
if [ ${#models[@]} -eq 0 ]; then
    if [ ! -f "$work/m320.safetensors" ]; then
        [ -f "$work/d320/lights.lp" ] || "$bin" render-olat -q -o "$work/d320"
        "$bin" compress -q "$work/d320" -o "$work/m320.safetensors"
    fi
    big=/tmp/eigenlight-big
    if [ ! -f "$work/m1024.safetensors" ]; then
        [ -f "$big/lights.lp" ] || "$bin" render-olat -q -o "$big" --size 1024x1024 --format pfm
        "$bin" compress -q "$big" -o "$work/m1024.safetensors"
    fi
    models=("$work/m320.safetensors" "$work/m1024.safetensors")
fi
stolen() { awk '/^cpu /{print $9, $2+$3+$4+$5+$6+$7+$8+$9}' /proc/stat; }
: >"$out/frame.jsonl"
for m in "${models[@]}"; do
    # numpy and eigenlight agree on this model before either is timed.
    "$bin" relight "$m" -q --light 0.3,-0.4,0.8 --write-light-map "$work/check.txt" \
        -o "$work/check.pfm"
    python3 bench/numpy_relight.py "$m" --check "$work/check.txt" --image "$work/check.pfm" >/dev/null
    for run in $(seq "$runs"); do
        s0=$(stolen)
        e=$("$bin" relight "$m" --sky --frames 360 --bench --json)
        n=$(python3 bench/numpy_relight.py "$m" --json)
        s1=$(stolen)
        st=$(echo "$s0 $s1" | awk '{d = $4 - $2; print (d > 0 ? 100 * ($3 - $1) / d : 0)}')
        echo "{\"run\": $run, \"stolen_percent\": $st, \"eigenlight\": $e, \"numpy\": $n}" \
            | tr -d '\n' >>"$out/frame.jsonl"
        echo >>"$out/frame.jsonl"
        echo "$m run $run: $(echo "$e" | python3 -c 'import json,sys; d=json.load(sys.stdin); print(round(d["frame_by_frame_fps"]), "fps")'), numpy $(echo "$n" | python3 -c 'import json,sys; print(round(json.load(sys.stdin)["fps"]), "fps")'), stolen $st %" >&2
    done
done
python3 bench/table.py --frame
