"""A resumable study: a grid of variants x seeds x tasks under env-step budgets, run one after
another on the farm, then a Markdown section with tables and learning curves in a report.

    python -m hdca_research.study PLAN.toml [--report-only] [--dry-run]   # research/ on PYTHONPATH
    python -m hdca_research.study PLAN.toml --count        # how many runs the plan has
    python -m hdca_research.study PLAN.toml --only K       # run the K-th (0-based) alone, no report

Use it through scripts/study, which provisions and builds first. The plans are in
research/plans/, their format in docs/formats.md ("Study plan"). A run succeeds iff it stopped
verified within the plan's budget (verified_within_budget: status.json `verified` is an object and
its `env_steps`, verification included, are at most the budget); every other finished run, a
verified stop after the budget included, is censored at its budget.
"""

import argparse
import datetime
import json
import math
import os
import pathlib
import re
import shlex
import shutil
import signal
import statistics
import subprocess
import sys
import time
from dataclasses import dataclass, field

import tomllib

from . import runs_archive

ROOT = pathlib.Path(__file__).resolve().parents[2]
# STUDY_BIN: a copy of the binary to run (so a rebuild during a long study cannot change it).
BIN = pathlib.Path(os.environ["STUDY_BIN"]) if os.environ.get("STUDY_BIN") else ROOT / "target" / "release" / "hdca-farm"
NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]*$")  # plan and variant names become paths


# --- statistics -------------------------------------------------------------------------------


def mann_whitney_u(x, y):
    """One-sided Mann-Whitney U test of H1: values in `x` tend to be SMALLER than in `y`.

    U counts the pairs (x_i, y_j) with x_i < y_j, ties counting 1/2 (so E[U] = n1 n2 / 2 under
    H0). p comes from the normal approximation with the tie correction of the variance and a
    continuity correction of 1/2. +inf is an ordinary (largest) value, tied with other +infs.
    Returns (U, z, p); z is nan and p is 1 when every value is tied (no evidence either way),
    and None is returned when a sample is empty.
    """
    n1, n2 = len(x), len(y)
    if n1 == 0 or n2 == 0:
        return None
    u = sum(1.0 if a < b else 0.5 if a == b else 0.0 for a in x for b in y)
    n = n1 + n2
    counts = {}
    for v in list(x) + list(y):
        counts[v] = counts.get(v, 0) + 1
    ties = sum(t**3 - t for t in counts.values())
    var = n1 * n2 / 12.0 * ((n + 1) - ties / (n * (n - 1)))
    if var <= 0:
        return u, math.nan, 1.0
    z = (u - n1 * n2 / 2.0 - 0.5) / math.sqrt(var)
    return u, z, 0.5 * math.erfc(z / math.sqrt(2.0))


def quantile(xs, q):
    """Linear interpolation between order statistics (numpy's default), for any n >= 1."""
    xs = sorted(xs)
    pos = (len(xs) - 1) * q
    lo = math.floor(pos)
    hi = min(lo + 1, len(xs) - 1)
    return xs[lo] + (xs[hi] - xs[lo]) * (pos - lo)


def interp(points, x):
    """Piecewise-linear value of sorted (x, y) points at x; None outside their range."""
    if not points or x < points[0][0] or x > points[-1][0]:
        return None
    for (x0, y0), (x1, y1) in zip(points, points[1:]):
        if x0 <= x <= x1:
            return y0 if x1 == x0 else y0 + (y1 - y0) * (x - x0) / (x1 - x0)
    return points[-1][1]


def median_curve(curves, grid):
    """Per grid point: (x, median, min, max) over the curves that cover it (a run that stopped
    earlier no longer counts), skipping points no curve covers."""
    out = []
    for x in grid:
        vals = [v for v in (interp(c, x) for c in curves) if v is not None]
        if vals:
            out.append((x, statistics.median(vals), min(vals), max(vals)))
    return out


# --- the success rule -------------------------------------------------------------------------


def stop_env_steps(run):
    """The env steps a run had spent when it stopped: status.json `env_steps` (the run's total,
    the verification episodes included; hdca-farm writes the same number on the stopping metrics
    line), else the last metrics line's; None when neither says. `run`: anything with `status` (a
    dict) and `metrics` (a list of dicts), a study or a reproduction run."""
    steps = run.status.get("env_steps")
    if steps is None and run.metrics:
        steps = run.metrics[-1].get("env_steps")
    return steps


def verified_stop(run):
    """Whether a run finished on a verified stop (status.json `verified` is an object), within its
    budget or not."""
    return run.status.get("state") == "finished" and isinstance(run.status.get("verified"), dict)


def verified_within_budget(run, budget):
    """The success rule of every report, for every method alike (strict budgets, issue 30): a run
    succeeds iff it finished on a verified stop and had spent at most `budget` env steps when it
    stopped (stop_env_steps: the run's total, verification included).

    hdca-farm checks `--max-env-steps` only when an iteration ends, so the iteration that crosses
    the budget still runs, and its verification may pass: such a stop comes after the budget and
    is a failure (+inf in a rank test). A stop exactly at the budget is a success. A verified run
    whose env steps at the stop are unknown is a failure; budget None (no env-step budget) holds
    no run back."""
    if not verified_stop(run):
        return False
    steps = stop_env_steps(run)
    return steps is not None and (budget is None or steps <= budget)


