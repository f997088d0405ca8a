#!/usr/bin/env bash
# The whole test suite on a fresh machine: builds and installs krarup into .venv, then runs the
# Rust lints and tests, ruff, and pytest. Exits non-zero on the first failure.
set -euo pipefail
cd "$(dirname "$0")/.."
python3 -m venv .venv
# shellcheck disable=SC1091
. .venv/bin/activate
python -m pip install -q --upgrade pip
python -m pip install -q ".[test]"
cargo fmt --all --check
cargo clippy --workspace --all-targets -- -D warnings
cargo test -p krarup-core
ruff check python tests benchmarks
ruff format --check python tests benchmarks
python -m pytest -q tests
