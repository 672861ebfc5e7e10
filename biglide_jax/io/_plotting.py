"""Figures from simulation results (matplotlib, no display needed).

Every figure is a :class:`matplotlib.figure.Figure` made without pyplot and written with
``Figure.savefig`` (which renders through Agg for .png): no backend is chosen and no
global figure registry is touched, so importing the package leaves a notebook's or a
user's matplotlib backend as it was.
"""

from __future__ import annotations

import pathlib

import numpy as np
from matplotlib.figure import Figure

from .._errors import ConfigError
from ..controllers import CONTROLLERS

# one colour of matplotlib's cycle per registered controller, in registry order, so that a
# controller added to the registry gets its own colour
COLORS = {name: f"C{i}" for i, name in enumerate(CONTROLLERS)}


FIGURE_FORMATS = ("png", "pdf", "svg")


def new_figure(figsize=(7, 4.5)) -> Figure:
    """A figure outside pyplot: save it with :func:`save_figure`; nothing to close."""
    return Figure(figsize=figsize)


def check_format(fmt: str) -> str:
    if fmt not in FIGURE_FORMATS:
        raise ConfigError(f"unknown figure format {fmt!r}; allowed: {', '.join(FIGURE_FORMATS)}")
    return fmt


def figure_path(path, fmt: str | None = None) -> pathlib.Path:
    """The file a figure goes to: ``path`` in format ``fmt`` (png, pdf or svg).

    Without ``fmt`` the suffix says the format (none: png); with it, a path without a
    suffix gets ``.fmt`` and one with another figure suffix is refused, so that a file
    never holds a format its name does not say.
    """
    path = pathlib.Path(path)
    suffix = path.suffix.lower().lstrip(".")
    if fmt is None:
        if not suffix:
            return path.with_suffix(".png")
        if suffix not in FIGURE_FORMATS:
            raise ConfigError(f"figure {str(path)!r}: unknown format {path.suffix!r}; allowed: "
                              + ", ".join(f".{f}" for f in FIGURE_FORMATS))
        return path
    check_format(fmt)
    if not suffix:
        return path.with_suffix(f".{fmt}")
    if suffix != fmt:
        raise ConfigError(f"figure {str(path)!r} does not end in .{fmt} (--format {fmt})")
    return path


def save_figure(fig: Figure, path, dpi: int = 110):
    """Write ``fig``; the suffix of ``path`` gives the format (png, pdf or svg)."""
    fig.savefig(figure_path(path), dpi=dpi)


def _style(name: str) -> dict:
    """A tuned controller (``NAME-tuned``) keeps its baseline's colour, dashed / lighter."""
    base = name.removesuffix("-tuned")
    return dict(color=COLORS.get(base), tuned=base != name)


def _finite(ts, *arrays):
    mask = np.isfinite(ts)
    return (ts[mask],) + tuple(a[mask] for a in arrays)


def response_figure(series: dict, title: str, path):
    """Like the paper's Figs 3-6: (a) x-y response against the set point, (b) tracking
    error norm, (c) Gamma_1 and (d) Gamma_2 for each controller of ``series``.

    ``series`` maps a controller name to ``dict(ts, P, P_ref, force, failure)``.
    """
    fig = new_figure(figsize=(11, 8))
    axes = fig.subplots(2, 2)
    ax_xy, ax_err, ax_f1, ax_f2 = axes.ravel()
    ref_drawn = False
    for name, s in series.items():
        ts, P, P_ref, F = _finite(s["ts"], s["P"], s["P_ref"], s["force"])
        label = name if not s.get("failure") else f"{name} (fails: {s['failure']})"
        st = _style(name)
        kw = dict(color=st["color"], ls=":" if st["tuned"] else "-")
        if not ref_drawn and len(ts):
            ax_xy.plot(P_ref[:, 0] * 1e3, P_ref[:, 1] * 1e3, "k--", lw=2, label="set point")
            ref_drawn = True
        ax_xy.plot(P[:, 0] * 1e3, P[:, 1] * 1e3, label=label, **kw)
        ax_err.semilogy(ts, np.maximum(np.linalg.norm(P_ref - P, axis=1) * 1e3, 1e-9), label=name, **kw)
        ax_f1.plot(ts, F[:, 0], label=name, **kw)
        ax_f2.plot(ts, F[:, 1], label=name, **kw)
    ax_xy.set(xlabel="x (mm)", ylabel="y (mm)", title="(a) response in the (x, y) plane")
    ax_err.set(xlabel="t (s)", ylabel="|P_d - P| (mm)", title="(b) tracking error")
    ax_f1.set(xlabel="t (s)", ylabel="Gamma_1 (N)", title="(c) actuator 1 force")
    ax_f2.set(xlabel="t (s)", ylabel="Gamma_2 (N)", title="(d) actuator 2 force")
    ax_xy.legend(fontsize=7)
    ax_err.legend(fontsize=7)
    for ax in axes.ravel():
        ax.grid(alpha=0.3)
    fig.suptitle(title)
    fig.tight_layout()
    save_figure(fig, path)


