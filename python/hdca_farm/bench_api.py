"""``scripts/bench --python-api``: ``hdca_farm.Farm.evaluate`` from Python against the Rust driver
(``Farm::evaluate`` called from Rust, ``hdca-bench api-jobs``) on the same jobs, in one
invocation: the same policies (bytes), the same seeds, the same workers. Each repetition runs both
sides, in alternating order, and the median ratio of env steps/s is reported. The farms' starts
are not timed, only the evaluations.

    python -m hdca_farm.bench_api --bench target/release/hdca-bench --farm target/release/hdca-farm
        [--workers 1,2] [--reps 3] [--seconds 4]

Cases: Hopper with the linear policy (33 parameters, 64 policies x 4 rollouts a batch: many short
jobs, the most overhead per step) and with a 6,666-unit MLP (99,993 parameters, 16 policies x 2
rollouts: 800 KB per policy through Python). Prints a table on stderr and JSON on stdout.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from . import Farm, eval_seeds

CASES = [
    # name, task, hidden (0: linear), policies per batch, rollouts, parameter scale
    ("Hopper linear (33 params)", "Hopper", 0, 64, 4, 0.1),
    ("Hopper MLP 6666 (99,993 params)", "Hopper", 6666, 16, 2, 0.02),
]


def python_side(farm: Farm, thetas: np.ndarray, seeds: np.ndarray, batches: int) -> tuple[int, float]:
    steps, start = 0, time.perf_counter()
    for _ in range(batches):
        steps += farm.evaluate(thetas, seeds=seeds).env_steps
    return steps, time.perf_counter() - start


def rust_side(bench: str, task: str, workers: int, hidden: int, tf: Path, sf: Path, batches: int) -> tuple[int, float]:
    out = subprocess.run(
        [bench, "api-jobs", "--env", task, "--workers", str(workers), "--hidden", str(hidden),
         "--thetas", str(tf), "--seeds", str(sf), "--batches", str(batches)],
        check=True, capture_output=True, text=True,
    ).stdout
    doc = json.loads(out.strip().splitlines()[-1])
    return int(doc["env_steps"]), float(doc["seconds"])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--bench", required=True, help="the hdca-bench binary (its api-jobs subcommand)")
    ap.add_argument("--farm", required=True, help="the hdca-farm binary the workers start from")
    ap.add_argument("--workers", default="1,2")
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--seconds", type=float, default=4.0, help="about this long per side per repetition")
    a = ap.parse_args()
    workers = [int(w) for w in a.workers.split(",")]
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for name, task, hidden, n, rollouts, scale in CASES:
            for w in workers:
                with Farm(task, w, "mlp" if hidden else "linear", hidden=hidden or 64, binary=a.farm) as farm:
                    thetas = np.random.default_rng(7).normal(size=(n, farm.dim)) * scale
                    seeds = np.array([eval_seeds(k, rollouts) for k in range(n)], dtype=np.uint64)
                    tf, sf = Path(tmp) / "thetas.f64", Path(tmp) / "seeds.u64"
                    thetas.astype("<f8").tofile(tf)
                    seeds.astype("<u8").tofile(sf)
                    # Batches for about --seconds per side, from one timed batch.
                    one = python_side(farm, thetas, seeds, 1)[1]
                    batches = max(2, int(a.seconds / max(one, 1e-3)))
                    ratios, py_rates, rust_rates = [], [], []
                    for rep in range(a.reps):
                        order = ["py", "rust"] if rep % 2 == 0 else ["rust", "py"]
                        got = {}
                        for side in order:
                            if side == "py":
                                got[side] = python_side(farm, thetas, seeds, batches)
                            else:
                                got[side] = rust_side(a.bench, task, w, hidden, tf, sf, batches)
                        (ps, pt), (rs, rt) = got["py"], got["rust"]
                        if ps != rs:
                            sys.exit(f"{name}, {w} workers: Python and Rust spent {ps} and {rs} env steps on the same jobs")
                        py_rates.append(ps / pt)
                        rust_rates.append(rs / rt)
                        ratios.append((ps / pt) / (rs / rt))
                    row = {"case": name, "workers": w, "batches": batches, "env_steps_per_batch": ps // batches,
                           "python_steps_per_s": statistics.median(py_rates), "rust_steps_per_s": statistics.median(rust_rates),
                           "ratio_median": statistics.median(ratios), "ratios": ratios}
                    rows.append(row)
                    print(f"{name:34} {w} worker(s): Python {row['python_steps_per_s']:10.0f} steps/s, Rust "
                          f"{row['rust_steps_per_s']:10.0f} steps/s, ratio {row['ratio_median']:.3f} "
                          f"(reps {', '.join(f'{r:.3f}' for r in ratios)})", file=sys.stderr)
    print(json.dumps({"python_api": rows}))


if __name__ == "__main__":
    main()
