"""How much common random numbers remove on a task, near a given policy.

HDCA's screen and confirmation test compare a candidate with the current policy on shared episode
seeds, so the test's power depends on the spread of the paired differences, not on one policy's
spread over episodes. This evaluates a policy and perturbed copies of it on the same episodes
(`hdca-farm eval --seed S`, which seeds episode k the same way for every policy) and prints, per
copy: its mean, the mean and standard deviation of the paired differences, their correlation
with the original's returns, and √2 × the original's std (the spread the differences would have
if the two policies' episodes were independent).

A copy adds Uniform(−r, r) to every weight and bias, the perturbation of an HDCA candidate whose
block is every coordinate.

    PYTHONPATH=research .deps/venv/bin/python -m hdca_research.paired_spread RUN/policy.json \
        --env gym:LunarLanderContinuous-v3 --radii 0.01,0.03,0.05 --copies 3 --episodes 100

By default it runs `scripts/hdca-farm`, which provisions and builds as needed; `--bin` runs a
given binary instead (then the provisioned environment, `eval "$(scripts/provision --env)"`,
must be set).
"""

import argparse
import copy
import json
import math
import pathlib
import random
import statistics
import subprocess
import sys
import tempfile

ROOT = pathlib.Path(__file__).resolve().parents[2]


def perturb(policy, radius, rng):
    """A copy of the policy (a policy-file dict) with Uniform(−radius, radius) added to every
    weight, then every bias, layer by layer (the order fixes which draw goes where)."""
    out = copy.deepcopy(policy)
    for layer in out["layers"]:
        layer["weight"] = [[w + rng.uniform(-radius, radius) for w in row] for row in layer["weight"]]
        if layer.get("bias") is not None:
            layer["bias"] = [b + rng.uniform(-radius, radius) for b in layer["bias"]]
    return out


def paired_stats(a, b):
    """Paired statistics of two return lists on the same episodes."""
    if len(a) != len(b) or len(a) < 2:
        raise ValueError(f"need two equally long lists of at least 2 returns, got {len(a)} and {len(b)}")
    d = [y - x for x, y in zip(a, b)]
    sa, sb = statistics.stdev(a), statistics.stdev(b)
    corr = statistics.correlation(a, b) if sa > 0 and sb > 0 else float("nan")
    return {"mean": statistics.mean(b), "std": sb, "diff_mean": statistics.mean(d), "diff_std": statistics.stdev(d),
            "corr": corr, "independent_diff_std": math.sqrt(2) * sa}


def evaluate(binary, env, policy, episodes, seed, tmp):
    path = pathlib.Path(tmp) / "policy.json"
    path.write_text(json.dumps(policy))
    argv = [binary, "--log-level", "warn", "eval", "--env", env, "--policy", str(path), "--episodes", str(episodes),
            "--seed", str(seed), "--json"]
    res = subprocess.run(argv, capture_output=True, text=True)
    if res.returncode != 0:
        raise SystemExit(f"paired_spread: `{' '.join(argv)}` failed: {res.stderr.strip()}")
    out = json.loads(res.stdout)
    return out["returns"], sum(out["steps"])


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m hdca_research.paired_spread", description=__doc__.split("\n\n")[0])
    ap.add_argument("policy", type=pathlib.Path, help="a policy file (RUN/policy.json)")
    ap.add_argument("--env", default="", help="the task (default: the policy file's)")
    ap.add_argument("--radii", default="0.01,0.03,0.05,0.1,0.2", help="comma-separated perturbation radii")
    ap.add_argument("--copies", type=int, default=3, help="perturbed copies per radius")
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--seed", type=int, default=7, help="the episodes' seed (eval --seed)")
    ap.add_argument("--perturb-seed", type=int, default=1, help="seed of the perturbations")
    ap.add_argument("--bin", default=str(ROOT / "scripts/hdca-farm"), help="the hdca-farm to run (default: scripts/hdca-farm)")
    ap.add_argument("--json", action="store_true", help="print one JSON object instead of a table")
    args = ap.parse_args(argv)
    try:
        radii = [float(x) for x in args.radii.split(",")]
    except ValueError:
        ap.error(f"--radii must be comma-separated numbers, got {args.radii!r}")
    if any(not (r > 0 and math.isfinite(r)) for r in radii) or args.copies < 1 or args.episodes < 2:
        ap.error("radii must be positive, --copies at least 1 and --episodes at least 2")
    try:
        policy = json.loads(args.policy.read_text())
    except (OSError, json.JSONDecodeError) as e:
        ap.error(f"cannot read the policy file {args.policy}: {e}")
    env = args.env or policy.get("task")
    if not env:
        ap.error(f"{args.policy} names no task: give --env")
    rng = random.Random(args.perturb_seed)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        base, steps = evaluate(args.bin, env, policy, args.episodes, args.seed, tmp)
        for r in radii:
            for k in range(args.copies):
                other, n = evaluate(args.bin, env, perturb(policy, r, rng), args.episodes, args.seed, tmp)
                steps += n
                rows.append({"radius": r, "copy": k, **paired_stats(base, other)})
                if not args.json:
                    print(f"  radius {r:g} copy {k}: done", file=sys.stderr)
    head = {"policy": str(args.policy), "episodes": args.episodes, "seed": args.seed,
            "mean": statistics.mean(base), "std": statistics.stdev(base), "env_steps": steps}
    if args.json:
        print(json.dumps({**head, "copies": rows}, indent=2))
        return
    print(f"{args.policy}: {statistics.mean(base):.1f} ± {statistics.stdev(base):.1f} over {args.episodes} episodes "
          f"(seed {args.seed}); independent episodes would give paired differences of spread "
          f"{math.sqrt(2) * statistics.stdev(base):.1f}; {steps:,} env steps in all")
    print("| radius | copy | mean ± std | paired difference: mean ± std | correlation |")
    print("|---|---|---|---|---|")
    for x in rows:
        print(f"| {x['radius']:g} | {x['copy']} | {x['mean']:.1f} ± {x['std']:.1f} | "
              f"{x['diff_mean']:+.1f} ± {x['diff_std']:.1f} | {x['corr']:.2f} |")


if __name__ == "__main__":
    main()
