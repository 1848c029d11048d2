#!/usr/bin/env bash
# Transfer every frame of a scan sequence onto a target face of the same topology.
# Usage: examples/transfer_sequence.sh SRC_NEUTRAL.obj FRAMES_DIR TGT_NEUTRAL.obj OUT_DIR
set -euo pipefail
nfrtool transfer "$1" "$2" "$3" -o "$4" --skip-existing --json "$4/report.json"
