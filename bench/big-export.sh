#!/usr/bin/env bash
# The web exports of a big model (issue 34): `export-relight --layout
# deepzoom` and `export-web` of a model of a museum capture's size, each
# under /usr/bin/time -v for wall time and peak RSS. The model is the
# `relief` coin compressed at 1000x750 under a 60-light JPEG dome (default
# settings), its pixels repeated to each size by `examples/tile_model.rs`
# (no capture of that size to compress: the export's work depends on the
# pixels, P, the clusters and the planes, not on the values). Writes
# bench/out/big-export.jsonl (one line per size).
#
#   bench/big-export.sh                               # 4000x3000
#   EIGENLIGHT_BIG_SIZES="4000x3000 10000x8000" bench/big-export.sh
#
# EIGENLIGHT_EXPORT_ARGS adds options to export-relight (e.g.
# "--resolution 9" for a quicker run whose memory is the default's, or
# "--node-stride 1" for every node a pixel; the base is given them too);
# EIGENLIGHT_BASE_BIN=path/to/other/eigenlight also measures that binary's
# export-relight right after this one's (the same layout and options:
# turns); EIGENLIGHT_CODED=1 codes the repeated models' planes as
# `compress` does (`tile_model --coded`: WebP tiles, the big-view models)
# instead of storing 8-bit codes; EIGENLIGHT_SKIP_WEB=1 leaves export-web
# out (4.5 GB of disk at 10000x8000).
set -euo pipefail
cd "$(dirname "$0")/.."
out=bench/out
mkdir -p "$out"
cargo build --release --quiet --bin eigenlight --example tile_model
bin=$PWD/target/release/eigenlight
tile=$PWD/target/release/examples/tile_model
work=${EIGENLIGHT_BENCH_WORK:-/tmp/eigenlight-big-export}
mkdir -p "$work"
measure() { # name, log, command...
    local name=$1 log=$2
    shift 2
    /usr/bin/time -v "$@" >"$log.out" 2>"$log"
    local wall rss
    wall=$(grep 'Elapsed (wall clock)' "$log" | awk '{print $NF}' |
        awk -F: '{ if (NF == 3) print $1 * 3600 + $2 * 60 + $3; else print $1 * 60 + $2 }')
    rss=$(grep 'Maximum resident set size' "$log" | awk '{print $NF / 1024}')
    echo "$name: $wall s, peak RSS $rss MB" >&2
    printf '"%s": {"seconds": %s, "rss_mb": %s}' "$name" "$wall" "$rss"
}
small="$work/small.safetensors"
if [ ! -f "$small" ]; then
    "$bin" render-olat -q --scene relief --lights dome:60 --size 1000x750 --format jpg -o "$work/dome"
    "$bin" compress -q "$work/dome" -o "$small"
fi
extra=${EIGENLIGHT_EXPORT_ARGS:-}
: >"$out/big-export.jsonl"
for size in ${EIGENLIGHT_BIG_SIZES:-4000x3000}; do
    if [ -n "${EIGENLIGHT_CODED:-}" ]; then
        model="$work/c-$size.safetensors"
        [ -f "$model" ] || "$tile" "$small" "$size" "$model" --coded
    else
        model="$work/m-$size.safetensors"
        [ -f "$model" ] || "$tile" "$small" "$size" "$model"
    fi
    log=$(mktemp)
    rm -rf "$work/dz" "$work/web" "$work/base"
    # shellcheck disable=SC2086
    r=$(measure export_relight_deepzoom "$log" "$bin" export-relight -q "$model" -o "$work/dz" \
        --layout deepzoom --memory 1024 $extra)
    dz_bytes=$(du -sb "$work/dz" | cut -f1)
    rm -rf "$work/dz"
    x='"export_web": null'
    if [ -z "${EIGENLIGHT_SKIP_WEB:-}" ]; then
        x=$(measure export_web "$log" "$bin" export-web -q "$model" -o "$work/web")
        rm -rf "$work/web"
    fi
    base=""
    if [ -n "${EIGENLIGHT_BASE_BIN:-}" ]; then
        # shellcheck disable=SC2086
        b=$(measure base_export_relight_deepzoom "$log" "$EIGENLIGHT_BASE_BIN" export-relight -q \
            "$model" -o "$work/base" --layout deepzoom --memory 1024 $extra)
        rm -rf "$work/base"
        base=", $b"
    fi
    rm -f "$log" "$log.out"
    echo "{\"size\": \"$size\", \"export_args\": \"$extra\", \"model_bytes\": $(stat -c %s "$model"), \"deepzoom_bytes\": $dz_bytes, $r, $x$base}" >>"$out/big-export.jsonl"
done
