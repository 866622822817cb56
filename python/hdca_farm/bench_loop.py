"""The benchmark's baseline: a plain single-process Gymnasium loop, no IPC.

``python -m hdca_farm.bench_loop --env ID --policy FILE --seconds S --offset K`` runs episodes
of the policy file's policy (the same forward pass and episode loop as the worker, 4 episodes
per "job" like the farm's jobs) for S seconds and prints ``{"steps": N, "secs": T}``.
"""

import argparse
import json
import time

from .envs import make
from .policy import Policy
from .rollout import run_episode


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m hdca_farm.bench_loop")
    ap.add_argument("--env", required=True)
    ap.add_argument("--policy", required=True)
    ap.add_argument("--seconds", type=float, required=True)
    ap.add_argument("--offset", type=int, default=0)
    ap.add_argument("--max-steps", type=int, default=1000)
    args = ap.parse_args(argv)
    with open(args.policy) as f:
        policy, params, norm = Policy.from_file(json.load(f))
    env = make(args.env)
    views = policy.views(params)
    steps, episode = 0, 0
    start = time.perf_counter()
    while time.perf_counter() - start < args.seconds:
        for _ in range(4):
            _, n = run_episode(env, policy, views, norm, args.offset * 10**9 + episode, max_steps=args.max_steps)
            steps += n
            episode += 1
    print(json.dumps({"steps": steps, "secs": time.perf_counter() - start}))


if __name__ == "__main__":
    main()
