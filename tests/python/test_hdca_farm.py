"""Unit tests of the Python worker package (python/hdca_farm), run by scripts/test:

    .deps/venv/bin/python -m unittest discover -s tests/python -p 'test_*.py'

The policy test vectors are the ones crates/hdca-policy/tests/vectors.rs writes and checks bit
for bit in Rust; here the worker's numpy forward pass must agree to 1e-12.
"""

import ctypes
import json
import os
import unittest

import numpy as np
from hdca_farm import proto
from hdca_farm.draws import Stream, dense_noise, derive
from hdca_farm.policy import Policy, RunningStats

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


class PolicyVectors(unittest.TestCase):
    def test_numpy_forward_pass_matches_rust_to_1e12(self):
        with open(os.path.join(ROOT, "tests", "data", "policy_vectors.json")) as f:
            doc = json.load(f)
        kinds, worst = set(), 0.0
        for case in doc["cases"]:
            pol, params, norm = Policy.from_file(case["policy"])
            kinds.add((pol.kind, norm is not None))
            views = pol.views(params)
            for obs, want in zip(case["observations"], case["actions"]):
                got = pol.act(views, norm, np.asarray(obs, dtype=np.float64))
                err = float(np.max(np.abs(got - np.asarray(want))))
                worst = max(worst, err)
                self.assertLessEqual(err, 1e-12, f"{case['name']}: {got} vs {want}")
        # Both shapes, each with and without normalisation, are covered by the vectors.
        self.assertEqual(kinds, {("linear", False), ("linear", True), ("mlp", False), ("mlp", True)})
        print(f"\n{len(doc['cases'])} policies, worst |numpy - rust| = {worst:.3e}")

    def test_exact_forward_pass_is_rusts_bit_for_bit(self):
        with open(os.path.join(ROOT, "tests", "data", "policy_vectors.json")) as f:
            doc = json.load(f)
        for case in doc["cases"]:
            pol, params, norm = Policy.from_file(case["policy"], exact=True)
            views = pol.views(params)
            for obs, want in zip(case["observations"], case["actions"]):
                got = pol.act(views, norm, np.asarray(obs, dtype=np.float64))
                self.assertEqual(got.tolist(), want, case["name"])

    def test_views_see_in_place_perturbations(self):
        pol = Policy({"kind": "mlp", "hidden": 3}, 2, 1, [-5.0], [5.0])
        p = np.zeros(pol.num_params())
        views = pol.views(p)
        obs = np.array([0.3, -0.2])
        self.assertEqual(pol.act(views, None, obs)[0], 0.0)
        p[-1] = 0.25  # b2, changed in place as the worker perturbs a block
        self.assertEqual(pol.act(views, None, obs)[0], 0.25)

    def test_unbounded_actions_are_not_clipped(self):
        pol = Policy({"kind": "linear", "bias": False}, 1, 1, [None], [None])
        self.assertEqual(pol.act(pol.views(np.array([1e6])), None, np.array([2.0]))[0], 2e6)


