#!/usr/bin/env bash
# The main job on its built-in default. Sets up, builds, then:
#  1. `raed demo`: the storage layer (two experiments archived, reopened,
#     sampled as mixed batches from the archives and an online ring);
#  2. MuJoCo actors and the daemon end to end: `raed start`; a prior
#     experiment on cartpole.swingup with 64x64 pixels, filled by two
#     rae-actor processes (random policy) and sealed; then an experiment
#     that replays it at 1/2 while two more actors publish and one learner
#     process receives mixed batches, then a Python learner (the `raed`
#     package) and a Gymnasium actor in Python; `raed status`; the experiment is
#     closed (its archive sealed) and the daemon stopped; it prints the
#     realised mix;
#  3. a study (`raed run studies/quick.toml`): SAC on cartpole.balance, a
#     prior experiment from scratch, then scratch against RaE replaying the
#     prior's archive at 1/2, each run a daemon experiment with an actor
#     process and a learner process; it ends with the report's table and
#     learning-curve plots.
# It ends by itself.
# The data root is $RAED_ROOT, else $XDG_DATA_HOME/raed, else
# ~/.local/share/raed (the same default as `raed`).
set -euo pipefail
cd "$(dirname "$0")/.."
./scripts/setup.sh
cargo build --quiet --release --locked -p raed -p raed-actors -p raed-learner --bins
cargo build --quiet --release --locked -p raed-client --examples
BIN=${CARGO_TARGET_DIR:-target}/release
ROOT=${RAED_ROOT:-${XDG_DATA_HOME:-$HOME/.local/share}/raed}
export RAED_ROOT=$ROOT

echo "== 1/3: the storage layer (raed demo) =="
"$BIN/raed" demo

echo
echo "== 2/3: MuJoCo actors and the daemon end to end =="
"$BIN/raed" start 2> >(sed 's/^/  [daemon] /' >&2) &
DAEMON=$!
trap 'kill -TERM $DAEMON 2>/dev/null || true; wait $DAEMON 2>/dev/null || true' EXIT
for _ in $(seq 100); do "$BIN/raed" status >/dev/null 2>&1 && break; sleep 0.1; done
TASK=cartpole.swingup
SCHEMA=$("$BIN/rae-actor" --task $TASK --pixels 64x64 --print-schema)
STAMP=$(date +%s)
PRIOR=prior-$STAMP
NAME=rae-$STAMP
echo "task $TASK with 64x64 pixels: $SCHEMA"
"$BIN/raed" experiment create "$PRIOR" --schema "$SCHEMA" \
    --task $TASK --algorithm random >/dev/null
echo "experiment $PRIOR: 2 actor processes (random policy) publish 4 episodes each"
PIDS=()
for k in 0 1; do
    "$BIN/rae-actor" -x "$PRIOR" --task $TASK --pixels 64x64 --seed "$k" --episodes 4 -q | sed 's/^/  actor: /' &
    PIDS+=($!)
done
for p in "${PIDS[@]}"; do wait "$p"; done
"$BIN/raed" experiment close "$PRIOR" >/dev/null
"$BIN/raed" experiment create "$NAME" --schema "$SCHEMA" --offline "lineage:$PRIOR" --ratio 1/2 \
    --ring-capacity 20000 --task $TASK --algorithm none >/dev/null
echo "experiment $NAME replays $PRIOR at 1/2; 2 actors and 1 learner start"
PIDS=()
for k in 2 3; do
    "$BIN/rae-actor" -x "$NAME" --task $TASK --pixels 64x64 --seed "$k" --episodes 3 -q >/dev/null &
    PIDS+=($!)
done
"$BIN/examples/minimal_learner" "$ROOT" "$NAME" --batches 50 --batch-size 256 2>/dev/null | sed 's/^/learner: /'
echo "the same from Python (python/examples/quickstart.py), then a Gymnasium actor in Python:"
.deps/venv/bin/python python/examples/quickstart.py --experiment "$NAME" --batches 50 | sed 's/^/  python: /'
for p in "${PIDS[@]}"; do wait "$p"; done
"$BIN/raed" status
"$BIN/raed" experiment close "$NAME" >/dev/null
echo "experiment $NAME closed: its archive is sealed and joins the lineage for the next run"

echo
echo "== 3/3: a study: a prior experiment, then scratch against RaE replaying it (studies/quick.toml) =="
# SAC on cartpole.balance: a prior run of 10k steps from scratch, then 5k
# steps from scratch and 5k steps of RaE replaying the prior's archive at
# 1/2 (fresh networks). `raed run` uses the daemon of the root (started
# above; stopped here so that it starts its own) and ends with the report.
kill -TERM $DAEMON 2>/dev/null || true; wait $DAEMON 2>/dev/null || true
trap - EXIT
"$BIN/raed" run studies/quick.toml --out "$ROOT/studies/quick-$STAMP"
echo "runs, metrics, checkpoints and plots: $ROOT/studies/quick-$STAMP (raed report DIR redraws them)"
