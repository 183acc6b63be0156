#!/usr/bin/env bash
# Pictures for the README, made with the command line tool. Run from the repository root:
#   bash examples/make_gallery.sh            (needs ../shared/meshes for the real meshes)
# Only meshes whose licence allows showing them (../shared/meshes/SOURCES.md):
# spot (public domain), cat and demosthenes (CC BY 4.0), bunny (Stanford, with credit).
set -euo pipefail
out=examples/gallery
meshes=../shared/meshes
mkdir -p "$out"
torchflow demo --subdivisions 5 --out "$out/icosphere.png" --quiet
torchflow demo --mesh torus --out "$out/torus.png" --quiet
if [ -d "$meshes" ]; then
    torchflow flow "$meshes/spot.obj" --up y --view back --out "$out/spot.png" --quiet
    torchflow flow "$meshes/cat.obj" --up y --view back --out "$out/cat.png" --quiet
    torchflow flow "$meshes/bunny.obj" --seed 3 --up y --view front --out "$out/bunny.png" --quiet
fi
