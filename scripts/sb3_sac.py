"""Stable-Baselines3 SAC, default hyper-parameters, for the comparisons with bex.

  sb3_sac.py bench  --task T --warmup W --steps N --threads K
      prints "sb3 <env steps/s>": env steps per second of SAC's training loop over N steps, timed
      after W warm-up steps (learning starts at SB3's default 100), as `bex bench train` measures.
  sb3_sac.py anchor --task T --seed S --steps N --out DIR [--eval-every 5000] [--eval-episodes 10]
      trains SAC for N steps and writes DIR/metrics.csv (step,eval_return_mean,eval_return_std,
      steps_per_s): every eval-every steps, the mean and population std of the returns of
      eval-episodes deterministic episodes on a separate environment. The file is rewritten
      atomically after each evaluation; DIR/DONE is written at the end. DIR/config.toml (written
      first) names the run as `bex table`, `bex plot` and `bex compare` read it: task, algo =
      "sb3-sac", seed, and the protocol and package versions. DIR/machine.toml says where it
      ran, in bex's schema (bex::machine: vendor, vector ISA, threads, device, CPU model; one
      segment from step 0, an anchor run never resumes): PyTorch's kernels, like libtorch's in
      bex, round by the CPU's vendor and instruction set.

Run through scripts/bench-vs-sb3.sh or scripts/sb3-anchor.sh, which make the pinned venv.
"""

import argparse
import csv
import io
import os
import sys
import time

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3 import SAC
from stable_baselines3.common.callbacks import BaseCallback


def bench(args):
    torch.set_num_threads(args.threads)
    model = SAC("MlpPolicy", gym.make(args.task), seed=0, device="cpu", verbose=0)
    model.learn(total_timesteps=args.warmup)
    start = time.perf_counter()
    model.learn(total_timesteps=args.steps, reset_num_timesteps=False)
    seconds = time.perf_counter() - start
    print(f"sb3 {args.steps / seconds:.2f}")


def evaluate(model, env, episodes, seed):
    """Returns of `episodes` deterministic episodes; episode k resets with seed + k."""
    returns = []
    for k in range(episodes):
        obs, _ = env.reset(seed=seed + k)
        total, done = 0.0, False
        while not done:
            action, _ = model.predict(obs, deterministic=True)
            obs, reward, terminated, truncated, _ = env.step(action)
            total += float(reward)
            done = terminated or truncated
        returns.append(total)
    return np.asarray(returns)


def write_atomically(path, text):
    """Replaces `path` with `text` so a reader never sees it half-written."""
    tmp = path + ".tmp"
    with open(tmp, "w", newline="") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


class Evaluations(BaseCallback):
    """Every `every` steps: deterministic episodes, one metrics.csv row, the file replaced atomically."""

    def __init__(self, args):
        super().__init__()
        self.args = args
        self.env = gym.make(args.task)
        self.rows = []
        self.window = (time.perf_counter(), 0)

    def _on_step(self):
        step = self.num_timesteps
        if step % self.args.eval_every != 0:
            return True
        since, from_step = self.window
        steps_per_s = (step - from_step) / (time.perf_counter() - since)
        # Evaluation seeds: disjoint from the training seed's resets, one range per evaluation.
        seed = 1_000_000 * (self.args.seed + 1) + 1_000 * len(self.rows)
        returns = evaluate(self.model, self.env, self.args.eval_episodes, seed)
        self.rows.append((step, returns.mean(), returns.std(), steps_per_s))
        text = io.StringIO(newline="")
        w = csv.writer(text)
        w.writerow(["step", "eval_return_mean", "eval_return_std", "steps_per_s"])
        for row in self.rows:
            w.writerow([row[0], f"{row[1]:.6f}", f"{row[2]:.6f}", f"{row[3]:.3f}"])
        write_atomically(os.path.join(self.args.out, "metrics.csv"), text.getvalue())
        print(f"step {step} eval {returns.mean():.1f} ± {returns.std():.1f}", file=sys.stderr)
        self.window = (time.perf_counter(), step)
        return True


