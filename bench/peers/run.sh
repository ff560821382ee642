#!/usr/bin/env bash
# The peer benchmark: raed, TorchRL, cpprb, Stable-Baselines3 and Reverb on
# the same workloads, shapes and machine, in one run; writes docs/BENCHMARKS.md.
#
#   bench/peers/run.sh            # the full run (about 25 minutes on a 2-core VM)
#   bench/peers/run.sh --quick    # small sizes, one repetition: for development
#   bench/peers/run.sh --per      # prioritized replay: raed beside cpprb's and
#                                 # TorchRL's prioritized buffers, full sizes,
#                                 # REPS repetitions (3); writes docs/BENCHMARKS-PER.md
#   bench/peers/run.sh --python   # sampling by the Python client beside the Rust
#                                 # client, cpprb and TorchRL: full sizes, one
#                                 # repetition (REPS=N for more), ROUNDS (3) rounds
#                                 # of Python and Rust learners per repetition,
#                                 # 1000 vision batches each, no open/ipc/SB3/
#                                 # Reverb; writes docs/BENCHMARKS-PYTHON.md
#
# The "raed (Python client)" row needs the package (scripts/setup.sh):
# RAED_PYTHON defaults to .deps/venv/bin/python.
#
# Not part of the main build, the tests or CI.
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
repo="$(cd "$here/../.." && pwd)"
cd "$repo"
env_reps="${REPS:-}"
quick=0
python_only=0
[[ "${1:-}" == "--quick" ]] && quick=1
[[ "${1:-}" == "--python" ]] && python_only=1
per_only=0
[[ "${1:-}" == "--per" ]] && per_only=1
if [[ -z "${RAED_PYTHON:-}" && -x "$repo/.deps/venv/bin/python" ]]; then
  export RAED_PYTHON="$repo/.deps/venv/bin/python"
fi
PEER_SYSTEMS="cpprb sb3 torchrl"
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$repo/target}"
scratch="${PEERS_SCRATCH:-/var/tmp/raed-peers-$$}"   # on disk, not tmpfs
mkdir -p "$scratch" "$here/results"
trap 'rm -rf "$scratch"' EXIT

if [[ $quick == 1 ]]; then
  REPS=1 STATE=100000 VISION=8000 SB=300 VB=30 OPEN=1000000 RV_STATE=20000 RV_VISION=2000 RV_SB=100 RV_VB=10 CAP=60
else
  REPS=${REPS:-3} STATE=1000000 VISION=100000 SB=2000 VB=200 OPEN=10000000 RV_STATE=100000 RV_VISION=10000 RV_SB=300 RV_VB=50 CAP=180
fi

if [[ $python_only == 1 ]]; then
  REPS=${env_reps:-1}
  PEER_SYSTEMS="cpprb torchrl"
  # Enough batches and rounds that the Python layer's per-batch cost
  # (µs) stands out of the run-to-run noise of a vision batch (~2 ms).
  VB=${PY_VISION_BATCHES:-1000}
  [[ -n "${RAED_PYTHON:-}" ]] || { echo "run.sh --python: no RAED_PYTHON (run scripts/setup.sh)" >&2; exit 2; }
fi
cargo build --release --locked -p raed
"$here/setup.sh"
raed="$CARGO_TARGET_DIR/release/raed"
# `raed bench --ipc` runs cpprb's and TorchRL's prioritized buffers with it.
export RAED_PEERS_PYTHON="$here/.venv/bin/python"
if [[ $per_only == 1 ]]; then
  out="$here/results/per-$(date +%Y%m%d-%H%M%S).jsonl"
  "$raed" bench --ipc --json --ipc-workloads per --workers "${IPC_WORKERS:-1,2}" --repeats "${REPS:-3}" --ipc-vision-steps 100000 --ipc-state-steps 1000000 --dir "$scratch" >"$out"
  python3 "$here/report.py" "$out" --per >"$repo/docs/BENCHMARKS-PER.md"
  echo "run.sh: wrote docs/BENCHMARKS-PER.md (raw results: $out)" >&2
  exit 0
