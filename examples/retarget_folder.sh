#!/usr/bin/env bash
# Retarget every scan of a folder (one expression sequence, any topology) onto a neutral face.
# Usage: examples/retarget_folder.sh SCANS_DIR TARGET_NEUTRAL.obj OUT_DIR
# Needs the ICT FaceKit for standardization: export NFRTOOL_FACEKIT=/path/to/ICT-FaceKit
set -euo pipefail
scans=$1; target=$2; out=$3
mkdir -p "$out"
# standardized copies are computed on the fly; --skip-existing makes a killed job resumable
nfrtool retarget "$scans" "$target" -o "$out/frames" --codes "$out/weights.csv" --skip-existing \
  --json "$out/report.json"
nfrtool render "$out/frames" -o "$out/preview.gif" --fps 24
nfrtool render "$out/frames" -o "$out/sheet.png" --every 10
