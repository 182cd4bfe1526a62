#!/usr/bin/env bash
# The evidence campaign of docs/results.md, from scratch: every run whose config.toml and
# metrics.csv are committed under results/, in a fixed order, two single-thread runs at a time.
#
#   scripts/evidence.sh list [STUDY]     the runs, one line each: study name flags...
#   scripts/evidence.sh run  [STUDY]     train them (finished runs are skipped, killed ones resume;
#                                        a run committed under results/ counts as finished unless
#                                        BEX_FRESH=1 or BEX_SCALE is not 1)
#   scripts/evidence.sh collect          copy each finished run's config.toml, metrics.csv and
#                                        machine.toml to results/
#   scripts/evidence.sh report           every table and figure of docs/results.md from results/:
#                                        the tables to stdout, the figures to docs/*.png
#
# STUDY: ablation (Swimmer-v4: {normalisation, T} x S, 2 seeds, 50k steps), comparison (the paper's
# rows at 100k steps), anchor (Stable-Baselines3 SAC, defaults, on HalfCheetah-v4, Hopper-v4,
# Walker2d-v4 and Ant-v4 with the campaigns' seeds, budget and evaluation, through
# scripts/sb3-anchor.sh and its pinned venv), tdk (MVE with and without TD-k, HalfCheetah-v4, 2
# seeds, 50k), robot (the controller in the training loop: InvertedPendulum-v4 float vs pil, Hopper-v4
# int8), campaign2 (the second campaign's bex runs: `bex sweep run studies/campaign2.toml`,
# then studies/campaign2-mve.toml, into runs/campaign2), or all (default: every one but campaign2,
# whose study files list their runs). Seeds were
# fixed before any result was seen: 100, 101 for the ablation, 0-4 (Swimmer) and 0-2
# (HalfCheetah, Hopper, the anchor) for the comparison. An anchor run cannot resume: a killed
# one starts again from scratch.
# Knobs: BEX_SCALE multiplies every step budget (e.g. 20 for the paper's 2e6 on a cluster);
# BEX_JOBS (default 2) runs in parallel; BEX_RUNS (default runs/evidence) holds the run folders;
# BEX_BIN is the bex binary (default: a release build of this checkout); BEX_FRESH=1 trains the
# committed runs again too (to check that they reproduce, or on a new machine kind), and their
# results/ files are then overwritten by the new ones.
set -euo pipefail
cd "$(dirname "$0")/.."
scale=${BEX_SCALE:-1}
jobs=${BEX_JOBS:-2}
runs=${BEX_RUNS:-runs/evidence}
fresh=${BEX_FRESH:-0}
[[ $scale == 1 ]] || fresh=1
eval_flags="--eval-episodes 10 --checkpoint-every 10000 --threads 1 --quiet"

steps() { echo $(( $1 * scale )); }
every() { local e=$(( $1 * scale )); echo $(( e > 0 ? e : 1 )); }

ablation() {
  local n=$(steps 50000) e=$(every 5000)
  for seed in 100 101; do
    echo "ablation sac-s$seed --task Swimmer-v4 --algo sac --seed $seed --steps $n --eval-every $e"
  done
  # {normalisation, T} x S; (min-max, 1, 5) is the default before the ablation.
  local setting
  for setting in "min-max 1 5" "min-max 1 1" "z-score 1 5" "z-score 1 1" "z-score 0.25 5" "z-score 0.25 1"; do
    set -- $setting
    for seed in 100 101; do
      echo "ablation be-$1-T$2-S$3-s$seed --task Swimmer-v4 --algo sac-be --seed $seed --steps $n --eval-every $e --normalisation $1 --gibbs-temperature $2 --draws $3"
    done
  done
}

# The BE setting the ablation chose (docs/results.md), passed explicitly so each run states it.
be_setting="--normalisation z-score --gibbs-temperature 0.25 --draws 1"

comparison() {
  local n=$(steps 100000) e=$(every 5000)
  local seed algo task
  flags() { [[ $1 == sac-be ]] && echo " $be_setting"; }
  for seed in 0 1 2 3 4; do
    for algo in sac sac-be sac-qu; do
      echo "comparison Swimmer-v4-$algo-s$seed --task Swimmer-v4 --algo $algo --seed $seed --steps $n --eval-every $e$(flags $algo)"
    done
  done
  for task in HalfCheetah-v4 Hopper-v4; do
    for seed in 0 1 2; do
      for algo in sac sac-be; do
        echo "comparison $task-$algo-s$seed --task $task --algo $algo --seed $seed --steps $n --eval-every $e$(flags $algo)"
      done
    done
  done
}

