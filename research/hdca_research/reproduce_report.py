"""Aggregate the runs of scripts/reproduce into docs/reproduction.md and docs/curve-<task>.png,
and write the merged --config overlays scripts/reproduce passes to its "paper" rows.

    python -m hdca_research.reproduce_report RUNS_DIR DOCS_DIR        # research/ on PYTHONPATH
    python -m hdca_research.reproduce_report --overlay OUT.toml --base A.toml [--base B.toml] [--set KEY=VALUE]

Runs are the folders RUNS_DIR/<Task>-<method>-seed<S> (method: hdca-paper, hdca, ars-paper, ars,
es, gld, cmaes, or a variant name starting with the algorithm, e.g. ars-n32). A run SUCCEEDS iff its
status.json `verified` is an object, a verified stop (the current policy's mean - std over its M
rollouts reached the target and V fresh episodes then averaged >= the target), within its budget
(config.toml [stop] max-env-steps): study.verified_within_budget, the study's own rule. Its env
steps (verification included) and the iteration of its stopping line are the cost of the success
(the iteration counts the updates made before it, the paper's count). Every other run is a failure
shown with the 100-episode evaluation of its final policy (RUN/eval-100.json) when there is one,
or with its verification when it verified after its budget.
Runs from older layouts (no `verified` anywhere) get their own rows, never counted as verified.

The overlay mode needs only the standard library (no matplotlib).
"""

import argparse
import datetime
import json
import os
import pathlib
import platform
import re
import shlex
import statistics
import sys
from dataclasses import dataclass, field

import tomllib

from . import study  # toml_dumps, apply_set, quantile, median_curve, fmt_secs, read_json/metrics, the success rule

ROOT = pathlib.Path(__file__).resolve().parents[2]

LUNAR = "gym:LunarLanderContinuous-v3"
TASKS = ["Swimmer", "Hopper", "HalfCheetah", "Walker2d", LUNAR]
SHORT = {LUNAR: "LunarLander"}  # the task as the first part of a run folder's name


def target_of(rows):
    """A task's target, from its runs' own config.toml ([stop] target): one source, the config the
    binary resolved (the task defaults hold the threshold; crates/hdca-tasks checks they agree)."""
    for _, rs in rows:
        for r in rs:
            t = r.cfg.get("stop", {}).get("target")
            if t is not None:
                return float(t)
    return None
# Titles (Gymnasium ids) of the native tasks from the registry's list (native_tasks.json, written
# from crates/hdca-tasks), so a new task needs no line here.
_NATIVE = json.loads((ROOT / "python" / "hdca_farm" / "native_tasks.json").read_text())["tasks"]
TITLE = {name: t["gym_id"] for name, t in _NATIVE.items()} | {LUNAR: "LunarLanderContinuous-v3"}
SLUG = {name: name.lower() for name in _NATIVE} | {LUNAR: "lunarlander"}
PAPER = {  # average training iterations (paper Tables 1 and 2); None = not in the paper
    "Swimmer": {"hdca": "2.2 ± 0.75", "ars": "25.6 ± 2.65", "gld": "2.2 ± 0.4", "es": None},
    "Hopper": {"hdca": "80.8 ± 30.9", "ars": "121 ± 34.9", "gld": "393 ± 245", "es": None},
    "HalfCheetah": {"hdca": "116 ± 72.8", "ars": "93.6 ± 11.3", "gld": "did not converge at 500", "es": None},
    LUNAR: {"hdca": "4.4 ± 0.80 (HDCA-10)", "ars": "20.8", "es": "18.4", "gld": None},
}
LABEL = {"hdca-paper": "HDCA (paper)", "hdca": "HDCA (ours)", "ars-paper": "ARS (paper)", "ars": "ARS", "es": "ES",
         "gld": "GLD", "cmaes": "CMA-ES", "abca": "ABCA"}
