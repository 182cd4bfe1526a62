"""Records one trajectory per Gymnasium id into <out>/<id>.json for bex's parity test.

Each trajectory starts from a fixed state imposed with set_state right after reset (the way
`bex rollout --init` does), takes fixed pseudo-random float32 actions, and keeps stepping after
`terminated`, as `bex rollout` does. Hopper, Walker2d, Ant and both pendulums must terminate
within the trajectory; the script fails otherwise. Floats are written with repr, so they
round-trip exactly.

Usage: record_fixtures.py OUT_DIR   (scripts/record-fixtures.sh sets up the venv and calls it)
"""

import json
import sys
import warnings
from pathlib import Path

import gymnasium as gym
import mujoco
import numpy as np

STEPS = 200
MUST_TERMINATE = ("Hopper", "Walker2d", "Ant", "InvertedPendulum", "InvertedDoublePendulum")
FAMILIES = ("HalfCheetah", "Hopper", "Walker2d", "Ant", "Swimmer", "InvertedPendulum",
            "InvertedDoublePendulum")
# Spread of the initial state around the default pose (uniform, +-scale), per family.
INIT_SCALE = {"HalfCheetah": 0.1, "Hopper": 0.05, "Walker2d": 0.05, "Ant": 0.1, "Swimmer": 0.1,
              "InvertedPendulum": 0.05, "InvertedDoublePendulum": 0.1}
# Ant rarely leaves its healthy height under random actions: an upward torso velocity makes it
# jump above z = 1 and terminate early.
ANT_UPWARD_VELOCITY = 3.0


def floats(values):
    return [float(v) for v in np.asarray(values, dtype=np.float64).ravel()]


def record(env_id: str, seed: int) -> dict:
    family = env_id.rsplit("-", 1)[0]
    env = gym.make(env_id)
    env.reset(seed=seed)
    base = env.unwrapped
    rng = np.random.default_rng(seed)
    scale = INIT_SCALE[family]
    qpos = base.init_qpos + rng.uniform(-scale, scale, size=base.model.nq)
    qvel = base.init_qvel + rng.uniform(-scale, scale, size=base.model.nv)
    if family == "Ant":
        qvel[2] = ANT_UPWARD_VELOCITY
    base.set_state(qpos, qvel)
    obs0 = base._get_obs()

    low, high = env.action_space.low, env.action_space.high
    actions = rng.uniform(low, high, size=(STEPS, low.size)).astype(np.float32)
    steps = []
    for action in actions:
        obs, reward, terminated, truncated, info = env.step(action)
        steps.append({
            "obs": floats(obs),
            "reward": float(reward),
            "terminated": bool(terminated),
            "truncated": bool(truncated),
            "info": {key: float(value) for key, value in info.items()},
        })
    env.close()
    if family in MUST_TERMINATE and not any(s["terminated"] for s in steps):
        sys.exit(f"{env_id} did not terminate within {STEPS} steps: choose another init state")
    return {
        "id": env_id,
        "gymnasium": gym.__version__,
        "mujoco": mujoco.__version__,
        "numpy": np.__version__,
        "qpos": floats(qpos),
        "qvel": floats(qvel),
        "obs": floats(obs0),
        "actions": [floats(a) for a in actions],
        "steps": steps,
    }


def main() -> None:
    # v4 ids warn that v5 exists; recording v4 is the point.
    warnings.filterwarnings("ignore", message=".*is out of date")
    if len(sys.argv) != 2:
        sys.exit(__doc__)
    out = Path(sys.argv[1])
    out.mkdir(parents=True, exist_ok=True)
    for index, family in enumerate(FAMILIES):
        for version in ("v4", "v5"):
            env_id = f"{family}-{version}"
            fixture = record(env_id, seed=index)
            path = out / f"{env_id}.json"
            tmp = path.with_suffix(".json.tmp")
            tmp.write_text(json.dumps(fixture, separators=(",", ":")) + "\n")
            tmp.replace(path)
            first = next((i for i, s in enumerate(fixture["steps"]) if s["terminated"]), None)
            print(f"{env_id}: {STEPS} steps, first termination at step {first}", file=sys.stderr)


if __name__ == "__main__":
    main()
