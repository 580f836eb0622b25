#!/usr/bin/env bash
# Quality per stored byte on the shared POV-Ray dome (issue 33): fits
# ../shared/data/povray-dome/fit, relights at the 18 held-out lights of
# heldout/ and prints 8-bit PSNR (MSE pooled) against the file's real bytes
# per pixel, for
#   - the default `compress` at several budgets (coded model, RD chooser),
#   - fixed settings coded at several WebP qualities and as raw 8-bit codes
#     (the storage's own cost, the same fit),
#   - the load time of each model (coded planes are decoded at load).
#
#     bash bench/coded-planes.sh            # builds release first
#     EIGENLIGHT=path/to/eigenlight HELDOUT=path/to/heldout bash bench/coded-planes.sh
#
# About 3 minutes on 2 cores.
set -euo pipefail
cd "$(dirname "$0")/.."
if [ -z "${EIGENLIGHT:-}" ]; then
  cargo build --release --quiet
  cargo build --release --quiet --example heldout
fi
E=${EIGENLIGHT:-target/release/eigenlight}
H=${HELDOUT:-target/release/examples/heldout}
D=${DOME:-../shared/data/povray-dome}
T=$(mktemp -d)
trap 'rm -rf "$T"' EXIT
echo "== default compress, budget in B/px of file"
for b in 2 3.35 4 8 27; do
  s=$(date +%s.%N)
  "$E" compress "$D/fit" -o "$T/m.safetensors" --budget "$b" -q
  t=$(echo "$(date +%s.%N) - $s" | bc)
  printf 'budget %-5s %6.1f s  ' "$b" "$t"
  "$H" "$T/m.safetensors" "$D/heldout"
done
echo "== fixed: joint, unaligned, smooth-rbf in encoded values, P = 60, 1 cluster"
FIXED="--choose off --color joint --align none --interpolation smooth-rbf --interpolate-in encoded -p 60 --clusters 1 -q"
"$E" compress "$D/fit" -o "$T/u8.safetensors" --quantize u8 $FIXED
printf 'u8 (raw)          '
"$H" "$T/u8.safetensors" "$D/heldout"
for q in 50 70 85 95 100; do
  "$E" compress "$D/fit" -o "$T/w.safetensors" --quantize webp --plane-quality "$q" $FIXED
  printf 'webp q%-3s         ' "$q"
  "$H" "$T/w.safetensors" "$D/heldout"
done
