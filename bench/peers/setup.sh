#!/usr/bin/env bash
# Installs the peer replay systems from PyPI into bench/peers/.venv
# (idempotent: a second run checks the pins and returns). Reverb, which
# needs TensorFlow and an older numpy, goes into its own bench/peers/.venv-reverb
# when it installs here; when it does not, the pip error is kept in
# bench/peers/results/reverb-install.log and the benchmark reports it.
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
py="${PYTHON:-python3}"
mkdir -p "$here/results"

# Versions verified on this project's VM (Python 3.11, x86_64 Linux).
PEERS=(torch==2.15.0 torchrl==0.15.0 tensordict==0.15.7 cpprb==11.0.0 stable-baselines3==2.9.2 gymnasium==1.4.0 numpy==2.4.6 psutil==7.2.2)
REVERB=(dm-reverb==0.14.0 tensorflow==2.15.1 numpy==1.26.4 psutil==7.2.2)

stamp="$here/.venv/.peers-installed"
want="${PEERS[*]}"
if [[ ! -f "$stamp" || "$(cat "$stamp")" != "$want" ]]; then
  [[ -x "$here/.venv/bin/python" ]] || "$py" -m venv "$here/.venv"
  "$here/.venv/bin/pip" install -q --upgrade pip
  "$here/.venv/bin/pip" install "${PEERS[@]}"
  echo "$want" >"$stamp"
fi

rstamp="$here/.venv-reverb/.reverb-installed"
rwant="${REVERB[*]}"
if [[ ! -f "$rstamp" || "$(cat "$rstamp")" != "$rwant" ]] && [[ ! -f "$here/results/reverb-failed" || "$(cat "$here/results/reverb-failed")" != "$rwant" ]]; then
  [[ -x "$here/.venv-reverb/bin/python" ]] || "$py" -m venv "$here/.venv-reverb"
  if "$here/.venv-reverb/bin/pip" install "${REVERB[@]}" >"$here/results/reverb-install.log" 2>&1 \
     && "$here/.venv-reverb/bin/python" -c 'import reverb' >>"$here/results/reverb-install.log" 2>&1; then
    echo "$rwant" >"$rstamp"
  else
    echo "$rwant" >"$here/results/reverb-failed"
    echo "setup: dm-reverb did not install; see $here/results/reverb-install.log" >&2
  fi
fi
echo "setup: peers ready in $here/.venv"