ORDER = ["hdca-paper", "hdca", "abca", "ars-paper", "ars", "es", "gld", "cmaes"]
# The rows scripts/reproduce runs by default (for the "not run yet" list).
STANDARD = {t: ["hdca-paper", "hdca", "ars", "es", "gld", "cmaes"] for t in TASKS}
STANDARD[LUNAR] = ["hdca-paper", "hdca", "ars-paper", "ars", "es", "gld", "cmaes"]
NAME_RE = re.compile(r"^(?P<task>[A-Za-z0-9]+)-(?P<method>.+)-seed(?P<seed>\d+)$")


# --- overlays ---------------------------------------------------------------------------------


def deep_merge(base, over):
    """`over`'s keys on top of `base` (tables merged key by key, other values replaced), in place."""
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(base.get(k), dict):
            deep_merge(base[k], v)
        else:
            base[k] = v
    return base


def parse_set(item):
    """"section.key=VALUE" (VALUE in TOML syntax: 100, 0.5, true, "text") -> (key, value)."""
    key, sep, text = item.partition("=")
    if not sep or not key.strip():
        raise SystemExit(f"reproduce_report: --set {item!r}: expected KEY=VALUE")
    try:
        value = tomllib.loads(f"v = {text.strip()}")["v"]
    except tomllib.TOMLDecodeError as e:
        raise SystemExit(f"reproduce_report: --set {item!r}: {e}") from None
    return key.strip(), value


def write_overlay(out, bases, settings):
    """One --config file: the base files merged in order, then the dotted settings."""
    doc = {}
    for b in bases:
        deep_merge(doc, tomllib.loads(pathlib.Path(b).read_text()))
    pairs = [parse_set(s) for s in settings]
    study.apply_set(doc, dict(pairs))
    parts = [rel(b) for b in bases] + [f"{k} = {study._toml_value(v)}" for k, v in pairs]
    out = pathlib.Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".tmp")
    tmp.write_text(f"# Written by scripts/reproduce: {' + '.join(parts)}\n" + study.toml_dumps(doc))
    tmp.replace(out)
    return out


# --- runs -------------------------------------------------------------------------------------


def rel(p):
    """A path as the report shows it: relative to the repository when inside it."""
    p = pathlib.Path(p)
    try:
        return str(p.resolve().relative_to(ROOT))
    except ValueError:
        return str(p)


@dataclass
class Run:
    path: pathlib.Path
    task: str
    method: str  # the row: hdca-paper, hdca, ars, ..., or a variant name
    algo: str
    seed: int
    cfg: dict
    metrics: list
    status: dict
    eval: dict | None
    command: str | None  # as recorded by scripts/reproduce when it started the run
    legacy: bool = field(default=False)  # an older layout: nothing says whether it was verified

    @property
    def finished(self):
        return self.status.get("state") == "finished"

    @property
    def verified(self):
        v = self.status.get("verified")
        return v if isinstance(v, dict) else None

    @property
    def success(self):
        return study.verified_within_budget(self, self.budget)

    @property
    def after_budget(self):
        """A verified stop that came after the run's budget: a failure."""
        return study.verified_stop(self) and not self.success

    @property
    def env_steps(self):
        steps = study.stop_env_steps(self)
        return 0 if steps is None else steps

    @property
    def elapsed(self):
        if self.status.get("elapsed_s") is not None:
            return self.status["elapsed_s"]
        return self.metrics[-1].get("elapsed_s") if self.metrics else None

    @property
    def stop_iteration(self):
        """The iteration of the verified stop: updates made before it (iterations count from 0)."""
        line = next((m for m in self.metrics if isinstance(m.get("verified"), dict)), None)
        return line["iteration"] if line is not None else self.status.get("iteration")

    @property
    def best(self):
        xs = [m["mean_minus_std"] for m in self.metrics if m.get("mean_minus_std") is not None]
        return max(xs) if xs else None

    @property
    def final(self):
        """(mean, std, episodes, a success?) of the final policy on fresh episodes, or None. A run
        that verified after its budget is shown with its verification, not as a success."""
        if self.finished and self.verified is not None:
            v = self.verified
            return v["mean"], v["std"], v.get("episodes"), self.success
        if self.eval and self.eval.get("mean") is not None:
            return self.eval["mean"], self.eval.get("std", 0.0), self.eval.get("episodes", 100), False
        return None

    @property
    def budget(self):
        return self.cfg.get("stop", {}).get("max-env-steps")

    @property
    def verify_episodes(self):
        return self.cfg.get("verify", {}).get("episodes", 0)


