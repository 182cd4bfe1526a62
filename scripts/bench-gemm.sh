#!/usr/bin/env bash
# The roofline behind the README's trainer benchmark: single-thread sgemm rates of the libtorch
# bex links (torch 2.13.0, the same MKL) at the shapes of one SAC update at batch 256 with
# 256-256 networks, in GFLOP per CPU-second (process CPU time, so a shared machine reads right).
#   scripts/bench-gemm.sh [THREADS]     (default 1)
# Uses the pinned venv of scripts/sb3-venv.sh (made on first use).
set -euo pipefail
threads=${1:-1}
[[ $threads =~ ^[1-9][0-9]*$ ]] || { echo "usage: scripts/bench-gemm.sh [THREADS]   (a positive integer)" >&2; exit 2; }
# shellcheck source=scripts/sb3-venv.sh
source "$(dirname "$0")/sb3-venv.sh"
"$sb3_python" - "$threads" <<'PY'
import sys, time, torch
torch.set_num_threads(int(sys.argv[1]))
print(f"{'m x k x n':<20} {'GFLOP per CPU-s':>16}")
for m, k, n in [(256, 23, 256), (256, 256, 256), (256, 256, 12), (256, 256, 1), (1024, 256, 256)]:
    a, b = torch.randn(m, k), torch.randn(k, n)
    for _ in range(50):
        a @ b
    reps = max(100, int(2e9 / (2 * m * k * n)))
    start = time.process_time()
    for _ in range(reps):
        a @ b
    seconds = time.process_time() - start
    print(f"{f'{m} x {k} x {n}':<20} {2 * m * k * n * reps / seconds / 1e9:>16.1f}")
PY
