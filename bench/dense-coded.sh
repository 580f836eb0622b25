#!/usr/bin/env bash
# Quality per stored byte on dense sets (issue 33): the built-in spheres and
# tabletop (349 grid lights, 320×240, EXR) and ../shared/data/povray-still-life
# (349 lights, 160×120, HDR), compressed with the default settings at
# budgets of 24 and 78 B/px of file, scored as `eigenlight demo` does: eq. 17
# PSNR and ꟻLIP under the three built-in skies and one distant light
# against the uncompressed relight (`examples/dense.rs`).
#
#     bash bench/dense-coded.sh             # builds release first
#
# About 5 minutes on 2 cores.
set -euo pipefail
cd "$(dirname "$0")/.."
if [ -z "${EIGENLIGHT:-}" ]; then
  cargo build --release --quiet
  cargo build --release --quiet --example dense
fi
E=${EIGENLIGHT:-target/release/eigenlight}
S=${DENSE:-target/release/examples/dense}
T=$(mktemp -d)
trap 'rm -rf "$T"' EXIT
"$E" render-olat -q --scene spheres -o "$T/spheres" --format exr
"$E" render-olat -q --scene tabletop -o "$T/tabletop" --format exr
sets="$T/spheres/lights.lp $T/tabletop/lights.lp"
[ -d ../shared/data/povray-still-life ] && sets="$sets ../shared/data/povray-still-life/lights.lp"
for lp in $sets; do
  name=$(basename "$(dirname "$lp")")
  echo "== $name"
  models=()
  for b in 24 78; do
    s=$(date +%s.%N)
    "$E" compress "$lp" -o "$T/$name-$b.safetensors" --budget "$b" -q
    echo "budget $b: compress $(echo "$(date +%s.%N) - $s" | bc | cut -c1-5) s"
    models+=("$T/$name-$b.safetensors")
  done
  "$S" "$lp" "${models[@]}" | sed "s|$T/||"
done
