#!/usr/bin/env bash
# Actor throughput: environment steps per second of one rae-actor process
# (one environment), for cheetah.run and humanoid.run, with state
# observations and with 64x64 pixels (state + pixels), without a daemon
# (--no-publish: simulation, observations, rendering) and publishing every
# step to a daemon experiment (the real path: shared-memory chunks, the
# daemon's ring and its archive on disk). Medians of REPS runs.
#
#   scripts/bench-actors.sh [REPS]        (default 3)
set -euo pipefail
cd "$(dirname "$0")/.."
reps="${1:-3}"
./scripts/setup.sh >/dev/null
cargo build --release --locked -q -p raed -p raed-actors --bins
target="${CARGO_TARGET_DIR:-target}/release"
root="$(mktemp -d /tmp/raed-bench-actors.XXXXXX)"
"$target/raed" start --root "$root" 2>"$root.log" &
daemon=$!
cleanup() { kill "$daemon" 2>/dev/null || true; wait "$daemon" 2>/dev/null || true; rm -rf "$root" "$root.log"; }
trap cleanup EXIT
until "$target/raed" status --root "$root" >/dev/null 2>&1; do sleep 0.1; done

rate() { # ARGS... : median steps/s of $reps runs
    local xs=()
    for _ in $(seq "$reps"); do
        xs+=("$("$target/rae-actor" --root "$root" -q "$@" | sed -n 's/.*"steps_per_s":\([0-9.]*\).*/\1/p')")
    done
    printf '%s\n' "${xs[@]}" | sort -g | awk '{a[NR]=$1} END {m=a[int((NR+1)/2)]; printf "%.0f (%.0f-%.0f)", m, a[1], a[NR]}'
}

echo "machine: $(nproc) cores, $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | xargs)"
echo "median env steps/s of one actor process over $reps runs (min-max)"
echo
echo "| task | observations | steps per run | no daemon | published to the daemon |"
echo "|---|---|---|---|---|"
n=0
for task in cheetah.run humanoid.run; do
    for obs in state pixels; do
        n=$((n + 1))
        if [ "$obs" = state ]; then args=(); steps=20000; else args=(--pixels 64x64); steps=2000; fi
        alone="$(rate --task "$task" "${args[@]}" --steps "$steps" --no-publish)"
        published="$(rate --task "$task" "${args[@]}" --steps "$steps" -x "bench-$n" --create)"
        label="$obs"; [ "$obs" = pixels ] && label="state + 64x64 pixels"
        echo "| $task | $label | $steps | $alone | $published |"
    done
done
