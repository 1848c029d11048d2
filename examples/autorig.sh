#!/usr/bin/env bash
# Auto-rig any neutral face: the 53 ARKit-named blendshapes (OBJs + .glb), a contact sheet,
# a posed mesh and an animation driven by a Live Link Face recording.
# Usage: examples/autorig.sh NEUTRAL.obj LIVELINK.csv OUT_DIR
set -euo pipefail
neutral=$1; rec=$2; out=$3
nfrtool blendshapes "$neutral" -o "$out/blendshapes"
nfrtool render "$out"/blendshapes/*.obj -o "$out/blendshapes.png" --view front --cols 9
nfrtool rig "$neutral" --set jawOpen=0.6 --set mouthSmile_L=0.8 --set mouthSmile_R=0.8 -o "$out/smile.obj"
nfrtool animate "$neutral" --arkit "$rec" --every 2 -o "$out/anim"
nfrtool render "$out/anim" -o "$out/anim.mp4" --fps 30
