# Sourced by the benchmark scripts: sets `bex` to BEX_BIN, or else to a release build of this
# checkout (built here). Run from the repository root.
bex=${BEX_BIN:-}
if [[ -z $bex ]]; then
  cargo build -q --release -p host-trainer --bin bex
  bex=$(cargo metadata --format-version 1 --no-deps | python3 -c 'import json,sys; print(json.load(sys.stdin)["target_directory"])')/release/bex
fi