STRICT_BUDGET = ("Strict budget: a verified stop after the budget is a failure. A run counts as verified only if its "
                 "env steps at the stop (the verification episodes included) are at most the plan's {budget:,}; "
                 "hdca-farm ends a run at the end of the iteration that crosses the budget, and a verified stop in that "
                 "iteration is shown as \"after the budget\" and counted as a failure (+∞ in the rank test), for every "
                 "variant alike.")


# --- TOML overlays ----------------------------------------------------------------------------


def _toml_key(k):
    return k if re.fullmatch(r"[A-Za-z0-9_-]+", k) else _toml_value(k)


def _toml_value(v):
    if isinstance(v, bool):  # before int: bool is an int
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)  # shortest round-trip form; 1e-05 and 5.0 are valid TOML floats
    if isinstance(v, str):
        esc = v.replace("\\", "\\\\").replace('"', '\\"')
        esc = re.sub(r"[\x00-\x1f\x7f]", lambda m: f"\\u{ord(m.group()):04x}", esc)
        return f'"{esc}"'
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(e) for e in v) + "]"
    raise TypeError(f"cannot write {v!r} ({type(v).__name__}) as TOML")


def toml_dumps(doc):
    """TOML text of a dict of scalars, lists of scalars and (nested) tables of those."""
    lines = []

    def table(d, prefix):
        for k, v in d.items():
            if not isinstance(v, dict):
                lines.append(f"{_toml_key(k)} = {_toml_value(v)}")
        for k, v in d.items():
            if isinstance(v, dict):
                name = f"{prefix}.{_toml_key(k)}" if prefix else _toml_key(k)
                lines.append("")
                lines.append(f"[{name}]")
                table(v, name)

    table(doc, "")
    return "\n".join(lines).lstrip("\n") + "\n"


def apply_set(doc, settings):
    """Apply dotted keys ("section.key" = value) to a nested dict, in place."""
    for dotted, value in settings.items():
        *path, last = dotted.split(".")
        d = doc
        for part in path:
            d = d.setdefault(part, {})
            if not isinstance(d, dict):
                raise ValueError(f"set: {dotted}: {part} is not a table")
        d[last] = value
    return doc


# --- plans ------------------------------------------------------------------------------------


@dataclass
class Variant:
    name: str
    algo: str
    config: str = ""  # path of a --config overlay as written in the plan ("" = task defaults)
    set: dict = field(default_factory=dict)
    reuse: list = field(default_factory=list)  # ["PLAN/VARIANT", ...]: copy (or extend) those variants'
    # finished runs when their config is this one's (the first source that has the seed's run)


@dataclass
class Plan:
    path: pathlib.Path
    name: str
    report: pathlib.Path
    phase: str
    tasks: list
    seeds: list
    budget: int
    workers: int
    baseline: str
    variants: list
    out: pathlib.Path

    def run_dir(self, task, variant, seed):
        return self.out / slug(task) / variant / f"seed{seed}"


def slug(text):
    """A task name as a path component ("gym:LunarLanderContinuous-v3" has a colon)."""
    return re.sub(r"[^A-Za-z0-9._-]+", "-", text).strip("-")


def resolve(p):
    p = pathlib.Path(p)
    return p if p.is_absolute() else ROOT / p


def load_plan(path):
    path = pathlib.Path(path)
    raw = tomllib.loads(path.read_text())
    known = {"name", "report", "phase", "tasks", "seeds", "budget", "workers", "baseline", "variants", "out"}
    unknown = set(raw) - known
    if unknown:
        raise SystemExit(f"study: {path}: unknown plan keys {sorted(unknown)}")
    try:
        variants = []
        for vname, v in raw["variants"].items():
            extra = set(v) - {"algo", "config", "set", "reuse"}
            if extra or not NAME_RE.match(vname):
                raise SystemExit(f"study: {path}: variant {vname!r}: bad name or unknown keys {sorted(extra)}")
            reuse = v.get("reuse", [])
            reuse = [reuse] if isinstance(reuse, str) else reuse
            for r in reuse:
                if not (isinstance(r, str) and r.count("/") == 1 and all(NAME_RE.match(x) for x in r.split("/"))):
                    raise SystemExit(f"study: {path}: variant {vname!r}: reuse must be \"PLAN/VARIANT\" or a list of "
                                     f"them, not {r!r}")
            variants.append(Variant(vname, v["algo"], v.get("config", ""), dict(v.get("set", {})), reuse))
        plan = Plan(
            path=path,
            name=raw["name"],
            report=resolve(raw["report"]),
            phase=raw["phase"],
            tasks=list(raw["tasks"]),
            seeds=[int(s) for s in raw["seeds"]],
            budget=int(raw["budget"]),
            workers=int(raw.get("workers", 2)),
            baseline=raw["baseline"],
            variants=variants,
            out=resolve(raw.get("out", f"runs/study/{raw['name']}")),
        )
    except KeyError as e:
        raise SystemExit(f"study: {path}: missing plan key {e}") from None
    if not NAME_RE.match(plan.name):
        raise SystemExit(f"study: {path}: bad plan name {plan.name!r}")
    if plan.phase not in ("tuning", "confirmation"):
        raise SystemExit(f"study: {path}: phase must be \"tuning\" or \"confirmation\"")
    for v in variants:
        if v.config and not resolve(v.config).is_file():
            raise SystemExit(f"study: {path}: variant {v.name}: config {v.config} not found")
    if plan.baseline not in [v.name for v in variants]:
        raise SystemExit(f"study: {path}: baseline {plan.baseline!r} is not a variant")
    return plan


