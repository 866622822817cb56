"""One episode of a policy on a Gymnasium environment: the loop both the worker and the
benchmark's plain loop run, so the benchmark compares like with like."""

from typing import Any, Callable, Optional

import numpy as np

from .draws import Stream
from .policy import Policy, RunningStats


# Reset noise of the native MuJoCo tasks (crates/hdca-tasks, MujocoTask::reset): qpos uniform in
# +-scale, qvel uniform in +-scale or scale * N(0, 1), drawn in that order from the seed's stream.
def native_reset(spec: Optional[dict]) -> Optional[Callable[[Any, int], np.ndarray]]:
    """A reset function giving the Rust task's initial state for a seed (so either kind of
    worker produces the same episode), from the run description's ``reset`` (``{"scale": s,
    "qvel": "uniform" | "normal"}``, written by Rust from the task's facts), or None for tasks
    without a Rust twin (``spec`` None)."""
    if spec is None:
        return None
    scale, qvel_normal = float(spec["scale"]), spec["qvel"] == "normal"

    def reset(env, seed):
        env.reset()  # gymnasium's bookkeeping (TimeLimit, order enforcing); its state is replaced
        u = env.unwrapped
        rng = Stream(seed)
        qpos = np.array([q + rng.uniform(-scale, scale) for q in u.init_qpos.tolist()])
        if qvel_normal:
            qvel = np.array([v + scale * rng.normal() for v in u.init_qvel.tolist()])
        else:
            qvel = np.array([v + rng.uniform(-scale, scale) for v in u.init_qvel.tolist()])
        u.set_state(qpos, qvel)
        return u._get_obs()

    return reset


def run_episode(
    env: Any,
    policy: Policy,
    views: tuple,
    norm: Optional[tuple],
    seed: int,
    *,
    stats: Optional[RunningStats] = None,
    max_steps: int,
    fault: Optional[str] = None,
    reset: Optional[Callable[[Any, int], np.ndarray]] = None,
) -> tuple[float, int]:
    """-> (return, steps). Every observation the policy sees (the first included) is pushed into
    ``stats`` when given, before normalisation, as the Rust rollout does. ``reset(env, seed)``
    replaces Gymnasium's own seeded reset (native tasks draw their reset noise like Rust)."""
    obs = reset(env, seed) if reset is not None else env.reset(seed=seed)[0]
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
