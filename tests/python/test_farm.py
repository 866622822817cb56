"""hdca_farm.Farm (python/hdca_farm/farm.py, crates/hdca-py): a live farm of real worker
processes as a Python evaluator. Its results do not depend on the worker count, survive a worker
killed mid-evaluation, equal `hdca-farm eval`'s bytes for the same policy and seeds, and every bad
input raises with a message that names it, leaving nothing in /dev/shm.

Needs the native module (scripts/test builds it with cargo and puts it on PYTHONPATH; users run
`scripts/provision --python-api`; scripts/test sets HDCA_FARM_REQUIRE_NATIVE=1 so that its absence
fails) and an hdca-farm binary (the test build's
target/debug/hdca-farm, or $HDCA_FARM_BIN)."""

import json
import os
import pathlib
import subprocess
import sys
import tempfile
import time
import unittest

import hdca_farm
import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[2]
BINARY = os.environ.get("HDCA_FARM_BIN") or next(
    (str(p) for p in (ROOT / "target/debug/hdca-farm", ROOT / "target/release/hdca-farm") if p.is_file()), None
)
try:
    hdca_farm.farm._load_native()
    NATIVE = None
except ImportError as e:
    NATIVE = str(e)
    # scripts/test builds the module first: there a missing one is a failure, not a skip.
    if os.environ.get("HDCA_FARM_REQUIRE_NATIVE") == "1":
        raise


def shm_files(prefix: str) -> list:
    return [f for f in os.listdir("/dev/shm") if f.startswith(prefix)]