# --- running ----------------------------------------------------------------------------------


def read_json(p):
    try:
        return json.loads(p.read_text())
    except (OSError, ValueError):
        return None


def read_metrics(d):
    """The iterations of run folder d's metrics.jsonl (none if it has none)."""
    metrics = []
    if (d / "metrics.jsonl").exists():
        for line in (d / "metrics.jsonl").read_text().splitlines():
            try:
                metrics.append(json.loads(line))
            except ValueError:
                pass  # a line cut short by a crash
    return metrics


def overlay_path(plan, task, variant):
    """The --config file of a variant: its config as is, or (with `set`) a merged overlay written
    next to its seed folders, so the exact file each run used stays with the runs."""
    if variant.set:
        return plan.out / slug(task) / variant.name / "overlay.toml"
    return resolve(variant.config) if variant.config else None


def write_overlay(plan, task, variant):
    if not variant.set:
        return
    doc = tomllib.loads(resolve(variant.config).read_text()) if variant.config else {}
    target = overlay_path(plan, task, variant)
    target.parent.mkdir(parents=True, exist_ok=True)
    source = variant.config or "task defaults"
    text = f"# Written by scripts/study for {plan.name}/{variant.name}: {source} + set\n" + toml_dumps(apply_set(doc, variant.set))
    # Whole or not at all: the tasks of a job array write it at once while others read it.
    tmp = target.with_name(f".{target.name}.{os.getpid()}.tmp")
    tmp.write_text(text)
    os.replace(tmp, target)


def has_checkpoint(d):
    # `start` refuses a folder holding checkpoints and `resume` needs one; a run interrupted
    # before its first checkpoint simply starts again.
    return any((d / "checkpoints").glob("iter-*.json"))


def plan_runs(plan):
    """Every run of the plan, in order: (task, variant, seed, dir, action, argv), where action is
    "skip" (finished), "resume" (has a checkpoint) or "start"."""
    out = []
    for task in plan.tasks:
        for v in plan.variants:
            for seed in plan.seeds:
                d = plan.run_dir(task, v.name, seed)
                status = read_json(d / "status.json") or {}
                common = ["--workers", str(plan.workers), "--max-env-steps", str(plan.budget)]
                if status.get("state") == "finished":
                    action, argv = "skip", None
                elif has_checkpoint(d):
                    action, argv = "resume", [str(BIN), "--log-level", "warn", "resume", str(d), *common]
                else:
                    action = "start"
                    argv = [str(BIN), "--log-level", "warn", "start", "--env", task, "--algo", v.algo, "--seed", str(seed),
                            *common, "--max-iterations", "100000", "--run-dir", str(d)]
                    overlay = overlay_path(plan, task, v)
                    if overlay:
                        argv += ["--config", str(overlay)]
                out.append((task, v, seed, d, action, argv))
    return out


def outcome(d, budget=None):
    status = read_json(d / "status.json") or {}
    ver = status.get("verified")
    steps = status.get("env_steps")
    run = read_run(d, None, budget)
    tail = f"iteration {status.get('iteration', '?')} | "
    tail += f"{fmt_steps(steps)} env steps" if steps is not None else "env steps unknown"
    tail += f" | {fmt_secs(status.get('elapsed_s'))}"
    if isinstance(ver, dict):
        late = "" if run is None or verified_within_budget(run, budget) else ", after the budget (a failure: strict budget)"
        return f"verified {ver['mean']:.1f} ± {ver['std']:.1f} ({ver['episodes']} episodes){late} | {tail}"
    return f"{status.get('state', 'no status')}, not verified ({status.get('stop') or status.get('error') or 'no stop'}) | {tail}"


def run_child(argv, log):
    """Run one hdca-farm process; returns its exit code. On Ctrl-C the terminal already sent
    SIGINT to the whole process group, so the run checkpoints and stops by itself; we forward
    one SIGINT in case only we got it, wait, and re-raise so the study stops."""
    proc = subprocess.Popen(argv, cwd=ROOT, stdout=log, stderr=subprocess.STDOUT)
    try:
        return proc.wait()
    except KeyboardInterrupt:
        try:
            try:
                proc.wait(timeout=3)
            except subprocess.TimeoutExpired:
                proc.send_signal(signal.SIGINT)
                proc.wait()
        except KeyboardInterrupt:  # a second Ctrl-C: do not wait any longer
            proc.kill()
            proc.wait()
        raise


