"""Tests of hdca_research.study (stdlib only: runs under plain python3, without the venv)."""

import contextlib
import io
import json
import math
import os
import pathlib
import shutil
import tempfile
import unittest

import tomllib
from hdca_research import study

ROOT = pathlib.Path(__file__).resolve().parents[2]

INF = math.inf


class MannWhitney(unittest.TestCase):
    def test_hand_computed(self):
        # x = [1, 2, inf] vs y = [3, inf, inf]. Pairs won by x: 1 and 2 beat all three (6),
        # inf vs 3 loses, inf vs inf ties twice (2 x 1/2): U = 7, E[U] = 4.5.
        # Ties: one group of three infs, t^3 - t = 24; n = 6.
        # var = 3*3/12 * (7 - 24/30) = 4.65; z = (7 - 4.5 - 0.5) / sqrt(4.65) = 0.927478;
        # p = 1 - Phi(z) = 0.176839 (scipy.stats.mannwhitneyu(-x, -y, alternative="greater",
        # method="asymptotic") gives the same).
        u, z, p = study.mann_whitney_u([1, 2, INF], [3, INF, INF])
        self.assertEqual(u, 7.0)
        self.assertAlmostEqual(z, 2.0 / math.sqrt(4.65), places=12)
        self.assertAlmostEqual(p, 0.176839, places=5)

    def test_direction_and_degenerate(self):
        _, z_small, p_small = study.mann_whitney_u([1, 2, 3], [4, 5, 6])
        _, _, p_big = study.mann_whitney_u([4, 5, 6], [1, 2, 3])
        self.assertGreater(z_small, 0)
        self.assertLess(p_small, 0.05)
        self.assertGreater(p_big, 0.9)
        u, z, p = study.mann_whitney_u([INF, INF], [INF, INF])  # all failed: no evidence
        self.assertEqual((u, p), (2.0, 1.0))
        self.assertTrue(math.isnan(z))
        self.assertIsNone(study.mann_whitney_u([], [1]))

    def test_quantile(self):
        self.assertEqual(study.quantile([5], 0.25), 5)
        self.assertEqual(study.quantile([1, 2, 3, 4], 0.25), 1.75)
        self.assertEqual(study.quantile([4, 1, 3, 2], 0.75), 3.25)


class Toml(unittest.TestCase):
    def test_round_trip(self):
        doc = {
            "task": "Hopper",
            "seed": 3,
            "hdca": {"evaluation": "screen-confirm", "alpha": 0.1, "search-range": 1e-05, "candidates": 8},
            "geometry": {"radii": [0.5, 1.0, 2.0], "momentum": False, "adapt-radius": True},
            "odd": {"a key": 'quote " and \\ backslash\n', "big": 1e300, "neg": -2, "ints": [1, 2]},
        }
        self.assertEqual(tomllib.loads(study.toml_dumps(doc)), doc)

    def test_apply_set_on_overlay(self):
        base = tomllib.loads((ROOT / "research/plans/overlays/hopper-screen.toml").read_text())
        merged = study.apply_set(base, {"geometry.momentum": False, "objective.shift-per-step": 0.0, "verify.new": 1})
        back = tomllib.loads(study.toml_dumps(merged))
        self.assertIs(back["geometry"]["momentum"], False)
        self.assertEqual(back["objective"]["shift-per-step"], 0.0)
        self.assertEqual(back["hdca"]["evaluation"], "screen-confirm")
        self.assertEqual(back["verify"], {"episodes": 100, "interval": 5, "new": 1})


def write_run(d, *, target, status, means, accepted=(), best_means=None, steps_per_iter=1000):
    """A fake run folder in the format hdca-farm writes."""
    d.mkdir(parents=True)
    (d / "config.toml").write_text(f'task = "Hopper"\nalgo = "hdca"\n[stop]\ntarget = {target}\n')
    lines = []
    for i, m in enumerate(means):
        lines.append(json.dumps({
            "iteration": i, "mean": m, "std": 1.0, "mean_minus_std": m - 1.0, "accepted": i in accepted,
            "best_mean": (best_means or {}).get(i), "env_steps": (i + 1) * steps_per_iter, "elapsed_s": float(i + 1),
        }))
    (d / "metrics.jsonl").write_text("\n".join(lines) + "\n")
    if status is not None:
        (d / "status.json").write_text(json.dumps(status))


