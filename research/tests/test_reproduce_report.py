"""Tests of hdca_research.reproduce_report and of `scripts/reproduce --dry-run` (no runs, no build):

    .deps/venv/bin/python -m unittest discover -s research/tests -t research

A fake runs folder (status.json, metrics.jsonl, config.toml, eval-100.json, recorded commands) in
a temporary directory; the report goes to a temporary docs folder, never to docs/.
"""

import json
import os
import pathlib
import shlex
import subprocess
import sys
import tempfile
import unittest

import tomllib
from hdca_research import reproduce_report as report

ROOT = pathlib.Path(__file__).resolve().parents[2]

try:
    import matplotlib  # noqa: F401

    HAVE_MPL = True
except ImportError:
    HAVE_MPL = False

LUNAR = "gym:LunarLanderContinuous-v3"


def write_run(out, name, *, task, algo, target, budget, means, steps_per_iter, state="finished", verified=None,
              legacy=False, eval100=None, verify_episodes=100, command=None, status=True):
    """A run folder like hdca-farm writes: metrics lines (mean, std 10, env_steps cumulative),
    status.json (unless status=False), config.toml, optionally eval-100.json and a recorded command."""
    d = out / name
    d.mkdir(parents=True)
    lines = []
    for i, m in enumerate(means):
        line = {"iteration": i, "mean": m, "std": 10.0, "mean_minus_std": m - 10.0, "env_steps": steps_per_iter * (i + 1),
                "elapsed_s": 2.0 * (i + 1)}
        if not legacy:
            last = i == len(means) - 1
            line.update({"shaped_mean": m, "shaped_std": 10.0, "accepted": True, "verification": None,
                         "iteration_env_steps": steps_per_iter, "stop": None, "verified": verified if last and state == "finished" else None})
        lines.append(line)
    (d / "metrics.jsonl").write_text("".join(json.dumps(x) + "\n" for x in lines))
    if status:
        st = {"state": state, "iteration": len(means) - 1, "env_steps": steps_per_iter * len(means),
              "elapsed_s": 2.0 * len(means)}
        if not legacy and state == "finished":
            st.update({"stop": "x", "verified": verified, "verification_env_steps": 0})
        (d / "status.json").write_text(json.dumps(st, indent=2))
    verify = "" if legacy else f"\n[verify]\nepisodes = {verify_episodes}\ninterval = 5\n"
    (d / "config.toml").write_text(f'task = "{task}"\nalgo = "{algo}"\nseed = 1\n\n[stop]\ntarget = {target}\n'
                                   f"max-iterations = 100000\nmax-env-steps = {budget}\n{verify}")
    if eval100 is not None:
        (d / "eval-100.json").write_text(json.dumps({"mean": eval100[0], "std": eval100[1], "episodes": 100, "returns": []}))
    if command is not None:
        (out / "commands").mkdir(exist_ok=True)
        (out / "commands" / f"{name}.txt").write_text(command + "\n")
    return d


def ver(mean, std=20.0):
    return {"episodes": 100, "mean": mean, "std": std, "mean_minus_std": mean - std}


def table_rows(text, heading):
    """{first cell: cells} of the table in the section whose heading starts with `heading`."""
    sec = text.split(f"\n## {heading}", 1)[1].split("\n## ", 1)[0]
    rows = {}
    for line in sec.splitlines():
        if line.startswith("| ") and not line.startswith("| method") and not line.startswith("|---"):
            cells = [c.strip() for c in line.strip().strip("|").split(" | ")]
            rows[cells[0]] = cells
    return rows, sec