def archived(plan):
    """Whether the plan's runs are below runs/, where the run archive keeps them
    (research/archive/study/PLAN.jsonl)."""
    try:
        runs_archive.archive_file(plan.out)
        return True
    except runs_archive.ArchiveError:
        return False


def archive_run(plan, task, v, d, missing=False):
    """Keep a finished run (and its variant's overlay) in the run archive for the next checkout;
    with missing, only what the archive lacks."""
    if not archived(plan) or not runs_archive.is_finished(d):
        return
    paths = [d]
    if v.set and overlay_path(plan, task, v).is_file():
        paths.append(overlay_path(plan, task, v))
    runs_archive.save_paths(paths, missing)


def restore_archived(plan):
    """Bring back the plan's finished runs from the run archive that runs/ lacks (a new checkout)."""
    if archived(plan):
        n = runs_archive.restore(plan.out)
        if n:
            print(f"study: {n} run(s) restored from {runs_archive.show(runs_archive.archive_file(plan.out))}",
                  file=sys.stderr)


def comparable(config_text):
    """A resolved config.toml without its comment lines (the header names how it was made)."""
    return [ln for ln in config_text.splitlines() if ln.strip() and not ln.lstrip().startswith("#")]


BUDGET_RE = re.compile(r"^\s*max-env-steps\s*=")

def budget_of(config_text):
    """The [stop] max-env-steps of a resolved config.toml, or None."""
    return tomllib.loads(config_text).get("stop", {}).get("max-env-steps")


def extendable(src_dir, status):
    """Whether the finished run in src_dir (with a smaller budget than this plan's) can be carried
    on instead of being run again: it stopped on that budget, not on its target, and it still has
    the checkpoints `resume` needs. (A run that verified needs no extension: the budget only ends
    a run at an iteration's end, so under a larger one it is the same run.)"""
    return str(status.get("stop", "")).startswith("environment-step budget") and has_checkpoint(src_dir)


def try_reuse(plan, task, v, seed, d, sources):
    """try_reuse_from each of v.reuse's sources in turn; the first that gives a run wins."""
    for spec in v.reuse:
        if (src := try_reuse_from(plan, task, v, spec, seed, d, sources)) is not None:
            return src
    return None


def try_reuse_from(plan, task, v, spec, seed, d, sources):
    """Copy the finished run of spec ("PLAN/VARIANT", a plan next to this one) for this task
    and seed into d when its resolved config.toml is exactly the one this run would train with
    (`hdca-farm config` with the same flags): the same config and seed give the same bytes, so
    running it again would only spend env steps. Returns where it came from, or None.

    A plan with a larger budget than the source's may reuse it too, when the configs differ only
    in max-env-steps: a run that verified is copied as it is (the budget only ends a run at an
    iteration's end, so it is the same run), and a run that spent its budget is copied with its
    checkpoints and marked `"extend": true` in reused.json; the caller then resumes it to this
    plan's budget, and only the env steps after the copy count as spent here."""
    src_name, src_variant = spec.split("/")
    if src_name not in sources:
        src_path = plan.path.parent / f"{src_name}.toml"
        sources[src_name] = load_plan(src_path) if src_path.is_file() else None
        if sources[src_name] is not None:
            restore_archived(sources[src_name])
    src = sources[src_name]
    if src is None:
        print(f"study: reuse {spec}: no plan {plan.path.parent / (src_name + '.toml')}", file=sys.stderr)
        return None
    src_dir = src.run_dir(task, src_variant, seed)
    if d.exists() or not runs_archive.is_finished(src_dir) or not (src_dir / "config.toml").is_file():
        return None  # (a folder left by a start that never checkpointed is run again, not mixed)
    argv = [str(BIN), "config", "--env", task, "--algo", v.algo, "--seed", str(seed), "--max-env-steps", str(plan.budget),
            "--max-iterations", "100000"]
    if overlay_path(plan, task, v):
        argv += ["--config", str(overlay_path(plan, task, v))]
    res = subprocess.run(argv, cwd=ROOT, capture_output=True, text=True)
    if res.returncode != 0:
        print(f"study: reuse {spec}: `{shlex.join(argv)}` failed ({res.stderr.strip()}); running instead", file=sys.stderr)
        return None
    # The source's config as `resume` reads it: in today's layout, and complete (a key added since
    # it ran takes its declared default, which is how the build that ran it behaved).
    src_argv = [str(BIN), "config", "--of", str(src_dir)]
    src_res = subprocess.run(src_argv, cwd=ROOT, capture_output=True, text=True)
    if src_res.returncode != 0:
        print(f"study: reuse {spec}: `{shlex.join(src_argv)}` failed ({src_res.stderr.strip()}); running instead",
              file=sys.stderr)
        return None
    src_config = src_res.stdout
    src_status = read_json(src_dir / "status.json") or {}
    theirs = comparable(src_config)
    mine = comparable(res.stdout)
    extend = False
    if mine != theirs:
        strip = lambda lines: [ln for ln in lines if not BUDGET_RE.match(ln)]  # noqa: E731
        my_budget, src_budget = budget_of(res.stdout), budget_of(src_config)
        verified = isinstance(src_status.get("verified"), dict)
        if strip(mine) != strip(theirs) or my_budget is None or src_budget is None or src_budget >= my_budget:
            print(f"study: reuse {spec} seed {seed}: its resolved config differs from this variant's; running instead", file=sys.stderr)
            return None
        if not verified:
            if not extendable(src_dir, src_status):
                print(f"study: reuse {spec} seed {seed}: its run had a smaller budget and cannot be extended (it did "
                      "not stop on that budget, or has no checkpoint left); running instead", file=sys.stderr)
                return None
            extend = True
    # An extension keeps the checkpoints and leaves the source's status.json out: the folder is
    # then an unfinished run, which a study interrupted before the resume takes up again.
    ignore = ("lock", "status.json") if extend else ("checkpoints", "lock")
    shutil.copytree(src_dir, d, ignore=shutil.ignore_patterns(*ignore))
    rel = src_dir.resolve().relative_to(ROOT) if src_dir.resolve().is_relative_to(ROOT) else src_dir
    meta = {"from": str(rel), "plan": src_name, "variant": src_variant}
    if extend:
        meta |= {"extend": True, "env_steps": src_status.get("env_steps", 0)}
    (d / "reused.json").write_text(json.dumps(meta, indent=2) + "\n")
    return rel