class Protocol(unittest.TestCase):
    def test_headers_match_the_layout_file_rust_wrote(self):
        with open(os.path.join(ROOT, "tests", "data", "proto_layout.json")) as f:
            layout = json.load(f)
        for name in ("InHeader", "OutHeader"):
            cls, want = getattr(proto, name), layout[name]
            self.assertEqual(ctypes.sizeof(cls), want["size"], name)
            self.assertEqual(ctypes.alignment(cls), want["align"], name)
            self.assertEqual(cls.type_name(), want["type_name"])
            got = [{"name": f, "offset": getattr(cls, f).offset, "size": getattr(cls, f).size} for f, _ in cls._fields_]
            self.assertEqual(got, want["fields"], name)
        for task, code in layout["task_codes"].items():
            self.assertEqual(proto.task_code(task), code, task)

    def test_task_code_matches_rust(self):
        # The same value is asserted in crates/hdca-proto (header_sizes_are_stable).
        self.assertEqual(proto.task_code("gym:LunarLanderContinuous-v3"), 0x56188635)

    def test_text_round_trips(self):
        n, w = proto.encode_text("Traceback: ✓ übel")
        self.assertEqual(proto.decode_text(n, w), "Traceback: ✓ übel")

    def test_jobs_decode_and_bad_ones_are_named(self):
        h = proto.InHeader(n_block=2, n_seeds=1, job_id=7)
        words = np.array([3, 1, np.float64(0.25).view(np.uint64), np.float64(-1.5).view(np.uint64), 99], dtype=np.uint64)
        block, deltas, seeds, dense = proto.decode_job(h, words, 4)
        self.assertEqual(block.tolist(), [3, 1])
        self.assertEqual(deltas.tolist(), [0.25, -1.5])
        self.assertEqual((seeds, dense), ([99], None))
        with self.assertRaisesRegex(proto.DecodeError, "coordinate 3 of a 3-parameter"):
            proto.decode_job(h, words, 3)
        with self.assertRaisesRegex(proto.DecodeError, "4 words"):
            proto.decode_job(h, words[:4], 4)

    def test_result_layout(self):
        w = proto.encode_result([1.5, -2.0], [10, 20], (5, np.array([0.1]), np.array([0.2])))
        self.assertEqual(w.dtype, np.uint64)
        self.assertEqual(w[:2].view(np.float64).tolist(), [1.5, -2.0])
        self.assertEqual(w[2:5].tolist(), [10, 20, 5])
        self.assertEqual(w[5:].view(np.float64).tolist(), [0.1, 0.2])


class FaultGrammar(unittest.TestCase):
    """One grammar for HDCA_FARM_FAULT: the Python parser agrees with the Rust one on every case
    of tests/data/fault_rules.json (written by crates/hdca-farm/src/faults.rs)."""

    def test_the_python_parser_reads_the_rust_cases_alike(self):
        from hdca_farm.worker import parse_faults

        with open(os.path.join(ROOT, "tests", "data", "fault_rules.json")) as f:
            cases = json.load(f)["cases"]
        self.assertGreater(len(cases), 10)
        for case in cases:
            if case.get("error"):
                with self.assertRaises(ValueError, msg=case["spec"]):
                    parse_faults(case["spec"])
                continue
            got = []
            for kind, sel in parse_faults(case["spec"]):
                if sel[0] == "start":
                    got.append({"kind": kind, "selector": "start"})
                elif sel[0] == "iter":
                    got.append({"kind": kind, "selector": {"iter": sel[1], "req": sel[2]}})
                else:
                    got.append({"kind": kind, "selector": {sel[0]: sel[1]}})
            self.assertEqual(got, case["rules"], case["spec"])


class NamespaceRoot(unittest.TestCase):
    """The per-user namespace root, checked the way hdca_proto::ensure_iox_root checks it."""

    def setUp(self):
        import tempfile

        self.tmp = tempfile.mkdtemp()
        self.saved = os.environ.get("TMPDIR")
        os.environ["TMPDIR"] = self.tmp
        self.root = proto.iox_root()

    def tearDown(self):
        import shutil

        if self.saved is None:
            os.environ.pop("TMPDIR", None)
        else:
            os.environ["TMPDIR"] = self.saved
        shutil.rmtree(self.tmp, ignore_errors=True)

    def test_the_root_is_per_user_under_tmpdir(self):
        self.assertEqual(self.root, os.path.join(self.tmp, f"hdca-farm-{os.geteuid()}"))
        self.assertEqual(proto.namespace_dir("abc"), os.path.join(self.root, "abc"))
        self.assertIsNone(proto.check_iox_root(), "a missing root is fine (no run yet)")

    def test_a_private_root_of_ours_is_accepted(self):
        os.mkdir(self.root, 0o700)
        self.assertIsNone(proto.check_iox_root())

    def test_an_open_root_or_a_symlink_is_refused_by_name(self):
        os.mkdir(self.root, 0o700)
        os.chmod(self.root, 0o755)
        why = proto.check_iox_root()
        self.assertIn(self.root, why)
        self.assertIn("0755", why)
        os.rmdir(self.root)
        os.mkdir(self.root + ".real", 0o700)
        os.symlink(self.root + ".real", self.root)
        self.assertIn("not a directory", proto.check_iox_root())