class Fixture(unittest.TestCase):
    def setUp(self):
        self.tmp = tempfile.TemporaryDirectory()
        base = pathlib.Path(self.tmp.name)
        self.out, self.docs = base / "runs", base / "docs"
        self.out.mkdir()
        o = self.out
        hop = dict(task="Hopper", target=3120.0, budget=5_000_000)
        cmd = ("/bin/hdca-farm --log-level warn start --env Hopper --algo hdca --seed {s} --workers 2 --max-env-steps 5000000 "
               "--max-iterations 100000 --run-dir " + str(o) + "/Hopper-hdca-paper-seed{s} --config " + str(o) +
               "/overlays/Hopper-hdca-paper.toml")
        (o / "overlays").mkdir()
        (o / "overlays" / "Hopper-hdca-paper.toml").write_text(
            "# Written by scripts/reproduce: configs/paper/hopper.toml + verify.episodes = 100\n[verify]\nepisodes = 100\n")
        # HDCA (paper): verified at iterations 10 (1.1M steps) and 20 (2.1M); seed 3 spends its budget.
        write_run(o, "Hopper-hdca-paper-seed1", algo="hdca", means=[1000.0] * 10 + [3200.0], steps_per_iter=100_000,
                  verified=ver(3150.0), command=cmd.format(s=1), **hop)
        write_run(o, "Hopper-hdca-paper-seed2", algo="hdca", means=[1000.0] * 20 + [3300.0], steps_per_iter=100_000,
                  verified=ver(3160.0), command=cmd.format(s=2), **hop)
        write_run(o, "Hopper-hdca-paper-seed3", algo="hdca", means=[1500.0] * 50, steps_per_iter=100_000, verified=None,
                  eval100=(2500.0, 300.0), command=cmd.format(s=3).replace("/bin/", "/work/study-bin/", 1).replace(
                      "hdca-farm ", "hdca-farm-copy ", 1), **hop)
        # HDCA (ours): one verified run (iteration 4, 0.5M steps), one still running.
        write_run(o, "Hopper-hdca-seed1", algo="hdca", means=[2000.0] * 4 + [3400.0], steps_per_iter=100_000,
                  verified=ver(3300.0, 30.0), **hop)
        write_run(o, "Hopper-hdca-seed2", algo="hdca", means=[2000.0] * 3, steps_per_iter=100_000, state="interrupted", **hop)
        # ARS: finished at the budget without verification, no eval yet.
        write_run(o, "Hopper-ars-seed1", algo="ars", means=[500.0, 900.0, 3100.0], steps_per_iter=1_000_000, **hop)
        # An older layout: no `verified` anywhere, no [verify] in its config, an eval-100.json.
        write_run(o, "Hopper-es-seed1", algo="es", means=[3000.0, 3200.0], steps_per_iter=500_000, legacy=True,
                  eval100=(2900.0, 400.0), **hop)
        # GLD without a status.json (crashed before its first status) and one with [verify] episodes = 0.
        write_run(o, "Hopper-gld-seed1", algo="gld", means=[100.0], steps_per_iter=50_000, status=False, **hop)
        write_run(o, "Hopper-gld-seed2", algo="gld", means=[100.0, 200.0], steps_per_iter=50_000, verify_episodes=0, **hop)
        # LunarLander: ARS (paper) unverified with an eval, HDCA (ours) verified.
        lun = dict(task=LUNAR, target=200.0)
        write_run(o, "LunarLander-ars-paper-seed1", algo="ars", means=[-100.0, 150.0], steps_per_iter=20_000_000,
                  budget=40_000_000, eval100=(120.0, 90.0), **lun)
        write_run(o, "LunarLander-hdca-seed1", algo="hdca", means=[-50.0, 260.0], steps_per_iter=1_000_000,
                  budget=5_000_000, verified=ver(230.0, 40.0), **lun)
        # Not runs: a stray file, a folder with a non-run name.
        (o / "log.txt").write_text("log\n")
        (o / "notes").mkdir()
        self.text = report.main(self.out, self.docs)

    def tearDown(self):
        self.tmp.cleanup()


