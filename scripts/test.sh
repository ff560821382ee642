#!/usr/bin/env bash
# Sets up (with the Python dm_control reference the task tests compare
# against) and runs the whole test suite.
set -euo pipefail
cd "$(dirname "$0")/.."
./scripts/setup.sh --test
exec cargo test --workspace --locked "$@"
