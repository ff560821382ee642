#!/usr/bin/env bash
# Sets up (with the Python dm_control reference the task tests compare
# against, and PyTorch for the Python tests) and runs the whole test suite:
# the workspace's Rust tests, the learner's device tests (wgpu) among them,
# then the Python package's pytest tests.
set -euo pipefail
cd "$(dirname "$0")/.."
./scripts/setup.sh --test
# One build serves every Rust test: the learner's wgpu feature is on for
# the whole workspace, so its device tests (the agents on burn's wgpu
# backend, on Mesa's software Vulkan driver where there is no GPU, which
# the set-up above installs) build with the rest rather than as a second
# dependency tree. A device that does not open fails them rather than
# skipping them.
# The tests across network namespaces (two hosts on one machine) need
# root, which CI has: there they fail rather than skip.
RAED_TEST_NETNS_REQUIRED="${RAED_TEST_NETNS_REQUIRED:-$([ "$(id -u)" = 0 ] && echo 1 || echo 0)}" \
RAED_TEST_DEVICE_REQUIRED=1 cargo test --workspace --locked --features raed-learner/wgpu "$@"
# The Python package's tests (python/tests), against the daemon and actors
# cargo just built.
target="${CARGO_TARGET_DIR:-target}"
RAED_BIN_DIR="$(cd "$target" && pwd)/debug" exec .deps/venv/bin/python -m pytest -q python/tests
