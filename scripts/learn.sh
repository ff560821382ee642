#!/usr/bin/env bash
# One learning run end to end, from scratch (online data only): a daemon on
# a fresh root, an experiment paced at one update per environment step
# (samples per insert = batch size; the daemon's default error buffer lets
# actors run up to ~4k steps ahead, so short runs see fewer updates than
# steps), ACTORS rae-actor processes acting with
# the newest published policy, and rae-learner, until STEPS environment
# steps. Metrics (JSON lines, eval returns) go to OUT/metrics.jsonl.
#
#   scripts/learn.sh [TASK] [ALGO] [SEED] [STEPS] [OUT] [ACTORS]
#   (defaults: cartpole.swingup sac 0 100000 runs/TASK-ALGO-SEED 1)
# RAED_BIN_DIR=DIR uses the binaries in DIR instead of building them;
# CONFIG=FILE gives the agent its TOML settings (default: the agent's own).
# SAC's actors sample its stochastic policy; D4PG's and DMPO's act with
# the deterministic policy plus Gaussian noise (NOISE; default 0.3 for
# D4PG, Acme's, 0.2 for the others).
set -euo pipefail
cd "$(dirname "$0")/.."
task="${1:-cartpole.swingup}"; algo="${2:-sac}"; seed="${3:-0}"; steps="${4:-100000}"
out="${5:-runs/$task-$algo-$seed}"; actors="${6:-1}"
batch=256
case "$algo" in sac) noise="${NOISE:-0}" ;; d4pg) noise="${NOISE:-0.3}" ;; *) noise="${NOISE:-0.2}" ;; esac
./scripts/setup.sh >/dev/null
if [ -n "${RAED_BIN_DIR:-}" ]; then
    bin="$RAED_BIN_DIR" # prebuilt raed, rae-actor and rae-learner (no build)
else
    cargo build --release --locked -q -p raed -p raed-actors -p raed-learner --bins
    bin="${CARGO_TARGET_DIR:-target}/release"
fi
mkdir -p "$out"
root="$(mktemp -d /tmp/raed-learn.XXXXXX)"
"$bin/raed" start --root "$root" --sync false 2>"$out/daemon.log" &
daemon=$!
cleanup() { kill "$daemon" 2>/dev/null || true; wait "$daemon" 2>/dev/null || true; rm -rf "$root"; }
trap cleanup EXIT
until "$bin/raed" status --root "$root" >/dev/null 2>&1; do sleep 0.1; done
schema="$("$bin/rae-actor" --task "$task" --print-schema)"
"$bin/raed" experiment create run --root "$root" --schema "$schema" --task "$task" --algorithm "$algo" \
    --seed "$seed" --ring-capacity "$((steps + 10000))" --min-size 1000 --samples-per-insert "$batch" >/dev/null
pids=()
per_actor=$(( (steps + actors - 1) / actors + 1000 ))
for k in $(seq 1 "$actors"); do
    "$bin/rae-actor" --root "$root" -x run --task "$task" --seed "$((seed * 100 + k))" --policy params \
        --noise "$noise" --steps "$per_actor" -q > "$out/actor-$k.log" 2>&1 &
    pids+=($!)
done
"$bin/rae-learner" --root "$root" -x run --task "$task" --algo "$algo" --seed "$seed" --batch-size "$batch" \
    --max-env-steps "$steps" --eval-every-steps 5000 --eval-episodes 5 --metrics "$out/metrics.jsonl" \
    --checkpoint-dir "$out/checkpoint" --progress-secs 30 ${CONFIG:+--config "$CONFIG"} > "$out/summary.json"
for p in "${pids[@]}"; do kill -TERM "$p" 2>/dev/null || true; wait "$p" 2>/dev/null || true; done
cat "$out/summary.json"
