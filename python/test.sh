#!/usr/bin/env bash
# The Python package's tests: installs it (maturin, from this checkout) into a venv with its
# test dependencies from PyPI (gymnasium, pytest, tensorboard, ogbench), then runs pytest
# against the workspace's release `qphil` binary (built here if missing).
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
root="$(cd "$here/.." && pwd)"
venv="${QPHIL_PY_VENV:-$HOME/.cache/qphil-py-venv}"
pip_quiet=(--quiet --disable-pip-version-check)
if ! "$venv/bin/python" -c "import maturin, gymnasium, pytest, tensorboard, ogbench" >/dev/null 2>&1; then
  python3 -m venv "$venv"
  "$venv/bin/pip" install "${pip_quiet[@]}" "maturin>=1.9.4,<2" "gymnasium>=1.0" numpy pytest tensorboard ogbench
fi
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$root/target}"
export PYO3_PYTHON="$venv/bin/python"
export PATH="$venv/bin:$PATH"
# The venv's maturin builds the extension into the shared target folder.
"$venv/bin/pip" install "${pip_quiet[@]}" --no-build-isolation --force-reinstall --no-deps "$here"
export QPHIL_BIN="${QPHIL_BIN:-$CARGO_TARGET_DIR/release/qphil}"
[ -x "$QPHIL_BIN" ] || cargo build --release --bin qphil --manifest-path "$root/Cargo.toml"
# From outside the source folder, so `import qphil` is the installed package.
cd "$(mktemp -d)"
"$venv/bin/python" -m pytest -q -p no:cacheprovider "$here/tests" "$@"
