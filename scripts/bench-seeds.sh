#!/usr/bin/env bash
# Seed-steps per second of the whole machine, the throughput issue's second measure: K seeds of
# `sac` in one bex process (`bex bench train --seeds K --threads T`, the seeds in min(T, K) groups)
# against T single-seed bex processes and T single-seed Stable-Baselines3 processes side by side
# (one thread each), interleaved over repetitions; one table with the min and median of each and
# the ratios of the medians to SB3's aggregate.
#   scripts/bench-seeds.sh [--task T] [--seeds K] [--threads T] [--warmup W] [--steps N] [--reps R]
# defaults: HalfCheetah-v4, 4, 2, 500, 1000, 3. bex is BEX_BIN (default: a release build of this
# checkout); SB3 runs in the pinned venv of scripts/sb3-venv.sh (made on first use).
set -euo pipefail
cd "$(dirname "$0")/.."
task=HalfCheetah-v4 seeds=4 threads=2 warmup=500 steps=1000 reps=3
while [[ $# -gt 0 ]]; do
  [[ $# -ge 2 ]] || { echo "bench-seeds: $1 needs a value" >&2; exit 2; }
  case $1 in
    --task) task=$2 ;; --seeds) seeds=$2 ;; --threads) threads=$2 ;; --warmup) warmup=$2 ;;
    --steps) steps=$2 ;; --reps) reps=$2 ;;
    *) echo "bench-seeds: unknown argument $1 (see the header of $0)" >&2; exit 2 ;;
  esac
  shift 2
done
for n in "$seeds" "$threads" "$warmup" "$steps" "$reps"; do
  [[ $n =~ ^[1-9][0-9]*$ ]] || { echo "bench-seeds: --seeds, --threads, --warmup, --steps, --reps take positive integers" >&2; exit 2; }
done
# shellcheck source=scripts/sb3-venv.sh
source scripts/sb3-venv.sh
# shellcheck source=scripts/bex-bin.sh
source scripts/bex-bin.sh
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
# The rate column of a `bex bench train` table (env steps of all seeds per second).
bex_rate() { "$bex" bench train --task "$task" --algo sac --warmup "$warmup" --steps "$steps" "$@" | awk 'NR > 1 {print $4}'; }
# T copies of a command side by side; prints the sum of their rates.
side_by_side() {
  local i pids=()
  for ((i = 0; i < threads; i++)); do
    "$@" >"$work/part$i" &
    pids+=($!)
  done
  for p in "${pids[@]}"; do wait "$p"; done
  cat "$work"/part* | awk '{s += $1} END {print s}'
  rm -f "$work"/part*
}
sb3_rate() {
  PYTHONWARNINGS=ignore "$sb3_python" scripts/sb3_sac.py bench --task "$task" --warmup "$warmup" \
    --steps "$steps" --threads 1 2>/dev/null | awk '$1 == "sb3" {print $2}'
}
for ((r = 1; r <= reps; r++)); do
  echo "bench-seeds: repetition $r of $reps" >&2
  echo "sb3-x$threads $(side_by_side sb3_rate)" >>"$work/rates"
  echo "bex-x$threads $(side_by_side bex_rate --threads 1)" >>"$work/rates"
  echo "bex-seeds$seeds $(bex_rate --seeds "$seeds" --threads "$threads")" >>"$work/rates"
done
python3 - "$work/rates" "$task" "$seeds" "$threads" "$steps" "$reps" <<'PY'
import statistics, sys
path, task, seeds, threads, steps, reps = sys.argv[1:]
rates = {}
for line in open(path):
    name, value = line.split()
    rates.setdefault(name, []).append(float(value))
rows = [
    (f"sb3-x{threads}", f"{threads} SB3 processes x 1 thread"),
    (f"bex-x{threads}", f"{threads} bex processes x 1 thread"),
    (f"bex-seeds{seeds}", f"bex --seeds {seeds} --threads {threads}"),
]
missing = [n for n, _ in rows if len(rates.get(n, [])) != int(reps)]
if missing:
    sys.exit(f"bench-seeds: no complete measurement for {', '.join(missing)}")
base = statistics.median(rates[rows[0][0]])
print(f"{task} sac, {steps} timed env steps per seed, {reps} interleaved repetitions")
print(f"| {'trainer':<32} | {'min seed-steps/s':>16} | {'median seed-steps/s':>19} | {'median / SB3':>12} |")
print(f"|{'-' * 34}|{'-' * 17}:|{'-' * 20}:|{'-' * 13}:|")
for name, label in rows:
    r = rates[name]
    print(f"| {label:<32} | {min(r):>16.1f} | {statistics.median(r):>19.1f} | {statistics.median(r) / base:>11.2f}x |")
PY
