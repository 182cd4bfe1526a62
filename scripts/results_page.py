"""Regenerates the data-driven blocks of docs/results.md from the committed runs under results/.

  results_page.py BEX PAGE [--check]

Each block sits between `<!-- generated: NAME -->` and `<!-- end generated -->` in PAGE and is
replaced by what NAME's function below computes (tables from `bex compare`, facts from the
runs' metrics.csv), so the numbers the page quotes come from the data and cannot drift from it.
With --check nothing is written: the exit status is 1, with the blocks that differ named, when
the page is not what the data gives (scripts/test.sh runs this). Blocks in the page that this
script does not know are an error, and so are known blocks missing from the page.
"""

import csv
import glob
import os
import re
import statistics
import subprocess
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# The paper's comparison at this budget: the first campaign, the second, the SB3 anchor.
RUN_DIRS = ["results/comparison", "results/campaign2", "results/anchor"]
# Studies whose runs the page's table still waits for, with the steps per run.
STUDIES = ["studies/campaign2.toml", "studies/campaign2-mve.toml"]
ESCAPE = "Hopper-v4=450"


def run_dirs():
    return [d for d in RUN_DIRS if glob.glob(os.path.join(ROOT, d, "*", "metrics.csv"))]


def bex(*args):
    out = subprocess.run([BEX, *args], cwd=ROOT, capture_output=True, text=True)
    if out.returncode != 0:
        sys.exit(f"results_page: `bex {' '.join(args)}` failed:\n{out.stderr}")
    return out.stdout.strip()


def rows(run):
    with open(os.path.join(ROOT, run, "metrics.csv")) as f:
        return [(int(r["step"]), float(r["eval_return_mean"]), r) for r in csv.DictReader(f)]


def final(evals, last=10):
    tail = evals[-last:]
    return sum(e for _, e, _ in tail) / len(tail)


def table1():
    dirs = run_dirs()
    return (f"`bex compare --paper docs/paper-table1.toml --runs {' '.join(dirs)}`\n\n"
            + bex("compare", "--paper", "docs/paper-table1.toml", "--runs", *dirs))


def cells():
    dirs = run_dirs()
    return (f"`bex compare --runs {' '.join(dirs)} --escape {ESCAPE} --aggregate`\n\n"
            + bex("compare", "--runs", *dirs, "--escape", ESCAPE, "--aggregate"))


def rate(algo, task):
    """Median env steps per second of the committed runs of `algo` (on `task` if any)."""
    found = {}
    for d in RUN_DIRS + ["results/tdk"]:
        for run in glob.glob(os.path.join(ROOT, d, "*")):
            if not os.path.isfile(os.path.join(run, "metrics.csv")):
                continue
            config = open(os.path.join(run, "config.toml")).read()
            a = re.search(r'^algo = "([^"]+)"', config, re.M).group(1)
            t = re.search(r'^task = "([^"]+)"', config, re.M).group(1)
            if a == algo:
                rates = [float(r["steps_per_s"]) for _, _, r in rows(os.path.relpath(run, ROOT))]
                found.setdefault(t, []).extend(rates)
    pool = found.get(task) or [x for v in found.values() for x in v]
    if not pool and algo.startswith("sac-mve-"):
        return rate("sac-mve", task)  # the expansion, not the selection, sets an MVE run's pace
    return statistics.median(pool) if pool else None


