"""The public Python API (python/hdca_farm/api.py): load_policy, eval_seeds, read_metrics,
export_onnx. The
end-to-end check that the example gets `hdca-farm eval`'s returns bit for bit is in
crates/hdca-cli/tests/it/results.rs."""

import json
import os
import pathlib
import tempfile
import unittest

import hdca_farm
import numpy as np
from hdca_farm.draws import derive

LUNAR = "gym:LunarLanderContinuous-v3"
ROOT = pathlib.Path(__file__).resolve().parents[2]
# The binary export_onnx runs: $HDCA_FARM_BIN, else the build scripts/test has just made.
BINARY = os.environ.get("HDCA_FARM_BIN") or next(
    (str(p) for p in (ROOT / "target/debug/hdca-farm", ROOT / "target/release/hdca-farm") if p.is_file()), None
)


def policy_doc(task: str, obs: int, act: int, norm: bool = False) -> dict:
    w = (np.arange(obs * act, dtype=float).reshape(act, obs) / 100.0).tolist()
    return {
        "format": "hdca-farm-policy",
        "version": 1,
        "task": task,
        "architecture": {"kind": "linear", "bias": False},
        "obs_dim": obs,
        "act_dim": act,
        "layers": [{"weight": w, "bias": None}],
        "obs_norm": {"mean": [0.5] * obs, "std": [2.0] * obs, "count": 10} if norm else None,
        "action_low": [-1.0] * act,
        "action_high": [1.0] * act,
    }


class Api(unittest.TestCase):
    def setUp(self):
        self.tmp = tempfile.TemporaryDirectory()
        self.dir = pathlib.Path(self.tmp.name)

    def tearDown(self):
        self.tmp.cleanup()

    def write(self, name, doc):
        p = self.dir / name
        p.write_text(doc if isinstance(doc, str) else json.dumps(doc))
        return p

    def test_load_policy_from_file_or_run_dir(self):
        doc = policy_doc("Swimmer", 8, 2, norm=True)
        p = self.write("policy.json", doc)
        for where in (p, self.dir, str(p)):
            pol = hdca_farm.load_policy(where)
            self.assertEqual((pol.task, pol.gym_id, pol.obs_dim, pol.act_dim), ("Swimmer", "Swimmer-v5", 8, 2))
        obs = np.linspace(-1, 1, 8)
        w = np.asarray(doc["layers"][0]["weight"])
        np.testing.assert_allclose(pol(obs), np.clip(w @ ((obs - 0.5) / 2.0), -1, 1), rtol=0, atol=1e-15)
        self.assertIn("Swimmer", repr(pol))
        with self.assertRaisesRegex(ValueError, r"shape \(3,\); this policy takes \(8,\)"):
            pol(np.zeros(3))

    def test_bad_policy_files_are_named(self):
        cases = {
            "missing.json": (None, "cannot read the policy file"),
            "text.json": ("{nope", "not JSON"),
            "other.json": ({"format": "something"}, "not an hdca-farm policy file"),
            "task.json": (policy_doc("NoSuchTask", 2, 1), "unknown task 'NoSuchTask'"),
            "short.json": ({k: v for k, v in policy_doc("Hopper", 11, 3).items() if k != "layers"}, "malformed"),
        }
        for name, (doc, needle) in cases.items():
            p = self.dir / name if doc is None else self.write(name, doc)
            with self.assertRaises(ValueError) as ctx:
                hdca_farm.load_policy(p)
            self.assertIn(needle, str(ctx.exception))
            self.assertIn(name, str(ctx.exception))

    def test_eval_seeds_are_evals(self):
        self.assertEqual(hdca_farm.eval_seeds(4, 3), [derive(4, [5, e]) for e in range(3)])
        self.assertEqual(hdca_farm.eval_seeds(0, 0), [])
        with self.assertRaises(ValueError):
            hdca_farm.eval_seeds(0, -1)

    def test_gym_tasks_reset_as_gymnasium_does(self):
        import gymnasium as gym

        pol = hdca_farm.load_policy(self.write("lunar.json", policy_doc(LUNAR, 8, 2)))
        self.assertEqual(pol.gym_id, "LunarLanderContinuous-v3")
        env = gym.make(pol.gym_id)
        try:
            a = pol.reset(env, 11)
            b = env.reset(seed=11)[0]
            np.testing.assert_array_equal(a, b)
        finally:
            env.close()

    def test_read_metrics(self):
        rows = [{"iteration": i, "mean": float(i)} for i in range(3)]
        text = "".join(json.dumps(r) + "\n" for r in rows)
        (self.dir / "metrics.jsonl").write_text(text + '{"iteration": 3, "me')  # cut short by a crash
        self.assertEqual(hdca_farm.read_metrics(self.dir), rows)
        (self.dir / "metrics.jsonl").write_text("[1]\n" + text)
        with self.assertRaisesRegex(ValueError, r"metrics.jsonl:1: not a metrics line"):
            hdca_farm.read_metrics(self.dir)
        (self.dir / "metrics.jsonl").write_text(text.replace('"mean": 1.0', "oops"))
        with self.assertRaisesRegex(ValueError, r"metrics.jsonl:2"):
            hdca_farm.read_metrics(self.dir)
        with self.assertRaisesRegex(ValueError, "cannot read"):
            hdca_farm.read_metrics(self.dir / "nope")


if __name__ == "__main__":
    unittest.main()


class MetricsKeys(unittest.TestCase):
    """tests/data/metrics_keys.json is written from the Rust struct of a metrics.jsonl line
    (crates/hdca-run/src/metrics.rs); docs/formats.md must document every one of its keys."""

    def test_every_key_rust_writes_is_documented(self):
        root = pathlib.Path(__file__).resolve().parents[2]
        keys = json.loads((root / "tests/data/metrics_keys.json").read_text())["keys"]
        doc = (root / "docs/formats.md").read_text()
        table = doc[doc.index("## metrics.jsonl") :].split("\n## ")[0]
        missing = [k for k in keys if f"`{k}`" not in table]
        self.assertEqual(missing, [], "keys of metrics.jsonl that docs/formats.md does not document")


@unittest.skipIf(BINARY is None, "no hdca-farm binary built (scripts/test builds target/debug/hdca-farm first)")
class ExportOnnx(unittest.TestCase):
    def test_the_onnx_model_computes_the_numpy_policy(self):
        import onnxruntime as ort

        with tempfile.TemporaryDirectory() as tmp:
            doc = policy_doc("Hopper", 11, 3, norm=True)
            (pathlib.Path(tmp) / "p.json").write_text(json.dumps(doc))
            out = hdca_farm.export_onnx(pathlib.Path(tmp) / "p.json", pathlib.Path(tmp) / "p.onnx", binary=BINARY)
            obs = np.random.default_rng(1).normal(size=(500, 11)) * 5
            actions = ort.InferenceSession(str(out)).run(None, {"obs": obs})[0]
            policy = hdca_farm.load_policy(pathlib.Path(tmp) / "p.json")
            expected = np.stack([policy(o) for o in obs])
            self.assertLess(np.max(np.abs(actions - expected)), 1e-12)
            self.assertTrue(np.any(np.abs(expected) == 1.0), "some actions are clipped")

    def test_a_refusal_raises_with_the_binarys_message(self):
        with tempfile.TemporaryDirectory() as tmp:
            bad = pathlib.Path(tmp) / "bad.json"
            bad.write_text("{}")
            with self.assertRaisesRegex(ValueError, "bad.json"):
                hdca_farm.export_onnx(bad, pathlib.Path(tmp) / "x.onnx", binary=BINARY)