def load_run(d, commands_dir):
    """The run in folder d, or None when d is not a run (or never got going)."""
    m = NAME_RE.match(d.name)
    if not d.is_dir() or m is None:
        return None
    metrics = study.read_metrics(d)
    status = study.read_json(d / "status.json") or {}
    if not metrics and not status:
        return None
    cfg = {}
    if (d / "config.toml").exists():
        try:
            cfg = tomllib.loads((d / "config.toml").read_text())
        except tomllib.TOMLDecodeError:
            cfg = {}
    short = m["task"]
    task = cfg.get("task")
    if isinstance(task, dict):  # a [task] table: its name and the task's constructor arguments
        task = task.get("name")
    task = task or next((t for t, s in SHORT.items() if s == short), short)
    middle = m["method"]
    algo = cfg.get("algo") or re.split(r"[-+]", middle)[0]
    method = middle if middle.startswith(algo) else algo
    legacy = bool(metrics) and "verified" not in status and not any("verified" in x for x in metrics)
    ev = study.read_json(d / "eval-100.json")
    cmd_file = commands_dir / f"{d.name}.txt"
    command = cmd_file.read_text().strip() if cmd_file.exists() else None
    return Run(d, task, method, algo, int(m["seed"]), cfg, metrics, status, ev if isinstance(ev, dict) else None, command, legacy)


def load_runs(runs_dir):
    """{task: {(method, legacy): [Run, ...]}}"""
    runs_dir = pathlib.Path(runs_dir)
    out = {}
    for d in sorted(runs_dir.iterdir()):
        r = load_run(d, runs_dir / "commands")
        if r is not None:
            out.setdefault(r.task, {}).setdefault((r.method, r.legacy), []).append(r)
    for rows in out.values():
        for rs in rows.values():
            rs.sort(key=lambda r: r.seed)
    return out


# --- cells ------------------------------------------------------------------------------------


def fmt_m(x):
    return f"{x / 1e6:.2f} M"


def base_of(method):
    return re.split(r"[-+]", method)[0]


def row_label(method, legacy):
    name = LABEL.get(method, method.upper())
    return f"{name} — older run, no verification" if legacy else name


def paper_cell(task, method, legacy, methods_present):
    algo = base_of(method)
    fig = PAPER.get(task, {}).get(algo)
    if legacy:
        return "–"
    if method == f"{algo}-paper":
        return fig or "–"
    if method != algo:
        return "– (our variant)"
    if fig and (algo == "hdca" or f"{algo}-paper" in methods_present):
        return f"{fig} (paper's {algo.upper()})"
    return fig or "–"


def final_cell(rs):
    parts, means = [], []
    for r in rs:
        f = r.final
        if f is None:
            parts.append(f"s{r.seed}: {'–' if r.finished else 'unfinished'}")
            continue
        mean, std, episodes, ok = f
        means.append(mean)
        extra = f" ({episodes} ep.)" if episodes not in (None, 100) else ""
        late = f" (verified at {r.env_steps:,} env steps: after the budget)" if r.after_budget else ""
        parts.append(f"s{r.seed}: {mean:.1f} ± {std:.1f}{extra}{' ✓' if ok else ''}{late}")
    head = f"median of means {statistics.median(means):.1f}; " if len(means) > 1 else ""
    return head + ", ".join(parts)


