"""Evaluate a trained hdca-farm policy in a plain Gymnasium loop.

    .deps/venv/bin/python python/examples/evaluate_in_gymnasium.py runs/swimmer --episodes 10 --seed 0

prints the same returns as ``hdca-farm eval runs/swimmer --episodes 10 --seed 0 --json``: the same
episodes (``eval_seeds``), started where hdca-farm starts them (``policy.reset``), with the same
actions. Add ``--json`` for one JSON object like eval's.
"""

import argparse
import json
import statistics

import hdca_farm


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("policy", help="a run directory or a policy file")
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()

    policy = hdca_farm.load_policy(args.policy)
    env = policy.make_env()  # the task it was trained on, its own [task] arguments included
    returns, steps = [], []
    for seed in hdca_farm.eval_seeds(args.seed, args.episodes):
        obs = policy.reset(env, seed)
        total, n, done = 0.0, 0, False
        while not done:
            obs, reward, terminated, truncated, _ = env.step(policy(obs))
            total += float(reward)
            n += 1
            done = terminated or truncated
        returns.append(total)
        steps.append(n)
    env.close()
    mean = statistics.fmean(returns)
    std = statistics.stdev(returns) if len(returns) > 1 else 0.0  # sample std, as eval reports
    if args.json:
        print(json.dumps({"task": policy.task, "episodes": args.episodes, "seed": args.seed, "mean": mean, "std": std,
                          "returns": returns, "steps": steps}))
    else:
        print(f"{policy.task} ({policy.gym_id}): {args.episodes} episodes, mean {mean:.3f} ± {std:.3f}")


if __name__ == "__main__":
    main()