def left():
    done = {os.path.basename(os.path.dirname(p))
            for d in RUN_DIRS for p in glob.glob(os.path.join(ROOT, d, "*", "metrics.csv"))}
    lines = ["| study | runs planned | committed | left | core-hours left (estimate) |",
             "|---|---:|---:|---:|---:|"]
    cells_left = {}
    for study in STUDIES:
        plan = bex("sweep", "plan", study).splitlines()[1:-1]
        names = [(line.split()[1], int(line.split("steps=")[1])) for line in plan]
        todo = [(n, s) for n, s in names if n not in done]
        hours = 0.0
        for name, steps in todo:
            task, algo = name.split("-v4-")[0] + "-v4", name.split("-v4-")[1].rsplit("-s", 1)[0]
            speed = rate(algo, task)
            hours += steps / speed / 3600 if speed else float("nan")
            cells_left.setdefault((task, algo), []).append(name.rsplit("-s", 1)[1])
        lines.append(f"| `{study}` | {len(names)} | {len(names) - len(todo)} | {len(todo)} | {hours:.1f} |")
    anchor = subprocess.run(["bash", "scripts/evidence.sh", "list", "anchor"], cwd=ROOT,
                            capture_output=True, text=True, check=True).stdout.split("\n")
    anchor = [line.split() for line in anchor if line.strip()]
    todo = [a for a in anchor if a[1] not in done]
    speed = rate("sb3-sac", "Hopper-v4")
    hours = sum(int(a[4]) for a in todo) / speed / 3600 if speed else float("nan")
    lines.append(f"| `scripts/evidence.sh run anchor` (SB3) | {len(anchor)} | {len(anchor) - len(todo)} "
                 f"| {len(todo)} | {hours:.1f} |")
    for a in todo:
        cells_left.setdefault((a[2], "sb3-sac"), []).append(a[3])
    lines.append("")
    lines.append("| task | method | seeds still to run |")
    lines.append("|---|---|---|")
    for (task, algo), seeds in sorted(cells_left.items()):
        lines.append(f"| {task} | {algo} | {', '.join(seeds)} |")
    return ("Each study runs with `bex sweep run STUDY --jobs 2` (niced: `scripts/evidence.sh run "
            "campaign2`); SB3's cells with `scripts/evidence.sh run anchor`. The estimate is each run's "
            "steps at the median speed of the committed runs of its algo (on its task where there are "
            "some, else on any; MVE with selection at plain MVE's), one core each, on an idle core.\n\n"
            + "\n".join(lines))


def hopper_facts():
    lines = ["| run | final return | highest evaluation (step) | lowest (step) | first step above 500 | last step at or below 500 |",
             "|---|---:|---:|---:|---:|---:|"]
    runs = sorted(r for d in RUN_DIRS for r in glob.glob(os.path.join(ROOT, d, "Hopper-v4-*")))
    for run in runs:
        evals = rows(os.path.relpath(run, ROOT))
        hi = max(evals, key=lambda t: t[1])
        lo = min(evals, key=lambda t: t[1])
        above = next((s for s, e, _ in evals if e > 500), None)
        below = max((s for s, e, _ in evals if e <= 500), default=None)
        name = os.path.relpath(run, os.path.join(ROOT, "results"))
        fmt = lambda s: "—" if s is None else f"{s}"
        lines.append(f"| {name} | {final(evals):.1f} | {hi[1]:.1f} ({hi[0]}) | {lo[1]:.1f} ({lo[0]}) "
                     f"| {fmt(above)} | {fmt(below)} |")
    return "\n".join(lines)


def halfcheetah_curves():
    means = {}
    for algo in ("sac", "sac-be", "sb3-sac"):
        at = {}
        for run in glob.glob(os.path.join(ROOT, "results", "*", f"HalfCheetah-v4-{algo}-s*")):
            for s, e, _ in rows(os.path.relpath(run, ROOT)):
                at.setdefault(s, []).append(e)
        means[algo] = {s: (statistics.mean(v), len(v)) for s, v in at.items()}
    steps = [10000, 20000, 30000, 40000, 50000, 60000, 80000, 100000]
    lines = ["| mean evaluation over seeds at step | " + " | ".join(f"{s // 1000}k" for s in steps) + " |",
             "|---|" + "---:|" * len(steps)]
    for algo, at in means.items():
        if at:
            lines.append(f"| {algo} ({max(n for _, n in at.values())} seeds) | "
                         + " | ".join(f"{at[s][0]:.1f}" if s in at else "—" for s in steps) + " |")
    return "\n".join(lines)


def reproduce():
    runs = [("Intel Xeon (AVX-512), 2026-12-16", "results/ablation/be-min-max-T1-S5-s100"),
            ("AMD EPYC (AVX2), 2026-12-22", "results/reproduce/be-min-max-T1-S5-s100-AuthenticAMD-avx2")]
    cols = ["u_percentile", "u_changed_decision", "executed_distance", "policy_distance", "u_visited"]
    lines = ["| machine | final return | " + " | ".join(c.replace("_", " ") for c in cols) + " |",
             "|---|---:|" + "---:|" * len(cols)]
    for label, run in runs:
        evals = rows(run)
        means = [statistics.mean(float(r[c]) for _, _, r in evals if r[c] != "") for c in cols]
        lines.append(f"| {label} | {final(evals):.1f} | " + " | ".join(f"{m:.3f}" for m in means) + " |")
    return "\n".join(lines)