def execute(plan, dry_run, only=None):
    """Run the plan's runs in order (with `only`, just the one at that 0-based index: one task of
    a Slurm job array, scripts/slurm/study.sbatch); returns the heads of the runs that failed."""
    if dry_run and archived(plan):
        print(f"# restore the finished runs archived in {runs_archive.archive_file(plan.out)} that {plan.out} lacks")
    runs = plan_runs(plan)
    failed = []
    sources = {}  # reuse: source plans, loaded (and restored) once
    log_path = plan.out / "log.txt"
    if not dry_run:
        plan.out.mkdir(parents=True, exist_ok=True)
    if only is not None and not 0 <= only < len(runs):
        raise SystemExit(f"study: --only {only}: the plan has runs 0 to {len(runs) - 1}")
    for k, (task, v, seed, d, action, argv) in enumerate(runs, 1):
        if only is not None and k - 1 != only:
            continue
        head = f"study: [{k}/{len(runs)}] {task} {v.name} seed {seed}"
        if action == "skip":
            print(f"{head} finished, skipped", file=sys.stderr)
            if not dry_run:
                archive_run(plan, task, v, d, missing=True)  # finished before the archive existed
            continue
        if dry_run:
            if action == "start" and v.reuse:
                print(f"# reuse {' or '.join(v.reuse)} seed {seed} if its resolved config matches, else:")
            if action == "start" and v.set:
                print(f"# write {overlay_path(plan, task, v)} ({v.config or 'task defaults'} + {v.set})")
            print(shlex.join(argv))
            continue
        if action == "start":
            write_overlay(plan, task, v)
            if v.reuse and (src := try_reuse(plan, task, v, seed, d, sources)) is not None:
                if not (read_json(d / "reused.json") or {}).get("extend"):
                    print(f"{head}: copied from {src} (the same run: the same resolved config, or a run that verified "
                          f"within a smaller budget): {outcome(d, plan.budget)}", file=sys.stderr)
                    archive_run(plan, task, v, d)
                    continue
                print(f"{head}: copied from {src} at its budget, to be extended", file=sys.stderr)
                action, argv = "extend", [str(BIN), "--log-level", "warn", "resume", str(d), "--workers", str(plan.workers),
                                          "--max-env-steps", str(plan.budget)]
        print(f"{head} ({action}, budget {fmt_steps(plan.budget)} env steps) ...", file=sys.stderr)
        with open(log_path, "a") as log:
            log.write(f"\n=== {datetime.datetime.now().isoformat(timespec='seconds')} {head}: {' '.join(argv)}\n")
            log.flush()
            rc = run_child(argv, log)
        if rc in (130, -signal.SIGINT, -signal.SIGTERM):  # the run was interrupted: stop the study too
            raise KeyboardInterrupt
        if rc != 0:
            failed.append(head)
            print(f"{head}: exit {rc}, see {log_path}", file=sys.stderr)
        else:
            print(f"{head}: {outcome(d, plan.budget)}", file=sys.stderr)
            archive_run(plan, task, v, d)
    return failed


# --- report -----------------------------------------------------------------------------------


