"""The Bode figure of ``biglide bode``: plant, loop transfer and closed loop (no pyplot)."""

from __future__ import annotations

import numpy as np

from ..analysis import axis_loops, response
from ._plotting import new_figure, save_figure

AXIS_COLORS = ("C0", "C3")


def _db(h):
    return 20 * np.log10(np.maximum(np.abs(h), 1e-300))


def _phase(h):
    return np.degrees(np.unwrap(np.angle(h)))


def _marks(ax, summary):
    """omega_r, omega_r / 2, the resonances and the antiresonances as vertical lines."""
    wr = summary["omega_r"]
    ax.axvline(wr, color="k", lw=1.0, ls="-", alpha=0.6)
    ax.axvline(wr / 2, color="k", lw=1.0, ls="--", alpha=0.6)
    for r in summary["resonances"]:
        ax.axvline(r["omega"], color="C2", lw=0.9, ls=":")
    for z in summary["antiresonances"]:
        ax.axvline(z["omega"], color="C1", lw=0.9, ls=":")


def bode_figure(result, title: str, path):
    """Rows: the plant's joint channels (link side solid, motor side dashed) with the
    resonances (green), antiresonances (orange), omega_r (solid) and omega_r / 2
    (dashed); each axis' loop transfer with its margins; the closed loop with its
    bandwidth. ``result`` is a :class:`biglide_jax.studies._bode.BodeResult`."""
    s, w = result.summary, result.omega
    fig = new_figure(figsize=(11, 10))
    axes = fig.subplots(3, 2, sharex=True)
    for style, (label, sys) in zip(("-", "--"), result.plants.items()):
        H = response(sys, w)
        for i in range(2):
            kw = dict(color=AXIS_COLORS[i], ls=style, label=f"actuator {i + 1}, {label}")
            axes[0, 0].semilogx(w, _db(H[i, i]), **kw)
            axes[0, 1].semilogx(w, _phase(H[i, i]), **kw)
    res = ", ".join(f"{r['omega']:.1f}" for r in s["resonances"]) or "none"
    anti = ", ".join(sorted({f"{z['omega']:.1f}" for z in s["antiresonances"]}, key=float)) or "none"
    axes[0, 0].set(ylabel="|G| (dB, m/N)", title=f"(a) plant; resonances (green) {res} rad/s")
    axes[0, 1].set(ylabel="phase (deg)", title=f"(b) plant phase; antiresonances (orange) {anti}")
    for i, (li, m) in enumerate(zip(axis_loops(result.models.loop), s["margins"])):
        h = response(li, w)[0, 0]
        gm = "inf" if m["gain_margin_db"] is None else f"{m['gain_margin_db']:.1f} dB"
        pm = "n/a" if m["phase_margin_deg"] is None else f"{m['phase_margin_deg']:.0f} deg"
        kw = dict(color=AXIS_COLORS[i], label=f"actuator {m['actuator']}: GM {gm}, PM {pm}")
        axes[1, 0].semilogx(w, _db(h), **kw)
        axes[1, 1].semilogx(w, _phase(h), **kw)
        if m["gain_crossover"] is not None:
            axes[1, 0].plot(m["gain_crossover"], 0.0, "o", color=AXIS_COLORS[i])
        if m["phase_crossover"] is not None:
            axes[1, 1].plot(m["phase_crossover"], -180.0, "s", color=AXIS_COLORS[i])
    axes[1, 0].axhline(0.0, color="k", lw=0.8)
    axes[1, 0].set(ylabel="|L| (dB)", title=f"(c) loop transfer of {s['controller']}, one actuator at a time")
    axes[1, 1].set(ylabel="phase (deg)", title="(d) loop phase (markers: crossovers)")
    T = response(result.models.closed_loop, w)
    for i, b in enumerate(s["bandwidth"]):
        bw = "n/a" if b["bandwidth"] is None else f"{b['bandwidth']:.1f} rad/s"
        kw = dict(color=AXIS_COLORS[i], label=f"r_{b['axis']} -> {b['axis']}: bandwidth {bw}")
        axes[2, 0].semilogx(w, _db(T[i, i]), **kw)
        axes[2, 1].semilogx(w, _phase(T[i, i]), **kw)
        if b["bandwidth"] is not None:
            axes[2, 0].axvline(b["bandwidth"], color=AXIS_COLORS[i], lw=0.8, ls="-.")
    axes[2, 0].axhline(-3.0, color="k", lw=0.8, ls=":")
    stable = "stable" if s["closed_loop_stable"] else f"UNSTABLE (max Re {s['max_real_pole']:+.2f} 1/s)"
    axes[2, 0].set(xlabel="omega (rad/s)", ylabel="|T| (dB)", title=f"(e) closed loop, {stable}")
    axes[2, 1].set(xlabel="omega (rad/s)", ylabel="phase (deg)", title="(f) closed-loop phase")
    for ax in axes.ravel():
        _marks(ax, s)
        ax.grid(alpha=0.3, which="both")
    for ax in (axes[0, 0], axes[1, 0], axes[2, 0]):
        ax.legend(fontsize=7)
    fig.suptitle(f"{title}; omega_r = {s['omega_r']:g} rad/s (solid), omega_r / 2 (dashed)")
    fig.tight_layout()
    save_figure(fig, path)