def row_cells(task, method, legacy, rs, methods_present):
    """The table cells of one row, and whether its runs could not verify (no [verify] episodes)."""
    done = [r for r in rs if r.finished]
    succ = [r for r in done if r.success]
    unfinished = len(rs) - len(done)
    no_verify = not legacy and any(r.cfg and r.verify_episodes == 0 for r in rs)
    count = f"{len(succ)} / {len(done)}" + (f" (+{unfinished} unfinished)" if unfinished else "") + (" †" if no_verify else "")
    if succ:
        steps = [r.env_steps for r in succ]
        if len(steps) == 1:
            to_hit = f"{fmt_m(steps[0])} (one run)"
        else:
            to_hit = f"{fmt_m(statistics.median(steps))} ({study.quantile(steps, 0.25) / 1e6:.2f}–{fmt_m(study.quantile(steps, 0.75))})"
        its = [r.stop_iteration for r in succ if r.stop_iteration is not None]
        iters = f"{statistics.median(its):g}" if its else "–"
    else:
        to_hit = iters = "–"
    walls = [r.elapsed for r in (done or rs) if r.elapsed is not None]
    wall = study.fmt_secs(statistics.median(walls)) if walls else "–"
    bests = [r.best for r in rs if r.best is not None]
    best = f"{max(bests):.1f}" if bests else "–"
    cells = [row_label(method, legacy), count, to_hit, iters, paper_cell(task, method, legacy, methods_present), wall,
             final_cell(rs), best]
    return cells, no_verify


# --- commands ---------------------------------------------------------------------------------


def show_path(token):
    """Absolute paths inside the repository, relative (the report is read from the repository)."""
    root = str(ROOT) + os.sep
    return token.replace(root, "") if root in token else token


def command_templates(rs):
    """[(template, seeds)] of the recorded start commands of a row, with the seed written S."""
    groups = {}
    for r in rs:
        if not r.command:
            continue
        try:
            argv = shlex.split(r.command)
        except ValueError:
            argv = r.command.split()
        out = []
        for i, tok in enumerate(argv):
            if i == 0 and pathlib.PurePath(tok).name.startswith("hdca-farm"):
                # A copy of the binary (REPRO_BIN, so that a rebuild cannot change a long
                # reproduction) is named for what a reader runs; otherwise the same command
                # splits into one group per copy.
                tok = "target/release/hdca-farm"
            if i > 0 and argv[i - 1] == "--seed" and tok == str(r.seed):
                tok = "S"
            tok = re.sub(rf"-seed{r.seed}(?=$|/)", "-seedS", tok)
            out.append(show_path(tok))
        groups.setdefault(shlex.join(out).replace("seedS", "seed$S").replace("--seed S", "--seed $S"), []).append(r.seed)
    return list(groups.items())


def overlay_note(template):
    """The first line of a scripts/reproduce overlay the command passes with --config."""
    argv = template.split()
    if "--config" not in argv:
        return None
    p = pathlib.Path(argv[argv.index("--config") + 1])
    p = p if p.is_absolute() else ROOT / p
    try:
        first = p.read_text().splitlines()[0]
    except (OSError, IndexError):
        return None
    prefix = "# Written by scripts/reproduce: "
    return first[len(prefix):] if first.startswith(prefix) else None


# --- curves -----------------------------------------------------------------------------------


def plot_task(task, rows, png):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    curves_of = {}
    for (method, legacy), rs in rows:
        cs = [[(m["env_steps"] / 1e6, m["mean"]) for m in r.metrics if m.get("env_steps") is not None and m.get("mean") is not None]
              for r in rs]
        curves_of[row_label(method, legacy)] = [c for c in cs if c]
    xmax = max((c[-1][0] for cs in curves_of.values() for c in cs), default=0.0)
    grid = [xmax * i / 200 for i in range(201)]
    fig, ax = plt.subplots(figsize=(7.5, 4.2))
    for name, curves in curves_of.items():
        pts = study.median_curve(curves, grid) if curves else []
        if not pts:
            continue
        xs, med, lo, hi = zip(*pts)
        (line,) = ax.plot(xs, med, marker="o" if len(xs) <= 2 else None, label=f"{name} ({len(curves)} seed{'s' if len(curves) != 1 else ''})")
        ax.fill_between(xs, lo, hi, alpha=0.15, color=line.get_color())
    thr = target_of(rows)
    if thr is not None:
        ax.axhline(thr, color="grey", linestyle="--", linewidth=1, label=f"target {thr:g}")
    ax.set_xlabel("env steps (millions)")
    ax.set_ylabel("mean return of the current policy")
    ax.set_title(f"{TITLE.get(task, task)}: median and min–max over seeds")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(png, dpi=110)
    plt.close(fig)


