#!/usr/bin/env bash
# Is the cross-validated default as good as the best fixed setting it could
# have picked? On the RTI dome protocol (49 JPEG lights in rings, 20 held out
# between them), every candidate of `compress --choose auto` under the 27 B/px
# budget is fitted on all 49 lights and scored at the 20 held-out lights
# (8-bit PSNR), beside the default.
#
#     bash bench/choose-vs-fixed.sh [scene ...]     # default: relief tabletop
#
# Prints one table per scene; about 5 minutes a scene on 2 cores.
set -euo pipefail
cd "$(dirname "$0")/.."
cargo build --release --quiet
B=target/release/eigenlight
T=$(mktemp -d)
trap 'rm -rf "$T"' EXIT
FIT=rings:10x18,30x12,50x10,70x8,90x1
HELD=rings:20x8,40x4,60x4,80x4@half
scenes=("$@")
[ ${#scenes[@]} -eq 0 ] && scenes=(relief tabletop)
for scene in "${scenes[@]}"; do
  "$B" render-olat -o "$T/$scene" --scene "$scene" --lights "$FIT+$HELD" --format jpg -q
  "$B" render-olat -o "$T/$scene-held" --scene "$scene" --lights "$HELD" --format jpg -q
  echo "## $scene: held-out 8-bit PSNR (dB), 27 B/px budget"
  "$B" eval "$T/$scene" -o "$T/r-default" --holdout "$T/$scene-held/lights.lp" \
      --variants default --json -q | python3 bench/holdout_row.py
  for space in linear encoded; do
    for q in u8 f16; do
      # The most components within 27 B/px (an aligned model stores a
      # 2-byte angle per pixel): per-channel 3·P numbers, joint colour P.
      if [ $q = u8 ]; then pn=9; pa=8; jn=27; ja=25; else pn=4; pa=4; jn=13; ja=12; fi
      for v in pca:$pn paper:$pa joint:$jn joint-paper:$ja; do
        "$B" eval "$T/$scene" -o "$T/r" --holdout "$T/$scene-held/lights.lp" --variants "${v%%:*}" \
            --components "${v##*:}" --quantize $q --interpolate-in $space --json -q |
            python3 bench/holdout_row.py $space $q
      done
    done
  done
  # The default's own family: joint colour, 16 clusters (cluster id 2 B/px).
  for interp in auto smooth-rbf; do
    "$B" eval "$T/$scene" -o "$T/r" --holdout "$T/$scene-held/lights.lp" --variants joint \
        --components 25 --clusters 16 --quantize u8 --interpolate-in encoded --interpolation $interp \
        --json -q | python3 bench/holdout_row.py encoded u8 K=16 $interp
  done
  # The interpolants cross-validation tries on its best setting.
  for interp in smooth-rbf hsh2; do
    for v in joint:27 joint-paper:25; do
      "$B" eval "$T/$scene" -o "$T/r" --holdout "$T/$scene-held/lights.lp" --variants "${v%%:*}" \
          --components "${v##*:}" --quantize u8 --interpolate-in encoded --interpolation $interp \
          --json -q | python3 bench/holdout_row.py encoded u8 $interp
    done
  done
done
