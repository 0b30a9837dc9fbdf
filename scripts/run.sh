#!/usr/bin/env bash
# The main job on a fresh machine: set-up (idempotent), build, run.
# The default job trains EXPO-FT on the built-in cube-pick task
# (configs/train-cube-pick.toml): demos -> SFT -> online RL with simulated
# interventions -> 30-trial evaluations. A second run resumes (or, once
# finished, just reports); pass other `expo-ft train` flags through.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
./scripts/setup.sh
# --all-targets: the same feature set as the tests, so one build serves both commands.
cargo build --workspace --all-targets
out=${EXPO_FT_OUT:-runs/cube-pick}
./target/debug/expo-ft train --config configs/train-cube-pick.toml --out "$out" --resume "$@"
