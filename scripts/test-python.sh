#!/usr/bin/env bash
# The Python package's tests: installs crates/dart-vln-py with pip into a fresh venv (maturin and
# numpy from PyPI, the extension built by cargo into this checkout's target/), then runs pytest.
# The tests compare against the command line: they use target/release/dart-vln (built by
# `cargo test --workspace --release` or `cargo build --release -p dart-vln`; $DART_VLN_BIN
# overrides it).
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=${VENV:-target/py-venv}
rm -rf "$VENV"
python3 -m venv "$VENV"
"$VENV/bin/pip" install -q --disable-pip-version-check "./crates/dart-vln-py[test]"
[[ -x ${DART_VLN_BIN:-target/release/dart-vln} ]] || cargo build --release -p dart-vln
"$VENV/bin/python" -m pytest -q crates/dart-vln-py/tests
