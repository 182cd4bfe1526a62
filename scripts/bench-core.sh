#!/usr/bin/env bash
# Benchmark table of the on-robot core (bex-core):
#   instructions per tick on a Cortex-M4 (QEMU mps2-an386, -icount shift=0, SysTick-counted),
#   microseconds per tick on this host, MACs per tick and instructions per MAC, for Mode::Mean and
#   Mode::Bounded at N in {16, 32, 100}, M = 5, hidden 64 and 128 (two hidden layers, D = 17,
#   A = 6: HalfCheetah's dims), plus the firmware's flash (.text/.rodata), RAM (.data/.bss) and
#   measured stack high-water mark, whether the host and target actions are bit-identical, and
#   how many candidates a bounded tick scores under a deadline of half its own length.
# Usage: scripts/bench-core.sh [HIDDEN...]   (default: 64 128). Needs qemu-system-arm and the
# thumbv7em-none-eabihf target. Takes a few minutes (one LTO firmware build per model).
set -euo pipefail
cd "$(dirname "$0")/.."
root=$(pwd)
hiddens=("${@:-64 128}")
read -r -a hiddens <<<"${hiddens[*]}"
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
command -v qemu-system-arm >/dev/null || { echo "bench-core: qemu-system-arm not found" >&2; exit 1; }

cargo build -q --release -p bex-core --features std --example make_model --example bench_host
target_dir=$(cargo metadata --format-version 1 --no-deps | python3 -c 'import json,sys; print(json.load(sys.stdin)["target_directory"])')
examples="$target_dir/release/examples"
elf="$root/core-nostd/firmware/target/thumbv7em-none-eabihf/release/bench"

results="$work/results.txt"
: >"$results"
for hidden in "${hiddens[@]}"; do
  for n in 16 32 100; do
    model="$work/h$hidden-n$n.bexq"
    "$examples/make_model" "$model" obs=17 actions=6 hidden="$hidden" layers=2 members=5 candidates="$n" 2>/dev/null
    (cd core-nostd/firmware && BEX_MODEL="$model" cargo build -q --release --bin bench)
    qemu=$(timeout 600 qemu-system-arm -machine mps2-an386 -cpu cortex-m4 -icount shift=0 -nographic \
      -semihosting-config enable=on,target=native -kernel "$elf")
    host=$("$examples/bench_host" "$model" ticks=200)
    sizes=$(llvm-size -A "$elf" | awk '$1 ~ /^\.(text|rodata|data|bss)$/ {printf "%s=%s ", substr($1, 2), $2}')
    printf 'config hidden=%s n=%s %s\n%s\n%s\n' "$hidden" "$n" "$sizes" "$qemu" "$host" >>"$results"
  done
done

python3 - "$results" <<'PY'
import re, sys
rows, kernel = [], []
cfg = {}
def kv(line):
    return dict(re.findall(r'(\w+)=(\S+)', line))
for line in open(sys.argv[1]):
    if line.startswith('config '):
        cfg = kv(line); cfg['host'] = {}; cfg['m4'] = {}; rows.append(cfg)
    elif line.startswith('bex-bench mode='):
        d = kv(line); cfg['m4'][d['mode']] = d
    elif line.startswith('bex-bench stack_high_water='):
        cfg['stack'] = int(kv(line)['stack_high_water'])
    elif line.startswith('bex-bench kernel'):
        d = kv(line); cfg['kernel'] = int(d['instructions']) / (int(d['length']) * int(d['reps']))
    elif line.startswith('bex-bench quad_kernel'):
        d = kv(line); cfg['quad'] = int(d['instructions']) / (int(d['macs']) * int(d['reps']))
    elif line.startswith('bex-bench deadline'):
        cfg['deadline'] = kv(line)
    elif line.startswith('bex-host mode='):
        d = kv(line); cfg['host'].setdefault(d['mode'], {}).update(d)
print('| hidden | N | mode | M4 instructions/tick | MACs/tick | instructions/MAC | host us/tick | host == M4 bits |')
print('|---:|---:|---|---:|---:|---:|---:|:---:|')
for r in rows:
    for mode in ('mean', 'bounded'):
        m4, host = r['m4'][mode], r['host'][mode]
        instr, macs = int(m4['instructions_mean']), int(m4['macs'])
        same = 'yes' if m4['checksum'] == host['checksum'] else 'NO'
        print(f"| {r['hidden']} | {r['n']} | {mode} | {instr:,} | {macs:,} | {instr / macs:.2f} | {float(host['us_per_tick']):.1f} | {same} |")
print()
print('| hidden | N | .text | .rodata (model, tables) | .data | .bss | stack high-water | RAM total | matvec kernel instructions/MAC | quad kernel instructions/MAC |')
print('|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|')
for r in rows:
    ram = int(r['data']) + int(r['bss']) + r['stack']
    print(f"| {r['hidden']} | {r['n']} | {int(r['text']):,} | {int(r['rodata']):,} | {r['data']} | {int(r['bss']):,} | {r['stack']:,} | {ram:,} B ({ram / 1024:.1f} KiB) | {r['kernel']:.2f} | {r['quad']:.2f} |")
print()
print('| hidden | N | deadline (half the bounded tick), instructions | slowest tick under it | candidates scored |')
print('|---:|---:|---:|---:|---:|')
for r in rows:
    dl = r.get('deadline')
    if dl:
        used = dl['candidates_min'] if dl['candidates_min'] == dl['candidates_max'] else f"{dl['candidates_min']}-{dl['candidates_max']}"
        print(f"| {r['hidden']} | {r['n']} | {int(dl['budget']):,} | {int(dl['instructions_max']):,} | {used} of {dl['of']} |")
        if int(dl['instructions_max']) > int(dl['budget']):
            sys.exit('bench-core: a tick under a deadline was late')
if any(r['m4'][m]['checksum'] != r['host'][m]['checksum'] for r in rows for m in ('mean', 'bounded')):
    sys.exit('bench-core: host and Cortex-M4 actions differ')
PY
