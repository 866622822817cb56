"""Issue 30, item 4's gate: how much of a run's next step lies in the span of its last k steps?

Guided directions (Guided ES, ASEBO) mix random search directions with the subspace of recent
steps; they pay only if successive steps share a subspace. This measures it on real runs before
anything is built: for each step Δ_j = θ_{j+1} − θ_j that moved θ (an HDCA acceptance, every
ARS iteration), the share of its squared norm in span(Δ_{j−k}, …, Δ_{j−1}):
‖P Δ_j‖² / ‖Δ_j‖². A random direction would put k/d of it there. The issue builds the mechanism
only if the share is ≥ 0.3.

θ comes from the run's checkpoints (optimizer.params), which hdca-farm keeps only the newest
three of: this records every one as it appears, while the run goes.

    python -m hdca_research.step_span --bin target/release/hdca-farm --env HalfCheetah \\
        --algo hdca --seed 1 --max-env-steps 2000000 --out runs/step-span/halfcheetah-hdca-s1
    python -m hdca_research.step_span --measure runs/step-span/halfcheetah-hdca-s* --k 1,3,5,10
"""

import argparse
import json
import pathlib
import shutil
import subprocess
import sys
import time

import numpy as np


def record(bin_path, env, algo, seed, budget, workers, out):
    """Run `hdca-farm start` into out/run, copying each new checkpoint into out/thetas."""
    out = pathlib.Path(out)
    run, keep = out / "run", out / "thetas"
    if run.exists():
        raise SystemExit(f"step_span: {run} exists; measure it (--measure {out}) or remove it")
    keep.mkdir(parents=True, exist_ok=True)
    argv = [str(bin_path), "--log-level", "warn", "start", "--env", env, "--algo", algo, "--seed", str(seed),
            "--workers", str(workers), "--max-env-steps", str(budget), "--max-iterations", "100000",
            "--run-dir", str(run)]
    with open(out / "log.txt", "w") as log:
        proc = subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT)
        while True:
            done = proc.poll() is not None
            for f in sorted((run / "checkpoints").glob("iter-*.json")) if (run / "checkpoints").is_dir() else []:
                target = keep / f.name
                if not target.exists():
                    try:
                        shutil.copyfile(f, target)
                    except FileNotFoundError:
                        pass  # rotated away between the listing and the copy: a gap, reported below
            if done:
                break
            time.sleep(0.1)
    if proc.returncode != 0:
        raise SystemExit(f"step_span: hdca-farm exited {proc.returncode}; see {out / 'log.txt'}")
    return out


def thetas(out):
    """[(iteration, θ)] of the recorded checkpoints, in order; and the iterations missing."""
    rows = []
    for f in sorted((pathlib.Path(out) / "thetas").glob("iter-*.json")):
        doc = json.loads(f.read_text())
        rows.append((int(doc["optimizer"]["iteration"]), np.asarray(doc["optimizer"]["params"], dtype=np.float64)))
    its = [i for i, _ in rows]
    missing = sorted(set(range(its[0], its[-1] + 1)) - set(its)) if its else []
    return rows, missing


def shares(steps, k):
    """‖P Δ_j‖² / ‖Δ_j‖² for j ≥ k, P the projection on span(Δ_{j−k}, …, Δ_{j−1})."""
    out = []
    for j in range(k, len(steps)):
        basis, _ = np.linalg.qr(np.stack(steps[j - k:j], axis=1))
        d = steps[j]
        out.append(float(np.sum((basis.T @ d) ** 2) / np.sum(d * d)))
    return out


def run_steps(out):
    """(steps that moved θ, parameter count, checkpoints, missing iterations) of a recorded run."""
    rows, missing = thetas(out)
    steps = [b - a for (_, a), (_, b) in zip(rows, rows[1:]) if np.any(b != a)]
    return steps, (rows[0][1].size if rows else 0), len(rows), missing


def measure(outs, ks):
    """The shares of one recorded run folder, or pooled over several (each run's steps measured
    against its own earlier steps only)."""
    outs = [outs] if isinstance(outs, (str, pathlib.Path)) else list(outs)
    per_run = [run_steps(o) for o in outs]
    dims = {d for _, d, _, _ in per_run}
    if len(dims) > 1:
        raise SystemExit(f"step_span: the runs have different parameter counts {sorted(dims)}")
    d = dims.pop() if dims else 0
    result = {"runs": [str(o) for o in outs], "params": d, "checkpoints": sum(c for _, _, c, _ in per_run),
              "missing_iterations": {str(o): m for o, (_, _, _, m) in zip(outs, per_run) if m},
              "steps": sum(len(s) for s, _, _, _ in per_run), "by_k": {}}
    if len(outs) == 1:
        result["missing_iterations"] = per_run[0][3]
    for k in ks:
        s = [x for steps, _, _, _ in per_run for x in shares(steps, k)]
        result["by_k"][str(k)] = {
            "n": len(s), "median": float(np.median(s)) if s else None, "mean": float(np.mean(s)) if s else None,
            "q25": float(np.quantile(s, 0.25)) if s else None, "q75": float(np.quantile(s, 0.75)) if s else None,
            "random_direction": k / d if d else None,
        }
    return result


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m hdca_research.step_span", description=__doc__.split("\n\n")[0])
    ap.add_argument("--measure", metavar="OUT", nargs="+", help="only measure recorded run folders (pooled)")
    ap.add_argument("--bin", default="target/release/hdca-farm")
    ap.add_argument("--env", default="HalfCheetah")
    ap.add_argument("--algo", default="hdca")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--max-env-steps", type=int, default=2_000_000)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out")
    ap.add_argument("--k", default="1,3,5,10", help="span sizes, comma-separated")
    args = ap.parse_args(argv)
    ks = [int(x) for x in args.k.split(",")]
    if args.measure:
        out = args.measure
    else:
        if not args.out:
            ap.error("--out is needed to record a run")
        out = record(args.bin, args.env, args.algo, args.seed, args.max_env_steps, args.workers, args.out)
    result = measure(out, ks)
    print(json.dumps(result, indent=2))
    for k, r in result["by_k"].items():
        if r["n"]:
            print(f"k={k}: median share {r['median']:.3f} (IQR {r['q25']:.3f}–{r['q75']:.3f}, {r['n']} steps); "
                  f"a random direction: {r['random_direction']:.3f}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
