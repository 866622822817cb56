"""Tests of hdca_research.runs_archive (stdlib only): a finished run saved to its plan's archive file
and restored into an empty runs/ reads back the same in the study report; local runs are never
overwritten; a format-1 archive (one folder per run) packs into the same archive files."""

import json
import pathlib
import shutil
import tempfile
import unittest

from hdca_research import runs_archive, study

METRICS = [
    {"iteration": 0, "env_steps": 1000, "elapsed_s": 1.5, "mean": 10.0, "std": 2.0, "mean_minus_std": 8.0,
     "accepted": True, "best_mean": 12.0, "verified": None, "rollouts_per_s": 3.2, "workers": {"ready": 2}},
    {"iteration": 1, "env_steps": 2000, "elapsed_s": 3.0, "mean": 5.0, "std": 1.0, "mean_minus_std": 4.0,
     "accepted": False, "best_mean": 6.0, "verified": {"episodes": 100, "mean": 7.5}, "rollouts_per_s": 3.1},
]
# The run's files as hdca-farm writes them; the policy's exact bytes (indentation, no final newline).
POLICY = '{\n  "format": "hdca-farm-policy",\n  "layers": [{"weight": [[1.0, 2.0]], "bias": null}]\n}'
STATUS = '{\n  "state": "finished",\n  "env_steps": 2000,\n  "verified": null\n}\n'


