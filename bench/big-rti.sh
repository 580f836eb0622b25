#!/usr/bin/env bash
# Big RTI photographs (issue 15, target 3): a JPEG dome at the size of a
# camera's photographs, made by upscaling a rendered one (no GB-sized files
# in the repository), then `compress` (default settings, --memory 1024),
# a relit frame and `export-web`, each under /usr/bin/time -v for wall time
# and peak RSS. Writes bench/out/big-rti.jsonl (one line per size).
#
#   bench/big-rti.sh                 # 4000x3000, 49 lights
#   EIGENLIGHT_BIG_SIZES="4000x3000:49 10000x8000:60" bench/big-rti.sh
#
# EIGENLIGHT_BASE_BIN=path/to/other/eigenlight also times that binary's
# compress in turns with this one's (base, this, base, this; "compress" is
# this binary's first turn, "compress_again" its second).
#
# Needs python3 with numpy and pillow (installed if missing) and some disk:
# the JPEGs (~0.3 GB at 4000x3000), compress's staged images (3 bytes a
# pixel and light, the 8-bit codes, in TMPDIR: 1.8 GB at 4000x3000 x 49,
# 14 GB at 10000x8000 x 60), the 8-bit model's f32 coefficients while they wait for
# their ranges (4 bytes x P a pixel in TMPDIR: 1.2 / 8 GB), the model and
# the exported folder (2.2 and 4.6 GB at 10000x8000).
set -euo pipefail
cd "$(dirname "$0")/.."
out=bench/out
mkdir -p "$out"
python3 -c 'import numpy, PIL' 2>/dev/null || python3 -m pip install --quiet numpy pillow
cargo build --release --quiet
bin=$PWD/target/release/eigenlight
work=${EIGENLIGHT_BENCH_WORK:-/tmp/eigenlight-big-rti}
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
: >"$out/big-rti.jsonl"
for spec in ${EIGENLIGHT_BIG_SIZES:-4000x3000:49}; do
    size=${spec%%:*}
    lights=${spec##*:}
    w=${size%x*}
    h=${size#*x}
    data="$work/dome-$size-$lights"
    if [ ! -f "$data/lights.lp" ]; then
        small="$work/small-$lights"
        [ -f "$small/lights.lp" ] || "$bin" render-olat -q --scene relief --lights "dome:$lights" \
            --size 1000x750 --format jpg -o "$small"
        mkdir -p "$data"
        cp "$small/lights.lp" "$data/"
        python3 - "$small" "$data" "$w" "$h" <<'EOF'
import os, sys
from PIL import Image
src, dst, w, h = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4])
for f in sorted(os.listdir(src)):
    if f.endswith(".jpg"):
        Image.open(os.path.join(src, f)).resize((w, h), Image.BICUBIC).save(
            os.path.join(dst, f), quality=92)
EOF
    fi
    log=$(mktemp)
    base=""
    if [ -n "${EIGENLIGHT_BASE_BIN:-}" ]; then
        b1=$(measure base_compress "$log" "$EIGENLIGHT_BASE_BIN" compress -q "$data" -o "$work/base.safetensors" --memory 1024)
    fi
    c=$(measure compress "$log" "$bin" compress -q "$data" -o "$work/m.safetensors" --memory 1024)
    if [ -n "${EIGENLIGHT_BASE_BIN:-}" ]; then
        b2=$(measure base_compress_again "$log" "$EIGENLIGHT_BASE_BIN" compress -q "$data" -o "$work/base.safetensors" --memory 1024)
        c2=$(measure compress_again "$log" "$bin" compress -q "$data" -o "$work/m.safetensors" --memory 1024)
        rm -f "$work/base.safetensors"
        base=", $b1, $b2, $c2"
    fi
    r=$(measure relight "$log" "$bin" relight -q "$work/m.safetensors" --sky --exposure auto -o "$work/relit.jpg")
    x=$(measure export_web "$log" "$bin" export-web -q "$work/m.safetensors" -o "$work/web")
    rm -f "$log" "$log.out"
    bytes=$(stat -c %s "$work/m.safetensors")
    echo "{\"size\": \"$size\", \"lights\": $lights, \"model_bytes\": $bytes, $c, $r, $x$base}" >>"$out/big-rti.jsonl"
    rm -rf "$work/web"
done
cat "$out/big-rti.jsonl"
