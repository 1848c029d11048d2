#!/usr/bin/env bash
# Shell pipeline over a folder of scans of ONE subject (one topology, e.g. a tracked sequence):
# check them, standardize them for a look, then read their expressions as ARKit weights.
# Usage: examples/pipeline.sh SCANS_DIR OUT_DIR
# Needs the ICT FaceKit: export NFRTOOL_FACEKIT=/path/to/ICT-FaceKit
set -euo pipefail
in=$1; out=$2
mkdir -p "$out"
find "$in" -name '*.obj' | sort -V | nfrtool check -
# each scan standardized on its own (a cut of its own): for inspection, with a before/after sheet
find "$in" -name '*.obj' | sort -V | head -4 | nfrtool standardize - -o "$out/std" --json "$out/std.json" \
  --sheet "$out/std.png"
# encoding the raw sequence standardizes every frame with the first frame's transform and cut, so
# all frames share one topology and are fitted as one subject
nfrtool encode "$in" -o "$out/weights.csv"
nfrtool encode "$in" --format livelink -o "$out/livelink.csv"
