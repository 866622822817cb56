"""Python workers for hdca-farm.

A worker attaches to a running supervisor over iceoryx2 and evaluates jobs (policy
perturbations and rollout seeds) on a Gymnasium environment, speaking the same protocol as the
Rust workers (crates/hdca-proto). Start one with ``python -m hdca_farm.worker --run RUN_DIR``.

Modules: ``proto`` (messages, byte for byte the Rust ones), ``policy`` (the numpy forward pass
of the policy file), ``envs`` (building and describing environments), ``worker`` (the loop).
"""

__version__ = "0.1.0"
