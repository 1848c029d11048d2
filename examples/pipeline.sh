#!/usr/bin/env bash
# Shell pipeline: standardize a folder of scans, then encode their expressions as ARKit weights.
# Usage: examples/pipeline.sh SCANS_DIR OUT_DIR
set -euo pipefail
in=$1; out=$2
find "$in" -name '*.obj' | sort -V | nfrtool standardize - -o "$out/std" --json "$out/std.json"
ls "$out"/std/*.obj | nfrtool encode - --no-standardize -o "$out/weights.csv"
nfrtool encode "$out/std" --no-standardize --format livelink -o "$out/livelink.csv"