class Report(Fixture):
    def test_hopper_table(self):
        rows, sec = table_rows(self.text, "Hopper-v5")
        paper = rows["HDCA (paper)"]
        # columns: method | success | steps (IQR) | iterations | paper | wall | final | best
        self.assertEqual(paper[1], "2 / 3")
        self.assertEqual(paper[2], "1.60 M (1.35–1.85 M)")  # 1.1M and 2.1M
        self.assertEqual(paper[3], "15")  # iterations 10 and 20
        self.assertEqual(paper[4], "80.8 ± 30.9")
        self.assertEqual(paper[5], "42 s")  # elapsed 22, 42, 100 s
        self.assertIn("s1: 3150.0 ± 20.0 ✓", paper[6])
        self.assertIn("s3: 2500.0 ± 300.0", paper[6])
        self.assertTrue(paper[6].startswith("median of means 3150.0;"), paper[6])
        self.assertEqual(paper[7], "3290.0")

        ours = rows["HDCA (ours)"]
        self.assertEqual(ours[1], "1 / 1 (+1 unfinished)")
        self.assertEqual(ours[2], "0.50 M (one run)")
        self.assertEqual(ours[3], "4")
        self.assertEqual(ours[4], "80.8 ± 30.9 (paper's HDCA)")
        self.assertIn("s2: unfinished", ours[6])

        ars = rows["ARS"]
        self.assertEqual(ars[1:4], ["0 / 1", "–", "–"])
        self.assertEqual(ars[4], "121 ± 34.9")
        self.assertEqual(ars[6], "s1: –")  # not verified, no eval-100.json yet
        self.assertEqual(ars[7], "3090.0")

        gld = rows["GLD"]
        self.assertEqual(gld[1], "0 / 1 (+1 unfinished) †")
        self.assertIn("† These runs had no verified stop configured", sec)

        legacy = rows["ES — older run, no verification"]
        self.assertEqual(legacy[1], "0 / 1")  # reached mean - std 3190 by the old rule: not verified
        self.assertEqual(legacy[6], "s1: 2900.0 ± 400.0")
        self.assertIn("older run", sec)
        order = [k for k in rows]
        self.assertEqual(order, ["HDCA (paper)", "HDCA (ours)", "ARS", "GLD", "ES — older run, no verification"])

    def test_commands(self):
        _, sec = table_rows(self.text, "Hopper-v5")
        # Seed 3 ran on a copy of the binary (REPRO_BIN): still one command for the row.
        self.assertIn("# HDCA (paper), S = 1 2 3", sec)
        self.assertIn("\ntarget/release/hdca-farm --log-level warn start --env Hopper", sec)
        self.assertNotIn("study-bin", sec)
        self.assertIn("--seed $S", sec)
        self.assertIn("Hopper-hdca-paper-seed$S", sec)
        self.assertIn("#   --config overlay = configs/paper/hopper.toml + verify.episodes = 100", sec)
        self.assertIn("# ARS: command not recorded", sec)
        self.assertIn("eval RUN --episodes 100 --seed 7 --json > RUN/eval-100.json", sec)

    def test_lunarlander_and_rule(self):
        rows, sec = table_rows(self.text, "LunarLanderContinuous-v3")
        self.assertEqual(list(rows), ["HDCA (ours)", "ARS (paper)"])
        self.assertEqual(rows["ARS (paper)"][1], "0 / 1")
        self.assertEqual(rows["ARS (paper)"][4], "20.8")
        self.assertEqual(rows["ARS (paper)"][6], "s1: 120.0 ± 90.0")
        self.assertEqual(rows["HDCA (ours)"][1], "1 / 1")
        self.assertEqual(rows["HDCA (ours)"][2], "2.00 M (one run)")
        self.assertEqual(rows["HDCA (ours)"][4], "4.4 ± 0.80 (HDCA-10) (paper's HDCA)")
        self.assertIn("ARS (paper) seed 1, 40.00M env steps", sec)
        self.assertIn("verified stop", self.text)
        self.assertIn("averaged over 100 trials", self.text)
        self.assertIn("## Not run yet", self.text)
        self.assertIn("Walker2d-v5 × HDCA (paper)", self.text)
        self.assertNotIn("## Swimmer", self.text)

    def test_generated_prose(self):
        """The summary and the settings come from the runs' files, not from text in the script."""
        _, sec = table_rows(self.text, "Hopper-v5")
        self.assertIn("Verified: HDCA (paper) 2/3, HDCA (ours) 1/1, ARS 0/1, GLD 0/1.", sec)
        self.assertIn("Fastest among rows verified on most seeds: HDCA (ours), median 0.50 M env steps.", sec)
        self.assertIn("- **HDCA (paper)** (configs/paper/hopper.toml + verify.episodes = 100): linear policy", sec)
        self.assertIn("- **ARS** (task defaults):", sec)
        self.assertIn("no verified stop", sec)  # GLD seed 2 ran with [verify] episodes = 0

    def settings_of(self, config, policy=None):
        """method_settings of a run whose resolved config.toml (and policy.json) are these."""
        d = self.out / "Hopper-hdca-paper-seed1"
        (d / "config.toml").write_text(config)
        if policy is not None:
            (d / "policy.json").write_text(json.dumps(policy))
        return report.method_settings(report.load_run(d, self.out / "commands"))

    def test_settings_from_config_and_policy(self):
        text = self.settings_of(
            'task = "gym:LunarLanderContinuous-v3"\nalgo = "hdca"\n[policy]\nkind = "mlp"\nhidden = 100\n'
            'normalize = true\n[hdca]\nevaluation = "screen-confirm"\ncandidates = 64\nblock-size = 33\n'
            'search-range = 0.1\nrollouts = 4\nalpha = 0.1\n[screen]\nrounds = 5\nrollouts = 1\n'
            'confirm-rollouts = 6\n[objective]\nshift-per-step = 1.0\n[verify]\nepisodes = 100\n',
            {"layers": [{"weight": [[0.0] * 8] * 100, "bias": [0.0] * 100},
                        {"weight": [[0.0] * 100] * 2, "bias": [0.0] * 2}]})
        for part in ("MLP 100 policy (1102 parameters), observations normalised",
                     "screen-confirm evaluation, n = 64 candidates, block 33, s = 0.1, M = 4, α = 0.1",
                     "5 screening rounds of 1 rollout(s), 6 confirmation rollouts",
                     "training returns shifted by −1 per step", "verified stop over 100 episodes", "Python workers"):
            self.assertIn(part, text)

    def test_settings_name_the_extra_candidates(self):
        swimmer = ('task = "Swimmer"\nalgo = "hdca"\n[policy]\nkind = "linear"\n[hdca]\nevaluation = "screen-confirm"\n'
                   'candidates = 16\nblock-size = 8\nsearch-range = 0.1\nrollouts = 4\nalpha = 0.1\n'
                   '[screen]\nrounds = 3\nrollouts = 1\nconfirm-rollouts = 4\n[geometry]\nradii = [0.25, 0.5, 1.0]\n'
                   'antithetic = true\nmomentum = true\ngradient-candidate = true\ngradient-scales = [1.0]\n')
        text = self.settings_of(swimmer)
        for part in ("candidates in mirrored pairs", "the last accepted step offered again",
                     "a candidate along the mirrored pairs' combined step"):
            self.assertIn(part, text)
        self.assertNotIn("lengths", text)
        self.assertIn("(lengths 0.5/1)", self.settings_of(swimmer.replace("[1.0]\n", "[0.5, 1.0]\n")))
        plain = self.settings_of(swimmer.replace("true\n", "false\n"))
        for part in ("mirrored", "last accepted", "combined step"):
            self.assertNotIn(part, plain)
        # Only screen-confirm builds the gradient candidate (crates/hdca-core/src/screen.rs).
        self.assertNotIn("combined step", self.settings_of(swimmer.replace('"screen-confirm"', '"fixed"')))

    def test_chain_settings_name_the_chain_not_the_candidates(self):
        # Both layouts: [chain] (today) and the chain-* keys in [screen] (runs written before).
        new_layout = ('[chain]\nsteps = 2\ncarry = true\n', '')
        for chain, screen in [new_layout, ('', 'chain-steps = 2\nchain-carry = true\n')]:
            self.check_chain_settings(chain, screen)

    def check_chain_settings(self, chain, screen):
        text = self.settings_of(
            'task = "HalfCheetah"\nalgo = "hdca"\n[policy]\nkind = "linear"\nnormalize = true\n'
            '[hdca]\nevaluation = "chain-confirm"\ncandidates = 32\nblock-size = 102\nsearch-range = 0.05\n'
            'rollouts = 4\nalpha = 0.1\n[screen]\nconfirm-rollouts = 6\n' + screen + chain +
            '[geometry]\nradii = [0.25, 0.5, 1.0]\n[ars]\nstep-size = 0.02\nnoise = 0.03\ndirections = 32\n'
            'top = 4\n[verify]\nepisodes = 100\n')
        for part in ("chain-confirm evaluation: K = 2 ARS steps per candidate (N = 32 directions, top b = 4, "
                     "step 0.02, noise 0.03), 6 confirmation rollouts, M = 4, α = 0.1",
                     "rejected chains carried on", "verified stop over 100 episodes"):
            self.assertIn(part, text)
        for unused in ("candidates", "block", "radii", "s = 0.05"):
            self.assertNotIn(unused, text)

    @unittest.skipUnless(HAVE_MPL, "matplotlib missing")
    def test_files(self):
        self.assertEqual((self.docs / "reproduction.md").read_text(), self.text)
        for slug in ("hopper", "lunarlander"):
            png = self.docs / f"curve-{slug}.png"
            self.assertTrue(png.exists() and png.stat().st_size > 1000, png)
            self.assertEqual(png.read_bytes()[:8], b"\x89PNG\r\n\x1a\n")
            self.assertIn(f"](curve-{slug}.png)", self.text)
        self.assertFalse((self.docs / "curve-swimmer.png").exists())


