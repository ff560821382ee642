#!/usr/bin/env bash
# Idempotent set-up of everything raed needs to build, run and test on a
# fresh machine: quick when already done. Today: a Rust toolchain (checked,
# not installed: the machine's rustup provides it) and numpy for the format
# test that reads an archive from Python.
set -euo pipefail
cd "$(dirname "$0")/.."

if ! command -v cargo >/dev/null 2>&1; then
    echo "setup: cargo not found; install Rust (rustup) first" >&2
    exit 2
fi

if command -v python3 >/dev/null 2>&1; then
    if ! python3 -c 'import numpy' >/dev/null 2>&1; then
        echo "setup: installing numpy (for the archive format test)"
        python3 -m pip install --quiet --disable-pip-version-check 'numpy>=1.24' \
            || { echo "setup: could not install numpy" >&2; exit 2; }
    fi
else
    echo "setup: python3 not found: the numpy format test will be skipped"
fi
