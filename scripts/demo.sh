#!/usr/bin/env bash
# The main job on a small default, from a fresh machine: set-up (idempotent), a short SAC+BE run on
# InvertedPendulum-v4, its export to an int8 weights file, and firmware-sim running that file in closed
# loop against MuJoCo (latency per tick against the control period, returns next to the float policy's).
# Everything lands in out/demo/. Run it again and the finished run is reused (--resume).
# Knobs: BEX_DEMO_TASK, BEX_DEMO_STEPS.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh
task=${BEX_DEMO_TASK:-InvertedPendulum-v4}
steps=${BEX_DEMO_STEPS:-6000}
out=out/demo
mkdir -p "$out"

cargo build -q -p host-trainer -p firmware-sim
bin=$(cargo metadata --format-version 1 --no-deps | python3 -c 'import json,sys; print(json.load(sys.stdin)["target_directory"])')/debug

echo "== 1/3 bex train: sac-be on $task, $steps steps"
"$bin/bex" train --task "$task" --algo sac-be --steps "$steps" --seed 1 --eval-every 2000 --eval-episodes 5 \
  --runs-dir "$out/runs" --name "$task-sac-be" --resume
run="$out/runs/$task-sac-be"

echo "== 2/3 bex export: int8 actor + ensemble -> $out/model.bexq (float actor -> $out/model.bexf)"
"$bin/bex" export --run "$run" --out "$out/model.bexq" --candidates 32

echo "== 3/3 firmware-sim: the no_std core in closed loop with MuJoCo"
"$bin/firmware-sim" --model "$out/model.bexq" --task "$task" --episodes 3 --mode mean --compare \
  --report "$out/report-mean.json"
"$bin/firmware-sim" --model "$out/model.bexq" --task "$task" --episodes 3 --mode bounded \
  --report "$out/report-bounded.json"
echo "reports: $out/report-mean.json $out/report-bounded.json"
