#!/usr/bin/env python
"""Gradient tuner against CMA-ES and random search at the same rollout budget, and at the
gradient tuner's wall time.

    python tuning/compare.py --controller smc-bs --plant elastic --budget 1600 --seeds 3

All three minimise the same objective (``biglide tune``'s defaults: mean over T1-T4 x
dm in {0, 0.816} of the baseline-normalised IAE/ISV, failure penalty) over the same
constrained parameterisation, each rollout counted (a gradient counts as the rollouts
it differentiates). Writes into ``--out`` (default ``results/compare/CONTROLLER-PLANT``):
``trace.csv`` (method, seed, rollouts, seconds, objective, best so far), ``compare.png``
(best objective against rollouts and against wall time), ``table.md`` (the table of ``tuning/README.md``) and
``summary.json``. The last stdout line is the summary as JSON. The gradient's trace holds
its steps' own values (its adaptive runs, at the gradient's tolerance, unverified); its
best, in the table and the summary, is its tuned point's value on the engine (verified),
as CMA-ES's and random search's values are.
"""

from __future__ import annotations

import argparse
import csv
import json
import pathlib
import sys
import time

import numpy as np

import biglide_jax as bj
import biglide_jax.tuning as tu
from biglide_jax.io import new_figure


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--controller", default="smc-bs")
    ap.add_argument("--plant", default="elastic", choices=["elastic", "rigid"])
    ap.add_argument("--budget", type=int, default=tu.DEFAULT_STEPS * 8,
                    help="rollouts per method and seed (default: the tuner's 200 steps x 8 scenarios)")
    ap.add_argument("--seeds", type=int, default=3, help="seeds of CMA-ES and random search (default 3)")
    ap.add_argument("--sigma0", type=float, default=tu.CMA_SIGMA0,
                    help=f"CMA-ES initial step in raw units (default {tu.CMA_SIGMA0:g})")
    ap.add_argument("--grad-mode", default="reverse", choices=["forward", "reverse"],
                    help="gradient mode of the tuner's adaptive gradient (default reverse, as biglide tune)")
    ap.add_argument("--gradient", default="adaptive", choices=list(tu.GRADIENTS),
                    help="the tuner's gradient (default adaptive, as biglide tune; fast: the fixed-step one)")
    ap.add_argument("--equal-time", action="store_true",
                    help="also run CMA-ES and random search for the gradient tuner's wall time "
                         "(as many rollouts as that time buys), methods 'cma-es@time', 'random@time'")
    ap.add_argument("--strict", action="store_true")
    ap.add_argument("--params", help="parameter overrides (TOML/JSON)")
    ap.add_argument("--out")
    args = ap.parse_args(argv)

    params = bj.load_params(args.params) if args.params else bj.paper_params()
    out = pathlib.Path(args.out or f"results/compare/{args.controller}-{args.plant}")
    out.mkdir(parents=True, exist_ok=True)
    cfg = tu.TuneConfig(controller=args.controller, plant=args.plant, grad_mode=args.grad_mode,
                        gradient=args.gradient, strict=args.strict, steps=max(args.budget // 8, 1))
    t0 = time.perf_counter()
    problem = tu.build_problem(cfg, params)
    n = problem.objective.n
    base_val, _, _ = problem.objective.value_gains(problem.objective.baseline_gains)
    runs = [tu.gradient(problem, args.budget)]
    print(f"gradient: best {runs[-1]['best']:.6g} in {runs[-1]['seconds']:.0f} s", file=sys.stderr)
    for seed in range(args.seeds):
        runs.append(tu.cma_es(problem, args.budget, sigma0=args.sigma0, seed=seed))
        print(f"cma-es seed {seed}: best {runs[-1]['best']:.6g} in {runs[-1]['seconds']:.0f} s", file=sys.stderr)
        runs.append(tu.random_search(problem, args.budget, seed=seed))
        print(f"random seed {seed}: best {runs[-1]['best']:.6g} in {runs[-1]['seconds']:.0f} s", file=sys.stderr)
    if args.equal_time:
        wall_s = runs[0]["seconds"]
        for seed in range(args.seeds):
            for name, fn in (("cma-es", tu.cma_es), ("random", tu.random_search)):
                kw = dict(sigma0=args.sigma0) if name == "cma-es" else {}
                r = fn(problem, 10 ** 9, seed=seed, seconds=wall_s, **kw)
                r["method"] = f"{name}@time"
                runs.append(r)
                print(f"{name} seed {seed} for {wall_s:.0f} s: best {r['best']:.6g} after "
                      f"{r['trace'][-1]['rollouts']} rollouts", file=sys.stderr)
    # stability of each best point (evaluated once more, outside the budgets)
    for r in runs:
        _, J, aux = problem.objective.value(r["raw"], problem.final_eps)
        ok = aux["failure"] == 0
        r["stable"] = int(np.sum(ok))
        r["criteria_part"] = float(np.sum(np.where(ok, J, 0.0)) / n)  # the stable scenarios' share
        r["gains"] = problem.gains(r["raw"]).as_dict()

    with open(out / "trace.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["method", "seed", "rollouts", "seconds", "objective", "best"])
        for r in runs:
            for t in r["trace"]:
                w.writerow([r["method"], r.get("seed", ""), t["rollouts"], f"{t['seconds']:.4f}",
                            repr(t["objective"]), repr(t["best"])])

    fig = new_figure(figsize=(11, 4.5))
    axes = fig.subplots(1, 2, sharey=True)
    colors = {"gradient": "C0", "cma-es": "C1", "random": "C2", "cma-es@time": "C3", "random@time": "C4"}
    for ax, key, xlabel in ((axes[0], "rollouts", "rollouts (a gradient counts as the rollouts it differentiates)"),
                            (axes[1], "seconds", "wall time of the method (s)")):
        drawn = set()
        for r in runs:
            xs = [t[key] for t in r["trace"]]
            ys = [t["best"] for t in r["trace"]]
            lab = r["method"] if r["method"] not in drawn else None
            drawn.add(r["method"])
            ax.plot(xs, ys, color=colors[r["method"]], lw=2 if r["method"] == "gradient" else 1, alpha=0.9,
                    label=lab)
        ax.axhline(base_val, color="k", ls=":", lw=1, label="pole-placement baseline")
        ax.set_yscale("log")
        ax.set(xlabel=xlabel)
        ax.grid(alpha=0.3, which="both")
    axes[0].set(ylabel="best objective so far")
    axes[0].legend(fontsize=8)
    fig.suptitle(f"{args.controller}, {args.plant} plant: same objective and constraint; equal rollouts "
                 "(left), equal wall time (right)")
    fig.tight_layout()
    fig.savefig(out / "compare.png", dpi=110)

    wall = runs[0]["seconds"]  # the gradient tuner's wall time

    def best_within(r, seconds):
        got = [t["best"] for t in r["trace"] if t["seconds"] <= seconds]
        return got[-1] if got else float("nan")

    def agg(method):
        sel = [r for r in runs if r["method"] == method]
        b = [r["best"] for r in sel]
        # the gradient tuner at its own wall time: its result, verified (its trace holds
        # its steps' own values, at the gradient's tolerance)
        at_wall = [r["best"] if r["method"] == "gradient" else best_within(r, wall) for r in sel]
        return dict(best=min(b), median=float(np.median(b)), worst=max(b),
                    at_gradient_wall_time=dict(best=float(np.nanmin(at_wall)) if np.any(np.isfinite(at_wall)) else None,
                                               median=float(np.nanmedian(at_wall)) if np.any(np.isfinite(at_wall)) else None),
                    stable=[r["stable"] for r in sel], criteria_part=[r["criteria_part"] for r in sel], seconds=float(np.mean([r["seconds"] for r in sel])),
                    runs=len(sel))

    methods = ("gradient", "cma-es", "random") + (("cma-es@time", "random@time") if args.equal_time else ())
    summary = dict(controller=args.controller, plant=args.plant, budget=args.budget, scenarios=n,
                   baseline_objective=base_val, methods={m: agg(m) for m in methods},
                   gradient_gains=runs[0]["gains"], seconds=time.perf_counter() - t0,
                   grad_mode=args.grad_mode, seeds=args.seeds)
    g = summary["methods"]["gradient"]["best"]
    summary["gradient_wins"] = all(g < summary["methods"][m]["best"] for m in ("cma-es", "random"))
    summary["gradient_seconds"] = wall
    summary["gradient_wins_at_equal_wall_time"] = all(
        summary["methods"][m]["at_gradient_wall_time"]["best"] is None
        or g < summary["methods"][m]["at_gradient_wall_time"]["best"]
        for m in methods if m != "gradient")
    rows = [f"| {args.controller} | {args.plant} | {args.budget} | {base_val:.4g} | "
            + " | ".join(
                (f"{summary['methods'][m]['best']:.6g}" if m == "gradient" else
                 f"{summary['methods'][m]['median']:.6g} (best {summary['methods'][m]['best']:.6g})")
                + f" [{'/'.join(map(str, summary['methods'][m]['stable']))} of {n} stable; criteria "
                + "/".join(f"{v:.3g}" for v in summary['methods'][m]['criteria_part']) + "]"
                for m in ("gradient", "cma-es", "random"))
            + f" | {'yes' if summary['gradient_wins'] else 'no'} | "
            + " / ".join(_fmt(summary["methods"][m]["at_gradient_wall_time"]["best"])
                         for m in (("cma-es@time", "random@time") if args.equal_time else ("cma-es", "random")))
            + f" in {wall:.0f} s | {'yes' if summary['gradient_wins_at_equal_wall_time'] else 'no'} |"]
    header = ("| controller | plant | rollouts | baseline | gradient | CMA-ES: median of seeds (best) | "
              "random search: median (best) | gradient lowest | CMA-ES / random best at the gradient's "
              "wall time | gradient lowest at equal wall time |\n|---|---|---|---|---|---|---|---|---|---|")
    (out / "table.md").write_text(header + "\n" + "\n".join(rows) + "\n")
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    print(header)
    print("\n".join(rows))
    print(json.dumps(summary))
    return 0


def _fmt(v):
    return "n/a (no evaluation yet)" if v is None else f"{v:.6g}"


if __name__ == "__main__":
    sys.exit(main())