@dataclass
class Run:
    seed: int
    done: bool  # status.json says finished
    status: dict
    metrics: list
    target: float | None
    reused: bool = False  # copied from another plan's identical run (reused.json): no new env steps
    prior_steps: int = 0  # extended from another plan's run: the env steps spent there, not here
    budget: int | None = None  # the plan's env-step budget, which a success must stop within

    @property
    def success(self):
        return verified_within_budget(self, self.budget)

    @property
    def after_budget(self):
        """A verified stop that came after the budget: a failure."""
        return verified_stop(self) and not self.success

    @property
    def env_steps(self):
        steps = stop_env_steps(self)
        return 0 if steps is None else steps


def read_run(d, seed, budget=None):
    """The run in folder d, or None when it never got going. budget: the env-step budget its
    success is judged by (the plan's; its own config.toml may name a smaller one, from the plan it
    was copied or extended from)."""
    if not d.is_dir():
        return None
    metrics = read_metrics(d)
    status = read_json(d / "status.json") or {}
    if not metrics and not status:
        return None
    target = None
    if (d / "config.toml").exists():
        target = tomllib.loads((d / "config.toml").read_text()).get("stop", {}).get("target")
    reused = read_json(d / "reused.json") if (d / "reused.json").is_file() else None
    if reused is not None and reused.get("extend"):
        return Run(seed, status.get("state") == "finished", status, metrics, target, False, int(reused.get("env_steps", 0)),
                   budget)
    return Run(seed, status.get("state") == "finished", status, metrics, target, reused is not None, 0, budget)


def regress_counts(run):
    """(accepted iterations with a best_mean and a next iteration, those whose next measured mean
    fell below best_mean - 10% of |target|): acceptances the next fresh measurement disowned."""
    if run.target is None:
        return 0, 0
    n = bad = 0
    for cur, nxt in zip(run.metrics, run.metrics[1:]):
        if cur.get("accepted") and cur.get("best_mean") is not None and nxt.get("mean") is not None:
            n += 1
            bad += nxt["mean"] < cur["best_mean"] - 0.1 * abs(run.target)
    return n, bad


def fmt_secs(s):
    if s is None:
        return "–"
    return f"{s:.0f} s" if s < 120 else f"{s / 60:.1f} min" if s < 7200 else f"{s / 3600:.1f} h"


def fmt_steps(x):
    return f"{x / 1e6:.2f}M" if x >= 1e6 or x == 0 else f"{x / 1e3:.1f}k"


def variant_row(v, runs, planned):
    done = [r for r in runs if r.done]
    succ = [r for r in done if r.success]
    if succ:
        steps = [r.env_steps for r in succ]
        to_hit = f"{fmt_steps(statistics.median(steps))} [{fmt_steps(quantile(steps, 0.25))}–{fmt_steps(quantile(steps, 0.75))}]"
        iters = f"{statistics.median(r.status.get('iteration', 0) for r in succ):g}"
        wall = fmt_secs(statistics.median(r.status.get("elapsed_s", 0.0) for r in succ))
    else:
        to_hit = iters = wall = "–"
    finals = []
    for r in sorted(runs, key=lambda r: r.seed):
        if r.success:
            ver = r.status["verified"]
            finals.append(f"s{r.seed}: {ver['mean']:.1f} ± {ver['std']:.1f} ✓")
        elif r.after_budget:
            ver = r.status["verified"]
            finals.append(f"s{r.seed}: {ver['mean']:.1f} ± {ver['std']:.1f}, verified at {r.env_steps:,} env steps: after the budget")
        else:
            mms = [m["mean_minus_std"] for m in r.metrics if m.get("mean_minus_std") is not None]
            finals.append(f"s{r.seed}: best {max(mms):.1f}" if mms else f"s{r.seed}: –")
    n_acc = n_bad = 0
    for r in runs:
        a, b = regress_counts(r)
        n_acc, n_bad = n_acc + a, n_bad + b
    regress = f"{n_bad}/{n_acc} ({n_bad / n_acc:.0%})" if n_acc else "–"
    spent = sum(r.env_steps - r.prior_steps for r in runs if not r.reused)
    copied = sum(1 for r in runs if r.reused)
    extended = sum(1 for r in runs if r.prior_steps)
    notes = ([f"{copied} run{'s' if copied > 1 else ''} copied"] if copied else []) + ([f"{extended} extended"] if extended else [])
    cells = [f"`{v.name}`" + (f" ({', '.join(notes)} from {reuse_names(v)})" if notes else ""), f"{len(done)} / {planned}", f"{len(succ)} / {len(done)}", to_hit, iters, wall,
             "; ".join(finals) or "–", regress, fmt_steps(spent)]
    return "| " + " | ".join(cells) + " |", spent


def reuse_names(v):
    return " or ".join(f"`{r}`" for r in v.reuse)


def steps_to_success(runs):
    """Env steps to a verified stop of each finished run; +inf for those that did not succeed (a
    verified stop after the budget included)."""
    return [r.env_steps if r.success else math.inf for r in runs if r.done]