class Overlay(unittest.TestCase):
    def test_merge_and_set(self):
        with tempfile.TemporaryDirectory() as tmp:
            out = pathlib.Path(tmp) / "o" / "LunarLander-ars-paper.toml"
            report.cli(["--overlay", str(out), "--base", str(ROOT / "configs/paper/lunarlander.toml"),
                        "--base", str(ROOT / "configs/lunarlander-linear.toml"), "--set", "verify.episodes=100"])
            text = out.read_text()
            doc = tomllib.loads(text)
            paper = tomllib.loads((ROOT / "configs/paper/lunarlander.toml").read_text())
            self.assertTrue(text.startswith("# Written by scripts/reproduce: configs/paper/lunarlander.toml + "
                                            "configs/lunarlander-linear.toml + verify.episodes = 100\n"))
            self.assertEqual(doc["verify"]["episodes"], 100)
            self.assertEqual(doc["verify"]["interval"], paper["verify"]["interval"])
            self.assertEqual(doc["policy"]["kind"], "linear")
            self.assertEqual(doc["ars"], paper["ars"])
            # The linear preset's one [hdca] key (its block size: every coordinate of its
            # 16-parameter policy) is the only change to the paper's [hdca].
            self.assertEqual(doc["hdca"], paper["hdca"] | {"block-size": 16})

    def test_bad_set(self):
        with self.assertRaises(SystemExit):
            report.parse_set("verify.episodes")


