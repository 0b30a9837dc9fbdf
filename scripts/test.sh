#!/usr/bin/env bash
# The tests on a fresh machine: set-up (idempotent), then the whole workspace.
# Extra arguments go to `cargo test` (e.g. `-p expo-sim`).
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
./scripts/setup.sh
cargo test --workspace "$@"
