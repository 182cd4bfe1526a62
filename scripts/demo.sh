#!/usr/bin/env bash
# The main job on a small default, from a fresh machine: set-up (idempotent), a SAC+BE run on
# InvertedPendulum-v4 that learns to balance it, its export to an int8 weights file, and firmware-sim
# running that file in closed loop against MuJoCo natively and on an emulated Cortex-M4 (QEMU), in
# mean and in bounded mode, next to the float policy. Ends with one table: the returns of float,
# int8 native and int8 Cortex-M4 side by side, and the time per tick on this host and on the robot's
# MCU at 168 MHz. Everything lands in out/demo/. Run it again and the finished run is reused (--resume).
# Knobs: BEX_DEMO_TASK, BEX_DEMO_STEPS, BEX_DEMO_SEED (the defaults are a measured, working run).
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh
task=${BEX_DEMO_TASK:-InvertedPendulum-v4}
steps=${BEX_DEMO_STEPS:-30000}
seed=${BEX_DEMO_SEED:-2}
out=out/demo
mkdir -p "$out"

cargo build -q -p host-trainer -p firmware-sim
bin=$(cargo metadata --format-version 1 --no-deps | python3 -c 'import json,sys; print(json.load(sys.stdin)["target_directory"])')/debug

# Every training choice is pinned here rather than left to the defaults, so the demo's run stays the
# one measured to balance the pendulum (seed 2: 1000 on all 10 evaluation episodes from step 28 000
# on) when a default changes. 64-64 networks and alpha starting at 0.1 (SB3: 256-256, 1.0) learn
# this task in a third of the compute. One torch thread: on two shared cores a second one only
# waits for the first. Other seeds may need more steps (seed 1 had not balanced it by 30 000).
echo "== 1/3 bex train: sac-be on $task, $steps steps (seed $seed)"
"$bin/bex" train --task "$task" --algo sac-be --seed "$seed" --steps "$steps" --threads 1 \
  --hidden 64,64 --initial-alpha 0.1 \
  --members 3 --model-hidden 64,64 --candidates 32 --draws 5 --gibbs-temperature 1 \
  --normalisation min-max --selection paper \
  --eval-every 2000 --eval-episodes 10 --checkpoint-every 2000 \
  --runs-dir "$out/runs" --name "$task-sac-be-s$seed" --resume
run="$out/runs/$task-sac-be-s$seed"
python3 - "$run/metrics.csv" <<'EOF'
import csv, sys
last = list(csv.DictReader(open(sys.argv[1])))[-1]
mean, std = float(last["eval_return_mean"]), float(last["eval_return_std"])
print(f"last evaluation (step {last['step']}, 10 episodes, deterministic): return {mean:.1f} +- {std:.1f}")
EOF

echo "== 2/3 bex export: int8 actor + ensemble -> $out/model.bexq (float actor -> $out/model.bexf)"
"$bin/bex" export --run "$run" --out "$out/model.bexq" --candidates 32

echo "== 3/3 firmware-sim: the no_std core in closed loop with MuJoCo, on this host and on a Cortex-M4 (QEMU)"
for mode in mean bounded; do
  "$bin/firmware-sim" --model "$out/model.bexq" --task "$task" --episodes 3 --mode "$mode" \
    --compare --pil --mcu-mhz 168 --report "$out/report-$mode.json"
  echo
done

python3 - "$out/report-mean.json" "$out/report-bounded.json" <<'EOF'
import json, sys
def mean(xs):
    return sum(xs) / len(xs)
print("returns (3 episodes, mean) and time per control tick (p50 / max, microseconds):")
print(f"{'mode':<8} {'float':>8} {'int8 native':>12} {'int8 Cortex-M4':>15} | {'host us':>16} {'Cortex-M4 us at 168 MHz':>24} {'deadline us':>12}")
for path in sys.argv[1:]:
    r = json.load(open(path))
    eps, pil, host = r["episodes"], r["pil"], r["native"]["latency_us"]
    mcu = pil["implied_us"]
    print(f"{r['mode'].lower():<8} {mean([e['float_return'] for e in eps]):>8.1f} {mean([e['return'] for e in eps]):>12.1f} "
          f"{mean([e['pil_return'] for e in eps]):>15.1f} | {host['p50']:>7.1f} / {host['max']:>6.1f} "
          f"{mcu['p50']:>13.1f} / {mcu['max']:>8.1f} {r['deadline_us']:>12.0f}")
    assert pil["returns_equal"] and pil["action_mismatches"] == 0, "the emulated Cortex-M4 disagrees with native"
print("(float: the run's f32 actor (model.bexf), deterministic, in both rows; bounded: the int8 controller explores with the")
print(" ensemble, N = 32 candidates; the Cortex-M4 returns equal the native ones bit for bit.)")
EOF
echo "reports: $out/report-mean.json $out/report-bounded.json"