def rate_over(cols, rate, count):
    """A rate column averaged over the rows, weighted by its count column: `x % of n`."""
    pairs = [(float(r[count]), float(r[rate])) for r in cols if r.get(rate, "") != ""]
    n = sum(c for c, _ in pairs)
    return f"{100 * sum(c * x for c, x in pairs) / n:.1f} % of {int(n)}" if n else "—"


def robot_columns(run):
    """The controller's columns of a run with `--explorer`, per metrics row."""
    with open(os.path.join(ROOT, run, "metrics.csv")) as f:
        return list(csv.DictReader(f))


def controller_cells(cols):
    """A controller run's pushes, twin mismatches, same-candidate rates (now / as pushed), tick
    time (mean over all ticks / max) and ticks over the period, with the total of ticks."""
    num = lambda k: [float(r[k]) for r in cols if r[k] != ""]
    ticks = sum(num("ticks"))
    mean = sum(float(r["ticks"]) * float(r["tick_us_mean"]) for r in cols if r["tick_us_mean"] != "") / ticks
    return (f"{int(sum(num('pushes')))}", f"{int(sum(num('twin_mismatches')))}",
            rate_over(cols, "same_candidate", "checks") + " / " + rate_over(cols, "same_candidate_pushed", "checks"),
            f"{mean:.0f} / {max(num('tick_us_max')):.0f}", int(sum(num("ticks_missed"))), int(ticks))


def welch(a, b):
    """Difference of means b - a and its Welch 95 % interval (t quantile by the normal for large
    df, a small table below)."""
    ma, mb = statistics.mean(a), statistics.mean(b)
    va, vb = statistics.variance(a) / len(a), statistics.variance(b) / len(b)
    se = (va + vb) ** 0.5
    if se == 0:
        return mb - ma, mb - ma, mb - ma
    df = (va + vb) ** 2 / (va ** 2 / (len(a) - 1) + vb ** 2 / (len(b) - 1))
    t = {1: 12.706, 2: 4.303, 3: 3.182, 4: 2.776, 5: 2.571, 6: 2.447, 7: 2.365, 8: 2.306}
    q = t.get(int(df), 2.0) if df < 9 else 1.96 + 2.4 / df
    d = mb - ma
    return d, d - q * se, d + q * se


