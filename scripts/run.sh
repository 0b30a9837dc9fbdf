#!/usr/bin/env bash
# The main job on a fresh machine: set-up (idempotent), build, run.
# Until the learner lands, the default job records scripted-expert
# demonstrations of cube-pick and renders the first one as a GIF.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
./scripts/setup.sh
# --all-targets: the same feature set as the tests, so one build serves both commands.
cargo build --workspace --all-targets
out=${EXPO_FT_OUT:-runs/default}
./target/debug/expo-ft collect-demos --task cube-pick --episodes 10 --out "$out/demos"
./target/debug/expo-ft render "$out/demos/episodes/00000000.ep" --out "$out/demo-0.gif"
echo "episodes: $out/demos (format: docs/episode-store.md); animation: $out/demo-0.gif"