# The external anchor: SB3 SAC, lines "anchor NAME TASK SEED STEPS EVAL_EVERY". HalfCheetah-v4
# first (the issue's anchor); Hopper-v4 second, added after its comparison rows were seen because
# bex's SAC sat in one local optimum on every seed there, and only an external SAC can tell whether
# that is bex's defaults or the task at this budget.
anchor() {
  local n=$(steps 100000) e=$(every 5000) seed task
  for task in HalfCheetah-v4 Hopper-v4; do
    for seed in 0 1 2; do
      echo "anchor $task-sb3-sac-s$seed $task $seed $n $e"
    done
  done
  # The second campaign (docs/results.md): Hopper-v4 settled by seeds, then the baseline of the
  # two new model-free tasks.
  for seed in 3 4 5 6 7; do
    echo "anchor Hopper-v4-sb3-sac-s$seed Hopper-v4 $seed $n $e"
  done
  for task in Walker2d-v4 Ant-v4; do
    for seed in 0 1 2; do
      echo "anchor $task-sb3-sac-s$seed $task $seed $n $e"
    done
  done
}

# The controller in the training loop (`bex train --explorer`): InvertedPendulum-v4 sac-be with the
# robot-sized networks of studies/robot/config.toml, the float explorer against the firmware on
# the emulated Cortex-M4 (pil), seeds 0-2, 30k steps, evaluated every 1000; and Hopper-v4 sac-be
# with the in-process int8 controller, seeds 0-2, on the exact configs of the comparison's float
# BE runs (results/comparison), so the two differ in the explorer alone. Seeds fixed before any
# run was seen.
robot() {
  local seed explorer
  for seed in 0 1 2; do
    for explorer in float pil; do
      echo "robot InvertedPendulum-v4-sac-be-$explorer-s$seed --task InvertedPendulum-v4 --algo sac-be --seed $seed --steps $(steps 30000) --eval-every $(every 1000) --config studies/robot/config.toml --explorer $explorer"
    done
  done
  for seed in 0 1 2; do
    echo "robot Hopper-v4-sac-be-int8-s$seed --config results/comparison/Hopper-v4-sac-be-s$seed/config.toml --steps $(steps 100000) --eval-every $(every 5000) --explorer int8"
  done
}

# MVE's TD-k (Feinberg et al.) on and off, the evidence behind its default.
tdk() {
  local n=$(steps 50000) e=$(every 5000) seed flag
  for seed in 0 1; do
    for flag in false true; do
      echo "tdk HalfCheetah-v4-sac-mve-tdk-$flag-s$seed --task HalfCheetah-v4 --algo sac-mve --seed $seed --steps $n --eval-every $e --mve-td-k $flag"
    done
  done
}

list() {
  case ${1:-all} in
    ablation) ablation ;;
    comparison) comparison ;;
    anchor) anchor ;;
    tdk) tdk ;;
    robot) robot ;;
    all) ablation; comparison; anchor; tdk; robot ;;
    *) echo "evidence.sh: unknown study \`$1\` (ablation, comparison, anchor, tdk, robot, all)" >&2; exit 2 ;;
  esac
}

bin() {
  if [[ -n ${BEX_BIN:-} ]]; then echo "$BEX_BIN"; return; fi
  cargo build -q --release -p host-trainer >&2
  echo "$(cargo metadata --format-version 1 --no-deps | python3 -c 'import json,sys; print(json.load(sys.stdin)["target_directory"])')/release/bex"
}

one() { # study name flags...
  local study=$1 name=$2; shift 2
  local dir="$runs/$study"
  mkdir -p "$dir"
  if [[ -f $dir/$name/DONE ]]; then return 0; fi
  if [[ $fresh == 0 && -f results/$study/$name/metrics.csv ]]; then return 0; fi
  echo "start $study/$name" >&2
  local train
  if [[ $study == anchor ]]; then
    # TASK SEED STEPS EVAL_EVERY; SB3 does not resume, so a killed run starts again.
    rm -rf "${dir:?}/$name"
    train=(scripts/sb3-anchor.sh --task "$1" "$2" "$3" "$dir/$name" "$4")
  else
    # A new run, or a killed one continued exactly; the flags must match the saved config.
    train=("$BIN" train "$@" $eval_flags --runs-dir "$dir" --name "$name" --resume)
  fi
  if ! "${train[@]}" >"$dir/$name.log" 2>&1; then
    echo "FAILED $study/$name (log: $dir/$name.log)" >&2
    return 1
  fi
  # A run stopped by a signal exits 0 with a checkpoint and no DONE: it resumes next time.
  if [[ -f $dir/$name/DONE ]]; then
    echo "done  $study/$name" >&2
    collect_one "$study" "$name"
  else
    echo "stopped $study/$name (it resumes from its checkpoint next time)" >&2
  fi
}

