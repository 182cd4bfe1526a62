#!/usr/bin/env bash
# One-time, idempotent set-up of everything bex builds and runs against, with no hand steps:
#   libtorch   <- PyPI torch==2.13.0 (CPU libraries only) + the two CUDA runtime wheels libtorch_cpu.so links
#   MuJoCo     <- PyPI mujoco==3.17.0 (libmujoco.so.3.17.0 and headers)
#   task XMLs  <- PyPI gymnasium==1.4.0 (data only; the Python code is never run)
#   the Cortex-M4F Rust target (thumbv7em-none-eabihf), via rustup
#   qemu-system-arm (Debian), for the processor-in-the-loop and on-target checks
#   fonts-dejavu-core (Debian), the font bex plot draws its labels with
#   libegl1 libegl-mesa0 libgl1-mesa-dri libosmesa6 ffmpeg (Debian), for headless videos (bex record,
#     firmware-sim --record: MuJoCo's renderer on EGL or OSMesa; ffmpeg for MP4)
#   slurmctld slurmd slurm-client munge (Debian), for the one-node Slurm cluster of bex sweep's test
#   a nightly Rust toolchain and cargo-fuzz (rustup, cargo install), for scripts/fuzz.sh
# Wheels are cached per user in ~/.cache/bex/wheels (override with BEX_CACHE); unpacked files live
# in the ignored project folder .deps/. A step that is already done is skipped.
set -euo pipefail

root=$(cd "$(dirname "$0")/.." && pwd)
deps="$root/.deps"
cache="${BEX_CACHE:-$HOME/.cache/bex}/wheels"
stamp="$deps/.setup-v1"

TORCH=torch==2.13.0
CUDART=nvidia-cuda-runtime==13.0.96
CUPTI=nvidia-cuda-cupti==13.0.85
MUJOCO=mujoco==3.17.0
GYM=gymnasium==1.4.0

say() { printf 'bex setup: %s\n' "$*" >&2; }
die() { say "error: $*"; exit 1; }

