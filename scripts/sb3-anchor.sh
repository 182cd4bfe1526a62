#!/usr/bin/env bash
# The Stable-Baselines3 anchor of the evidence campaign: SB3 SAC with its default hyper-parameters
# on a task (HalfCheetah-v4 unless --task says otherwise), evaluated every 5000 steps over 10
# deterministic episodes.
#   scripts/sb3-anchor.sh [--task TASK] SEED STEPS OUTDIR [EVAL_EVERY]
# (EVAL_EVERY defaults to 5000) writes OUTDIR/config.toml (task, algo = "sb3-sac", seed, protocol,
# package versions), OUTDIR/metrics.csv (step,eval_return_mean,eval_return_std,steps_per_s; replaced atomically
# after each evaluation) and OUTDIR/DONE at the end. One torch thread (BEX_SB3_THREADS overrides).
# The pinned venv is made on first use (scripts/sb3-venv.sh).
set -euo pipefail
task=HalfCheetah-v4
if [[ ${1:-} == --task ]]; then
  [[ -n ${2:-} ]] || { echo "sb3-anchor.sh: --task needs a task name (e.g. Hopper-v4)" >&2; exit 2; }
  task=$2; shift 2
fi
if [[ $# -lt 3 || $# -gt 4 ]] || ! [[ $1 =~ ^[0-9]+$ && $2 =~ ^[0-9]+$ && ${4:-5000} =~ ^[0-9]+$ ]]; then
  echo "usage: scripts/sb3-anchor.sh [--task TASK] SEED STEPS OUTDIR [EVAL_EVERY]   (SEED, STEPS, EVAL_EVERY non-negative integers)" >&2
  exit 2
fi
# shellcheck source=scripts/sb3-venv.sh
source "$(dirname "$0")/sb3-venv.sh"
PYTHONWARNINGS=ignore exec "$sb3_python" "$sb3_root/scripts/sb3_sac.py" anchor --task "$task" \
  --seed "$1" --steps "$2" --out "$3" --eval-every "${4:-5000}" --eval-episodes 10 --threads "${BEX_SB3_THREADS:-1}"
