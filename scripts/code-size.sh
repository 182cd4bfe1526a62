#!/usr/bin/env bash
# Where the controller firmware's code goes: its .text (core-nostd/firmware, binary `controller`,
# at bex export's default dims: D = 17, A = 6, actor 256-256, ensemble 5 x 128-128, N = 32) split
# by part. Every instruction is attributed to the innermost inlined frame that is not Rust's own
# library code (so an iterator inlined into the selection rule counts as the selection rule;
# core::fmt and the panic machinery count as their own parts), from the debug info.
# Usage: scripts/code-size.sh [ELF]   (default: build the controller; any firmware ELF works).
# Needs llvm-size, llvm-objdump and llvm-symbolizer (Debian's `llvm`) and the thumbv7em target.
# core-nostd/tests/controller.rs is the check that fails over 32 KiB; this says why.
set -euo pipefail
cd "$(dirname "$0")/.."
for tool in llvm-size llvm-objdump llvm-symbolizer; do
  command -v "$tool" >/dev/null || { echo "code-size: $tool not found (apt-get install llvm)" >&2; exit 1; }
done
elf=${1:-}
if [[ -z $elf ]]; then
  mkdir -p target
  cargo run -q --release -p bex-core --features std --example make_model -- \
    target/code-size.bexq hidden=256 model_hidden=128 2>/dev/null
  (cd core-nostd/firmware && BEX_MODEL=../../target/code-size.bexq cargo build -q --release --bin controller)
  elf=core-nostd/firmware/target/thumbv7em-none-eabihf/release/controller
fi
[[ -f $elf ]] || { echo "code-size: $elf: no such file" >&2; exit 1; }

python3 - "$elf" <<'PY'
import collections, re, subprocess, sys
elf = sys.argv[1]
run = lambda *a, **k: subprocess.run(a, capture_output=True, text=True, check=True, **k).stdout
text = next(int(l.split()[1]) for l in run('llvm-size', '-A', elf).splitlines() if l.startswith('.text '))
dis = run('llvm-objdump', '-d', '--no-show-raw-insn', '-j', '.text', elf)
addrs = sorted({int(m.group(1), 16) for m in re.finditer(r'^\s*([0-9a-f]+):', dis, re.M)})
ends = addrs[1:] + [addrs[0] + text]
frames = run('llvm-symbolizer', '--inlining', '--functions=linkage', '-C', '-e', elf,
             input='\n'.join(map(hex, addrs))).strip().split('\n\n')
LAYERS, READER, FIRMWARE, RT, BUILTINS = ('int8 layers (mlp, quant, dsp)', 'weights reader (incl. CRC)',
    'firmware (main, plant, output)', 'cortex-m-rt, semihosting', 'compiler builtins (mem*, division)')
# (substring of a source path, part) for frames outside Rust's library; the first match wins.
PATHS = [('src/dsp.rs', LAYERS), ('src/quant.rs', LAYERS), ('src/mlp.rs', LAYERS),
         ('src/controller.rs', 'controller tick'), ('src/select.rs', 'selection rule'),
         ('src/weights', READER), ('src/crc.rs', READER), ('src/math.rs', 'libm'), ('src/rng.rs', 'rng'),
         ('core-nostd/firmware', FIRMWARE), ('/serde', 'serde, postcard, heapless'), ('/postcard', 'serde, postcard, heapless'),
         ('/heapless', 'serde, postcard, heapless'), ('/libm', 'libm'), ('compiler_builtins', BUILTINS),
         ('compiler-builtins', BUILTINS), ('/cortex-m', RT), ('/critical-section', RT)]
# (substring of a function name, part) for frames without a project path (Rust's library, or
# code the debug info names no file for); no match: the next frame out decides.
NAMES = [('bex_core::dsp', LAYERS), ('bex_core::quant', LAYERS), ('bex_core::mlp', LAYERS),
         ('bex_core::controller', 'controller tick'), ('bex_core::select', 'selection rule'),
         ('bex_core::weights', READER), ('bex_core::crc', READER), ('bex_core::math', 'libm'),
         ('bex_core::rng', 'rng'), ('libm', 'libm'), ('fminf', 'libm'), ('fmaxf', 'libm'),
         ('compiler_builtins', BUILTINS), ('__aeabi', BUILTINS), ('bex_firmware', FIRMWARE),
         ('cortex_m', RT), ('Reset', RT)]
def part(name, path):
    if 'core::fmt' in name or '/src/fmt/' in path:
        return 'core::fmt'
    if 'panic' in name or 'slice_index_fail' in name:
        return 'panics'
    if not (path.startswith('/rustc/') or path.startswith('??')):
        return next((p for key, p in PATHS if key in path), 'other')
    return next((p for key, p in NAMES if key in name), None)
sizes = collections.Counter()
for a, b, block in zip(addrs, ends, frames):
    lines = block.split('\n')
    chain = [(lines[i], lines[i + 1] if i + 1 < len(lines) else '??') for i in range(0, len(lines), 2)]
    found = next((p for name, path in chain if (p := part(name, path))), None)
    sizes[found or 'other'] += b - a
print(f'{elf}: .text {text} bytes ({text / 1024:.1f} KiB)')
print()
print('| part | bytes |')
print('|---|---:|')
for p, n in sizes.most_common():
    print(f'| {p} | {n:,} |')
PY
