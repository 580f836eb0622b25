#!/usr/bin/env bash
# The reliability corpus's full-disk cases on a real full file system
# (issue 32): mounts a 1 MiB tmpfs, fills it to a few kilobytes, and runs
# the #[ignore]d tests of tests/corpus_files.rs with EIGENLIGHT_TMPFS
# pointing at it. Needs root (mount); CI runs the same cases through
# RLIMIT_FSIZE instead (tests/corpus_files.rs, "full disk").
#
#   sudo bash tests/tmpfs.sh
set -euo pipefail
cd "$(dirname "$0")/.."
mnt=$(mktemp -d)
cleanup() { umount "$mnt" 2>/dev/null || true; rmdir "$mnt" 2>/dev/null || true; }
trap cleanup EXIT
mount -t tmpfs -o size=1m tmpfs "$mnt"
# Leave about 8 KB free.
head -c $((1024 * 1024 - 8192)) /dev/zero > "$mnt/filler" 2>/dev/null || true
df -h "$mnt" | tail -1
EIGENLIGHT_TMPFS="$mnt" cargo test --test corpus_files -- --ignored --nocapture
