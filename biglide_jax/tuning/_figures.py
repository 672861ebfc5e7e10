"""The tuner's figures: convergence of the objective and its terms, and the comparison with
the black-box optimisers (drawn without pyplot)."""

from __future__ import annotations

import numpy as np

from ..io._plotting import new_figure, save_figure


def convergence_figure(history, baseline_objective, path, title):
    """``convergence.png``: the objective (and its best so far) and its terms per step."""
    fig = new_figure(figsize=(11, 4))
    ax1, ax2 = fig.subplots(1, 2)
    if history:
        steps = [r["step"] for r in history]
        ax1.plot(steps, [r["objective"] for r in history], "C0-", label="objective")
        best = np.minimum.accumulate([r["objective"] for r in history])
        ax1.plot(steps, best, "C1--", label="best so far")
        ax1.axhline(baseline_objective, color="k", ls=":", lw=1, label="pole-placement baseline")
        ax1.set_yscale("log")
        ax1.set(xlabel="step", ylabel="objective", title=title)
        ax1.legend(fontsize=8)
        ax1.grid(alpha=0.3, which="both")
        ax2.plot(steps, [r["iae_term"] for r in history], label="IAE term")
        ax2.plot(steps, [r["isv_term"] for r in history], label="ISV term")
        ax2b = ax2.twinx()
        ax2b.plot(steps, [r["stable"] for r in history], "k:", label="stable scenarios")
        ax2b.set_ylabel("stable scenarios")
        ax2.set(xlabel="step", ylabel="term (mean over scenarios)", title="terms")
        ax2.legend(fontsize=8, loc="upper left")
        ax2b.legend(fontsize=8, loc="upper right")
        ax2.grid(alpha=0.3)
    fig.tight_layout()
    save_figure(fig, path)



def comparison_figure(comp: dict, baseline_objective, path, title):
    """``compare.png``: the best objective against rollouts, gradient against black-box."""
    fig = new_figure(figsize=(7, 4.5))
    ax = fig.subplots()
    for m, c in (("gradient", "C0"), ("cma-es", "C1"), ("random", "C2")):
        r = comp.get(m)
        if not r:
            continue
        ax.plot([t["rollouts"] for t in r["trace"]], [t["best"] for t in r["trace"]], color=c,
                lw=2 if m == "gradient" else 1.2, label=m)
    ax.axhline(baseline_objective, color="k", ls=":", lw=1, label="pole-placement baseline")
    ax.set_yscale("log")
    ax.set(xlabel="rollouts (a gradient counts as the rollouts it differentiates)",
           ylabel="best objective so far", title=title)
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    fig.tight_layout()
    save_figure(fig, path)