def plot_task(plan, task, by_variant, target, png):
    """Learning curves of one task; returns False when matplotlib is missing."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("study: matplotlib missing, no learning-curve PNG", file=sys.stderr)
        return False
    curves_of = {
        name: [[(m["env_steps"] / 1e6, m["mean"]) for m in r.metrics if m.get("env_steps") is not None and m.get("mean") is not None]
               for r in runs]
        for name, runs in by_variant.items()
    }
    xmax = max((c[-1][0] for cs in curves_of.values() for c in cs if c), default=0.0)
    grid = [xmax * i / 200 for i in range(201)]
    fig, ax = plt.subplots(figsize=(7.5, 4.2))
    for name, curves in curves_of.items():
        pts = median_curve([c for c in curves if c], grid)
        if not pts:
            continue
        xs, med, lo, hi = zip(*pts)
        # Markers when a line is too short to see (a run of one or two iterations).
        (line,) = ax.plot(xs, med, marker="o" if len(xs) <= 2 else None, label=f"{name} ({sum(1 for c in curves if c)} seeds)")
        ax.fill_between(xs, lo, hi, alpha=0.15, color=line.get_color())
    if target is not None:
        ax.axhline(target, color="grey", linestyle="--", linewidth=1, label=f"target {target:g}")
    ax.set_xlabel("env steps (millions)")
    ax.set_ylabel("mean true return, current policy")
    ax.set_title(f"{plan.name}: {task} (median and min–max over seeds)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(png, dpi=110)
    plt.close(fig)
    return True


REPORT_HEADER = """# Tuning study

Generated by `scripts/study`: one section per plan, between `study:NAME:begin` / `end` comment
markers, which each run of the study replaces (write outside them).

Protocol: settings are first compared in an ablation on tuning seeds (phase "tuning"); the
setting chosen there is then confirmed on fresh seeds against ARS V2-t run in the same study
(phase "confirmation"). A run succeeds only on a verified stop within its env-step budget: the
current policy's mean true return over 100 fresh episodes reached the task's target, with the
run's env steps at that stop (verification included) at most the budget; a run without one is
censored at its budget. The budget is strict, for every method: hdca-farm ends a run at the end
of the iteration that crosses it, and a verified stop in that iteration is a failure. Every env
step spent on tuning is counted: each section ends with the env steps its plan cost, over all of
its runs and variants.
"""


def section(plan, plots=True):
    today = datetime.date.today().isoformat()
    vnames = [v.name for v in plan.variants]
    out = [f"## {plan.name} ({plan.phase})", ""]
    out.append(f"Tasks: {', '.join(plan.tasks)}. Seeds: {', '.join(map(str, plan.seeds))}. Budget: {plan.budget:,} env steps "
               f"per run ({plan.workers} workers). Baseline: `{plan.baseline}`. Generated {today}.")
    rel = plan.path.resolve().relative_to(ROOT) if plan.path.resolve().is_relative_to(ROOT) else plan.path
    out += ["", f"Command: `scripts/study {rel}` (resumes; `--report-only` regenerates this section).", "", "Variants:", ""]
    for v in plan.variants:
        extra = ", set " + ", ".join(f"`{k} = {_toml_value(x)}`" for k, x in v.set.items()) if v.set else ""
        reuse = (f"; runs copied from {reuse_names(v)} where its resolved config is the same, or extended from its "
                 "smaller budget" if v.reuse else "")
        out.append(f"- `{v.name}`: `--algo {v.algo}`, config {f'`{v.config}`' if v.config else 'task defaults'}{extra}{reuse}")
    total = 0
    for task in plan.tasks:
        by_variant = {}
        for v in plan.variants:
            runs = [read_run(plan.run_dir(task, v.name, s), s, plan.budget) for s in plan.seeds]
            by_variant[v.name] = [r for r in runs if r is not None]
        target = next((r.target for rs in by_variant.values() for r in rs if r.target is not None), None)
        out += ["", f"### {task} (target {target:g})" if target is not None else f"### {task}", ""]
        out.append("| variant | runs done / planned | verified / done | env steps to verified stop: median [IQR] | "
                   "median iterations | median wall time | final policy, 100 episodes (✓) or best mean − std | "
                   "accept-then-regress | env steps spent |")
        out.append("|---|---|---|---|---|---|---|---|---|")
        for v in plan.variants:
            row, spent = variant_row(v, by_variant[v.name], len(plan.seeds))
            out.append(row)
            total += spent
        out += ["", "Medians, IQR (25–75%), iterations and wall time are over the verified runs. Accept-then-regress: "
                "of the iterations that accepted a candidate (with a recorded `best_mean`), the fraction whose next "
                "iteration measured the new policy below that `best_mean` − 10% of |target|.", "",
                STRICT_BUDGET.format(budget=plan.budget)]
        base = steps_to_success(by_variant[plan.baseline])
        tests = []
        for name in vnames:
            if name == plan.baseline:
                continue
            res = mann_whitney_u(steps_to_success(by_variant[name]), base)
            if res is None:
                tests.append(f"| `{name}` | {len(steps_to_success(by_variant[name]))} | {len(base)} | – | – | – |")
            else:
                u, z, p = res
                tests.append(f"| `{name}` | {len(steps_to_success(by_variant[name]))} | {len(base)} | {u:g} | "
                             f"{'n/a' if math.isnan(z) else f'{z:.3f}'} | {p:.4f} |")
        if tests:
            out += ["", f"Rank test against `{plan.baseline}`: a one-sided Mann–Whitney U test (normal approximation with "
                    "tie and continuity corrections, implemented in research/hdca_research/study.py) of H1 \"the variant's env steps to "
                    "a verified stop are stochastically smaller than the baseline's\", over the finished runs; a run "
                    "without a verified stop within the budget counts as +∞ (worse than any success, tied with other failures). U counts "
                    "the (variant run, baseline run) pairs the variant wins, ties ½ (E[U] = n₁n₂/2 under H0). With this "
                    "few seeds the approximation is rough and the power small: read p as a screen, not a proof.", "",
                    "| variant | n | n baseline | U | z | p (one-sided) |", "|---|---|---|---|---|---|", *tests]
        png = plan.report.parent / f"study-{plan.name}-{slug(task)}.png"
        if any(r.metrics for rs in by_variant.values() for r in rs) and plots and plot_task(plan, task, by_variant, target, png):
            out += ["", f"![{plan.name}: {task} learning curves]({png.name})", "",
                    "Curves: x = env steps (millions), y = mean true return of the current policy; line = median over "
                    "the seeds still running there (linear interpolation on a common grid; a run drops out where it "
                    "stopped), band = min–max, dashed = target."]
    out += ["", f"**Total env steps spent by this plan: {total:,} ({fmt_steps(total)})**, over all of its runs and "
            "variants: the env steps the tuning itself cost"
            + (" (runs copied from another plan are not counted, nor the env steps an extended run had spent there)."
               if any(v.reuse for v in plan.variants) else ".")]
    return "\n".join(out)


def write_report(plan, plots=True):
    """Write (replace) the plan's section of its report file."""
    begin, end = f"<!-- study:{plan.name}:begin -->", f"<!-- study:{plan.name}:end -->"
    block = f"{begin}\n{section(plan, plots)}\n{end}"
    text = plan.report.read_text() if plan.report.exists() else REPORT_HEADER
    i, j = text.find(begin), text.find(end)
    if i >= 0 and j > i:
        text = text[:i] + block + text[j + len(end):]
    else:
        text = text.rstrip("\n") + "\n\n" + block + "\n"
    plan.report.parent.mkdir(parents=True, exist_ok=True)
    plan.report.write_text(text)
    return plan.report


