#!/usr/bin/env bash
# Updates per second of the learners at batch 256 on the state preset
# (cartpole.swingup's shapes: 5 observations, 1 action; 256-256 networks),
# one thread, beside the same SAC update in PyTorch (bench/learner/
# sac_torch.py, PyTorch CPU from PyPI, installed by bench/learner/setup.sh)
# in the same run. Medians of REPS repetitions of UPDATES updates.
#
#   scripts/bench-learner.sh [UPDATES] [REPS]     (defaults 300 3)
# RAED_UPDATES_BIN=PATH uses a prebuilt `updates` example.
# Pixel agents (64x64) are not measured: the pixel encoder is not built.
set -euo pipefail
cd "$(dirname "$0")/.."
updates="${1:-300}"; reps="${2:-3}"
./scripts/setup.sh >/dev/null
./bench/learner/setup.sh >/dev/null
if [ -n "${RAED_UPDATES_BIN:-}" ]; then
    bin="$RAED_UPDATES_BIN" # a prebuilt `updates` example (no build)
else
    cargo build --release --locked -q -p raed-learner --example updates
    bin="${CARGO_TARGET_DIR:-target}/release/examples/updates"
fi
shape=(--obs 5 --act 1 --batch 256 --hidden 256,256 --threads 1 --updates "$updates" --warmup 20 --reps "$reps")
out="$(mktemp)"
bench/learner/.venv/bin/python bench/learner/sac_torch.py "${shape[@]}" | tee -a "$out"
for algo in sac d4pg dmpo crr bc; do
    "$bin" --algo "$algo" "${shape[@]}" | tee -a "$out"
done
bench/learner/.venv/bin/python bench/learner/sac_torch.py "${shape[@]}" | tee -a "$out"
python3 - "$out" <<'PY'
import json, sys
rows = [json.loads(l) for l in open(sys.argv[1])]
torch = [r["median"] for r in rows if r["impl"] == "pytorch"]
ref = sorted(torch)[len(torch) // 2] if len(torch) % 2 else sum(torch) / len(torch)
print(f"\n| agent | implementation | updates/s (median) | / PyTorch SAC |")
print("|---|---|---|---|")
for r in rows:
    name = r.get("algo", "sac")
    impl = "burn " if r["impl"] == "burn" else f"PyTorch {r['torch']} "
    print(f"| {name} | {impl}| {r['median']:.1f} | {r['median'] / ref:.2f} |")
print(f"\nbatch 256, 256-256 networks, 5 observations, 1 action, 1 thread; PyTorch SAC ran before and after the burn agents ({', '.join(f'{t:.1f}' for t in torch)}); the ratio is to their mean.")
PY
rm -f "$out"
