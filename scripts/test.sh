#!/usr/bin/env bash
# Sets up (with the Python dm_control reference the task tests compare
# against, and PyTorch for the Python tests) and runs the whole test suite:
# the workspace's Rust tests, the learner's device tests (wgpu), then the
# Python package's pytest tests.
set -euo pipefail
cd "$(dirname "$0")/.."
./scripts/setup.sh --test
cargo test --workspace --locked "$@"
# The agents on burn's wgpu backend (Mesa's software Vulkan driver where
# there is no GPU, installed by the set-up above, so a device that does not
# open fails these tests rather than skipping them).
RAED_TEST_DEVICE_REQUIRED=1 cargo test -p raed-learner --features wgpu --test devices --locked
# The Python package's tests (python/tests), against the daemon and actors
# cargo just built.
target="${CARGO_TARGET_DIR:-target}"
RAED_BIN_DIR="$(cd "$target" && pwd)/debug" exec .deps/venv/bin/python -m pytest -q python/tests
