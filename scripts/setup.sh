#!/usr/bin/env bash
# Idempotent set-up of everything raed needs to build, run and test on a
# fresh machine; quick when already done.
#
#   scripts/setup.sh          build and run: MuJoCo 3.17.0 (the library from the
#                             PyPI wheel), the Control Suite models (the PyPI
#                             package dm-control 1.0.50, files only), the EGL
#                             software renderer's Debian packages, a font
#                             for plots (fonts-dejavu-core), numpy
#   scripts/setup.sh --test   also Python dm_control 1.0.50 on mujoco 3.17.0,
#                             the reference the task tests compare against,
#                             and PyTorch 2.15.0 with TorchRL 0.15.0 in the
#                             venv (the Python tests of the policy exporter,
#                             the torch helpers and the TorchRL path), and
#                             rliable 1.2.0 in .deps/stats (the reference of
#                             raed report's statistics), and TensorFlow
#                             Datasets in .deps/rlds (RLDS import/export),
#                             and iproute2 (the tests across network
#                             namespaces) where `ip` is missing
#   scripts/setup.sh --rlds   TensorFlow Datasets for RLDS without the rest
#   scripts/setup.sh --torch  those without the test reference
#
# Both also build the Python package `raed` (python/, PyO3 + maturin) into
# the project's virtual environment .deps/venv with numpy, pytest,
# Gymnasium, dm_env, and h5py and Minari (with JAX, which Minari's
# DataCollector needs) for `raed import` / `raed export`:
# `.deps/venv/bin/python -c "import raed"`.
#
# Everything lands in .deps/ (git-ignored). With RAED_DEPS=DIR set, .deps is
# a link to DIR, so that several clones (and CI) share one installation.
set -euo pipefail
cd "$(dirname "$0")/.."

MUJOCO_VERSION=3.17.0
DM_CONTROL_VERSION=1.0.50
want_test=0
want_torch=0
want_rlds=0
for a in "$@"; do
    case "$a" in
        --test) want_test=1; want_torch=1; want_rlds=1 ;;
        --rlds) want_rlds=1 ;;
        --torch) want_torch=1 ;;
        *) echo "setup: unknown argument $a" >&2; exit 2 ;;
    esac
done

if ! command -v cargo >/dev/null 2>&1; then
    echo "setup: cargo not found; install Rust (rustup) first" >&2
    exit 2
fi
if ! command -v python3 >/dev/null 2>&1; then
    echo "setup: python3 not found: it is needed to fetch MuJoCo and the Control Suite from PyPI" >&2
    exit 2
fi

if [ -n "${RAED_DEPS:-}" ] && [ ! -e .deps ]; then
    mkdir -p "$RAED_DEPS"
    ln -s "$RAED_DEPS" .deps
fi
mkdir -p .deps
deps="$(cd .deps && pwd -P)"

pip_target() { # DIR SPEC... : pip install into DIR, atomically (a half install is never used)
    local dir="$1"; shift
    rm -rf "$dir.partial"
    python3 -m pip install --quiet --disable-pip-version-check --no-warn-script-location --root-user-action=ignore \
        --target "$dir.partial" "$@" \
        || { rm -rf "$dir.partial"; echo "setup: pip install $* failed" >&2; exit 2; }
    rm -rf "$dir"
    mv "$dir.partial" "$dir"
}

pip_stamped() { # NAME "PINS" NOTE: PINS into .deps/NAME/py unless .deps/NAME/VERSION says they are there
    local name="$1" pins="$2"
    [ "$(cat "$deps/$name/VERSION" 2>/dev/null)" = "$pins" ] && return 0
    echo "setup: $pins into .deps/$name ($3)"
    mkdir -p "$deps/$name"
    # shellcheck disable=SC2086
    pip_target "$deps/$name/py" $pins
    echo "$pins" > "$deps/$name/VERSION"
}

# MuJoCo: the shared library of the PyPI wheel (it depends only on glibc).
if [ ! -e "$deps/mujoco/lib/libmujoco.so" ] || [ "$(cat "$deps/mujoco/VERSION" 2>/dev/null)" != "$MUJOCO_VERSION" ]; then
    echo "setup: MuJoCo $MUJOCO_VERSION from the PyPI wheel into .deps/mujoco"
    pip_target "$deps/mujoco/py" --no-deps "mujoco==$MUJOCO_VERSION"
    mkdir -p "$deps/mujoco/lib"
    ln -sf "../py/mujoco/libmujoco.so.$MUJOCO_VERSION" "$deps/mujoco/lib/libmujoco.so.$MUJOCO_VERSION"
    ln -sf "libmujoco.so.$MUJOCO_VERSION" "$deps/mujoco/lib/libmujoco.so"
    echo "$MUJOCO_VERSION" > "$deps/mujoco/VERSION"