# --- report -----------------------------------------------------------------------------------

HEAD = "| method | verified success / runs | median env steps to a verified threshold (IQR) | training iterations to it (ours: median) | paper's iterations | median wall time per run | final policy, 100 fresh episodes (mean ± std) | best mean − std reached |"

SUCCESS_RULE = (
    "**Success rule.** A run succeeds only on a *verified stop*: when the current policy's mean − std over "
    "its M training rollouts reaches the task's target (the screen), the policy runs 100 fresh episodes on "
    "seeds no training rollout used, and the run stops only if their mean is ≥ the target — the paper's "
    "\"averaged over 100 trials\" and the way ARS (Mania et al. 2018) counts a run as having reached a "
    "threshold. Every method below, \"HDCA (paper)\" included, stops by this rule; a run without a verified "
    "stop ends at its env-step budget and counts as a failure. The budget is strict, for every method: "
    "hdca-farm checks it when an iteration ends, so the iteration that crosses it still runs and may verify, "
    "and a verified stop with more env steps than the budget (verification included) is a failure too, "
    "shown with its verification but without ✓. Unverified runs (budget spent, or older runs "
    "recorded before verification existed) are shown with the 100-episode evaluation of their final policy "
    "(`hdca-farm eval RUN --episodes 100 --seed 7 --json > RUN/eval-100.json`); for a verified run the "
    "verification itself is that evaluation (marked ✓). Env steps include the verification episodes; "
    "iterations count the updates made before the stopping iteration (the paper's count)."
)

STRICT_BUDGET = ("Strict budget: a verified stop after the run's env-step budget (in the iteration that crossed it; "
                 "env steps at the stop, verification included) counts as a failure, for every method alike.")

METHODS_INTRO = (
    "Rows: **HDCA (paper)** is HDCA as in the paper's Algorithm 3 (`configs/paper/<task>.toml`, where the "
    "values the paper does not give are ours) with the verified stop added; **HDCA (ours)** and the baselines "
    "run with the task defaults (`configs/<task>.toml`), except LunarLander's ARS and ES, whose built-in "
    "5000 directions would leave about one iteration in the budget: they run with 32 "
    "(`configs/lunarlander-ars-n32.toml`, `configs/lunarlander-es-n32.toml`). Each task's settings below are read from its runs' "
    "resolved `config.toml` and `policy.json`, so they say what actually ran."
)


def n_params(run):
    """Parameters of a run's policy (policy.json), or None."""
    pol = study.read_json(run.path / "policy.json")
    if not isinstance(pol, dict):
        return None
    total = 0
    for layer in pol.get("layers") or []:
        for key in ("weight", "bias"):
            rows = layer.get(key) or []
            total += sum(len(r) if isinstance(r, list) else 1 for r in rows)
    return total or None


def _g(cfg, section, key, default=None):
    return cfg.get(section, {}).get(key, default)


def slashed(xs):
    """Multiples written as a/b/c (radii, gradient lengths)."""
    return "/".join(f"{x:g}" for x in xs)


def ars_step(cfg):
    """ARS's step settings ([ars]), which chain-confirm's chains use too."""
    return (f"N = {_g(cfg, 'ars', 'directions')} directions, top b = {_g(cfg, 'ars', 'top')}, "
            f"step {_g(cfg, 'ars', 'step-size')}, noise {_g(cfg, 'ars', 'noise')}")