@unittest.skipIf(BINARY is None, "no hdca-farm binary built (scripts/test builds target/debug/hdca-farm first)")
@unittest.skipIf(NATIVE is not None, f"hdca_farm_native is not built ({NATIVE}): scripts/provision --python-api")
class FarmTest(unittest.TestCase):
    def farm(self, task="Hopper", workers=2, **kw) -> hdca_farm.Farm:
        return hdca_farm.Farm(task, workers, binary=BINARY, **kw)

    def thetas(self, n: int, dim: int, seed: int = 0, scale: float = 0.3) -> np.ndarray:
        return np.random.default_rng(seed).normal(size=(n, dim)) * scale

    def test_results_are_the_same_bytes_with_one_and_two_workers(self):
        seeds = hdca_farm.eval_seeds(3, 3)
        out = []
        for workers in (1, 2):
            with self.farm(workers=workers, normalize="update") as farm:
                th = self.thetas(6, farm.dim)
                a = farm.evaluate(th, seeds=seeds)
                b = farm.evaluate(th, seeds=np.array([seeds] * 6, dtype=np.uint64), rollouts=3)
                out.append((a.returns.tobytes(), a.steps.tobytes(), b.returns.tobytes(), farm.obs_stats["mean"].tobytes()))
                self.assertEqual(a.returns.shape, (6, 3))
                self.assertGreater(farm.obs_stats["count"], 0, "update merges the rollouts' statistics")
        self.assertEqual(out[0], out[1])

    def test_a_worker_killed_during_evaluate_changes_nothing(self):
        # HalfCheetah's episodes never end early: 48 policies × 2 rollouts take a few seconds, and
        # a worker is SIGKILLed 0.5 s in (by another process: evaluate holds the interpreter).
        seeds = hdca_farm.eval_seeds(1, 2)
        with self.farm("HalfCheetah", workers=2) as farm:
            th = self.thetas(48, farm.dim, seed=4)
            clean = farm.evaluate(th, seeds=seeds)
            victim = farm.worker_pids[0]
            killer = subprocess.Popen(["sh", "-c", f"sleep 0.5; kill -9 {victim}"])
            t = time.monotonic()
            hit = farm.evaluate(th, seeds=seeds)
            took = time.monotonic() - t
            killer.wait()
            self.assertGreater(took, 0.5, "the evaluation ended before the kill: make it longer")
            # The farm notices the dead worker when it next looks after its children (at the
            # latest in the next evaluation) and starts another in its slot.
            farm.evaluate(th[:2], seeds=seeds)
            self.assertGreaterEqual(farm.worker_restarts, 1)
            self.assertNotIn(victim, farm.worker_pids)
            self.assertEqual(clean.returns.tobytes(), hit.returns.tobytes())
            self.assertFalse(hit.failed.any())

    def test_evaluate_gives_hdca_farm_evals_bytes_and_writes_policies_eval_reads(self):
        with tempfile.TemporaryDirectory() as tmp:
            run = pathlib.Path(tmp) / "run"
            subprocess.run(
                [BINARY, "--log-level", "warn", "train", "--env", "Hopper", "--max-iterations", "3", "--candidates", "8",
                 "--run-dir", str(run)],
                check=True, capture_output=True,
            )
            evald = json.loads(subprocess.run(
                [BINARY, "eval", str(run), "--episodes", "10", "--seed", "0", "--json"],
                check=True, capture_output=True, text=True,
            ).stdout)
            with self.farm(normalize="frozen") as farm:
                theta = farm.load_policy(run)
                ev = farm.evaluate(theta[None, :], seeds=hdca_farm.eval_seeds(0, 10))
                self.assertEqual(ev.returns[0].tolist(), evald["returns"], "the farm and eval differ")
                self.assertEqual(ev.steps[0].tolist(), evald["steps"])
                # And back: a policy file the farm writes is read by eval, to the same returns.
                written = farm.write_policy(theta, pathlib.Path(tmp) / "again.json")
            again = json.loads(subprocess.run(
                [BINARY, "eval", "--env", "Hopper", "--policy", str(written), "--episodes", "10", "--json"],
                check=True, capture_output=True, text=True,
            ).stdout)
            self.assertEqual(again["returns"], evald["returns"])

    def test_shaped_returns_subtract_the_shift_per_step(self):
        with self.farm(workers=1) as farm:
            ev = farm.evaluate(self.thetas(2, farm.dim), seeds=[5, 6], shift_per_step=1.0)
            np.testing.assert_array_equal(ev.shaped, ev.returns - ev.steps)
            self.assertEqual(ev.env_steps, int(ev.steps.sum()))

    def test_bad_inputs_raise_by_name_and_leave_no_shared_memory(self):
        with self.assertRaisesRegex(ValueError, "unknown task.*Hoppper"):
            self.farm("Hoppper")
        with self.assertRaisesRegex(ValueError, "policy must be"):
            self.farm(policy="cnn")
        with self.assertRaisesRegex(ValueError, "normalize must be"):
            self.farm(normalize="sometimes")
        with self.assertRaisesRegex(ValueError, "workers"):
            self.farm(workers=0)
        farm = self.farm(workers=1)
        prefix = farm.shm_prefix
        self.assertTrue(shm_files(prefix), "a live farm has its files in /dev/shm")
        th = self.thetas(3, farm.dim)
        with self.assertRaisesRegex(ValueError, rf"shape \(n, {farm.dim}\)"):
            farm.evaluate(th[:, :-1], seeds=[1, 2])
        with self.assertRaisesRegex(ValueError, "2-D"):
            farm.evaluate(th[0], seeds=[1, 2])
        bad = th.copy()
        bad[2, 7] = np.nan
        with self.assertRaisesRegex(ValueError, r"thetas\[2, 7\] is nan"):
            farm.evaluate(bad, seeds=[1, 2])
        bad[2, 7] = np.inf
        with self.assertRaisesRegex(ValueError, r"thetas\[2, 7\] is inf"):
            farm.evaluate(bad, seeds=[1, 2])
        with self.assertRaisesRegex(ValueError, "seeds must have shape"):
            farm.evaluate(th, seeds=[[1, 2]] * 2)
        with self.assertRaisesRegex(ValueError, r"\[0, 2\*\*64\)"):
            farm.evaluate(th, seeds=[-1, 2])
        with self.assertRaisesRegex(TypeError, "seeds must be integers"):
            farm.evaluate(th, seeds=[1.5, 2])
        with self.assertRaisesRegex(ValueError, "rollouts = 3"):
            farm.evaluate(th, seeds=[1, 2], rollouts=3)
        with self.assertRaisesRegex(ValueError, "normalize is \"off\""):
            farm.set_obs_stats([0.0] * farm.obs_dim, [1.0] * farm.obs_dim, 10)
        # The farm still works after every refusal.
        self.assertEqual(farm.evaluate(th, seeds=[1, 2]).returns.shape, (3, 2))
        farm.close()
        farm.close()  # idempotent
        self.assertEqual(shm_files(prefix), [], "a closed farm leaves nothing in /dev/shm")
        with self.assertRaisesRegex(RuntimeError, "the farm is closed"):
            farm.evaluate(th, seeds=[1, 2])

    def test_task_kwargs_reach_the_workers_and_the_policy_file(self):
        with tempfile.TemporaryDirectory() as tmp:
            kw = {"ctrl_cost_weight": 0.5}
            th = self.thetas(2, 33, seed=9)
            with self.farm(workers=1) as plain, self.farm(workers=1, task_kwargs=kw) as changed:
                a = plain.evaluate(th, seeds=[1]).returns
                b = changed.evaluate(th, seeds=[1]).returns
                path = changed.write_policy(th[0], pathlib.Path(tmp) / "kw.json")
            self.assertFalse(np.array_equal(a, b), "a control cost weight of 0.5 changes the returns")
            doc = json.loads(path.read_text())
            self.assertEqual(doc["task_options"]["kwargs"], kw)
            with self.assertRaisesRegex(ValueError, "no_such_argument"):
                self.farm(workers=1, task_kwargs={"no_such_argument": 1})

    def test_the_pycma_example_ends_in_a_policy_file_that_eval_reads(self):
        with tempfile.TemporaryDirectory() as tmp:
            out = pathlib.Path(tmp) / "cma.json"
            env = dict(os.environ, HDCA_FARM_BIN=BINARY)
            done = subprocess.run(
                [sys.executable, str(ROOT / "python/examples/cmaes_with_pycma.py"), "--workers", "2",
                 "--budget", "20000", "--out", str(out)],
                check=True, capture_output=True, text=True, env=env,
            )
            said = float(done.stdout.strip().splitlines()[-1].split(": ")[1].split(" over")[0])
            evald = json.loads(subprocess.run(
                [BINARY, "eval", "--env", "Hopper", "--policy", str(out), "--episodes", "10", "--json"],
                check=True, capture_output=True, text=True,
            ).stdout)
            self.assertAlmostEqual(evald["mean"], said, places=1)


if __name__ == "__main__":
    unittest.main()