fi

# The Control Suite's model files, read from the installed package.
if [ ! -e "$deps/models/py/dm_control/suite/cartpole.xml" ] || [ "$(cat "$deps/models/VERSION" 2>/dev/null)" != "$DM_CONTROL_VERSION" ]; then
    echo "setup: Control Suite models (dm-control $DM_CONTROL_VERSION, files only) into .deps/models"
    pip_target "$deps/models/py" --no-deps "dm-control==$DM_CONTROL_VERSION"
    echo "$DM_CONTROL_VERSION" > "$deps/models/VERSION"
fi

# Headless rendering on the CPU: Mesa's EGL (llvmpipe).
if ! ldconfig -p 2>/dev/null | grep -q 'libEGL_mesa.so.0'; then
    echo "setup: installing Mesa EGL (libegl1 libegl-mesa0 libgl1-mesa-dri) for headless rendering"
    sudo_cmd=""
    [ "$(id -u)" -ne 0 ] && sudo_cmd="sudo"
    if ! { $sudo_cmd apt-get update -qq && $sudo_cmd apt-get install -y -qq libegl1 libegl-mesa0 libgl1-mesa-dri >/dev/null; }; then
        echo "setup: could not install Mesa EGL: pixel observations will fail to render" >&2
    fi
fi

# A TrueType font for the text of `raed report`'s plots.
if [ ! -f /usr/share/fonts/truetype/dejavu/DejaVuSans.ttf ] && [ -z "${RAED_FONT:-}" ]; then
    echo "setup: installing fonts-dejavu-core (the plots' text)"
    sudo_cmd=""
    [ "$(id -u)" -ne 0 ] && sudo_cmd="sudo"
    if ! { $sudo_cmd apt-get update -qq && $sudo_cmd apt-get install -y -qq fonts-dejavu-core >/dev/null; }; then
        echo "setup: could not install fonts-dejavu-core: raed report cannot draw plots (set RAED_FONT to a .ttf)" >&2
    fi
fi

if ! python3 -c 'import numpy' >/dev/null 2>&1; then
    echo "setup: installing numpy (for the archive format test)"
    python3 -m pip install --quiet --disable-pip-version-check 'numpy>=1.24' \
        || { echo "setup: could not install numpy" >&2; exit 2; }
fi

# The learner's device tests (scripts/test.sh): burn's wgpu backend on
# Mesa's software Vulkan driver (lavapipe) where there is no GPU.
if [ "$want_test" = 1 ] && ! ls /usr/share/vulkan/icd.d/lvp_icd.*.json >/dev/null 2>&1; then
    echo "setup: installing Mesa's software Vulkan driver (mesa-vulkan-drivers libvulkan1) for the learner's device tests"
    sudo_cmd=""
    [ "$(id -u)" -ne 0 ] && sudo_cmd="sudo"
    if ! { $sudo_cmd apt-get update -qq && $sudo_cmd apt-get install -y -qq mesa-vulkan-drivers libvulkan1 >/dev/null; }; then
        echo "setup: could not install lavapipe: the learner's device tests will say SKIPPED" >&2
    fi
fi

# The remote tests across network namespaces (`ip netns`, veth pairs).
if [ "$want_test" = 1 ] && ! command -v ip >/dev/null 2>&1; then
    echo "setup: installing iproute2 for the remote tests across network namespaces"
    sudo_cmd=""
    [ "$(id -u)" -ne 0 ] && sudo_cmd="sudo"
    if ! { $sudo_cmd apt-get update -qq && $sudo_cmd apt-get install -y -qq iproute2 >/dev/null; }; then
        echo "setup: could not install iproute2: the tests across network namespaces will fail as root" >&2
    fi
fi

# The live page's test (python/tests/test_observe.py) loads it in a real
# browser: headless Chromium from Debian.
if [ "$want_test" = 1 ] && ! command -v chromium >/dev/null 2>&1; then
    echo "setup: installing chromium (headless) for the live page's test"
    sudo_cmd=""
    [ "$(id -u)" -ne 0 ] && sudo_cmd="sudo"
    if ! { $sudo_cmd apt-get update -qq && $sudo_cmd apt-get install -y -qq chromium >/dev/null; }; then
        echo "setup: could not install chromium: the live page's test will fail" >&2
    fi
