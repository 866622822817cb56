"""What a population of restarts would have done, read off archived runs (no new env steps).

    PYTHONPATH=research python3 -m hdca_research.population_reading \
        runs/study/halfcheetah-confirm-freeze/HalfCheetah/carry-k2

A variant folder below runs/ that runs/ lacks is restored from the run archive first
(research/archive/study/PLAN.jsonl).

A population of P members trains P independent runs one after another, each for a selection
budget S of env steps, keeps the member whose current policy measured best at the end of its
share, and continues that one alone; it succeeds if some member verifies within the total budget
B. A run's trajectory depends on its own seed only, so P distinct archived runs of one variant
are P independent members, and their metrics.jsonl say exactly what each member would have done:
when it verified (`status.json`), and what its current policy measured at the selection point
(the last iteration that ended within S, `mean`). A run counts as verified by the study's own rule
(study.verified_within_budget) with B as its budget: a verified stop after B is no verified stop.
Every ordered choice of P of the variant's runs is one population; the script prints the fraction
that succeed for each P and S. The runs are reused across choices, so the fractions are
correlated: a screen for what to build, not a measurement of it.
"""

import argparse
import itertools
import pathlib
import sys

from . import runs_archive
from .study import read_run  # the study's own reader of a run folder (metrics, status, success within a budget)


def restore(variant_dir):
    """Restore the archived runs of a variant folder below runs/ that runs/ lacks (a new checkout)."""
    try:
        runs_archive.restore(variant_dir)
    except runs_archive.ArchiveError:
        pass  # not below runs/: read the folder as it is


def load(variant_dir, budget=None):
    """(name, metrics rows, env steps of the verified stop or None) of each finished run; an
    unfinished run is left out, as the study's report leaves it out of its success counts. A
    verified stop after `budget` (the population's total budget B) is None: a failure."""
    root = pathlib.Path(variant_dir)
    runs = []
    for d in sorted(root.glob("seed*")):
        run = read_run(d, d.name, budget)
        if run is not None and run.done:
            runs.append((d.name, run.metrics, run.env_steps if run.success else None))
    if not runs:
        sys.exit(f"population_reading: {variant_dir} holds no finished run folder (seedS/ with status.json)")
    return runs


def member(run, share):
    """(env steps spent, score, verified within the share): the member's first iteration that
    reaches `share` env steps ends its turn."""
    _, rows, verified_at = run
    if verified_at is not None and verified_at <= share:
        return verified_at, None, True
    spent, score = 0, float("-inf")
    for r in rows:
        spent, score = r["env_steps"], r.get("mean", float("-inf"))
        if spent >= share:
            break
    return spent, score, False


def success(order, share, budget):
    spent, scored = 0, []
    for run in order:
        cost, score, verified = member(run, share)
        if verified:
            return spent + cost <= budget
        spent += cost
        scored.append((score, cost, run))
    _, own, best = max(scored, key=lambda x: x[0])
    verified_at = best[2]
    # The kept member goes on from its share to its verified stop: its own share is not spent twice.
    return verified_at is not None and spent - own + verified_at <= budget


def main():
    ap = argparse.ArgumentParser(prog="python -m hdca_research.population_reading", description=__doc__.splitlines()[0])
    ap.add_argument("variant_dir", nargs="+", help="a variant folder (holds seedS/ run folders), e.g. runs/study/PLAN/TASK/VARIANT")
    ap.add_argument("--budget", type=float, default=5e6)
    ap.add_argument("--members", type=int, nargs="+", default=[2, 3, 4])
    ap.add_argument("--shares", type=float, nargs="+", default=[0.5e6, 0.75e6, 1e6, 1.5e6])
    args = ap.parse_args()
    for vd in args.variant_dir:
        restore(vd)
        runs = load(vd, args.budget)
        single = sum(r[2] is not None for r in runs)
        print(f"{vd}: {len(runs)} runs, {single} verified alone within {args.budget / 1e6:g}M")
        print("| members P | " + " | ".join(f"share {s / 1e6:g}M" for s in args.shares) + " |")
        print("|---" * (len(args.shares) + 1) + "|")
        for p in args.members:
            orders = list(itertools.permutations(runs, p))
            cells = [sum(success(o, s, args.budget) for o in orders) / len(orders) for s in args.shares]
            print(f"| {p} | " + " | ".join(f"{c:.2f}" for c in cells) + " |")


if __name__ == "__main__":
    main()