class Archive(unittest.TestCase):
    def setUp(self):
        self.tmp = tempfile.TemporaryDirectory()
        self.base = base = pathlib.Path(self.tmp.name)
        self.saved = (runs_archive.ROOT, runs_archive.RUNS, runs_archive.ARCHIVE)
        runs_archive.ROOT, runs_archive.RUNS, runs_archive.ARCHIVE = base, base / "runs", base / "research" / "archive"
        self.file = runs_archive.ARCHIVE / "study" / "plan.jsonl"
        self.run = base / "runs" / "study" / "plan" / "Hopper" / "v" / "seed1"
        self.run.mkdir(parents=True)
        (self.run / "status.json").write_text(STATUS)
        (self.run / "config.toml").write_text('task = "Hopper"\n[stop]\ntarget = 3120.0\n')
        (self.run / "policy.json").write_text(POLICY)
        lines = [json.dumps(m) for m in METRICS] + ['{"iteration": 2, "env_st']  # cut short by a crash
        (self.run / "metrics.jsonl").write_text("\n".join(lines) + "\n")
        (self.run / "checkpoints").mkdir()
        (self.run / "checkpoints" / "iter-000001.json").write_text("{}")
        (self.run / "curve.png").write_bytes(b"\x89PNG")

    def tearDown(self):
        runs_archive.ROOT, runs_archive.RUNS, runs_archive.ARCHIVE = self.saved
        self.tmp.cleanup()

    def entries(self, f=None):
        return runs_archive.read_archive(f or self.file)[1]

    def test_saves_at_the_same_time_lose_no_entry(self):
        # The tasks of a Slurm job array save their runs to one archive file at once; each save
        # rewrites the whole file, so without the lock the last writer would drop the others' runs.
        import multiprocessing

        runs = []
        for seed in range(2, 10):
            d = self.run.parent / f"seed{seed}"
            shutil.copytree(self.run, d)
            runs.append(d)
        ctx = multiprocessing.get_context("fork")
        procs = [ctx.Process(target=runs_archive.save, args=(d,)) for d in runs]
        for p in procs:
            p.start()
        for p in procs:
            p.join()
            self.assertEqual(p.exitcode, 0)
        self.assertEqual(sorted(self.entries()), sorted(f"study/plan/Hopper/v/seed{s}" for s in range(2, 10)))

    def test_save_keeps_what_reports_read_and_drops_the_rest(self):
        f, changed = runs_archive.save(self.run)
        self.assertEqual((f, changed), (self.file, True))
        lines = f.read_text().splitlines()
        self.assertEqual(json.loads(lines[0])["format"], runs_archive.FORMAT)
        self.assertEqual(len(lines), 2)  # the header and the run: one line a run
        e = self.entries()["study/plan/Hopper/v/seed1"]
        self.assertEqual(sorted(e["files"]), ["config.toml", "policy.json", "status.json"])
        self.assertEqual(e["files"]["policy.json"], POLICY)  # the exact text
        self.assertEqual(e["files"]["status.json"], STATUS)
        self.assertEqual(e["metrics"]["keys"], list(runs_archive.METRIC_KEYS))
        rows = e["metrics"]["rows"]
        self.assertEqual(len(rows), 2)  # the cut-short line is dropped, as the readers drop it
        self.assertEqual(rows[0], [0, 1000, 1.5, 10.0, 8.0, True, 12.0])  # the trailing null left out
        self.assertEqual(rows[1][-1], {"episodes": 100, "mean": 7.5})
        self.assertIsNotNone(e["saved"])

    def test_restored_run_reads_back_the_same(self):
        before = study.read_run(self.run, 1)
        runs_archive.save(self.run)
        self.run.rename(self.base / "elsewhere")  # a new checkout: runs/ lacks the run
        self.assertEqual(runs_archive.restore(runs_archive.RUNS / "study" / "plan"), 1)
        self.assertEqual((self.run / "policy.json").read_text(), POLICY)
        self.assertEqual((self.run / "status.json").read_text(), STATUS)
        names = sorted(p.name for p in self.run.iterdir())
        self.assertEqual(names, ["archive.json", "config.toml", "metrics.jsonl", "policy.json", "status.json"])
        self.assertEqual(json.loads((self.run / "archive.json").read_text())["source"], "runs/study/plan/Hopper/v/seed1")
        after = study.read_run(self.run, 1)
        self.assertTrue(after.done)
        self.assertEqual((after.status, after.target, after.env_steps), (before.status, before.target, before.env_steps))
        keys = runs_archive.METRIC_KEYS
        self.assertEqual(after.metrics, [{k: m[k] for k in keys if m.get(k) is not None} for m in before.metrics])
        self.assertEqual(study.regress_counts(after), study.regress_counts(before))
        self.assertEqual(runs_archive.restore(runs_archive.RUNS / "study" / "plan"), 0)  # already here
        # Saving the restored run again changes nothing (not even the date it was saved).
        text = self.file.read_text()
        self.assertFalse(runs_archive.save(self.run)[1])
        self.assertEqual(self.file.read_text(), text)

    def test_a_variant_folder_restores_its_runs_only(self):
        other = self.run.parent.parent / "w" / "seed1"
        other.mkdir(parents=True)
        for name in ("status.json", "config.toml", "policy.json", "metrics.jsonl"):
            (other / name).write_bytes((self.run / name).read_bytes())
        runs_archive.save_paths([self.run, other])
        self.assertEqual(len(self.entries()), 2)
        self.run.rename(self.base / "a")
        other.rename(self.base / "b")
        self.assertEqual(runs_archive.restore(self.run.parent), 1)
        self.assertTrue(self.run.is_dir())
        self.assertFalse(other.exists())

    def test_local_runs_are_never_overwritten(self):
        runs_archive.save(self.run)
        (self.run / "status.json").write_text(json.dumps({"state": "running"}))
        log = self.base / "log.txt"
        with open(log, "w") as f:
            self.assertEqual(runs_archive.restore(runs_archive.RUNS / "study", log=f), 0)
        self.assertEqual(json.loads((self.run / "status.json").read_text())["state"], "running")
        self.assertIn("exists here unfinished", log.read_text())

    def test_missing_saves_only_what_the_archive_lacks(self):
        runs_archive.save(self.run)
        (self.run / "config.toml").write_text('task = "Hopper"\n[stop]\ntarget = 1.0\n')
        self.assertFalse(runs_archive.save(self.run, missing=True)[1])  # archived: kept as it is
        (self.run / "eval-100.json").write_text('{"mean": 3.0}')
        self.assertTrue(runs_archive.save(self.run, missing=True)[1])  # a file the archive lacks
        e = self.entries()["study/plan/Hopper/v/seed1"]
        self.assertEqual(e["files"]["eval-100.json"], '{"mean": 3.0}')
        self.assertIn("target = 1.0", e["files"]["config.toml"])  # the run as it is now, whole
        (self.run / "eval-100.json").write_text('{"mean": 4.0}')
        self.assertFalse(runs_archive.save(self.run, missing=True)[1])
        self.assertTrue(runs_archive.save(self.run)[1])  # without --missing: replaced
        self.assertEqual(self.entries()["study/plan/Hopper/v/seed1"]["files"]["eval-100.json"], '{"mean": 4.0}')

    def test_files_outside_run_folders_are_kept_as_is(self):
        overlay = self.run.parent / "overlay.toml"
        overlay.write_text("# Written by scripts/study\n[hdca]\nalpha = 0.1\n")
        runs_archive.save(overlay)
        overlay.unlink()
        runs_archive.restore(runs_archive.RUNS / "study")
        self.assertEqual(overlay.read_text(), "# Written by scripts/study\n[hdca]\nalpha = 0.1\n")

    def test_a_reproduction_has_one_file(self):
        rep = runs_archive.RUNS / "reproduction"
        run = rep / "Hopper-ars-seed1"
        rep.mkdir(parents=True)
        self.run.rename(run)
        (rep / "commands").mkdir()
        (rep / "commands" / "Hopper-ars-seed1.txt").write_text("hdca-farm start\n")
        f = runs_archive.save_paths([run, rep / "commands" / "Hopper-ars-seed1.txt"])[0][1]
        self.assertEqual(f, runs_archive.ARCHIVE / "reproduction.jsonl")
        self.assertEqual(sorted(self.entries(f)), ["reproduction/Hopper-ars-seed1", "reproduction/commands/Hopper-ars-seed1.txt"])

    def test_pack_converts_a_format_1_archive(self):
        old = self.base / "docs" / "runs"
        d = old / "study" / "plan" / "Hopper" / "v" / "seed1"
        d.mkdir(parents=True)
        for name in ("status.json", "config.toml", "policy.json"):
            (d / name).write_bytes((self.run / name).read_bytes())
        (d / "metrics.jsonl").write_text("".join(json.dumps({k: v for k, v in m.items() if v is not None}) + "\n"
                                                 for m in METRICS))
        (d / "archive.json").write_text(json.dumps({"format": 1, "saved": "2026-12-18T11:04:37+00:00", "commit": "abc"}))
        (d.parent / "overlay.toml").write_text("[hdca]\n")
        (old / "README.md").write_text("# The run archive\n")
        self.assertEqual(runs_archive.pack(old), {self.file: 2})
        e = self.entries()
        self.assertEqual(sorted(e), ["study/plan/Hopper/v/overlay.toml", "study/plan/Hopper/v/seed1"])
        run = e["study/plan/Hopper/v/seed1"]
        self.assertEqual((run["saved"], run["commit"]), ("2026-12-18T11:04:37+00:00", "abc"))
        self.assertEqual(run["files"]["policy.json"], POLICY)
        # Restored, it is the folder the old archive held (its metrics with only METRIC_KEYS).
        self.assertEqual(runs_archive.restore(self.base / "runs" / "study"), 0)  # here already (the original)
        self.run.rename(self.base / "original")
        self.assertEqual(runs_archive.restore(self.base / "runs" / "study"), 1)
        for name in ("status.json", "config.toml", "policy.json"):
            self.assertEqual((self.run / name).read_bytes(), (d / name).read_bytes())
        keys = runs_archive.METRIC_KEYS
        self.assertEqual((self.run / "metrics.jsonl").read_text(),
                         "".join(json.dumps({k: m[k] for k in keys if m.get(k) is not None}, separators=(",", ":")) + "\n"
                                 for m in METRICS))

    def test_refusals_name_the_problem(self):
        (self.run / "status.json").write_text(json.dumps({"state": "running"}))
        with self.assertRaisesRegex(runs_archive.ArchiveError, "not a finished run"):
            runs_archive.save(self.run)
        with self.assertRaisesRegex(runs_archive.ArchiveError, "not below"):
            runs_archive.save(self.base)
        with self.assertRaisesRegex(runs_archive.ArchiveError, "runs/ itself"):
            runs_archive.save(runs_archive.RUNS)
        with self.assertRaisesRegex(runs_archive.ArchiveError, "does not exist"):
            runs_archive.save(runs_archive.RUNS / "study" / "plan" / "nothing")
        with self.assertRaisesRegex(runs_archive.ArchiveError, "every plan"):
            runs_archive.save(runs_archive.RUNS / "study")
        self.file.parent.mkdir(parents=True)
        self.file.write_text('{"format": 1}\n')
        with self.assertRaisesRegex(runs_archive.ArchiveError, "not a format-2 run archive"):
            runs_archive.restore(runs_archive.RUNS / "study" / "plan")


