#!/usr/bin/env bash
# Precompute at scale: compress an OLAT set of 1024x1024 (349 lights) and do
# the same PCA with numpy (bench/numpy_pca.py), both on the same PFM images,
# each under /usr/bin/time -v for the wall time and the peak RSS. Writes
# bench/out/compress.json (bench/table.py turns it into a table).
#
#   bench/compress.sh [DATA_DIR]      # default /tmp/eigenlight-big (4.4 GB)
#
# EIGENLIGHT_BASE_BIN=path/to/other/eigenlight also times that binary's
# default compress, first and last (a pair in turns, on the same files).
set -euo pipefail
cd "$(dirname "$0")/.."
data=${1:-/tmp/eigenlight-big}
out=bench/out
mkdir -p "$out"
python3 -c 'import numpy' 2>/dev/null || python3 -m pip install --quiet numpy
cargo build --release --quiet
bin=target/release/eigenlight
if [ ! -f "$data/lights.lp" ]; then
    "$bin" render-olat -q -o "$data" --size 1024x1024 --format pfm
fi
runs=()
measure() { # name, command...
    local name=$1 log
    shift
    log=$(mktemp)
    /usr/bin/time -v "$@" >"$log.out" 2>"$log"
    local wall rss
    wall=$(grep 'Elapsed (wall clock)' "$log" | awk '{print $NF}' |
        awk -F: '{ if (NF == 3) print $1 * 3600 + $2 * 60 + $3; else print $1 * 60 + $2 }')
    rss=$(grep 'Maximum resident set size' "$log" | awk '{print $NF / 1024}')
    echo "$name: $wall s, peak RSS $rss MB" >&2
    runs+=("{\"name\": \"$name\", \"seconds\": $wall, \"rss_mb\": $rss}")
    rm -f "$log" "$log.out"
}
model=$(mktemp -d)
# Page cache warm for both (the first read of 4.4 GB would favour the second).
cat "$data"/*.pfm >/dev/null
measure "eigenlight compress --choose off --align none --color per-channel --clusters 1 -p 25 --statistics-pixels 0 (plain PCA of every pixel, f16: numpy's counterpart)" \
    "$bin" compress "$data" -o "$model/none.safetensors" --choose off --align none \
    --color per-channel --clusters 1 -p 25 --statistics-pixels 0 --quiet
measure "numpy: Gram (f64), eigh, projection (f16)" \
    env -u OPENBLAS_CORETYPE -u OPENBLAS_L2_SIZE python3 bench/numpy_pca.py "$data" -p 25 \
    --out "$model/numpy.npy"
base=${EIGENLIGHT_BASE_BIN:-}
if [ -n "$base" ]; then
    measure "base binary: compress (the default)" \
        "$base" compress "$data" -o "$model/base.safetensors" --quiet
fi
measure "eigenlight compress (the default: cross-validated choice, 16 clusters, statistics from 2^17 pixels)" \
    "$bin" compress "$data" -o "$model/default.safetensors" --quiet
if [ -n "$base" ]; then
    measure "base binary: compress (the default), again" \
        "$base" compress "$data" -o "$model/base.safetensors" --quiet
    measure "eigenlight compress (the default), again" \
        "$bin" compress "$data" -o "$model/default.safetensors" --quiet
fi
rm -rf "$model"
{
    echo "{\"dataset\": \"render-olat --size 1024x1024 --format pfm (349 lights, P = 25)\", \"runs\": ["
    (IFS=,; echo "${runs[*]}")
    echo "]}"
} >"$out/compress.json"
cat "$out/compress.json"