def machine_toml(threads, cpuinfo_path="/proc/cpuinfo"):
    """This machine as bex::machine writes it (the same vendor and ISA classes), one segment."""
    try:
        with open(cpuinfo_path) as f:
            cpuinfo = f.read()
    except OSError:
        cpuinfo = ""

    def field(name):
        for line in cpuinfo.splitlines():
            key, sep, value = line.partition(":")
            if sep and key.strip() == name:
                return value.strip()
        return None

    flags = set((field("flags") or "").split())
    if {"avx512f", "avx512bw", "avx512vl", "avx512dq"} <= flags:
        isa = "avx512"
    elif {"avx2", "fma"} <= flags:
        isa = "avx2"
    elif "avx" in flags:
        isa = "avx"
    elif "sse4_2" in flags:
        isa = "sse4.2"
    else:
        isa = "baseline"
    quoted = lambda text: '"' + text.replace("\\", "\\\\").replace('"', '\\"') + '"'
    return (
        "# The machine this run was trained on (scripts/sb3_sac.py, in bex::machine's schema).\n"
        "[[segment]]\n"
        "from_step = 0\n"
        f"vendor = {quoted(field('vendor_id') or 'unknown')}\n"
        f"isa = {quoted(isa)}\n"
        f"threads = {threads}\n"
        'device = "cpu"\n'
        f"cpu = {quoted(field('model name') or 'unknown')}\n"
    )


def anchor(args):
    if os.path.exists(os.path.join(args.out, "metrics.csv")):
        sys.exit(f"sb3-anchor: {args.out} already holds a metrics.csv; choose another folder")
    os.makedirs(args.out, exist_ok=True)
    import stable_baselines3

    config = [
        ("task", args.task),
        ("algo", "sb3-sac"),
        ("seed", args.seed),
        ("steps", args.steps),
        ("eval_every", args.eval_every),
        ("eval_episodes", args.eval_episodes),
        ("threads", args.threads),
        ("hyper_parameters", "stable-baselines3 SAC defaults (MlpPolicy)"),
        ("stable_baselines3", stable_baselines3.__version__),
        ("torch", torch.__version__),
        ("gymnasium", gym.__version__),
    ]
    toml = "".join(
        f"{key} = {value}\n" if isinstance(value, int) else f'{key} = "{value}"\n'
        for key, value in config
    )
    write_atomically(os.path.join(args.out, "config.toml"), toml)
    torch.set_num_threads(args.threads)
    write_atomically(os.path.join(args.out, "machine.toml"), machine_toml(torch.get_num_threads()))
    model = SAC("MlpPolicy", gym.make(args.task), seed=args.seed, device="cpu", verbose=0)
    model.learn(total_timesteps=args.steps, callback=Evaluations(args))
    open(os.path.join(args.out, "DONE"), "w").close()


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="mode", required=True)
    b = sub.add_parser("bench")
    b.add_argument("--task", default="HalfCheetah-v4")
    b.add_argument("--warmup", type=int, default=500)
    b.add_argument("--steps", type=int, default=1000)
    b.add_argument("--threads", type=int, default=2)
    a = sub.add_parser("anchor")
    a.add_argument("--task", default="HalfCheetah-v4")
    a.add_argument("--seed", type=int, required=True)
    a.add_argument("--steps", type=int, required=True)
    a.add_argument("--out", required=True)
    a.add_argument("--eval-every", type=int, default=5000)
    a.add_argument("--eval-episodes", type=int, default=10)
    a.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    for name in ("steps", "threads", "eval_every", "eval_episodes"):
        if getattr(args, name, 1) < 1:
            parser.error(f"--{name.replace('_', '-')} must be at least 1")
    if args.mode == "bench":
        if args.warmup < 101:
            parser.error("--warmup must be above 100 (SB3's learning_starts) so updates are timed")
        bench(args)
    else:
        anchor(args)


if __name__ == "__main__":
    main()