class Report(unittest.TestCase):
    def setUp(self):
        self.tmp = tempfile.TemporaryDirectory()
        self.dir = pathlib.Path(self.tmp.name)
        plan_text = f"""
name = "fake"
report = "{self.dir}/report.md"
phase = "tuning"
tasks = ["Hopper"]
seeds = [1, 2]
budget = 5000
workers = 2
baseline = "ars"
out = "{self.dir}/runs"
[variants.ars]
algo = "ars"
[variants.new]
algo = "hdca"
config = "research/plans/overlays/hopper-screen.toml"
set = {{ "geometry.momentum" = false }}
"""
        (self.dir / "fake.toml").write_text(plan_text)
        self.plan = study.load_plan(self.dir / "fake.toml")
        runs = self.dir / "runs" / "Hopper"
        verified = {"episodes": 100, "mean": 105.0, "std": 3.0, "mean_minus_std": 102.0}
        # ars seed 1: budget spent, not verified; seed 2: never started.
        write_run(runs / "ars/seed1", target=100.0, means=[10, 20, 30, 40, 50],
                  status={"state": "finished", "iteration": 5, "stop": "budget", "verified": None,
                          "env_steps": 5000, "elapsed_s": 50.0})
        # new seed 1: verified at 3000 env steps. Accepted at 0 (best 50; next mean 30 < 50 - 10:
        # a regression) and at 1 (best 35; next 104 is fine).
        write_run(runs / "new/seed1", target=100.0, means=[20, 30, 104], accepted={0, 1}, best_means={0: 50.0, 1: 35.0},
                  status={"state": "finished", "iteration": 3, "stop": "target", "verified": verified,
                          "env_steps": 3000, "elapsed_s": 30.0})
        # new seed 2: interrupted with a checkpoint (resumed next time; not done).
        write_run(runs / "new/seed2", target=100.0, means=[5, 6],
                  status={"state": "interrupted", "iteration": 2, "elapsed_s": 7.0})
        (runs / "new/seed2/checkpoints").mkdir()
        (runs / "new/seed2/checkpoints/iter-00000002.json").write_text("{}")

    def tearDown(self):
        self.tmp.cleanup()

    def test_actions(self):
        acts = {(v.name, seed): (action, argv) for _, v, seed, _, action, argv in study.plan_runs(self.plan)}
        self.assertEqual(acts["ars", 1][0], "skip")
        self.assertEqual(acts["new", 2][0], "resume")
        self.assertIn("resume", acts["new", 2][1])
        action, argv = acts["ars", 2]
        self.assertEqual(action, "start")
        self.assertNotIn("--config", argv)
        self.assertEqual(argv[argv.index("--max-env-steps") + 1], "5000")
        study.write_overlay(self.plan, "Hopper", self.plan.variants[1])
        overlay = tomllib.loads((self.dir / "runs/Hopper/new/overlay.toml").read_text())
        self.assertIs(overlay["geometry"]["momentum"], False)
        self.assertEqual(overlay["screen"]["confirm-rollouts"], 6)

    def test_count_and_only(self):
        # --count: the job array's size; --only K: the K-th run of --dry-run's order, alone.
        out = io.StringIO()
        with contextlib.redirect_stdout(out):
            self.assertEqual(study.main([str(self.dir / "fake.toml"), "--count"]), 0)
        self.assertEqual(out.getvalue(), "4\n")
        for k, (variant, seed) in enumerate([("ars", 1), ("ars", 2), ("new", 1), ("new", 2)]):
            out, err = io.StringIO(), io.StringIO()
            with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
                self.assertEqual(study.main([str(self.dir / "fake.toml"), "--dry-run", "--only", str(k)]), 0)
            said = out.getvalue() + err.getvalue()
            runs = {f"{v}/seed{s}" for v in ("ars", "new") for s in (1, 2) if f"Hopper/{v}/seed{s}" in said}
            if seed == 1:  # both finished: skipped, nothing to run
                self.assertIn(f"Hopper {variant} seed 1 finished, skipped", said)
                self.assertEqual(runs, set(), said)
            else:
                self.assertEqual(runs, {f"{variant}/seed{seed}"}, said)
        with self.assertRaises(SystemExit) as e:
            study.main([str(self.dir / "fake.toml"), "--dry-run", "--only", "4"])
        self.assertIn("the plan has runs 0 to 3", str(e.exception))

    def test_report(self):
        report = study.write_report(self.plan, plots=False)
        text = report.read_text()
        self.assertTrue(text.startswith("# Tuning study"))
        rows = {}  # the first table's rows (the rank test's rows also start with a variant)
        for line in text.splitlines():
            if line.startswith("| `"):
                rows.setdefault(line.split(" | ")[0], line)
        self.assertIn("| `ars` | 1 / 2 | 0 / 1 | – |", text)
        self.assertIn("| s1: best 49.0 |", rows["| `ars`"])  # seed 2 has no folder
        new = rows["| `new`"]
        self.assertIn("| 1 / 2 | 1 / 1 | 3.0k [3.0k–3.0k] | 3 | 30 s |", new)
        self.assertIn("s1: 105.0 ± 3.0 ✓; s2: best 5.0", new)
        self.assertIn("| 1/2 (50%) |", new)
        self.assertTrue(new.endswith("| 5.0k |"))  # 3000 + 2000 env steps
        # Rank test: new [3000] vs ars [inf] (done runs only): U = 1, var = 1/12 * 3, z = 0, p = 0.5.
        self.assertEqual(study.mann_whitney_u([3000], [INF]), (1.0, 0.0, 0.5))
        z, p = 0.0, 0.5
        self.assertIn(f"| `new` | 1 | 1 | 1 | {z:.3f} | {p:.4f} |", text)
        self.assertIn("Total env steps spent by this plan: 10,000", text)
        self.assertIn("scripts/study", text)
        # A second write replaces the section; another plan's section is kept.
        report.write_text(text + "\n<!-- study:other:begin -->\nkeep\n<!-- study:other:end -->\n")
        study.write_report(self.plan, plots=False)
        again = report.read_text()
        self.assertEqual(again.count("<!-- study:fake:begin -->"), 1)
        self.assertEqual(again.count("# Tuning study"), 1)
        self.assertIn("keep", again)

    def test_curve(self):
        a = [(0.0, 0.0), (1.0, 10.0)]
        b = [(0.0, 10.0), (0.5, 20.0)]
        pts = study.median_curve([a, b], [0.0, 0.5, 1.0])
        self.assertEqual(pts[0], (0.0, 5.0, 0.0, 10.0))
        self.assertEqual(pts[1], (0.5, 12.5, 5.0, 20.0))
        self.assertEqual(pts[2], (1.0, 10.0, 10.0, 10.0))  # b stopped at 0.5


