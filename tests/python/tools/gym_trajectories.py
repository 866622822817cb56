"""Record Gymnasium MuJoCo v5 episodes for the Rust parity test (crates/hdca-tasks/tests/gym_parity.rs).

For each episode: gym.make(ID), reset(seed), record the initial qpos/qvel gymnasium drew, then
apply uniform random float64 actions (scaled by `scale`, so Hopper/Walker2d episodes of varied
length occur) until terminated or truncated, recording every observation, reward and flag.

    python gym_trajectories.py --task Hopper-v5 --episodes 3 --seed 1 --out traj.json
"""

import argparse
import json

import gymnasium as gym
import mujoco
import numpy as np


def record(task, episodes, seed, scales):
    env = gym.make(task)
    rng = np.random.default_rng(seed)
    low, high = env.action_space.low.astype(np.float64), env.action_space.high.astype(np.float64)
    out = []
    for ep in range(episodes):
        obs, _ = env.reset(seed=seed * 1000 + ep)
        data = env.unwrapped.data
        scale = scales[ep % len(scales)]
        episode = {
            "qpos": data.qpos.tolist(),
            "qvel": data.qvel.tolist(),
            "obs0": obs.tolist(),
            "actions": [],
            "obs": [],
            "rewards": [],
            "terminated": [],
            "truncated": [],
        }
        while True:
            action = scale * rng.uniform(low, high)
            obs, reward, terminated, truncated, _ = env.step(action)
            episode["actions"].append(action.tolist())
            episode["obs"].append(obs.tolist())
            episode["rewards"].append(float(reward))
            episode["terminated"].append(bool(terminated))
            episode["truncated"].append(bool(truncated))
            if terminated or truncated:
                break
        out.append(episode)
    return {"task": task, "gymnasium": gym.__version__, "mujoco": mujoco.__version__, "episodes": out}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--task", required=True)
    ap.add_argument("--episodes", type=int, default=3)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--scales", default="1.0,0.3,0.05")
    ap.add_argument("--out", required=True)
    a = ap.parse_args()
    doc = record(a.task, a.episodes, a.seed, [float(s) for s in a.scales.split(",")])
    with open(a.out, "w") as f:
        json.dump(doc, f)


if __name__ == "__main__":
    main()