def criteria_bars(rows: list[dict], dm: float, title: str, path):
    """Like the paper's Figs 7-8: IAE (x, y) and ISV (1, 2) per trajectory and controller.

    Failed rollouts are drawn as hatched bars at the axis top, labelled "fail".
    """
    sel = [r for r in rows if abs(r["dm"] - dm) < 1e-12]
    ctrls = list(dict.fromkeys(r["controller"] for r in sel))
    trajs = list(dict.fromkeys(r["trajectory"] for r in sel))
    fig = new_figure(figsize=(12, 7))
    axes = fig.subplots(2, 2)
    width = 0.8 / max(len(ctrls), 1)
    for ax, key, label in zip(axes.ravel(), ("iae_x", "iae_y", "isv_1", "isv_2"),
                              ("IAE x (m s)", "IAE y (m s)", "ISV 1 (N^2 s)", "ISV 2 (N^2 s)")):
        finite = [r[key] for r in sel if np.isfinite(r[key]) and r[key] > 0]
        top = max(finite) * 3 if finite else 1.0
        bottom = min(finite) / 3 if finite else 1e-9
        for j, c in enumerate(ctrls):
            for i, t in enumerate(trajs):
                r = next(r for r in sel if r["controller"] == c and r["trajectory"] == t)
                x = i + (j - (len(ctrls) - 1) / 2) * width
                st = _style(c)
                if np.isfinite(r[key]):
                    ax.bar(x, max(r[key], bottom), width, color=st["color"], label=c if i == 0 else None,
                           alpha=0.5 if st["tuned"] else 1.0, edgecolor="k" if st["tuned"] else None)
                else:
                    ax.bar(x, top, width, color="white", edgecolor=st["color"], hatch="//",
                           label=c if i == 0 else None)
                    ax.text(x, bottom * 1.2, "fail", rotation=90, fontsize=6, ha="center")
        ax.set_yscale("log")
        ax.set_ylim(bottom, top)
        ax.set_xticks(range(len(trajs)), trajs)
        ax.set_ylabel(label)
        ax.grid(alpha=0.3, axis="y")
    axes[0, 0].legend(fontsize=7, ncol=2)
    fig.suptitle(title)
    fig.tight_layout()
    save_figure(fig, path)


def capacity_figure(capacity: dict, dm_max: float, path):
    """Payload capacity (kg) per controller and plant: the largest dm tracked on T1-T4."""
    plants = list(capacity)
    ctrls = list(next(iter(capacity.values())))
    fig = new_figure(figsize=(9, 4.5))
    ax = fig.subplots()
    width = 0.8 / len(plants)
    for j, plant in enumerate(plants):
        vals = [capacity[plant][c] for c in ctrls]
        xs = np.arange(len(ctrls)) + (j - (len(plants) - 1) / 2) * width
        bars = ax.bar(xs, [max(v, 0.0) for v in vals], width, label=f"{plant} plant")
        for x, v in zip(xs, vals):
            ax.text(x, max(v, 0.0) + 0.01, "unstable at 0" if v < 0 else f"{v:.3f}",
                    ha="center", fontsize=7, rotation=90 if v < 0 else 0)
        del bars
    ax.axhline(dm_max, color="k", ls="--", lw=1, label=f"paper payload {dm_max} kg")
    ax.set_xticks(range(len(ctrls)), ctrls)
    ax.set_ylabel("largest payload tracked on T1-T4 (kg)")
    ax.set_ylim(0, dm_max * 1.25)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3, axis="y")
    fig.tight_layout()
    save_figure(fig, path)


def simulation_figure(res, title: str, path):
    """One simulation: x-y response against the set point, errors, both actuator forces."""
    response_figure({res.controller: dict(ts=res.ts, P=res.P, P_ref=res.P_ref, force=res.force,
                                          failure=res.failure)}, title, path)
