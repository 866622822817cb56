"""One episode of a policy on a Gymnasium environment: the loop both the worker and the
benchmark's plain loop run, so the benchmark compares like with like."""

import numpy as np


def run_episode(env, policy, views, norm, seed, stats, max_steps, fault=None):
    """-> (return, steps). Every observation the policy sees (the first included) is pushed into
    ``stats`` when given, before normalisation, as the Rust rollout does."""
    obs, _ = env.reset(seed=seed)
    ret, steps = 0.0, 0
    while True:
        obs = np.asarray(obs, dtype=np.float64)
        if stats is not None:
            stats.push(obs)
        if fault == "raise" and steps == 5:
            raise RuntimeError("injected fault: the environment raised inside step()")
        obs, r, terminated, truncated, _ = env.step(policy.act(views, norm, obs))
        ret += float(r)
        steps += 1
        if terminated or truncated or steps >= max_steps:
            return ret, steps
