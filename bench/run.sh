#!/usr/bin/env bash
# The synthesis-kernel and batch benchmarks with their numpy counterpart, in
# one run, and the tables of bench/README.md (bench/out/tables.md).
#
#   bench/run.sh                       # 320x240 and 1024x1024 (about 20 min on 2 cores)
#   EIGENLIGHT_BENCH_SIZES=320x240 bench/run.sh
#
# Lists (comma-separated) narrow it: EIGENLIGHT_BENCH_SIZES, _PS, _QUANTS,
# _ALIGN, _BATCH_QUANTS. bench/compress.sh adds the precompute table.
set -euo pipefail
cd "$(dirname "$0")/.."
out=bench/out
mkdir -p "$out"
rm -f "$out/meta.jsonl"
rm -rf target/criterion/synthesis target/criterion/batch
python3 -c 'import numpy' 2>/dev/null || python3 -m pip install --quiet numpy
sizes=${EIGENLIGHT_BENCH_SIZES:-320x240,1024x1024}
export EIGENLIGHT_BENCH_SIZES=$sizes
EIGENLIGHT_BENCH_META="$PWD/$out/meta.jsonl" cargo bench --bench kernel -- --noplot
# numpy right after, on the same shapes; OpenBLAS tuning variables are
# unset so numpy runs as it would for a user.
env -u OPENBLAS_CORETYPE -u OPENBLAS_L2_SIZE python3 bench/numpy_kernel.py \
    --sizes "$sizes" --ps "${EIGENLIGHT_BENCH_PS:-1,5,10,25}" \
    --quants "${EIGENLIGHT_BENCH_QUANTS:-f32,f16,u8}" \
    --align "${EIGENLIGHT_BENCH_ALIGN:-aligned,none}" --out "$out/numpy_kernel.json"
cargo bench --bench batch -- --noplot
python3 bench/table.py > "$out/tables.md"
cat "$out/tables.md"
