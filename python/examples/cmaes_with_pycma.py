"""Train Hopper with pycma's CMA-ES, evaluating its candidates on an hdca-farm farm.

    pip install -r python/examples/requirements.txt     # cma, nevergrad (not in the default venv)
    python python/examples/cmaes_with_pycma.py [--workers 2] [--budget 300000] [--out hopper-cma.json]
    scripts/hdca-farm eval --env Hopper --policy hopper-cma.json --episodes 10

The farm is pycma's evaluator: each generation's population goes to the workers in one
``farm.evaluate`` call, every candidate on the same 2 seeds drawn for that generation (common
random numbers), and pycma minimises the negative mean return less the survival bonus (the shaped
objective of hdca-farm's Hopper config). Observations are normalised with statistics updated
from every generation's rollouts, as ARS V2 does; the policy file written at the end carries
them, so ``hdca-farm eval`` runs exactly the policy trained here.
"""

import argparse

import cma
import hdca_farm
import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--budget", type=int, default=300_000, help="env steps to spend")
    ap.add_argument("--sigma", type=float, default=0.09, help="pycma's sigma0 (configs/hopper.toml's [cmaes])")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--out", default="hopper-cma.json")
    a = ap.parse_args()
    rng = np.random.default_rng(a.seed)
    with hdca_farm.Farm("Hopper", workers=a.workers, policy="linear", normalize="update") as farm:
        es = cma.CMAEvolutionStrategy(np.zeros(farm.dim), a.sigma, {"seed": a.seed, "verbose": -9})
        spent, generation = 0, 0
        while spent < a.budget and not es.stop():
            candidates = np.asarray(es.ask())
            seeds = rng.integers(0, 2**63, size=2, dtype=np.uint64)
            ev = farm.evaluate(candidates, seeds=seeds, shift_per_step=1.0)
            spent += ev.env_steps
            # pycma minimises; a candidate that could not be evaluated is the worst.
            es.tell(list(candidates), [-m if np.isfinite(m) else np.inf for m in ev.shaped.mean(axis=1)])
            generation += 1
            if generation % 10 == 0:
                print(f"generation {generation:4d}: {spent:8d} env steps, best true return of this generation "
                      f"{np.nanmax(ev.returns.mean(axis=1)):8.1f}", flush=True)
        mean = np.asarray(es.mean)
        # The file first: it carries the normalisation this evaluation uses (with "update" the
        # evaluation merges its own statistics afterwards).
        path = farm.write_policy(mean, a.out)
        final = farm.evaluate(mean[None, :], seeds=hdca_farm.eval_seeds(0, 10))
    print(f"pycma's mean after {generation} generations and {spent} env steps: "
          f"{final.returns.mean():.1f} over `hdca-farm eval`'s 10 episodes (seed 0); wrote {path}")


if __name__ == "__main__":
    main()
