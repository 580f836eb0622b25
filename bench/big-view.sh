#!/usr/bin/env bash
# The web viewer of a big model (issue 34 item 2): `export-web` of a coded
# model of a museum capture's size (a tile pyramid) under /usr/bin/time -v,
# then the page's first view in headless Chromium (SwiftShader: the GPU's
# work on the CPU), fitted to a 1920x1080 window: the time from navigation
# until the tiles in view are fetched, decoded and relit (the page's
# `eigenlight-view MS` report, `?report=1`), three loads in turns; then
# the median of 20 frames of that view with the eigen-numbers recomputed
# (`?bench=20`: relighting as the light moves, no tile fetched).
#
# The model is the `relief` coin compressed at 1000x750 under a 60-light
# JPEG dome (default settings), its pixels repeated to the size by
# `examples/tile_model.rs --coded` (coded again in 512-px tiles, as
# `compress` codes an image past 2048 px a side). Writes
# bench/out/big-view.jsonl (one line per size).
#
#   bench/big-view.sh                               # 10000x8000
#   EIGENLIGHT_BIG_SIZES="4000x3000 10000x8000" bench/big-view.sh
set -euo pipefail
cd "$(dirname "$0")/.."
out=bench/out
mkdir -p "$out"
cargo build --release --quiet --bin eigenlight --example tile_model
bin=$PWD/target/release/eigenlight
tile=$PWD/target/release/examples/tile_model
chromium=${EIGENLIGHT_CHROMIUM:-chromium}
work=${EIGENLIGHT_BENCH_WORK:-/tmp/eigenlight-big-view}
mkdir -p "$work"
small="$work/small.safetensors"
if [ ! -f "$small" ]; then
    "$bin" render-olat -q --scene relief --lights dome:60 --size 1000x750 --format jpg -o "$work/dome"
    "$bin" compress -q "$work/dome" -o "$small"
fi
seconds() { # /usr/bin/time -v log → wall seconds
    grep 'Elapsed (wall clock)' "$1" | awk '{print $NF}' |
        awk -F: '{ if (NF == 3) print $1 * 3600 + $2 * 60 + $3; else print $1 * 60 + $2 }'
}
rss_mb() { grep 'Maximum resident set size' "$1" | awk '{print $NF / 1024}'; }
page() { # URL, log → Chromium on the page in the background (its pid in $browser)
    local profile
    profile=$(mktemp -d)
    profiles+=("$profile")
    timeout 120 "$chromium" --headless --no-sandbox --use-angle=swiftshader \
        --enable-unsafe-swiftshader --disable-background-networking --no-first-run \
        --force-device-scale-factor=1 --window-size=1920,1080 \
        --user-data-dir="$profile" --enable-logging=stderr --v=0 "$1" 2>"$2" &
    browser=$!
}
stop_page() {
    kill "$browser" 2>/dev/null || true
    wait "$browser" 2>/dev/null || true
    rm -rf "${profiles[@]}"
    profiles=()
}
profiles=()
report() { # log, kind → the text of the page's first report of that kind
    local text
    for _ in $(seq 1200); do
        text=$(grep -o "\"eigenlight-$2 [^\"]*" "$1" | head -1 | cut -d' ' -f2- || true)
        [ -n "$text" ] && { echo "$text"; return 0; }
        if grep -q '"eigenlight-error' "$1"; then
            echo "the page failed: $(grep -o '"eigenlight-error [^"]*' "$1" | head -1)" >&2
            return 1
        fi
        sleep 0.1
    done
    echo "the page reported no $2 within 120 s" >&2
    return 1
}
: >"$out/big-view.jsonl"
for size in ${EIGENLIGHT_BIG_SIZES:-10000x8000}; do
    model="$work/m-$size.safetensors"
    log=$(mktemp)
    if [ ! -f "$model" ]; then
        /usr/bin/time -v "$tile" "$small" "$size" "$model" --coded 2>"$log"
        echo "$size: model made and coded in $(seconds "$log") s" >&2
    fi
    rm -rf "$work/web"
    /usr/bin/time -v "$bin" export-web -q "$model" -o "$work/web" 2>"$log"
    ex_s=$(seconds "$log")
    ex_mb=$(rss_mb "$log")
    echo "$size: export-web $ex_s s, peak RSS $ex_mb MB" >&2
    port=$((20000 + RANDOM % 20000))
    python3 -m http.server -b 127.0.0.1 -d "$work/web" "$port" >/dev/null 2>&1 &
    server=$!
    sleep 1
    views=()
    for turn in 1 2 3; do
        page "http://127.0.0.1:$port/index.html?report=1" "$log"
        ms=$(report "$log" view) || { stop_page; kill "$server"; exit 1; }
        stop_page
        echo "$size: first view, turn $turn: $ms ms" >&2
        views+=("$ms")
    done
    # Relighting the fitted view: 20 frames, each with χ recomputed.
    page "http://127.0.0.1:$port/index.html?report=1&bench=20" "$log"
    frame=$(report "$log" bench) || { stop_page; kill "$server"; exit 1; }
    stop_page
    echo "$size: a frame of the fitted view (whole, chi, GPU sum ms): $frame" >&2
    read -r f_whole f_chi f_sum <<<"$frame"
    kill "$server"
    files=$(find "$work/web" -type f | wc -l)
    echo "{\"size\": \"$size\", \"model_bytes\": $(stat -c %s "$model"), \"export_bytes\": $(du -sb "$work/web" | cut -f1), \"export_files\": $files, \"export_web\": {\"seconds\": $ex_s, \"rss_mb\": $ex_mb}, \"first_view_ms\": [$(IFS=,; echo "${views[*]}")], \"frame_ms\": {\"whole\": $f_whole, \"chi\": $f_chi, \"gpu_sum\": $f_sum}}" >>"$out/big-view.jsonl"
    rm -f "$log"
done
