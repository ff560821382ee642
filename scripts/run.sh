#!/usr/bin/env bash
# The main job on its built-in default. Sets up, builds, then:
#  1. `raed demo`: the storage layer (two experiments archived, reopened,
#     sampled as mixed batches from the archives and an online ring);
#  2. the daemon end to end: `raed start`, an experiment that replays the
#     demo's archives at 1/2, four synthetic actor processes publishing
#     steps, one learner process receiving mixed batches, `raed status`,
#     then the experiment is closed (its archive sealed) and the daemon
#     stopped. It ends by itself and prints the realised mix.
# The data root is $RAED_ROOT, else $XDG_DATA_HOME/raed, else
# ~/.local/share/raed (the same default as `raed`).
set -euo pipefail
cd "$(dirname "$0")/.."
./scripts/setup.sh
cargo build --quiet --release --locked -p raed --bins
cargo build --quiet --release --locked -p raed-client --examples
BIN=${CARGO_TARGET_DIR:-target}/release
ROOT=${RAED_ROOT:-${XDG_DATA_HOME:-$HOME/.local/share}/raed}
export RAED_ROOT=$ROOT

echo "== 1/2: the storage layer (raed demo) =="
"$BIN/raed" demo

echo
echo "== 2/2: the daemon end to end =="
"$BIN/raed" start 2> >(sed 's/^/  [daemon] /' >&2) &
DAEMON=$!
trap 'kill -TERM $DAEMON 2>/dev/null || true; wait $DAEMON 2>/dev/null || true' EXIT
for _ in $(seq 100); do "$BIN/raed" status >/dev/null 2>&1 && break; sleep 0.1; done
SCHEMA='position:f32[2],velocity:f32[2],camera:u8[16,16,3];action:f32[2]'
NAME=live-$(date +%s)
"$BIN/raed" experiment create "$NAME" --schema "$SCHEMA" --offline lineage:demo-b --ratio 1/2 \
    --ring-capacity 20000 --task demo.synthetic --algorithm none >/dev/null
echo "experiment $NAME replays the lineage of demo-b at 1/2; 4 actors and 1 learner start"
PIDS=()
for k in 0 1 2 3; do
    "$BIN/examples/synthetic_actor" "$ROOT" "$NAME" --episodes 20 --len 60 --actor "$k" --flush-every 16 >/dev/null &
    PIDS+=($!)
done
"$BIN/examples/minimal_learner" "$ROOT" "$NAME" --batches 50 --batch-size 256 2>/dev/null | sed 's/^/learner: /'
for p in "${PIDS[@]}"; do wait "$p"; done
"$BIN/raed" status
"$BIN/raed" experiment close "$NAME" >/dev/null
echo "experiment $NAME closed: its archive is sealed and joins the lineage for the next run"