def method_settings(run):
    """What a row's runs were trained with, in words, from the first run's resolved config."""
    cfg = run.cfg
    if not cfg:
        return "settings not recorded (an older run)"
    pol = cfg.get("policy", {})
    kind = pol.get("kind", "linear")
    shape = f"MLP {pol.get('hidden')}" if kind == "mlp" else "linear"
    params = n_params(run)
    parts = [f"{shape} policy" + (f" ({params} parameters)" if params else "")
             + (", observations normalised" if pol.get("normalize") else "")]
    algo = run.algo
    if algo in ("hdca", "abca"):
        ev = _g(cfg, "hdca", "evaluation", "fixed")
        if ev == "chain-confirm":
            # One candidate per iteration, built by ARS steps: n, the block, s and the radii go
            # unused, so naming them would describe a search that did not run.
            # (runs written before [chain] kept its keys in [screen] as chain-*)
            steps = _g(cfg, "chain", "steps", _g(cfg, "screen", "chain-steps"))
            parts.append(f"chain-confirm evaluation: K = {steps} ARS steps per candidate "
                         f"({ars_step(cfg)}), {_g(cfg, 'screen', 'confirm-rollouts')} confirmation rollouts, "
                         f"M = {_g(cfg, 'hdca', 'rollouts')}, α = {_g(cfg, 'hdca', 'alpha')}")
            if _g(cfg, "chain", "carry", _g(cfg, "screen", "chain-carry", False)):
                parts.append("rejected chains carried on")
        else:
            parts.append(f"{ev} evaluation, n = {_g(cfg, 'hdca', 'candidates')} candidates, "
                         f"block {_g(cfg, 'hdca', 'block-size')}, s = {_g(cfg, 'hdca', 'search-range')}, "
                         f"M = {_g(cfg, 'hdca', 'rollouts')}, α = {_g(cfg, 'hdca', 'alpha')}")
            if ev == "screen-confirm":
                parts.append(f"{_g(cfg, 'screen', 'rounds')} screening rounds of {_g(cfg, 'screen', 'rollouts')} rollout(s), "
                             f"{_g(cfg, 'screen', 'confirm-rollouts')} confirmation rollouts")
            radii = _g(cfg, "geometry", "radii", [1.0])
            if radii != [1.0]:
                parts.append(f"radii {slashed(radii)} × s")
            if _g(cfg, "geometry", "adapt-radius", False):
                parts.append("radius adapted toward the winner's")
            if _g(cfg, "geometry", "antithetic", False):
                parts.append("candidates in mirrored pairs")
            # The extra candidates beyond n: a default run and a tuned one differ here, so a row
            # that leaves them out reads as the same search.
            if _g(cfg, "geometry", "momentum", False):
                parts.append("the last accepted step offered again")
            if ev == "screen-confirm" and _g(cfg, "geometry", "gradient-candidate", False):
                scales = _g(cfg, "geometry", "gradient-scales", [1.0])
                parts.append("a candidate along the mirrored pairs' combined step"
                             + ("" if scales == [1.0] else f" (lengths {slashed(scales)})"))
    elif algo == "ars":
        parts.append(ars_step(cfg))
    elif algo == "es":
        parts.append(f"{_g(cfg, 'es', 'pairs')} antithetic pairs, σ = {_g(cfg, 'es', 'sigma')}, "
                     f"Adam {_g(cfg, 'es', 'learning-rate')}")
    elif algo == "gld":
        parts.append(f"{_g(cfg, 'hdca', 'candidates')} candidates, R = {_g(cfg, 'gld', 'max-radius')}, "
                     f"K = {_g(cfg, 'gld', 'radii')} radii")
    elif algo == "cmaes":
        pop = _g(cfg, "cmaes", "population", 0)
        parts.append(f"population {pop or '4 + ⌊3 ln d⌋'}, σ₀ = {_g(cfg, 'cmaes', 'sigma')}, "
                     f"{_g(cfg, 'cmaes', 'covariance', 'full')} covariance, "
                     f"{_g(cfg, 'cmaes', 'rollouts', 1)} rollout(s) per candidate")
    shift = _g(cfg, "objective", "shift-per-step", 0.0)
    if shift:
        parts.append(f"training returns shifted by −{shift:g} per step")
    v = _g(cfg, "verify", "episodes", 0)
    parts.append(f"verified stop over {v} episodes" if v else "no verified stop")
    task = cfg.get("task", "")
    if str(task.get("name", "") if isinstance(task, dict) else task).startswith("gym:"):
        parts.append("Python workers")
    return "; ".join(parts)


