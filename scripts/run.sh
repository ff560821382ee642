#!/usr/bin/env bash
# The main job on its built-in default: sets up, builds, and runs
# `raed demo` (two experiments archived, reopened, and sampled as mixed
# batches from the archives and an online ring). Extra arguments go to
# `raed demo` (e.g. --root DIR).
set -euo pipefail
cd "$(dirname "$0")/.."
./scripts/setup.sh
exec cargo run --quiet --release --locked -p raed -- demo "$@"