class DryRun(unittest.TestCase):
    """scripts/reproduce --dry-run prints commands and touches nothing (no build, no runs)."""

    def run_script(self, out, *args, **env):
        full = dict(os.environ, OUT=str(out), DOCS=str(out.parent / "docs"), REPRO_BIN="/nonexistent/hdca-farm",
                    REPRO_PYTHON=sys.executable, **env)
        for k in list(full):
            if k.startswith(("SEEDS_", "BUDGET_")) or k in ("TASKS", "METHODS", "WORKERS"):
                if k not in env:
                    del full[k]
        p = subprocess.run([str(ROOT / "scripts" / "reproduce"), *args], env=full, capture_output=True, text=True, timeout=60)
        self.assertEqual(p.returncode, 0, p.stderr)
        return p.stdout, p.stderr

    def commands(self, stdout):
        return [shlex.split(line) for line in stdout.splitlines() if line and not line.startswith("#")]

    def test_plan(self):
        with tempfile.TemporaryDirectory() as tmp:
            out = pathlib.Path(tmp) / "runs"
            stdout, _ = self.run_script(out, "--dry-run", TASKS="Hopper LunarLander")
            self.assertFalse(out.exists())
            self.assertFalse((out.parent / "docs").exists())
            starts = [c for c in self.commands(stdout) if "start" in c]
            dirs = {pathlib.Path(c[c.index("--run-dir") + 1]).name: c for c in starts}
            expect = {f"Hopper-{m}-seed{s}" for m in ("hdca-paper", "hdca", "ars", "es", "gld", "cmaes") for s in range(1, 6)}
            expect |= {"LunarLander-hdca-paper-seed1", "LunarLander-ars-paper-seed1"}
            expect |= {f"LunarLander-{m}-seed{s}" for m in ("hdca", "ars", "es", "gld", "cmaes") for s in range(1, 4)}
            self.assertEqual(set(dirs), expect)
            paper = dirs["Hopper-hdca-paper-seed2"]
            self.assertEqual(paper[paper.index("--config") + 1], str(out / "overlays" / "Hopper-hdca-paper.toml"))
            self.assertEqual(paper[paper.index("--algo") + 1], "hdca")
            self.assertEqual(paper[paper.index("--max-env-steps") + 1], "5000000")
            self.assertNotIn("--config", dirs["Hopper-hdca-seed1"])
            self.assertNotIn("--config", dirs["Hopper-ars-seed1"])
            self.assertEqual(dirs["Hopper-cmaes-seed1"][dirs["Hopper-cmaes-seed1"].index("--algo") + 1], "cmaes")
            lp = dirs["LunarLander-hdca-paper-seed1"]
            self.assertEqual(lp[lp.index("--candidates") + 1], "5000")
            self.assertEqual(lp[lp.index("--max-env-steps") + 1], "40000000")
            self.assertEqual(lp[lp.index("--env") + 1], LUNAR)
            la = dirs["LunarLander-ars-paper-seed1"]
            self.assertEqual(la[la.index("--algo") + 1], "ars")
            self.assertEqual(dirs["LunarLander-gld-seed3"][dirs["LunarLander-gld-seed3"].index("--max-env-steps") + 1], "5000000")
            overlays = [c for c in self.commands(stdout) if "--overlay" in c]
            self.assertEqual(len(overlays), 5)  # once per paper row, and LunarLander's ars and es rows
            for m in ("ars", "es"):
                ov = next(c for c in overlays if c[c.index("--overlay") + 1].endswith(f"LunarLander-{m}.toml"))
                self.assertIn(str(ROOT / f"configs/lunarlander-{m}-n32.toml"), ov)
                row = dirs[f"LunarLander-{m}-seed2"]
                self.assertEqual(row[row.index("--config") + 1], str(out / "overlays" / f"LunarLander-{m}.toml"))
            self.assertNotIn("--config", dirs["LunarLander-gld-seed1"])
            ars_ov = next(c for c in overlays if "LunarLander-ars-paper.toml" in c[c.index("--overlay") + 1])
            self.assertIn(str(ROOT / "configs/lunarlander-linear.toml"), ars_ov)
            self.assertIn("verify.episodes=100", ars_ov)
            report_cmd = self.commands(stdout)[-1]
            self.assertEqual(report_cmd[-2:], [str(out), str(out.parent / "docs")])

    def test_overrides_skip_resume_eval(self):
        with tempfile.TemporaryDirectory() as tmp:
            out = pathlib.Path(tmp) / "runs"
            hop = dict(task="Hopper", target=3120.0, budget=3_000_000, algo="hdca")
            write_run(out, "Hopper-hdca-seed1", means=[1.0], steps_per_iter=10, verified=None, **hop)  # -> eval
            write_run(out, "Hopper-hdca-seed2", means=[1.0], steps_per_iter=10, verified=ver(3200.0), **hop)  # verified
            d = write_run(out, "Hopper-hdca-seed3", means=[1.0], steps_per_iter=10, state="interrupted", **hop)
            (d / "checkpoints").mkdir()
            (d / "checkpoints" / "iter-000001.json").write_text("{}")
            write_run(out, "Hopper-hdca-paper-seed1", means=[1.0], steps_per_iter=10, legacy=True, **hop)  # older, -> eval
            stdout, stderr = self.run_script(out, "--dry-run", TASKS="Hopper", METHODS="hdca-paper hdca",
                                             SEEDS_Hopper="1 2 3 4", SEEDS_PAPER_Hopper="1 2", BUDGET_Hopper="3000000",
                                             BUDGET_PAPER_Hopper="7000000")
            cmds = self.commands(stdout)
            evals = [c for c in cmds if "eval" in c]
            self.assertEqual(sorted(pathlib.Path(c[c.index("eval") + 1]).name for c in evals),
                             ["Hopper-hdca-paper-seed1", "Hopper-hdca-seed1"])
            self.assertEqual(evals[0][-2:], [">", str(out / "Hopper-hdca-paper-seed1" / "eval-100.json")])
            self.assertIn("--seed", evals[0])
            resume = [c for c in cmds if "resume" in c]
            self.assertEqual(len(resume), 1)
            self.assertEqual(resume[0][resume[0].index("resume") + 1], str(out / "Hopper-hdca-seed3"))
            starts = {pathlib.Path(c[c.index("--run-dir") + 1]).name: c for c in cmds if "start" in c}
            self.assertEqual(set(starts), {"Hopper-hdca-paper-seed2", "Hopper-hdca-seed4"})
            self.assertEqual(starts["Hopper-hdca-paper-seed2"][starts["Hopper-hdca-paper-seed2"].index("--max-env-steps") + 1], "7000000")
            self.assertIn("older layout", stderr)
            self.assertFalse((out / "overlays").exists())
            self.assertFalse((out / "Hopper-hdca-seed1" / "eval-100.json").exists())

    def test_every_registry_task_has_rows(self):
        # The script's task list is the registry's (native_tasks.json), so a task added there runs
        # here with no edit: its config is configs/<task>.toml, and without a configs/paper/ file
        # it has no hdca-paper row. Ant's row has the 30M budget.
        native = json.loads((ROOT / "python" / "hdca_farm" / "native_tasks.json").read_text())["tasks"]
        with tempfile.TemporaryDirectory() as tmp:
            out = pathlib.Path(tmp) / "runs"
            stdout, _ = self.run_script(out, "--dry-run", TASKS=" ".join(native), METHODS="hdca-paper hdca")
            starts = [c for c in self.commands(stdout) if "start" in c]
            for task in native:
                self.assertTrue((ROOT / "configs" / f"{task.lower()}.toml").exists(), task)
                rows = {pathlib.Path(c[c.index("--run-dir") + 1]).name for c in starts if c[c.index("--env") + 1] == task}
                expect = {f"{task}-hdca-seed{s}" for s in ((1, 2, 3, 4, 5) if task in ("Swimmer", "Hopper") else (1, 2, 3))}
                if (ROOT / "configs" / "paper" / f"{task.lower()}.toml").exists():
                    expect |= {n.replace("-hdca-", "-hdca-paper-") for n in expect}
                self.assertEqual(rows, expect, task)
            ant = next(c for c in starts if c[c.index("--env") + 1] == "Ant")
            self.assertEqual(ant[ant.index("--max-env-steps") + 1], "30000000")
            self.assertIn("Humanoid", report.TITLE)
            self.assertEqual(report.TITLE["Ant"], "Ant-v5")

    def test_bad_arguments(self):
        with tempfile.TemporaryDirectory() as tmp:
            out = pathlib.Path(tmp) / "runs"
            env = dict(os.environ, OUT=str(out), REPRO_BIN="/nonexistent", TASKS="Pong")
            p = subprocess.run([str(ROOT / "scripts" / "reproduce"), "--dry-run"], env=env, capture_output=True, text=True, timeout=60)
            self.assertEqual(p.returncode, 2)
            self.assertIn("unknown task Pong", p.stderr)
            p = subprocess.run([str(ROOT / "scripts" / "reproduce"), "--bogus"], env=env, capture_output=True, text=True, timeout=60)
            self.assertEqual(p.returncode, 2)
            p = subprocess.run([str(ROOT / "scripts" / "reproduce"), "--help"], env=env, capture_output=True, text=True, timeout=60)
            self.assertEqual(p.returncode, 0)
            self.assertIn("--report-only", p.stdout)


