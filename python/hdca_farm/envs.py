"""Building and describing the environments Python workers run.

An environment id is a registered Gymnasium id (``LunarLanderContinuous-v3``) or ``module:Class``
for a user's own ``gymnasium.Env`` subclass (imported, then constructed without arguments). The
run knows such a task as ``gym:<id>``; the native MuJoCo tasks keep their names (``Hopper``) and
map to their Gymnasium ids (``Hopper-v5``).
"""

import importlib
import json
import os
import sys
from typing import Any, Optional

import numpy as np


def task_kwargs(doc: Optional[dict]) -> dict:
    """A native task's constructor arguments as the run description carries them (farm.json
    ``task_kwargs``, written by Rust from the run's ``[task]`` table: only those that differ
    from Gymnasium's defaults) turned into ``gymnasium.make`` keywords: a pair becomes a tuple,
    and an infinite end, written ``"inf"`` / ``"-inf"`` (JSON has no infinity), a float."""

    def value(v):
        if isinstance(v, list):
            return tuple(float(x) if isinstance(x, str) else x for x in v)
        return v

    return {k: value(v) for k, v in (doc or {}).items()}


def make(env_id: str, kwargs: Optional[dict] = None) -> Any:
    """Build ``env_id``; ``kwargs`` (Gymnasium keywords, see :func:`task_kwargs`) go to
    ``gymnasium.make``."""
    import gymnasium as gym

    if ":" in env_id and env_id not in gym.registry:
        module, _, cls = env_id.partition(":")
        try:
            obj = getattr(importlib.import_module(module), cls)
        except (ImportError, AttributeError) as e:
            raise ValueError(f"cannot import environment class {env_id!r}: {e}") from e
        return obj()
    if env_id not in gym.registry:
        raise ValueError(f"{env_id!r} is neither a registered Gymnasium id nor module:Class")
    return gym.make(env_id, **(kwargs or {}))


def describe(env: Any) -> dict:
    """Sizes, action bounds and step limit of ``env``; only flat Box spaces are supported."""
    from gymnasium import spaces

    obs, act = env.observation_space, env.action_space
    if not isinstance(act, spaces.Box) or len(act.shape) != 1:
        raise ValueError(f"the action space must be a 1-D Box (continuous actions), not {act}")
    if not isinstance(obs, spaces.Box) or len(obs.shape) != 1:
        raise ValueError(f"the observation space must be a 1-D Box, not {obs}")
    spec = getattr(env, "spec", None)
    bound = lambda xs: [float(x) if np.isfinite(x) else None for x in np.asarray(xs, dtype=np.float64)]  # noqa: E731
    return {
        "obs_dim": int(obs.shape[0]),
        "act_dim": int(act.shape[0]),
        "act_low": bound(act.low),
        "act_high": bound(act.high),
        "max_steps": int(spec.max_episode_steps) if spec is not None and spec.max_episode_steps else None,
        "reward_threshold": float(spec.reward_threshold) if spec is not None and spec.reward_threshold else None,
    }


def reference_hash(env: Any, d: dict, arch: dict) -> int:
    """The reference rollouts of ``env`` (described by ``d``): two episodes, seeds 11 and 12, of
    a fixed ``arch`` policy that moves every action, their returns' bits and step counts hashed
    (FNV-1a, as crates/hdca-remote/src/reference.rs hashes a native task's). A host agent and its
    head compare them: another Gymnasium, NumPy or environment code gives other bits, and would
    train another policy from the same seeds."""
    import struct

    from .policy import Policy
    from .rollout import run_episode

    policy = Policy(arch, d["obs_dim"], d["act_dim"], d["act_low"], d["act_high"])
    params = np.array([0.05 * (((i * 7919) % 13) - 6.0) / 6.0 for i in range(policy.num_params())])
    views = policy.views(params)
    h = 0xCBF29CE484222325
    for seed in (11, 12):
        ret, steps = run_episode(env, policy, views, None, seed, max_steps=d["max_steps"] or 1000)
        for x in (struct.unpack("<Q", struct.pack("<d", ret))[0], steps):
            for b in x.to_bytes(8, "little"):
                h = ((h ^ b) * 0x100000001B3) & 0xFFFFFFFFFFFFFFFF
    return h


def probe_main(argv):
    """``python -m hdca_farm.probe ID [--reference ARCH_JSON]``: print the description as JSON
    (the supervisor reads it); with ``--reference``, also the reference rollouts' hash of an
    ``ARCH_JSON`` policy (farm.json's ``arch``), as ``"reference"``, a hex string.

    Stdout carries that JSON line only: whatever the environment prints while it is imported,
    made or closed (Python's print() or a C library's own writes to file descriptor 1) goes to
    stderr instead."""
    if len(argv) not in (1, 3) or (len(argv) == 3 and argv[1] != "--reference"):
        print("usage: python -m hdca_farm.probe ENV_ID [--reference ARCH_JSON]", file=sys.stderr)
        return 2
    sys.stdout.flush()
    out = os.fdopen(os.dup(1), "w")
    os.dup2(2, 1)  # fd 1 is stderr now; sys.stdout writes to fd 1
    try:
        env = make(argv[0])
        d = describe(env)
        if len(argv) == 3:
            d["reference"] = f"{reference_hash(env, d, json.loads(argv[2])):016x}"
        env.close()
    except Exception as e:  # noqa: BLE001 - any failure is reported to the user as is
        print(f"{argv[0]}: {type(e).__name__}: {e}", file=sys.stderr)
        return 2
    finally:
        sys.stdout.flush()
    out.write(json.dumps(d) + "\n")
    out.flush()
    return 0
