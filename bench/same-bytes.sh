#!/usr/bin/env bash
# Behaviour unchanged, byte for byte: writes the same seven models with two
# binaries and compares them with cmp (issue 36's check for refactors).
#
#   bash bench/same-bytes.sh BASE_BINARY [NEW_BINARY]
#
# NEW_BINARY defaults to target/release/eigenlight. The models: the shared
# POV-Ray dome with the defaults (cross-validation, the rate–distortion
# chooser, a coded model); a JPEG tabletop dome, u8, aligned, per-channel,
# 2 clusters; HDR spheres on the grid, f16, 3 clusters, --choose off; the
# tabletop with --budget 6; and three 320×240 PNG sets read in bands
# (--memory 16): u8 with 4 clusters (the spill file), coded and aligned with
# 2 clusters, f16 with 3 clusters and the gathered statistics sample.
# Prints one line per model and exits 1 if any differs.
set -euo pipefail
cd "$(dirname "$0")/.."
base=$1
new=${2:-target/release/eigenlight}
dome=${DOME:-../shared/data/povray-dome/fit}
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
d=$work/data
mkdir -p "$d"
"$new" render-olat -q --scene tabletop --size 96x72 --lights dome:40 --format jpg -o "$d/tabletop"
"$new" render-olat -q --scene spheres --size 64x48 --lights grid:9 -o "$d/spheres"
"$new" render-olat -q --scene spheres --size 320x240 --lights dome:30 --format png -o "$d/big"
models() {
  local b=$1 o=$2
  mkdir -p "$o"
  "$b" compress -q "$dome" -o "$o/dome-default.safetensors"
  "$b" compress -q "$d/tabletop" -o "$o/tabletop-u8.safetensors" --quantize u8 --align major-axis --color per-channel --clusters 2 -p 12
  "$b" compress -q "$d/spheres" -o "$o/spheres-f16.safetensors" --quantize f16 --choose off --clusters 3 -p 10
  "$b" compress -q "$d/tabletop" -o "$o/tabletop-webp.safetensors" --budget 6
  "$b" compress -q "$d/big" -o "$o/big-banded-u8.safetensors" --quantize u8 --clusters 4 -p 8 --memory 16 --align none
  "$b" compress -q "$d/big" -o "$o/big-banded-aligned.safetensors" --quantize webp --clusters 2 -p 8 --memory 16 --align major-axis
  "$b" compress -q "$d/big" -o "$o/big-gathered-f16.safetensors" --quantize f16 --clusters 3 -p 8 --memory 16 --align none --statistics-pixels 20000
}
models "$base" "$work/base"
models "$new" "$work/new"
status=0
for f in "$work"/base/*; do
  name=$(basename "$f")
  if cmp -s "$f" "$work/new/$name"; then
    echo "same      $name ($(stat -c %s "$f") bytes)"
  else
    echo "DIFFERENT $name"
    status=1
  fi
done
exit $status