def settings_lines(rows):
    """One bullet per row: its settings and where they came from (the overlay, or the defaults)."""
    out = []
    for (method, legacy), rs in rows:
        temps = command_templates(rs)
        notes = {overlay_note(t) for t, _ in temps} - {None}
        source = " + ".join(sorted(notes)) if notes else "task defaults"
        text = method_settings(rs[0])
        differ = {method_settings(r) for r in rs} - {text}
        out.append(f"- **{row_label(method, legacy)}** ({source}): {text}"
                   + (" (some seeds differ: see their config.toml)" if differ else "") + ".")
    return out


def summary_line(rows):
    """A sentence on the task's outcome, from the table's own figures."""
    parts, fastest = [], None
    for (method, legacy), rs in rows:
        if legacy:
            continue
        done = [r for r in rs if r.finished]
        succ = [r for r in done if r.success]
        parts.append(f"{row_label(method, legacy)} {len(succ)}/{len(done)}")
        if len(succ) * 2 > len(done) and done:
            med = statistics.median(r.env_steps for r in succ)
            if fastest is None or med < fastest[1]:
                fastest = (row_label(method, legacy), med)
    if not parts:
        return None
    text = "Verified: " + ", ".join(parts) + "."
    if fastest:
        text += f" Fastest among rows verified on most seeds: {fastest[0]}, median {fmt_m(fastest[1])} env steps."
    else:
        text += " No row verified on most of its seeds."
    return text


