#!/usr/bin/env bash
# bex against Stable-Baselines3 SAC: env steps per second of the training loop on the same task,
# steps and threads, in one invocation, the two interleaved over repetitions; one table with the
# min and median of each and the ratios of the medians (and of the minima) to SB3.
#   scripts/bench-vs-sb3.sh [--task T] [--warmup W] [--steps N] [--threads K] [--reps R] [--algo A]...
# defaults: HalfCheetah-v4, 500, 1000, 2, 3, and --algo sac --algo sac-be. bex is `bex bench train`
# of BEX_BIN (default: a release build of this checkout); SB3 runs in the pinned venv of
# scripts/sb3-venv.sh (made on first use).
set -euo pipefail
cd "$(dirname "$0")/.."
task=HalfCheetah-v4 warmup=500 steps=1000 threads=2 reps=3 algos=()
while [[ $# -gt 0 ]]; do
  case $1 in
    --task) task=$2 ;; --warmup) warmup=$2 ;; --steps) steps=$2 ;; --threads) threads=$2 ;;
    --reps) reps=$2 ;; --algo) algos+=("$2") ;;
    *) echo "bench-vs-sb3: unknown argument $1 (see the header of $0)" >&2; exit 2 ;;
  esac
  [[ $# -ge 2 ]] || { echo "bench-vs-sb3: $1 needs a value" >&2; exit 2; }
  shift 2
done
for n in "$warmup" "$steps" "$threads" "$reps"; do
  [[ $n =~ ^[1-9][0-9]*$ ]] || { echo "bench-vs-sb3: --warmup, --steps, --threads, --reps take positive integers" >&2; exit 2; }
done
[[ ${#algos[@]} -gt 0 ]] || algos=(sac sac-be)
# shellcheck source=scripts/sb3-venv.sh
source scripts/sb3-venv.sh
# shellcheck source=scripts/bex-bin.sh
source scripts/bex-bin.sh
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
algo_flags=()
for a in "${algos[@]}"; do algo_flags+=(--algo "$a"); done
for ((r = 1; r <= reps; r++)); do
  echo "bench-vs-sb3: repetition $r of $reps" >&2
  PYTHONWARNINGS=ignore "$sb3_python" scripts/sb3_sac.py bench --task "$task" --warmup "$warmup" \
    --steps "$steps" --threads "$threads" 2>/dev/null | awk '$1 == "sb3" {print "sb3-sac", $2}' >>"$work/rates"
  "$bex" bench train --task "$task" --warmup "$warmup" --steps "$steps" --threads "$threads" "${algo_flags[@]}" \
    | awk 'NR > 1 {print "bex-" $2, $4}' >>"$work/rates"
done
python3 - "$work/rates" "$task" "$steps" "$threads" "$reps" "${algos[@]}" <<'PY'
import statistics, sys
path, task, steps, threads, reps, *algos = sys.argv[1:]
rates = {}
for line in open(path):
    name, value = line.split()
    rates.setdefault(name, []).append(float(value))
names = ["sb3-sac"] + [f"bex-{a}" for a in algos]
missing = [n for n in names if len(rates.get(n, [])) != int(reps)]
if missing:
    sys.exit(f"bench-vs-sb3: no complete measurement for {', '.join(missing)}")
base = rates["sb3-sac"]
print(f"{task}, {steps} timed env steps, {threads} threads, {reps} interleaved repetitions")
print(f"| {'trainer':<14} | {'min steps/s':>11} | {'median steps/s':>14} | {'median / SB3':>12} | {'min / SB3':>9} |")
print(f"|{'-' * 16}|{'-' * 12}:|{'-' * 15}:|{'-' * 13}:|{'-' * 10}:|")
for n in names:
    r = rates[n]
    print(f"| {n:<14} | {min(r):>11.1f} | {statistics.median(r):>14.1f} | "
          f"{statistics.median(r) / statistics.median(base):>11.2f}x | {min(r) / min(base):>8.2f}x |")
PY