fetch_wheel() { # name==version -> path of the cached wheel
  local spec=$1 name=${1%%==*} version=${1##*==}
  local pattern="$cache/${name//-/_}-${version}-*.whl"
  # shellcheck disable=SC2086
  if ! ls $pattern >/dev/null 2>&1; then
    mkdir -p "$cache"
    say "downloading $spec from PyPI (cached in $cache)"
    python3 -m pip download --quiet --no-deps --only-binary=:all: \
      --python-version 3.11 --implementation cp --platform manylinux_2_28_x86_64 \
      --platform manylinux_2_27_x86_64 --platform manylinux_2_26_x86_64 --platform manylinux_2_25_x86_64 --platform manylinux_2_17_x86_64 \
      --platform manylinux2014_x86_64 -d "$cache" "$spec" >&2 \
      || die "could not download $spec from PyPI (is the package registry reachable?)"
  fi
  # shellcheck disable=SC2086
  ls $pattern | head -n 1
}

if [[ -f $stamp ]]; then
  :
else
  command -v python3 >/dev/null || die "python3 with pip is needed to fetch the wheels"
  command -v unzip >/dev/null || { say "installing unzip"; apt-get install -y -qq unzip >/dev/null || die "could not install unzip"; }
  rm -rf "$deps.tmp" && mkdir -p "$deps.tmp"
  tmp="$deps.tmp"

  whl=$(fetch_wheel "$TORCH")
  say "unpacking libtorch (CPU libraries and headers)"
  unzip -q -o "$whl" 'torch/include/*' 'torch/lib/libtorch_cpu.so' 'torch/lib/libc10.so' \
    'torch/lib/libgomp.so.1' -d "$tmp/unz" || die "torch wheel is damaged: $whl (delete it and run again)"
  mkdir -p "$tmp/libtorch"
  mv "$tmp/unz/torch/include" "$tmp/libtorch/include"
  mv "$tmp/unz/torch/lib" "$tmp/libtorch/lib"
  # torch-sys links -ltorch; in the wheel libtorch.so is only a shim that pulls in libtorch_cuda.so.
  # The CPU build needs none of it, so an empty library stands in for it.
  cc -shared -o "$tmp/libtorch/lib/libtorch.so" -x c /dev/null
  for spec in "$CUDART" "$CUPTI"; do
    whl=$(fetch_wheel "$spec")
    unzip -q -o -j "$whl" 'nvidia/cu13/lib/libcudart.so.13' 'nvidia/cu13/lib/libcupti.so.13' \
      -d "$tmp/libtorch/lib" 2>/dev/null || true
  done
  [[ -f $tmp/libtorch/lib/libcudart.so.13 && -f $tmp/libtorch/lib/libcupti.so.13 ]] \
    || die "the CUDA runtime wheels did not provide libcudart.so.13 and libcupti.so.13"

  whl=$(fetch_wheel "$MUJOCO")
  say "unpacking MuJoCo"
  unzip -q -o "$whl" 'mujoco/libmujoco.so*' 'mujoco/include/*' -d "$tmp/unz" \
    || die "mujoco wheel is damaged: $whl"
  mkdir -p "$tmp/mujoco/lib"
  mv "$tmp/unz/mujoco/libmujoco.so"* "$tmp/mujoco/lib/"
  mv "$tmp/unz/mujoco/include" "$tmp/mujoco/include"
  so=$(cd "$tmp/mujoco/lib" && ls libmujoco.so.* | head -n 1)
  ln -sf "$so" "$tmp/mujoco/lib/libmujoco.so"

  whl=$(fetch_wheel "$GYM")
  say "unpacking Gymnasium's MuJoCo task models"
  unzip -q -o "$whl" 'gymnasium/envs/mujoco/assets/*' -d "$tmp/unz" || die "gymnasium wheel is damaged: $whl"
  mv "$tmp/unz/gymnasium/envs/mujoco/assets" "$tmp/gymnasium-assets"
  rm -rf "$tmp/unz"

  rm -rf "$deps" && mv "$tmp" "$deps"
  touch "$stamp"
  say "native dependencies ready in $deps"
fi

if ! rustup target list --installed 2>/dev/null | grep -qx thumbv7em-none-eabihf; then
  say "adding the Rust target thumbv7em-none-eabihf"
  rustup target add thumbv7em-none-eabihf >&2 || die "rustup could not add thumbv7em-none-eabihf"
fi

# scripts/fuzz.sh (and test.sh's short fuzz stage): cargo-fuzz on a nightly toolchain.
if [[ ${BEX_SKIP_FUZZ:-0} != 1 ]]; then
  if ! rustup toolchain list 2>/dev/null | grep -q '^nightly'; then
    say "installing the nightly Rust toolchain (minimal), for cargo-fuzz"
    rustup toolchain install nightly --profile minimal >&2 || die "rustup could not install nightly (set BEX_SKIP_FUZZ=1 to skip fuzzing)"
  fi
  if ! cargo fuzz --version >/dev/null 2>&1; then
    say "installing cargo-fuzz (cargo install)"
    cargo install cargo-fuzz --locked >&2 || die "could not install cargo-fuzz (set BEX_SKIP_FUZZ=1 to skip fuzzing)"
  fi
fi

# bex plot renders its labels with a TrueType font (BEX_FONT may name another file).
if [[ -z ${BEX_FONT:-} && ! -f /usr/share/fonts/truetype/dejavu/DejaVuSans.ttf ]]; then
  say "installing fonts-dejavu-core (Debian), for bex plot"
  { apt-get update -qq && apt-get install -y -qq --no-install-recommends fonts-dejavu-core; } >/dev/null 2>&1 \
    || die "could not install fonts-dejavu-core with apt-get (or set BEX_FONT to a .ttf file)"
fi

# bex record and firmware-sim --record render with MuJoCo on a headless EGL (or OSMesa) context
# from Mesa, and encode MP4 with ffmpeg (GIF needs nothing more).
if [[ ${BEX_SKIP_VIDEO:-0} != 1 ]] && ! { ldconfig -p | grep -q 'libEGL_mesa.so.0' && ldconfig -p | grep -q 'libOSMesa.so.8' && command -v ffmpeg; } >/dev/null; then
  say "installing libegl1 libegl-mesa0 libgl1-mesa-dri libosmesa6 ffmpeg (Debian), for headless videos"
  if ! { apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends libegl1 libegl-mesa0 libgl1-mesa-dri libosmesa6 ffmpeg; } >/dev/null 2>&1; then
    die "could not install the Mesa GL libraries and ffmpeg with apt-get (set BEX_SKIP_VIDEO=1 to go on without them: the video tests and bex record then fail with one message)"
  fi
fi

if [[ ${BEX_SKIP_QEMU:-0} != 1 ]] && ! command -v qemu-system-arm >/dev/null; then
  say "installing qemu-system-arm (Debian)"
  if ! { apt-get update -qq && apt-get install -y -qq --no-install-recommends qemu-system-arm; } >/dev/null 2>&1; then
    die "could not install qemu-system-arm with apt-get (set BEX_SKIP_QEMU=1 to skip the on-target checks)"
  fi
fi

# bex sweep's test starts a private one-node Slurm cluster (no systemd: it runs the daemons itself).
if [[ ${BEX_SKIP_SLURM:-0} != 1 ]] && ! { command -v slurmctld && command -v slurmd && command -v sbatch && command -v munged; } >/dev/null; then
  say "installing slurmctld slurmd slurm-client munge (Debian), for the Slurm sweep test"
  if ! { apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends slurmctld slurmd slurm-client munge; } >/dev/null 2>&1; then
    die "could not install Slurm with apt-get (set BEX_SKIP_SLURM=1 to skip the Slurm sweep test)"
  fi
fi
