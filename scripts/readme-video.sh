#!/usr/bin/env bash
# Makes the README's video: a trained SAC+BE policy beside SAC's at the same training step, one
# episode from the same seed, rendered headless by `bex record` from two committed float actors
# (.bexf: `bex export --run runs/<name> --out x.bexq` writes x.bexf beside it).
#
#   scripts/readme-video.sh                        # docs/media/hopper-v4-{sac-be,sac}.bexf
#   BE=a.bexf SAC=b.bexf STEP=100k OUT=x.gif scripts/readme-video.sh
#
# The committed actors came from (then `bex export --run runs/<name> --out docs/media/<name>.bexq`):
#   bex train --task Hopper-v4 --algo sac --steps 100000 --hidden 64,64 --threads 1
#   bex train --task Hopper-v4 --algo sac-be --steps 100000 --hidden 64,64 --members 3 \
#     --model-hidden 64,64 --candidates 20 --threads 1
# (and --checkpoint-every 10000 --eval-every 10000 --eval-episodes 2).
#
# BEX_BIN names a bex binary (default: a release build of this checkout).
set -euo pipefail
cd "$(dirname "$0")/.."

be=${BE:-docs/media/hopper-v4-sac-be.bexf}
sac=${SAC:-docs/media/hopper-v4-sac.bexf}
out=${OUT:-docs/media/hopper-v4-sac-be-vs-sac.gif}
step=${STEP:-}
steps=${STEPS:-300}
size=${SIZE:-256}
fps=${FPS:-25}
seed=${SEED:-0}

for f in "$be" "$sac"; do
  [[ -f $f ]] || { echo "readme-video: $f is missing (export the trained runs' actors first)" >&2; exit 1; }
done
# shellcheck source=scripts/bex-bin.sh
source scripts/bex-bin.sh
suffix=${step:+ @ $step}
mkdir -p "$(dirname "$out")"
"$bex" record "$be" "$sac" --title "SAC+BE$suffix" --title "SAC$suffix" --out "$out" \
  --width "$size" --height "$size" --fps "$fps" --max-steps "$steps" --seed "$seed"
