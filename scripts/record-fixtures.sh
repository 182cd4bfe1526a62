#!/usr/bin/env bash
# Records the Gymnasium parity fixtures (host-trainer/tasks/tests/fixtures/gymnasium/<id>.json)
# from the real Gymnasium 1.4.0 on MuJoCo 3.17.0, the versions bex's tasks reproduce. The fixtures are
# committed; run this only to re-record them (e.g. after a version bump), then run
# `cargo test -p bex-tasks --test parity`.
#
# Python and the packages live in an ignored venv, .deps/fixture-venv (pip's cache is reused).
set -euo pipefail

root=$(cd "$(dirname "$0")/.." && pwd)
venv="$root/.deps/fixture-venv"
packages=('gymnasium[mujoco]==1.4.0' mujoco==3.17.0 numpy==2.4.6)

say() { printf 'record-fixtures: %s\n' "$*" >&2; }
die() { say "error: $*"; exit 1; }

command -v python3 >/dev/null || die "python3 is needed to make the fixture venv"
if [[ ! -x $venv/bin/python ]]; then
  say "making the venv $venv"
  python3 -m venv "$venv" || die "could not make a venv (is python3-venv installed?)"
fi
# gymnasium's mujoco extra brings imageio, which gymnasium.envs.mujoco imports.
stamp="$venv/.bex-packages"
if [[ "$(cat "$stamp" 2>/dev/null)" != "${packages[*]}" ]]; then
  say "installing ${packages[*]} from PyPI"
  "$venv/bin/python" -m pip install --quiet "${packages[@]}" \
    || die "could not install ${packages[*]} (is the package registry reachable?)"
  echo "${packages[*]}" >"$stamp"
fi

"$venv/bin/python" "$root/scripts/record_fixtures.py" "$root/host-trainer/tasks/tests/fixtures/gymnasium"
