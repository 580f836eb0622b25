#!/usr/bin/env bash
# One capture on N machines (issue 35): the 4000x3000 x 49 JPEG dome of
# bench/big-rti.sh compressed whole, then as a tiled compression's steps
# (`compress --stage-part K/N`, `--tile K/N`, `--from-tiles`), each step
# timed alone on this machine, one after another. N machines would run
# the N parts of each step at once: the critical path is the slowest stage
# part, then the slowest tile, then the assembly. Checks that the tiled
# model is the whole one's bytes. Writes bench/out/row-tiles.jsonl.
#
#   bench/row-tiles.sh                       # N = 4
#   EIGENLIGHT_TILES="2 4 8" bench/row-tiles.sh
#   EIGENLIGHT_BIG_DATA=path/to/dome bench/row-tiles.sh
#
# The data: bench/big-rti.sh's (made by it when missing, in
# EIGENLIGHT_BENCH_WORK, default /tmp/eigenlight-big-rti). Disk: the stage
# (1.8 GB) and the tiles (4 bytes x P a pixel, ~2.9 GB at P = 60) in the
# work folder.
set -euo pipefail
cd "$(dirname "$0")/.."
out=bench/out
mkdir -p "$out"
cargo build --release --quiet
bin=$PWD/target/release/eigenlight
work=${EIGENLIGHT_BENCH_WORK:-/tmp/eigenlight-big-rti}
data=${EIGENLIGHT_BIG_DATA:-$work/dome-4000x3000-49}
if [ ! -f "$data/lights.lp" ]; then
    EIGENLIGHT_BIG_SIZES="4000x3000:49" bash bench/big-rti.sh >/dev/null
fi
opts=(--memory 1024 -q)
seconds() { # command... : its wall time in seconds on stdout
    local t0 t1
    t0=$(date +%s.%N)
    "$@" >/dev/null
    t1=$(date +%s.%N)
    awk -v a="$t0" -v b="$t1" 'BEGIN { printf "%.3f", b - a }'
}
tiles_dir="$work/row-tiles"
rm -rf "$tiles_dir"
mkdir -p "$tiles_dir"
whole=$(seconds "$bin" compress "$data" -o "$tiles_dir/whole.safetensors" "${opts[@]}")
echo "whole: $whole s" >&2
: >"$out/row-tiles.jsonl"
for n in ${EIGENLIGHT_TILES:-4}; do
    stage="$tiles_dir/stage"
    rm -f "$stage"
    stage_s=()
    for ((k = 0; k < n; k++)); do
        stage_s+=("$(seconds "$bin" compress "$data" --stage "$stage" --stage-part "$k/$n" "${opts[@]}")")
    done
    tile_s=()
    tiles=()
    for ((k = 0; k < n; k++)); do
        tiles+=("$tiles_dir/tile-$k")
        tile_s+=("$(seconds "$bin" compress "$data" --stage "$stage" --tile "$k/$n" -o "$tiles_dir/tile-$k" "${opts[@]}")")
    done
    assemble=$(seconds "$bin" compress "$data" --stage "$stage" --from-tiles "${tiles[@]}" \
        -o "$tiles_dir/tiled.safetensors" "${opts[@]}")
    cmp "$tiles_dir/whole.safetensors" "$tiles_dir/tiled.safetensors"
    max() { printf '%s\n' "$@" | sort -g | tail -1; }
    sum() { printf '%s\n' "$@" | awk '{ s += $1 } END { printf "%.3f", s }'; }
    critical=$(sum "$(max "${stage_s[@]}")" "$(max "${tile_s[@]}")" "$assemble")
    echo "N = $n: stage parts ${stage_s[*]} s, tiles ${tile_s[*]} s, assembly $assemble s;" \
        "critical path $critical s against $whole s whole (same bytes)" >&2
    printf '{"data": "%s", "machines": %s, "whole_s": %s, "stage_s": [%s], "tile_s": [%s], "assemble_s": %s, "critical_path_s": %s, "all_steps_s": %s}\n' \
        "$(basename "$data")" "$n" "$whole" "$(IFS=,; echo "${stage_s[*]}")" "$(IFS=,; echo "${tile_s[*]}")" \
        "$assemble" "$critical" "$(sum "${stage_s[@]}" "${tile_s[@]}" "$assemble")" >>"$out/row-tiles.jsonl"
    rm -f "$stage" "${tiles[@]}"
done
rm -rf "$tiles_dir"
