#!/usr/bin/env python3
"""What a population of restarts would have done, read off archived runs (no new env steps).

    python3 scripts/population_reading.py docs/runs/study/halfcheetah-confirm-freeze/HalfCheetah/carry-k2

A population of P members trains P independent runs one after another, each for a selection
budget S of env steps, keeps the member whose current policy measured best at the end of its
share, and continues that one alone; it succeeds if some member verifies within the total budget
B. A run's trajectory depends on its own seed only, so P distinct archived runs of one variant
are P independent members, and their metrics.jsonl say exactly what each member would have done:
when it verified (`status.json`), and what its current policy measured at the selection point
(the last iteration that ended within S, `mean`). Every ordered choice of P of the variant's runs
is one population; the script prints the fraction that succeed for each P and S. The runs are
reused across choices, so the fractions are correlated: a screen for what to build, not a
measurement of it.
"""

import argparse
import glob
import itertools
import json
import os


def load(variant_dir):
    runs = []
    for d in sorted(glob.glob(os.path.join(variant_dir, "seed*"))):
        with open(os.path.join(d, "metrics.jsonl")) as f:
            rows = [json.loads(line) for line in f if line.strip()]
        with open(os.path.join(d, "status.json")) as f:
            st = json.load(f)
        verified_at = st["env_steps"] if st.get("verified") else None
        runs.append((os.path.basename(d), rows, verified_at))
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
        scored.append((score, run))
    best = max(scored, key=lambda x: x[0])[1]
    verified_at = best[2]
    if verified_at is None:
        return False
    own = member(best, share)[0]
    return spent - own + verified_at <= budget


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("variant_dir", nargs="+", help="an archived variant folder (holds seedS/ run folders)")
    ap.add_argument("--budget", type=float, default=5e6)
    ap.add_argument("--members", type=int, nargs="+", default=[2, 3, 4])
    ap.add_argument("--shares", type=float, nargs="+", default=[0.5e6, 0.75e6, 1e6, 1.5e6])
    args = ap.parse_args()
    for vd in args.variant_dir:
        runs = load(vd)
        single = sum(r[2] is not None and r[2] <= args.budget for r in runs)
        print(f"{vd}: {len(runs)} runs, {single} verified alone within {args.budget / 1e6:g}M")
        print("| members P | " + " | ".join(f"share {s / 1e6:g}M" for s in args.shares) + " |")
        print("|---" * (len(args.shares) + 1) + "|")
        for p in args.members:
            orders = list(itertools.permutations(runs, p))
            cells = [sum(success(o, s, args.budget) for o in orders) / len(orders) for s in args.shares]
            print(f"| {p} | " + " | ".join(f"{c:.2f}" for c in cells) + " |")


if __name__ == "__main__":
    main()
