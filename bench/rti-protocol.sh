#!/usr/bin/env bash
# The default model's file and held-out quality on the RTI dome protocol
# (issue 33): 49 JPEG lights in rings to fit, 20 held out between them, for
# the relief coin, the tabletop, and the tabletop with a camera's noise
# (`render-olat --noise 2000`: shot noise of 2000 e⁻ at value 1 and 3 e⁻ of
# read noise, before the JPEG). Each set is compressed with the default
# settings and scored at the held-out lights by `examples/heldout.rs`
# (8-bit PSNR, MSE pooled, bytes of the whole file). With OLD=path/to/an
# older eigenlight binary, that binary's default is scored beside it
# (e.g. the default before coded models, commit c99bcdc: 27 B/px of
# coefficients).
#
#     bash bench/rti-protocol.sh
#     OLD=../old/target/release/eigenlight bash bench/rti-protocol.sh
#
# About 3 minutes on 2 cores (twice that with OLD). SIZE=WxH renders the
# scenes at that size instead of 320x240 and SCENES picks some of them,
# e.g. a dome whose planes are coded in tiles (issue 37's WebP effort):
#
#     SIZE=2400x1800 SCENES=relief EIGENLIGHT_TIMINGS=1 bash bench/rti-protocol.sh
set -euo pipefail
cd "$(dirname "$0")/.."
cargo build --release --quiet
cargo build --release --quiet --example heldout
E=target/release/eigenlight
H=target/release/examples/heldout
T=$(mktemp -d)
trap 'rm -rf "$T"' EXIT
FIT=rings:10x18,30x12,50x10,70x8,90x1
HELD=rings:20x8,40x4,60x4,80x4@half
size=()
if [ -n "${SIZE:-}" ]; then size=(--size "$SIZE"); fi
for set in ${SCENES:-relief tabletop tabletop:2000}; do
  scene=${set%%:*}
  render=("${size[@]}")
  name=$scene
  if [ "$set" != "$scene" ]; then render+=(--noise "${set##*:}"); name="$scene-noise${set##*:}"; fi
  "$E" render-olat -o "$T/$name" --scene "$scene" --lights "$FIT" --format jpg "${render[@]}" -q
  "$E" render-olat -o "$T/$name-held" --scene "$scene" --lights "$HELD" --format jpg "${render[@]}" -q
  s=$(date +%s.%N)
  "$E" compress "$T/$name" -o "$T/$name.safetensors" -q
  t=$(echo "$(date +%s.%N) - $s" | bc | cut -c1-5)
  echo "$name default ($t s): $("$H" "$T/$name.safetensors" "$T/$name-held")"
  if [ -n "${OLD:-}" ]; then
    s=$(date +%s.%N)
    "$OLD" compress "$T/$name" -o "$T/$name-old.safetensors" -q
    t=$(echo "$(date +%s.%N) - $s" | bc | cut -c1-5)
    echo "$name old default ($t s): $("$H" "$T/$name-old.safetensors" "$T/$name-held")"
  fi
done
