#!/usr/bin/env bash
# Fuzzes every target for SECONDS each (default 300) and reports executions and coverage:
#   core-nostd/fuzz:   from_bytes (the weights reader), pil_frame (the PIL/HIL frame decoder),
#                      pil_session (the firmware's server with live pushes, any request sequence)
#   host-trainer/fuzz: config_toml (config.toml / --config), study_toml (bex sweep's study file),
#                      rollout_inputs (bex rollout's --init state and --actions files)
# Each target's corpus grows in <crate>/fuzz/corpus/<target> (ignored), seeded from the committed
# <crate>/fuzz/seeds/<target>. A crash stops the script (exit 1) after minimising the input
# (cargo fuzz tmin) into <crate>/fuzz/artifacts/<target>/: commit it as a regression test.
# Needs a nightly toolchain and cargo-fuzz (scripts/setup.sh installs both).
# Usage: scripts/fuzz.sh [SECONDS] [TARGET...]
set -euo pipefail
cd "$(dirname "$0")/.."
root=$(pwd)
seconds=${1:-300}
shift || true
wanted=("$@")

# crate folder, sanitizer, target. The host targets link libtorch and MuJoCo, which are not
# built with ASan: they run without a sanitizer (their code is safe Rust; coverage still guides).
targets=(
  "core-nostd address from_bytes"
  "core-nostd address pil_frame"
  "core-nostd address pil_session"
  "host-trainer none config_toml"
  "host-trainer none study_toml"
  "host-trainer none rollout_inputs"
)

say() { printf 'fuzz: %s\n' "$*" >&2; }
# The host targets' binaries carry no rpath to the native libraries (the workspace's build
# scripts add it to the workspace's own binaries only).
export LD_LIBRARY_PATH="$root/.deps/libtorch/lib:$root/.deps/mujoco/lib${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"
if ! cargo +nightly fuzz --version >/dev/null 2>&1; then
  say "error: needs cargo-fuzz and a nightly toolchain (scripts/setup.sh installs them)"
  exit 1
fi

report=()
for entry in "${targets[@]}"; do
  read -r crate sanitizer target <<<"$entry"
  if ((${#wanted[@]})) && [[ ! " ${wanted[*]} " == *" $target "* ]]; then
    continue
  fi
  dir="$root/$crate/fuzz"
  # The instrumented builds live in the per-user cache, so a fresh clone (CI's) rebuilds only
  # the project's own crates (BEX_CACHE overrides the cache, as for scripts/setup.sh).
  tdir=(--target-dir "${BEX_CACHE:-$HOME/.cache/bex}/fuzz-target/$crate")
  mkdir -p "$dir/corpus/$target" "$dir/seeds/$target"
  say "building $target ($crate, sanitizer $sanitizer)"
  (cd "$dir" && cargo +nightly fuzz build "${tdir[@]}" -s "$sanitizer" "$target" >&2)
  log=$(mktemp)
  say "running $target for ${seconds}s"
  set +e
  (cd "$dir" && cargo +nightly fuzz run "${tdir[@]}" -s "$sanitizer" "$target" "corpus/$target" "seeds/$target" -- \
    -max_total_time="$seconds" -timeout=10 -rss_limit_mb=2048 -print_final_stats=1 >"$log" 2>&1)
  status=$?
  set -e
  execs=$(grep -o 'stat::number_of_executed_units: *[0-9]*' "$log" | grep -o '[0-9]*$' | tail -1 || true)
  cov=$(grep -oE '^#[0-9]+.*cov: [0-9]+' "$log" | grep -oE 'cov: [0-9]+' | tail -1 | grep -oE '[0-9]+' || true)
  ft=$(grep -oE 'ft: [0-9]+' "$log" | tail -1 | grep -oE '[0-9]+' || true)
  files=$(find "$dir/corpus/$target" -type f | wc -l)
  if ((status != 0)); then
    tail -40 "$log" >&2
    crash=$(grep -oE 'artifacts/[^ ]+' "$log" | tail -1 || true)
    if [[ -n $crash && -f "$dir/$crash" ]]; then
      say "minimising $crash"
      (cd "$dir" && cargo +nightly fuzz tmin "${tdir[@]}" -s "$sanitizer" "$target" "$crash" >&2) || true
    fi
    say "error: $target failed (exit $status) after ${execs:-?} executions: ${crash:-see the log above}"
    rm -f "$log"
    exit 1
  fi
  rm -f "$log"
  report+=("$(printf '%-15s %8ss %12s %8s %8s %8s' "$target" "$seconds" "${execs:-?}" "${cov:-?}" "${ft:-?}" "$files")")
done

printf '%-15s %9s %12s %8s %8s %8s\n' target time executions edges features corpus
printf '%s\n' "${report[@]}"