@unittest.skipUnless(HAVE_MPL, "matplotlib missing")
class ReportOnly(Fixture):
    """scripts/reproduce --report-only: the report from the runs, into DOCS, no runs and no build."""

    def test_report_only(self):
        docs2 = self.docs.parent / "docs2"
        env = dict(os.environ, OUT=str(self.out), DOCS=str(docs2), REPRO_BIN="/nonexistent/hdca-farm",
                   REPRO_PYTHON=sys.executable)
        p = subprocess.run([str(ROOT / "scripts" / "reproduce"), "--report-only"], env=env, capture_output=True, text=True,
                           timeout=120)
        self.assertEqual(p.returncode, 0, p.stderr)
        text = (docs2 / "reproduction.md").read_text()
        self.assertEqual(table_rows(text, "Hopper-v5")[0]["HDCA (paper)"][1], "2 / 3")
        self.assertTrue((docs2 / "curve-hopper.png").exists())
        self.assertFalse((self.out / "Hopper-ars-seed1" / "eval-100.json").exists())


class StrictBudget(unittest.TestCase):
    """A verified stop after the run's budget (in the iteration that crossed it) is a failure, for
    every method: the count, the steps to success, the summary and the final-policy cell."""

    def setUp(self):
        self.tmp = tempfile.TemporaryDirectory()
        base = pathlib.Path(self.tmp.name)
        out = base / "runs"
        hc = dict(task="HalfCheetah", target=3430.0, budget=5_000_000, steps_per_iter=100_000)
        # HDCA: seed 1 verified in the 51st iteration, which crossed the 5M budget (5.1M); seed 2
        # exactly at the budget (5.0M); seed 3 spent its budget.
        write_run(out, "HalfCheetah-hdca-seed1", algo="hdca", means=[1000.0] * 50 + [3500.0], verified=ver(3450.0), **hc)
        write_run(out, "HalfCheetah-hdca-seed2", algo="hdca", means=[1000.0] * 49 + [3500.0], verified=ver(3460.0), **hc)
        write_run(out, "HalfCheetah-hdca-seed3", algo="hdca", means=[1000.0] * 51, eval100=(2000.0, 50.0), **hc)
        # ARS: seed 1 verified after the budget too, seed 2 well within it.
        write_run(out, "HalfCheetah-ars-seed1", algo="ars", means=[1000.0] * 52 + [3600.0], verified=ver(3440.0), **hc)
        write_run(out, "HalfCheetah-ars-seed2", algo="ars", means=[1000.0] * 9 + [3600.0], verified=ver(3470.0), **hc)
        self.text = report.main(out, base / "docs")
        self.runs = report.load_runs(out)["HalfCheetah"]

    def tearDown(self):
        self.tmp.cleanup()

    def test_a_verified_stop_after_the_budget_is_not_a_success(self):
        late = self.runs[("hdca", False)][0]
        self.assertEqual((late.seed, late.env_steps, late.budget), (1, 5_100_000, 5_000_000))
        self.assertIsNotNone(late.verified)
        self.assertFalse(late.success)
        self.assertTrue(late.after_budget)
        at_budget = self.runs[("hdca", False)][1]
        self.assertEqual(at_budget.env_steps, 5_000_000)
        self.assertTrue(at_budget.success)
        rows, sec = table_rows(self.text, "HalfCheetah-v5")
        hdca, ars = rows["HDCA (ours)"], rows["ARS"]
        self.assertEqual(hdca[1], "1 / 3")
        self.assertEqual(hdca[2], "5.00 M (one run)")  # seed 2 only
        self.assertIn("s1: 3450.0 ± 20.0 (verified at 5,100,000 env steps: after the budget)", hdca[6])
        self.assertIn("s2: 3460.0 ± 20.0 ✓", hdca[6])
        self.assertIn("s3: 2000.0 ± 50.0", hdca[6])
        self.assertEqual(ars[1], "1 / 2")
        self.assertEqual(ars[2], "1.00 M (one run)")
        self.assertIn("s1: 3440.0 ± 20.0 (verified at 5,300,000 env steps: after the budget)", ars[6])
        self.assertIn("Verified: HDCA (ours) 1/3, ARS 1/2.", sec)
        self.assertIn("Strict budget: a verified stop after the run's env-step budget", sec)
        self.assertIn("The budget is strict, for every method", self.text)


if __name__ == "__main__":
    unittest.main()