fi
out="$here/results/run-$(date +%Y%m%d-%H%M%S).jsonl"
: >"$out"
log() { echo "run.sh: $*" >&2; }
quiet() { grep -v -E '^\S*20[0-9][0-9]-.*(I|W|E) (tensorflow|external)|TensorRT|rebuild TensorFlow|cpu_feature_guard|\[torchrl\]\[INFO\]|replay server' >&2 || true; }

# Each repetition measures raed and every peer once, one after the other
# (alternately, so that a drift in the machine's load hits all of them),
# on each workload in turn. raed's daemon runs with $WORKERS sampler workers.
WORKERS="${WORKERS:-2}"
py="$here/.venv/bin/python"
reverb=0
[[ -f "$here/.venv-reverb/.reverb-installed" ]] && reverb=1
for ((rep = 0; rep < REPS; rep++)); do
  for shape in state vision; do
    n=$STATE b=$SB
    [[ $shape == vision ]] && n=$VISION b=$VB
    log "repetition $rep: raed $shape ($WORKERS sampler workers)"
    "$raed" bench --peers --json --repeats 1 --peer-first-rep "$rep" --peer-workloads "$shape" --peer-workers "$WORKERS" --dir "$scratch" \
      --peer-state-steps "$STATE" --peer-vision-steps "$VISION" \
      --peer-state-batches "$SB" --peer-vision-batches "$VB" --peer-python-rounds "${ROUNDS:-$([[ $python_only == 1 ]] && echo 3 || echo 1)}" >>"$out"
    for sys in $PEER_SYSTEMS; do
      log "repetition $rep: $sys $shape"
      "$py" "$here/peers.py" "$sys" "$shape" --steps "$n" --batches "$b" --repeats 1 --first-rep "$rep" --dir "$scratch" 2> >(quiet) >>"$out"
    done
    if [[ $reverb == 1 && $python_only == 0 ]]; then
      n=$RV_STATE b=$RV_SB
      [[ $shape == vision ]] && n=$RV_VISION b=$RV_VB
      log "repetition $rep: reverb $shape"
      "$here/.venv-reverb/bin/python" "$here/peers.py" reverb "$shape" --steps "$n" --batches "$b" --repeats 1 --first-rep "$rep" --dir "$scratch" 2> >(quiet) >>"$out"
    fi
  done
  [[ $python_only == 1 ]] && continue
  log "repetition $rep: open"
  "$raed" bench --peers --json --repeats 1 --peer-first-rep "$rep" --peer-workloads open --dir "$scratch" --peer-open-steps "$OPEN" >>"$out"
  for sys in cpprb sb3 torchrl; do
    "$py" "$here/peers.py" "$sys" open --steps "$OPEN" --repeats 1 --first-rep "$rep" --cap "$CAP" --dir "$scratch" 2> >(quiet) >>"$out"
  done
done

if [[ $python_only == 1 ]]; then
  python3 "$here/report.py" "$out" --command "bench/peers/run.sh --python" --quick 0 >"$repo/docs/BENCHMARKS-PYTHON.md"
  log "wrote docs/BENCHMARKS-PYTHON.md (raw results: $out)"
  exit 0
fi

# The daemon's own figures, by sampler workers (1 and 2 here; more where the
# machine has the cores: IPC_WORKERS=1,2,4,8).
ipc="${out%.jsonl}-ipc.jsonl"
log "raed bench --ipc (sampler workers ${IPC_WORKERS:-1,2})"
if [[ $quick == 1 ]]; then
  "$raed" bench --ipc --json --workers "${IPC_WORKERS:-1,2}" --repeats 1 --ipc-vision-steps "$VISION" --ipc-state-steps "$STATE" --sizes 100000,1000000 --dir "$scratch" >"$ipc"
else
  "$raed" bench --ipc --json --workers "${IPC_WORKERS:-1,2}" --repeats "$REPS" --ipc-vision-steps "$VISION" --ipc-state-steps "$STATE" --dir "$scratch" >"$ipc"
fi

cmd="bench/peers/run.sh${1:+ $1}"
python3 "$here/report.py" "$out" --ipc "$ipc" --command "$cmd" --quick "$quick" >"$repo/docs/BENCHMARKS.md"
log "wrote docs/BENCHMARKS.md (raw results: $out)"
