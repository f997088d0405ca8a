#!/usr/bin/env bash
# The whole test suite on a fresh machine: builds and installs krarup into .venv, then runs the
# Rust lints and tests, ruff, and pytest. Exits non-zero on the first failure.
set -euo pipefail
cd "$(dirname "$0")/.."
step() { printf '\n==> %s (%s)\n' "$1" "$(date +%H:%M:%S)"; }

step "virtual environment .venv"
python3 -m venv .venv
# shellcheck disable=SC1091
. .venv/bin/activate
python -m pip install -q --upgrade pip
step "building and installing krarup with its test extras (a first build compiles the Rust core: minutes)"
# -v lets cargo's progress through; the filter shows its lines and pip's verdict, the whole
# log stays in .venv/install.log
set +e
python -m pip install -v ".[test]" 2>&1 | tee .venv/install.log |
    grep --line-buffered -E '^ *(Compiling|Finished|Built wheel|Successfully)|error|warning: '
install=${PIPESTATUS[0]}
set -e
if [ "$install" -ne 0 ]; then
    tail -n 40 .venv/install.log
    echo "pip install failed (exit $install); the whole log is .venv/install.log" >&2
    exit "$install"
fi
step "cargo fmt --check"
cargo fmt --all --check
step "cargo clippy -D warnings"
cargo clippy --workspace --all-targets -- -D warnings
step "cargo test (the core's unit and integration tests, the readers' fuzz harness)"
cargo test -p krarup-core
step "ruff"
ruff check python tests benchmarks
ruff format --check python tests benchmarks
step "pytest"
python -m pytest -q tests
step "all passed"