def _interrupt(signum, frame):
    # One SIGTERM is enough: Slurm sends it to every process of a job, and a batch script may
    # pass on another; a second must not count as the second Ctrl-C that kills the running
    # hdca-farm before its checkpoint (run_child). Only SIGINT escalates.
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    raise KeyboardInterrupt


def main(argv=None):
    ap = argparse.ArgumentParser(prog="scripts/study",
                                 description="Run a study plan (see research/plans/) and write its report section.")
    ap.add_argument("plan")
    ap.add_argument("--report-only", action="store_true", help="only regenerate the report from the runs that exist")
    ap.add_argument("--dry-run", action="store_true", help="print the commands it would run")
    ap.add_argument("--count", action="store_true", help="print how many runs the plan has (a job array's size)")
    ap.add_argument("--only", type=int, metavar="K",
                    help="run only the plan's K-th run (0-based, in --dry-run's order) and write no report: "
                         "one task of a job array (scripts/slurm/study.sbatch)")
    args = ap.parse_args(argv)
    if args.only is not None and args.report_only:
        ap.error("--only runs one run; --report-only runs none")
    # A study started in the background (`... &`, nohup) inherits an ignored SIGINT; take it back,
    # and stop on SIGTERM the same way: the running hdca-farm gets SIGINT, checkpoints and stops,
    # and the next `scripts/study PLAN` resumes it.
    signal.signal(signal.SIGINT, signal.default_int_handler)
    signal.signal(signal.SIGTERM, _interrupt)
    plan = load_plan(args.plan)
    if args.count:
        print(len(plan.tasks) * len(plan.variants) * len(plan.seeds))
        return 0
    failed = []
    if not args.dry_run:
        restore_archived(plan)
    if not args.report_only:
        if not args.dry_run and not BIN.exists():
            raise SystemExit(f"study: {BIN} missing (scripts/study builds it)")
        start = time.monotonic()
        try:
            failed = execute(plan, args.dry_run, args.only)
        except KeyboardInterrupt:
            print(f"\nstudy: interrupted; `scripts/study {args.plan}` resumes where it stopped", file=sys.stderr)
            return 130
        if args.dry_run:
            return 0
        if args.only is not None:
            return 1 if failed else 0
        print(f"study: runs done in {fmt_secs(time.monotonic() - start)}", file=sys.stderr)
    print(f"study: report section written to {write_report(plan)}", file=sys.stderr)
    if failed:
        print(f"study: {len(failed)} run(s) failed: {'; '.join(failed)}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
