"""Robustness study: a Monte Carlo sweep of every controller with its pole-placement gains.

    python experiments/robustness.py --samples 500 --out results/robustness [--plant rigid]

Runs ``biglide sweep`` (resumable: rerun the same command after an interruption) for
pid-joint, pid-op, ctc, smc and smc-bs on the same perturbed plants (same seed), then
writes ``comparison.csv`` (failure rate and IAE quantiles per controller and trajectory)
and ``comparison.png`` in ``--out``.
"""

from __future__ import annotations

import argparse
import pathlib

import numpy as np
import pandas as pd

import biglide_jax as bj
from biglide_jax.io import COLORS, new_figure


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--samples", type=int, default=500)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--plant", default="elastic", choices=["elastic", "rigid"])
    ap.add_argument("--zeta", type=float, help="joint damping ratio (recalibrates b_t); default 0.3")
    ap.add_argument("--out", default="results/robustness")
    args = ap.parse_args(argv)
    params = bj.paper_params()
    if args.zeta is not None:
        params = params.replace(zeta_t=args.zeta, b_t=bj.calibrate_damping(params, args.zeta))
    out = pathlib.Path(args.out)
    rows = []
    for c in bj.PAPER_CONTROLLERS:
        d = out / c
        res = bj.run_sweep(c, d, samples=args.samples, seed=args.seed, params=params,
                           config={"plant": args.plant})
        for t, g in res.groupby("trajectory"):
            st = g[g["stable"]]
            iae = (st["iae_x"] + st["iae_y"]).to_numpy()
            rows.append(dict(controller=c, trajectory=t, failure_rate=1 - g["stable"].mean(),
                             iae_q05=np.quantile(iae, 0.05) if len(iae) else np.nan,
                             iae_q50=np.quantile(iae, 0.5) if len(iae) else np.nan,
                             iae_q95=np.quantile(iae, 0.95) if len(iae) else np.nan))
        print(f"{c}: failure rate {res.attrs['failure_rate']:.3f}")
    table = pd.DataFrame(rows)
    table.to_csv(out / "comparison.csv", index=False)
    fig = new_figure(figsize=(12, 4.5))
    axes = fig.subplots(1, 2)
    trajs = sorted(table["trajectory"].unique())
    w = 0.8 / len(bj.PAPER_CONTROLLERS)
    for j, c in enumerate(bj.PAPER_CONTROLLERS):
        sel = table[table["controller"] == c].set_index("trajectory").reindex(trajs)
        x = np.arange(len(trajs)) + (j - 2) * w
        axes[0].bar(x, sel["failure_rate"], w, color=COLORS[c], label=c)
        axes[1].errorbar(x, sel["iae_q50"], yerr=[sel["iae_q50"] - sel["iae_q05"], sel["iae_q95"] - sel["iae_q50"]],
                         fmt="o", color=COLORS[c], label=c)
    axes[0].set(ylabel="failure rate", title=f"{args.plant} plant, {args.samples} perturbed plants")
    axes[1].set(ylabel="IAE x + y (m s), median and 5-95 %", yscale="log", title="IAE over stable samples")
    for ax in axes:
        ax.set_xticks(range(len(trajs)), trajs)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "comparison.png", dpi=110)
    print(table.to_string(index=False))
    print(f"wrote {out / 'comparison.csv'} and {out / 'comparison.png'}")


if __name__ == "__main__":
    main()
