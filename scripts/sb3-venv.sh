# Sourced by scripts/bench-vs-sb3.sh and scripts/sb3-anchor.sh: makes (once) the Python venv with
# Stable-Baselines3 and the pinned packages of scripts/sb3-requirements.txt, from PyPI only. torch's
# wheel is taken from bex's wheel cache (~/.cache/bex/wheels, filled by scripts/setup.sh) when it is
# there; pip's own cache serves the rest on a second install. Sets $sb3_python.
# The venv lives in the ignored .deps/sb3-venv (BEX_SB3_VENV overrides the path).
sb3_root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
sb3_venv=${BEX_SB3_VENV:-$sb3_root/.deps/sb3-venv}
sb3_requirements="$sb3_root/scripts/sb3-requirements.txt"
sb3_python="$sb3_venv/bin/python"
sb3_say() { printf 'sb3: %s\n' "$*" >&2; }
command -v python3 >/dev/null || { sb3_say "error: python3 is needed to make the SB3 venv"; exit 1; }
if [[ ! -x $sb3_python ]]; then
  sb3_say "making the venv $sb3_venv"
  python3 -m venv "$sb3_venv" || { sb3_say "error: could not make a venv (is python3-venv installed?)"; exit 1; }
fi
sb3_stamp="$sb3_venv/.bex-requirements"
if ! cmp -s "$sb3_stamp" "$sb3_requirements"; then
  sb3_say "installing the pinned packages of $sb3_requirements from PyPI (torch pulls its CUDA wheels: a few GB, once)"
  "$sb3_python" -m pip install --quiet --find-links "${BEX_CACHE:-$HOME/.cache/bex}/wheels" -r "$sb3_requirements" \
    || { sb3_say "error: could not install the SB3 packages (is PyPI reachable?)"; exit 1; }
  cp "$sb3_requirements" "$sb3_stamp"
fi
