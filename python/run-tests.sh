#!/usr/bin/env bash
# Builds the Python package from this checkout into its own virtual environment and runs
# its tests against the `stereoflow` binary of the same cargo build (run `cargo test` or
# `cargo build` first). The wheel is built with cargo's dev profile, as `cargo test` builds
# the binary: the dependencies are reused and the model's outputs are the binary's, bit for
# bit. Needs python3 with venv and pip, and PyPI for maturin, numpy and pytest.
set -euo pipefail
cd "$(dirname "$0")"
TARGET=$(cd .. && cargo metadata --format-version 1 --no-deps | python3 -c 'import json,sys; print(json.load(sys.stdin)["target_directory"])')
VENV=${VENV:-$TARGET/py-venv}
[ -x "$VENV/bin/python" ] || python3 -m venv "$VENV"
"$VENV/bin/pip" install -q --disable-pip-version-check "maturin>=1.5,<2" numpy pytest
rm -rf "$VENV/dist"
"$VENV/bin/maturin" build --quiet --locked --profile dev --compatibility linux --out "$VENV/dist"
"$VENV/bin/pip" install -q --disable-pip-version-check --force-reinstall --no-deps "$VENV"/dist/stereoflow-*.whl
(cd .. && cargo build --quiet --locked --bin stereoflow)
STEREOFLOW=$TARGET/debug/stereoflow "$VENV/bin/pytest" -q tests
