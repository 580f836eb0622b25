#!/usr/bin/env bash
# Makes docs/results.md and its plots and pictures:
#
#     bash docs/make-results.sh
#
# Renders the built-in data (the spheres scene at the defaults: 349 lights on
# the Q = 21 grid, 320×240; and a relief coin under an RTI-like dome of 50
# lights), then runs `eigenlight eval` on each. About 5 minutes on 2 cores.
set -euo pipefail
cd "$(dirname "$0")/.."
cargo build --release --quiet
B=target/release/eigenlight
T=$(mktemp -d)
trap 'rm -rf "$T"' EXIT
"$B" render-olat -o "$T/spheres" -q
"$B" render-olat -o "$T/coin" --scene relief --lights dome:50 -q
rm -rf docs/results
"$B" eval "$T/spheres" -o docs/results/spheres --link-prefix results/spheres -q \
    --title "Spheres, 349 lights on the Q = 21 grid, under three built-in skies"
"$B" eval "$T/coin" -o docs/results/coin --link-prefix results/coin -q --holdout-every 5 \
    --title "Relief coin, RTI-like dome of 50 lights, every 5th light held out"
{
  echo "# Results"
  echo
  echo "Made by \`bash docs/make-results.sh\` ($(date -u +%Y-%m-%d), $(nproc) cores); the numbers"
  echo "below are that run's. Raw numbers: \`docs/results/*/results.json\`."
  echo
  cat docs/results/spheres/report.md
  echo
  cat docs/results/coin/report.md
} > docs/results.md
echo "wrote docs/results.md"
