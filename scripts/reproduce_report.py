"""Aggregate the runs of scripts/reproduce into docs/reproduction.md and docs/curve-<task>.png.

    python scripts/reproduce_report.py RUNS_DIR DOCS_DIR

A run reached its task's threshold when its metrics.jsonl has an iteration whose current-policy
mean - std >= threshold (the run stops there); the number of training iterations is that line's
`iteration` (updates made before the threshold was met, the paper's count).
"""

import datetime
import json
import pathlib
import platform
import statistics
import sys
import tomllib

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

LUNAR = "gym:LunarLanderContinuous-v3"
THRESHOLD = {"Swimmer": 325.0, "Hopper": 3120.0, "HalfCheetah": 3430.0, LUNAR: 200.0}
TITLE = {"Swimmer": "Swimmer-v5", "Hopper": "Hopper-v5", "HalfCheetah": "HalfCheetah-v5", LUNAR: "LunarLanderContinuous-v3"}
SLUG = {"Swimmer": "swimmer", "Hopper": "hopper", "HalfCheetah": "halfcheetah", LUNAR: "lunarlander"}
PAPER = {  # average training iterations (paper Tables 1 and 2); None = not in the paper
    "Swimmer": {"hdca": "2.2 ± 0.75", "ars": "25.6 ± 2.65", "gld": "2.2 ± 0.4", "es": None},
    "Hopper": {"hdca": "80.8 ± 30.9", "ars": "121 ± 34.9", "gld": "393 ± 245", "es": None},
    "HalfCheetah": {"hdca": "116 ± 72.8", "ars": "93.6 ± 11.3", "gld": "did not converge at 500", "es": None},
    LUNAR: {"hdca": "4.4 ± 0.80 (HDCA-10)", "ars": "20.8", "es": "18.4", "gld": None},
}
ORDER = ["hdca", "abca", "ars", "es", "gld"]


def load(run):
    cfg = tomllib.loads((run / "config.toml").read_text())
    lines = [json.loads(l) for l in (run / "metrics.jsonl").read_text().splitlines() if l.strip()]
    status = json.loads((run / "status.json").read_text()) if (run / "status.json").exists() else {}
    # `hdca-farm eval RUN --episodes 100 --seed 7 --json > RUN/eval-100.json`, where it was run:
    # the final policy on 100 fresh episodes (the paper's "averaged over 100 trials").
    ev = run / "eval-100.json"
    status["eval"] = json.loads(ev.read_text()) if ev.exists() else None
    return cfg, lines, status


def label(run, cfg):
    """A table row: the method, or the variant the run directory names (TASK-VARIANT-seedN,
    e.g. "hdca+crn+confirm" or "ars-n32"). Variants are settings beyond the paper's."""
    middle = run.name.split("-", 1)[1].rsplit("-seed", 1)[0] if "-seed" in run.name else cfg["algo"]
    return middle if middle.startswith(cfg["algo"]) else cfg["algo"]


