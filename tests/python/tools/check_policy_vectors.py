"""Check the policy test vectors with numpy, using the README's policy-file code verbatim in spirit:
normalise, apply the layers (tanh between them), clip. Exits non-zero on any mismatch above 1e-12.

    python tests/python/tools/check_policy_vectors.py tests/data/policy_vectors.json
"""

import json
import sys

import numpy as np


def act(d, obs):
    x = np.asarray(obs, dtype=np.float64)
    if d["obs_norm"]:
        x = (x - np.array(d["obs_norm"]["mean"])) / np.array(d["obs_norm"]["std"])
    for i, layer in enumerate(d["layers"]):
        x = np.array(layer["weight"]) @ x + (np.array(layer["bias"]) if layer["bias"] is not None else 0.0)
        if i < len(d["layers"]) - 1:
            x = np.tanh(x)
    return np.clip(x, d["action_low"], d["action_high"])


def main(path):
    doc = json.load(open(path))
    worst = 0.0
    for case in doc["cases"]:
        for obs, want in zip(case["observations"], case["actions"]):
            got = act(case["policy"], obs)
            err = float(np.max(np.abs(got - np.asarray(want))))
            worst = max(worst, err)
            if err > 1e-12:
                print(f"{case['name']}: numpy {got.tolist()} vs rust {want} (error {err:.3e})")
                sys.exit(1)
    print(f"{len(doc['cases'])} policies, worst |numpy - rust| = {worst:.3e}")


if __name__ == "__main__":
    main(sys.argv[1])
