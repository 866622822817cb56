"""Python side of hdca-farm: the public API for trained policies and metrics, and the workers.

The API (``api``): ``load_policy(path)`` gives a callable numpy policy (``.obs_dim``,
``.act_dim``, ``.task``, ``.gym_id``, ``.reset(env, seed)``), ``eval_seeds(seed, episodes)`` the
episodes ``hdca-farm eval`` runs, ``read_metrics(run_dir)`` a run's iterations as dicts, and
``export_onnx(run_or_policy, out)`` the policy as an ONNX model (through ``hdca-farm export``).
``Farm(task, workers)`` is a live farm as an evaluator for any optimizer (``farm.evaluate(thetas,
seeds)``; python/hdca_farm/farm.py). See
python/examples/evaluate_in_gymnasium.py.

A worker attaches to a running supervisor over iceoryx2 and evaluates jobs (policy
perturbations and rollout seeds) on a Gymnasium environment, speaking the same protocol as the
Rust workers (crates/hdca-proto). Start one with ``python -m hdca_farm.worker --run RUN_DIR``.

Modules: ``proto`` (messages, byte for byte the Rust ones), ``policy`` (the numpy forward pass
of the policy file), ``envs`` (building and describing environments), ``worker`` (the loop).
"""

from .api import LoadedPolicy, eval_seeds, export_onnx, load_policy, read_metrics
from .farm import Evaluation, Farm

__all__ = ["Evaluation", "Farm", "LoadedPolicy", "eval_seeds", "export_onnx", "load_policy", "read_metrics"]

__version__ = "0.1.0"