fi

# The reference for the task tests: Python dm_control on the same MuJoCo.
if [ "$want_test" = 1 ]; then
    if [ ! -e "$deps/ref/py/dm_control/suite/__init__.py" ] || [ "$(cat "$deps/ref/VERSION" 2>/dev/null)" != "$DM_CONTROL_VERSION+$MUJOCO_VERSION" ]; then
        echo "setup: Python dm_control $DM_CONTROL_VERSION on mujoco $MUJOCO_VERSION into .deps/ref (a few minutes, once)"
        pip_target "$deps/ref/py" "dm-control==$DM_CONTROL_VERSION" "mujoco==$MUJOCO_VERSION"
        echo "$DM_CONTROL_VERSION+$MUJOCO_VERSION" > "$deps/ref/VERSION"
    fi
fi

# RLDS for `raed import rlds` / `raed export rlds` (python/raed/datasets.py):
# TensorFlow Datasets on TensorFlow (CPU), 1.8 GB, in a directory of their
# own that the package appends to its path only for RLDS.
RLDS_PINS="tensorflow-cpu==2.22.0 tensorflow-datasets==4.9.10"
[ "$want_rlds" = 1 ] && pip_stamped rlds "$RLDS_PINS" "about 1.8 GB, once"

# The reference for `raed report`'s statistics (study/src/stats_tests.rs):
# rliable, the library of Agarwal et al. (NeurIPS 2021), on arch 7.2.0 and
# pandas 2.3.3 (arch 7.2.0 does not import under pandas 3).
RLIABLE_PINS="rliable==1.2.0 arch==7.2.0 pandas==2.3.3"
[ "$want_test" = 1 ] && pip_stamped stats "$RLIABLE_PINS" "once"

# The project's virtual environment: the Python package `raed` and what its
# tests and examples import. Pins are checked (a stamp per set), so a second
# run only rebuilds the package (incremental, seconds).
VENV="$deps/venv"
PY_PINS=(numpy==2.4.6 maturin==1.16.0 pytest==9.2.0 gymnasium==1.4.0 dm-env==2.0 h5py==3.16.0 pillow==12.1.0 "minari[create]==0.5.4" jax==0.10.2 jaxlib==0.10.2 tensorboard==2.22.0 prometheus-client==0.27.0)
TORCH_PINS=(torch==2.15.0 torchrl==0.15.0 tensordict==0.15.7)
if [ ! -x "$VENV/bin/python" ]; then
    echo "setup: Python virtual environment in .deps/venv"
    rm -rf "$VENV"
    python3 -m venv "$VENV" || { echo "setup: python3 -m venv failed (Debian: apt-get install python3-venv)" >&2; exit 2; }
fi
venv_pip() { "$VENV/bin/python" -m pip install --quiet --disable-pip-version-check "$@"; }
if [ "$(cat "$VENV/.pins" 2>/dev/null)" != "${PY_PINS[*]}" ]; then
    echo "setup: ${PY_PINS[*]} into .deps/venv"
    venv_pip "${PY_PINS[@]}" || { echo "setup: pip install ${PY_PINS[*]} failed" >&2; exit 2; }
    echo "${PY_PINS[*]}" > "$VENV/.pins"
fi
if [ "$want_torch" = 1 ] && [ "$(cat "$VENV/.torch" 2>/dev/null)" != "${TORCH_PINS[*]}" ]; then
    echo "setup: ${TORCH_PINS[*]} into .deps/venv (the PyPI wheel, about 5 GB with its CUDA libraries; once)"
    if venv_pip "${TORCH_PINS[@]}"; then
        echo "${TORCH_PINS[*]}" > "$VENV/.torch"
    else
        echo "setup: could not install ${TORCH_PINS[*]}: the Python tests that need PyTorch will say SKIPPED" >&2
    fi
fi
# The package itself, built from python/ against the client crate (release,
# in the shared build directory) and installed editable into the venv.
echo "setup: building the Python package raed (python/) into .deps/venv"
( cd python && VIRTUAL_ENV="$VENV" PATH="$VENV/bin:$PATH" "$VENV/bin/python" -m maturin develop --release --quiet ) \
    || { echo "setup: building the Python package failed" >&2; exit 2; }
