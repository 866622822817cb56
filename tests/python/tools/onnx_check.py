"""Run an exported ONNX policy (hdca-farm export RUN --onnx FILE) with onnxruntime on recorded
observations and compare its actions with the recorded ones (hdca-farm's own forward pass).
Prints one JSON object: the rows compared and the largest absolute difference.

    python tests/python/tools/onnx_check.py MODEL.onnx OBS.f64 ACT.f64 OBS_DIM ACT_DIM

OBS.f64 and ACT.f64 are little-endian float64 arrays, row by row.
"""

import json
import sys

import numpy as np
import onnxruntime as ort


def main() -> None:
    model, obs_path, act_path, obs_dim, act_dim = sys.argv[1:6]
    obs = np.fromfile(obs_path, dtype="<f8").reshape(-1, int(obs_dim))
    expected = np.fromfile(act_path, dtype="<f8").reshape(-1, int(act_dim))
    session = ort.InferenceSession(model, providers=["CPUExecutionProvider"])
    (inp,), (out,) = session.get_inputs(), session.get_outputs()
    if (inp.name, out.name) != ("obs", "action") or inp.type != "tensor(double)":
        sys.exit(f"{model}: expected input obs and output action in float64, got {inp.name} {inp.type} -> {out.name}")
    actions = session.run(["action"], {"obs": obs})[0]
    print(json.dumps({
        "rows": len(obs),
        "max_abs_diff": float(np.max(np.abs(actions - expected))),
        "onnxruntime": ort.__version__,
    }))


if __name__ == "__main__":
    main()