def main(runs_dir, docs_dir):
    runs_dir, docs_dir = pathlib.Path(runs_dir), pathlib.Path(docs_dir)
    runs = load_runs(runs_dir)
    docs_dir.mkdir(parents=True, exist_ok=True)
    cpus = os.cpu_count()
    out = ["# Reproduction of the paper's Table 2 on this machine", ""]
    out.append(
        f"Generated {datetime.date.today().isoformat()} on {platform.node() or 'this machine'} "
        f"({cpus} CPU{'s' if cpus != 1 else ''}) from the runs in `{rel(runs_dir)}` by `research/hdca_research/reproduce_report.py`. "
        "`scripts/reproduce` runs (or resumes) every run and regenerates this page; `scripts/reproduce --report-only` "
        "only regenerates it; `scripts/reproduce --dry-run` prints the commands without running anything. Tasks, "
        "methods, seeds and budgets are environment variables (`TASKS`, `METHODS`, `SEEDS_<Task>`, `BUDGET_<Task>`, "
        "`SEEDS_PAPER_<Task>`, `BUDGET_PAPER_<Task>`, `WORKERS`, `OUT`; defaults at the top of scripts/reproduce). "
        "The exact command of every row is listed under its table."
    )
    out += ["", SUCCESS_RULE, "", METHODS_INTRO]
    tasks = [t for t in TASKS if t in runs] + sorted(t for t in runs if t not in TASKS)
    for task in tasks:
        thr = target_of(runs[task].items())
        out += ["", f"## {TITLE.get(task, task)}" + (f" (target {thr:g})" if thr is not None else ""), ""]
        key = lambda k: (k[1], ORDER.index(k[0]) if k[0] in ORDER else len(ORDER), k[0])  # noqa: E731
        rows = sorted(runs[task].items(), key=lambda kv: key(kv[0]))
        present = {m for (m, legacy) in runs[task] if not legacy}
        budgets = []
        for (method, legacy), rs in rows:
            bs = sorted({r.budget for r in rs if r.budget})
            seeds = " ".join(str(r.seed) for r in rs)
            btxt = "/".join(fmt_m(b).replace(" M", "M") for b in bs) if bs else "?"
            budgets.append(f"{row_label(method, legacy)} seed{'s' if len(rs) != 1 else ''} {seeds}, {btxt} env steps")
        summary = summary_line(rows)
        out += ([summary, ""] if summary else []) + ["Runs: " + "; ".join(budgets) + ".", ""]
        out += ["Settings:", "", *settings_lines(rows), "", HEAD, "|---|---|---|---|---|---|---|---|"]
        footnote = False
        for (method, legacy), rs in rows:
            cells, no_verify = row_cells(task, method, legacy, rs, present)
            footnote |= no_verify
            out.append("| " + " | ".join(cells) + " |")
        out += ["", STRICT_BUDGET]
        if footnote:
            out += ["", "† These runs had no verified stop configured (`[verify] episodes = 0` in their config.toml): "
                    "they could not succeed by the rule above."]
        if any(legacy for (_, legacy) in runs[task]):
            out += ["", "Rows marked \"older run\" come from an earlier layout of the runs folder (before the verified "
                    "stop); they are shown for reference and never count as verified."]
        if any(r.metrics for _, rs in rows for r in rs):
            png = docs_dir / f"curve-{SLUG.get(task, study.slug(task).lower())}.png"
            plot_task(task, rows, png)
            out += ["", f"![{TITLE.get(task, task)} learning curves]({png.name})", "",
                    "Curves: x = env steps (millions), y = mean return of the current policy; line = median over the "
                    "seeds still running there (linear interpolation on a common grid; a run drops out where it "
                    "stopped), band = min–max over them, dashed = target."]
        cmds = ["", "Commands (`$S` = seed; run from the repository root; a run made with a copy of the binary, "
                "`REPRO_BIN`, is shown as `target/release/hdca-farm`):", "", "```sh"]
        for (method, legacy), rs in rows:
            temps = command_templates(rs)
            name = row_label(method, legacy)
            if not temps:
                cmds.append(f"# {name}: command not recorded (an older run, or one started by hand)")
            for template, seeds in temps:
                cmds.append(f"# {name}, S = {' '.join(map(str, seeds))}")
                note = overlay_note(template)
                if note:
                    cmds.append(f"#   --config overlay = {note}")
                cmds.append(template)
        cmds.append("# every finished run without a verified stop, afterwards:")
        cmds.append("target/release/hdca-farm eval RUN --episodes 100 --seed 7 --json > RUN/eval-100.json")
        out += cmds + ["```"]
    missing = [f"{TITLE[t]} × {LABEL[m]}" for t in TASKS for m in STANDARD[t] if (m, False) not in runs.get(t, {})]
    if missing:
        out += ["", "## Not run yet", "", ", ".join(missing) + "."]
    text = "\n".join(out) + "\n"
    (docs_dir / "reproduction.md").write_text(text)
    return text


def cli(argv=None):
    ap = argparse.ArgumentParser(prog="python -m hdca_research.reproduce_report",
                                 description="Write docs/reproduction.md from scripts/reproduce's runs, or a merged overlay.")
    ap.add_argument("runs_dir", nargs="?")
    ap.add_argument("docs_dir", nargs="?")
    ap.add_argument("--overlay", metavar="OUT.toml", help="write a merged --config overlay instead of the report")
    ap.add_argument("--base", action="append", default=[], help="TOML file merged into the overlay (in order)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="dotted setting, TOML value")
    ap.add_argument("--quiet", action="store_true", help="do not print the report")
    args = ap.parse_args(argv)
    if args.overlay:
        write_overlay(args.overlay, args.base, args.set)
        return 0
    if not args.runs_dir or not args.docs_dir:
        ap.error("give RUNS_DIR and DOCS_DIR (or --overlay)")
    text = main(args.runs_dir, args.docs_dir)
    if not args.quiet:
        print(text, end="")
    return 0


if __name__ == "__main__":
    sys.exit(cli())
