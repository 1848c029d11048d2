#!/usr/bin/env bash
# Auto-rig any neutral face: the 53 ARKit-named blendshapes (meshes + .glb), a contact sheet,
# a posed mesh and an animation driven by a Live Link Face recording.
# Usage: examples/autorig.sh NEUTRAL.obj LIVELINK.csv OUT_DIR
# Needs the ICT FaceKit: export NFRTOOL_FACEKIT=/path/to/ICT-FaceKit
set -euo pipefail
neutral=$1; rec=$2; out=$3
nfrtool blendshapes "$neutral" -o "$out/blendshapes"          # outputs keep the neutral's format (.obj/.ply)
nfrtool render "$out/blendshapes" -o "$out/blendshapes.png" --view front --cols 9
nfrtool rig "$neutral" --set jawOpen=0.6 --set mouthSmile_L=0.8 --set mouthSmile_R=0.8 -o "$out/smile.obj"
nfrtool animate "$neutral" --arkit "$rec" --every 4 -o "$out/anim"
nfrtool render "$out/anim" -o "$out/anim.gif" --fps 15         # .mp4 needs: pip install imageio-ffmpeg
