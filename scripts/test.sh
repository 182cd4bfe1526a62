#!/usr/bin/env bash
# The whole test suite, from a fresh machine: set-up (idempotent), then every crate's tests,
# the Cortex-M builds of the core and the board firmware, formatting and lints.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh
cargo fmt --all -- --check
cargo clippy --workspace --all-targets -- -D warnings
cargo build -p bex-core --target thumbv7em-none-eabihf
# The NUCLEO-F446RE firmware around a generated model: it must build without a board attached.
mkdir -p target && cargo run -q -p bex-core --features std --example make_model -- target/board-ci.bexq >/dev/null
(cd core-nostd/board-stm32f4 && BEX_MODEL=../../target/board-ci.bexq cargo build --release --locked)
cargo test --workspace
# docs/results.md's generated blocks (Table 1, every cell's statistics, the facts its prose cites)
# must be what the committed runs give.
python3 scripts/results_page.py "${CARGO_TARGET_DIR:-target}/debug/bex" docs/results.md --check
# Every fuzz target for a few seconds (50 s of fuzzing in all): a crash fails the suite.
if [[ ${BEX_SKIP_FUZZ:-0} != 1 ]]; then
  scripts/fuzz.sh 10
fi