if __name__ == "__main__":
    unittest.main()


class Reuse(unittest.TestCase):
    """A variant with `reuse` copies another plan's finished run only when `hdca-farm config`
    resolves this run's flags to the same config (comments aside)."""

    CONFIG = 'task = "Hopper"\nalgo = "ars"\nseed = 1\n[stop]\nmax-env-steps = 5000\n'

    def setUp(self):
        self.tmp = tempfile.TemporaryDirectory()
        self.dir = pathlib.Path(self.tmp.name)
        for name, variant in [("old", '[variants.ars]\nalgo = "ars"\n'),
                              ("new", '[variants.ars]\nalgo = "ars"\nreuse = "old/ars"\n[variants.x]\nalgo = "hdca"\n')]:
            (self.dir / f"{name}.toml").write_text(
                f'name = "{name}"\nreport = "{self.dir}/r.md"\nphase = "tuning"\ntasks = ["Hopper"]\nseeds = [1]\n'
                f'budget = 5000\nbaseline = "ars"\nout = "{self.dir}/runs/{name}"\n' + variant)
        self.old, self.new = study.load_plan(self.dir / "old.toml"), study.load_plan(self.dir / "new.toml")
        src = self.old.run_dir("Hopper", "ars", 1)
        write_run(src, target=100.0, means=[10, 20], status={"state": "finished", "env_steps": 2000, "verified": None})
        (src / "config.toml").write_text("# Resolved configuration (written by the old run)\n" + self.CONFIG)
        # A stand-in for hdca-farm: `config` prints what it was told to (FAKE_CONFIG); `config --of
        # DIR` prints FAKE_OF if set, else DIR/config.toml (which the real one rewrites into
        # today's layout, complete).
        fake = self.dir / "fake-farm"
        fake.write_text('#!/bin/sh\n[ "$1" = config ] || exit 9\n'
                        'if [ "$2" = --of ]; then if [ -n "$FAKE_OF" ]; then printf "%s" "$FAKE_OF"; '
                        'else cat "$3/config.toml"; fi; exit 0; fi\n'
                        'printf "# Resolved\\n%s" "$FAKE_CONFIG"\n')
        fake.chmod(0o755)
        self.saved_bin, study.BIN = study.BIN, fake

    def tearDown(self):
        study.BIN = self.saved_bin
        os.environ.pop("FAKE_CONFIG", None)
        os.environ.pop("FAKE_OF", None)
        self.tmp.cleanup()

    def reuse(self):
        v = self.new.variants[0]
        d = self.new.run_dir("Hopper", "ars", 1)
        return study.try_reuse(self.new, "Hopper", v, 1, d, {}), d

    def test_the_same_resolved_config_is_copied_and_marked(self):
        os.environ["FAKE_CONFIG"] = self.CONFIG
        src, d = self.reuse()
        self.assertIsNotNone(src)
        self.assertEqual(json.loads((d / "reused.json").read_text())["plan"], "old")
        run = study.read_run(d, 1)
        self.assertTrue(run.done and run.reused)
        row, spent = study.variant_row(self.new.variants[0], [run], 1)
        self.assertEqual(spent, 0)  # spent in the other plan, not again here
        self.assertIn("copied from `old/ars`", row)

    def test_a_different_resolved_config_runs_instead(self):
        os.environ["FAKE_CONFIG"] = self.CONFIG.replace("seed = 1", "seed = 2")
        src, d = self.reuse()
        self.assertIsNone(src)
        self.assertFalse(d.exists())

    def larger_budget(self, status, checkpoint=True):
        """The source run gets `status`, and this plan a budget of 8000 against the source's 5000."""
        src = self.old.run_dir("Hopper", "ars", 1)
        (src / "status.json").write_text(json.dumps(status))
        if checkpoint:
            (src / "checkpoints").mkdir(exist_ok=True)
            (src / "checkpoints" / "iter-00000002.json").write_text("{}")
        self.new.budget = 8000
        os.environ["FAKE_CONFIG"] = self.CONFIG.replace("5000", "8000")
        return self.reuse()

    def test_a_verified_run_is_copied_into_a_larger_budget(self):
        ver = {"episodes": 100, "mean": 150.0, "std": 1.0}
        src, d = self.larger_budget({"state": "finished", "env_steps": 2000, "stop": "target reached", "verified": ver})
        self.assertIsNotNone(src)
        run = study.read_run(d, 1)
        self.assertTrue(run.done and run.reused and run.success)
        self.assertFalse((d / "checkpoints").exists())
        self.assertEqual(study.variant_row(self.new.variants[0], [run], 1)[1], 0)

    def test_a_run_that_spent_a_smaller_budget_is_extended(self):
        src, d = self.larger_budget({"state": "finished", "env_steps": 5040, "stop": "environment-step budget spent",
                                     "verified": None})
        self.assertIsNotNone(src)
        meta = json.loads((d / "reused.json").read_text())
        self.assertEqual((meta["extend"], meta["env_steps"]), (True, 5040))
        # Checkpoints kept and the source's status left out: the plan resumes the folder.
        self.assertTrue(study.has_checkpoint(d))
        self.assertFalse((d / "status.json").exists())
        self.assertEqual([a for *_, a, _ in study.plan_runs(self.new)][:1], ["resume"])
        # Once resumed to the new budget, only the steps after the copy count as spent here.
        (d / "status.json").write_text(json.dumps({"state": "finished", "env_steps": 8040, "verified": None}))
        run = study.read_run(d, 1)
        self.assertFalse(run.reused)
        row, spent = study.variant_row(self.new.variants[0], [run], 1)
        self.assertEqual(spent, 3000)
        self.assertIn("1 extended from `old/ars`", row)

    def test_a_smaller_budget_without_a_checkpoint_or_budget_stop_runs_instead(self):
        for status, ckpt in [({"state": "finished", "env_steps": 5040, "stop": "environment-step budget spent"}, False),
                             ({"state": "finished", "env_steps": 900, "stop": "iteration limit reached"}, True)]:
            with self.subTest(status=status, checkpoint=ckpt):
                src, d = self.larger_budget(status, ckpt)
                self.assertIsNone(src)
                self.assertFalse(d.exists())
                shutil.rmtree(self.old.run_dir("Hopper", "ars", 1) / "checkpoints", ignore_errors=True)

    def test_a_larger_source_budget_runs_instead(self):
        self.new.budget = 3000
        os.environ["FAKE_CONFIG"] = self.CONFIG.replace("5000", "3000")
        src, d = self.reuse()
        self.assertIsNone(src)

    def test_the_source_config_is_compared_as_resume_reads_it(self):
        # An old run's config.toml in an older layout (a key renamed since, a key it lacks) is
        # the same config when `config --of` reads it as today's; the file's text is not compared.
        (self.old.run_dir("Hopper", "ars", 1) / "config.toml").write_text(self.CONFIG + "[screen]\nchain-steps = 8\n")
        added = self.CONFIG + "[chain]\nsteps = 8\ncarry-worse = false\n"
        os.environ["FAKE_CONFIG"], os.environ["FAKE_OF"] = added, added
        src, d = self.reuse()
        self.assertIsNotNone(src)
        shutil.rmtree(d)
        os.environ["FAKE_CONFIG"] = added.replace("false", "true")
        src, d = self.reuse()
        self.assertIsNone(src)

    def test_several_sources_are_tried_in_turn(self):
        (self.dir / "both.toml").write_text((self.dir / "new.toml").read_text().replace(
            '"old/ars"', '["missing/ars", "old/ars"]').replace('name = "new"', 'name = "both"'))
        both = study.load_plan(self.dir / "both.toml")
        self.assertEqual(both.variants[0].reuse, ["missing/ars", "old/ars"])
        os.environ["FAKE_CONFIG"] = self.CONFIG
        d = both.run_dir("Hopper", "ars", 1)
        src = study.try_reuse(both, "Hopper", both.variants[0], 1, d, {})
        self.assertEqual(json.loads((d / "reused.json").read_text())["plan"], "old")
        self.assertIsNotNone(src)
        row, _ = study.variant_row(both.variants[0], [study.read_run(d, 1)], 1)
        self.assertIn("copied from `missing/ars` or `old/ars`", row)

    def test_a_bad_reuse_is_refused_by_name(self):
        (self.dir / "bad.toml").write_text((self.dir / "new.toml").read_text().replace('"old/ars"', '"old"'))
        with self.assertRaisesRegex(SystemExit, "reuse must be"):
            study.load_plan(self.dir / "bad.toml")


