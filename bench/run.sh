#!/usr/bin/env bash
# The synthesis-kernel and batch benchmarks with their numpy counterpart, in
# one run, and the tables of bench/README.md (bench/out/tables.md).
#
#   bench/run.sh                       # 320x240 and 1024x1024 (about 40 min on 2 cores)
#   EIGENLIGHT_BENCH_SIZES=320x240 bench/run.sh
#
# Lists (comma-separated) narrow it: EIGENLIGHT_BENCH_SIZES, _PS, _QUANTS,
# _ALIGN, _BATCH_QUANTS; EIGENLIGHT_BENCH_RUNS (default 3) repeats the kernel
# benchmarks and numpy; EIGENLIGHT_BENCH_BATCH=0 keeps the last batch
# results. bench/compress.sh adds the precompute table.
set -euo pipefail
cd "$(dirname "$0")/.."
out=bench/out
runs=${EIGENLIGHT_BENCH_RUNS:-3}
mkdir -p "$out"
rm -f "$out/meta.jsonl"
rm -rf target/criterion/synthesis target/bench-runs
mkdir -p target/bench-runs
python3 -c 'import numpy' 2>/dev/null || python3 -m pip install --quiet numpy
sizes=${EIGENLIGHT_BENCH_SIZES:-320x240,1024x1024}
export EIGENLIGHT_BENCH_SIZES=$sizes
# The kernel benchmarks and numpy, one after the other, $runs times: this
# machine is shared, and bench/table.py keeps the fastest of all runs for
# every figure (the one least disturbed), so one busy minute does not
# decide a row.
# CPU time stolen by other guests of a shared machine, in % (from /proc/stat).
stolen() { awk '/^cpu /{print $9, $2+$3+$4+$5+$6+$7+$8+$9}' /proc/stat; }
for run in $(seq "$runs"); do
    s0=$(stolen)
    EIGENLIGHT_BENCH_META="$PWD/$out/meta.jsonl" cargo bench --bench kernel -- --noplot
    s1=$(stolen)
    echo "$s0 $s1" | awk -v r="$run" '{printf "{\"run\": %d, \"stolen_percent\": %.1f}\n", r, 100 * ($3 - $1) / ($4 - $2)}' \
        >>"target/bench-runs/stolen.jsonl"
    mv target/criterion/synthesis "target/bench-runs/synthesis_$run"
    # numpy right after, on the same shapes; OpenBLAS tuning variables are
    # unset so numpy runs as it would for a user.
    env -u OPENBLAS_CORETYPE -u OPENBLAS_L2_SIZE python3 bench/numpy_kernel.py \
        --sizes "$sizes" --ps "${EIGENLIGHT_BENCH_PS:-1,5,10,25}" \
        --quants "${EIGENLIGHT_BENCH_QUANTS:-f32,f16,u8}" \
        --align "${EIGENLIGHT_BENCH_ALIGN:-aligned,none}" \
        --out "target/bench-runs/numpy_kernel_$run.json"
done
if [ "${EIGENLIGHT_BENCH_BATCH:-1}" != 0 ]; then
    rm -rf target/criterion/batch
    cargo bench --bench batch -- --noplot
fi
python3 bench/table.py > "$out/tables.md"
cat "$out/tables.md"
