#!/usr/bin/env bash
# Installs PyTorch (CPU use; the PyPI wheel) into bench/learner/.venv for
# the learner speed comparison (idempotent: a second run checks the pin).
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
py="${PYTHON:-python3}"
PINS=(torch==2.15.0 numpy==2.4.6)
stamp="$here/.venv/.installed"
if [[ ! -f "$stamp" || "$(cat "$stamp")" != "${PINS[*]}" ]]; then
  [[ -x "$here/.venv/bin/python" ]] || "$py" -m venv "$here/.venv"
  "$here/.venv/bin/pip" install -q --disable-pip-version-check "${PINS[@]}"
  echo "${PINS[*]}" >"$stamp"
fi
echo "setup: PyTorch ready in $here/.venv"