class StrictBudget(unittest.TestCase):
    """Issue 30, "strict budgets": hdca-farm checks --max-env-steps only when an iteration ends,
    so the iteration that crosses the budget still runs and its verification may pass. Such a
    verified stop comes after the budget: a failure, for every method (study.verified_within_budget)."""

    VER = {"episodes": 100, "mean": 105.0, "std": 3.0, "mean_minus_std": 102.0}

    @classmethod
    def run_of(cls, env_steps, *, verified=True, state="finished", stop="target reached, verified", metrics=()):
        status = {"state": state, "iteration": 5, "stop": stop, "verified": cls.VER if verified else None}
        if env_steps is not None:
            status["env_steps"] = env_steps
        return study.Run(1, state == "finished", status, list(metrics), 100.0, budget=5000)

    def test_a_verified_stop_in_the_iteration_that_crossed_the_budget_is_not_a_success(self):
        late = self.run_of(5400)
        self.assertFalse(study.verified_within_budget(late, 5000))
        self.assertFalse(late.success)
        self.assertTrue(late.after_budget)
        self.assertEqual(study.steps_to_success([late]), [INF])

    def test_a_verified_stop_exactly_at_the_budget_or_before_it_is_a_success(self):
        for steps in (5000, 4999, 1):
            with self.subTest(steps=steps):
                run = self.run_of(steps)
                self.assertTrue(study.verified_within_budget(run, 5000))
                self.assertTrue(run.success and not run.after_budget)
                self.assertEqual(study.steps_to_success([run]), [steps])

    def test_unverified_target_stops_budget_stops_and_unfinished_runs_are_failures(self):
        unverified_target = self.run_of(3000, verified=False, stop="target reached (mean - std 101.0)")
        budget_stop = self.run_of(5040, verified=False, stop="environment-step budget spent")
        interrupted = self.run_of(3000, state="interrupted")
        for run in (unverified_target, budget_stop, interrupted):
            with self.subTest(stop=run.status["stop"], state=run.status["state"]):
                self.assertFalse(study.verified_within_budget(run, 5000))
                self.assertFalse(run.success or run.after_budget)
        self.assertEqual(study.steps_to_success([unverified_target, budget_stop, interrupted]), [INF, INF])

    def test_the_env_steps_at_the_stop(self):
        # status.json's env_steps first, then the last metrics line's; unknown is a failure.
        lines = [{"iteration": 0, "env_steps": 2000}, {"iteration": 1, "env_steps": 5400, "verified": self.VER}]
        self.assertEqual(study.stop_env_steps(self.run_of(4800, metrics=lines)), 4800)
        self.assertEqual(study.stop_env_steps(self.run_of(None, metrics=lines)), 5400)
        self.assertFalse(study.verified_within_budget(self.run_of(None, metrics=lines), 5000))
        self.assertTrue(study.verified_within_budget(self.run_of(None, metrics=lines[:1]), 5000))
        self.assertFalse(study.verified_within_budget(self.run_of(None), 5000))
        # No env-step budget (an iteration limit only): nothing to come after.
        self.assertTrue(study.verified_within_budget(self.run_of(5400), None))

    def test_the_report_counts_it_as_a_failure(self):
        with tempfile.TemporaryDirectory() as tmp:
            tmp = pathlib.Path(tmp)
            (tmp / "strict.toml").write_text(
                f'name = "strict"\nreport = "{tmp}/report.md"\nphase = "confirmation"\ntasks = ["Hopper"]\n'
                f'seeds = [1, 2, 3]\nbudget = 5000\nbaseline = "ars"\nout = "{tmp}/runs"\n'
                '[variants.ars]\nalgo = "ars"\n[variants.new]\nalgo = "hdca"\n')
            plan = study.load_plan(tmp / "strict.toml")
            runs = tmp / "runs" / "Hopper"

            def finished(variant, seed, steps, verified, stop):
                # Iterations of 1000 env steps; the last one ends at `steps`.
                n = -(-steps // 1000)
                write_run(runs / variant / f"seed{seed}", target=100.0, means=[10.0] * (n - 1) + [104.0],
                          status={"state": "finished", "iteration": n, "stop": stop, "verified": verified,
                                  "env_steps": steps, "verification_env_steps": 100, "elapsed_s": float(n)})

            ver = self.VER
            # new: s1 verified in the iteration that crossed the budget (5400 > 5000), s2 exactly at
            # the budget, s3 an unverified target stop.
            finished("new", 1, 5400, ver, "target reached, verified")
            finished("new", 2, 5000, ver, "target reached, verified")
            finished("new", 3, 3000, None, "target reached (mean - std 101.0)")
            # ars: s1 spent its budget, s2 verified at 2000, s3 verified at 5001 (after the budget).
            finished("ars", 1, 5040, None, "environment-step budget spent")
            finished("ars", 2, 2000, ver, "target reached, verified")
            finished("ars", 3, 5001, ver, "target reached, verified")
            by = {v: [study.read_run(plan.run_dir("Hopper", v, s), s, plan.budget) for s in plan.seeds] for v in ("new", "ars")}
            self.assertEqual(study.steps_to_success(by["new"]), [INF, 5000, INF])
            self.assertEqual(study.steps_to_success(by["ars"]), [INF, 2000, INF])
            # Read without a budget, the late stops would be successes: the budget is what decides.
            self.assertTrue(study.read_run(plan.run_dir("Hopper", "new", 1), 1).success)

            text = study.write_report(plan, plots=False).read_text()
            rows = {}
            for line in text.splitlines():
                if line.startswith("| `"):
                    rows.setdefault(line.split(" | ")[0], line)
            new, ars = rows["| `new`"], rows["| `ars`"]
            self.assertIn("| 3 / 3 | 1 / 3 | 5.0k [5.0k–5.0k] | 5 |", new)
            self.assertIn("s1: 105.0 ± 3.0, verified at 5,400 env steps: after the budget; s2: 105.0 ± 3.0 ✓; s3: best", new)
            self.assertIn("| 3 / 3 | 1 / 3 | 2.0k [2.0k–2.0k] | 2 |", ars)
            self.assertIn("s3: 105.0 ± 3.0, verified at 5,001 env steps: after the budget", ars)
            # The rank test: new [inf, 5000, inf] against ars [inf, 2000, inf].
            u, z, p = study.mann_whitney_u([INF, 5000, INF], [INF, 2000, INF])
            self.assertIn(f"| `new` | 3 | 3 | {u:g} | {z:.3f} | {p:.4f} |", text)
            self.assertIn("Strict budget: a verified stop after the budget is a failure.", text)
            self.assertIn("at most the plan's 5,000", text)