class Draws(unittest.TestCase):
    """The port of hdca-core's streams against tests/data/draws_vectors.json, bit for bit."""

    @classmethod
    def setUpClass(cls):
        with open(os.path.join(ROOT, "tests", "data", "draws_vectors.json")) as f:
            cls.doc = json.load(f)

    def test_derive(self):
        self.assertEqual(derive(7, [3, 1, 2, 0]), self.doc["derive_7_3_1_2_0"])

    def test_streams_and_dense_noise(self):
        bits = lambda xs: np.asarray(xs, dtype=np.float64).view(np.uint64).tolist()  # noqa: E731
        for case in self.doc["cases"]:
            key = case["key"]
            s = Stream(key)
            self.assertEqual([s.next_u64() for _ in range(40)], case["next_u64"], key)
            self.assertEqual(bits([s.uniform(-0.1, 0.1) for _ in range(10)]), case["uniform_bits"], key)
            self.assertEqual(bits([s.normal() for _ in range(10)]), case["normal_bits"], key)
            self.assertEqual(bits(dense_noise(key, 0.02, False, 33)), case["gaussian_0.02_dim33_bits"], key)
            self.assertEqual(bits(dense_noise(key, 0.5, True, 16)), case["ball_0.5_dim16_bits"], key)


class Stats(unittest.TestCase):
    def test_welford_merge_gives_mean_and_variance(self):
        rng = np.random.default_rng(3)
        xs = rng.normal(size=(50, 4)) * 3 + 1
        total = RunningStats(4)
        for part in (xs[:17], xs[17:]):
            s = RunningStats(4)
            for x in part:
                s.push(x)
            total.merge(s)
        self.assertEqual(total.count, 50)
        np.testing.assert_allclose(total.mean, xs.mean(axis=0), rtol=0, atol=1e-12)
        np.testing.assert_allclose(total.m2 / 49, xs.var(axis=0, ddof=1), rtol=1e-12)


if __name__ == "__main__":
    unittest.main()


class ReferenceRollout(unittest.TestCase):
    """The reference rollouts a head and its host agents compare for a `gym:` task."""

    def setUp(self):
        from hdca_farm import envs

        self.envs = envs
        self.env = envs.make("Pendulum-v1")
        self.d = envs.describe(self.env)

    def tearDown(self):
        self.env.close()

    def test_the_same_env_gives_the_same_bits_and_another_policy_others(self):
        h = self.envs.reference_hash(self.env, self.d, {"kind": "linear", "bias": False})
        self.assertEqual(self.envs.reference_hash(self.env, self.d, {"kind": "linear", "bias": False}), h)
        self.assertNotEqual(self.envs.reference_hash(self.env, self.d, {"kind": "mlp", "hidden": 4}), h)
        self.assertTrue(0 <= h < 2**64)

    def test_the_probe_prints_it_as_hex(self):
        import contextlib
        import io
        import subprocess
        import sys

        out = subprocess.run([sys.executable, "-m", "hdca_farm.probe", "Pendulum-v1", "--reference", '{"kind": "linear", "bias": false}'],
                             capture_output=True, text=True, check=True).stdout
        doc = json.loads(out)
        self.assertEqual(int(doc["reference"], 16), self.envs.reference_hash(self.env, self.d, {"kind": "linear", "bias": False}))
        err = io.StringIO()
        with contextlib.redirect_stderr(err):
            self.assertEqual(self.envs.probe_main(["Pendulum-v1", "--referenc", "{}"]), 2)
        self.assertIn("usage", err.getvalue())
