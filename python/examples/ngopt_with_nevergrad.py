"""Train Hopper with Nevergrad's NGOpt, evaluating its candidates on an hdca-farm farm.

    pip install -r python/examples/requirements.txt     # cma, nevergrad (not in the default venv)
    python python/examples/ngopt_with_nevergrad.py [--workers 2] [--budget 300000] [--out hopper-ngopt.json]
    scripts/hdca-farm eval --env Hopper --policy hopper-ngopt.json --episodes 10

Nevergrad's ask/tell with ``num_workers`` = the batch: each round asks for ``--batch`` candidates,
evaluates them in one ``farm.evaluate`` call on 2 seeds shared by the round, and tells their
negative shaped mean returns. The observation normalisation is frozen at none here (raw
observations): NGOpt's choice of optimizer then sees one fixed objective.
"""

import argparse

import hdca_farm
import nevergrad as ng
import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--budget", type=int, default=300_000, help="env steps to spend")
    ap.add_argument("--batch", type=int, default=16, help="candidates per farm.evaluate call")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--out", default="hopper-ngopt.json")
    a = ap.parse_args()
    rng = np.random.default_rng(a.seed)
    with hdca_farm.Farm("Hopper", workers=a.workers, policy="linear", normalize="off") as farm:
        param = ng.p.Array(init=np.zeros(farm.dim)).set_mutation(sigma=0.1)
        param.random_state.seed(a.seed)
        opt = ng.optimizers.NGOpt(parametrization=param, budget=10**9, num_workers=a.batch)
        spent, rounds = 0, 0
        while spent < a.budget:
            asked = [opt.ask() for _ in range(a.batch)]
            seeds = rng.integers(0, 2**63, size=2, dtype=np.uint64)
            ev = farm.evaluate(np.stack([x.value for x in asked]), seeds=seeds, shift_per_step=1.0)
            spent += ev.env_steps
            for x, m in zip(asked, ev.shaped.mean(axis=1)):
                opt.tell(x, -m if np.isfinite(m) else float("inf"))
            rounds += 1
            if rounds % 10 == 0:
                print(f"round {rounds:4d}: {spent:8d} env steps, best true return of this round "
                      f"{np.nanmax(ev.returns.mean(axis=1)):8.1f}", flush=True)
        best = opt.provide_recommendation().value
        # The file first: it carries the normalisation this evaluation uses (with "update" the
        # evaluation merges its own statistics afterwards).
        path = farm.write_policy(best, a.out)
        final = farm.evaluate(best[None, :], seeds=hdca_farm.eval_seeds(0, 10))
    print(f"NGOpt's recommendation after {rounds} rounds and {spent} env steps: "
          f"{final.returns.mean():.1f} over `hdca-farm eval`'s 10 episodes (seed 0); wrote {path}")


if __name__ == "__main__":
    main()