def main(runs_dir, docs_dir):
    runs = {}
    for run in sorted(pathlib.Path(runs_dir).iterdir()):
        if not (run / "metrics.jsonl").exists():
            continue
        cfg, lines, status = load(run)
        if not lines:
            continue
        runs.setdefault(cfg["task"], {}).setdefault(label(run, cfg), []).append((cfg, lines, status))
    out = []
    out.append("# Reproduction of the paper's Table 2 on this machine\n")
    out.append(
        "Command: `scripts/reproduce` (defaults: Swimmer 3 seeds with a 2M env-step budget, Hopper 2 "
        "seeds with 3M, HalfCheetah 1 seed with 3M; every method on the farm with 2 workers). "
        "Report: `scripts/reproduce_report.py`. Generated "
        f"{datetime.date.today().isoformat()} on {platform.node() or 'this machine'} "
        "(2-core shared VM). Each run stops when mean − std of the current policy's fresh returns "
        "reaches the threshold (the paper's rule) or when its env-step budget is spent.\n"
    )
    out.append(
        "Settings: each method's per-task default config (`configs/<task>.toml`). The HDCA values of "
        "s, n, c, M and α are our untuned guesses (the paper does not give them, except n = 500 for "
        "HalfCheetah); ARS uses the published settings (NOTES.md §4); ES and GLD use generic values. "
        "The budgets are far below what the paper's Hopper and HalfCheetah figures need: those rows "
        "report how far each method got, not a converged comparison. HDCA and GLD evaluate n = 500 "
        "candidates per iteration on HalfCheetah (about 1M env steps each), so a 3M budget buys them "
        "3 iterations.\n"
    )
    for task in ["Swimmer", "Hopper", "HalfCheetah", LUNAR]:
        if task not in runs:
            continue
        thr = THRESHOLD[task]
        out.append(f"\n## {TITLE[task]} (threshold {thr:g})\n")
        if task == LUNAR:
            out.append(
                "Python workers (2, spawned by the supervisor). The paper's settings: HDCA-10 (blocks of 10 "
                "coordinates) with 5000 candidates per iteration on the MLP with one tanh layer of 100 units "
                "(1102 parameters), M = 4 rollouts each (M is ours); ARS with 5000 directions on a linear "
                "policy (16 parameters); ES with 5000 perturbations on the MLP.\n\n"
                "Commands. HDCA: `scripts/bench-lunar` (linked into the runs folder as LunarLander-hdca-seed1). "
                "ARS, ES: `TASKS=LunarLander METHODS=\"ars es\" scripts/reproduce` (40M env steps each). Our "
                "variants, run by hand into the runs folder: HDCA+CRN+CONFIRM is `hdca-farm start --env "
                "gym:LunarLanderContinuous-v3 --workers 2 --candidates 5000 --rollouts 4 --config "
                "configs/lunarlander-crn-confirm.toml`; ARS-N32 is `hdca-farm start --env gym:LunarLanderContinuous-v3 "
                "--algo ars --workers 2 --seed S --config configs/lunarlander-ars-n32.toml --max-env-steps 30000000` "
                "for S = 1, 2, 3 (32 directions, top 8, state normalisation, α = 0.02, ν = 0.03).\n"
            )
        evals = any(st.get("eval") for a in runs[task].values() for _, _, st in a)
        head = "| method | reached / runs | training iterations (ours) | paper | iterations run | env steps per run | wall time per run | best mean − std reached |"
        out.append(head + (" final policy, 100 fresh episodes |" if evals else ""))
        out.append("|---|---|---|---|---|---|---|---|" + ("---|" if evals else ""))
        fig, ax = plt.subplots(figsize=(7, 4))
        base = lambda a: a.split("+")[0].split("-")[0]  # noqa: E731
        for algo in sorted(runs[task], key=lambda a: (ORDER.index(base(a)) if base(a) in ORDER else 99, a)):
            rs = runs[task][algo]
            reached, steps, walls, bests, ran = [], [], [], [], []
            # A run stopped with Ctrl-C/SIGINT (for lack of session time) says so in the table.
            by_hand = any(status.get("state") == "interrupted" for _, _, status in rs)
            for cfg, lines, status in rs:
                ran.append(len(lines))
                hit = next((l for l in lines if l["mean_minus_std"] >= thr), None)
                if hit is not None:
                    reached.append(hit["iteration"])
                steps.append(lines[-1]["env_steps"])
                walls.append(lines[-1]["elapsed_s"])
                bests.append(max(l["mean_minus_std"] for l in lines))
            if reached:
                its = f"{statistics.mean(reached):.1f} ± {statistics.pstdev(reached):.1f}" if len(reached) > 1 else f"{reached[0]}"
            else:
                its = "not reached"
            paper = (PAPER.get(task, {}).get(algo) or "–") if algo == base(algo) else "– (our variant)"
            out.append(
                f"| {algo.upper()} | {len(reached)} / {len(rs)} | {its} | {paper} | {min(ran)}–{max(ran)}"
                f"{' (stopped by hand)' if by_hand else ''} | "
                f"{statistics.mean(steps) / 1e6:.2f} M | {statistics.mean(walls):.0f} s | {max(bests):.1f} |"
                + (" " + ", ".join(f"{st['eval']['mean']:.1f} ± {st['eval']['std']:.1f}" for _, _, st in rs if st.get("eval")) + " |" if evals else "")
            )
            # Learning curve: min / mean / max over seeds of the current policy's mean return.
            n = max(len(lines) for _, lines, _ in rs)
            xs, lo, mid, hi = [], [], [], []
            for i in range(n):
                vals = [lines[i]["mean"] for _, lines, _ in rs if i < len(lines)]
                xs.append(i)
                lo.append(min(vals))
                mid.append(statistics.mean(vals))
                hi.append(max(vals))
            line, = ax.plot(xs, mid, label=f"{algo.upper()} ({len(rs)} seeds)")
            ax.fill_between(xs, lo, hi, alpha=0.2, color=line.get_color())
        ax.axhline(thr, color="grey", linestyle="--", linewidth=1, label=f"threshold {thr:g}")
        ax.set_xlabel("iteration")
        ax.set_ylabel("mean return of the current policy")
        ax.set_title(f"{TITLE[task]}: mean and min-max over seeds")
        ax.legend(fontsize=8)
        fig.tight_layout()
        png = pathlib.Path(docs_dir) / f"curve-{SLUG[task]}.png"
        fig.savefig(png, dpi=110)
        plt.close(fig)
        if evals:
            out.append(
                "\nThe last column runs each final policy on 100 fresh episodes (`hdca-farm eval RUN --episodes 100 "
                "--seed 7`, saved as `RUN/eval-100.json`), as the paper averages over 100 trials. The stop rule sees "
                "only the M rollouts of one iteration: a policy that passes it on M = 4 episodes can be far from "
                "solving the task on 100.\n"
            )
        out.append(f"\n![{TITLE[task]} learning curves](curve-{SLUG[task]}.png)\n")
        out.append("Curves: mean return of the current policy per iteration; the line is the mean and the band the min–max over the seeds still running at that iteration (a run stops at the threshold or its budget).\n")
    missing = [f"{TITLE[t]} × {a.upper()}" for t in PAPER for a, p in PAPER[t].items() if p and a not in runs.get(t, {})]  # noqa: E501
    if missing:
        out.append("\n## Not run within this session's budget\n\n" + ", ".join(missing) + ".\n")
    (pathlib.Path(docs_dir) / "reproduction.md").write_text("\n".join(out) + "\n")
    print("\n".join(out))


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2])
