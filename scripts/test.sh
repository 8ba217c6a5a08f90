#!/usr/bin/env bash
# Everything CI checks: set-up (idempotent), formatting, lints, the whole test suite.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
cargo fmt --all -- --check
cargo clippy --all-targets -- -D warnings
# The library builds without the command line (clap, indicatif, signal-hook).
cargo clippy --lib --no-default-features -- -D warnings
cargo nextest run --no-fail-fast
