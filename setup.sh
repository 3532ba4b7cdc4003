#!/usr/bin/env bash
# Set up a development environment for lightslice-mi (idempotent: safe to re-run).
#
#   ./setup.sh                  create .venv, make sure a libLLVM >= 17 exists, pip install -e ".[test]"
#   ./setup.sh --print-libllvm  print the libLLVM Dr.Jit should load (used by .ci/run), nothing else
#
# Environment: PYTHON (interpreter for the venv, default python3), VENV (default .venv),
# FORCE=1 (reinstall the package even if pyproject.toml is unchanged), VERBOSE=1 (pip output).
set -euo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
cd "$ROOT"
PYTHON="${PYTHON:-python3}"
VENV="${VENV:-.venv}"
LLVM_PKG="libllvm19"

say() { printf 'setup.sh: %s\n' "$*"; }
die() { printf 'setup.sh: error: %s\n' "$*" >&2; exit 1; }

# Run lightslice_mi/backend/llvm.py's selection without importing the package (its __init__ imports drjit).
# $1 = "system" to ignore DRJIT_LIBLLVM_PATH (is any good libLLVM installed?), "env" to honour it.
select_llvm() {
    local mode="$1" py="$PYTHON"
    [[ -x "$VENV/bin/python" ]] && py="$VENV/bin/python"
    "$py" - "$ROOT" "$mode" <<'PY'
import os, sys, types
root, mode = sys.argv[1], sys.argv[2]
pkg = types.ModuleType("lightslice_mi")
pkg.__path__ = [os.path.join(root, "lightslice_mi")]
sys.modules["lightslice_mi"] = pkg
from lightslice_mi.backend.llvm import LightsliceLLVMError, select_libllvm
env = dict(os.environ)
if mode == "system":
    env.pop("DRJIT_LIBLLVM_PATH", None)
try:
    print(select_libllvm(environ=env))
except LightsliceLLVMError as exc:
    print(exc, file=sys.stderr)
    sys.exit(1)
PY
}

if [[ "${1:-}" == "--print-libllvm" ]]; then
    select_llvm env
    exit
fi

# apt-get install as root: directly, through sudo, or print the exact command and fail.
apt_install() {
    local cmd="apt-get update && apt-get install -y $*"
    command -v apt-get >/dev/null 2>&1 ||
        die "no apt-get on this system: install $* (or another libLLVM >= 17) with your package manager, then re-run ./setup.sh"
    local sudo=()
    if [[ "$(id -u)" != 0 ]]; then
        command -v sudo >/dev/null 2>&1 || die "not root and no sudo: run as root:  $cmd  then re-run ./setup.sh"
        sudo=(sudo)
    fi
    say "installing $*:  ${sudo[*]:+${sudo[*]} }$cmd"
    "${sudo[@]}" apt-get update -qq
    "${sudo[@]}" env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "$@" >/dev/null
}

# 1. Python >= 3.10
command -v "$PYTHON" >/dev/null 2>&1 || die "$PYTHON not found (set PYTHON=/path/to/python3.10+)"
"$PYTHON" -c 'import sys; sys.exit(sys.version_info < (3, 10))' ||
    die "$("$PYTHON" --version 2>&1) is too old: lightslice-mi needs Python >= 3.10 (set PYTHON=...)"

# 2. libLLVM >= 17 for Dr.Jit's LLVM backend (Debian 12 ships 14/15, which abort on the first kernel)
if ! select_llvm system >/dev/null 2>&1; then
    say "no libLLVM >= 17 found: $(select_llvm system 2>&1 || true)"
    apt_install "$LLVM_PKG"
    select_llvm system >/dev/null || die "libLLVM still not found after installing $LLVM_PKG"
fi

# 3. virtual environment
if [[ ! -x "$VENV/bin/python" ]]; then
    say "creating $VENV"
    if ! "$PYTHON" -m venv "$VENV" 2>/dev/null; then
        rm -rf "$VENV"
        # Debian/Ubuntu split ensurepip into python3-venv
        apt_install "python3-venv"
        "$PYTHON" -m venv "$VENV" || die "could not create $VENV with $PYTHON -m venv"
    fi
fi

# 4. the package, editable, with test tools; skipped when pyproject.toml is unchanged since last time
STAMP="$VENV/.lightslice-installed"
HASH="$(sha256sum pyproject.toml | cut -d' ' -f1)"
if [[ "${FORCE:-0}" == 1 || ! -f "$STAMP" || "$(cat "$STAMP")" != "$HASH" ]] ||
    ! "$VENV/bin/python" -c 'import importlib.metadata as m; m.version("lightslice-mi")' >/dev/null 2>&1; then
    say "installing lightslice-mi (editable) and test tools into $VENV"
    PIP_Q=(-q)
    [[ "${VERBOSE:-0}" == 1 ]] && PIP_Q=()
    "$VENV/bin/python" -m pip install "${PIP_Q[@]}" -e ".[test]"
    echo "$HASH" >"$STAMP"
else
    say "$VENV is up to date (FORCE=1 to reinstall)"
fi

if LIB="$(select_llvm env 2>&1)"; then
    say "Dr.Jit will use $LIB"
else
    say "warning: $LIB"
fi
say "done. Activate with:  source $VENV/bin/activate   (or run $VENV/bin/lightslice directly)"
