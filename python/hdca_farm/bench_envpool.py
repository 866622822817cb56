"""The benchmark's EnvPool side: EnvPool's own C++ MuJoCo task stepping a policy file's policy.

``python -m hdca_farm.bench_envpool --env Ant-v5 --policy FILE --threads K --envs E --steps N``
steps ``E`` environments in one synchronous EnvPool (``batch_size = E`` on ``K`` threads, the
configuration EnvPool's own benchmarks use) with actions from the policy file (the numpy
forward pass of ``policy``, one matrix product for the whole batch) until ``N`` env steps are
done, and prints ``{"steps": N, "secs": T}``. The farm's benchmark runs it in a separate venv
with ``envpool`` installed (scripts/bench --envpool), so this module imports only numpy and
``envpool``.

Steps are counted as the farm counts them: physics steps of an episode. EnvPool's step call
that resets a finished environment (``elapsed_step == 0`` in its info) is not counted.
"""

import argparse
import json
import time

import numpy as np

from .policy import Policy


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m hdca_farm.bench_envpool")
    ap.add_argument("--env", required=True, help="EnvPool task id, e.g. Ant-v5")
    ap.add_argument("--policy", required=True)
    ap.add_argument("--threads", type=int, required=True)
    ap.add_argument("--envs", type=int, required=True)
    ap.add_argument("--steps", type=int, required=True)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    import envpool  # only in the benchmark's own venv, so imported here

    with open(args.policy) as f:
        policy, params, norm = Policy.from_file(json.load(f))
    if policy.kind != "linear" or norm is not None:
        raise SystemExit("bench_envpool: only a linear policy without normalisation is supported")
    w, b = policy.views(params)
    env = envpool.make(
        args.env, env_type="gymnasium", num_envs=args.envs, batch_size=args.envs, num_threads=args.threads, seed=args.seed
    )
    if env.observation_space.shape != (policy.obs_dim,) or env.action_space.shape != (policy.act_dim,):
        raise SystemExit(
            f"bench_envpool: {args.env} has observations {env.observation_space.shape} and actions "
            f"{env.action_space.shape}; the policy file has {policy.obs_dim} and {policy.act_dim}"
        )
    obs, _ = env.reset()
    steps = 0
    start = time.perf_counter()
    while steps < args.steps:
        y = obs @ w.T
        if b is not None:
            y = y + b
        obs, _, _, _, info = env.step(np.clip(y, policy.low, policy.high))
        steps += int(np.count_nonzero(info["elapsed_step"]))
    print(json.dumps({"steps": steps, "secs": time.perf_counter() - start}))


if __name__ == "__main__":
    main()