# The second campaign's finished runs (runs/campaign2, the study files' runs_dir) to
# results/campaign2.
collect_campaign2() {
  local src name
  for src in runs/campaign2/*/; do
    name=$(basename "$src")
    [[ -f $src/DONE ]] || continue
    mkdir -p "results/campaign2/$name"
    cp "$src/config.toml" "$src/metrics.csv" "results/campaign2/$name/"
    if [[ -f $src/machine.toml ]]; then cp "$src/machine.toml" "results/campaign2/$name/"; fi
  done
}

collect_one() {
  local src="$runs/$1/$2" dst="results/$1/$2"
  [[ -f $src/DONE ]] || return 0
  mkdir -p "$dst"
  cp "$src/config.toml" "$src/metrics.csv" "$dst/"
  # Where it was trained (bex::machine; runs of binaries before it have none), and how the
  # controller in the loop explored and what it was pushed (--explorer runs only).
  local extra
  for extra in machine.toml explorer.toml pushes.csv; do
    if [[ -f $src/$extra ]]; then cp "$src/$extra" "$dst/"; fi
  done
}

case ${1:-} in
  list) list "${2:-all}" ;;
  run)
    # Stopping this script stops its runs (they resume from their last checkpoint next time).
    trap 'trap - INT TERM; kill 0' INT TERM
    BIN=$(bin); export BIN runs eval_flags fresh
    if [[ ${2:-} == campaign2 ]]; then
      # bex sweep trains and resumes the study's runs itself; each finished run is collected.
      for study in studies/campaign2.toml studies/campaign2-mve.toml; do
        nice -n 19 "$BIN" sweep run "$study" --jobs "$jobs" || true
        collect_campaign2
      done
      exit 0
    fi
    export -f one collect_one
    list "${2:-all}" | xargs -P "$jobs" -L 1 bash -c 'one "$@"' _
    ;;
  report)
    # From the committed results only, so it needs no run folder; a study with no finished run
    # yet is skipped with a line saying so.
    BIN=$(bin)
    for study in ablation comparison tdk; do
      if ! compgen -G "results/$study/*/metrics.csv" >/dev/null; then
        echo "($study: no finished runs yet)"; echo; continue
      fi
      dirs=(results/"$study")
      [[ $study == comparison ]] && compgen -G "results/anchor/*/metrics.csv" >/dev/null && dirs+=(results/anchor)
      echo "## $study: bex compare --runs ${dirs[*]}"; echo
      "$BIN" compare --runs "${dirs[@]}"; echo
      if [[ $study == comparison ]]; then
        echo "## $study: bex table --runs ${dirs[*]}"; echo
        "$BIN" table --runs "${dirs[@]}"; echo
      fi
      "$BIN" plot --runs "${dirs[@]}" --out "docs/$study.png" >&2
    done
    # One figure per task of the comparison (docs/comparison-swimmer.png, ...): its bex runs of
    # both campaigns and the SB3 curve where there is one.
    for task in Swimmer-v4 HalfCheetah-v4 Hopper-v4 Walker2d-v4 Ant-v4; do
      runs_of=$(compgen -G "results/comparison/$task-*" ; compgen -G "results/campaign2/$task-*" ; \
        compgen -G "results/anchor/$task-*") || true
      [[ -n $runs_of ]] || continue
      name=$(echo "${task%-v4}" | tr '[:upper:]' '[:lower:]')
      # shellcheck disable=SC2086
      "$BIN" plot --runs $runs_of --out "docs/comparison-$name.png" >&2
    done
    # The page's data-driven blocks (Table 1, every cell's statistics, what is left, the facts
    # its prose cites), rewritten in place.
    python3 scripts/results_page.py "$BIN" docs/results.md
    ;;
  collect)
    for dir in "$runs"/*/*/; do
      [[ -d $dir ]] || continue
      study=$(basename "$(dirname "$dir")"); collect_one "$study" "$(basename "$dir")"
    done
    collect_campaign2
    ;;
  *) sed -n '2,20p' "$0" >&2; exit 2 ;;
esac
