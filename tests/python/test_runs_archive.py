"""Tests of scripts/runs_archive.py (stdlib only): a finished run saved to the archive and restored
into an empty runs/ reads back the same in the study report; local runs are never overwritten."""

import importlib.util
import json
import pathlib
import sys
import tempfile
import unittest

ROOT = pathlib.Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "scripts"))
_spec = importlib.util.spec_from_file_location("runs_archive", ROOT / "scripts" / "runs_archive.py")
runs_archive = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(runs_archive)
_spec = importlib.util.spec_from_file_location("study", ROOT / "scripts" / "study.py")
study = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(study)

METRICS = [
    {"iteration": 0, "env_steps": 1000, "elapsed_s": 1.5, "mean": 10.0, "std": 2.0, "mean_minus_std": 8.0,
     "accepted": True, "best_mean": 12.0, "verified": None, "rollouts_per_s": 3.2, "workers": {"ready": 2}},
    {"iteration": 1, "env_steps": 2000, "elapsed_s": 3.0, "mean": 5.0, "std": 1.0, "mean_minus_std": 4.0,
     "accepted": False, "best_mean": 6.0, "verified": None, "rollouts_per_s": 3.1, "workers": {"ready": 2}},
]


class Archive(unittest.TestCase):
    def setUp(self):
        self.tmp = tempfile.TemporaryDirectory()
        base = pathlib.Path(self.tmp.name)
        self.saved = (runs_archive.ROOT, runs_archive.RUNS, runs_archive.ARCHIVE)
        runs_archive.ROOT, runs_archive.RUNS, runs_archive.ARCHIVE = base, base / "runs", base / "docs" / "runs"
        self.run = base / "runs" / "study" / "plan" / "Hopper" / "v" / "seed1"
        self.run.mkdir(parents=True)
        (self.run / "status.json").write_text(json.dumps({"state": "finished", "env_steps": 2000, "verified": None}))
        (self.run / "config.toml").write_text('task = "Hopper"\n[stop]\ntarget = 3120.0\n')
        (self.run / "policy.json").write_text('{"weights": [1.0, 2.0]}')
        lines = [json.dumps(m) for m in METRICS] + ['{"iteration": 2, "env_st']  # cut short by a crash
        (self.run / "metrics.jsonl").write_text("\n".join(lines) + "\n")
        (self.run / "checkpoints").mkdir()
        (self.run / "checkpoints" / "iter-000001.json").write_text("{}")
        (self.run / "curve.png").write_bytes(b"\x89PNG")

    def tearDown(self):
        runs_archive.ROOT, runs_archive.RUNS, runs_archive.ARCHIVE = self.saved
        self.tmp.cleanup()

    def test_save_keeps_what_reports_read_and_drops_the_rest(self):
        dest = runs_archive.save(self.run)
        self.assertEqual(dest, runs_archive.ARCHIVE / "study" / "plan" / "Hopper" / "v" / "seed1")
        names = sorted(p.name for p in dest.iterdir())
        self.assertEqual(names, ["archive.json", "config.toml", "metrics.jsonl", "policy.json", "status.json"])
        self.assertEqual((dest / "policy.json").read_bytes(), (self.run / "policy.json").read_bytes())
        kept = [json.loads(x) for x in (dest / "metrics.jsonl").read_text().splitlines()]
        self.assertEqual(len(kept), 2)  # the cut-short line is dropped, as the readers drop it
        self.assertNotIn("rollouts_per_s", kept[0])
        self.assertNotIn("verified", kept[0])  # null
        self.assertEqual(kept[1], {k: METRICS[1][k] for k in ("iteration", "env_steps", "elapsed_s", "mean", "std",
                                                              "mean_minus_std", "accepted", "best_mean")})
        self.assertEqual(json.loads((dest / "archive.json").read_text())["format"], runs_archive.FORMAT)

    def test_restored_run_reads_back_the_same(self):
        before = study.read_run(self.run, 1)
        runs_archive.save(self.run)
        other = pathlib.Path(self.tmp.name) / "fresh-runs"
        self.run.rename(other)  # a new checkout: runs/ lacks the run
        self.assertEqual(runs_archive.restore(runs_archive.RUNS / "study" / "plan"), 1)
        after = study.read_run(self.run, 1)
        self.assertTrue(after.done)
        self.assertEqual((after.status, after.target, after.env_steps), (before.status, before.target, before.env_steps))
        self.assertEqual([(m["env_steps"], m["mean"], m["accepted"], m["best_mean"]) for m in after.metrics],
                         [(m["env_steps"], m["mean"], m["accepted"], m["best_mean"]) for m in before.metrics])
        self.assertEqual(study.regress_counts(after), study.regress_counts(before))
        self.assertEqual(runs_archive.restore(runs_archive.RUNS / "study" / "plan"), 0)  # already here

    def test_local_runs_are_never_overwritten(self):
        runs_archive.save(self.run)
        (self.run / "status.json").write_text(json.dumps({"state": "running"}))
        log = pathlib.Path(self.tmp.name) / "log.txt"
        with open(log, "w") as f:
            self.assertEqual(runs_archive.restore(runs_archive.RUNS / "study", log=f), 0)
        self.assertEqual(json.loads((self.run / "status.json").read_text())["state"], "running")
        self.assertIn("exists here unfinished", log.read_text())

    def test_files_outside_run_folders_are_copied_as_is(self):
        overlay = self.run.parent / "overlay.toml"
        overlay.write_text("[hdca]\nalpha = 0.1\n")
        runs_archive.save(overlay)
        overlay.unlink()
        runs_archive.restore(runs_archive.RUNS / "study")
        self.assertEqual(overlay.read_text(), "[hdca]\nalpha = 0.1\n")

    def test_refusals_name_the_problem(self):
        (self.run / "status.json").write_text(json.dumps({"state": "running"}))
        with self.assertRaisesRegex(runs_archive.ArchiveError, "not a finished run"):
            runs_archive.save(self.run)
        with self.assertRaisesRegex(runs_archive.ArchiveError, "not below"):
            runs_archive.save(pathlib.Path(self.tmp.name))
        with self.assertRaisesRegex(runs_archive.ArchiveError, "runs/ itself"):
            runs_archive.save(runs_archive.RUNS)
        with self.assertRaisesRegex(runs_archive.ArchiveError, "does not exist"):
            runs_archive.save(runs_archive.RUNS / "nothing")


if __name__ == "__main__":
    unittest.main()