def robot():
    """The controller in the training loop: InvertedPendulum-v4 float against pil, Hopper-v4 int8
    against the comparison's float BE runs of the same seeds."""
    out = ["| run | final return | first evaluation at 1000 (step) | evaluations at 1000, of the last 10 | pushes | int8 twin mismatches | same candidate as the float rule: now / as pushed | tick, us (mean / max) | ticks over the 40 ms period |",
           "|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
    # The pil runs again with a push every 100 steps (studies/robot-push.toml): the cause test.
    first = {"float": [], "pil": [], "pil-K100": []}
    for explorer in ("float", "pil", "pil-K100"):
        for seed in (0, 1, 2):
            if explorer == "pil-K100":
                name = f"InvertedPendulum-v4-sac-be-s{seed}-push_every=100"
                run = os.path.join("results", "robot-push", name)
            else:
                name = f"InvertedPendulum-v4-sac-be-{explorer}-s{seed}"
                run = os.path.join("results", "robot", name)
            if not os.path.exists(os.path.join(ROOT, run, "metrics.csv")):
                out.append(f"| {name} | not yet run | | | | | | | |")
                continue
            evals = rows(run)
            at = next((st for st, e, _ in evals if e >= 1000), None)
            if at is not None:
                first[explorer].append(at)
            full = sum(1 for _, e, _ in evals[-10:] if e >= 1000)
            cells = ["—"] * 5
            if explorer != "float":
                *cells, missed, _ = controller_cells(robot_columns(run))
                cells.append(f"{missed}")
            out.append(f"| {name} | {final(evals):.1f} | {at if at is not None else '—'} | {full} | " + " | ".join(cells) + " |")
    fmt = lambda xs: f"{statistics.mean(xs):.0f} ± {statistics.stdev(xs):.0f}"
    if len(first["float"]) >= 2 and len(first["pil"]) >= 2:
        d, lo, hi = welch(first["float"], first["pil"])
        out += ["", f"First evaluation at 1000: float {fmt(first['float'])} ({len(first['float'])} seeds), "
                f"pil {fmt(first['pil'])} ({len(first['pil'])} seeds); pil − float {d:+.0f} steps, "
                f"Welch 95 % [{lo:+.0f}, {hi:+.0f}]."]
    if len(first["float"]) >= 2 and len(first["pil-K100"]) >= 2:
        d, lo, hi = welch(first["float"], first["pil-K100"])
        out += ["", f"Pushed every 100 steps: pil {fmt(first['pil-K100'])} ({len(first['pil-K100'])} seeds); "
                f"pil − float {d:+.0f} steps, Welch 95 % [{lo:+.0f}, {hi:+.0f}]."]
    out += ["", "| Hopper-v4 sac-be, seed | float explorer (results/comparison) | int8 controller in the loop | pushes | int8 twin mismatches | same candidate as the float rule: now / as pushed | tick, us (mean / max) | ticks over the 8 ms period |",
            "|---|---:|---:|---:|---:|---:|---:|---:|"]
    finals = {"float": [], "int8": []}
    for seed in (0, 1, 2):
        base = os.path.join("results", "comparison", f"Hopper-v4-sac-be-s{seed}")
        run = os.path.join("results", "robot", f"Hopper-v4-sac-be-int8-s{seed}")
        f = f"{final(rows(base)):.1f}"
        if not os.path.exists(os.path.join(ROOT, run, "metrics.csv")):
            out.append(f"| {seed} | {f} | not yet run | | | | | |")
            continue
        finals["float"].append(final(rows(base)))
        finals["int8"].append(final(rows(run)))
        *cells, missed, ticks = controller_cells(robot_columns(run))
        out.append(f"| {seed} | {f} | {final(rows(run)):.1f} | " + " | ".join(cells) + f" | {missed} of {ticks} |")
    if len(finals["int8"]) >= 2:
        d, lo, hi = welch(finals["float"], finals["int8"])
        fmt = lambda xs: f"{statistics.mean(xs):.1f} ± {statistics.stdev(xs):.1f}"
        escaped = lambda xs: sum(1 for x in xs if x > 450)
        n = len(finals["int8"])
        out += ["", f"Final return on the {n} seeds with both: float explorer {fmt(finals['float'])}, "
                f"int8 controller {fmt(finals['int8'])}; int8 − float {d:+.1f}, Welch 95 % [{lo:+.1f}, {hi:+.1f}]; "
                f"above 450: float {escaped(finals['float'])} / {n}, int8 {escaped(finals['int8'])} / {n}."]
    return "\n".join(out)


BLOCKS = {
    "table1": table1,
    "cells": cells,
    "left": left,
    "hopper-facts": hopper_facts,
    "halfcheetah-curves": halfcheetah_curves,
    "reproduce": reproduce,
    "robot": robot,
}
PATTERN = re.compile(r"(<!-- generated: ([a-z0-9-]+) -->\n)(.*?)(<!-- end generated -->)", re.S)


def main():
    global BEX
    args = [a for a in sys.argv[1:] if a != "--check"]
    if len(args) != 2:
        sys.exit(__doc__)
    BEX, page = os.path.abspath(args[0]), args[1]
    text = open(page).read()
    seen, stale = set(), []

    def fill(m):
        name = m.group(2)
        if name not in BLOCKS:
            sys.exit(f"results_page: {page} has a block `{name}` this script does not know")
        seen.add(name)
        body = BLOCKS[name]() + "\n"
        if body != m.group(3):
            stale.append(name)
        return m.group(1) + body + m.group(4)

    new = PATTERN.sub(fill, text)
    missing = set(BLOCKS) - seen
    if missing:
        sys.exit(f"results_page: {page} lacks the blocks {sorted(missing)}")
    if "--check" in sys.argv:
        if stale:
            print(f"results_page: {page} differs from the data in {stale}; run scripts/evidence.sh report",
                  file=sys.stderr)
            sys.exit(1)
        print(f"results_page: {page}: every generated block matches the data")
        return
    tmp = page + ".tmp"
    with open(tmp, "w") as f:
        f.write(new)
    os.replace(tmp, page)
    print(f"results_page: {page}: {len(stale)} of {len(seen)} blocks regenerated ({', '.join(stale) or 'none'})")


if __name__ == "__main__":
    main()
