#!/usr/bin/env bash
# Records the fixture of the differential test of bex's SAC update against Stable-Baselines3's
# (host-trainer/tests/fixtures/sb3/sac-hopper.npz, read by host-trainer/tests/sb3_update.rs):
# bex's update noise from `cargo run --example sac_noise`, then SB3's own SAC.train on it in the
# pinned venv (scripts/sb3-venv.sh), by scripts/record_sb3_fixture.py. The fixture is committed;
# run this only to re-record it (e.g. after a version bump), then
# `cargo test -p host-trainer --test sb3_update`.
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
# shellcheck source=scripts/sb3-venv.sh
source "$root/scripts/sb3-venv.sh"
out="$root/host-trainer/tests/fixtures/sb3/sac-hopper.npz"
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
# SEED UPDATES BATCH ACTIONS: the seed of the noise stream, and record_sb3_fixture.py's sizes.
(cd "$root" && cargo run -q --release -p host-trainer --example sac_noise -- 0 10 256 3 "$tmp/noise.f32")
mkdir -p "$(dirname "$out")"
PYTHONWARNINGS=ignore "$sb3_python" "$root/scripts/record_sb3_fixture.py" "$tmp/noise.f32" "$tmp/fixture.npz"
mv "$tmp/fixture.npz" "$out"
echo "record-sb3-fixture: wrote $out" >&2