if __name__ == "__main__":
    unittest.main()


class MetricKeys(unittest.TestCase):
    def test_the_archived_keys_are_keys_hdca_farm_writes(self):
        # tests/data/metrics_keys.json is written from the Rust struct of a metrics.jsonl line.
        root = pathlib.Path(__file__).resolve().parents[2]
        written = json.loads((root / "tests/data/metrics_keys.json").read_text())["keys"]
        self.assertEqual([k for k in runs_archive.METRIC_KEYS if k not in written], [])



class Parked(unittest.TestCase):
    """An unfinished run parked with its newest checkpoint comes back unfinished, as it was left,
    so that the study resumes it; once it finishes there, saving it replaces the parked entry."""

    def setUp(self):
        self.tmp = tempfile.TemporaryDirectory()
        base = pathlib.Path(self.tmp.name)
        self.saved = (runs_archive.ROOT, runs_archive.RUNS, runs_archive.ARCHIVE)
        runs_archive.ROOT, runs_archive.RUNS, runs_archive.ARCHIVE = base, base / "runs", base / "research" / "archive"
        self.run = base / "runs" / "study" / "long" / "Humanoid" / "ars" / "seed1"
        (self.run / "checkpoints").mkdir(parents=True)
        (self.run / "status.json").write_text('{\n  "state": "interrupted"\n}\n')
        (self.run / "config.toml").write_text('task = "Humanoid"\n')
        (self.run / "policy.json").write_text(POLICY)
        self.metrics = "".join(json.dumps(m) + "\n" for m in METRICS)  # every key, as written
        (self.run / "metrics.jsonl").write_text(self.metrics)
        (self.run / "checkpoints" / "iter-000001.json").write_text('{"old": 1}')
        (self.run / "checkpoints" / "iter-000002.json").write_text('{"new": 2}')
        (self.run.parent / "overlay.toml").write_text("[ars]\ndirections = 230\n")
        self.file = runs_archive.ARCHIVE / "study" / "long.jsonl"

    def tearDown(self):
        runs_archive.ROOT, runs_archive.RUNS, runs_archive.ARCHIVE = self.saved
        self.tmp.cleanup()

    def test_park_restore_and_finish(self):
        self.assertEqual(runs_archive.main(["park", str(self.run)]), 0)
        entries = runs_archive.read_archive(self.file)[1]
        e = entries["study/long/Humanoid/ars/seed1"]
        self.assertEqual(e["kind"], "parked")
        self.assertEqual(e["checkpoint"], {"name": "iter-000002.json", "text": '{"new": 2}'})
        self.assertIn("study/long/Humanoid/ars/overlay.toml", entries)
        # A new checkout: the run comes back as it was left, its whole metrics and the checkpoint.
        shutil.rmtree(runs_archive.RUNS)
        self.assertEqual(runs_archive.restore(runs_archive.RUNS / "study" / "long"), 1)
        self.assertEqual((self.run / "metrics.jsonl").read_text(), self.metrics)
        self.assertEqual(sorted(p.name for p in (self.run / "checkpoints").iterdir()), ["iter-000002.json"])
        self.assertEqual((self.run / "policy.json").read_text(), POLICY)
        self.assertFalse((self.run / "archive.json").exists(), "a parked run is not a finished one to report")
        self.assertFalse(runs_archive.is_finished(self.run))
        self.assertTrue((self.run.parent / "overlay.toml").is_file())
        # A restored folder is never overwritten by a later restore.
        (self.run / "metrics.jsonl").write_text(self.metrics + '{"iteration": 2}\n')
        self.assertEqual(runs_archive.restore(runs_archive.RUNS / "study" / "long"), 0)
        # It finishes here: saving it (as the study does, --missing) replaces the parked entry.
        (self.run / "status.json").write_text(STATUS)
        runs_archive.save_paths([self.run], missing=True)
        e = runs_archive.read_archive(self.file)[1]["study/long/Humanoid/ars/seed1"]
        self.assertEqual(e["kind"], "run")
        self.assertEqual(len(e["metrics"]["rows"]), 3)

    def test_what_cannot_be_parked_is_named(self):
        (self.run / "status.json").write_text(STATUS)
        with self.assertRaisesRegex(runs_archive.ArchiveError, "is finished"):
            runs_archive.save_paths([self.run], park=True)
        (self.run / "status.json").write_text('{"state": "interrupted"}')
        for c in (self.run / "checkpoints").iterdir():
            c.unlink()
        with self.assertRaisesRegex(runs_archive.ArchiveError, "no checkpoint"):
            runs_archive.save_paths([self.run], park=True)
        # A live supervisor holds the lock: refused until it stops.
        import fcntl

        (self.run / "checkpoints" / "iter-000003.json").write_text("{}")
        (self.run / "live.json").write_text("{}")
        with open(self.run / "lock", "wb") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)
            with self.assertRaisesRegex(runs_archive.ArchiveError, "is running"):
                runs_archive.save_paths([self.run], park=True)
        runs_archive.save_paths([self.run], park=True)  # stopped: parked
