#!/usr/bin/env bash
# The main job on its built-in default. Sets up, builds, then:
#  1. `raed demo`: the storage layer (two experiments archived, reopened,
#     sampled as mixed batches from the archives and an online ring);
#  2. MuJoCo actors and the daemon end to end: `raed start`; a prior
#     experiment on cartpole.swingup with 64x64 pixels, filled by two
#     rae-actor processes (random policy) and sealed; then an experiment
#     that replays it at 1/2 while two more actors publish and one learner
#     process receives mixed batches; `raed status`; the experiment is
#     closed (its archive sealed) and the daemon stopped; it prints the
#     realised mix;
#  3. learning: scripts/learn.sh runs SAC from scratch on cartpole.balance
#     for 10k steps (a daemon of its own, an actor with the published
#     policy, rae-learner) and prints its evaluation returns.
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
for p in "${PIDS[@]}"; do wait "$p"; done
"$BIN/raed" status
"$BIN/raed" experiment close "$NAME" >/dev/null
echo "experiment $NAME closed: its archive is sealed and joins the lineage for the next run"

echo
echo "== 3/3: learning: SAC from scratch on cartpole.balance, 10k steps =="
# A daemon of its own, an actor acting with the published policy, the
# learner paced at one update per step; evaluation returns as it goes.
kill -TERM $DAEMON 2>/dev/null || true; wait $DAEMON 2>/dev/null || true
trap - EXIT
./scripts/learn.sh cartpole.balance sac 0 10000 "$ROOT/runs/cartpole.balance-sac-0" 1 \
    | sed 's/^/  /'
python3 - "$ROOT/runs/cartpole.balance-sac-0/metrics.jsonl" <<'PY'
import json, sys
evals = [json.loads(l) for l in open(sys.argv[1]) if '"eval_return":' in l and '"eval_return":null' not in l]
print("  evaluation return (mean of 5 episodes) by environment steps:",
      ", ".join(f"{e['env_steps']}: {e['eval_return']:.0f}" for e in evals))
print("  metrics:", sys.argv[1])
PY
