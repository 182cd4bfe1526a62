#!/usr/bin/env bash
# The whole test suite, from a fresh machine: set-up (idempotent), then every crate's tests,
# the Cortex-M build of the core, formatting and lints.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh
cargo fmt --all -- --check
cargo clippy --workspace --all-targets -- -D warnings
cargo build -p bex-core --target thumbv7em-none-eabihf
cargo test --workspace
