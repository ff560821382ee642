#!/usr/bin/env bash
# The learner's stall share: the part of a burn learner's wall time spent
# waiting for or converting batches (receiving and reading them runs on a
# prefetch thread beside the updates), with the data already there, so
# that the figure is the data path's and not the actors' pace. A daemon on
# a fresh root, an experiment filled by one random actor (not paced), then
# rae-learner for UPDATES updates; prints the learner's summary line
# (`stall_share`, `updates_per_s`).
#
#   scripts/bench-stall.sh [TASK] [ALGO] [UPDATES] [PIXELS]
#   (defaults: cartpole.swingup sac 2000, no pixels; PIXELS e.g. 64x64)
# RAED_BIN_DIR=DIR uses the binaries in DIR instead of building them.
set -euo pipefail
cd "$(dirname "$0")/.."
task="${1:-cartpole.swingup}"; algo="${2:-sac}"; updates="${3:-2000}"; pixels="${4:-}"
./scripts/setup.sh >/dev/null
if [ -n "${RAED_BIN_DIR:-}" ]; then
    bin="$RAED_BIN_DIR"
else
    cargo build --release --locked -q -p raed -p raed-actors -p raed-learner --bins
    bin="${CARGO_TARGET_DIR:-target}/release"
fi
root="$(mktemp -d /tmp/raed-stall.XXXXXX)"
"$bin/raed" start --root "$root" --sync false 2>"$root/daemon.log" &
daemon=$!
cleanup() { kill "$daemon" 2>/dev/null || true; wait "$daemon" 2>/dev/null || true; rm -rf "$root"; }
trap cleanup EXIT
until "$bin/raed" status --root "$root" >/dev/null 2>&1; do sleep 0.1; done
px=()
[ -n "$pixels" ] && px=(--pixels "$pixels")
schema="$("$bin/rae-actor" --task "$task" "${px[@]}" --print-schema)"
"$bin/raed" experiment create run --root "$root" --schema "$schema" --task "$task" --algorithm "$algo" --ring-capacity 20000 >/dev/null
"$bin/rae-actor" --root "$root" -x run --task "$task" "${px[@]}" --seed 1 --steps 10000 -q >/dev/null 2>&1
"$bin/rae-learner" --root "$root" -x run --task "$task" --algo "$algo" --batch-size 256 --max-updates "$updates" \
    --eval-every-steps 0 --eval-episodes 0 --progress-secs 0 | tail -1
